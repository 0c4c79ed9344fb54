"""TP-GMR (3.8)-(3.9) and frame importance (4.7)-(4.9) for :class:`torch_tpgmm.TPGMM`.

As :mod:`torch_tpgmm.mixtures.gmr` sits beside :mod:`torch_tpgmm.mixtures.gmm`: the reproduction side of
TP-GMM, as functions of the model's parameter views (``logits``, ``means``, ``raw_scale_tril``
and ``log_weights``, ``scale_tril``, ``covariances`` derived from them) and of checked arguments;
``TPGMM.regress`` and ``TPGMM.frame_importance`` check their inputs and call :func:`regress` and
:func:`frame_importance`.

TP-GMR orders the variables [unused, O, I, 1] already in the projections (one solve per
frame gives ``[A^{-1}[:, order], -A^{-1} b]``), forms every step's augmented precision
from one GEMM per frame and one batched Gram, and reads the input marginal and the output
conditional off one Cholesky factor. Three paths give the same result (to rounding);
:func:`regression_path` picks one:

- ``"small"`` (:func:`_regress_small`): batched LAPACK on the K T augmented
  precisions, for a few steps such as one control step;
- ``"soa"`` (:func:`_regress_soa`): column-vectorised over ``K T`` in a
  time-last layout, for long reproductions;
- ``"general"``: any batch shape and non-square frames (Schur complements on a
  matrix-last layout; slower, kept for generality).

The frame-independent parts are cached while the parameters are unchanged (:class:`FrameFreeCache`).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from ..core import gaussian as G
from ..core.linalg import GEMM_PAD_COLUMNS, augmented_product_precision, cholesky_unit_corner, chunked, soa_cholesky
from .frames import Frames
from .gmr import combine, conditional_mixture

__all__ = ["regress", "frame_importance", "FrameFreeCache", "regression_path", "SMALL_REGRESSION_MAX_MATRICES"]

#: TP-GMR over at most this many (step, component) pairs, K T, factors the augmented
#: precisions by one batched LAPACK call (~9 us for 20 matrices 8 x 8, then ~0.28 us per
#: matrix); above it, the column-vectorised path (~40 eager operations, ~320 us whatever
#: K T is, then vector speed: 2.1 ms for 2e4 matrices against LAPACK's 5.5 ms). The
#: threshold trades that fixed cost against LAPACK's per-matrix cost. Measured for the
#: whole regress (one thread, medians): K = 20, D = 7: 392 / 848 us (small / soa) at
#: K T = 20, 1477 / 1585 us at K T = 640; K = 4, D = 3: 423 / 521 us at K T = 64,
#: 484 / 561 us at 128. So the crossing is above 64 (K T ~ 200-700); 64 is kept so that
#: results stay bit-identical to the pinned outputs of the tests (the paths agree only to rounding).
SMALL_REGRESSION_MAX_MATRICES = 64


def regression_path(square: bool, frames_shape: Sequence[int], x_shape: Sequence[int], n_components: int) -> str:
    """Which TP-GMR implementation to use: ``"small"``, ``"soa"`` or ``"general"``.

    ``square``: the frames are D x D (``local_features == n_features``); ``frames_shape``
    the frames' leading dims (``()`` fixed frames, ``(T,)`` moving); ``x_shape`` the
    query's shape (T, Di). The fast paths need square frames, at most one leading
    dimension and one query per step (or fixed frames); they are chosen by
    :data:`SMALL_REGRESSION_MAX_MATRICES`.
    """
    T = tuple(frames_shape)
    if not (square and len(T) <= 1 and len(x_shape) == 2 and (not T or x_shape[0] == T[0])):
        return "general"
    if (T[0] if T else 1) * n_components <= SMALL_REGRESSION_MAX_MATRICES:
        return "small"
    return "soa"


def regression_bytes_per_step(P: int, D: int, K: int, Do: int, Di: int, itemsize: int) -> int:
    """Upper bound of the temporaries of TP-GMR per step (bytes), for :func:`~torch_tpgmm.core.linalg.chunk_slices`.

    Counted from the soa path (the general path is of the same order): the projections
    and frame copies ``P (D^2 + 3 D n + 3 n^2)``, ``Y`` and its permuted copy
    ``2 P D K n``, the Gram, its copy and the factor ``3 K n^2``, the conditionals and the
    moment matching ``K (4 Do (Do+1) + 2 Do^2 + Di + 3 Do)``, ``n = D + 1``.
    """
    n = D + 1
    elems = P * (D * D + 3 * D * n + 3 * n * n) + 2 * P * D * K * n + 3 * K * n * n
    elems += K * (4 * Do * (Do + 1) + 2 * Do * Do + Di + 3 * Do)
    return itemsize * elems


def regress(model, x_in: Tensor, frames: Frames, o: list[int], i: list[int], covariance_type: str = "moment",
            return_weights: bool = False, cache: FrameFreeCache | None = None):
    """TP-GMR (3.8)-(3.9) of ``model`` (a :class:`~torch_tpgmm.mixtures.tpgmm.TPGMM`, read through
    its parameter views) for checked arguments: x_in (*Q, Di), frames with leading dims (*T,)
    broadcasting with *Q, output / input dimension lists ``o``, ``i``. Picks the path
    (:func:`regression_path`) and bounds the memory by chunks of steps. Returns mean (*Q, Do),
    covariance (*Q, Do, Do) (and the GMR weights (*Q, K) with ``return_weights``).
    ``cache``: where the frame-independent parts are kept (:class:`FrameFreeCache`)."""
    D = model.n_features
    T = frames.batch_shape
    path = regression_path(model.local_features == D, T, x_in.shape, model.n_components)
    if path == "small":  # K T <= SMALL_REGRESSION_MAX_MATRICES: nothing to bound
        return _regress_small(model, x_in, frames, o, i, covariance_type, return_weights, cache)
    if path == "soa":
        def run(x, fr, o, i, covariance_type, return_weights):
            return _regress_soa(model, x, fr, o, i, covariance_type, return_weights, cache)
    else:
        def run(x, fr, o, i, covariance_type, return_weights):
            return _regress_general(model, x, fr, o, i, covariance_type, return_weights)
    if x_in.dim() < 2:
        return run(x_in, frames, o, i, covariance_type, return_weights)
    # bounded memory: the same computation on chunks of steps along dim 0 (bit-identical per row)
    rows = x_in.shape[0]
    per_row = math.prod(x_in.shape[1:-1]) * regression_bytes_per_step(
        model.n_frames, D, model.n_components, len(o), len(i), x_in.element_size())
    split = len(T) == x_in.dim() - 1 and T[0] == rows and rows > 1  # frames move along dim 0
    record = G.records_autograd(model.logits, model.means, model.raw_scale_tril, x_in, frames.A, frames.b)
    def build(p):  # x_in's rows and (moving) the frames' rows of one chunk
        return p[0], (Frames(p[1], p[2], p[3], validate=False) if split else frames)

    moving = (frames.A, frames.b, frames.mask) if split else (None, None, None)
    fixed = () if split else (frames.A, frames.b)
    return chunked(lambda x, fr: run(x, fr, o, i, covariance_type, return_weights), rows, per_row,
                   (x_in, *moving), record, build=build,
                   whole=(model.logits, model.means, model.raw_scale_tril, *fixed))

def _regress_general(model, x_in, frames, o, i, covariance_type, return_weights):
    """TP-GMR (3.8)-(3.9) for any batch shape and non-square frames, from
    :func:`_regression_cholesky` (matrix-last layout, batched LAPACK)."""
    L = _regression_cholesky(model, frames, o, i)  # (*T, K, Do+Di+1, Do+Di+1)
    Do, Di = len(o), len(i)
    L_oo, L_io, L_1o = L[..., :Do, :Do], L[..., Do:Do + Di, :Do], L[..., -1, :Do]
    L_ii, L_1i = L[..., Do:Do + Di, Do:Do + Di], L[..., -1, Do:Do + Di]
    x = x_in.unsqueeze(-2).unsqueeze(-1)  # (*Q, 1, Di, 1)
    # marginal of the inputs: precision L_ii L_ii^T (Schur complement), residual L_ii^T x + l_1i
    r_in = (L_ii.transpose(-1, -2) @ x).squeeze(-1) + L_1i
    log_marg = G.half_log_det(L_ii) - 0.5 * (Di * G.LOG_2PI + r_in.pow(2).sum(-1))
    h = G.softmax(model.log_weights + log_marg, -1)  # (*S, K)
    # conditional of the outputs: precision L_oo L_oo^T, mean -L_oo^{-T} (L_io^T x + l_1o)
    rhs = (L_io.transpose(-1, -2) @ x).squeeze(-1) + L_1o  # (*S, K, Do)
    mu_k = -torch.linalg.solve_triangular(L_oo.transpose(-1, -2), rhs.unsqueeze(-1), upper=True).squeeze(-1)
    eye = torch.eye(Do, dtype=L.dtype, device=L.device)
    W = torch.linalg.solve_triangular(L_oo, eye.expand_as(L_oo), upper=False)
    cov_k = W.transpose(-1, -2) @ W
    mean, cov = combine(h, mu_k, cov_k, covariance_type)
    if return_weights:
        return mean, cov, h
    return mean, cov

class FrameFreeCache:
    """The frame-independent parts of one model's TP-GMR (:func:`_frame_free_parts`), kept while its
    parameters are unchanged: a :class:`~torch_tpgmm.mixtures.tpgmm.TPGMM` holds one."""

    __slots__ = ("key", "params", "parts")

    def __init__(self):
        self.key = self.params = self.parts = None

    def __deepcopy__(self, memo):  # a copied model recomputes its own (the key holds tensor ids)
        return FrameFreeCache()

def _frame_free_parts(model, order: tuple[int, ...], cache: FrameFreeCache | None):
    """Parts of TP-GMR that do not depend on the frames, cached while the parameters are unchanged.

    Returns ``Lr (P, Dj K, Dj+1)`` (rows (d, k) of ``[L^{-1}, -L^{-1} Z^mu]``),
    ``log_weights (K,)`` and ``I[:, order] (D, D)``. The cache is keyed by the parameter
    tensors and their version counters (any in-place update, e.g. an optimiser step or
    ``set_parameters``, invalidates it) and is not used while autograd records through
    the parameters. ``cache`` None: computed, not kept.
    """
    params = (model.logits, model.means, model.raw_scale_tril)
    recording = torch.is_grad_enabled() and any(t.requires_grad for t in params)
    key = tuple((id(t), t._version) for t in params) + (order,)
    if (not recording and cache is not None and cache.key == key
            and all(a is b for a, b in zip(cache.params, params))):
        return cache.parts
    if recording or cache is None:
        return _compute_frame_free_parts(model, order)
    # cached: normal tensors (not inference tensors) even when called under inference
    # mode, since a later call may differentiate w.r.t. frames or inputs through them
    with torch.inference_mode(False), torch.no_grad():
        parts = _compute_frame_free_parts(model, order)
    cache.key, cache.params, cache.parts = key, params, parts
    return parts

def _compute_frame_free_parts(model, order: tuple[int, ...]):
    D, P, K = model.n_features, model.n_frames, model.n_components
    dtype, dev = model.dtype, model.means.device
    L_loc = model.scale_tril
    eye = torch.eye(D, dtype=dtype, device=dev)
    L_inv = torch.linalg.solve_triangular(L_loc, eye.expand_as(L_loc), upper=False)  # (P, K, Dj, Dj)
    v = L_inv @ model.means.unsqueeze(-1)  # (P, K, Dj, 1): L^{-1} Z^mu
    Lr = torch.cat([L_inv, -v], -1).transpose(1, 2).reshape(P, D * K, D + 1)  # rows (d, k)
    return Lr, model.log_weights, eye[:, list(order)]

def _augmented_gram(model, frames: Frames, order: list[int], parts) -> Tensor:
    """The augmented product precision of every step, variables ordered ``order + [1]``.

    frames (T,) -> (K, T, D+1, D+1). One solve gives ``B = [A^{-1}[:, order], -A^{-1} b]``
    per frame; with an extra row ``m_t e_{D+1}^T`` and the column ``-L^{-1} Z^mu`` in the
    left factor, one GEMM per frame gives ``Y = L^{-1} (B - Z^mu e^T)`` (zero for
    unobserved frames) and one batched product the Gram ``sum_j Y^T Y`` (3.2)-(3.3).
    """
    D, P, K = model.n_features, model.n_frames, model.n_components
    n = D + 1
    T = frames.batch_shape[0]
    dtype, dev = model.dtype, model.means.device
    Lr, _, eye_perm = parts  # _frame_free_parts(model, tuple(order), ...)
    all_seen = bool(frames.mask.all())
    A, b = (frames.A, frames.b) if all_seen else (frames.safe_A(), frames.safe_b())
    rhs = torch.cat([eye_perm.expand(T, P, D, D), -b.unsqueeze(-1)], -1)  # (T, P, D, D+1)
    sol = torch.linalg.solve(A, rhs)
    extra = torch.zeros(T, P, 1, n, dtype=dtype, device=dev)
    if all_seen:
        extra[..., 0, D] = 1.0
        Bx = torch.cat([sol, extra], 2)
    else:
        m = frames.mask.to(dtype)  # (T, P)
        extra[..., 0, D] = m
        Bx = torch.cat([sol * m[..., None, None], extra], 2)
    # GEMM_PAD_COLUMNS zero columns (whole steps) after the last step: MKL computes the last
    # few columns of a product by another kernel, so without them a step's values would
    # depend on where the call ends (chunking, see core.linalg.CHUNK_ALIGN)
    Tp = T - (-GEMM_PAD_COLUMNS // n)
    Bp = Bx.new_zeros(P, D + 1, Tp * n)
    Bp[..., : T * n].view(P, D + 1, T, n).copy_(Bx.permute(1, 2, 0, 3))  # (P, Dj+1, Tp (D+1))
    Y = torch.bmm(Lr, Bp).view(P, D, K, Tp, n)
    Yk = Y.permute(2, 3, 0, 1, 4).reshape(K * Tp, P * D, n)  # (K Tp, R, n): a view
    return torch.bmm(Yk.transpose(1, 2), Yk).view(K, Tp, n, n)[:, :T]

def _regress_small(model, x_in: Tensor, frames: Frames, o: list[int], i: list[int], covariance_type: str,
                   return_weights: bool, cache: FrameFreeCache | None):
    """TP-GMR (3.8)-(3.9) for a few steps (e.g. one control step): :func:`_augmented_gram`,
    one batched LAPACK Cholesky of the K T augmented precisions (order [unused, O, I, 1],
    jitter on the constant's pivot, which is not used), and the conditionals from the
    factor's blocks by batched triangular solves. Same result as :func:`_regress_soa`.
    """
    D = model.n_features
    Do, Di = len(o), len(i)
    rest = [d for d in range(D) if d not in o and d not in i]
    Dr = len(rest)
    fr = frames if frames.batch_shape else frames.expand(1)
    parts = _frame_free_parts(model, tuple(rest + o + i), cache)
    gram = _augmented_gram(model, fr, rest + o + i, parts)  # (K, T, n, n)
    log_w = parts[1]
    # jitter on the constant's pivot (gram is a fresh tensor: in place is safe)
    L = cholesky_unit_corner(gram.transpose(0, 1), symmetrize=False, inplace=True)  # (T, K, n, n)
    o0, i0 = Dr, Dr + Do
    L_oo, L_io, L_1o = L[..., o0:i0, o0:i0], L[..., i0:i0 + Di, o0:i0], L[..., -1, o0:i0]
    L_ii, L_1i = L[..., i0:i0 + Di, i0:i0 + Di], L[..., -1, i0:i0 + Di]
    x = x_in.unsqueeze(-2).unsqueeze(-1)  # (Q, 1, Di, 1)
    # input marginal: precision L_ii L_ii^T (Schur complement), residual L_ii^T x + l_1i;
    # h (2.29) up to the constant -Di log(2 pi) / 2, which cancels (a few entries: plain softmax)
    r_in = (L_ii.transpose(-1, -2) @ x).squeeze(-1) + L_1i
    logits = torch.add(G.half_log_det(L_ii), r_in.square().sum(-1), alpha=-0.5).add_(log_w)
    h = torch.softmax(logits, -1)  # (Q, K)
    # conditional: precision L_oo L_oo^T, mean -L_oo^{-T} (L_io^T x + l_1o)
    rhs = (L_io.transpose(-1, -2) @ x).squeeze(-1) + L_1o  # (Q, K, Do)
    eye = torch.eye(Do, dtype=L.dtype, device=L.device)
    W = torch.linalg.solve_triangular(L_oo, eye.expand_as(L_oo), upper=False)  # L_oo^{-1}
    mu_k = -(W.transpose(-1, -2) @ rhs.unsqueeze(-1)).squeeze(-1)
    cov_k = W.transpose(-1, -2) @ W
    mean, cov = combine(h, mu_k, cov_k, covariance_type)
    if return_weights:
        return mean, cov, h
    return mean, cov

def _regress_soa(model, x_in: Tensor, frames: Frames, o: list[int], i: list[int], covariance_type: str,
                 return_weights: bool, cache: FrameFreeCache | None):
    """TP-GMR (3.8)-(3.9) in a time-last (structure-of-arrays) layout; same result as the general path.

    frames (T,) or () (square), x_in (T, Di) (or (Q, Di) with fixed frames). The variables
    are ordered [unused, O, I, 1] already in the projections: one solve per frame gives
    ``[A^{-1}[:, order], A^{-1} b]``; ``Y = L^{-1} ([A^{-1}, -A^{-1} b] - Z^mu e^T)`` is one
    GEMM per frame, the augmented precision its Gram (one batched product), and the
    Cholesky factor of that Gram (column-vectorised, :func:`soa_cholesky`) holds the
    input marginal (``L_ii``, ``l_1i``) and the conditional (``L_oo``, ``L_io``, ``l_1o``)
    of every component at every step. ``L_oo^{-1}``, the conditional means and
    covariances and the moment matching are vector operations over ``K T``.
    """
    D, K = model.n_features, model.n_components
    Do, Di = len(o), len(i)
    rest = [d for d in range(D) if d not in o and d not in i]
    Dr = len(rest)
    n = D + 1
    order = rest + o + i
    fr = frames if frames.batch_shape else frames.expand(1)
    T = fr.batch_shape[0]
    dtype, dev = model.dtype, model.means.device
    parts = _frame_free_parts(model, tuple(order), cache)
    gram = _augmented_gram(model, fr, order, parts)  # (K, T, n, n)
    gs = gram.permute(2, 0, 3, 1)  # (col, K, row, T)
    if not (torch.is_grad_enabled() and gram.requires_grad):
        gs = gs.contiguous()
    C = soa_cholesky(lambda j: gs[j, :, j:, :], n - 1)
    if isinstance(C, list):  # dense (n-1, K, n, T), zeros above the diagonal
        C = torch.stack([torch.nn.functional.pad(c, (0, 0, j, 0)) for j, c in enumerate(C)])
    else:  # only L_ii's strict upper part is read below
        for c in range(1, Di):
            C[Dr + Do + c, :, Dr + Do:Dr + Do + c, :] = 0.0
    diag = C.diagonal(dim1=0, dim2=2)  # (K, T, n-1): diagonal of the factor
    if not bool(torch.isfinite(diag.sum())):  # NaN pivots propagate into the sum
        raise ValueError("product precision (observed frames must be jointly full rank): not positive definite")
    o0, i0 = Dr, Dr + Do
    xT = x_in.t().unsqueeze(0).unsqueeze(0)  # (1, 1, Di, Q)
    # input marginal: precision L_ii L_ii^T, residual L_ii^T x + l_1i
    L_ii = C[i0:i0 + Di, :, i0:i0 + Di, :]  # (c, K, r, T)
    r_in = (L_ii * xT).sum(2) + C[i0:i0 + Di, :, n - 1, :]  # (Di, K, Q)
    log_marg = diag[..., i0:i0 + Di].log().sum(-1) - 0.5 * (Di * G.LOG_2PI + r_in.square().sum(0))
    h = G.softmax(parts[1].unsqueeze(-1) + log_marg, 0)  # (K, Q)
    # conditional: precision L_oo L_oo^T, mean -L_oo^{-T} (L_io^T x + l_1o)
    rhs_o = (C[o0:o0 + Do, :, i0:i0 + Di, :] * xT).sum(2) + C[o0:o0 + Do, :, n - 1, :]  # (Do, K, Q)
    eye_o = torch.eye(Do, dtype=dtype, device=dev)
    W = []  # rows of W = L_oo^{-1} (lower triangular), each (Do, K, T)
    for r in range(Do):
        row = eye_o[r].view(Do, 1, 1).expand(Do, K, T)
        for c in range(r):  # row r of L_oo W = I
            row = torch.addcmul(row, C[o0 + c, :, o0 + r, :], W[c], value=-1)
        W.append(row / C[o0 + r, :, o0 + r, :])
    Wm = torch.stack(W)  # (r, c, K, T)
    mu_k = -(Wm * rhs_o.unsqueeze(1)).sum(0)  # (Do, K, Q): -W^T rhs
    mean = (h * mu_k).sum(1)  # (Do, Q)
    # sum_k h_k (W_k^T W_k [+ dev_k dev_k^T]) as one batched product over the steps
    Q_ = h.shape[-1]
    rows = [w.expand(Do, K, Q_) for w in W]
    if covariance_type == "moment":
        rows.append(mu_k - mean.unsqueeze(1))  # dev_k, weighted by h like the W rows
    Z = torch.stack(rows)  # (r', c, K, Q)
    hw = h if covariance_type != "weighted_squared" else h.square()
    R_ = Z.shape[0]
    left = Z.permute(3, 0, 2, 1).reshape(Q_, R_ * K, Do)  # rows (r', k)
    right = (Z * hw).permute(3, 0, 2, 1).reshape(Q_, R_ * K, Do)
    cov = G.symmetrize(torch.bmm(left.transpose(1, 2), right))  # (Q, Do, Do)
    if return_weights:
        return mean.t(), cov, h.t()
    return mean.t(), cov

def _regression_cholesky(model, frames: Frames, output_dims, input_dims) -> Tensor:
    """Cholesky factor of the augmented product precision, variables ordered [O, I, 1].

    With that order the factor holds GMR in precision form: ``L_oo`` factors the
    conditional precision of the outputs, ``L_ii`` the marginal precision of the inputs
    (the Schur complement), and the last row the linear terms. Unused dimensions
    (neither input nor output) are marginalised first. (*T, K, Do+Di+1, Do+Di+1).
    """
    T = frames.batch_shape
    fr = frames.expand(1) if not T else frames
    P, D, Dj = fr.n_frames, model.n_features, model.local_features
    flat = Frames(fr.A.reshape(-1, P, D, Dj), fr.b.reshape(-1, P, D), fr.mask.reshape(-1, P), validate=False)
    A_inv, b_local = flat.inverse_affine()
    lam = augmented_product_precision(A_inv, b_local, flat.mask, model.means, model.scale_tril)  # (G, K, D+1, D+1)
    used = list(output_dims) + list(input_dims)
    rest = [d for d in range(D) if d not in used]
    order = torch.tensor(used + [D] + rest, device=lam.device)
    lam = lam.index_select(-1, order).index_select(-2, order)
    n = len(used) + 1
    if rest:  # marginalise unused dims: Schur complement of their block
        L_rr = G.cholesky(lam[..., n:, n:], "product precision")
        S = torch.linalg.solve_triangular(L_rr, lam[..., n:, :n], upper=False)
        lam = lam[..., :n, :n] - S.transpose(-1, -2) @ S
    L = cholesky_unit_corner(lam)
    return L.reshape(*(T if T else (1,)), *L.shape[-3:]) if T else L[0]

def frame_importance(model, h: Tensor, frames: Frames, input_dims: Sequence[int], output_dims: Sequence[int],
                     per_dimension: bool = False) -> Tensor:
    """Relative importance of each frame (4.7)-(4.9) of ``model`` from its GMR weights ``h (*Q, K)``
    at the query (``TPGMM.regress(..., return_weights=True)``) for checked frames (*T,)
    broadcasting with *Q: (*Q, P), or (*Q, P, Do) with ``per_dimension`` (the definitions are
    in ``TPGMM.frame_importance``). Bounded memory: chunks of steps (bit-identical per row)."""
    fr = frames if frames.batch_shape else frames.expand(1)
    D, P, K = model.n_features, model.n_frames, model.n_components
    Do, Di = len(G.as_index(output_dims, D, "output_dims")), len(G.as_index(input_dims, D, "input_dims"))
    per_step = h.element_size() * P * K * (4 * D * D + 4 * Do * Do + 3 * Do * Di + 2 * Di * Di + D)
    if h.dim() == 2:  # bounded memory: chunks of steps (bit-identical per row)
        record = G.records_autograd(model.logits, model.means, model.raw_scale_tril, h, fr.A)
        moving = fr.batch_shape[0] == h.shape[0] > 1
        def build(p):  # h's rows and (moving) the frames' rows of one chunk
            return p[0], (Frames(p[1], p[2], p[3], validate=False) if moving else fr)

        rows = (fr.A, fr.b, fr.mask) if moving else (None, None, None)
        out = chunked(lambda hs, frs: _frame_importance(model, hs, frs, input_dims, output_dims, per_dimension),
                      h.shape[0], per_step, (h, *rows), record, build=build,
                      whole=(model.logits, model.means, model.raw_scale_tril, *(() if moving else (fr.A,))))
    else:
        out = _frame_importance(model, h, frames, input_dims, output_dims, per_dimension)
    return out.expand(*h.shape[:-1], model.n_frames, *((Do,) if per_dimension else ()))

def _frame_importance(model, h: Tensor, fr: Frames, input_dims, output_dims, per_dimension: bool = False) -> Tensor:
    """(4.7)-(4.9) from the GMR weights h (*Q, K) and frames (*T,) broadcasting with *Q: (*Q, P),
    or (*Q, P, Do) per output direction."""
    A = fr.safe_A()  # (*T, P, D, D)
    cov_j = A.unsqueeze(-3) @ model.covariances @ A.unsqueeze(-3).transpose(-1, -2)  # (*T, P, K, D, D)
    cm = conditional_mixture(None, torch.zeros(*cov_j.shape[:-1], dtype=cov_j.dtype), cov_j, input_dims, output_dims,
                             log_weights=torch.zeros(cov_j.shape[:-2], dtype=cov_j.dtype))
    sigma_nj = (h[..., None, :, None, None] * cm.covariance).sum(-3)  # (*Q, P, Do, Do)
    if per_dimension:  # log-variances of the 1-D marginals, frames on dim -2
        logvar = torch.diagonal(sigma_nj, dim1=-2, dim2=-1).log()  # (*Q, P, Do)
        logits = torch.where(fr.mask[..., None], -logvar, torch.full_like(logvar, -torch.inf))
        return torch.softmax(logits, -2)
    logdet = 2 * G.half_log_det(G.cholesky(sigma_nj, "frame covariance (4.8)"))
    logits = torch.where(fr.mask, -logdet, torch.full_like(logdet, -torch.inf))
    return torch.softmax(logits, -1)
