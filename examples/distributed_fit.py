"""Data-parallel EM on torch.distributed: every rank fits on its own demonstrations, the E-step's
sufficient statistics are all-reduced, and every rank ends with the model fitted on all the data.

    torchrun --nproc-per-node 2 examples/distributed_fit.py            # gloo on CPU
    torchrun --nproc-per-node 2 examples/distributed_fit.py --check    # also compare with one process
    torchrun --nproc-per-node 2 examples/distributed_fit.py --points 1000000 --time   # the docs/scale.md timing
    python examples/distributed_fit.py --points 1000000 --time              # the same fit in one process

A GMM (K = 10, D = 3) on ``--points`` datapoints in demonstrations of 1000 steps, and a TP-GMM with two
frames per demonstration; rank r takes a contiguous block of whole demonstrations. With ``--check``
rank 0 refits all the data in one process and prints the largest relative difference.
"""
from __future__ import annotations

import argparse
import os
import time

import torch
import torch.distributed as dist

import torch_tpgmm as tg


def demonstrations(n: int, T: int = 1000, seed: int = 0):
    """``n // T`` noisy demonstrations [t, x, y] of 1000 steps and, per demonstration, two frames
    (the start and a rotated, moved goal). Returns X (n, 3), lengths, A (M, 2, 3, 3), b (M, 2, 3)."""
    g = torch.Generator().manual_seed(seed)
    M = max(n // T, 1)
    t = torch.linspace(0, 1, T, dtype=torch.float64)
    ang = torch.rand(M, generator=g, dtype=torch.float64) * 3
    goal = torch.rand(M, 2, generator=g, dtype=torch.float64) * 4 + 1
    s = (3 * t**2 - 2 * t**3)[None, :, None]
    xy = s * goal[:, None] + 0.1 * torch.sin(6 * t)[None, :, None]
    xy = xy + 0.05 * torch.randn(M, T, 2, generator=g, dtype=torch.float64)
    X = torch.cat([t.expand(M, T)[..., None], xy], -1).reshape(-1, 3)
    A = torch.eye(3, dtype=torch.float64).repeat(M, 2, 1, 1)
    c, si = ang.cos(), ang.sin()
    A[:, 1, 1, 1], A[:, 1, 1, 2], A[:, 1, 2, 1], A[:, 1, 2, 2] = c, -si, si, c
    b = torch.zeros(M, 2, 3, dtype=torch.float64)
    b[:, 1, 1:] = goal
    return X, [T] * M, A, b


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=20000, help="datapoints in all (default 20000)")
    ap.add_argument("--check", action="store_true", help="compare with the single-process fit on rank 0")
    ap.add_argument("--time", action="store_true", help="time the GMM fit only (fixed 20 iterations)")
    ap.add_argument("--json", action="store_true", help="with --time: one JSON line (bench/bench_distributed.py)")
    args = ap.parse_args()
    distributed = "WORLD_SIZE" in os.environ
    if distributed:
        dist.init_process_group("gloo")
    rank, world = (dist.get_rank(), dist.get_world_size()) if distributed else (0, 1)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    X, lengths, A, b = demonstrations(args.points)
    M = len(lengths)
    lo, hi = M * rank // world, M * (rank + 1) // world  # my demonstrations
    rows = slice(sum(lengths[:lo]), sum(lengths[:hi]))
    Xr, lr = X[rows], lengths[lo:hi]

    if args.time:
        gmm = tg.GMM(10, 3, max_iter=20, tol=0.0)
        if distributed:
            dist.barrier()
        t0 = time.perf_counter()
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # max_iter reached on purpose: a fixed number of iterations
            gmm.fit(Xr, lengths=lr, distributed=distributed)
        dt = time.perf_counter() - t0
        if rank == 0 and args.json:
            import json
            print(json.dumps(dict(points=args.points, processes=world, seconds=dt, n_iter=gmm.n_iter_)))
        elif rank == 0:
            print(f"GMM K=10 D=3 N={args.points} processes={world}: {dt:.2f} s for {gmm.n_iter_} EM iterations "
                  f"({dt / (gmm.n_iter_ + 1) * 1e3:.0f} ms per iteration)")
    else:
        gmm = tg.GMM(10, 3).fit(Xr, lengths=lr, distributed=distributed)
        tp = tg.TPGMM(4, 2, 3).fit(Xr, tg.Frames(A[lo:hi], b[lo:hi]), lengths=lr, distributed=distributed)
        print(f"rank {rank}/{world}: {Xr.shape[0]} of {X.shape[0]} datapoints; GMM {gmm.n_iter_} iterations, "
              f"mean log-likelihood {gmm.best_log_likelihood_:.6f}; TP-GMM {tp.n_iter_} iterations, "
              f"{tp.best_log_likelihood_:.6f}")
        if args.check and rank == 0:
            g1 = tg.GMM(10, 3).fit(X, lengths=lengths)
            t1 = tg.TPGMM(4, 2, 3).fit(X, tg.Frames(A, b), lengths=lengths)

            def rel(a, c):
                return float((a - c).abs().max() / c.abs().max())
            err = max(rel(getattr(m, k).detach(), getattr(s, k).detach())
                      for m, s in ((gmm, g1), (tp, t1)) for k in ("weights", "means", "covariances"))
            print(f"single-process fit: GMM {g1.n_iter_}, TP-GMM {t1.n_iter_} iterations; "
                  f"largest relative difference of the parameters {err:.2e}")
    if distributed:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
