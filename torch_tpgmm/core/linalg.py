"""Small-matrix linear algebra for TP-GMM and TP-GMR (private; one implementation of each operation).

The products of Gaussians (3.1)-(3.3) / (4.1)-(4.3) are formed in *augmented precision*
form: with ``B_j = [A_j^{-1}, -A_j^{-1} b_j]`` and ``C_{j,i} = B_j - Z^mu_{i,j} e^T`` the
matrix ``sum_j C^T Z^Sigma_{i,j}^{-1} C = [[Lambda, -eta], [-eta^T, s]]`` holds the
product's precision ``Lambda`` (3.2), its linear term ``eta = Lambda mu`` (3.3) and
``s = sum_j |u_j|^2``; one Cholesky factor of it gives ``log|Lambda|``, the mean and the
residual ``c = s - eta^T Lambda^{-1} eta`` (module docstring of :mod:`torch_tpgmm.mixtures.tpgmm`).

The matrices are tiny ((D+1) x (D+1), D <= ~10) and there are K x (steps or datapoints)
of them, so eager PyTorch's per-call cost (3-5 us) and batched LAPACK's per-matrix cost
(~100 ns) dominate; the kernels here work column by column on whole columns of all
matrices at once (structure-of-arrays, the batch innermost). Timings in the docstrings:
CPU time, one thread, medians of 5-20 runs on the shared 2-core machine (noisy, +-20 %).

Operations (each exists once):
- :func:`soa_cholesky` (and :func:`gram_cholesky`): Cholesky of many small SPD matrices;
- :func:`packed_ldl_log_density`: the same pivots by LDL^T on packed entries (EM's hot loop);
- :func:`cholesky_unit_corner`: LAPACK Cholesky of augmented precisions (jitter on the corner);
- :func:`product_features` / :func:`product_weights`, :func:`shifted_product_features` /
  :func:`packed_weights`: the augmented precisions as one GEMM of frame-only by component-only factors;
- :func:`augmented_product_precision`: the augmented precisions built directly (new frames);
- :func:`logdet_and_residual`, :func:`thesis_log_prob_soa`: log-densities from the factors.
"""
from __future__ import annotations

import functools

import torch
from torch import Tensor

from . import gaussian as G

#: added to the corner of the augmented precision so that its Cholesky exists even when
#: the frames agree exactly (c = 0, e.g. one frame); subtracted again afterwards.
AUG_JITTER = 1.0

#: bound on the temporaries of one batched call (bytes), see :func:`set_max_memory`. 64 MiB:
#: TP-GMR + frame importance of 1e5 steps, P = 8, D = 7, K = 20 then stay under 1 GB peak RSS
#: (256 MiB: the chunks' real temporaries are ~1.5-2x the estimate, heap growth included).
DEFAULT_MAX_MEMORY = 64 * 2**20
_MAX_MEMORY = [DEFAULT_MAX_MEMORY]


def get_max_memory() -> int:
    """The bound on the temporaries of one batched call (TP-GMR, frame importance, E-steps).

    Returns
    -------
    int
        The bound in bytes (see :func:`set_max_memory`).
    """
    return _MAX_MEMORY[0]


def set_max_memory(n_bytes: int | None) -> int:
    """Set the bound on the temporaries of one batched call.

    TP-GMR, frame importance and the TP-GMM E-steps work in chunks of time steps / datapoints
    so that the temporaries of one chunk stay below ``n_bytes``. Results do not depend on it
    (bit for bit): every chunk computes exactly what the unchunked call computes for its rows.
    Inputs and outputs are not counted.

    Parameters
    ----------
    n_bytes : int or None
        The bound in bytes; None restores the default :data:`DEFAULT_MAX_MEMORY` (64 MiB).

    Returns
    -------
    int
        The previous bound.

    Raises
    ------
    ValueError
        If ``n_bytes`` is not a positive int.
    """
    if n_bytes is None:
        n_bytes = DEFAULT_MAX_MEMORY
    if isinstance(n_bytes, bool) or not isinstance(n_bytes, int) or n_bytes <= 0:
        raise ValueError(f"n_bytes: expected a positive int (bytes), got {n_bytes!r}")
    previous, _MAX_MEMORY[0] = _MAX_MEMORY[0], n_bytes
    return previous


