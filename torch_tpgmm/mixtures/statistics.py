"""EM from sufficient statistics summed over chunks of data and over processes.

The E-step of every Gaussian mixture reaches the M-step only through sums over datapoints
(thesis (3.5)-(3.6) for TP-GMM, (4.5)-(4.6) with missing frames, (5.12) wrapped; Dempster et
al. 1977). For component ``i`` (and frame ``j``), with responsibilities ``gamma_ni`` and the
observed set ``W_j`` of frame ``j``:

    N_i = sum_n gamma_ni,                         N_ij = sum_{n in W_j} gamma_ni,       (S.1)
    S1_ij = sum_{n in W_j} gamma_ni z_nj,         S2_ij = sum_{n in W_j} gamma_ni z_nj z_nj^T,  (S.2)
    pi_i = N_i / N,  Z^mu_ij = S1_ij / N_ij,  Z^Sigma_ij = S2_ij / N_ij - Z^mu_ij Z^mu_ij^T + reg I   (3.5)-(3.6)

with ``z`` the data (GMM), their local projections (TP-GMM) or the lattice replicas (wrapped),
centred by the data's mean so that the one-pass covariance (3.6) loses little to cancellation.
Its rounding bound is checked exactly as :func:`~torch_tpgmm.mixtures.gmm.em_m_step` checks it;
where it fails (and always in float32 and for diagonal covariances, as in memory) a second pass
sums the residuals ``sum_n gamma_ni (z_n - mu_i)(z_n - mu_i)^T``. So the fit equals the in-memory
fit up to the order of the floating-point sums (1e-10 in float64, tests/test_distributed.py and
tests/test_streaming.py).

The statistics of one chunk are computed from that chunk alone, summed over the chunks of a
pass and over the ranks (:mod:`torch_tpgmm.mixtures.distributed`): memory is bounded by one
chunk (plus its responsibilities) when the chunks are read from disk each pass, and a pass is
one EM iteration. Before EM, one pass (two for the GMM's float64 fast path) gathers the
constants: N, the data's mean (the centring shift), its range, and ``max_n |x_n - shift|^2``.

Steps classes (the ``_em_*`` protocol of :class:`~torch_tpgmm.mixtures.base.BaseMixture`):
:class:`GMMStatistics`, :class:`WrappedGMMStatistics`, :class:`TPGMMStatistics`. A chunk is a
tensor (or NumPy array) ``X (n, D)`` or a tuple ``(X, lengths)``; for TP-GMM ``(X, frames)`` or
``(X, frames, lengths)``. ``lengths`` (the demonstrations inside the chunk, for k-bins and
frames per demonstration) is given with every chunk or with none (then all the data, in chunk
order and rank order, is one demonstration).
"""
from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Callable, Iterable

import numpy as np
import torch
from torch import Tensor

from ..core import gaussian as G
from ..core.validation import check_data, check_lengths
from . import initialisation as initialisers
from .base import data_range
from .distributed import LocalReducer
from .gmm import EM_CHUNK, _two_pass_covariances, em_e_step, em_e_step_quadratic, quadratic_features

__all__ = ["moments_m_step", "GMMStatistics", "WrappedGMMStatistics", "TPGMMStatistics", "statistics_steps"]


