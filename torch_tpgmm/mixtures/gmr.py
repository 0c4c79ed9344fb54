"""Gaussian mixture regression (2.29)-(2.31), (3.8)-(3.9).

Given a mixture ``sum_i pi_i N(mu_i, Sigma_i)`` over ``[x_I, x_O]``, GMR returns the
conditional ``p(x_O | x_I)`` summarised by one Gaussian ``N(mu_hat, Sigma_hat)``:

- weights ``h_i(x_I) = pi_i N(x_I | mu_i^I, Sigma_i^I) / sum_k pi_k N(x_I | mu_k^I, Sigma_k^I)``
  (computed by ``softmax`` of log-densities);
- per-component conditionals ``mu_i^O + Sigma_i^OI (Sigma_i^I)^{-1} (x_I - mu_i^I)`` and
  ``Sigma_i^O - Sigma_i^OI (Sigma_i^I)^{-1} Sigma_i^IO`` (2.30), App. B;
- ``mu_hat = sum_i h_i mu_i^{O|I}`` (2.30) and the output covariance by the estimator
  ``covariance`` (:data:`GMR_COVARIANCES`, the same argument of every ``regress`` in the library):
  ``"moment_matching"`` (default) exact moment matching, the law of total covariance
  ``sum_i h_i (Sigma_i^{O|I} + mu_i mu_i^T) - mu_hat mu_hat^T``;
  ``"weighted"`` ``sum_i h_i Sigma_i^{O|I}`` (the thesis's (4.8) form);
  ``"weighted_squared"`` ``sum_i h_i^2 Sigma_i^{O|I}`` (the thesis's (2.31) form).

Extrapolation (:func:`check_extrapolation`): a fitted model records the range of its training
data per feature (``data_range_``); a ``regress`` query outside it, widened on each side by
:data:`EXTRAPOLATION_MARGIN` (10 %) of its width, warns once per call with an
:class:`~torch_tpgmm.exceptions.ExtrapolationWarning` naming the input dimensions; a model built by
``from_parameters`` has no range and never warns.

Memo: :func:`regress` without autograd keeps the query-independent terms of (2.30) of the last
:data:`MEMO_SIZE` mixtures without batch dims (up to :data:`MEMO_MAX_NUMEL` covariance entries),
with copies of their parameters, and reuses them while the parameters it is given equal those
copies (``torch.equal``: values compared, so any change, in place or through ``.data`` or NumPy,
rebuilds them). GMR at a fixed model (a controller querying it at every step) then costs the
query-dependent part only.

Everything is batched: mixture parameters carry leading dims ``*B``, queries ``*Q``, and
the two broadcast to ``*S``. With ``*B = (T,)`` and ``x_in (T, Di)`` this is the per-time-step
GMR of TP-GMM; with ``*B = ()`` and ``x_in (T, Di)`` plain GMR of one model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

import warnings

from ..core import gaussian as G
from ..core.validation import check_choice, check_finite, check_tensor, max_abs, outside_stacklevel
from ..exceptions import ExtrapolationWarning

#: the output-covariance estimators of GMR (module docstring): the ``covariance`` argument of every ``regress``
GMR_COVARIANCES = ("moment_matching", "weighted", "weighted_squared")
#: a query further than this fraction of the training range outside it (per input dimension) extrapolates
EXTRAPOLATION_MARGIN = 0.1

__all__ = ["regress", "combine", "ConditionalMixture", "conditional_mixture", "GMR_COVARIANCES", "check_covariance",
           "EXTRAPOLATION_MARGIN", "check_extrapolation"]


def check_covariance(covariance) -> str:
    """Validate the ``covariance`` argument of a ``regress`` (the GMR output-covariance estimator).

    Parameters
    ----------
    covariance : str
        One of :data:`GMR_COVARIANCES`.

    Returns
    -------
    str

    Raises
    ------
    ValueError
        Naming ``covariance`` for anything else.
    """
    return check_choice(covariance, "covariance", GMR_COVARIANCES)


def check_extrapolation(x_in: Tensor, data_range: Tensor | None, input_dims, who: str) -> None:
    """Warn once if a query leaves the input range seen in fit.

    A query entry ``x`` of dimension ``d`` is outside when ``x < min_d - m w_d`` or
    ``x > max_d + m w_d`` with ``w_d = max_d - min_d`` and ``m =`` :data:`EXTRAPOLATION_MARGIN`. A
    query with NaN or Inf is not judged here: the caller's validation refuses it.

    Parameters
    ----------
    x_in : Tensor (*Q, Di)
        The query.
    data_range : Tensor (*b, 2, D) or None
        Per feature the training min and max (``data_range_`` of a fitted model); ``None``: nothing
        to check (e.g. ``from_parameters``); ``+-inf`` entries are never outside (e.g. a periodic
        dimension).
    input_dims : sequence of int
        The Di feature indices of ``x_in``.
    who : str
        The method named in the message.

    Warns
    -----
    ExtrapolationWarning
        Naming the input dimensions that leave the range.
    """
    if data_range is None or not bool(torch.isfinite(x_in.detach()).all()):
        return
    idx = list(input_dims)
    lo, hi = data_range[..., 0, idx], data_range[..., 1, idx]  # (*b, Di)
    pad = EXTRAPOLATION_MARGIN * (hi - lo)
    pad = torch.where(torch.isfinite(pad), pad, torch.zeros_like(pad))
    x = x_in.detach()
    if x.dim() >= 2 and lo.dim() >= 1:  # the query's steps sit between the models' batch dims and Di
        lo, hi, pad = lo.unsqueeze(-2), hi.unsqueeze(-2), pad.unsqueeze(-2)
    outside = (x < (lo - pad).to(x.dtype)) | (x > (hi + pad).to(x.dtype))
    if bool(outside.any()):
        dims = [d for k, d in enumerate(idx) if bool(outside[..., k].any())]
        warnings.warn(
            f"{who}: x_in leaves the input range seen in fit in input dimension(s) {dims} (the training "
            f"range widened by {EXTRAPOLATION_MARGIN:.0%} of its width on each side): the result extrapolates "
            "the demonstrations", ExtrapolationWarning, stacklevel=outside_stacklevel())



@dataclass
class ConditionalMixture:
    """The parts of GMR (2.30) that do not depend on the query (precomputed once per model).

    Built by :func:`conditional_mixture`; ``*B`` are the mixture's batch dims, ``*Q`` the query's,
    ``*S`` the two broadcast.

    Attributes
    ----------
    log_weights : Tensor (*B, K)
        ``log pi_i``.
    mean_in : Tensor (*B, K, Di)
        ``mu_i^I``.
    scale_tril_in : Tensor (*B, K, Di, Di)
        Cholesky factor of ``Sigma_i^I``.
    mean_out : Tensor (*B, K, Do)
        ``mu_i^O``.
    gain : Tensor (*B, K, Do, Di)
        ``Sigma_i^OI (Sigma_i^I)^{-1}``.
    covariance : Tensor (*B, K, Do, Do)
        ``Sigma_i^O - Sigma_i^OI (Sigma_i^I)^{-1} Sigma_i^IO``.
    """

    log_weights: Tensor
    mean_in: Tensor
    scale_tril_in: Tensor
    mean_out: Tensor
    gain: Tensor
    covariance: Tensor

    def responsibilities(self, x_in: Tensor) -> Tensor:
        """Unnormalised log GMR weights ``log pi_i + log N(x_I | mu_i^I, Sigma_i^I)`` (2.30).

        Parameters
        ----------
        x_in : Tensor (*Q, Di)

        Returns
        -------
        Tensor (*S, K)
            ``softmax`` over the last dim gives ``h_i(x_I)``.
        """
        lp = G.log_prob(x_in.unsqueeze(-2), self.mean_in, self.scale_tril_in)
        return self.log_weights + lp

    def mean(self, x_in: Tensor) -> Tensor:
        """Conditional mean only (2.30), ``sum_i h_i(x_I) mu_i^{O|I}(x_I)``.

        For long batched rollouts through a robot, where the (*S, K, Do, Do) moment-matching sum of
        :meth:`__call__` would dominate the cost.

        Parameters
        ----------
        x_in : Tensor (*Q, Di)

        Returns
        -------
        Tensor (*S, Do)
        """
        h = G.softmax(self.responsibilities(x_in), dim=-1)  # (*S, K)
        return (h.unsqueeze(-1) * self.component_means(x_in)).sum(-2)

    def __call__(
        self, x_in: Tensor, covariance: str = "moment_matching", return_weights: bool = False
    ):
        """GMR at the queries: mean, covariance (and weights) (2.29)-(2.31).

        One mixture without batch dims and ``x_in (Q, Di)`` take a GEMM path (same numbers).

        Parameters
        ----------
        x_in : Tensor (*Q, Di)
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
            The output covariance estimator (module docstring).
        return_weights : bool, default False
            Also return ``h``.

        Returns
        -------
        mean : Tensor (*S, Do)
        covariance : Tensor (*S, Do, Do)
        h : Tensor (*S, K)
            Only with ``return_weights``.

        Raises
        ------
        ValueError
            Naming ``covariance`` when unknown.
        """
        if (self.log_weights.dim() == 1 and self.mean_in.dim() == 2 and self.covariance.dim() == 3
                and self.scale_tril_in.dim() == 3 and x_in.dim() == 2):
            return self._call_gemm(x_in, covariance, return_weights)
        h = G.softmax(self.responsibilities(x_in), dim=-1)  # (*S, K)
        mean, cov = self.summarise(h, x_in, covariance)
        if return_weights:
            return mean, cov, h
        return mean, cov

    def component_means(self, x_in: Tensor) -> Tensor:
        """Per-component conditional means (2.30) ``mu_i^O + Sigma_i^OI (Sigma_i^I)^{-1} (x_I - mu_i^I)``.

        Parameters
        ----------
        x_in : Tensor (*Q, Di)

        Returns
        -------
        Tensor (*S, K, Do)
        """
        diff = (x_in.unsqueeze(-2) - self.mean_in).unsqueeze(-1)  # (*S, K, Di, 1)
        return self.mean_out + (self.gain @ diff).squeeze(-1)

    def summarise(self, h: Tensor, x_in: Tensor, covariance: str = "moment_matching") -> tuple[Tensor, Tensor]:
        """One Gaussian from the conditionals weighted by ``h`` (any weights, e.g. an HMM's forward
        variable (2.32)-(2.33)): :func:`combine` of :meth:`component_means` and the conditional
        covariances.

        Parameters
        ----------
        h : Tensor (*S, K)
            Weights summing to one.
        x_in : Tensor (*Q, Di)
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"

        Returns
        -------
        mean : Tensor (*S, Do)
        covariance : Tensor (*S, Do, Do)
        """
        return combine(h, self.component_means(x_in), self.covariance, covariance)


    def _gemm_terms(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The query-independent terms of :meth:`_call_gemm` (one mixture, no batch dims).

        Returns
        -------
        W : Tensor (K Di, Di)
            The whitening ``L_k^{-1}`` of the input marginals, stacked (``1 / sigma_k`` when Di = 1).
        offset : Tensor (K Di, 1)
            ``L_k^{-1} mu_k^I``.
        const : Tensor (K, 1)
            ``log pi_k - log |L_k|`` (the ``2 pi`` term cancels in ``h``).
        c : Tensor (K Do, 1)
            ``mu_k^O - G_k mu_k^I``, the intercepts of ``mu_k(x) = c_k + G_k x`` (2.30).
        """
        K, Di = self.mean_in.shape
        Do = self.mean_out.shape[-1]
        if Di == 1:  # scalar input (time): whitening is a scaling
            W = self.scale_tril_in.reshape(K, 1).reciprocal()
            const = self.log_weights.unsqueeze(-1) + W.log()
            c = torch.addcmul(self.mean_out, self.gain[..., 0], self.mean_in, value=-1.0)
            return W, self.mean_in * W, const, c.reshape(K * Do, 1)
        # several inputs: whitening by the inverse factors (triangular solves)
        eye = torch.eye(Di, dtype=self.mean_in.dtype, device=self.mean_in.device)
        W = torch.linalg.solve_triangular(self.scale_tril_in, eye.expand_as(self.scale_tril_in), upper=False)
        const = (self.log_weights - G.half_log_det(self.scale_tril_in)).unsqueeze(-1)
        c = self.mean_out - (self.gain @ self.mean_in.unsqueeze(-1)).squeeze(-1)
        offset = (W @ self.mean_in.unsqueeze(-1)).reshape(K * Di, 1)
        return W.reshape(K * Di, Di), offset, const, c.reshape(K * Do, 1)

    def _call_gemm(self, x_in: Tensor, covariance: str, return_weights: bool, terms=None):
        """GMR of one mixture (no batch dims) at many queries x_in (Q, Di), by GEMMs.

        Works in a query-last layout (the Q queries are the contiguous innermost dimension,
        so every element-wise step vectorises and every sum over components runs over a
        leading dimension). The input marginals come from whitening all queries against
        all components in one product (``y = W^T (x - mu_I)``, ``W = L^{-T}``); the
        per-component conditional means ``mu_k(x) = c_k + G_k x`` (2.30) from a second;
        the moment matching works on deviations from the mean (law of total covariance).
        ``terms``: :meth:`_gemm_terms`, when already computed.
        """
        K, Di = self.mean_in.shape
        Do = self.mean_out.shape[-1]
        W, offset, const, c = self._gemm_terms() if terms is None else terms
        xT = x_in.t()  # (Di, Q)
        if Di == 1:  # scalar input (time): one multiply-add each
            # mu/sigma - x/sigma: the whitened query up to its sign, which the square drops
            z = torch.addcmul(offset, xT, W, value=-1.0)  # (K, Q)
            logits = torch.addcmul(const, z, z, value=-0.5)  # (K, Q)
            mu_k = torch.addcmul(c, self.gain.reshape(K * Do, 1), xT)  # (K Do, Q)
        else:
            y = torch.addmm(-offset, W, xT).square_()  # (K Di, Q)
            logits = torch.add(const, y.view(K, Di, -1).sum(1), alpha=-0.5)  # (K, Q)
            mu_k = torch.addmm(c, self.gain.reshape(K * Do, Di), xT)  # (K Do, Q)
        mu_k = mu_k.view(K, Do, -1)
        # in place where autograd records nothing (inference: fewer allocations), else out of place
        inplace = not G.records_autograd(x_in, self.log_weights, self.mean_in, self.scale_tril_in, self.mean_out,
                                         self.gain, self.covariance)
        # softmax over the components with the exponents floored 700 below the max (see gaussian.logsumexp)
        if inplace:
            logits -= logits.amax(0)
            h = logits.clamp_min_(-700.0).exp_()
            h /= h.sum(0)  # (K, Q)
        else:
            h = (logits - logits.amax(0)).clamp_min(-700.0).exp()
            h = h / h.sum(0)
        mean = (h.unsqueeze(1) * mu_k).sum(0)  # (Do, Q)
        cov_t = self.covariance.reshape(K, Do * Do).t()  # (Do*Do, K), symmetric blocks
        if covariance == "moment_matching":
            dev_k = mu_k.sub_(mean) if inplace else mu_k - mean  # law of total covariance on deviations
            second = ((dev_k * h.unsqueeze(1)).unsqueeze(2) * dev_k.unsqueeze(1)).sum(0)  # (Do, Do, Q)
            cov = torch.addmm(second.view(Do * Do, -1), cov_t, h).view(Do, Do, -1)
            # symmetrised: (h d_a) d_b and (h d_b) d_a differ by rounding
            cov = (cov + cov.transpose(0, 1)).mul_(0.5) if inplace else (cov + cov.transpose(0, 1)) * 0.5
            cov = cov.reshape(Do * Do, -1).t().reshape(-1, Do, Do)
        elif covariance == "weighted":
            cov = (cov_t @ h).t().reshape(-1, Do, Do)
        elif covariance == "weighted_squared":
            cov = (cov_t @ (h * h)).t().reshape(-1, Do, Do)
        else:
            raise ValueError(f"covariance: expected one of {GMR_COVARIANCES}, got {covariance!r}")
        if return_weights:
            return mean.t(), cov, h.t()
        return mean.t(), cov