#: chunks start at multiples of this many items (time steps / datapoints), so that a chunked
#: call computes every item bit-identically to the unchunked call. Two things in the CPU
#: kernels depend on where an item sits in a call: MKL's GEMM computes the rows of a
#: ``(rows, k) @ (k, m)`` product the same in a larger or a smaller call only when the
#: smaller one starts at a multiple of 16 rows and holds 16 rows or more (measured with MKL
#: 2024.2); torch's vectorised element-wise loops (``exp``, ``log``, ``sqrt`` from SLEEF)
#: hand the last ``numel mod (2 x vector width)`` elements of a call to a scalar loop
#: (libm), whose results may differ in the last bit. Chunks of a multiple of 64 items
#: (and a last chunk ending where the unchunked call ends) keep both the same on AVX2 and
#: AVX-512. Chunks of other sizes (e.g. 1000 steps) agree to rounding only.
CHUNK_ALIGN = 64
#: zero columns appended to a GEMM whose columns are time steps: MKL computes the last few
#: columns of a product by another kernel (they differ in the last bit from the same column
#: inside a larger call); with 16 zero columns after the data every real column comes from
#: the main kernel, whatever the call's size (measured with MKL 2024.2, float32 and float64).
GEMM_PAD_COLUMNS = 16


def chunk_slices(n: int, bytes_per_item: int, max_memory: int | None = None, align: int = CHUNK_ALIGN) -> list[slice]:
    """Split ``range(n)`` into slices whose temporaries (``bytes_per_item`` each) fit the bound.

    Slices start at multiples of ``align`` and hold at least ``align`` items (the last one
    is merged into its predecessor when shorter), so the bound may be exceeded by up to
    ``2 align`` items; one slice ``slice(0, n)`` when everything fits.
    """
    bound = get_max_memory() if max_memory is None else max_memory
    step = max(1, bound // max(1, bytes_per_item))
    if step >= n:
        return [slice(0, n)]
    step = max(align, step - step % align)
    starts = list(range(0, n, step))
    if len(starts) > 1 and n - starts[-1] < align:
        starts.pop()
    return [slice(s, e) for s, e in zip(starts, starts[1:] + [n])]


def chunked(fn, n_rows: int, bytes_per_row: int, sliced, record: bool, dim: int = 0, build=None, whole=()):
    """``fn(*build(parts))`` on the chunks of :func:`chunk_slices`, outputs joined along ``dim``.

    ``sliced``: tensors (or None) whose ``dim`` follows the rows; each chunk gets their
    rows ``s`` (``narrow``, a view) as ``parts``; ``build(parts)`` makes ``fn``'s arguments
    (default: ``parts`` themselves). ``fn`` returns a tuple of tensors (or a tensor) whose
    ``dim`` follows the rows. Each chunk's outputs are copied into preallocated outputs
    at once, so that no chunk's pieces stay behind between the next chunks' temporaries
    (heap fragmentation raised the peak RSS by ~1.7x the chunk bound; same values as cat).

    ``record`` (autograd records through ``sliced`` or ``whole``, the tensors ``fn`` reads
    through its closure, e.g. the model's parameters): the forward is the same computation
    in grad mode with nothing saved and each chunk's graph dropped with it (bit-identical
    values to the unchunked recorded call), wrapped in one autograd node whose backward
    recomputes chunk by chunk and sums the gradients (activation checkpointing by chunks).
    Nothing of a chunk outlives it in the forward, not even autograd's per-chunk nodes:
    with ``torch.utils.checkpoint`` per chunk, the kept nodes and outputs, interleaved with
    the next chunks' temporaries, fragmented the heap (1e5 TP-GMR steps with frame
    importance: 3.3 GB peak RSS instead of 0.76 GB). First-order gradients only.
    """
    steps = chunk_slices(n_rows, bytes_per_row)
    sliced = tuple(sliced)
    build = build or (lambda parts: parts)
    if len(steps) == 1:
        return fn(*build(sliced))
    if record:
        whole = tuple(t for t in whole if torch.is_tensor(t))
        flat = tuple(t for t in sliced if t is not None) + whole
        spec = [fn, steps, sliced, build, whole, dim, None]  # forward sets spec[-1]: fn returned one tensor
        out = _ChunkedRecorded.apply(spec, *flat)
        return out[0] if spec[-1] else out
    return _run_chunks(fn, steps, sliced, build, dim, n_rows)


def _narrow(sliced, s: slice, dim: int):
    return [None if t is None else t.narrow(dim, s.start, s.stop - s.start) for t in sliced]


def _run_chunks(fn, steps, sliced, build, dim, n_rows, graph_mode: bool = False):
    """Every chunk's outputs copied into preallocated outputs (see :func:`chunked`).

    ``graph_mode``: each chunk runs in grad mode, as autograd would record it (some paths
    choose their layout by grad mode; the values are those of the unchunked recorded call),
    with saved-tensor hooks that keep nothing; its nodes die with its outputs.
    """
    def run(s):
        args = build(_narrow(sliced, s, dim))
        if not graph_mode:
            return fn(*args)
        with torch.enable_grad(), torch.autograd.graph.saved_tensors_hooks(_drop, _dropped):
            return fn(*args)

    first = run(steps[0])
    single = torch.is_tensor(first)
    first = (first,) if single else tuple(first)
    outs = []
    for t in first:
        shape = list(t.shape)
        shape[dim] = n_rows
        outs.append(t.new_empty(shape))
    for s, part in zip(steps, [first] + [None] * (len(steps) - 1)):
        part = part if part is not None else run(s)
        part = (part,) if torch.is_tensor(part) else part
        with torch.no_grad():
            for o, t in zip(outs, part):
                o.narrow(dim, s.start, s.stop - s.start).copy_(t)
        del part
    return outs[0] if single else tuple(outs)


def _drop(t: Tensor) -> None:
    return None


def _dropped(_) -> Tensor:
    raise RuntimeError("chunked: the forward pass keeps no tensors for backward (its node recomputes them)")


class _ChunkedRecorded(torch.autograd.Function):
    """The autograd node of :func:`chunked` when autograd records (see there)."""

    @staticmethod
    def forward(ctx, spec, *flat):
        fn, steps, sliced, build, whole, dim, _ = spec
        ctx.spec = spec
        ctx.versions = [t._version for t in flat]  # the backward recomputes from these tensors
        out = _run_chunks(fn, steps, sliced, build, dim, sum(s.stop - s.start for s in steps), graph_mode=True)
        spec[-1] = torch.is_tensor(out)
        return (out,) if spec[-1] else tuple(out)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, *grad_out):
        fn, steps, sliced, build, whole, dim, _ = ctx.spec
        present = [t for t in sliced if t is not None]
        if [t._version for t in present + list(whole)] != ctx.versions:
            raise RuntimeError("chunked: an input of this computation was modified in place before backward "
                               "(the backward recomputes the chunks from the inputs)")
        g_sliced = [torch.zeros_like(t) if t.requires_grad else None for t in present]
        g_whole = [None] * len(whole)
        for s in steps:
            n = s.stop - s.start
            with torch.enable_grad():
                parts, leaves = [], []
                for t in sliced:
                    if t is None:
                        parts.append(None)
                        continue
                    p = t.narrow(dim, s.start, n).detach().requires_grad_(t.requires_grad)
                    parts.append(p)
                    leaves.append(p)
                out = fn(*build(parts))
                out = (out,) if torch.is_tensor(out) else tuple(out)
                pairs = [(o, g.narrow(dim, s.start, n)) for o, g in zip(out, grad_out)
                         if g is not None and o.requires_grad]
                targets = [p for p in leaves if p.requires_grad] + [w for w in whole if w.requires_grad]
                if not pairs or not targets:
                    continue
                grads = torch.autograd.grad([o for o, _ in pairs], targets, [g for _, g in pairs], allow_unused=True)
            it = iter(grads)
            for j, p in enumerate(leaves):
                if p.requires_grad:
                    g = next(it)
                    if g is not None:
                        g_sliced[j].narrow(dim, s.start, n).copy_(g)
            for j, w in enumerate(whole):
                if w.requires_grad:
                    g = next(it)
                    if g is not None:
                        g_whole[j] = g if g_whole[j] is None else g_whole[j] + g
        return (None, *g_sliced, *g_whole)


