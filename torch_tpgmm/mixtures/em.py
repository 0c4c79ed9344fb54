"""The one EM driver of every mixture (GMM, WrappedGMM, TPGMM, HMM, PGMM) and the
gradient-refinement loop (GMM, TPGMM).

A model gives three things, as scikit-learn's ``BaseMixture`` subclasses do:

- the initial parameters (a tuple of tensors with leading ``batch_shape``),
- ``e_step(params) -> (ll, state)``: the mean log-likelihood per datapoint ``ll (*b,)`` of
  ``params`` and whatever its M-step needs (responsibilities, or already the next
  parameters when the model fuses both steps),
- ``m_step(state) -> params``.

The driver owns everything else, identically for every model:

- **History.** ``log_likelihood_history_[0]`` is the mean log-likelihood per datapoint of
  the initial parameters (those of the initialising M-step, or the warm start), entry
  ``i`` that after the ``i``-th EM iteration: shape ``(n_iter_ + 1, *b)``. A member of a
  batch that has stopped repeats its last entry.
- **Stopping.** EM stops (``converged_ = True``) when the iteration is stationary,
  ``|ll_t - ll_{t-1}| < tol`` (scikit-learn's rule), or when the log-likelihood has not
  improved on the best so far by at least ``tol`` for ``n_iter_no_change`` consecutive
  iterations (default 20). For a monotone EM the first rule always fires first, so the
  second only matters for TP-GMM's thesis E-step, whose likelihood can fall for a while
  and rise again (PbDlib's Data02, K = 3: it falls for 10 iterations from 2.5974, then rises to 2.6247;
  the README example peaks at iteration 25 and falls from then on). Otherwise
  it stops at ``max_iter`` (``converged_ = False``) and warns with
  :class:`~torch_tpgmm.exceptions.ConvergenceWarning`.
- **Which iterate is returned** (``keep``). ``"last"``: the last iterate evaluated, as the
  thesis's own releases and PbDlib do. ``"best"`` (default): the last iterate too, unless an
  earlier one has a mean log-likelihood higher by more than :func:`keep_margin`,
  ``sqrt(eps) max(1, |ll_last|)`` (1.5e-8 relative in float64, 3.5e-4 in float32); then the best
  iterate. The margin is a bound on rounding, with room: the same parameters' mean
  log-likelihood computed along another path (data permuted, frames per datapoint instead of
  per demonstration) differs by 3.6e-13 relative in float64 and 1.4e-4 in float32 (TP-GMM on
  PbDlib's Data02), so a gain below it is no evidence of a better model. An exact EM with
  ``reg_covar`` added after each M-step drifts down where it has converged (Data02, tensor
  E-step, ``reg_covar=1e-8``: 1e-11 per iteration after iteration 20, 6e-11 in all by iteration
  30, while the parameters still move): ``"best"`` returns its last iterate, as the releases do.
  The thesis E-step's dips on the releases' data (3.1e-6 on the v1.1 release's Data2, 1.3e-2 on
  the Ch. 4 release's via-point data) are far above the margin: there ``"best"`` returns the best
  iterate and ``"last"`` the release's. ``best_log_likelihood_`` and ``lower_bound_`` are the
  returned iterate's value (tests/test_keep_rule.py checks both rules against the releases).
- **Restarts.** ``n_init`` runs from successive draws of the initialiser; the run whose
  returned iterate has the highest log-likelihood is kept (per member of a batch), as scikit-learn does.
- **Batches** of independent models: each member stops on its own and its parameters are
  frozen from then on, so a batched fit equals separate fits.
- The progress bar (tqdm, off by default) and the check that the log-likelihood stays finite.

The loop runs under ``torch.inference_mode()``; the parameters and records it hands back
are normal tensors.
"""
from __future__ import annotations

import math
import warnings
from typing import Callable, NamedTuple, Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..core.validation import (check_bool, check_choice, check_float, check_positive_float, check_positive_int,
                               check_random_state, outside_stacklevel, progress_bar)
from ..exceptions import ConvergenceWarning
from . import initialisation as initialisers

__all__ = ["MAX_ITER", "N_ITER_NO_CHANGE", "KEEP", "EM_PARAMS", "EMResult", "check_em_params", "keep_margin", "run_em",
           "fit_em", "record_fit", "run_refinement"]