def moments_m_step(nk: Tensor, S1: Tensor, S2: Tensor | None, reg_covar: float, covariance_type: str,
                   residual: Callable[[Tensor], Tensor]) -> tuple[Tensor, Tensor]:
    """M-step (3.5)-(3.6) / (4.5)-(4.6) from summed statistics (S.1)-(S.2): means and Cholesky factors.

    ``mu_i = S1_i / N_i``, ``Sigma_i = S2_i / N_i - mu_i mu_i^T + reg_covar I`` (one pass), or
    ``Sigma_i = residual(mu)_i / N_i + reg_covar I`` (two passes) where the one-pass form is not
    accurate enough; ``N_i`` gets ``10 eps`` (an empty component stays finite), as in
    :func:`~torch_tpgmm.mixtures.gmm.em_m_step`.

    Parameters
    ----------
    nk : Tensor (..., K)
        Sums of the responsibilities (over ``W_j`` for a TP-GMM frame: leading dim P).
    S1 : Tensor (..., K, D)
        First moments of the centred data.
    S2 : Tensor (..., K, D*D) or None
        Second moments of the centred data (flattened ``z z^T``); None: always two passes.
    reg_covar : float
        Added to the diagonal of every covariance.
    covariance_type : {"full", "diag"}
    residual : callable
        ``residual(mu (..., K, D))`` -> the residual sums ``sum_n gamma_ni (z_n - mu_i)(z_n - mu_i)^T``
        (..., K, D, D) for ``"full"``, ``sum_n gamma_ni (z_n - mu_i)^2`` (..., K, D) for ``"diag"``,
        summed over every chunk and rank (a second pass over the data).

    Returns
    -------
    means : Tensor (..., K, D)
    scale_tril : Tensor (..., K, D, D)
        Lower Cholesky factors of the covariances (diagonal for ``"diag"``).

    Raises
    ------
    ValueError
        ``covariances (increase reg_covar)``: a covariance is not positive definite.

    Notes
    -----
    The one-pass covariance is kept only while its cancellation bound ``eps |E[z z^T]| / var`` is
    below 1e-10 and its Cholesky factorisation succeeds (the rule of ``em_m_step``, so the two agree
    on which form they use); float32 never meets the bound, hence two passes there, as in memory.
    """
    D = S1.shape[-1]
    eps = torch.finfo(S1.dtype).eps
    nk = nk + 10 * eps
    mu = S1 / nk.unsqueeze(-1)
    eye = torch.eye(D, dtype=S1.dtype, device=S1.device)
    if covariance_type == "diag":
        var = residual(mu) / nk.unsqueeze(-1) + reg_covar
        return mu, torch.diag_embed(var.sqrt())
    cov = None
    if S2 is not None:
        S2n = S2.unflatten(-1, (D, D)) / nk[..., None, None]
        cov = S2n - mu.unsqueeze(-1) * mu.unsqueeze(-2)
        var = cov.diagonal(dim1=-2, dim2=-1)
        scale = S2n.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True)
        if bool((var * (1e-10 / (16 * D * eps)) > scale).all()):
            L, info = torch.linalg.cholesky_ex(cov + reg_covar * eye)
            if bool((info == 0).all()):
                return mu, L
    cov = residual(mu) / nk[..., None, None]
    return mu, G.cholesky(cov + reg_covar * eye, "covariances (increase reg_covar)")


def _as_tensor(x, name: str) -> Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not torch.is_tensor(x):
        raise ValueError(f"{name}: expected a tensor or a NumPy array, got {type(x).__name__}")
    return x


