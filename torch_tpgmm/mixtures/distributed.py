"""Data-parallel EM on ``torch.distributed``: the reductions of the sufficient statistics.

Every rank holds a shard of the datapoints (whole demonstrations: k-bins slices each
demonstration, an HMM's forward-backward runs along each sequence). EM on all the data needs
only sums over datapoints (Dempster et al. 1977; Spark MLlib's ``GaussianMixture`` aggregates
the same statistics): per component (and frame) the sum of the responsibilities
``N_i = sum_n gamma_ni``, the first moments ``sum_n gamma_ni x_n`` and the second moments
``sum_n gamma_ni x_n x_n^T`` of the M-step (thesis (3.5)-(3.6), (4.5)-(4.6)), and the summed
log-likelihood ``sum_n log p(x_n)``. Each is an ``all_reduce(SUM)`` of the ranks' partial sums
(one packed tensor per reduction), so every rank computes the same M-step from the same numbers
and takes the same decisions (stopping, the ``keep`` rule, ``n_init``): the fitted model is the
single-process fit on the concatenated shards, up to the order of the floating-point sums.

:class:`LocalReducer` is the identity (one process); :class:`ProcessGroupReducer` reduces over
the default process group (gloo on CPU, NCCL on GPU: tensors on the data's device). The rank
order is the data order: rank 0's shard first (k-bins over one demonstration spanning the ranks,
the rows of a random initialisation, and k-means, which runs on rank 0 on the gathered data and
scatters its assignments back).
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["LocalReducer", "ProcessGroupReducer", "reducer"]


class LocalReducer:
    """The reductions of one process: identities (``rank = 0``, ``world_size = 1``)."""

    rank = 0
    world_size = 1

    def sum(self, *tensors: Tensor) -> tuple[Tensor, ...]:
        """Elementwise sums over the ranks of each tensor (any shapes): the tensors themselves here."""
        return tensors

    def max(self, t: Tensor) -> Tensor:
        """Elementwise maximum over the ranks."""
        return t

    def min(self, t: Tensor) -> Tensor:
        """Elementwise minimum over the ranks."""
        return t

    def logsumexp(self, t: Tensor) -> Tensor:
        """Elementwise ``log sum_r exp(t_r)`` over the ranks, computed as ``m + log sum_r exp(t_r - m)``
        with ``m`` the elementwise maximum (log-safe; ``-inf`` where every rank has ``-inf``)."""
        m = self.max(t)
        safe = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
        (s,) = self.sum((t - safe).exp())
        return s.log() + safe

    def counts(self, n: int) -> list[int]:
        """Every rank's number of rows, in rank order: ``[n]`` here."""
        return [n]

    def broadcast(self, t: Tensor) -> Tensor:
        """Rank 0's tensor on every rank (same shape and dtype everywhere)."""
        return t

    def gather_rows(self, t: Tensor) -> Tensor | None:
        """Rank 0: the ranks' ``t (n_r, ...)`` concatenated in rank order; other ranks: None."""
        return t

    def scatter_rows(self, full: Tensor | None, counts: list[int], like: Tensor) -> Tensor:
        """Rank r: rows ``[sum(counts[:r]), sum(counts[:r+1]))`` of rank 0's ``full (N, ...)``;
        ``like`` gives the trailing shape, dtype and device on the ranks that pass ``full=None``."""
        return full

    def objects(self, obj) -> list:
        """Every rank's (picklable) ``obj`` in rank order."""
        return [obj]


class ProcessGroupReducer(LocalReducer):
    """The reductions over the default ``torch.distributed`` process group (initialised by the
    caller: ``torchrun`` or ``init_process_group``). Raises ``ValueError`` if there is none."""

    def __init__(self):
        import torch.distributed as dist

        if not (dist.is_available() and dist.is_initialized()):
            raise ValueError("distributed: no torch.distributed process group is initialised "
                             "(call torch.distributed.init_process_group, or launch with torchrun)")
        self._dist = dist
        self.rank = dist.get_rank()
        self.world_size = dist.get_world_size()

    def sum(self, *tensors: Tensor) -> tuple[Tensor, ...]:
        flat = torch.cat([t.reshape(-1) for t in tensors])  # one all_reduce for all of them
        self._dist.all_reduce(flat, op=self._dist.ReduceOp.SUM)
        out, start = [], 0
        for t in tensors:
            out.append(flat[start:start + t.numel()].view(t.shape))
            start += t.numel()
        return tuple(out)

    def max(self, t: Tensor) -> Tensor:
        t = t.clone()
        self._dist.all_reduce(t, op=self._dist.ReduceOp.MAX)
        return t

    def min(self, t: Tensor) -> Tensor:
        t = t.clone()
        self._dist.all_reduce(t, op=self._dist.ReduceOp.MIN)
        return t

    def counts(self, n: int) -> list[int]:
        return [int(c) for c in self.objects(int(n))]

    def broadcast(self, t: Tensor) -> Tensor:
        t = t.clone()
        self._dist.broadcast(t, 0)
        return t

    def objects(self, obj) -> list:
        out = [None] * self.world_size
        self._dist.all_gather_object(out, obj)
        return out

    def gather_rows(self, t: Tensor) -> Tensor | None:
        counts = self.counts(t.shape[0])
        m = max(counts)
        pad = torch.zeros(m, *t.shape[1:], dtype=t.dtype, device=t.device)
        pad[: t.shape[0]] = t
        bufs = [torch.empty_like(pad) for _ in counts] if self.rank == 0 else None
        self._dist.gather(pad, bufs, dst=0)
        if self.rank != 0:
            return None
        return torch.cat([b[:c] for b, c in zip(bufs, counts)])

    def scatter_rows(self, full: Tensor | None, counts: list[int], like: Tensor) -> Tensor:
        m = max(counts)
        out = torch.empty(m, *like.shape[1:], dtype=like.dtype, device=like.device)
        parts = None
        if self.rank == 0:
            starts = [sum(counts[:r]) for r in range(len(counts))]
            parts = []
            for s, c in zip(starts, counts):
                p = torch.zeros_like(out)
                p[:c] = full[s:s + c]
                parts.append(p)
        self._dist.scatter(out, parts, src=0)
        return out[: counts[self.rank]]


def reducer(distributed: bool) -> LocalReducer:
    """The reducer of a fit: :class:`ProcessGroupReducer` if ``distributed`` (a bool), else
    :class:`LocalReducer`. ``ValueError`` naming ``distributed`` if it is not a bool."""
    if not isinstance(distributed, bool):
        raise ValueError(f"distributed: expected a bool, got {distributed!r}")
    return ProcessGroupReducer() if distributed else LocalReducer()
