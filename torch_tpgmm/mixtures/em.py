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
- **Best iterate.** The parameters returned are those of the highest log-likelihood
  evaluated (``best_log_likelihood_``, also ``lower_bound_``; ``score`` of the returned
  model equals ``max(log_likelihood_history_)``). For an exact EM that is the last
  iterate up to rounding; for TP-GMM's thesis E-step, whose likelihood may fall, it is a
  real choice.
- **Restarts.** ``n_init`` runs from successive draws of the initialiser; the run with the
  highest best log-likelihood is kept (per member of a batch), as scikit-learn does.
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
from ..core.validation import check_float, check_positive_float, check_positive_int, progress_bar
from ..exceptions import ConvergenceWarning

__all__ = ["MAX_ITER", "N_ITER_NO_CHANGE", "EMResult", "check_em_options", "run_em", "fit_em", "record_fit", "run_refinement"]

Params = tuple  # a tuple of tensors, each (*b, ...)


class EMResult(NamedTuple):
    """One EM run: the best parameters and its records (tensors over ``*b``)."""

    params: Params
    best_log_likelihood: Tensor  # (*b,)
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


def check_em_options(max_iter, tol, reg_covar, n_iter_no_change=N_ITER_NO_CHANGE, n_init=1) -> tuple[int, float, float, int, int]:
    """Validated ``(max_iter, tol, reg_covar, n_iter_no_change, n_init)``; ``ValueError`` naming the argument."""
    max_iter = check_positive_int(max_iter, "max_iter", allow_zero=True)
    tol = check_float(tol, "tol", minimum=0.0)
    reg_covar = check_float(reg_covar, "reg_covar", minimum=0.0)
    n_iter_no_change = check_positive_int(n_iter_no_change, "n_iter_no_change")
    n_init = check_positive_int(n_init, "n_init")
    return max_iter, tol, reg_covar, n_iter_no_change, n_init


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
    batch_shape: Sequence[int] = (),
    progress: bool = False,
    desc: str = "EM",
    diagnose: Callable[[Params], None] | None = None,
) -> EMResult:
    """One EM run from ``params`` (see the module docstring for the rules).

    ``diagnose(params)`` is called before the driver raises on a non-finite
    log-likelihood, so a model can raise a more precise ``ValueError`` first.
    """
    b = torch.Size(batch_shape)
    if not b:
        return _run_em_single(params, e_step, m_step, max_iter, tol, n_iter_no_change, progress, desc, diagnose)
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
        out = EMResult(best, best_ll, torch.stack(history), n_iter, ~active)
    return _normal(out)


def _run_em_single(params, e_step, m_step, max_iter, tol, n_iter_no_change, progress, desc, diagnose) -> EMResult:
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
        out = EMResult(best, best_ll, torch.stack(history), torch.tensor(n_iter), torch.tensor(converged))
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
    """``n_init`` runs of :func:`run_em`, each from a new ``init()``; keeps the best run
    (per member of a batch; ties keep the earlier run), as scikit-learn's ``n_init``."""
    best = None
    for r in range(n_init):
        with torch.no_grad():
            params = init()
        d = desc if n_init == 1 else f"{desc} {r + 1}/{n_init}"
        res = run_em(params, e_step, m_step, batch_shape=batch_shape, progress=progress, desc=d, **options)
        best = res if best is None else _better_run(best, res)
    return best


def _better_run(a: EMResult, b: EMResult) -> EMResult:
    """Per member, the run of the higher best log-likelihood (``a`` on ties)."""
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

    ``n_iter_`` (int, or a (*b,) long tensor when batched), ``converged_`` (bool or (*b,)),
    ``log_likelihood_history_`` ((n_iter_ + 1, *b)), ``best_log_likelihood_`` and
    ``lower_bound_`` (both the returned parameters' mean log-likelihood, (*b,)).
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
            "the model holds the best iterate. Increase max_iter (or tol).",
            ConvergenceWarning,
            stacklevel=_outside_stacklevel(),
        )


def _outside_stacklevel() -> int:
    """``stacklevel`` (counted from the caller of this function) of the first frame outside
    the package: the warning points at the user's ``fit`` call, whatever wraps ``fit``."""
    import os
    import sys

    pkg = os.path.dirname(os.path.dirname(os.path.abspath(__file__))) + os.sep  # torch_tpgmm/
    frame, level = sys._getframe(1), 1
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(pkg):
        frame, level = frame.f_back, level + 1
    return level


def _snapshot(module: nn.Module) -> dict:
    """A copy of ``module.state_dict()`` (tensors cloned; the extra state is plain data)."""
    return {k: v.detach().clone() if torch.is_tensor(v) else v for k, v in module.state_dict().items()}


def run_refinement(module: nn.Module, objective, steps: int, lr: float, optimizer: str, progress: bool):
    """Maximise ``objective()`` over ``module``'s parameters; keep the best parameters seen.

    Shared by GMM and TP-GMM. Records ``module.refine_history_`` (objective per step).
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
