"""Streaming EM from .npy shards on disk: peak RSS and time per pass (issue 24, item 2).

    python bench/bench_streaming.py                          # N = 1e7, D = 3, K = 10, shards of 1e6 rows
    python bench/bench_streaming.py --points 1000000 --iterations 3     # smaller
    python bench/bench_streaming.py --tiny                   # smoke run (N = 2e4)
    python bench/bench_streaming.py --in-memory              # the comparison: all shards loaded, GMM.fit

Writes the data block by block (never all in memory) as float64 shards into a temporary
directory, then, in a fresh subprocess, fits ``GMM(10, 3, max_iter=--iterations, tol=0)`` by
:func:`torch_tpgmm.mixtures.streaming.fit_chunks` from ``DataLoader(NpyShards(dir), batch_size=None)``
and prints the subprocess's peak RSS (``resource.getrusage`` maxrss: the whole process, Python and
torch included), the wall time of every pass over the shards (the constants passes, the initial
M-step, one E-step + M-step per EM iteration) and the data's size on disk. One run: on a shared,
loaded machine the times are upper bounds.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import json, resource, sys, time, warnings
import torch
torch.set_num_threads(1)
import torch_tpgmm as tg
from torch_tpgmm.datasets.shards import NpyShards
from torch_tpgmm.mixtures.streaming import fit_chunks
directory, K, iters = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
shards = NpyShards(directory)

class Timed:
    """The DataLoader, with the wall time of every complete pass."""
    def __init__(self, loader):
        self.loader, self.passes = loader, []
    def __iter__(self):
        t = time.perf_counter()
        yield from self.loader
        self.passes.append(time.perf_counter() - t)

src = Timed(torch.utils.data.DataLoader(shards, batch_size=None))
D = shards[0].shape[1]
in_memory = len(sys.argv) > 4 and sys.argv[4] == "1"
if in_memory:  # the comparison: all shards in one tensor, the ordinary fit
    X = torch.cat([shards[i] for i in range(len(shards))])
t0 = time.perf_counter()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # max_iter reached on purpose
    if in_memory:
        gmm = tg.GMM(K, D, max_iter=iters, tol=0.0).fit(X)
    else:
        gmm = fit_chunks(tg.GMM(K, D, max_iter=iters, tol=0.0), src)
total = time.perf_counter() - t0
print(json.dumps(dict(passes=src.passes, total=total, n_iter=gmm.n_iter_,
                      peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      ll=float(gmm.best_log_likelihood_))))
'''


def write_data(directory: Path, N: int, D: int, K: int, rows: int, seed: int = 0) -> int:
    """K Gaussian clusters in D dimensions, written as float64 shards of ``rows`` rows; returns bytes."""
    import numpy as np

    rng = np.random.default_rng(seed)
    centres = 4 * rng.standard_normal((K, D))
    scales = 0.3 + 0.5 * rng.random((K, D))
    size = 0
    for i, s in enumerate(range(0, N, rows)):
        n = min(rows, N - s)
        k = rng.integers(K, size=n)
        block = centres[k] + scales[k] * rng.standard_normal((n, D))
        p = directory / f"shard-{i:05d}.npy"
        np.save(p, block)
        size += p.stat().st_size
    return size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--features", type=int, default=3)
    ap.add_argument("--components", type=int, default=10)
    ap.add_argument("--rows-per-shard", type=int, default=1_000_000)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--in-memory", action="store_true", help="the comparison: load every shard, then GMM.fit")
    a = ap.parse_args()
    if a.tiny:
        a.points, a.rows_per_shard, a.iterations = 20000, 5000, 2
    with tempfile.TemporaryDirectory() as tmp:
        size = write_data(Path(tmp), a.points, a.features, a.components, a.rows_per_shard)
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
        out = subprocess.run([sys.executable, "-c", CHILD, tmp, str(a.components), str(a.iterations),
                              "1" if a.in_memory else "0"],
                             capture_output=True, text=True, env=env, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    r.update(points=a.points, features=a.features, components=a.components, rows_per_shard=a.rows_per_shard,
             disk_mb=size / 2**20, load=os.getloadavg()[0])
    if a.json:
        print(json.dumps(r))
        return
    if a.in_memory:
        print(f"in memory: N={a.points} D={a.features} K={a.components}: peak RSS {r['peak_rss_mb']:.0f} MB; "
              f"fit {r['total']:.1f} s for {r['n_iter']} iterations; load average {r['load']:.1f}")
        return
    em = r["passes"][-(r["n_iter"] + 1):]  # the E-step passes of the EM iterations (and the last evaluation)
    print(f"N={a.points} D={a.features} K={a.components}, {a.points // a.rows_per_shard} shards of "
          f"{a.rows_per_shard} rows, {r['disk_mb']:.0f} MB on disk; load average {r['load']:.1f}")
    print(f"peak RSS {r['peak_rss_mb']:.0f} MB; {len(r['passes'])} passes in {r['total']:.1f} s: "
          + ", ".join(f"{t:.1f}" for t in r["passes"]) + " s")
    print(f"EM pass (E-step + statistics): median {sorted(em)[len(em) // 2]:.1f} s")


if __name__ == "__main__":
    main()