def product_features(A_inv: Tensor, b_local: Tensor, mask: Tensor) -> Tensor:
    """Frame-only features of the augmented product precision (3.2)-(3.3).

    With ``B_j = [A_j^{-1}, -A_j^{-1} b_j]`` (Dj x (D+1)) and ``C_{j,i} = B_j - Z^mu_{i,j} e^T``,
    the augmented precision ``sum_j C^T Z^Sigma^{-1} C = [[Lambda, -eta], [-eta^T, sum_j |u_j|^2]]``
    is linear in the per-component quantities ``(vec Q, Q Z^mu, Z^mu^T Q Z^mu)``, ``Q = Z^Sigma^{-1}``.
    This returns the matrix of that linear map, so that every product of every frame
    set is one GEMM with :func:`product_weights`.

    A_inv (G, P, Dj, D), b_local (G, P, Dj), mask (G, P) -> F (G, (D+1)^2, P (Dj^2 + Dj + 1)).
    """
    G_, P, Dj, D = A_inv.shape
    m = mask.to(A_inv.dtype)
    B = torch.cat([A_inv, -b_local.unsqueeze(-1)], -1) * m[..., None, None]  # (G, P, Dj, D+1)
    Bt = B.permute(0, 3, 1, 2)  # (G, a, P, c)
    kron = Bt[:, :, None, :, :, None] * Bt[:, None, :, :, None, :]  # (G, a, b, P, c, d)
    e = torch.zeros(D + 1, dtype=A_inv.dtype, device=A_inv.device)
    e[-1] = 1.0
    lin = -(Bt[:, :, None] * e[None, None, :, None, None] + Bt[:, None, :] * e[None, :, None, None, None])  # (G, a, b, P, c)
    const = (e[:, None] * e[None, :])[None, :, :, None] * m[:, None, None, :]  # (G, a, b, P)
    D1 = D + 1
    return torch.cat(
        [kron.reshape(G_, D1 * D1, -1), lin.reshape(G_, D1 * D1, -1), const.reshape(G_, D1 * D1, -1)], -1
    )