Params = tuple  # a tuple of tensors, each (*b, ...)


class EMResult(NamedTuple):
    """One EM run: the returned parameters (the ``keep`` rule's iterate) and its records.

    Attributes
    ----------
    params : tuple of Tensor
        The returned parameters, each with leading ``*b``.
    best_log_likelihood : Tensor (*b,)
        The returned parameters' mean log-likelihood per datapoint.
    history : Tensor (n_iter + 1, *b)
        Mean log-likelihood of the initial parameters and after each iteration.
    n_iter : Tensor (*b,) long
        EM iterations run.
    converged : Tensor (*b,) bool
        Whether a stopping rule fired before ``max_iter``.
    """

    params: Params
    best_log_likelihood: Tensor  # (*b,): the returned parameters' mean log-likelihood
    history: Tensor  # (n_iter + 1, *b)
    n_iter: Tensor  # (*b,) long
    converged: Tensor  # (*b,) bool


#: default patience of the no-improvement rule (see the module docstring)
N_ITER_NO_CHANGE = 20

#: default ``max_iter`` of every EM fit (GMM, WrappedGMM, TPGMM, HMM, PGMM, ParametricHMM,
#: StyleHMM, the baselines' inner fits and DMP's GMR forcing). With the default ``tol=1e-6``
#: nats per datapoint, fits on ordinary demonstration data need 110-215 iterations (measured:
#: the README's "your own demonstrations" TP-GMM 192, MultiStreamGMR's per-frame GMMs 123,
#: GPRTrajectoryDatabase's per-demonstration GMMs 117, StyleHMM 120, DMP GMR2 forcing 215), so
#: the former 100 (200 for DMP) stopped them early and warned. A fit that converges earlier is
#: unchanged (the driver stops at ``tol``), so only fits that were cut short are affected.
MAX_ITER = 500


#: which iterate an EM fit returns (the module docstring): ``"best"`` (default) or ``"last"``
KEEP = ("best", "last")

#: the EM hyperparameters every mixture's constructor takes (the mixtures' own, e.g. ``covariance_type``, besides)
EM_PARAMS = ("init", "max_iter", "tol", "reg_covar", "n_init", "n_iter_no_change", "keep", "random_state", "progress")


def check_em_params(params: dict, warm_start: bool = True) -> dict:
    """Validate the EM hyperparameters: the one place they are checked.

    Used by every mixture's constructor and ``set_params``, and by the estimators that fit
    mixtures inside.

    Parameters
    ----------
    params : dict
        Any subset of :data:`EM_PARAMS` (other keys are passed through unchecked).
    warm_start : bool, default True
        Whether ``init="none"`` (start from the current parameters) is allowed.

    Returns
    -------
    dict
        A new dict of the same keys, the values checked (ints as Python ints).

    Raises
    ------
    ValueError
        Naming the first bad hyperparameter.
    """
    out = dict(params)
    checks = {
        "init": lambda v: initialisers.check_init(v, warm_start=warm_start),
        "max_iter": lambda v: check_positive_int(v, "max_iter", allow_zero=True),
        "tol": lambda v: check_float(v, "tol", minimum=0.0),
        "reg_covar": lambda v: check_float(v, "reg_covar", minimum=0.0),
        "n_init": lambda v: check_positive_int(v, "n_init"),
        "n_iter_no_change": lambda v: check_positive_int(v, "n_iter_no_change"),
        "keep": lambda v: check_choice(v, "keep", KEEP),
        "random_state": check_random_state,
        "progress": lambda v: check_bool(v, "progress"),
    }
    for k, v in params.items():
        if k in checks:
            out[k] = checks[k](v)
    return out


def keep_margin(ll: Tensor) -> Tensor:
    """How much higher an earlier iterate's mean log-likelihood must be than the last one's for
    ``keep="best"`` to return it: ``sqrt(eps) max(1, |ll|)`` (the module docstring says why).

    Parameters
    ----------
    ll : Tensor (*b,)
        The last iterate's mean log-likelihood.

    Returns
    -------
    Tensor (*b,)
        Of ll's dtype.
    """
    eps = torch.finfo(ll.dtype).eps
    return math.sqrt(eps) * ll.abs().clamp_min(1.0)