def combine(h: Tensor, means: Tensor, covariances: Tensor,
            covariance: str = "moment_matching") -> tuple[Tensor, Tensor]:
    """Summarise a conditional mixture by one Gaussian (2.30)-(2.31).

    Parameters
    ----------
    h : Tensor (*S, K)
        Weights.
    means : Tensor (*S, K, Do)
        Per-component means (broadcastable).
    covariances : Tensor (*S, K, Do, Do)
        Per-component covariances (broadcastable).
    covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
        Law of total covariance, ``sum h_i Sigma_i`` (4.8) or ``sum h_i^2 Sigma_i`` (2.31).

    Returns
    -------
    mean : Tensor (*S, Do)
    covariance : Tensor (*S, Do, Do)
        Symmetrised.

    Raises
    ------
    ValueError
        Naming ``covariance`` when unknown.
    """
    mean = (h.unsqueeze(-1) * means).sum(-2)
    if covariance == "moment_matching":
        dev = means - mean.unsqueeze(-2)
        cov = (h[..., None, None] * (covariances + dev.unsqueeze(-1) * dev.unsqueeze(-2))).sum(-3)
    elif covariance == "weighted":
        cov = (h[..., None, None] * covariances).sum(-3)
    elif covariance == "weighted_squared":
        cov = (h.pow(2)[..., None, None] * covariances).sum(-3)
    else:
        raise ValueError(f"covariance: expected one of {GMR_COVARIANCES}, got {covariance!r}")
    return mean, G.symmetrize(cov)