class _Steps:
    """Shared machinery: passes over the chunks, the constants pass, initial responsibilities.

    ``source``: a re-iterable of raw chunks (each pass iterates it again); ``cache``: keep the
    prepared chunks (and the last responsibilities) in memory between passes (the data of a
    distributed fit are in memory anyway); else every pass prepares each chunk again, and the
    memory is one chunk's.
    """

    def __init__(self, model, source: Iterable, reducer: LocalReducer | None = None, cache: bool = False):
        self.model = model
        self.source = source
        self.reducer = reducer or LocalReducer()
        self.cache = cache
        self._prepared: list | None = None
        self._kept: dict = {}
        self._generator = None
        self.n_components = getattr(model, "n_components", None) or model.n_states
        self.covariance_type = getattr(model, "covariance_type", "full")

    # ---------------------------------------------------------------- raw chunks
    def _raw(self):
        n = 0
        for raw in self.source:
            yield self._check_chunk(raw)
            n += 1
        if n == 0 and self.reducer.world_size == 1:
            raise ValueError("chunks: the iterable yielded no chunk (a one-shot iterator can be read only once: "
                             "pass a re-iterable, e.g. a list or a DataLoader)")

    def _summarise(self) -> None:
        """The constants pass: N, lengths per chunk, the centring shift, the data range."""
        counts, lengths, parts = [], [], []
        error = None
        try:
            for ch in self._raw():
                counts.append(ch.n)
                lengths.append(ch.lengths)
                parts.append(self._summary(ch))
        except ValueError as exc:
            error = exc
        if self.reducer.world_size > 1:  # a bad shard on one rank: every rank raises (none waits in a collective)
            errors = self.reducer.objects(None if error is None else str(error))
            bad = [(r, e) for r, e in enumerate(errors) if e is not None]
            if bad:
                raise ValueError(f"{bad[0][1]} (in the data of rank {bad[0][0]})") from error
        elif error is not None:
            raise error
        if not counts and self.reducer.world_size == 1:
            raise ValueError("chunks: no data")
        has = {lg is not None for lg in lengths}
        has = set().union(*self.reducer.objects(sorted(has)))
        if len(has) > 1:
            raise ValueError("lengths: give lengths with every chunk or with none")
        self.with_lengths = has == {True}
        self.chunk_counts = counts
        n_local = sum(counts)
        self.rank_counts = self.reducer.counts(n_local)
        self.N = sum(self.rank_counts)
        self.offset = sum(self.rank_counts[: self.reducer.rank])
        K = self.n_components
        if self.N < K:
            raise ValueError(f"X: {self.N} datapoints, need at least {K}")
        if self.model.init == "kbins":
            longest = max((max(lg) for lg in lengths if lg is not None), default=0) if self.with_lengths else self.N
            longest = max(int(v) for v in self.reducer.objects(int(longest)))
            if longest < K:
                raise ValueError(f"lengths: the longest demonstration ({longest} points) is shorter than "
                                 f"n_components={K}; k-bins needs one point per slice")
        self._finish_summary(parts)

    def _chunks(self):
        """The prepared chunks of one pass (index, chunk)."""
        if self._prepared is not None:
            yield from enumerate(self._prepared)
            return
        out = [] if self.cache else None
        for i, ch in enumerate(self._raw()):
            c = self._prepare_chunk(ch)
            if out is not None:
                out.append(c)
            yield i, c
        if out is not None:
            self._prepared = out

    def _pass(self, fn) -> tuple:
        """``sum`` over the chunks and the ranks of ``fn(index, chunk) -> tuple of tensors``."""
        total = None
        for i, c in self._chunks():
            part = fn(i, c)
            total = part if total is None else tuple(a + b for a, b in zip(total, part))
        if total is None:  # a rank without data (possible in a distributed fit): zeros of the right shapes
            total = self._zeros(fn)
        return self.reducer.sum(*total)

    # ---------------------------------------------------------------- initial responsibilities
    def _synced_generator(self, generator):
        """A generator in the same state on every rank: ``generator`` itself for one process or a
        seeded ``random_state``; else one seeded by rank 0 (``random_state=None``)."""
        if self.reducer.world_size == 1 or self.model.random_state is not None:
            return generator
        if self._generator is None:
            seed = torch.randint(2**62, (1,), generator=generator, dtype=torch.long, device="cpu")
            self._generator = torch.Generator().manual_seed(int(self.reducer.broadcast(seed)))
        return self._generator

    def _initial_resp(self, generator) -> Callable[[int, object], Tensor]:
        """``resp(index, chunk) -> R (K, n)`` of the initialiser (the same rows the in-memory
        initialiser gives these datapoints); callable again for a second pass."""
        K, init = self.n_components, self.model.init
        if init == "kbins":
            def resp(i, c):
                if self.with_lengths:
                    return initialisers.kbins(c.n, K, lengths=c.lengths, dtype=c.dtype, device=c.device).t()
                t = torch.arange(c.n, device=c.device) + (self.offset + sum(self.chunk_counts[:i]))
                k = torch.div(t * K, self.N, rounding_mode="floor")
                return torch.nn.functional.one_hot(k, K).to(c.dtype).t()
            return resp
        if init == "random":
            generator = self._synced_generator(generator)
            state = (generator if generator is not None else torch.default_generator).get_state()
            walk = {}
            last = len(self.chunk_counts) - 1

            def resp(i, c):
                # every rank draws all N rows in data order (rank 0's first) and keeps its own
                # chunks' rows, as the in-memory initialiser draws them; a second pass draws the
                # same rows again from a copy of the generator's initial state
                if i == 0:
                    if walk.get("drawn"):
                        g = torch.Generator()
                        g.set_state(state)
                    else:
                        g = generator
                    walk["g"], walk["drawn"] = g, True
                    for n in _blocks(self.offset):
                        torch.rand(n, K, generator=walk["g"], dtype=c.dtype)
                R = torch.rand(c.n, K, generator=walk["g"], dtype=c.dtype)
                if i == last:
                    for n in _blocks(self.N - self.offset - sum(self.chunk_counts)):
                        torch.rand(n, K, generator=walk["g"], dtype=c.dtype)
                return (R / R.sum(-1, keepdim=True)).to(c.device).t()
            return resp
        if init == "kmeans":
            if not self.cache:
                raise ValueError("init: 'kmeans' needs all the data in memory (it runs on rank 0 on the gathered "
                                 "data); a streaming fit takes 'kbins' or 'random'")
            local = [self._kmeans_data(c) for _, c in self._chunks()]
            like = local[0] if local else None
            mine = torch.cat(local) if local else None
            full = self.reducer.gather_rows(mine)
            R = None
            if self.reducer.rank == 0:
                R = initialisers.kmeans(self._kmeans_standardise(full), K, random_state=generator)
            dtype, device = mine.dtype, mine.device
            R = self.reducer.scatter_rows(R, self.rank_counts, torch.empty(0, K, dtype=dtype, device=device))
            parts = list(torch.split(R, self.chunk_counts))
            return lambda i, c: parts[i].t()
        raise ValueError(f"init: expected one of {initialisers.INITS}, got {init!r}")

    def _kmeans_standardise(self, data: Tensor) -> Tensor:
        return data

    # ---------------------------------------------------------------- the protocol
    def _em_prepare(self, data):
        return self

    def _em_diagnose(self, state, params) -> None:
        return None