def _where(mask: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """``torch.where`` of a (*b,) mask over tensors (*b, ...)."""
    return torch.where(mask.view(*mask.shape, *([1] * (a.dim() - mask.dim()))), a, b)


def run_em(
    params: Params,
    e_step: Callable[[Params], tuple[Tensor, object]],
    m_step: Callable[[object], Params],
    *,
    max_iter: int,
    tol: float,
    n_iter_no_change: int = N_ITER_NO_CHANGE,
    keep: str = "best",
    batch_shape: Sequence[int] = (),
    progress: bool = False,
    desc: str = "EM",
    diagnose: Callable[[Params], None] | None = None,
) -> EMResult:
    """One EM run from ``params`` (the rules are in the module docstring).

    Parameters
    ----------
    params : tuple of Tensor
        The initial parameters, each with leading ``batch_shape``.
    e_step : callable
        ``e_step(params) -> (ll (*b,), state)``: mean log-likelihood per datapoint and what the
        M-step needs.
    m_step : callable
        ``m_step(state) -> params``.
    max_iter : int
        EM iterations at most (>= 0).
    tol : float
        Stationarity tolerance on the mean log-likelihood.
    n_iter_no_change : int, default :data:`N_ITER_NO_CHANGE`
        Patience of the no-improvement rule.
    keep : {"best", "last"}, default "best"
        Which iterate to return (:data:`KEEP`).
    batch_shape : sequence of int, default ()
        Leading dims of independent models; each member stops on its own.
    progress : bool, default False
        A tqdm progress bar.
    desc : str, default "EM"
        The progress bar's label.
    diagnose : callable, optional
        ``diagnose(params)``, called before the driver raises on a non-finite log-likelihood, so a
        model can raise a more precise ``ValueError`` first.

    Returns
    -------
    EMResult

    Raises
    ------
    ValueError
        Naming ``X`` when the log-likelihood becomes non-finite.
    """
    b = torch.Size(batch_shape)
    if not b:
        return _run_em_single(params, e_step, m_step, max_iter, tol, n_iter_no_change, keep, progress, desc, diagnose)
    history: list[Tensor] = []
    with torch.inference_mode():
        best = params
        for it in progress_bar(range(max_iter + 1), progress, desc):
            ll, state = e_step(params)
            _check_finite(ll, params, diagnose)
            if it == 0:
                device = ll.device
                active = torch.ones(b, dtype=torch.bool, device=device)
                n_iter = torch.zeros(b, dtype=torch.long, device=device)
                stall = torch.zeros(b, dtype=torch.long, device=device)
                best_ll = ll
                history.append(ll)
            else:
                history.append(torch.where(active, ll, history[-1]))
                better = active & (ll > best_ll)
                stall = torch.where(active, torch.where(ll - best_ll >= tol, 0, stall + 1), stall)
                stationary = (ll - prev).abs() < tol
                best = tuple(_where(better, p, q) for p, q in zip(params, best))
                best_ll = torch.where(better, ll, best_ll)
                active = active & (stall < n_iter_no_change) & ~stationary
            prev = ll
            if it == max_iter or not bool(active.any()):
                break
            new = m_step(state)
            params = tuple(_where(active, p, q) for p, q in zip(new, params))  # stopped members stay frozen
            n_iter = n_iter + active.long()
        # params: each member's last iterate (stopped members were frozen at theirs), ll its value
        last_ll = history[-1]
        take_best = (best_ll - last_ll > keep_margin(last_ll)) if keep == "best" else torch.zeros_like(active)
        chosen = tuple(_where(take_best, p, q) for p, q in zip(best, params))
        out = EMResult(chosen, torch.where(take_best, best_ll, last_ll), torch.stack(history), n_iter, ~active)
    return _normal(out)


def _run_em_single(params, e_step, m_step, max_iter, tol, n_iter_no_change, keep, progress, desc, diagnose) -> EMResult:
    """:func:`run_em` for one model: the bookkeeping in Python floats (one synchronisation per iteration)."""
    history: list[Tensor] = []
    best, best_llf, prevf, stall, n_iter, converged = params, -math.inf, None, 0, 0, False
    with torch.inference_mode():
        for it in progress_bar(range(max_iter + 1), progress, desc):
            ll, state = e_step(params)
            llf = float(ll)
            if not math.isfinite(llf):
                _check_finite(ll, params, diagnose)
            history.append(ll)
            if it > 0:
                stall = 0 if llf - best_llf >= tol else stall + 1
                converged = stall >= n_iter_no_change or abs(llf - prevf) < tol
            prevf = llf
            if llf > best_llf:
                best, best_llf, best_ll = params, llf, ll
            if it == max_iter or converged:
                break
            params = m_step(state)
            n_iter += 1
        # the last iterate, unless (keep="best") an earlier one is better by more than the margin
        if keep == "best" and best_llf - llf > float(keep_margin(ll)):
            chosen, chosen_ll = best, best_ll
        else:
            chosen, chosen_ll = params, ll
        out = EMResult(chosen, chosen_ll, torch.stack(history), torch.tensor(n_iter, device=ll.device),
                        torch.tensor(converged, device=ll.device))
    return _normal(out)


def _check_finite(ll: Tensor, params: Params, diagnose) -> None:
    if not bool(torch.isfinite(ll).all()):
        if diagnose is not None:
            diagnose(params)
        raise ValueError("X: log-likelihood became non-finite (try a larger reg_covar)")


def _normal(result: EMResult) -> EMResult:
    """The result as normal tensors (the loop's are inference tensors)."""
    return EMResult(tuple(p.clone() for p in result.params), *(t.clone() for t in result[1:]))


def fit_em(
    init: Callable[[], Params],
    e_step: Callable[[Params], tuple[Tensor, object]],
    m_step: Callable[[object], Params],
    *,
    n_init: int = 1,
    batch_shape: Sequence[int] = (),
    progress: bool = False,
    desc: str = "EM",
    **options,
) -> EMResult:
    """``n_init`` runs of :func:`run_em`, each from a new ``init()``; keeps the run whose returned
    iterate has the highest log-likelihood (per member of a batch; ties keep the earlier run), as
    scikit-learn's ``n_init``.

    Parameters
    ----------
    init : callable
        ``init() -> params``, called once per run (under ``torch.no_grad``).
    e_step, m_step : callable
        As in :func:`run_em`.
    n_init : int, default 1
        Number of runs.
    batch_shape : sequence of int, default ()
        Leading dims of independent models.
    progress : bool, default False
        A tqdm progress bar.
    desc : str, default "EM"
        The progress bar's label (``"EM r/n"`` with restarts).
    **options
        ``max_iter``, ``tol``, ``n_iter_no_change``, ``keep``, ``diagnose`` of :func:`run_em`.

    Returns
    -------
    EMResult
    """
    best = None
    for r in range(n_init):
        with torch.no_grad():
            params = init()
        d = desc if n_init == 1 else f"{desc} {r + 1}/{n_init}"
        res = run_em(params, e_step, m_step, batch_shape=batch_shape, progress=progress, desc=d, **options)
        best = res if best is None else _better_run(best, res)
    return best


def _better_run(a: EMResult, b: EMResult) -> EMResult:
    """Per member, the run whose returned iterate has the higher log-likelihood (``a`` on ties)."""
    take = b.best_log_likelihood > a.best_log_likelihood  # (*b,)
    if take.dim() == 0:
        return b if bool(take) else a
    n = max(len(a.history), len(b.history))
    ha, hb = (torch.cat([h, h[-1:].expand(n - len(h), *h.shape[1:])]) for h in (a.history, b.history))
    return EMResult(
        tuple(_where(take, p, q) for p, q in zip(b.params, a.params)),
        torch.where(take, b.best_log_likelihood, a.best_log_likelihood),
        torch.where(take, hb, ha),
        torch.where(take, b.n_iter, a.n_iter),
        torch.where(take, b.converged, a.converged),
    )


def record_fit(model: nn.Module, result: EMResult, max_iter: int, tol: float, n_iter_no_change: int) -> None:
    """Set the fitted attributes shared by every mixture and warn if EM did not converge.

    Sets ``n_iter_`` (int, or a (*b,) long tensor when batched), ``converged_`` (bool or (*b,)),
    ``log_likelihood_history_`` ((n_iter_ + 1, *b)), ``best_log_likelihood_`` and
    ``lower_bound_`` (both the returned parameters' mean log-likelihood, (*b,)).

    Parameters
    ----------
    model : nn.Module
        The fitted model (attributes are set on it).
    result : EMResult
        The driver's result.
    max_iter, tol, n_iter_no_change
        The fit's hyperparameters, for the warning's message.

    Warns
    -----
    ConvergenceWarning
        When ``max_iter > 0`` and some member did not converge.
    """
    batched = result.converged.dim() > 0
    model.log_likelihood_history_ = result.history
    model.best_log_likelihood_ = result.best_log_likelihood
    model.lower_bound_ = result.best_log_likelihood
    model.converged_ = result.converged if batched else bool(result.converged)
    model.n_iter_ = result.n_iter if batched else int(result.n_iter)
    if max_iter > 0 and not bool(result.converged.all()):
        which = "" if not batched else f" ({int((~result.converged).sum())} of {result.converged.numel()} models)"
        warnings.warn(
            f"{type(model).__name__}.fit: EM reached max_iter={max_iter}{which} while the log-likelihood still "
            f"improved by more than tol={tol:g} within the last n_iter_no_change={n_iter_no_change} iterations; "
            "the model holds the iterate chosen by its keep rule. Increase max_iter (or tol).",
            ConvergenceWarning,
            stacklevel=outside_stacklevel(),
        )



def _snapshot(module: nn.Module) -> dict:
    """A copy of ``module.state_dict()`` (tensors cloned; the extra state is plain data)."""
    return {k: v.detach().clone() if torch.is_tensor(v) else v for k, v in module.state_dict().items()}


def run_refinement(module: nn.Module, objective, steps: int, lr: float, optimizer: str, progress: bool):
    """Maximise ``objective()`` over ``module``'s parameters; keep the best parameters seen.

    Shared by GMM and TP-GMM. Records ``module.refine_history_`` (objective before and after
    each step, ``(steps + 1,)``). A trial point where the objective is undefined or not finite
    counts as ``+inf`` loss, never NaN.

    Parameters
    ----------
    module : nn.Module
        Its parameters with ``requires_grad`` are optimised; the best state is loaded at the end.
    objective : callable
        ``objective() -> Tensor ()``, to maximise.
    steps : int
        Optimiser steps.
    lr : float
        Learning rate (positive).
    optimizer : {"adam", "lbfgs"}
        Adam, or L-BFGS with a strong-Wolfe line search (restarted when a step makes no progress).
    progress : bool
        A tqdm progress bar.

    Raises
    ------
    ValueError
        Naming ``lr`` (not positive) or ``optimizer`` (unknown).
    """
    lr = check_positive_float(lr, "lr")
    params = [p for p in module.parameters() if p.requires_grad]
    if optimizer == "adam":
        opt = torch.optim.Adam(params, lr=lr)
    elif optimizer == "lbfgs":
        opt = torch.optim.LBFGS(params, lr=lr, max_iter=20, line_search_fn="strong_wolfe")
    else:
        raise ValueError(f"optimizer: expected 'adam' or 'lbfgs', got {optimizer!r}")
    with torch.no_grad():
        best = float(objective())
    best_state = _snapshot(module)
    history = [best]

    def closure():
        opt.zero_grad()
        try:
            loss = -objective()
        except ValueError:
            # a trial point where a product precision is not positive definite (checked in
            # the objective): as bad as an overflow
            return torch.tensor(float("inf"))
        if not torch.isfinite(loss):
            # a trial point where the objective overflows (float32 Cholesky diagonal): report
            # it as +inf, never NaN, which crashes LBFGS's strong-Wolfe line search
            return torch.full_like(loss.detach(), float("inf"))
        loss.backward()
        return loss

    for _ in progress_bar(range(steps), progress, "refine"):
        with G.trusted():  # a trial point may be non-finite: closure reports it as +inf
            opt.step(closure)
            with torch.no_grad():
                try:
                    value = float(objective())
                except ValueError:  # the step ended where the objective is undefined: not a candidate
                    value = -math.inf
        history.append(value)
        if optimizer == "lbfgs" and not value > history[-2]:
            opt.state.clear()  # no progress (a failed line search): restart from steepest descent
        if value == value and value > best:  # finite and better
            best = value
            best_state = _snapshot(module)
    module.load_state_dict(best_state)
    module.refine_history_ = torch.tensor(history)