def conditional_mixture(
    weights: Tensor,
    means: Tensor,
    covariances: Tensor,
    input_dims: Sequence[int],
    output_dims: Sequence[int],
    log_weights: Tensor | None = None,
) -> ConditionalMixture:
    """Precompute the query-independent parts of GMR (2.30), App. B.

    Parameters
    ----------
    weights : Tensor (*B, K) or None
        Priors; None when ``log_weights`` is given.
    means : Tensor (*B, K, D)
    covariances : Tensor (*B, K, D, D)
    input_dims, output_dims : sequence of int
        Disjoint feature indices (Di and Do of them).
    log_weights : Tensor (*B, K), optional
        Instead of ``weights``, for exactness in log space.

    Returns
    -------
    ConditionalMixture

    Raises
    ------
    ValueError
        Naming ``covariances`` (bad shape, input block not positive definite), ``weights`` (neither
        given) or the dims (:func:`~torch_tpgmm.core.gaussian.split_dims`).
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
        gain = S_oi / S_ii  # (*B, K, Do, 1)
        v = S_oi / L_ii
        cond_cov = S_oo - v * v.transpose(-1, -2)  # v v^T (an outer product of columns): exactly symmetric
    else:
        L_ii = G.cholesky(S_ii, "covariances[input_dims, input_dims]")
        gain_t = torch.cholesky_solve(S_oi.transpose(-1, -2), L_ii)  # (*B, K, Di, Do)
        cond_cov = G.symmetrize(S_oo - S_oi @ gain_t)
        gain = gain_t.transpose(-1, -2)
    return ConditionalMixture(
        log_weights=log_weights,
        mean_in=means[..., si],
        scale_tril_in=L_ii,
        mean_out=means[..., so],
        gain=gain,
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
    covariance: str = "moment_matching",
    return_weights: bool = False,
):
    """GMR (2.29)-(2.31), (3.9): ``p(x_O | x_I)`` summarised by one Gaussian per query.

    Differentiable w.r.t. ``x_in`` and every parameter. Without autograd the conditioning terms of
    an unchanged mixture without batch dims are reused across calls (the memo, module docstring).

    Parameters
    ----------
    weights : Tensor (*B, K)
        Priors, >= 0 with at least one positive per mixture.
    means : Tensor (*B, K, D)
    covariances : Tensor (*B, K, D, D)
    x_in : Tensor (*Q, Di)
        Queries; ``*S`` is ``*B`` broadcast with ``*Q``.
    input_dims, output_dims : sequence of int
        Disjoint feature indices.
    covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
        The output covariance estimator (module docstring).
    return_weights : bool, default False
        Also return the GMR weights ``h``.

    Returns
    -------
    mean : Tensor (*S, Do)
    covariance : Tensor (*S, Do, Do)
    h : Tensor (*S, K)
        Only with ``return_weights``.

    Raises
    ------
    ValueError
        Naming ``weights``, ``means``, ``covariances``, ``x_in``, the dims or ``covariance``.
    """
    check_covariance(covariance)
    x_in = check_tensor(x_in, "x_in")
    means = check_tensor(means, "means", finite=False)  # finiteness: _check_parameters (or equal to a memo)
    covariances = check_tensor(covariances, "covariances", finite=False)
    weights = check_tensor(weights, "weights", finite=False)
    if not G.records_autograd(weights, means, covariances, x_in):
        # nothing to differentiate: inference mode (less dispatch per operation), normal tensors out
        with torch.inference_mode():
            cm, terms = _memoised_conditional_mixture(weights, means, covariances, input_dims, output_dims)
            out = _regress_conditional(cm, x_in, covariance, return_weights, terms)
        return tuple(t.clone() for t in out)
    _check_parameters(weights, means, covariances)
    cm = conditional_mixture(weights, means, covariances, input_dims, output_dims)
    return _regress_conditional(cm, x_in, covariance, return_weights)


def _check_parameters(weights: Tensor, means: Tensor, covariances: Tensor) -> None:
    """The value checks of :func:`regress`'s mixture (finite, weights >= 0 with one positive per mixture)."""
    check_finite(means, "means")
    check_finite(covariances, "covariances")
    check_finite(weights, "weights")
    if bool((weights < 0).any()) or (weights.numel() and not bool((weights > 0).any(-1).all())):
        raise ValueError("weights: must be >= 0 with at least one positive weight per mixture")