def product_weights(means: Tensor, scale_tril: Tensor) -> Tensor:
    """Component-only factor of the augmented product precision (see :func:`product_features`).

    means (*b, P, K, Dj), scale_tril (*b, P, K, Dj, Dj) -> W (*b, P (Dj^2 + Dj + 1), K) (``*b``:
    independent models, e.g. a batch of skills).
    """
    *b, P, K, Dj = means.shape
    Q = torch.cholesky_inverse(scale_tril)  # (*b, P, K, Dj, Dj): Z^Sigma^{-1}
    g = (Q @ means.unsqueeze(-1)).squeeze(-1)  # (*b, P, K, Dj)
    s = (means * g).sum(-1)  # (*b, P, K)
    n = len(b)
    return torch.cat(
        [Q.permute(*range(n), n, n + 2, n + 3, n + 1).reshape(*b, P * Dj * Dj, K),
         g.permute(*range(n), n, n + 2, n + 1).reshape(*b, P * Dj, K), s], -2
    )


def augmented_product_precision(A_inv: Tensor, b_local: Tensor, mask: Tensor, means: Tensor, scale_tril: Tensor) -> Tensor:
    """The augmented product precision built directly from frames and components.

    Same result as ``features @ weights`` (:func:`product_features`), without the
    O(G P D^2 Dj^2) feature tensor: ``Y_{j,i} = L_{i,j}^{-1} C_{j,i}`` comes from one GEMM per
    frame, the Gram ``sum_j Y^T Y`` from one batched product. Used for reproduction,
    where frames are new at every call.

    A_inv (G, P, Dj, D), b_local (G, P, Dj), mask (G, P), means (P, K, Dj),
    scale_tril (P, K, Dj, Dj) -> (G, K, D+1, D+1).
    """
    G_, P, Dj, D = A_inv.shape
    K = means.shape[1]
    m = mask.to(A_inv.dtype)
    eye = torch.eye(Dj, dtype=scale_tril.dtype, device=scale_tril.device)
    L_inv = torch.linalg.solve_triangular(scale_tril, eye.expand_as(scale_tril), upper=False)  # (P, K, Dj, Dj)
    B = torch.cat([A_inv, -b_local.unsqueeze(-1)], -1) * m[..., None, None]  # (G, P, Dj, D+1)
    Bp = B.permute(1, 2, 0, 3).reshape(P, Dj, G_ * (D + 1))
    Y = (L_inv.reshape(P, K * Dj, Dj) @ Bp).reshape(P, K, Dj, G_, D + 1)
    v = (L_inv @ means.unsqueeze(-1)).squeeze(-1)  # (P, K, Dj)
    Y[..., D] -= v.unsqueeze(-1) * m.transpose(0, 1)[:, None, None, :]  # Y is a fresh tensor
    Yk = Y.permute(1, 3, 0, 2, 4).reshape(K, G_, P * Dj, D + 1)
    return (Yk.transpose(-1, -2) @ Yk).transpose(0, 1)


def logdet_and_residual(M: Tensor) -> tuple[Tensor, Tensor]:
    """From an augmented precision ``[[Lambda, -eta], [-eta^T, s]]`` in structure-of-arrays layout.

    M (D+1, D+1, B) -> ``log|Lambda| / 2`` (B,) and ``c = s - eta^T Lambda^{-1} eta`` (B,)
    (3.2)-(3.3): :func:`soa_cholesky` of the first D columns; the last pivot, before its
    square root, is ``c`` itself, so no jitter is needed.
    Raises ``ValueError`` when ``Lambda`` is not positive definite.
    """
    n = M.shape[0]
    roots: list[Tensor] = []
    _, c = soa_cholesky(lambda j: M[j:, j], n - 1, stacked=True, schur=True, roots=roots)
    half_logdet = None
    for d in roots:  # the diagonal of the factor
        half_logdet = d[0].log() if half_logdet is None else half_logdet + d[0].log()
    if not bool(torch.isfinite(half_logdet).all()):
        raise ValueError("product precision (observed frames must be jointly full rank): not positive definite")
    return half_logdet, c[0]


