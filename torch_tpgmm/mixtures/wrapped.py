"""Wrapped Gaussian mixture model and wrapped GMR (thesis 5.3.2, (5.12)-(5.13)).

Some dimensions are angles (period ``r_j``, e.g. the phase of a periodic DMP with
``r = 2 pi``); the others are ordinary (``r_j = 0``). Each Gaussian is replicated on a
lattice of offsets ``v_m`` (5.12): per dimension ``o_j = [-u_j, ..., u_j] r_j`` (``u_j = 0``
for a non-periodic dimension), and ``{v_m}`` is their Cartesian product (``M = prod_j
(1 + 2 u_j)`` points). The wrapped density is

    P(xi | Theta) = sum_i pi_i sum_m N(xi - v_m | mu_i, Sigma_i).              (5.12)

**EM** (5.3.2), vectorised over datapoints, lattice points and components at once (one
``(N M, D)`` evaluation, no loop over ``m``). The responsibilities are normalised jointly
over lattice points and components,
``gamma_{n,m,i} = pi_i N(xi_n - v_m | mu_i, Sigma_i) / sum_k sum_m' pi_k N(xi_n - v_m' | mu_k, Sigma_k)``,
which makes it the exact EM of (5.12) (the log-likelihood never decreases). The thesis
prints the denominator as a sum over ``k`` only; normalising per lattice point would give
far-away replicas the same total weight as the nearest one and, in (5.13), would add up
``M`` full estimates, so the joint normalisation is what the equations need. M-step:
``pi_i = sum_{n,m} gamma / N``, ``mu_i = sum gamma (xi_n - v_m) / sum gamma``,
``Sigma_i = sum gamma (xi_n - mu_i - v_m)(.)^T / sum gamma + reg_covar I``; after each M-step
the periodic coordinates of ``mu_i`` are wrapped to ``[0, r_j)`` (an equivalent model on
an infinite lattice, and it keeps the finite lattice centred on the data). Data are
wrapped to ``[0, r_j)`` on input.

**Wrapped GMR** (5.13): with the lattice restricted to the input dimensions,
``xi_hat^O = sum_i sum_m gamma^I_{n,m,i} [mu_i^O + Sigma_i^OI (Sigma_i^I)^{-1} (xi_n^I - v_m^I - mu_i^I)]``,
the weights ``gamma^I`` normalised jointly over ``(m, i)`` as above. The covariance is
moment-matched over the ``(m, i)`` mixture (the same ``covariance`` estimators as
:func:`torch_tpgmm.mixtures.gmr.regress`).

Shapes: ``*b`` batch dims of independent models, ``N`` datapoints, ``K`` components, ``D``
features, ``M`` lattice points.
"""
from __future__ import annotations

import itertools
import math
from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..core.validation import ArgumentTypeError, check_data, check_lengths, check_positive_int, check_x_in
from . import initialisation as initialisers
from .base import data_range
from .em import MAX_ITER, N_ITER_NO_CHANGE
from .gmm import GMM, em_m_step
from .gmr import check_covariance, check_extrapolation, combine, conditional_mixture

__all__ = ["WrappedGMM", "lattice", "wrap"]


def lattice(periods: Tensor, n_offsets: Sequence[int]) -> Tensor:
    """Offsets ``v_m`` of (5.12), the zero offset first.

    Parameters
    ----------
    periods : Tensor (D,)
        Period ``r_j`` of each dimension, 0 for a non-periodic one.
    n_offsets : sequence of int (D,)
        ``u_j``: the lattice spans ``u_j`` periods on each side (ignored, i.e. 0, where
        ``periods[j] == 0``).

    Returns
    -------
    Tensor (M, D)
        ``M = prod_j (1 + 2 u_j)``, in the dtype and device of ``periods``.
    """
    axes = []
    for r, u in zip(periods.tolist(), n_offsets):
        u = int(u) if r > 0 else 0
        axes.append([0] + [k for j in range(1, u + 1) for k in (-j, j)])
    grid = torch.tensor(list(itertools.product(*axes)), dtype=periods.dtype, device=periods.device)
    return grid.reshape(-1, len(axes)) * periods


def wrap(X: Tensor, periods: Tensor) -> Tensor:
    """Wrap the periodic coordinates into ``[0, r_j)`` (the others unchanged).

    Parameters
    ----------
    X : Tensor (..., D)
    periods : Tensor (D,)
        ``r_j > 0`` for a periodic dimension, 0 otherwise.

    Returns
    -------
    Tensor (..., D)
    """
    periodic = periods > 0
    if not bool(periodic.any()):
        return X
    r = torch.where(periodic, periods, torch.ones_like(periods))
    return torch.where(periodic, torch.remainder(X, r), X)