def _parameters_pass(weights: Tensor, means: Tensor, covariances: Tensor) -> bool:
    """Whether :func:`_check_parameters` would pass, by one synchronisation (max-norms, which
    propagate NaN, and the weights' extremes stacked); False also when unsure (empty tensors, mixed
    dtypes): the caller then runs :func:`_check_parameters` for the error naming the argument."""
    if not (weights.numel() and means.numel() and covariances.numel()
            and weights.dtype == means.dtype == covariances.dtype):
        return False
    inf = float("inf")
    big_m, big_c, big_w, w_min, w_max_min = torch.stack([
        torch.linalg.vector_norm(means, inf), torch.linalg.vector_norm(covariances, inf),
        torch.linalg.vector_norm(weights, inf), weights.amin(), weights.amax(-1).amin()]).tolist()
    big = max(big_m, big_c, big_w)
    return math.isfinite(big) and big <= max_abs(means.dtype) and w_min >= 0 and w_max_min > 0


#: the conditioning terms of the last few unbatched mixtures regressed without autograd, oldest first, with
#: copies of their parameters: (key, weights, means, covariances, ConditionalMixture, GEMM terms), where
#: key = (input dims, output dims, (dtype, device, shape) of each parameter)
_MEMO: list = []
#: at most this many mixtures are remembered (the oldest is dropped)
MEMO_SIZE = 4
#: mixtures with more covariance entries than this are not remembered (memory)
MEMO_MAX_NUMEL = 1 << 20