def _row_blocks(c):
    """A prepared GMM chunk cut into blocks of :data:`~torch_tpgmm.mixtures.gmm.EM_CHUNK` rows (views)."""
    if c.n <= EM_CHUNK:
        yield c
        return
    for s in range(0, c.n, EM_CHUNK):
        sl = slice(s, min(s + EM_CHUNK, c.n))
        yield SimpleNamespace(Xc=c.Xc[sl], n=sl.stop - sl.start, moments=None if c.moments is None else c.moments[sl],
                              features=None if c.features is None else c.features[:, sl])


def _blocks(n: int, size: int = 1 << 16):
    """Sizes of consecutive blocks covering ``n`` rows (random draws skipped block by block)."""
    while n > 0:
        yield min(n, size)
        n -= size


class GMMStatistics(_Steps):
    """:class:`~torch_tpgmm.GMM` EM from summed statistics (module docstring): the same E-step
    paths as in memory (the quadratic-form GEMM in float64 for full covariances and D <= 8,
    the whitened one otherwise) and M-step (3.5)-(3.6) by :func:`moments_m_step`."""

    def _check_chunk(self, raw):
        m = self.model
        X, lengths = (raw if isinstance(raw, (tuple, list)) else (raw, None))
        X = check_data(_as_tensor(X, "X"), m.n_features, name="X")
        if lengths is not None:
            lengths = check_lengths(lengths, X.shape[0])
        return SimpleNamespace(X=X, n=X.shape[0], lengths=lengths, dtype=X.dtype, device=X.device)

    def _summary(self, ch):
        return ch.X.sum(0), ch.X.amin(0), ch.X.amax(0), ch.X.dtype, ch.X.device

    def _finish_summary(self, parts):
        D = self.model.n_features
        dt = {p[3] for p in parts}
        if len(dt) > 1:
            raise ValueError(f"X: every chunk needs the same dtype, got {sorted(map(str, dt))}")
        dtype, device = (parts[0][3], parts[0][4]) if parts else (torch.float64, "cpu")
        s = sum((p[0] for p in parts), torch.zeros(D, dtype=dtype, device=device))
        lo = torch.stack([p[1] for p in parts]).amin(0) if parts else torch.full((D,), math.inf, dtype=dtype)
        hi = torch.stack([p[2] for p in parts]).amax(0) if parts else torch.full((D,), -math.inf, dtype=dtype)
        (s,) = self.reducer.sum(s)
        self.shift = s / self.N
        self.range = torch.stack([self.reducer.min(lo), self.reducer.max(hi)])
        self.dtype, self.device = dtype, device
        m = self.model
        self.one_pass = dtype == torch.float64 and self.covariance_type == "full"
        self.quadratic = self.one_pass and m.n_features <= 8
        self.x_sq_max = None
        if self.quadratic:  # max_n |x_n - shift|^2 of all the data: the quadratic E-step's rounding bound
            mx = torch.zeros((), dtype=dtype, device=device)
            for ch in self._raw():
                mx = torch.maximum(mx, (ch.X - self.shift).pow(2).sum(-1).amax())
            self.x_sq_max = self.reducer.max(mx)

    def _prepare_chunk(self, ch):
        Xc = ch.X - self.shift
        c = SimpleNamespace(Xc=Xc, n=ch.n, lengths=ch.lengths, dtype=Xc.dtype, device=Xc.device, X=ch.X)
        c.moments = (Xc.unsqueeze(-1) * Xc.unsqueeze(-2)).flatten(-2) if self.one_pass else None
        c.features = quadratic_features(Xc) if self.quadratic else None
        return c

    def _kmeans_data(self, c):
        return c.X

    def _blocks_of(self, c):
        return _row_blocks(c)

    def _zeros(self, fn):
        K, D = self.model.n_components, self.model.n_features
        z = lambda *s: torch.zeros(*s, dtype=self.dtype, device=self.device)  # noqa: E731
        if fn.__name__ == "residual":
            return (z(K, D, D) if self.covariance_type == "full" else z(K, D),)
        return (z(()), z(K), z(K, D)) + ((z(K, D * D),) if self.one_pass else ())

    # one chunk's E-step: responsibilities (K, n) and summed log-likelihood
    def _e_step_chunk(self, c, params) -> tuple[Tensor, Tensor]:
        lw, mu, L = params
        if c.features is not None:
            fast = em_e_step_quadratic(c.features, self.x_sq_max, lw, mu, L)
            if fast is not None:
                return fast[0], fast[1] * c.n
        R, ll = em_e_step(c.Xc, lw, mu, L, centre=False)
        return R.t().contiguous(), ll * c.n

    def _moments(self, R, c):
        out = (R.sum(-1), R @ c.Xc)
        return out + ((R @ c.moments,) if self.one_pass else ())

    def _m_step(self, resp_fn, stats):
        n_ll, nk, S1, *S2 = stats
        cov_type = self.covariance_type

        def residual(mu):
            def residual(i, c):  # noqa: the name tells _zeros which statistics these are
                R = resp_fn(i, c)
                if cov_type == "full":
                    return (_two_pass_covariances(c.Xc, mu, R, torch.ones_like(R[:, 0])),)
                diff = c.Xc.t().unsqueeze(-3) - mu.unsqueeze(-1)  # (K, D, n)
                return ((diff.pow(2) * R.unsqueeze(-2)).sum(-1),)
            return self._pass(residual)[0]

        mu, L = moments_m_step(nk, S1, S2[0] if S2 else None, self.model.reg_covar, cov_type, residual)
        return (nk + 10 * torch.finfo(nk.dtype).eps).log() - math.log(self.N), mu, L

    def _em_initial(self, state, generator):
        self._summarise_once()
        resp = self._initial_resp(generator)

        def initial(i, c):
            R = resp(i, c)
            return (torch.zeros((), dtype=c.dtype, device=c.device),) + self._moments(R, c)
        return self._m_step(resp, self._pass(initial))

    def _summarise_once(self):
        if not hasattr(self, "N"):
            self._summarise()

    def _em_current(self, state):
        self._summarise_once()
        m, kw = self.model, dict(dtype=self.dtype, device=self.device)
        return (m.log_weights.detach().to(**kw), m.means.detach().to(**kw) - self.shift, m.scale_tril.detach().to(**kw))

    def _em_e_step(self, state, params):
        self._kept = {}
        # the residual pass is rare where the one-pass covariance is offered: recompute, keep nothing
        keep = self.cache and not self.one_pass

        def stats(i, c):
            total, kept = None, []
            for blk in self._blocks_of(c):  # blocks of EM_CHUNK rows: the temporaries stay in cache
                R, ll = self._e_step_chunk(blk, params)
                part = (ll,) + self._moments(R, blk)
                total = part if total is None else tuple(a + b for a, b in zip(total, part))
                if keep:
                    kept.append(R)
            if keep:
                self._kept[i] = torch.cat(kept, -1)
            return total
        out = self._pass(stats)
        return out[0] / self.N, (params, out)

    def _em_m_step(self, state, stats):
        params, out = stats
        kept = self._kept

        def resp(i, c):
            if i in kept:
                return kept[i]
            return torch.cat([self._e_step_chunk(blk, params)[0] for blk in self._blocks_of(c)], -1)
        return self._m_step(resp, out)

    def _em_store(self, state, params) -> None:
        lw, mu, L = params
        self.model.set_parameters(lw, mu + self.shift, L)


