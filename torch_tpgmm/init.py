"""Initialisers shared by every mixture (3.1, 4.1).

Each initialiser returns *responsibilities* ``R (..., N, K)`` (rows sum to one); the
model's own M-step turns them into parameters. This keeps one M-step per model (GMM,
TP-GMM, HMM) and makes every initialiser work for every model.

- ``kbins``: equal time slices of every demonstration ("equal time intervals", 4.1).
- ``kmeans``: k-means++ seeding then Lloyd iterations, hard assignments.
- ``random``: random soft responsibilities (as scikit-learn's ``init_params="random"``).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from ._linalg import chunk_slices, get_max_memory
from ._validation import check_lengths, keyword_only  # check_lengths re-exported: init.check_lengths is public

__all__ = ["check_lengths", "kbins", "kmeans", "kmeans_plusplus", "random_responsibilities", "responsibilities"]

#: the initialisers every EM fit offers (``init=``), besides a warm start
INITS = ("kbins", "kmeans", "random")


def demo_index(lengths: Sequence[int], device=None) -> Tensor:
    """Index of the demonstration each datapoint belongs to: (N,) long."""
    return torch.repeat_interleave(
        torch.arange(len(lengths), device=device), torch.as_tensor(lengths, device=device)
    )


@keyword_only(2, ("lengths", "dtype", "device"), method=False)
def kbins(N: int, n_components: int, *, lengths: Sequence[int] | None = None, dtype=None, device=None) -> Tensor:
    """Equal time slices of each demonstration: R (N, K), one-hot.

    Datapoint ``t`` of a demonstration of length ``T_m`` goes to slice
    ``floor(K t / T_m)``. Needs at least one point per slice in some demonstration.
    """
    lengths = check_lengths(lengths, N)
    if max(lengths) < n_components:
        raise ValueError(
            f"lengths: the longest demonstration ({max(lengths)} points) is shorter than "
            f"n_components={n_components}; k-bins needs one point per slice"
        )
    L = torch.as_tensor(lengths, device=device)
    idx = demo_index(lengths, device)
    start = torch.cumsum(L, 0) - L
    t = torch.arange(N, device=device) - start[idx]
    k = torch.div(t * n_components, L[idx], rounding_mode="floor")
    return torch.nn.functional.one_hot(k, n_components).to(dtype or torch.get_default_dtype())


def kmeans_plusplus(X: Tensor, n_components: int, generator: torch.Generator | None = None,
                    n_local_trials: int | None = None) -> Tensor:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii 2007): centres (..., K, D) from X (..., N, D).

    Batched over leading dims; the loop is over the K seeds only. Each step draws
    ``n_local_trials`` candidates (default ``2 + int(log K)``, scikit-learn's choice) with
    probability proportional to the squared distance to the nearest seed so far (inverse
    CDF: one ``cumsum`` and one ``searchsorted``) and keeps the one that lowers the total
    squared distance most. The candidates' distances come from one GEMM per step
    (``|x|^2 - 2 x^T c + |c|^2``, clamped at 0), in a datapoint-last layout.
    """
    N, D = X.shape[-2:]
    Xf = X.reshape(-1, N, D)
    XT = Xf.transpose(1, 2).contiguous()  # (B, D, N)
    return _seed(Xf, XT, n_components, generator, n_local_trials).reshape(*X.shape[:-2], n_components, D)