def _memoised_conditional_mixture(weights, means, covariances, input_dims, output_dims):
    """:func:`conditional_mixture` of checked parameters, remembered across calls for one mixture.

    GMR at a fixed model (a controller querying it at every step, a benchmark) rebuilds the
    query-independent terms of (2.30) (``Sigma_II`` factor, ``Sigma_OI Sigma_II^{-1}``, the conditional
    covariances) for nothing. For one mixture without batch dims this returns the terms built by an
    earlier call when ``weights``, ``means`` and ``covariances`` equal (``torch.equal``, values compared,
    so an in-place change, a ``.data`` or NumPy write all count) the copies kept then; the parameters
    are then also already checked (a NaN never equals, so it always reaches the checks). Otherwise the
    parameters are checked (:func:`_check_parameters`), the terms built and, for one mixture, kept
    (:data:`MEMO_SIZE`). Runs under inference mode (the kept tensors are inference tensors, never
    returned).

    Parameters
    ----------
    weights : Tensor (*B, K)
    means : Tensor (*B, K, D)
    covariances : Tensor (*B, K, D, D)
    input_dims, output_dims : sequence of int

    Returns
    -------
    cm : ConditionalMixture
    terms : tuple of Tensor or None
        ``cm._gemm_terms()`` for one mixture (kept with it), else None.

    Raises
    ------
    ValueError
        As :func:`regress` for the parameters and the dims.
    """
    one = (weights.dim() == 1 and means.dim() == 2 and covariances.dim() == 3
           and covariances.numel() <= MEMO_MAX_NUMEL)
    if one:  # the dims as given (a hit means they were checked when kept)
        key = (_dims_key(input_dims), _dims_key(output_dims)) + tuple(
            (t.dtype, t.device, t.shape) for t in (weights, means, covariances))
        for hit in list(_MEMO):
            if hit[0] == key and torch.equal(hit[1], weights) and torch.equal(hit[2], means) and torch.equal(
                    hit[3], covariances):
                return hit[4], hit[5]
        one = key[0] is not None and key[1] is not None
    if not _parameters_pass(weights, means, covariances):
        _check_parameters(weights, means, covariances)
    if not one:
        return conditional_mixture(weights, means, covariances, input_dims, output_dims), None
    # built from the kept copies: the terms must not be views of the caller's tensors (changed later)
    kept = (weights.clone(), means.clone(), covariances.clone())
    cm = conditional_mixture(*kept, input_dims, output_dims)
    terms = cm._gemm_terms()
    _MEMO.append((key, *kept, cm, terms))
    del _MEMO[:-MEMO_SIZE]  # the oldest beyond MEMO_SIZE
    return cm, terms


def _dims_key(dims):
    """``dims`` as a tuple when it is a list or tuple of Python ints (a memo key), else None."""
    if isinstance(dims, (list, tuple)) and all(type(d) is int for d in dims):
        return tuple(dims)
    return None


def _regress_conditional(cm: ConditionalMixture, x_in: Tensor, covariance: str, return_weights: bool,
                         terms=None):
    """``cm(x_in)`` after checking the query's width; ``terms``: its GEMM terms, kept by the memo."""
    if x_in.shape[-1] != cm.mean_in.shape[-1]:
        raise ValueError(
            f"x_in: last dimension {x_in.shape[-1]} != len(input_dims)={cm.mean_in.shape[-1]}"
        )
    if terms is not None and x_in.dim() == 2:
        return cm._call_gemm(x_in, covariance, return_weights, terms)
    return cm(x_in, covariance=covariance, return_weights=return_weights)
