"""Gaussian algebra in Cholesky form (thesis App. B, (3.2)-(3.3)).

Pure tensor functions, batched over any leading dimensions and differentiable. A
covariance is represented by its lower Cholesky factor ``L`` (``Sigma = L L^T``) wherever
a solve is needed; nothing here inverts a covariance explicitly or forms a determinant.

Shapes: ``D`` features, ``K`` components, ``P`` Gaussians in a product, ``...`` any
leading (batch) dimensions, broadcast as usual.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from .validation import ArgumentTypeError, check_arguments, check_finite, trusted, validating  # noqa: F401 (trusted: G.trusted)

LOG_2PI = math.log(2.0 * math.pi)

__all__ = [
    "logsumexp",
    "softmax",
    "shifted_exp",
    "cholesky",
    "log_prob",
    "component_log_prob",
    "component_mahalanobis",
    "half_log_det",
    "mahalanobis",
    "product",
    "product_precision",
    "linear_transform",
    "condition",
    "cholesky_from_unconstrained",
    "unconstrained_from_cholesky",
    "symmetrize",
    "as_index",
    "split_dims",
]


# ---------------------------------------------------------------------- argument checks
# When the checks run: core.validation.validating (autograd on, not inside trusted()).
def _check(name: str, x: Tensor) -> None:
    if validating():
        check_finite(x, name)


def _check_factor(scale_tril: Tensor, name: str = "scale_tril") -> None:
    """A lower Cholesky factor: finite, with a positive diagonal."""
    if validating():
        check_finite(scale_tril, name)
        if scale_tril.numel() and not bool((scale_tril.diagonal(dim1=-2, dim2=-1) > 0).all()):
            raise ValueError(f"{name}: a Cholesky factor needs a positive diagonal (a singular or invalid covariance)")



def _args(optional: tuple = (), **spec) -> tuple:
    """:func:`~torch_tpgmm.core.validation.check_arguments` when :func:`~torch_tpgmm.core.validation.validating`, else the
    values unchanged."""
    if not validating():
        return tuple(v for v, _ in spec.values())
    return check_arguments(optional, **spec)

def _mask(mask, means):
    """A product's ``mask`` (..., P) of bool (checked when validating), or None."""
    if mask is None or not validating():
        return mask
    if not torch.is_tensor(mask):
        raise ArgumentTypeError(f"mask: expected a bool tensor (..., P) or None, got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        raise ArgumentTypeError(f"mask: expected a bool tensor (..., P), got {mask.dtype}")
    if mask.dim() < 1 or mask.shape[-1] != means.shape[-2]:
        raise ValueError(f"mask: expected shape (..., P) with P = {means.shape[-2]} (from means), got {tuple(mask.shape)}")
    return mask

def symmetrize(matrix: Tensor) -> Tensor:
    """Symmetric part ``(M + M^T) / 2`` over the last two dimensions.

    Parameters
    ----------
    matrix : Tensor (..., D, D)
        Square matrices.

    Returns
    -------
    Tensor (..., D, D)
        Their symmetric parts.
    """
    return 0.5 * (matrix + matrix.transpose(-1, -2))


#: exponents below this are clamped before ``exp``: exp(-700) ~ 1e-304 is zero for every
#: purpose here, and the vectorised exp of torch's CPU kernels falls back to a ~50x slower
#: scalar path for arguments below about -708.
_EXP_FLOOR = -700.0


def logsumexp(x: Tensor, dim: int, keepdim: bool = False) -> Tensor:
    """``log sum exp`` along ``dim``, stable, and fast when many terms are negligible.

    Same value as ``torch.logsumexp`` up to terms below ``exp(-700)`` relative to the largest
    (which it drops: torch's ``exp`` is ~50x slower below about -708); a row of all ``-inf``
    gives ``-inf``.

    Parameters
    ----------
    x : Tensor
        Log-values.
    dim : int
        Dimension reduced.
    keepdim : bool, default False
        Keep the reduced dimension with size 1.

    Returns
    -------
    Tensor
        ``x``'s shape without ``dim`` (or with size 1 there when ``keepdim``).
    """
    if validating():
        if not torch.is_tensor(x) or not (x.is_floating_point()):
            raise ArgumentTypeError(f"x: expected a floating-point tensor, got {type(x).__name__}"
                                    + (f" of {x.dtype}" if torch.is_tensor(x) else ""))
        if x.numel() and bool((torch.isnan(x) | (x == math.inf)).any()):
            raise ValueError("x: contains NaN or +Inf (log-values may be -Inf, log 0)")
    if x.numel() == 0:
        return torch.logsumexp(x, dim, keepdim)
    m = x.amax(dim, keepdim=True)
    m = torch.where(torch.isfinite(m), m, torch.zeros_like(m)).detach()
    out = (x - m).clamp_min(_EXP_FLOOR).exp().sum(dim, keepdim=True).log() + m
    return out if keepdim else out.squeeze(dim)


def records_autograd(*tensors) -> bool:
    """Whether autograd would record an operation on ``tensors`` (non-tensors are skipped)."""
    return torch.is_grad_enabled() and any(getattr(t, "requires_grad", False) for t in tensors)


def softmax(x: Tensor, dim: int) -> Tensor:
    """``softmax`` along ``dim`` with the exponent floor of :func:`logsumexp`.

    Parameters
    ----------
    x : Tensor
        Logits.
    dim : int
        Dimension normalised.

    Returns
    -------
    Tensor
        Same shape as ``x``, non-negative, summing to one along ``dim``.
    """
    e = (x - x.amax(dim, keepdim=True).detach()).clamp_min(_EXP_FLOOR).exp()
    return e / e.sum(dim, keepdim=True)


def shifted_exp(x: Tensor, dim: int, inplace: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """Exponentials of ``x`` shifted by its maximum along ``dim``, with their sum and the shift:
    the one set of exponentials an E-step needs for both ``logsumexp`` and the responsibilities.

    ``log sum exp x = log(total) + top`` and ``softmax(x) = e / total`` along ``dim``, with the
    exponent floor of :func:`logsumexp` (terms below ``exp(-700)`` relative to the largest are
    dropped). No autograd through the shift and no checks: for the EM hot paths, on finite
    log-values.

    Parameters
    ----------
    x : Tensor
        Log-values.
    dim : int
        Dimension reduced.
    inplace : bool, default False
        Overwrite ``x`` with the exponentials (no temporary of ``x``'s size).

    Returns
    -------
    e : Tensor
        ``exp(max(x - top, -700))``, ``x``'s shape (``x`` itself when ``inplace``).
    total : Tensor
        ``e.sum(dim, keepdim=True)``, size 1 along ``dim``.
    top : Tensor
        ``x.amax(dim, keepdim=True)``.
    """
    top = x.amax(dim, keepdim=True)
    e = (x.sub_(top) if inplace else x - top).clamp_min_(_EXP_FLOOR).exp_()
    return e, e.sum(dim, keepdim=True), top


def cholesky(covariance: Tensor, name: str = "covariance") -> Tensor:
    """Lower Cholesky factor of ``covariance``.

    Parameters
    ----------
    covariance : Tensor (..., D, D)
        Symmetric positive definite matrices (symmetrised first).
    name : str, default "covariance"
        Argument name used in error messages.

    Returns
    -------
    Tensor (..., D, D)
        Lower-triangular ``L`` with ``L L^T = covariance``.

    Raises
    ------
    ValueError
        If a matrix is not positive definite (rather than returning NaN), or holds NaN/Inf.
    """
    (covariance,) = _args(**{name: (covariance, "DD")})
    L, info = torch.linalg.cholesky_ex(symmetrize(covariance))
    if bool((info != 0).any()):
        raise ValueError(
            f"{name}: {int((info != 0).sum())} matrix(es) are not symmetric positive definite"
        )
    return L


def mahalanobis(diff: Tensor, scale_tril: Tensor) -> Tensor:
    """Squared Mahalanobis distance ``diff^T Sigma^{-1} diff`` with ``Sigma = L L^T``.

    One triangular solve.

    Parameters
    ----------
    diff : Tensor (..., D)
        Differences ``x - mu``.
    scale_tril : Tensor (..., D, D)
        Lower Cholesky factor of ``Sigma``.

    Returns
    -------
    Tensor (...)
        The squared distances.

    Raises
    ------
    ValueError
        If an argument holds NaN/Inf or the factor has a non-positive diagonal.
    """
    diff, scale_tril = _args(diff=(diff, "D"), scale_tril=(scale_tril, "DD!"))
    sol = torch.linalg.solve_triangular(scale_tril, diff.unsqueeze(-1), upper=False)
    return sol.squeeze(-1).pow(2).sum(-1)


def half_log_det(scale_tril: Tensor) -> Tensor:
    """Half the log-determinant of ``Sigma = L L^T``: ``sum(log diag L)``.

    Parameters
    ----------
    scale_tril : Tensor (..., D, D)
        Lower Cholesky factor with positive diagonal.

    Returns
    -------
    Tensor (...)
        ``log|Sigma| / 2``.

    Raises
    ------
    ValueError
        If the factor holds NaN/Inf or a non-positive diagonal entry.
    """
    (scale_tril,) = _args(scale_tril=(scale_tril, "DD!"))
    return scale_tril.diagonal(dim1=-2, dim2=-1).log().sum(-1)


def log_prob(x: Tensor, mean: Tensor, scale_tril: Tensor) -> Tensor:
    """Log-density of ``N(mean, L L^T)`` at ``x``.

    ``log N = -1/2 (D log 2 pi + log|Sigma| + (x-mu)^T Sigma^{-1} (x-mu))``.

    Parameters
    ----------
    x : Tensor (..., D)
        Points.
    mean : Tensor (..., D)
        Mean.
    scale_tril : Tensor (..., D, D)
        Lower Cholesky factor of the covariance.

    Returns
    -------
    Tensor (...)
        The log-densities.

    Raises
    ------
    ValueError
        If an argument holds NaN/Inf or the factor has a non-positive diagonal.
    """
    x, mean, scale_tril = _args(x=(x, "D"), mean=(mean, "D"), scale_tril=(scale_tril, "DD!"))
    D = x.shape[-1]
    return -0.5 * (D * LOG_2PI + mahalanobis(x - mean, scale_tril)) - half_log_det(scale_tril)


def component_mahalanobis(X: Tensor, means: Tensor, scale_tril: Tensor, centre: bool = True) -> Tensor:
    """Squared Mahalanobis distance of every row of ``X`` to every component.

    The E-step's hot path, written as two matrix products: with ``W_k = L_k^{-T}`` (a
    triangular solve on the identity, D x D per component), the whitened residuals
    ``y_nk = W_k^T (x_n - mu_k)`` of all components come from one ``(N, D) @ (D, K D)``
    product, and their squared norms from a second product with a block-summing matrix.
    Cost O(N K D^2), no reductions over tiny trailing dimensions.

    Parameters
    ----------
    X : Tensor (..., N, D)
        Datapoints as rows.
    means : Tensor (..., K, D)
        Component means.
    scale_tril : Tensor (..., K, D, D)
        Lower Cholesky factors of the component covariances.
    centre : bool, default True
        Centre data and means on the mean of the means first, which keeps the cancellation in
        ``W^T x - W^T mu`` small; ``False`` for callers whose data are already centred.

    Returns
    -------
    Tensor (..., N, K)
        ``(x_n - mu_k)^T Sigma_k^{-1} (x_n - mu_k)``.

    Raises
    ------
    ValueError
        If an argument holds NaN/Inf or a factor has a non-positive diagonal.
    """
    X, means, scale_tril = _args(X=(X, "ND"), means=(means, "KD"), scale_tril=(scale_tril, "KDD!"))
    D = X.shape[-1]
    K = means.shape[-2]
    batch = torch.broadcast_shapes(means.shape[:-2], scale_tril.shape[:-3])
    means, scale_tril = means.expand(*batch, K, D), scale_tril.expand(*batch, K, D, D)
    if centre:
        c = means.mean(-2, keepdim=True).detach()  # (..., 1, D)
        Xc, mc = X - c, means - c
    else:
        Xc, mc = X, means
    eye = torch.eye(D, dtype=scale_tril.dtype, device=scale_tril.device)
    W = torch.linalg.solve_triangular(scale_tril, eye.expand_as(scale_tril), upper=False).transpose(-1, -2)
    batch = W.shape[:-3]
    W_flat = W.transpose(-3, -2).reshape(*batch, D, K * D)  # (..., D, K D)
    offset = (mc.unsqueeze(-2) @ W).reshape(*batch, 1, K * D)  # (..., 1, K D)
    Y = Xc @ W_flat - offset  # (..., N, K D)
    Y = Y.square_() if not Y.requires_grad else Y.square()
    block_sum = torch.eye(K, dtype=X.dtype, device=X.device).repeat_interleave(D, 0)  # (K D, K)
    return Y @ block_sum


def component_log_prob(X: Tensor, means: Tensor, scale_tril: Tensor, centre: bool = True) -> Tensor:
    """Log-density of every row of ``X`` under every component.

    Via :func:`component_mahalanobis` (two matrix products, no per-point solves).

    Parameters
    ----------
    X : Tensor (..., N, D)
        Datapoints as rows.
    means : Tensor (..., K, D)
        Component means.
    scale_tril : Tensor (..., K, D, D)
        Lower Cholesky factors of the component covariances.
    centre : bool, default True
        Centre data and means on the mean of the means first (smaller cancellation).

    Returns
    -------
    Tensor (..., N, K)
        ``log N(x_n | mu_k, L_k L_k^T)``.

    Raises
    ------
    ValueError
        If an argument holds NaN/Inf or a factor has a non-positive diagonal.
    """
    X, means, scale_tril = _args(X=(X, "ND"), means=(means, "KD"), scale_tril=(scale_tril, "KDD!"))
    D = X.shape[-1]
    maha = component_mahalanobis(X, means, scale_tril, centre)
    const = (-0.5 * D * LOG_2PI) - half_log_det(scale_tril).unsqueeze(-2)  # (..., 1, K)
    return maha.mul(-0.5) + const


def product_precision(
    means: Tensor, precisions: Tensor, mask: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Product of Gaussians given in precision form (3.2)-(3.3).

    ``Lambda = sum_j mask_j Lambda_j``, ``mu = Lambda^{-1} sum_j Lambda_j mu_j`` by a Cholesky
    solve. Entries where ``mask`` is False are never read.

    Parameters
    ----------
    means : Tensor (..., P, D)
        The factors' means.
    precisions : Tensor (..., P, D, D)
        The factors' precisions (inverse covariances), positive semi-definite.
    mask : Tensor (..., P) of bool, or None, default None
        Observed factors.

    Returns
    -------
    mean : Tensor (..., D)
        The product's mean.
    precision_tril : Tensor (..., D, D)
        Lower Cholesky factor of the product's precision ``Lambda``.

    Raises
    ------
    ValueError
        If a product has no observed factor, an input holds NaN/Inf, or ``Lambda`` is not
        positive definite (frames must be jointly full rank).
    """
    means, precisions = _args(means=(means, "PD?"), precisions=(precisions, "PDD?"))
    mask = _mask(mask, means)
    if mask is not None:
        m = mask.to(precisions.dtype)
        precisions = torch.where(mask[..., None, None], precisions, torch.zeros_like(precisions))
        means = torch.where(mask[..., None], means, torch.zeros_like(means))
        if bool((m.sum(-1) == 0).any()):
            raise ValueError("mask: every product needs at least one observed Gaussian")
    _check("means", means)
    _check("precisions", precisions)
    lam = precisions.sum(-3)
    eta = (precisions @ means.unsqueeze(-1)).sum(-3)  # (..., D, 1)
    L_lam = cholesky(lam, "product precision (frames must be jointly full rank)")
    mean = torch.cholesky_solve(eta, L_lam).squeeze(-1)
    return mean, L_lam


def product(
    means: Tensor, covariances: Tensor, mask: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Product of P Gaussians ``prod_j N(mu_j, Sigma_j)`` (3.1)-(3.3), App. B.

    ``Sigma = (sum_j Sigma_j^{-1})^{-1}``, ``mu = Sigma sum_j Sigma_j^{-1} mu_j``. Each
    ``Sigma_j^{-1}`` comes from its Cholesky factor (``cholesky_inverse``), the product's mean
    from a Cholesky solve.

    Parameters
    ----------
    means : Tensor (..., P, D)
        The factors' means.
    covariances : Tensor (..., P, D, D)
        The factors' covariances, symmetric positive definite.
    mask : Tensor (..., P) of bool, or None, default None
        Observed factors; masked-out ones (False) are ignored and may hold any value, NaN
        included.

    Returns
    -------
    mean : Tensor (..., D)
        The product's mean.
    covariance : Tensor (..., D, D)
        The product's covariance.

    Raises
    ------
    ValueError
        If a covariance is not positive definite, a product has no observed factor, or the
        observed precisions do not sum to a full-rank matrix.
    """
    means, covariances = _args(means=(means, "PD?"), covariances=(covariances, "PDD?"))
    mask = _mask(mask, means)
    if mask is not None:
        eye = torch.eye(covariances.shape[-1], dtype=covariances.dtype, device=covariances.device)
        covariances = torch.where(mask[..., None, None], covariances, eye)
    L = cholesky(covariances, "covariances")
    precisions = torch.cholesky_inverse(L)
    mean, L_lam = product_precision(means, precisions, mask)
    return mean, torch.cholesky_inverse(L_lam)


def linear_transform(
    mean: Tensor, covariance: Tensor, A: Tensor, b: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Image of ``N(mean, covariance)`` under ``x = A z + b``.

    Parameters
    ----------
    mean : Tensor (..., Dj)
        Mean of ``z``.
    covariance : Tensor (..., Dj, Dj)
        Covariance of ``z``.
    A : Tensor (..., D, Dj)
        Linear part of the map (a frame's ``A``).
    b : Tensor (..., D) or None, default None
        Offset (a frame's ``b``); None for a linear map.

    Returns
    -------
    mean : Tensor (..., D)
        ``A mu + b``.
    covariance : Tensor (..., D, D)
        ``A Sigma A^T``.

    Raises
    ------
    ValueError
        If an argument holds NaN/Inf.
    """
    mean, covariance, A, b = _args(mean=(mean, "J"), covariance=(covariance, "JJ"), A=(A, "DJ"), b=(b, "D"),
                                   optional=("b",))
    out_mean = (A @ mean.unsqueeze(-1)).squeeze(-1)
    if b is not None:
        out_mean = out_mean + b
    out_cov = symmetrize(A @ covariance @ A.transpose(-1, -2))
    return out_mean, out_cov


def as_index(dims: Sequence[int] | int | slice | Tensor, D: int, name: str) -> list[int]:
    """Normalise a selection of dimensions to a list of ints in ``[0, D)``.

    Parameters
    ----------
    dims : sequence of int, int, slice or Tensor
        The selection; negative indices count from the end.
    D : int
        Number of dimensions selected from.
    name : str
        Argument name used in error messages.

    Returns
    -------
    list of int
        The selected dimensions, each in ``[0, D)``.

    Raises
    ------
    TypeError (ArgumentTypeError)
        If ``dims`` is not a selection of integers (``None``, a string, floats, bools).
    ValueError
        If the selection is empty, out of range or repeats a dimension.
    """
    if isinstance(dims, slice):
        out = list(range(D))[dims]
    elif isinstance(dims, Tensor):
        if dims.is_floating_point() or dims.is_complex() or dims.dtype == torch.bool:
            raise ArgumentTypeError(f"{name}: expected integer dimensions, got a {dims.dtype} tensor")
        out = [int(v) for v in dims.reshape(-1).tolist()]
    else:
        items = [dims] if isinstance(dims, int) or hasattr(dims, "__index__") else dims
        if isinstance(items, (str, bytes)) or not hasattr(items, "__iter__"):
            raise ArgumentTypeError(f"{name}: expected a sequence of int, an int, a slice or a tensor, "
                                    f"got {type(dims).__name__}")
        items = list(items)
        if any(isinstance(v, bool) or not hasattr(v, "__index__") for v in items):
            raise ArgumentTypeError(f"{name}: expected integer dimensions, got {items!r}")
        out = [v.__index__() for v in items]
    if len(out) == 0:
        raise ValueError(f"{name}: empty selection of dimensions")
    out = [v + D if v < 0 else v for v in out]
    if any(v < 0 or v >= D for v in out):
        raise ValueError(f"{name}: dimensions {out} out of range for D={D}")
    if len(set(out)) != len(out):
        raise ValueError(f"{name}: repeated dimensions {out}")
    return out


def split_dims(input_dims, output_dims, D: int) -> tuple[list[int], list[int]]:
    """Input and output selections of dimensions, which must not overlap.

    Parameters
    ----------
    input_dims : sequence of int, int, slice or Tensor
        The input selection (see :func:`as_index`).
    output_dims : sequence of int, int, slice or Tensor
        The output selection.
    D : int
        Number of dimensions selected from.

    Returns
    -------
    input_dims : list of int
    output_dims : list of int

    Raises
    ------
    ValueError
        If a selection is empty, out of range, repeats a dimension, or the two overlap.
    """
    i = as_index(input_dims, D, "input_dims")
    o = as_index(output_dims, D, "output_dims")
    if set(i) & set(o):
        raise ValueError(f"input_dims {i} and output_dims {o} overlap")
    return i, o


def condition(
    mean: Tensor,
    covariance: Tensor,
    x_in: Tensor,
    input_dims: Sequence[int],
    output_dims: Sequence[int],
) -> tuple[Tensor, Tensor]:
    """Gaussian conditional ``p(x_O | x_I)`` (App. B).

    ``mu_O + Sigma_OI Sigma_II^{-1} (x_I - mu_I)`` and ``Sigma_OO - Sigma_OI Sigma_II^{-1} Sigma_IO``,
    by a Cholesky solve on ``Sigma_II``.

    Parameters
    ----------
    mean : Tensor (..., D)
        Joint mean.
    covariance : Tensor (..., D, D)
        Joint covariance.
    x_in : Tensor (..., Di)
        Values of the input dimensions.
    input_dims : sequence of int
        The ``Di`` input dimensions ``I``.
    output_dims : sequence of int
        The ``Do`` output dimensions ``O`` (disjoint from ``input_dims``).

    Returns
    -------
    mean : Tensor (..., Do)
        Conditional mean.
    covariance : Tensor (..., Do, Do)
        Conditional covariance.

    Raises
    ------
    ValueError
        If the selections overlap or are out of range, ``x_in`` has the wrong last dimension,
        an input holds NaN/Inf, or ``Sigma_II`` is not positive definite.
    """
    mean, covariance, x_in = _args(mean=(mean, "D"), covariance=(covariance, "DD"), x_in=(x_in, "I"))
    i, o = split_dims(input_dims, output_dims, mean.shape[-1])
    if x_in.shape[-1] != len(i):
        raise ValueError(f"x_in: last dimension {x_in.shape[-1]} != len(input_dims)={len(i)}")
    S_ii = covariance[..., i, :][..., :, i]
    S_oi = covariance[..., o, :][..., :, i]
    S_oo = covariance[..., o, :][..., :, o]
    L_ii = cholesky(S_ii, "covariance[input_dims, input_dims]")
    # K^T = Sigma_II^{-1} Sigma_IO  (Di, Do)
    gain_t = torch.cholesky_solve(S_oi.transpose(-1, -2), L_ii)
    diff = (x_in - mean[..., i]).unsqueeze(-1)
    out_mean = mean[..., o] + (gain_t.transpose(-1, -2) @ diff).squeeze(-1)
    out_cov = symmetrize(S_oo - S_oi @ gain_t)
    return out_mean, out_cov


def cholesky_from_unconstrained(raw: Tensor) -> Tensor:
    """Map an unconstrained square tensor to a lower Cholesky factor with positive diagonal.

    The strictly lower part is kept and the diagonal ``exp``-ed: the same bijection as
    ``torch.distributions.transform_to(constraints.lower_cholesky)``.

    Parameters
    ----------
    raw : Tensor (..., D, D)
        Unconstrained tensor (the upper triangle is ignored).

    Returns
    -------
    Tensor (..., D, D)
        Lower-triangular factor with positive diagonal.
    """
    (raw,) = _args(raw=(raw, "DD"))
    return raw.tril(-1) + torch.diag_embed(raw.diagonal(dim1=-2, dim2=-1).exp())


def unconstrained_from_cholesky(scale_tril: Tensor) -> Tensor:
    """Inverse of :func:`cholesky_from_unconstrained`.

    Parameters
    ----------
    scale_tril : Tensor (..., D, D)
        Lower Cholesky factor with positive diagonal.

    Returns
    -------
    Tensor (..., D, D)
        The unconstrained tensor (strictly lower part, log of the diagonal).
    """
    (scale_tril,) = _args(scale_tril=(scale_tril, "DD!"))
    return scale_tril.tril(-1) + torch.diag_embed(scale_tril.diagonal(dim1=-2, dim2=-1).log())