def _seed(Xf: Tensor, XT: Tensor, n_components: int, generator, n_local_trials) -> Tensor:
    """:func:`kmeans_plusplus` on Xf (B, N, D) and its transpose XT (B, D, N): centres (B, K, D)."""
    B, N, D = Xf.shape
    n_trials = n_local_trials or 2 + int(math.log(n_components))
    ar = torch.arange(B, device=Xf.device)
    xn = XT.square().sum(1, keepdim=True)  # (B, 1, N)
    # chunks of 2^15 points keep the (B, L, chunk) candidate distances in cache
    steps = chunk_slices(N, max(4 * B * n_trials * Xf.element_size(), get_max_memory() >> 15))

    def sq_dist(c: Tensor, s: slice) -> Tensor:  # c (B, L, D) -> (B, L, n) for the points s
        out = torch.baddbmm(xn[..., s], c, XT[..., s], alpha=-2)
        return out.add_(c.square().sum(-1, keepdim=True)).clamp_min_(0)

    fits = B * n_trials * N * Xf.element_size() <= get_max_memory()
    keep = torch.empty(B, n_trials, N, dtype=Xf.dtype, device=Xf.device) if fits and n_components > 1 else None
    first = torch.randint(N, (B,), generator=generator, device="cpu").to(Xf.device)
    centres = [Xf[ar, first]]
    d2 = torch.cat([sq_dist(centres[0].unsqueeze(1), s)[:, 0] for s in steps], -1)  # (B, N)
    for _ in range(1, n_components):
        cdf = d2.cumsum(-1)  # (B, N)
        total = cdf[:, -1:]
        u = torch.rand(B, n_trials, generator=generator, dtype=Xf.dtype, device="cpu").to(Xf.device)
        cand = torch.searchsorted(cdf, u * total).clamp_max_(N - 1)  # (B, L)
        cand = torch.where(total > 0, cand, (u * N).long().clamp_max_(N - 1))  # all points equal: uniform
        c = Xf[ar.unsqueeze(-1), cand]  # (B, L, D)
        if keep is None:  # (B, L, N) does not fit the bound: the chosen candidate's distances again
            pot = sum(torch.minimum(sq_dist(c, s), d2[:, None, s]).sum(-1) for s in steps)  # (B, L)
            best = pot.argmin(-1)
            d2 = torch.cat([torch.minimum(sq_dist(c[ar, best].unsqueeze(1), s)[:, 0], d2[:, s]) for s in steps], -1)
        else:  # each candidate's new distances kept: the chosen one's become d2
            pot = sum(torch.minimum(sq_dist(c, s), d2[:, None, s], out=keep[..., s]).sum(-1) for s in steps)
            best = pot.argmin(-1)
            d2 = keep[ar, best]
        centres.append(c[ar, best])  # (B, D)
    return torch.stack(centres, 1)


def _nearest(XT: Tensor, centres: Tensor) -> Tensor:
    """Index of the nearest centre: XT (B, D, N), centres (B, K, D) -> (B, N) long.

    ``argmin_k |c_k|^2 - 2 c_k^T x_n`` (``|x_n|^2`` does not change the argmin): one GEMM per
    chunk of datapoints, the K scores of a datapoint in a leading dimension so that the
    argmin vectorises over N; chunks keep the (B, K, chunk) scores below the memory bound.
    """
    B, K, _ = centres.shape
    N = XT.shape[-1]
    cn = centres.square().sum(-1, keepdim=True)  # (B, K, 1)
    out = torch.empty(B, N, dtype=torch.long, device=XT.device)
    # the first minimum (as argmin / min(dim)): K - max_k (K - k) [score_k == min]; the
    # value-only amin and amax vectorise over the points, min(dim) with indices does not
    # (2x faster in all at K = 10: 33 against 70 ms per 2e6 points, float64, one thread)
    rank = torch.arange(K, 0, -1, dtype=torch.uint8 if K < 256 else torch.int32, device=XT.device).view(1, K, 1)
    # chunks of at most 2^14 points keep the scores in cache (and below the memory bound)
    for s in chunk_slices(N, max(2 * B * K * XT.element_size(), get_max_memory() >> 14)):
        scores = torch.baddbmm(cn, centres, XT[..., s], alpha=-2)  # (B, K, n)
        first = torch.amax((scores == scores.amin(1, keepdim=True)) * rank, 1)  # (B, n): K - index
        torch.sub(K, first, out=out[:, s])
    return out.clamp_max_(K - 1)  # (a NaN score, from non-finite data, matches no minimum)


