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

from ..core.linalg import chunk_slices, get_max_memory
from ..core.validation import check_lengths, torch_generator

__all__ = ["INITS", "WARM_START", "check_init", "kbins", "kmeans", "kmeans_plusplus", "random_responsibilities",
           "responsibilities", "member_generators", "member_responsibilities"]

#: the initialisers every EM fit offers (``init=``)
INITS = ("kbins", "kmeans", "random")
#: the ``init`` of a warm start: EM starts from the model's current (fitted) parameters
WARM_START = "none"


def check_init(init, warm_start: bool = True) -> str:
    """The one check of an ``init`` argument.

    Parameters
    ----------
    init : str
        One of :data:`INITS`, or :data:`WARM_START` (``"none"``) where allowed.
    warm_start : bool, default True
        Whether the model supports a warm start.

    Returns
    -------
    str

    Raises
    ------
    ValueError
        Naming ``init`` for anything else.
    """
    allowed = INITS + ((WARM_START,) if warm_start else ())
    if not isinstance(init, str) or init not in allowed:
        raise ValueError(f"init: expected one of {allowed}, got {init!r}")
    return init


def demo_index(lengths: Sequence[int], device=None) -> Tensor:
    """Index of the demonstration each datapoint belongs to: (N,) long."""
    return torch.repeat_interleave(
        torch.arange(len(lengths), device=device), torch.as_tensor(lengths, device=device)
    )


def kbins(N: int, n_components: int, *, lengths: Sequence[int] | None = None, dtype=None, device=None) -> Tensor:
    """Equal time slices of each demonstration ("equal time intervals", 4.1): one-hot responsibilities.

    Datapoint ``t`` of a demonstration of length ``T_m`` goes to slice ``floor(K t / T_m)``.

    Parameters
    ----------
    N : int
        Number of datapoints.
    n_components : int
        K.
    lengths : sequence of int, optional
        Demonstration lengths summing to N (one demonstration if None).
    dtype : torch.dtype, optional
        Default: torch's default dtype.
    device : torch.device or str, optional

    Returns
    -------
    Tensor (N, K)

    Raises
    ------
    ValueError
        Naming ``lengths`` when they do not sum to N or the longest is shorter than K.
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


def kmeans_plusplus(X: Tensor, n_components: int, random_state: int | torch.Generator | None = None,
                    n_local_trials: int | None = None) -> Tensor:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii 2007), batched over leading dims.

    The loop is over the K seeds only. Each step draws ``n_local_trials`` candidates with
    probability proportional to the squared distance to the nearest seed so far (inverse CDF: one
    ``cumsum`` and one ``searchsorted``) and keeps the one that lowers the total squared distance
    most. The candidates' squared distances ``|x|^2 - 2 x^T c + |c|^2`` are one GEMM per chunk of
    datapoints on the augmented datapoints ``[x; 1; |x|^2]``, clamped into ``[0, d2]``.

    Parameters
    ----------
    X : Tensor (..., N, D)
        Data.
    n_components : int
        K.
    random_state : None, int or torch.Generator, default None
        The randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).
    n_local_trials : int, optional
        Candidates per seed (default ``2 + int(log K)``, scikit-learn's choice).

    Returns
    -------
    Tensor (..., K, D)
        The seeds, rows of X.
    """
    N, D = X.shape[-2:]
    Xf = X.reshape(-1, N, D)
    W = _augmented(Xf, None)
    L = n_local_trials or 2 + int(math.log(n_components))
    B = Xf.shape[0]
    keep = _new(Xf, B, L, N) if B * L * N * Xf.element_size() <= get_max_memory() and n_components > 1 else None
    return _seed(Xf, W, n_components, torch_generator(random_state), L, keep).reshape(*X.shape[:-2], n_components, D)


def _new(X: Tensor, *shape: int) -> Tensor:
    return torch.empty(*shape, dtype=X.dtype, device=X.device)


def _augmented(Xf: Tensor, out: Tensor | None) -> Tensor:
    """Datapoints last, augmented: W (B, D + 2, N) = ``[x; 1; |x|^2]`` from Xf (B, N, D).

    With ``c~ = [-2 c; |c|^2; 1]`` one GEMM ``c~^T W`` gives the squared distances
    ``|x|^2 - 2 x^T c + |c|^2`` (the seeding); with ``[-2 c; |c|^2]`` against the first
    ``D + 1`` rows, the scores whose argmin is the nearest centre (Lloyd). ``|x|^2`` is
    filled chunk by chunk (no (B, D, N) temporary). ``out`` (B, D + 2, N) to fill, or None.
    """
    B, N, D = Xf.shape
    W = _new(Xf, B, D + 2, N) if out is None else out
    W[:, :D].copy_(Xf.transpose(1, 2))
    W[:, D].fill_(1)
    for s in chunk_slices(N, 2 * D * Xf.element_size() * B, align=1 << 10):
        x = W[:, :D, s]
        torch.sum(x * x, 1, out=W[:, D + 1, s])
    return W