def soa_cholesky(column, n_cols: int, stacked: bool | None = None, schur: bool = False,
                 roots: list | None = None):
    """Left-looking Cholesky of small SPD matrices in structure-of-arrays layout.

    ``column(j)`` returns rows ``j..n-1`` of column ``j`` of the matrices, (*S, n - j, B)
    with the batch ``B`` innermost. Returns the first ``n_cols`` columns of the lower
    factor as a tensor ``C (n_cols, *S, n, B)`` with ``C[j, ..., r, :] = L[r, j]`` for
    ``r >= j`` (entries above the diagonal are not defined), or, with ``stacked``, as a
    list of column tensors (*S, n - j, B) (rows ``j..n-1``). ``stacked`` (default: when
    autograd records) subtracts the previous columns' products as one stacked sum (no
    in-place writes, differentiable); otherwise one fused multiply-subtract per previous
    column into a preallocated factor (no temporaries). ``schur``: also return column
    ``n_cols`` updated by the first ``n_cols`` columns, before the division by its pivot's
    square root (the Schur complement's first column), as ``(C, schur_col)``. ``roots``: a
    list that receives each column's pivot square root ``L[j, j]`` (*S, 1, B).
    Non-positive pivots give NaN (callers check once).

    Why: about five vector operations per column, each over all ``S x B`` matrices at
    once. For 2e4 matrices 8 x 8 (TP-GMR with T = 1000, K = 20, D = 7) the factor takes
    2.1 ms against 5.5 ms for ``torch.linalg.cholesky_ex`` on the (2e4, 8, 8) batch, 7.7 ms
    with the copy to that matrix-last layout. For 20 matrices LAPACK wins (9 us against
    320 us): see :func:`cholesky_unit_corner`.
    """
    v = column(0)
    if stacked is None:
        stacked = torch.is_grad_enabled() and v.requires_grad
    if stacked:
        cols: list[Tensor] = []
        for j in range(n_cols + schur):
            if j:
                v = column(j)
                prev = torch.stack([c[..., j - k :, :] for k, c in enumerate(cols)])  # (j, *S, n-j, B)
                v = v - (prev * prev[..., :1, :]).sum(0)
            if j == n_cols:
                return cols, v
            d = v[..., :1, :].sqrt()
            if roots is not None:
                roots.append(d)
            cols.append(v / d)
        return cols
    C = v.new_empty(n_cols, *v.shape)
    for j in range(n_cols + schur):
        if j:
            v = column(j)
            for k in range(j):  # one fused multiply-subtract per previous column (no temporaries)
                v = torch.addcmul(v, C[k, ..., j:, :], C[k, ..., j : j + 1, :], value=-1)
        if j == n_cols:
            return C, v
        d = v[..., :1, :].sqrt()
        if roots is not None:
            roots.append(d)
        torch.div(v, d, out=C[j, ..., j:, :])
    return C


def cholesky_unit_corner(lam: Tensor, symmetrize: bool = True, inplace: bool = False) -> Tensor:
    """LAPACK Cholesky of augmented precisions ``(..., n, n)`` with :data:`AUG_JITTER` on the corner.

    The corner ``s`` is only needed to make the factor exist when ``c = 0`` (the frames
    agree exactly, e.g. one frame); the jitter changes no other entry of the factor.
    ``symmetrize``: average with the transpose first (:func:`torch_tpgmm.core.gaussian.cholesky`);
    ``False`` reads the lower triangle as it is. ``inplace``: ``lam`` is a fresh tensor
    that may be modified. Raises ``ValueError`` when a matrix is not positive definite.

    Why LAPACK here: for a few matrices (one control step, K T <= 64) one batched call
    (9 us for 20 matrices 8 x 8) beats :func:`soa_cholesky`'s ~40 eager operations
    (320 us); for thousands :func:`soa_cholesky` wins.
    """
    msg = "product precision (observed frames must be jointly full rank)"
    if inplace:
        lam[..., -1, -1] += AUG_JITTER
    else:
        n = lam.shape[-1]
        jitter = torch.zeros(n, n, dtype=lam.dtype, device=lam.device)
        jitter[-1, -1] = AUG_JITTER
        lam = lam + jitter
    if symmetrize:
        return G.cholesky(lam, msg)
    L, info = torch.linalg.cholesky_ex(lam)
    if bool(info.any()):
        raise ValueError(f"{msg}: not positive definite")
    return L


def gram_cholesky(Y: Tensor, n_cols: int) -> Tensor | list[Tensor]:
    """:func:`soa_cholesky` of the Gram ``sum_r Y_r^T Y_r``: Y (R, *S, n, B).

    Each Gram column is one product and one sum over the leading dimension R.
    """
    return soa_cholesky(lambda j: (Y[..., j:, :] * Y[..., j : j + 1, :]).sum(0), n_cols)