class WrappedGMM(GMM):
    """Wrapped GMM (5.12) with EM and wrapped GMR (5.13).

    Parameters are stored as in :class:`~torch_tpgmm.GMM` (``logits``, ``means``, unconstrained
    Cholesky factors), so ``refine`` (gradient ascent on the wrapped likelihood) and
    ``state_dict`` work unchanged; ``periods`` and ``n_offsets`` travel with the weights.

    Parameters
    ----------
    n_components : int
        K.
    n_features : int
        D.
    periods : sequence of float or Tensor (D,)
        Period ``r_j`` of each dimension, 0 for a non-periodic one (finite, >= 0).
    n_offsets : int or sequence of int (D,), default 1
        ``u_j``: the lattice spans ``u_j`` periods on each side. 1 is enough when every standard
        deviation is well below the period (the thesis's remark).
    covariance_type, init, max_iter, tol, reg_covar, n_init, n_iter_no_change, keep, random_state, progress, batch_shape, dtype, device
        As :class:`~torch_tpgmm.GMM`.

    Raises
    ------
    ValueError
        Naming ``periods`` or ``n_offsets`` (wrong length, negative or non-finite values), or the
        GMM hyperparameter that is invalid.
    """

    _structural_params = GMM._structural_params + ("periods", "n_offsets")
    _em_desc = "wrapped EM"

    def __init__(
        self,
        n_components: int,
        n_features: int,
        periods: Sequence[float] | Tensor,
        n_offsets: int | Sequence[int] = 1,
        covariance_type: str = "full",
        init: str = "kbins",
        max_iter: int = MAX_ITER,
        tol: float = 1e-6,
        reg_covar: float = 1e-6,
        n_init: int = 1,
        n_iter_no_change: int = N_ITER_NO_CHANGE,
        keep: str = "best",
        random_state: int | torch.Generator | None = None,
        progress: bool = False,
        batch_shape: Sequence[int] = (),
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ):
        nn.Module.__init__(self)  # the parent GMM.__init__ would configure with its own arguments
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        D = params["n_features"]
        if torch.is_tensor(params["periods"]) and params["periods"].is_complex():
            raise ArgumentTypeError(f"periods: expected {D} real numbers, got a complex tensor")
        try:
            periods = torch.as_tensor(params["periods"], dtype=torch.float64, device="cpu").reshape(-1)  # validated in float64
        except (TypeError, ValueError, RuntimeError):
            raise ArgumentTypeError(f"periods: expected {D} numbers, got {params['periods']!r}") from None
        if periods.shape != (D,):
            raise ValueError(f"periods: expected {D} values, got {tuple(periods.shape)}")
        if not bool(torch.isfinite(periods).all()) or bool((periods < 0).any()):
            raise ValueError("periods: must be finite and >= 0 (0 = not periodic)")
        u = params["n_offsets"]
        if not isinstance(u, (str, bytes)) and (not hasattr(u, "__iter__") or (torch.is_tensor(u) and u.dim() == 0)):
            u = [u] * D
        elif isinstance(u, (str, bytes)):
            raise ValueError(f"n_offsets: expected an int or {D} ints, got {u!r}")
        u = [check_positive_int(v, "n_offsets", allow_zero=True) for v in u]
        if len(u) != D:
            raise ValueError(f"n_offsets: expected {D} values, got {len(u)}")
        # kept as Python floats so that a change of dtype never rounds the period
        params["periods"] = tuple(float(p) for p in periods.tolist())
        params["n_offsets"] = tuple(v if p > 0 else 0 for v, p in zip(u, params["periods"]))
        return params

    def _periods(self, like: Tensor) -> Tensor:
        """(D,) periods ``r_j`` (0 = not periodic) in ``like``'s dtype and device."""
        return torch.tensor(self.periods, dtype=like.dtype, device=like.device)

    @property
    def offsets(self) -> Tensor:
        """(M, D) lattice offsets ``v_m`` of (5.12), in the parameters' dtype and device."""
        return lattice(self._periods(self.means), self.n_offsets)

    @property
    def n_lattice(self) -> int:
        """M, the number of lattice points."""
        return math.prod(1 + 2 * u for u in self.n_offsets)

    def wrap(self, X: Tensor) -> Tensor:
        """Periodic coordinates wrapped into ``[0, r_j)`` (:func:`wrap` with the model's periods).

        Parameters
        ----------
        X : Tensor (..., D)

        Returns
        -------
        Tensor (..., D)
        """
        return wrap(X, self._periods(X))

    # ------------------------------------------------------------------ densities
    def lattice_log_prob(self, X: Tensor) -> Tensor:
        """``log pi_i + log N(xi_n - v_m | mu_i, Sigma_i)`` (the terms of (5.12)).

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Wrapped data.

        Returns
        -------
        Tensor (*b, N, M, K)
        """
        self._check_fitted("log_prob")
        return self._lattice_log_prob(X, self.log_weights, self.means, self.scale_tril)

    def _lattice_log_prob(self, X: Tensor, log_weights: Tensor, means: Tensor, scale_tril: Tensor) -> Tensor:
        N, D, M = X.shape[-2], X.shape[-1], self.n_lattice
        Xr = (X.unsqueeze(-2) - lattice(self._periods(X), self.n_offsets)).reshape(*X.shape[:-2], N * M, D)
        lp = G.component_log_prob(Xr, means, scale_tril)  # (*b, N M, K)
        return log_weights.unsqueeze(-2).unsqueeze(-2) + lp.reshape(*X.shape[:-2], N, M, -1)

    def component_log_prob(self, X: Tensor) -> Tensor:
        """``log pi_i + log sum_m N(xi_n - v_m | mu_i, Sigma_i)`` (5.12), X wrapped first.

        Parameters
        ----------
        X : Tensor (*b, N, D)

        Returns
        -------
        Tensor (*b, N, K)
        """
        return torch.logsumexp(self.lattice_log_prob(self.wrap(X)), -2)

    def predict_proba(self, X: Tensor) -> Tensor:
        """Responsibilities of the components (lattice summed out).

        Parameters
        ----------
        X : Tensor (*b, N, D)

        Returns
        -------
        Tensor (*b, N, K)
        """
        X = self._check(X)
        return torch.softmax(self.component_log_prob(X), -1)

    def sample(self, n: int, *, random_state: int | torch.Generator | None = None) -> Tensor:
        """Samples of (5.12), periodic coordinates wrapped to ``[0, r)``.

        Parameters
        ----------
        n : int
            Samples per model.
        random_state : None, int or torch.Generator, default None
            As :meth:`torch_tpgmm.GMM.sample`.

        Returns
        -------
        Tensor (*b, n, D)
        """
        return self.wrap(super().sample(n, random_state=random_state))

    def as_distribution(self):
        raise NotImplementedError("a wrapped GMM has no torch.distributions equivalent; use log_prob")

    # ------------------------------------------------------------------ EM
    def fit(self, X: Tensor, *, lengths: Sequence[int] | None = None, distributed: bool = False) -> "WrappedGMM":
        """EM for (5.12), vectorised over the lattice (5.3.2).

        The template and recorded attributes of :meth:`torch_tpgmm.GMM.fit` (``data_range_`` is
        unbounded in the periodic dimensions). The initial responsibilities (k-bins in data order,
        k-means or random) are turned into parameters by an ordinary M-step on the wrapped data.

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Data (wrapped on input).
        lengths : sequence of int, optional
            Demonstration lengths for ``init="kbins"``.
        distributed : bool, default False
            X is this rank's shard, the statistics are all-reduced (as :meth:`torch_tpgmm.GMM.fit`).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X`` or ``lengths`` on bad data.
        """
        if distributed is not False:
            from .streaming import fit_chunks
            return fit_chunks(self, [(X, lengths)], distributed=distributed, cache=True)
        X = check_data(X, self.n_features, self.batch_shape, min_points=self.n_components)
        X = self.wrap(X)
        lengths = check_lengths(lengths, X.shape[-2])
        periodic = self._periods(X) > 0
        rng = data_range(X)
        inf = torch.tensor(math.inf, dtype=X.dtype, device=X.device)
        rng = torch.where(periodic, torch.stack([-inf, inf]).unsqueeze(-1), rng)  # periodic inputs never extrapolate
        return self._fit_em((X, lengths), X, input_range=rng)

    def _em_prepare(self, data):
        X, lengths = data
        N, D = X.shape[-2], X.shape[-1]
        Xr = (X.unsqueeze(-2) - lattice(self._periods(X), self.n_offsets)).reshape(*X.shape[:-2], N * self.n_lattice, D)
        generators = initialisers.member_generators(self.random_state, self.batch_shape.numel()) \
            if self.batch_shape else None
        return X, lengths, Xr, generators  # Xr: the replicated data; every member's generator (as GMM)

    # the loop's parameters are kept in the module's stored form (logits, wrapped means,
    # unconstrained factors), as the module would hold them after each M-step
    def _stored(self, X, lw, mu, L):
        # log_weights from em_m_step are normalised by N M instead of N: a constant shift,
        # irrelevant for the softmax-parameterised priors.
        return lw, wrap(mu, self._periods(X)), G.unconstrained_from_cholesky(L)

    def _em_initial(self, state, generator):
        X, lengths, _, generators = state
        # each member of a batch starts as its fit alone would (its own generator for an int random_state)
        R = initialisers.member_responsibilities(self.init, X, self.n_components, lengths=lengths,
                                                 generators=generators, random_state=generator)
        return self._stored(X, *em_m_step(X, R, self.reg_covar, self.covariance_type))

    def _em_current(self, state):
        kw = dict(dtype=state[0].dtype, device=state[0].device)
        return self.logits.detach().to(**kw), self.means.detach().to(**kw), self.raw_scale_tril.detach().to(**kw)

    def _em_e_step(self, state, params):
        X = state[0]
        logits, mu, raw = params
        lp = self._lattice_log_prob(X, torch.log_softmax(logits, -1), mu, G.cholesky_from_unconstrained(raw))
        ll_n = torch.logsumexp(lp.flatten(-2), -1)  # (*b, N)
        return ll_n.mean(-1), (lp, ll_n)

    def _em_m_step(self, state, stats):
        X, _, Xr, _ = state
        lp, ll_n = stats
        N, K = X.shape[-2], self.n_components
        resp = (lp - ll_n[..., None, None]).exp().reshape(*X.shape[:-2], N * self.n_lattice, K)
        return self._stored(X, *em_m_step(Xr, resp, self.reg_covar, self.covariance_type))

    def _em_store(self, state, params) -> None:
        for p, v in zip((self.logits, self.means, self.raw_scale_tril), params):
            p.copy_(v)

    # ------------------------------------------------------------------ wrapped GMR
    def regress(
        self,
        x_in: Tensor,
        input_dims: Sequence[int],
        output_dims: Sequence[int],
        *,
        covariance: str = "moment_matching",
        return_weights: bool = False,
    ):
        """Wrapped GMR (5.13).

        The lattice runs over the periodic *input* dimensions; periodic inputs are wrapped to
        ``[0, r)`` first, so the result is continuous and periodic in them. Differentiable w.r.t.
        ``x_in`` and every parameter; a non-periodic input outside the training range warns
        (:class:`~torch_tpgmm.exceptions.ExtrapolationWarning`).

        Parameters
        ----------
        x_in : Tensor (T, Di) or (*b, T, Di)
        input_dims, output_dims : sequence of int
            Disjoint feature indices.
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
            The output covariance estimator (:meth:`torch_tpgmm.GMM.regress`).
        return_weights : bool, default False
            Also return ``h`` (the lattice summed out).

        Returns
        -------
        mean : Tensor (*b, T, Do)
        covariance : Tensor (*b, T, Do, Do)
        h : Tensor (*b, T, K)
            Only with ``return_weights``.

        Raises
        ------
        ValueError
            Naming ``x_in``, the dims or ``covariance``.
        """
        self._check_fitted("regress")
        check_covariance(covariance)
        D = self.n_features
        i, o = G.split_dims(input_dims, output_dims, D)
        x_in = check_x_in(x_in, len(i), dtype=self.dtype)
        check_extrapolation(x_in, getattr(self, "data_range_", None), i, "WrappedGMM.regress")
        p_in = self._periods(self.means)[i]
        u_in = [self.n_offsets[j] for j in i]
        v = lattice(p_in, u_in)  # (M_I, Di)
        x = wrap(x_in, p_in)
        # mixture dims (*b, 1, 1, K, ...) against queries (..., T, M_I, Di)
        cm = conditional_mixture(
            None,
            self.means[..., None, None, :, :],
            self.covariances[..., None, None, :, :, :],
            i,
            o,
            log_weights=self.log_weights[..., None, None, :],
        )
        xv = x.unsqueeze(-2) - v  # (..., T, M_I, Di)
        logits = cm.responsibilities(xv)  # (..., T, M_I, K)
        shape = logits.shape
        h = torch.softmax(logits.flatten(-2), -1).reshape(shape)  # joint over (m, i)
        mu_k = cm.component_means(xv)  # (..., T, M_I, K, Do)
        # (5.13): one mixture over the pairs (m, i), summarised as in (2.30)-(2.31)
        cond_cov = cm.covariance.expand(*cm.covariance.shape[:-4], len(v), *cm.covariance.shape[-3:])
        mean, cov = combine(h.flatten(-2), mu_k.flatten(-3, -2), cond_cov.flatten(-4, -3), covariance)
        if return_weights:
            return mean, cov, h.sum(-2)
        return mean, cov

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        return super().extra_repr() + f", periods={list(self.periods)}, n_offsets={list(self.n_offsets)}"
