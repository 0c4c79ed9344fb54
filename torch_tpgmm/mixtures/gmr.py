"""Gaussian mixture regression (2.29)-(2.31), (3.8)-(3.9).

Given a mixture ``sum_i pi_i N(mu_i, Sigma_i)`` over ``[x_I, x_O]``, GMR returns the
conditional ``p(x_O | x_I)`` summarised by one Gaussian ``N(mu_hat, Sigma_hat)``:

- weights ``h_i(x_I) = pi_i N(x_I | mu_i^I, Sigma_i^I) / sum_k pi_k N(x_I | mu_k^I, Sigma_k^I)``
  (computed by ``softmax`` of log-densities);
- per-component conditionals ``mu_i^O + Sigma_i^OI (Sigma_i^I)^{-1} (x_I - mu_i^I)`` and
  ``Sigma_i^O - Sigma_i^OI (Sigma_i^I)^{-1} Sigma_i^IO`` (2.30), App. B;
- ``mu_hat = sum_i h_i mu_i^{O|I}`` (2.30) and, by ``covariance_type``:
  ``"moment"`` (default) exact moment matching, the law of total covariance
  ``sum_i h_i (Sigma_i^{O|I} + mu_i mu_i^T) - mu_hat mu_hat^T``;
  ``"weighted"`` ``sum_i h_i Sigma_i^{O|I}`` (the thesis's (4.8) form);
  ``"weighted_squared"`` ``sum_i h_i^2 Sigma_i^{O|I}`` (the thesis's (2.31) form).

Everything is batched: mixture parameters carry leading dims ``*B``, queries ``*Q``, and
the two broadcast to ``*S``. With ``*B = (T,)`` and ``x_in (T, Di)`` this is the per-time-step
GMR of TP-GMM; with ``*B = ()`` and ``x_in (T, Di)`` plain GMR of one model.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from ..core import gaussian as G
from ..core.validation import check_tensor

COVARIANCE_TYPES = ("moment", "weighted", "weighted_squared")

__all__ = ["regress", "combine", "ConditionalMixture", "conditional_mixture", "COVARIANCE_TYPES"]


@dataclass
class ConditionalMixture:
    """The parts of GMR that do not depend on the query (precomputed once per model).

    Shapes, with ``*B`` the mixture's batch dims:
    log_weights (*B, K); mean_in (*B, K, Di); scale_tril_in (*B, K, Di, Di);
    mean_out (*B, K, Do); gain (*B, K, Do, Di) = Sigma^OI (Sigma^I)^{-1};
    covariance (*B, K, Do, Do) = Sigma^O - Sigma^OI (Sigma^I)^{-1} Sigma^IO.
    """

    log_weights: Tensor
    mean_in: Tensor
    scale_tril_in: Tensor
    mean_out: Tensor
    gain: Tensor
    covariance: Tensor

    def responsibilities(self, x_in: Tensor) -> Tensor:
        """``log h_i(x_I)`` (before normalisation), x_in (*Q, Di) -> (*S, K)."""
        lp = G.log_prob(x_in.unsqueeze(-2), self.mean_in, self.scale_tril_in)
        return self.log_weights + lp

    def mean(self, x_in: Tensor) -> Tensor:
        """Conditional mean only (2.30), ``sum_i h_i(x_I) mu_i^{O|I}(x_I)``: x_in (*Q, Di) ->
        (*S, Do). For long batched rollouts through a robot, where the (*S, K, Do, Do)
        moment-matching sum of :meth:`__call__` would dominate the cost."""
        h = G.softmax(self.responsibilities(x_in), dim=-1)  # (*S, K)
        return (h.unsqueeze(-1) * self.component_means(x_in)).sum(-2)

    def __call__(
        self, x_in: Tensor, covariance_type: str = "moment", return_weights: bool = False
    ):
        if (self.log_weights.dim() == 1 and self.mean_in.dim() == 2 and self.covariance.dim() == 3
                and self.scale_tril_in.dim() == 3 and x_in.dim() == 2):
            return self._call_gemm(x_in, covariance_type, return_weights)
        h = G.softmax(self.responsibilities(x_in), dim=-1)  # (*S, K)
        mean, cov = self.summarise(h, x_in, covariance_type)
        if return_weights:
            return mean, cov, h
        return mean, cov

    def component_means(self, x_in: Tensor) -> Tensor:
        """Per-component conditional means (2.30) ``mu_i^O + Sigma_i^OI (Sigma_i^I)^{-1} (x_I - mu_i^I)``.

        x_in (*Q, Di) -> (*S, K, Do).
        """
        diff = (x_in.unsqueeze(-2) - self.mean_in).unsqueeze(-1)  # (*S, K, Di, 1)
        return self.mean_out + (self.gain @ diff).squeeze(-1)

    def summarise(self, h: Tensor, x_in: Tensor, covariance_type: str = "moment") -> tuple[Tensor, Tensor]:
        """One Gaussian from the conditionals weighted by ``h (*S, K)`` (any weights, e.g. an
        HMM's forward variable (2.32)-(2.33)): :func:`combine` of :meth:`component_means`
        and the conditional covariances. -> mean (*S, Do), covariance (*S, Do, Do).
        """
        return combine(h, self.component_means(x_in), self.covariance, covariance_type)


    def _call_gemm(self, x_in: Tensor, covariance_type: str, return_weights: bool):
        """GMR of one mixture (no batch dims) at many queries x_in (Q, Di), by GEMMs.

        Works in a query-last layout (the Q queries are the contiguous innermost dimension,
        so every element-wise step vectorises and every sum over components runs over a
        leading dimension). The input marginals come from whitening all queries against
        all components in one product (``y = W^T (x - mu_I)``, ``W = L^{-T}``); the
        per-component conditional means ``mu_k(x) = c_k + G_k x`` (2.30) from a second;
        the moment matching works on deviations from the mean (law of total covariance).
        """
        K, Di = self.mean_in.shape
        Do = self.mean_out.shape[-1]
        dtype, dev = x_in.dtype, x_in.device
        xT = x_in.t()  # (Di, Q)
        if Di == 1:  # scalar input (time): whitening is a scaling
            inv_sigma = self.scale_tril_in.reshape(K, 1).reciprocal()
            r = torch.addcmul(-self.mean_in * inv_sigma, xT, inv_sigma).square_()  # ((x - mu) / sigma)^2, (K, Q)
            half_logdet = -inv_sigma.log().squeeze(-1)
            c = self.mean_out - self.gain[..., 0] * self.mean_in  # (K, Do)
        else:
            half_logdet = G.half_log_det(self.scale_tril_in)
            c = self.mean_out - (self.gain @ self.mean_in.unsqueeze(-1)).squeeze(-1)  # (K, Do)
            eye = torch.eye(Di, dtype=dtype, device=dev)
            W = torch.linalg.solve_triangular(self.scale_tril_in, eye.expand_as(self.scale_tril_in), upper=False)
            offset = (W @ self.mean_in.unsqueeze(-1)).reshape(K * Di, 1)
            y = torch.addmm(-offset, W.reshape(K * Di, Di), xT).square_()  # (K Di, Q)
            r = y.view(K, Di, -1).sum(1)
        const = (self.log_weights - half_logdet).unsqueeze(-1)  # (K, 1); 2 pi cancels in h
        logits = torch.add(const, r, alpha=-0.5)  # (K, Q)
        # exponents floored 700 below the max (see gaussian.logsumexp), then one softmax
        h = torch.softmax(torch.maximum(logits, logits.amax(0) - 700.0), 0)  # (K, Q)
        mu_k = torch.addmm(c.reshape(K * Do, 1), self.gain.reshape(K * Do, Di), xT).view(K, Do, -1)  # (K, Do, Q)
        mean = (h.unsqueeze(1) * mu_k).sum(0)  # (Do, Q)
        cov_t = self.covariance.reshape(K, Do * Do).t()  # (Do*Do, K), symmetric blocks
        if covariance_type == "moment":
            s = (mu_k - mean) * h.sqrt().unsqueeze(1)  # sqrt(h_k) (mu_k - mean): exactly symmetric outer products
            second = (s.unsqueeze(2) * s.unsqueeze(1)).sum(0)  # (Do, Do, Q)
            cov = torch.addmm(second.view(Do * Do, -1), cov_t, h)
        elif covariance_type == "weighted":
            cov = cov_t @ h
        elif covariance_type == "weighted_squared":
            cov = cov_t @ (h * h)
        else:
            raise ValueError(f"covariance_type: expected one of {COVARIANCE_TYPES}, got {covariance_type!r}")
        cov = cov.t().reshape(-1, Do, Do)
        if return_weights:
            return mean.t(), cov, h.t()
        return mean.t(), cov


def combine(h: Tensor, means: Tensor, covariances: Tensor, covariance_type: str = "moment") -> tuple[Tensor, Tensor]:
    """Summarise a conditional mixture by one Gaussian (2.30)-(2.31).

    h (*S, K) weights, means (*S, K, Do), covariances (*S, K, Do, Do) (broadcastable)
    -> mean (*S, Do), covariance (*S, Do, Do); ``covariance_type`` as in the module docstring.
    """
    mean = (h.unsqueeze(-1) * means).sum(-2)
    if covariance_type == "moment":
        dev = means - mean.unsqueeze(-2)
        cov = (h[..., None, None] * (covariances + dev.unsqueeze(-1) * dev.unsqueeze(-2))).sum(-3)
    elif covariance_type == "weighted":
        cov = (h[..., None, None] * covariances).sum(-3)
    elif covariance_type == "weighted_squared":
        cov = (h.pow(2)[..., None, None] * covariances).sum(-3)
    else:
        raise ValueError(f"covariance_type: expected one of {COVARIANCE_TYPES}, got {covariance_type!r}")
    return mean, G.symmetrize(cov)


def conditional_mixture(
    weights: Tensor,
    means: Tensor,
    covariances: Tensor,
    input_dims: Sequence[int],
    output_dims: Sequence[int],
    log_weights: Tensor | None = None,
) -> ConditionalMixture:
    """Precompute the query-independent parts of GMR.

    weights (*B, K), means (*B, K, D), covariances (*B, K, D, D). ``log_weights`` may be
    given instead of ``weights`` (pass ``weights=None``) for exactness in log space.
    """
    D = means.shape[-1]
    i, o = G.split_dims(input_dims, output_dims, D)
    if covariances.shape[-2:] != (D, D):
        raise ValueError(f"covariances: expected (..., K, {D}, {D}), got {tuple(covariances.shape)}")
    if log_weights is None:
        if weights is None:
            raise ValueError("weights: give weights or log_weights")
        log_weights = weights.log()
    si, so = _as_slice(i), _as_slice(o)  # views instead of gathers for contiguous ranges
    S_ii = _block(covariances, si, si)
    S_oi = _block(covariances, so, si)
    S_oo = _block(covariances, so, so)
    if len(i) == 1:  # scalar input (e.g. time): the Cholesky factor is a square root
        if not bool((S_ii > 0).all()):
            raise ValueError("covariances[input_dims, input_dims]: not positive")
        L_ii = S_ii.sqrt()
        gain_t = S_oi.transpose(-1, -2) / S_ii
        v = S_oi / L_ii
        cond_cov = S_oo - v @ v.transpose(-1, -2)  # v v^T: exactly symmetric
    else:
        L_ii = G.cholesky(S_ii, "covariances[input_dims, input_dims]")
        gain_t = torch.cholesky_solve(S_oi.transpose(-1, -2), L_ii)  # (*B, K, Di, Do)
        cond_cov = G.symmetrize(S_oo - S_oi @ gain_t)
    return ConditionalMixture(
        log_weights=log_weights,
        mean_in=means[..., si],
        scale_tril_in=L_ii,
        mean_out=means[..., so],
        gain=gain_t.transpose(-1, -2),
        covariance=cond_cov,
    )


def _block(cov: Tensor, rows, cols) -> Tensor:
    """``cov[..., rows, cols]`` as a block (not the paired gather advanced indexing does)."""
    if isinstance(rows, slice) and isinstance(cols, slice):
        return cov[..., rows, cols]
    return cov[..., rows, :][..., :, cols]


def _as_slice(dims: list[int]):
    """A slice when ``dims`` is a contiguous increasing range, else the list (a gather)."""
    if dims == list(range(dims[0], dims[0] + len(dims))):
        return slice(dims[0], dims[0] + len(dims))
    return dims


def regress(
    weights: Tensor,
    means: Tensor,
    covariances: Tensor,
    x_in: Tensor,
    input_dims: Sequence[int],
    output_dims: Sequence[int],
    covariance_type: str = "moment",
    return_weights: bool = False,
):
    """GMR (2.29)-(2.31), (3.9): ``p(x_O | x_I)`` as ``(mean (*S, Do), covariance (*S, Do, Do))``.

    weights (*B, K), means (*B, K, D), covariances (*B, K, D, D), x_in (*Q, Di); ``*S`` is
    ``*B`` broadcast with ``*Q``. With ``return_weights`` also the GMR weights ``h (*S, K)``.
    Differentiable w.r.t. ``x_in`` and every parameter.
    """
    if covariance_type not in COVARIANCE_TYPES:
        raise ValueError(f"covariance_type: expected one of {COVARIANCE_TYPES}, got {covariance_type!r}")
    x_in = check_tensor(x_in, "x_in")
    means = check_tensor(means, "means")
    covariances = check_tensor(covariances, "covariances")
    weights = check_tensor(weights, "weights")
    if bool((weights < 0).any()) or (weights.numel() and not bool((weights > 0).any(-1).all())):
        raise ValueError("weights: must be >= 0 with at least one positive weight per mixture")
    if not G.records_autograd(weights, means, covariances, x_in):
        # nothing to differentiate: inference mode (less dispatch per operation), normal tensors out
        with torch.inference_mode():
            out = _regress(weights, means, covariances, x_in, input_dims, output_dims, covariance_type,
                           return_weights)
        return tuple(t.clone() for t in out)
    return _regress(weights, means, covariances, x_in, input_dims, output_dims, covariance_type, return_weights)


def _regress(weights, means, covariances, x_in, input_dims, output_dims, covariance_type, return_weights):
    if not bool(torch.isfinite(x_in).all()):
        raise ValueError("x_in: contains NaN or Inf")
    cm = conditional_mixture(weights, means, covariances, input_dims, output_dims)
    if x_in.shape[-1] != cm.mean_in.shape[-1]:
        raise ValueError(
            f"x_in: last dimension {x_in.shape[-1]} != len(input_dims)={cm.mean_in.shape[-1]}"
        )
    return cm(x_in, covariance_type=covariance_type, return_weights=return_weights)