@functools.lru_cache(maxsize=None)
def packed_lower(n: int) -> tuple[list[int], list[int], list[int]]:
    """Column-major packed lower triangle of an n x n matrix: rows, cols, column offsets."""
    rows = [r for j in range(n) for r in range(j, n)]
    cols = [j for j in range(n) for r in range(j, n)]
    offsets = [sum(n - i for i in range(j)) for j in range(n + 1)]
    return rows, cols, offsets


def packed_ldl_log_density(lam: Tensor, row: Tensor) -> tuple[Tensor, Tensor]:
    """``log|Lambda| / 2`` and ``|w'|^2`` of augmented precisions, by an entrywise LDL^T.

    lam (S, D (D+1)/2, B): ``Lambda``'s lower triangle packed by columns (:func:`packed_lower`),
    row (S, D, B): the last row ``-eta'^T`` of ``[[Lambda, -eta'], [-eta'^T, s']]``, for S x B
    matrices. Right-looking elimination of the D columns on the entries, each a (S, B)
    tensor (one ``unbind`` per block, no strided copies): pivots ``d_j``
    (``log|Lambda| = sum_j log d_j``) and ``|w'|^2 = sum_j l_{D,j}^2 d_j = eta'^T Lambda^{-1} eta'``
    (nothing is subtracted from ``s'``, which is never needed, so no cancellation): the
    quantities of :func:`thesis_log_prob_soa`'s Cholesky, without square roots.
    Returns (half_logdet (S, B), maha (S, B)); non-positive pivots give NaN in
    half_logdet. Not for autograd (EM's hot loop runs under ``no_grad``).
    """
    D = row.shape[1]
    rows, cols, _ = packed_lower(D)
    a = dict(zip(zip(rows, cols), lam.unbind(1)))  # (r, c) -> (S, B), r < D
    a.update({(D, c): v for c, v in enumerate(row.unbind(1))})
    pivots, maha = [], None
    for j in range(D):
        inv = a[(j, j)].reciprocal()
        pivots.append(a[(j, j)])
        below = [a[(r, j)] for r in range(j + 1, D + 1)]  # rows j+1..D of column j (updated)
        scaled = [c * inv for c in below]  # l_{r,j}
        m = below[-1] * scaled[-1]  # l_{D,j}^2 d_j
        maha = m if maha is None else maha.add_(m)
        for ri, r in enumerate(range(j + 1, D + 1)):  # trailing update of columns j+1..D-1
            for ci, c in enumerate(range(j + 1, min(r, D - 1) + 1)):
                a[(r, c)] = torch.addcmul(a[(r, c)], below[ri], scaled[ci], value=-1)
    half_logdet = torch.stack(pivots).log_().sum(0).mul_(0.5)
    return half_logdet, maha


def shifted_product_features(Bz: Tensor, mask_t: Tensor | None) -> tuple[Tensor, Tensor]:
    """Per-datapoint features of the shifted augmented product precision (see :func:`thesis_log_prob_soa`).

    ``sum_j C_j^T Z^Sigma^{-1} C_j`` with ``C_j = Bz_j - Z^mu e^T = [A_j^{-1}, z_j - Z^mu]``
    is linear in the per-component ``(Q_{cd} (c <= d), Q Z^mu)``, ``Q = Z^Sigma^{-1}``
    (:func:`packed_weights`). Only the entries that are used are formed: ``Lambda``'s lower
    triangle packed by columns (quadratic in ``A^{-1}``: no linear part) and the last row
    ``(z - Z^mu)^T Q A^{-1}`` (quadratic and linear); not ``s'``. Bz (P, Dj, n, N) (zero
    where a frame is unobserved, so ``mask_t`` is not needed) ->
    F_lam (P S, D (D+1)/2, N), F_row (P (S + Dj), D, N), ``S = Dj (Dj+1)/2``.
    """
    P, Dj, n, N = Bz.shape
    D = n - 1
    rows, cols, _ = packed_lower(D)
    dev = Bz.device
    A = Bz[:, :, :D, :]  # (P, Dj, D, N): A^{-1}
    z = Bz[:, :, D, :]  # (P, Dj, N)
    ci, di = torch.triu_indices(Dj, Dj, device=dev)  # c <= d
    off = ci != di
    Ar, Ac = A[:, :, rows, :], A[:, :, cols, :]  # (P, Dj, E, N)
    quad = Ar[:, ci] * Ac[:, di]  # (P, S, E, N)
    quad[:, off] += Ar[:, di[off]] * Ac[:, ci[off]]
    qrow = z[:, ci, None, :] * A[:, di]  # (P, S, D, N)
    qrow[:, off] += z[:, di[off], None, :] * A[:, ci[off]]
    F_row = torch.cat([qrow, -A], 1)  # (P, S + Dj, D, N)
    return quad.reshape(-1, len(rows), N), F_row.reshape(-1, D, N)