def _seed(Xf: Tensor, W: Tensor, n_components: int, generator, n_trials: int, keep: Tensor | None) -> Tensor:
    """:func:`kmeans_plusplus` on Xf (B, N, D) and W = :func:`_augmented` (B, D + 2, N): centres (B, K, D).

    ``keep`` (B, L, N) (contiguous), when given, holds every candidate's new distances, so that
    the chosen one's become ``d2`` without being recomputed; None recomputes them (bounded memory).
    """
    B, N, D = Xf.shape
    ar = torch.arange(B, device=Xf.device)
    # chunks of 2^15 points keep the (B, L, chunk) candidate distances in cache
    steps = chunk_slices(N, max(4 * B * n_trials * Xf.element_size(), get_max_memory() >> 15))
    zero = torch.zeros((), dtype=Xf.dtype, device=Xf.device)

    def aug(c: Tensor) -> Tensor:  # centres c (B, L, D) -> [-2 c, |c|^2, 1] (B, L, D + 2)
        return torch.cat([-2 * c, c.square().sum(-1, keepdim=True), torch.ones_like(c[..., :1])], -1)

    def new_d2(c: Tensor, d2: Tensor | None, out: Tensor) -> Tensor:
        """min(d2, |x - c|^2), clamped at 0, for one centre per member c (B, D) into out (B, N)."""
        ca = aug(c.unsqueeze(1))
        for s in steps:
            sq = torch.bmm(ca, W[..., s])[:, 0]
            torch.clamp(sq, min=zero, max=None if d2 is None else d2[:, s], out=out[:, s])
        return out

    first = torch.randint(N, (B,), generator=generator, device="cpu").to(Xf.device)
    centres = [Xf[ar, first]]
    d2 = new_d2(centres[0], None, _new(Xf, B, N))  # (B, N)
    cdf = _new(Xf, B, N) if n_components > 1 else None
    for _ in range(1, n_components):
        torch.cumsum(d2, -1, out=cdf)  # (B, N)
        total = cdf[:, -1:]
        u = torch.rand(B, n_trials, generator=generator, dtype=Xf.dtype, device="cpu").to(Xf.device)
        cand = torch.searchsorted(cdf, u * total).clamp_max_(N - 1)  # (B, L)
        cand = torch.where(total > 0, cand, (u * N).long().clamp_max_(N - 1))  # all points equal: uniform
        c = Xf[ar.unsqueeze(-1), cand]  # (B, L, D)
        ca = aug(c)
        pot = 0
        for s in steps:  # each candidate's potential sum_n min(d2_n, |x_n - c|^2) (B, L)
            sq = torch.bmm(ca, W[..., s])  # (B, L, n)
            out = keep[..., s] if keep is not None else sq
            pot = pot + torch.clamp(sq, min=zero, max=d2[:, None, s], out=out).sum(-1)
        best = pot.argmin(-1)  # (B,)
        if keep is None:  # (B, L, N) does not fit the bound: the chosen candidate's distances again
            d2 = new_d2(c[ar, best], d2, d2)  # in place: each element reads only itself
        else:  # each candidate's new distances kept: the chosen one's become d2
            torch.index_select(keep.view(B * n_trials, N), 0, ar * n_trials + best, out=d2)
        centres.append(c[ar, best])  # (B, D)
    return torch.stack(centres, 1)


def _nearest(W: Tensor, centres: Tensor, out: Tensor | None = None) -> Tensor:
    """Index of the nearest centre: W = :func:`_augmented` (B, D + 2, N), centres (B, K, D) -> (B, N) long.

    ``argmin_k |c_k|^2 - 2 c_k^T x_n`` (``|x_n|^2`` does not change the argmin): one GEMM per
    chunk of datapoints against ``[x; 1]``, the K scores of a datapoint in a leading dimension
    so that the argmin vectorises over N; chunks keep the (B, K, chunk) scores below the
    memory bound. ``out`` (B, N) long to write into, or None.
    """
    B, K, D = centres.shape
    N = W.shape[-1]
    ca = torch.cat([-2 * centres, centres.square().sum(-1, keepdim=True)], -1)  # (B, K, D + 1)
    Wx = W[:, : D + 1]
    if out is None:
        out = torch.empty(B, N, dtype=torch.long, device=W.device)
    # the first minimum (as argmin / min(dim)): K - max_k (K - k) [score_k == min]; the
    # value-only amin and amax vectorise over the points, min(dim) with indices does not
    # (2x faster in all at K = 10: 33 against 70 ms per 2e6 points, float64, one thread)
    rank = torch.arange(K, 0, -1, dtype=torch.uint8 if K < 256 else torch.int32, device=W.device).view(1, K, 1)
    # chunks of at most 2^14 points keep the scores in cache (and below the memory bound)
    for s in chunk_slices(N, max(2 * B * K * W.element_size(), get_max_memory() >> 14)):
        scores = torch.bmm(ca, Wx[..., s])  # (B, K, n)
        first = torch.amax((scores == scores.amin(1, keepdim=True)) * rank, 1)  # (B, n): K - index
        torch.sub(K, first, out=out[:, s])
    return out.clamp_max_(K - 1)  # (a NaN score, from non-finite data, matches no minimum)