class WrappedGMMStatistics(GMMStatistics):
    """:class:`~torch_tpgmm.mixtures.wrapped.WrappedGMM` EM for (5.12) from summed statistics of the
    lattice replicas (responsibilities normalised jointly over lattice points and components, as in
    memory); the covariances always by the residual pass (the in-memory M-step has no one-pass form
    here). Parameters in the module's stored form (logits, wrapped means, unconstrained factors)."""

    def _check_chunk(self, raw):
        ch = super()._check_chunk(raw)
        ch.X = self.model.wrap(ch.X)
        return ch

    def _finish_summary(self, parts):
        super()._finish_summary(parts)
        periodic = self.model._periods(self.range) > 0
        inf = torch.tensor(math.inf, dtype=self.dtype, device=self.device)
        self.range = torch.where(periodic, torch.stack([-inf, inf]).unsqueeze(-1), self.range)
        self.shift = torch.zeros_like(self.shift)  # the wrapped EM runs on the data as they are
        self.one_pass = self.quadratic = False

    def _prepare_chunk(self, ch):
        m = self.model
        Xr = (ch.X.unsqueeze(-2) - _lattice(m, ch.X)).reshape(ch.n * m.n_lattice, m.n_features)
        return SimpleNamespace(Xc=ch.X, X=ch.X, Xr=SimpleNamespace(Xc=Xr), n=ch.n, lengths=ch.lengths,
                               dtype=ch.X.dtype, device=ch.X.device, moments=None, features=None)

    def _stored(self, lw, mu, L):
        return lw, _wrap(mu, self.model._periods(mu)), G.unconstrained_from_cholesky(L)

    def _em_initial(self, state, generator):
        return self._stored(*super()._em_initial(state, generator))

    def _em_current(self, state):
        self._summarise_once()
        m, kw = self.model, dict(dtype=self.dtype, device=self.device)
        return m.logits.detach().to(**kw), m.means.detach().to(**kw), m.raw_scale_tril.detach().to(**kw)

    def _lattice_resp(self, c, params):
        logits, mu, raw = params
        lp = self.model._lattice_log_prob(c.X, torch.log_softmax(logits, -1), mu, G.cholesky_from_unconstrained(raw))
        ll_n = torch.logsumexp(lp.flatten(-2), -1)  # (n,)
        R = (lp - ll_n[:, None, None]).exp().reshape(c.n * self.model.n_lattice, -1)  # (n M, K)
        return R.t().contiguous(), ll_n.sum()

    def _em_e_step(self, state, params):
        self._kept = {}

        def stats(i, c):
            R, ll = self._lattice_resp(c, params)
            if self.cache:
                self._kept[i] = R
            return (ll,) + self._moments(R, c.Xr)
        out = self._pass(stats)
        return out[0] / self.N, (params, out)

    def _em_m_step(self, state, stats):
        params, out = stats
        kept = self._kept
        # the residual pass runs over the replicas: swap each chunk for its lattice replicas
        resp = lambda i, c: kept[i] if i in kept else self._lattice_resp(c, params)[0]  # noqa: E731
        n_ll, nk, S1 = out
        cov_type = self.covariance_type

        def residual(mu):
            def residual(i, c):
                R = resp(i, c)
                if cov_type == "full":
                    return (_two_pass_covariances(c.Xr.Xc, mu, R, torch.ones_like(R[:, 0])),)
                diff = c.Xr.Xc.t().unsqueeze(-3) - mu.unsqueeze(-1)
                return ((diff.pow(2) * R.unsqueeze(-2)).sum(-1),)
            return self._pass(residual)[0]

        mu, L = moments_m_step(nk, S1, None, self.model.reg_covar, cov_type, residual)
        lw = (nk + 10 * torch.finfo(nk.dtype).eps).log() - math.log(self.N * self.model.n_lattice)
        return self._stored(lw, mu, L)

    def _em_store(self, state, params) -> None:
        for p, v in zip((self.model.logits, self.model.means, self.model.raw_scale_tril), params):
            p.copy_(v)