_PACKED_WEIGHT_INDEX: dict = {}


def packed_weights(means: Tensor, scale_tril: Tensor) -> tuple[Tensor, Tensor]:
    """Component factors of :func:`shifted_product_features`: means (P, K, Dj), scale_tril ->
    W_lam (K, P S) (``Q_{cd}``, c <= d) and W_row (K, P (S + Dj)) (``Q_{cd}``, ``Q Z^mu``).

    These are entries of ``U^T U`` with ``U = L^{-1} [I, Z^mu]`` (one triangular solve,
    one product, one gather).
    """
    P, K, Dj = means.shape
    key = (Dj, means.device)
    idx = _PACKED_WEIGHT_INDEX.get(key)
    if idx is None:
        n = Dj + 1
        ci, di = torch.triu_indices(Dj, Dj, device="cpu").tolist()
        flat = [c * n + d for c, d in zip(ci, di)] + [c * n + Dj for c in range(Dj)]
        with torch.inference_mode(False):  # a normal tensor even when first built in EM's loop
            idx = _PACKED_WEIGHT_INDEX[key] = torch.tensor(flat, device=means.device)
    rhs = torch.cat([torch.eye(Dj, dtype=means.dtype, device=means.device).expand(P, K, Dj, Dj),
                     means.unsqueeze(-1)], -1)
    U = torch.linalg.solve_triangular(scale_tril, rhs, upper=False)  # [L^{-1}, L^{-1} Z^mu]
    M = (U.transpose(-1, -2) @ U).view(P, K, -1)  # (P, K, (Dj+1)^2): [[Q, Q mu], [mu^T Q, mu^T Q mu]]
    W = M.index_select(-1, idx).transpose(0, 1)  # (K, P, S + Dj)
    S = Dj * (Dj + 1) // 2
    return W[..., :S].reshape(K, -1), W.reshape(K, -1)


