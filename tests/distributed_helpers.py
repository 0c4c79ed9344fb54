"""Helpers of the distributed tests: run a worker on 2 gloo processes on localhost.

:func:`run_ranks` starts ``world`` processes (``torch.multiprocessing.spawn``) that join a gloo
process group on a free localhost port, call ``worker(rank, world, *args)`` and save what it
returns; it returns the ranks' results in rank order. Workers live here (spawned processes import
them by name), never in test modules.
"""
from __future__ import annotations

import os
import socket
import tempfile

import torch

import torch_tpgmm as tg


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _entry(rank, worker, port, world, args, out):
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        result = worker(rank, world, *args)
        torch.save(result, os.path.join(out, f"{rank}.pt"))
    finally:
        dist.destroy_process_group()


def run_ranks(worker, *args, world: int = 2) -> list:
    """``worker(rank, world, *args)`` on ``world`` gloo processes; their results in rank order."""
    import torch.multiprocessing as mp

    with tempfile.TemporaryDirectory() as out:
        mp.spawn(_entry, args=(worker, free_port(), world, args, out), nprocs=world, join=True)
        return [torch.load(os.path.join(out, f"{r}.pt"), weights_only=False) for r in range(world)]


def shard(lengths, rank: int, world: int):
    """Demonstrations of ``rank`` (contiguous, in order): (row slice, its lengths, demo slice)."""
    per = [len(lengths) * r // world for r in range(world + 1)]
    demos = slice(per[rank], per[rank + 1])
    start = sum(lengths[: per[rank]])
    mine = list(lengths[demos])
    return slice(start, start + sum(mine)), mine, demos


def records(model) -> dict:
    """What a fit gives: the state_dict tensors and the EM records."""
    out = {k: v.detach().clone() for k, v in model.state_dict().items() if torch.is_tensor(v)}
    out.update(history=model.log_likelihood_history_.clone(), n_iter=model.n_iter_, converged=model.converged_,
               best=model.best_log_likelihood_.clone(), data_range=model.data_range_.clone())
    for name in ("reference_b", "reference_A", "reference_count"):
        if getattr(model, name, None) is not None:
            out[name] = getattr(model, name).clone()
    return out


def build(case: dict):
    """The unfitted model of a case: ``case["model"]`` in {"gmm", "wrapped", "tpgmm", "hmm"},
    ``case["hyper"]`` its sizes (K, P) and constructor arguments."""
    from torch_tpgmm.baselines import HMM

    h = dict(case["hyper"])
    K, D = h.pop("K"), case["X"].shape[1]
    kind = case["model"]
    if kind == "tpgmm":
        return tg.TPGMM(K, h.pop("P"), D, **h)
    return {"gmm": tg.GMM, "wrapped": tg.WrappedGMM, "hmm": HMM}[kind](K, D, **h)


def frames_of(case: dict, sel=slice(None)):
    A, b, mask = case["A"], case["b"], case.get("mask")
    return tg.Frames(A[sel], b[sel], None if mask is None else mask[sel])


def fit_single(case: dict) -> dict:
    """The single-process fit of a case on all its data."""
    model = build(case)
    if case["model"] == "tpgmm":
        return records(model.fit(case["X"], frames_of(case), lengths=case["lengths"]))
    return records(model.fit(case["X"], lengths=case["lengths"]))


def fit_worker(rank, world, cases):
    """Every case fitted with ``distributed=True`` on this rank's demonstrations: records per case."""
    out = []
    for case in cases:
        rows, mine, demos = shard(case["lengths"], rank, world)
        model = build(case)
        X = case["X"][rows]
        if case["model"] == "tpgmm":
            frames = frames_of(case, demos if case.get("per_demo") else rows)
            model.fit(X, frames, lengths=mine, distributed=True)
        elif case.get("stream"):  # this rank streams its demonstrations one chunk each
            from torch_tpgmm.mixtures.streaming import fit_chunks

            starts = [sum(mine[:i]) for i in range(len(mine))]
            fit_chunks(model, [(X[s:s + n], [n]) for s, n in zip(starts, mine)], distributed=True)
        else:
            model.fit(X, lengths=mine, distributed=True)
        out.append(records(model))
    return out


def cases_and_bad_calls_worker(rank, world, cases):
    """:func:`fit_worker` on ``cases`` and :func:`bad_call_worker`, in one spawn (one start-up of torch)."""
    return fit_worker(rank, world, cases), bad_call_worker(rank, world)


def bad_call_worker(rank, world):
    """Errors a distributed fit raises on every rank (ValueError messages)."""
    X = torch.randn(50, 2, dtype=torch.float64)
    out = []
    for call in (lambda: tg.GMM(3, 2, init="kmeans").fit(X, distributed="yes"),
                 lambda: tg.GMM(3, 2, batch_shape=(2,)).fit(X.expand(2, 50, 2), distributed=True),
                 lambda: tg.GMM(3, 2).fit(X, lengths=[10, 30], distributed=True),
                 # bad data on rank 1 only: rank 0 must not wait for it in a collective
                 lambda: tg.GMM(3, 2).fit(X if rank == 0 else X.clone().fill_(float("nan")), distributed=True)):
        try:
            call()
            out.append(None)
        except ValueError as e:
            out.append(str(e))
    return out
