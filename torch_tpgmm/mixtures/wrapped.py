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
moment-matched over the ``(m, i)`` mixture (same options as :func:`torch_tpgmm.mixtures.gmr.regress`).

Shapes: ``*b`` batch dims of independent models, ``N`` datapoints, ``K`` components, ``D``
features, ``M`` lattice points.
"""
from __future__ import annotations

import itertools
import math
from typing import Sequence

import torch
from torch import Tensor

from ..core import gaussian as G
from .gmm import GMM, em_m_step
from .gmr import COVARIANCE_TYPES, combine, conditional_mixture
from .em import MAX_ITER, N_ITER_NO_CHANGE, check_em_options, fit_em, record_fit
from ..core.validation import check_data, check_positive_int, check_tensor, check_x_in, check_lengths

__all__ = ["WrappedGMM", "lattice", "wrap"]


def lattice(periods: Tensor, n_offsets: Sequence[int]) -> Tensor:
    """Offsets ``v_m`` of (5.12): periods (D,), n_offsets u (D,) -> (M, D), ``M = prod (1 + 2 u_j)``
    (``u_j`` is ignored, i.e. 0, where ``periods[j] == 0``). The zero offset comes first."""
    axes = []
    for r, u in zip(periods.tolist(), n_offsets):
        u = int(u) if r > 0 else 0
        axes.append([0] + [k for j in range(1, u + 1) for k in (-j, j)])
    grid = torch.tensor(list(itertools.product(*axes)), dtype=periods.dtype, device=periods.device)
    return grid.reshape(-1, len(axes)) * periods


def wrap(X: Tensor, periods: Tensor) -> Tensor:
    """Wrap the periodic coordinates (``periods > 0``) of ``X (..., D)`` into ``[0, r_j)``."""
    periodic = periods > 0
    if not bool(periodic.any()):
        return X
    r = torch.where(periodic, periods, torch.ones_like(periods))
    return torch.where(periodic, torch.remainder(X, r), X)


class WrappedGMM(GMM):
    """Wrapped GMM (5.12) with EM and wrapped GMR (5.13).

    Args:
        n_components: K.
        n_features: D.
        periods: (D,) period ``r_j`` of each dimension, 0 for a non-periodic one.
        n_offsets: ``u_j`` (int for every periodic dimension, or a (D,) sequence): the
            lattice spans ``u_j`` periods on each side. 1 is enough when every standard
            deviation is well below the period (the thesis's remark).
        batch_shape, dtype, device: as :class:`torch_tpgmm.GMM`.

    Parameters are stored as in :class:`~torch_tpgmm.GMM` (``logits``, ``means``,
    unconstrained Cholesky factors), so ``refine`` (gradient ascent on the wrapped
    likelihood) and ``state_dict`` work unchanged; ``periods`` and ``n_offsets`` travel
    with the weights.
    """

    _config_keys = ("n_components", "n_features", "periods_list", "n_offsets", "batch_shape")

    def __init__(
        self,
        n_components: int,
        n_features: int,
        periods: Sequence[float] | Tensor,
        n_offsets: int | Sequence[int] = 1,
        batch_shape: Sequence[int] = (),
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ):
        super().__init__(n_components, n_features, batch_shape=batch_shape, dtype=dtype, device=device)
        periods = torch.as_tensor(periods, dtype=torch.float64).reshape(-1)  # validated in float64
        if periods.shape != (self.n_features,):
            raise ValueError(f"periods: expected {self.n_features} values, got {tuple(periods.shape)}")
        if not bool(torch.isfinite(periods).all()) or bool((periods < 0).any()):
            raise ValueError("periods: must be finite and >= 0 (0 = not periodic)")
        if isinstance(n_offsets, int) or (torch.is_tensor(n_offsets) and n_offsets.dim() == 0):
            n_offsets = [int(n_offsets)] * self.n_features
        n_offsets = [check_positive_int(int(u), "n_offsets", allow_zero=True) for u in n_offsets]
        if len(n_offsets) != self.n_features:
            raise ValueError(f"n_offsets: expected {self.n_features} values, got {len(n_offsets)}")
        self.n_offsets = [u if p > 0 else 0 for u, p in zip(n_offsets, periods.tolist())]
        # kept as Python floats so that a change of dtype never rounds the period
        self.period_values = [float(p) for p in periods.tolist()]

    @property
    def periods_list(self) -> list:
        """The periods as Python floats (the constructor's ``periods``, saved with the weights)."""
        return list(self.period_values)

    @classmethod
    def _from_config(cls, config: dict, dtype):
        config = dict(config)
        return cls(periods=config.pop("periods_list"), **config, dtype=dtype)

    @property
    def periods(self) -> Tensor:
        """(D,) periods ``r_j`` (0 = not periodic), in the parameters' dtype and device."""
        return torch.tensor(self.period_values, dtype=self.means.dtype, device=self.means.device)

    @property
    def offsets(self) -> Tensor:
        """(M, D) lattice offsets ``v_m`` of (5.12)."""
        return lattice(self.periods, self.n_offsets)

    @property
    def n_lattice(self) -> int:
        """M, the number of lattice points."""
        return math.prod(1 + 2 * u for u in self.n_offsets)

    def wrap(self, X: Tensor) -> Tensor:
        """Periodic coordinates of ``X (..., D)`` wrapped into ``[0, r_j)``."""
        return wrap(X, self.periods)

    # ------------------------------------------------------------------ densities
    def lattice_log_prob(self, X: Tensor) -> Tensor:
        """``log pi_i + log N(xi_n - v_m | mu_i, Sigma_i)``: X (*b, N, D) -> (*b, N, M, K)."""
        self._check_fitted("log_prob")
        return self._lattice_log_prob(X, self.log_weights, self.means, self.scale_tril)

    def _lattice_log_prob(self, X: Tensor, log_weights: Tensor, means: Tensor, scale_tril: Tensor) -> Tensor:
        N, D, M = X.shape[-2], X.shape[-1], self.n_lattice
        Xr = (X.unsqueeze(-2) - self.offsets).reshape(*X.shape[:-2], N * M, D)
        lp = G.component_log_prob(Xr, means, scale_tril)  # (*b, N M, K)
        return log_weights.unsqueeze(-2).unsqueeze(-2) + lp.reshape(*X.shape[:-2], N, M, -1)

    def component_log_prob(self, X: Tensor) -> Tensor:
        """``log pi_i + log sum_m N(xi_n - v_m | mu_i, Sigma_i)`` (5.12): X (*b, N, D) -> (*b, N, K)."""
        return torch.logsumexp(self.lattice_log_prob(self.wrap(X)), -2)

    def predict_proba(self, X: Tensor) -> Tensor:
        """Responsibilities of the components (lattice summed out): (*b, N, K)."""
        X = self._check(X)
        return torch.softmax(self.component_log_prob(X), -1)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Samples of (5.12), periodic coordinates wrapped to ``[0, r)``: (*b, n, D)."""
        return self.wrap(super().sample(n, generator))

    def as_distribution(self):
        raise NotImplementedError("a wrapped GMM has no torch.distributions equivalent; use log_prob")

    # ------------------------------------------------------------------ EM
    def fit(
        self,
        X: Tensor,
        *,
        init: str = "kbins",
        max_iter: int = MAX_ITER,
        tol: float = 1e-6,
        reg_covar: float = 1e-6,
        lengths: Sequence[int] | None = None,
        covariance_type: str = "full",
        seed: int | None = None,
        progress: bool = False,
        n_init: int = 1,
        n_iter_no_change: int = N_ITER_NO_CHANGE,
    ) -> "WrappedGMM":
        """EM for (5.12), vectorised over the lattice. X (*b, N, D); returns ``self``.

        Same arguments, stopping rule, best-iterate rule and recorded attributes as
        :meth:`torch_tpgmm.GMM.fit` (``n_iter_``, ``converged_``, ``log_likelihood_history_``,
        ``best_log_likelihood_``, ``lower_bound_``). The initial responsibilities (k-bins in
        data order, k-means or random) are turned into parameters by an ordinary M-step on
        the wrapped data.
        """
        X = check_tensor(X, "X")
        max_iter, tol, reg_covar, n_iter_no_change, n_init = check_em_options(
            max_iter, tol, reg_covar, n_iter_no_change, n_init)
        if covariance_type not in ("full", "diag"):
            raise ValueError(f"covariance_type: expected 'full' or 'diag', got {covariance_type!r}")
        if X.dtype != self.dtype or X.device != self.means.device:
            self.to(dtype=X.dtype, device=X.device)
        X = self.wrap(check_data(X, self.n_features, self.batch_shape, dtype=self.dtype, device=self.means.device,
                                 min_points=self.n_components))
        N, D, K, M = X.shape[-2], X.shape[-1], self.n_components, self.n_lattice
        lengths = check_lengths(lengths, N)
        generator = torch.Generator().manual_seed(seed) if seed is not None else None
        self.reg_covar_ = float(reg_covar)
        Xr = (X.unsqueeze(-2) - self.offsets).reshape(*X.shape[:-2], N * M, D)  # replicated data

        # the loop's parameters are kept in the module's stored form (logits, wrapped
        # means, unconstrained factors), as the module would hold them after each M-step
        def stored(lw, mu, L):
            # log_weights from em_m_step are normalised by N M instead of N: a constant shift,
            # irrelevant for the softmax-parameterised priors.
            return lw, self.wrap(mu), G.unconstrained_from_cholesky(L)

        def initial():
            if init == "none":
                return self.logits.detach(), self.means.detach(), self.raw_scale_tril.detach()
            R = self._initial_responsibilities(X, init, lengths, generator)
            return stored(*em_m_step(X, R, reg_covar, covariance_type))

        def e_step(params):
            logits, mu, raw = params
            lp = self._lattice_log_prob(X, torch.log_softmax(logits, -1), mu, G.cholesky_from_unconstrained(raw))
            ll_n = torch.logsumexp(lp.flatten(-2), -1)  # (*b, N)
            return ll_n.mean(-1), (lp, ll_n)

        def m_step(state):
            lp, ll_n = state
            resp = (lp - ll_n[..., None, None]).exp().reshape(*X.shape[:-2], N * M, K)
            return stored(*em_m_step(Xr, resp, reg_covar, covariance_type))

        result = fit_em(initial, e_step, m_step, n_init=n_init, batch_shape=self.batch_shape, progress=progress,
                        desc="wrapped EM", max_iter=max_iter, tol=tol, n_iter_no_change=n_iter_no_change)
        with torch.no_grad():
            for p, v in zip((self.logits, self.means, self.raw_scale_tril), result.params):
                p.copy_(v)
        self._mark_fitted()
        record_fit(self, result, max_iter, tol, n_iter_no_change)
        return self

    # ------------------------------------------------------------------ wrapped GMR
    def regress(
        self,
        x_in: Tensor,
        input_dims: Sequence[int],
        output_dims: Sequence[int],
        covariance_type: str = "moment",
        return_weights: bool = False,
    ):
        """Wrapped GMR (5.13): x_in (T, Di) or (*b, T, Di) -> mean (*b, T, Do), covariance (*b, T, Do, Do).

        The lattice runs over the periodic *input* dimensions; periodic inputs are wrapped
        to ``[0, r)`` first, so the result is continuous and periodic in them. With
        ``return_weights`` also ``h (*b, T, K)`` (the lattice summed out). Differentiable
        w.r.t. ``x_in`` and every parameter.
        """
        self._check_fitted("regress")
        if covariance_type not in COVARIANCE_TYPES:
            raise ValueError(f"covariance_type: expected one of {COVARIANCE_TYPES}, got {covariance_type!r}")
        D = self.n_features
        i = G.as_index(input_dims, D, "input_dims")
        o = G.as_index(output_dims, D, "output_dims")
        x_in = check_x_in(x_in, len(i), dtype=self.dtype)
        p_in = self.periods[i]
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
        mean, cov = combine(h.flatten(-2), mu_k.flatten(-3, -2), cond_cov.flatten(-4, -3), covariance_type)
        if return_weights:
            return mean, cov, h.sum(-2)
        return mean, cov

    def extra_repr(self) -> str:
        return super().extra_repr() + f", periods={self.period_values}, n_offsets={self.n_offsets}"