def thesis_log_prob_soa(Bz: Tensor, mask_t: Tensor | None, log_w: Tensor, means: Tensor, scale_tril: Tensor,
                         check: bool = True, features: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """Thesis E-step (3.4)/(4.4) for frames given per datapoint, in a datapoint-last layout.

    Bz (P, Dj, D+1, N) = ``[A_{n,j}^{-1}, z_{n,j}]`` (zero where frame j is unobserved at n),
    mask_t (P, 1, 1, N) float or None (all observed), log_w (K,), means (P, K, Dj),
    scale_tril (P, K, Dj, Dj) -> ``log pi_i + log N(x_n | mu_{n,i}, Sigma_{n,i})`` (K, N).
    (``z`` and ``Z^mu`` may both be shifted by the same per-frame offset.)
    ``features``: :func:`shifted_product_features` of Bz (then two GEMMs form the used
    entries of every augmented precision).
    ``check``: raise ``ValueError`` when a product precision is not positive definite
    (else NaN propagates; EM checks its log-likelihood instead).

    With ``C_{n,j,i} = [A_{n,j}^{-1}, z_{n,j} - Z^mu_{i,j}]`` the matrix
    ``sum_j C^T Z^Sigma_{i,j}^{-1} C = [[Lambda, -eta'], [-eta'^T, s']]`` is the augmented
    precision of the product (3.2)-(3.3) shifted to ``x_n``; its Cholesky factor's last row
    ``w'`` (``L_Lambda w' = eta'``) gives the Mahalanobis distance
    ``(x_n - mu)^T Lambda (x_n - mu) = |w'|^2`` directly (no cancellation) and its diagonal
    ``log|Lambda| / 2``. The matrix comes from one GEMM with the packed features, or (no
    features) as the Gram of ``Y = L^{-1} C`` (one GEMM per frame).
    """
    P, Dj, n, N = Bz.shape
    D = n - 1
    K = means.shape[1]
    if features is not None:
        F_lam, F_row = features
        W_lam, W_row = packed_weights(means, scale_tril)
        lam = (W_lam @ F_lam.view(F_lam.shape[0], -1)).view(K, -1, N)  # (K, D (D+1)/2, N)
        row = (W_row @ F_row.view(F_row.shape[0], -1)).view(K, D, N)  # (K, D, N)
        if torch.is_grad_enabled() and (lam.requires_grad or row.requires_grad):
            _, _, off = packed_lower(D)
            C = soa_cholesky(lambda j: torch.cat([lam[:, off[j] : off[j + 1]], row[:, j : j + 1]], 1), D)
        else:  # EM's hot loop: the same quantities by an entrywise LDL^T (fewer, larger operations)
            half_logdet, maha = packed_ldl_log_density(lam, row)
            if check and not bool(torch.isfinite(half_logdet).all()):
                raise ValueError("product precision (observed frames must be jointly full rank): not positive definite")
            lp = torch.add(half_logdet, maha, alpha=-0.5)
            return lp.add_((log_w - 0.5 * D * G.LOG_2PI).unsqueeze(-1))
    else:
        # bounded memory: Y (P Dj, K, n, chunk) per chunk of datapoints, bit-identical to one call
        per_point = Bz.element_size() * (3 * P * Dj * K * n + 2 * K * n * n + P * Dj * n)
        record = torch.is_grad_enabled() and any(t.requires_grad for t in (Bz, log_w, means, scale_tril))
        fn = functools.partial(_thesis_log_prob_gram, log_w=log_w, means=means, scale_tril=scale_tril, check=check)
        return chunked(fn, N, per_point, (Bz, mask_t), record, dim=-1, whole=(log_w, means, scale_tril))
    return _log_prob_from_factor(C, D, log_w, check)


def _thesis_log_prob_gram(Bz: Tensor, mask_t: Tensor | None, log_w: Tensor, means: Tensor, scale_tril: Tensor,
                          check: bool) -> Tensor:
    """:func:`thesis_log_prob_soa` without features, for one chunk of datapoints: (K, n).

    ``Y = L^{-1} C`` from one GEMM per frame with the datapoints' rows ``(m, c)`` as the
    GEMM's rows (so a datapoint's values do not depend on how many the call holds, see
    :data:`CHUNK_ALIGN`), then the Gram's Cholesky factor in the datapoint-last layout.
    """
    P, Dj, n, N = Bz.shape
    D = n - 1
    K = means.shape[1]
    eye = torch.eye(Dj, dtype=scale_tril.dtype, device=scale_tril.device)
    L_inv = torch.linalg.solve_triangular(scale_tril, eye.expand_as(scale_tril), upper=False)  # (P, K, Dj, Dj)
    Lr = L_inv.transpose(1, 2).reshape(P, Dj * K, Dj)  # rows (d, i)
    Bt = Bz.permute(0, 3, 2, 1).reshape(P, N * n, Dj)  # rows (m, c)
    Y = torch.bmm(Bt, Lr.transpose(1, 2)).view(P, N, n, Dj, K).permute(0, 3, 4, 2, 1).contiguous()  # (P, Dj, K, n, N)
    v = (L_inv @ means.unsqueeze(-1)).squeeze(-1).transpose(1, 2).unsqueeze(-1)  # (P, Dj, K, 1): L^{-1} Z^mu
    if mask_t is not None:
        v = v * mask_t
    last = Y[:, :, :, D, :] - v  # (P, Dj, K, N)
    if torch.is_grad_enabled() and (last.requires_grad or Y.requires_grad):
        Y = torch.cat([Y[:, :, :, :D, :], last.unsqueeze(3)], 3)
    else:
        Y[:, :, :, D, :] = last
    return _log_prob_from_factor(gram_cholesky(Y.view(P * Dj, K, n, N), D), D, log_w, check)


def _log_prob_from_factor(C, D: int, log_w: Tensor, check: bool) -> Tensor:
    """``log pi + log N`` (K, N) from the factor columns of the shifted augmented precisions."""
    if isinstance(C, list):
        w = torch.stack([c[:, -1, :] for c in C])  # (D, K, N)
        diag = torch.stack([c[:, 0, :] for c in C])
    else:
        w = C[:, :, D, :]
        diag = C.diagonal(dim1=0, dim2=2).movedim(-1, 0)  # (D, K, N)
    half_logdet = diag.log().sum(0)
    if check and not bool(torch.isfinite(half_logdet).all()):
        raise ValueError("product precision (observed frames must be jointly full rank): not positive definite")
    lp = torch.add(half_logdet, w.square().sum(0), alpha=-0.5)
    return lp.add_((log_w - 0.5 * D * G.LOG_2PI).unsqueeze(-1))


def augmented_product_cholesky(features: Tensor, weights: Tensor, D: int) -> Tensor:
    """Cholesky factor of the augmented product precision, per frame set and component.

    features (G, (D+1)^2, F), weights (F, K) -> L_aug (G, K, D+1, D+1) with
    ``L_aug[..., :D, :D]`` the Cholesky factor of ``Lambda`` (3.2), last row
    ``[-w^T, r]`` where ``L w = eta`` (so ``mu = L^{-T} w``, (3.3)) and
    ``r^2 = c + jitter``, ``c = sum_j |u_j|^2 - |w|^2`` (module docstring).
    """
    G_ = features.shape[0]
    K = weights.shape[-1]
    lam = (features @ weights).reshape(G_, D + 1, D + 1, K).permute(0, 3, 1, 2)
    return cholesky_unit_corner(lam)