def kmeans(
    X: Tensor,
    n_components: int,
    n_iter: int = 50,
    random_state: int | torch.Generator | None = None,
    tol: float = 1e-4,
) -> Tensor:
    """k-means++ (:func:`kmeans_plusplus`) then Lloyd iterations: one-hot responsibilities.

    Stops when no assignment changes, when the centres moved by at most ``tol`` times the mean
    variance of the data's dimensions (the sum of their squared shifts, scikit-learn's
    ``KMeans(tol=...)`` rule; per member of a batch, all must meet it), or after ``n_iter``
    updates. Empty clusters keep their previous centre. Each iteration is one GEMM per chunk of
    datapoints and one ``bincount`` per dimension for the new centres (no (N, K) one-hot matrix,
    no ``cdist``). The output doubles as workspace when large enough (fresh pages cost as much as
    the arithmetic at N = 2e6).

    Parameters
    ----------
    X : Tensor (..., N, D)
        Data.
    n_components : int
        K.
    n_iter : int, default 50
        Lloyd updates at most.
    random_state : None, int or torch.Generator, default None
        The seeding's randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).
    tol : float, default 1e-4
        Relative tolerance on the centres' shift (>= 0).

    Returns
    -------
    Tensor (..., N, K)
        One-hot.

    Raises
    ------
    ValueError
        Naming ``tol`` when negative.
    """
    N, D = X.shape[-2:]
    if not (tol >= 0):
        raise ValueError(f"tol: must be >= 0, got {tol}")
    batch = X.shape[:-2]
    K = n_components
    Xf = X.reshape(-1, N, D)
    B = Xf.shape[0]
    L = 2 + int(math.log(K))
    R = _new(Xf, B, N, K)
    flat = R.view(-1)
    nW, nkeep = B * (D + 2) * N, (B * L * N if K > 1 else 0)
    if nW + nkeep <= flat.numel():  # workspace carved out of the output (not yet written)
        W = _augmented(Xf, flat[:nW].view(B, D + 2, N))
        keep = flat[nW : nW + nkeep].view(B, L, N) if K > 1 else None
    else:
        W = _augmented(Xf, None)
        keep = _new(Xf, B, L, N) if K > 1 and nkeep * Xf.element_size() <= get_max_memory() else None
    C = _seed(Xf, W, K, torch_generator(random_state), L, keep)
    del keep
    offset = (torch.arange(B, device=X.device) * K).unsqueeze(-1)  # (B, 1)
    # tol times the mean (unbiased) variance of the dimensions, by chunks (no (B, D, N) temporary)
    mean = W[:, :D].mean(-1, keepdim=True)  # (B, D, 1)
    ss = sum(((W[:, :D, s] - mean) ** 2).sum((-1, -2)) for s in chunk_slices(N, 2 * B * D * X.element_size(), align=1 << 10))
    threshold = tol * ss / ((N - 1) * D) if N > 1 else torch.full((B,), float("nan"), dtype=X.dtype, device=X.device)
    buffers = [torch.empty(B, N, dtype=torch.long, device=X.device) for _ in range(2)]
    assign, new = None, None
    for it in range(n_iter):
        new = _nearest(W, C, out=buffers[it % 2])
        if assign is not None and bool(torch.equal(new, assign)):
            break
        assign = new
        idx = (assign + offset).reshape(-1)
        counts = torch.bincount(idx, minlength=B * K).view(B, K, 1).to(X.dtype)
        sums = torch.stack([torch.bincount(idx, W[:, d].reshape(-1), minlength=B * K) for d in range(D)], -1)
        C_new = torch.where(counts > 0, sums.view(B, K, D) / counts.clamp_min(1), C)
        shift = (C_new - C).square().sum((-1, -2))  # (B,)
        C, new = C_new, None
        if bool((shift <= threshold).all()):
            break
    final = new if new is not None else _nearest(W, C, out=buffers[1] if assign is buffers[0] else buffers[0])
    del W
    # one-hot by scatter (one pass; one_hot builds an int64 (N, K) first, 5x slower here)
    R.zero_().scatter_(-1, final.unsqueeze(-1), 1.0)
    return R.reshape(*batch, N, K)