def _lattice(model, like):
    from .wrapped import lattice
    return lattice(model._periods(like), model.n_offsets)


def _wrap(mu, periods):
    from .wrapped import wrap
    return wrap(mu, periods)


class TPGMMStatistics(_Steps):
    """:class:`~torch_tpgmm.TPGMM` EM (both E-steps, missing frames) from summed statistics: per
    chunk the model's own E-step on the chunk's projections, then (S.1)-(S.2) per frame over
    ``W_j`` and the M-step (3.5)-(3.6) / (4.5)-(4.6) by :func:`moments_m_step`."""

    def _check_chunk(self, raw):
        m = self.model
        if not isinstance(raw, (tuple, list)) or len(raw) not in (2, 3):
            raise ValueError("chunks: a TP-GMM chunk is (X, frames) or (X, frames, lengths)")
        X, frames = raw[0], raw[1]
        lengths = raw[2] if len(raw) == 3 else None
        X = check_data(_as_tensor(X, "X"), m.n_features, name="X")
        frames = m._check_frames(frames, dtype=X.dtype)
        if lengths is not None:
            lengths = check_lengths(lengths, X.shape[0])
        return SimpleNamespace(X=X, frames=frames, n=X.shape[0], lengths=lengths, dtype=X.dtype, device=X.device)

    def _observe(self, ch):
        from .tpgmm import _observations
        return _observations(ch.X, ch.frames, ch.lengths)

    def _summary(self, ch):
        obs = self._observe(ch)
        mf = obs.mask.to(ch.dtype)
        from .missing_frames import frame_moments
        return (mf.sum(0), (obs.Z * mf[..., None]).sum(0), ch.X.amin(0), ch.X.amax(0), frame_moments(ch.frames),
                ch.dtype, ch.device)

    def _finish_summary(self, parts):
        m = self.model
        P, Dj, D = m.n_frames, m.local_features, m.n_features
        dtype, device = (parts[0][5], parts[0][6]) if parts else (torch.float64, "cpu")
        z = lambda *s: torch.zeros(*s, dtype=dtype, device=device)  # noqa: E731
        seen = sum((p[0] for p in parts), z(P))
        sz = sum((p[1] for p in parts), z(P, Dj))
        seen, sz = self.reducer.sum(seen, sz)
        if bool((seen == 0).any()):
            bad = [j for j in range(P) if float(seen[j]) == 0]
            raise ValueError(f"frames: frame(s) {bad} are never observed in the demonstrations")
        self.shift = (sz / seen[:, None]).unsqueeze(0)  # (1, P, Dj): per-frame mean of the observed projections
        lo = torch.stack([p[2] for p in parts]).amin(0) if parts else torch.full((D,), math.inf, dtype=dtype)
        hi = torch.stack([p[3] for p in parts]).amax(0) if parts else torch.full((D,), -math.inf, dtype=dtype)
        self.range = torch.stack([self.reducer.min(lo), self.reducer.max(hi)])
        self.dtype, self.device = dtype, device
        self.one_pass = dtype == torch.float64
        # the demonstrations' mean frames (TPGMM._remember_frames), merged over the chunks and the
        # ranks (in rank order: the same on every rank)
        from .missing_frames import FrameMoments, mean_frames_from_moments, merge_frame_moments
        local = None
        for p in parts:
            local = p[4] if local is None else merge_frame_moments(local, p[4])
        if self.reducer.world_size > 1:
            every = self.reducer.objects(None if local is None else tuple(t.cpu() for t in local))
            local = None
            for mo in every:
                if mo is not None:
                    mo = FrameMoments(*(t.to(device) for t in mo))
                    local = mo if local is None else merge_frame_moments(local, mo)
        self._mean_frames = mean_frames_from_moments(local)

    def _prepare_chunk(self, ch):
        obs = self._observe(ch)
        mf = obs.mask.to(ch.dtype)
        obs.mask_f = mf
        centred = ((obs.Z - self.shift) * mf[..., None]).transpose(0, 1).contiguous()  # (P, n, Dj)
        return SimpleNamespace(obs=obs, X=ch.X, n=ch.n, lengths=ch.lengths, dtype=ch.dtype, device=ch.device,
                               centred=centred, weight=mf.t().unsqueeze(1),  # (P, 1, n)
                               moments=(centred.unsqueeze(-1) * centred.unsqueeze(-2)).flatten(-2)
                               if self.one_pass else None)

    def _kmeans_data(self, c):
        obs = c.obs
        return torch.cat([obs.Z.reshape(c.n, -1), obs.mask.to(c.dtype)], -1)

    def _kmeans_standardise(self, data):
        # TPGMM._initial_responsibilities on the gathered projections and masks
        m = self.model
        P, Dj = m.n_frames, m.local_features
        N = data.shape[0]
        Z = data[:, : P * Dj].reshape(N, P, Dj)
        mask = data[:, P * Dj:] > 0.5
        mk = mask[..., None]
        mean = (Z * mk).sum(0) / mk.sum(0).clamp_min(1)
        Zs = torch.where(mk, Z, mean).reshape(N, -1)
        return Zs / Zs.std(0).clamp_min(torch.finfo(Zs.dtype).eps)

    def _zeros(self, fn):
        m = self.model
        K, P, Dj = m.n_components, m.n_frames, m.local_features
        z = lambda *s: torch.zeros(*s, dtype=self.dtype, device=self.device)  # noqa: E731
        if fn.__name__ == "residual":
            return (z(P, K, Dj, Dj),)
        return (z(()), z(K), z(P, K), z(P, K, Dj)) + ((z(P, K, Dj * Dj),) if self.one_pass else ())

    def _moments(self, R, c):
        w = R.unsqueeze(0) * c.weight  # (P, K, n): responsibilities restricted to W_j
        out = (R.sum(-1), w.sum(-1), torch.bmm(w, c.centred))
        return out + ((torch.bmm(w, c.moments),) if self.one_pass else ())

    def _e_step_chunk(self, c, params):
        lw, mu, L = params
        lp = self.model._component_log_prob_t(c.obs, self.model.e_step, (lw, mu + self.shift.transpose(0, 1), L),
                                              check=False, centred=False)  # (K, n)
        e, tot, top = G.shifted_exp(lp, 0)
        return e.div_(tot), (tot.log() + top).sum()

    def _m_step(self, resp_fn, stats):
        _, rsum, nk, S1, *S2 = stats

        def residual(mu):
            def residual(i, c):
                w = resp_fn(i, c).unsqueeze(0) * c.weight  # (P, K, n)
                return (_two_pass_covariances(c.centred, mu, w, torch.ones_like(w[..., 0])),)
            return self._pass(residual)[0]

        mu, L = moments_m_step(nk, S1, S2[0] if S2 else None, self.model.reg_covar, "full", residual)
        return (rsum + 10 * torch.finfo(rsum.dtype).eps).log() - math.log(self.N), mu, L

    _summarise_once = GMMStatistics._summarise_once
    _em_e_step = GMMStatistics._em_e_step
    _blocks_of = staticmethod(lambda c: (c,))
    _em_m_step = GMMStatistics._em_m_step

    def _em_initial(self, state, generator):
        self._summarise_once()
        resp = self._initial_resp(generator)

        def initial(i, c):
            return (torch.zeros((), dtype=c.dtype, device=c.device),) + self._moments(resp(i, c), c)
        return self._m_step(resp, self._pass(initial))

    def _em_current(self, state):
        self._summarise_once()
        m, kw = self.model, dict(dtype=self.dtype, device=self.device)
        return (m.log_weights.detach().to(**kw), m.means.detach().to(**kw) - self.shift.transpose(0, 1),
                m.scale_tril.detach().to(**kw))

    def _em_store(self, state, params) -> None:
        lw, mu, L = params
        m = self.model
        m.set_parameters(lw, mu + self.shift.transpose(0, 1), L)
        ref = self._mean_frames
        m.reference_A, m.reference_b, m.reference_b_std, m.reference_count = (t.detach().clone() for t in ref)

    def _em_diagnose(self, state, params) -> None:
        return None