def kmeans(
    X: Tensor,
    n_components: int,
    n_iter: int = 50,
    generator: torch.Generator | None = None,
    tol: float = 1e-4,
) -> Tensor:
    """k-means++ then Lloyd iterations; returns one-hot responsibilities (..., N, K).

    X (..., N, D). Stops when no assignment changes, when the centres moved by at most
    ``tol`` times the mean variance of the data's dimensions (the sum of their squared
    shifts, scikit-learn's ``KMeans(tol=...)`` rule; per member of a batch, all must
    meet it), or after ``n_iter`` updates. Empty clusters keep their previous centre. Each iteration is one GEMM per chunk of
    datapoints (:func:`_nearest`) and one ``index_add`` for the new centres (no (N, K)
    one-hot matrix, no ``cdist``): at N = 2e6, D = 3, K = 10 about 0.1 s per iteration on
    one thread, against 1.3 s with ``cdist`` and a one-hot GEMM.
    """
    N, D = X.shape[-2:]
    batch = X.shape[:-2]
    Xf = X.reshape(-1, N, D)
    B = Xf.shape[0]
    XT = Xf.transpose(1, 2).contiguous()  # (B, D, N), shared with the seeding
    C = _seed(Xf, XT, n_components, generator, None)
    offset = (torch.arange(B, device=X.device) * n_components).unsqueeze(-1)  # (B, 1)
    if not (tol >= 0):
        raise ValueError(f"tol: must be >= 0, got {tol}")
    threshold = tol * XT.var(-1).mean(-1)  # (B,)
    assign, new = None, None
    for _ in range(n_iter):
        new = _nearest(XT, C)
        if assign is not None and bool(torch.equal(new, assign)):
            break
        assign = new
        idx = (assign + offset).reshape(-1)
        counts = torch.bincount(idx, minlength=B * n_components).view(B, n_components, 1).to(X.dtype)
        sums = torch.stack([torch.bincount(idx, XT[:, d].reshape(-1), minlength=B * n_components) for d in range(D)], -1)
        C_new = torch.where(counts > 0, sums.view(B, n_components, D) / counts.clamp_min(1), C)
        shift = (C_new - C).square().sum((-1, -2))  # (B,)
        C, new = C_new, None
        if bool((shift <= threshold).all()):
            break
    final = (new if new is not None else _nearest(XT, C)).reshape(*batch, N, 1)
    # one-hot by scatter (one pass; one_hot builds an int64 (N, K) first, 5x slower here)
    return torch.zeros(*batch, N, n_components, dtype=X.dtype, device=X.device).scatter_(-1, final, 1.0)


def responsibilities(init: str, X: Tensor, n_components: int, *, lengths: Sequence[int] | None = None,
                     generator: torch.Generator | None = None) -> Tensor:
    """Initial responsibilities of every EM fit: X (..., N, D) -> R (N, K) for ``"kbins"``
    (:func:`kbins` over the rows, demonstrations given by ``lengths``; the caller expands
    it over a batch), (..., N, K) for ``"kmeans"`` (:func:`kmeans` on X) and ``"random"``
    (:func:`random_responsibilities`)."""
    N = X.shape[-2]
    if init == "kbins":
        return kbins(N, n_components, lengths=lengths, dtype=X.dtype, device=X.device)
    if init == "kmeans":
        return kmeans(X, n_components, generator=generator)
    if init == "random":
        return random_responsibilities(X.shape[:-1], n_components, X.dtype, X.device, generator)
    raise ValueError(f"init: expected one of {INITS}, got {init!r}")


def random_responsibilities(
    shape: Sequence[int], n_components: int, dtype=None, device=None, generator: torch.Generator | None = None
) -> Tensor:
    """Random responsibilities (*shape, K), each row uniform then normalised."""
    R = torch.rand(*shape, n_components, generator=generator, dtype=dtype or torch.get_default_dtype())
    return (R / R.sum(-1, keepdim=True)).to(device)