def responsibilities(init: str, X: Tensor, n_components: int, *, lengths: Sequence[int] | None = None,
                     random_state: int | torch.Generator | None = None) -> Tensor:
    """Initial responsibilities of every EM fit (the initialisers of the module docstring).

    Parameters
    ----------
    init : {"kbins", "kmeans", "random"}
        A checked ``init`` (:func:`check_init`).
    X : Tensor (..., N, D)
        Data.
    n_components : int
        K.
    lengths : sequence of int, optional
        Demonstration lengths for ``"kbins"``.
    random_state : None, int or torch.Generator, default None
        The randomness of ``"kmeans"`` and ``"random"`` (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).

    Returns
    -------
    Tensor (N, K) or (..., N, K)
        (N, K) for ``"kbins"`` (the caller expands it over a batch), (..., N, K) otherwise.

    Raises
    ------
    ValueError
        Naming ``init`` when unknown, ``lengths`` as :func:`kbins`.
    """
    N = X.shape[-2]
    if init == "kbins":
        return kbins(N, n_components, lengths=lengths, dtype=X.dtype, device=X.device)
    if init == "kmeans":
        return kmeans(X, n_components, random_state=random_state)
    if init == "random":
        return random_responsibilities(X.shape[:-1], n_components, X.dtype, X.device, random_state)
    raise ValueError(f"init: expected one of {INITS}, got {init!r}")  # callers pass a checked init


def random_responsibilities(
    shape: Sequence[int], n_components: int, dtype=None, device=None, random_state: int | torch.Generator | None = None
) -> Tensor:
    """Random soft responsibilities (scikit-learn's ``init_params="random"``): uniform draws, each
    row normalised.

    Parameters
    ----------
    shape : sequence of int
        Leading shape ``(..., N)``.
    n_components : int
        K.
    dtype : torch.dtype, optional
    device : torch.device or str, optional
    random_state : None, int or torch.Generator, default None
        The randomness (drawn on the CPU, then moved) (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).

    Returns
    -------
    Tensor (*shape, K)
        Rows sum to one.
    """
    # drawn on the CPU (the generator's device), so a random_state gives the same start on every device
    R = torch.rand(*shape, n_components, generator=torch_generator(random_state), dtype=dtype or torch.get_default_dtype(),
                   device="cpu")
    return (R / R.sum(-1, keepdim=True)).to(device)


def member_generators(random_state, n_members: int) -> list | None:
    """The randomness of a batch of independent models fitted in one call: an int ``random_state``
    gives every member its own generator seeded with it, so member ``b`` draws what the fit of its
    data alone with the same ``random_state`` draws (a batched fit equals separate fits).

    Parameters
    ----------
    random_state : None, int or torch.Generator
        A checked value (:func:`~torch_tpgmm.core.validation.check_random_state`).
    n_members : int
        Members of the batch (the product of ``batch_shape``).

    Returns
    -------
    list of torch.Generator or None
        ``n_members`` generators for an int; None otherwise (the members then draw one after the
        other from the one generator, or from torch's global one).
    """
    if isinstance(random_state, int) and not isinstance(random_state, bool):
        return [torch.Generator().manual_seed(int(random_state)) for _ in range(n_members)]
    return None


def member_responsibilities(init: str, X: Tensor, n_components: int, *, lengths: Sequence[int] | None,
                            generators: list | None, random_state: torch.Generator | None) -> Tensor:
    """Initial responsibilities (:func:`responsibilities`) of every member of a batch of models,
    each drawn as the fit of its data alone would draw them (once per EM run, not per iteration).

    Parameters
    ----------
    init : {"kbins", "kmeans", "random"}
        A checked ``init``.
    X : Tensor (*b, N, D)
        Every member's data (``b`` may be empty: one model).
    n_components : int
        K.
    lengths : sequence of int or None
        Demonstration lengths for ``"kbins"`` (shared by the members).
    generators : list of torch.Generator or None
        One per member (:func:`member_generators`), or None.
    random_state : torch.Generator or None
        Used by every member in turn when ``generators`` is None.

    Returns
    -------
    Tensor (*b, N, K)
        (N, K) of :func:`responsibilities` itself for one model (``b = ()``).
    """
    b, N = X.shape[:-2], X.shape[-2]
    if not b:  # one model: the initialiser as it is
        return responsibilities(init, X, n_components, lengths=lengths, random_state=random_state)
    if init == "kbins":  # the same slices for every member
        return kbins(N, n_components, lengths=lengths, dtype=X.dtype, device=X.device).expand(*b, N, n_components)
    flat = X.reshape(-1, N, X.shape[-1])
    R = [responsibilities(init, flat[i], n_components, lengths=lengths,
                          random_state=generators[i] if generators is not None else random_state)
         for i in range(flat.shape[0])]
    return torch.stack(R).reshape(*b, N, n_components)