def statistics_steps(model, source: Iterable, reducer: LocalReducer | None = None, cache: bool = False) -> _Steps:
    """The sufficient-statistics EM steps of ``model``, for :meth:`BaseMixture._fit_em(..., steps=)
    <torch_tpgmm.mixtures.base.BaseMixture._fit_em>`.

    Parameters
    ----------
    model : GMM, WrappedGMM or TPGMM (another model may offer ``model._em_statistics_steps(source,
        reducer, cache)``, as ``baselines.HMM`` does)
    source : re-iterable of chunks (module docstring)
    reducer : LocalReducer or ProcessGroupReducer, optional
        The reductions over processes (default: one process).
    cache : bool
        Keep the prepared chunks in memory between passes.

    Returns
    -------
    GMMStatistics, WrappedGMMStatistics, TPGMMStatistics or the model's own

    Raises
    ------
    ValueError
        ``model``: a model without these steps (e.g. a subclass with its own E-step), or a batch
        of models (``batch_shape`` not empty).
    """
    from .tpgmm import TPGMM
    from .wrapped import WrappedGMM
    from .gmm import GMM
    if tuple(getattr(model, "batch_shape", ())):
        raise ValueError("model: distributed and streaming fits take one model (batch_shape=())")
    if isinstance(model, TPGMM) and type(model)._em_e_step is TPGMM._em_e_step:
        return TPGMMStatistics(model, source, reducer, cache)
    if isinstance(model, WrappedGMM):
        return WrappedGMMStatistics(model, source, reducer, cache)
    if isinstance(model, GMM) and type(model)._em_e_step is GMM._em_e_step:
        return GMMStatistics(model, source, reducer, cache)
    if hasattr(model, "_em_statistics_steps"):
        return model._em_statistics_steps(source, reducer, cache)
    raise ValueError(f"model: {type(model).__name__} has no distributed / streaming EM")
