"""Data-parallel EM: 2 gloo processes against 1 (issue 24, item 1).

    python bench/bench_distributed.py                 # N = 1e6, K = 10, D = 3, 20 EM iterations, 3 interleaved runs
    python bench/bench_distributed.py --points 200000 --repeats 1
    python bench/bench_distributed.py --tiny          # smoke run
    python bench/bench_distributed.py --json          # one JSON line: the times and the ratio of the medians

Runs ``examples/distributed_fit.py --time`` alternately under ``torchrun --standalone
--nproc-per-node 2`` and as one process (``GMM.fit`` in memory), one thread per process, and prints
each run's wall time of the fit and the ratio of the medians (2 processes / 1). On a machine shared
with other jobs a second process may get no free core: quote the load average with the numbers.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "distributed_fit.py"


def run(points: int, processes: int) -> float:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    args = [str(EXAMPLE), "--points", str(points), "--time", "--json"]
    if processes > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}", *args]
    else:
        cmd = [sys.executable, *args]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("{")][-1]
    return json.loads(line)["seconds"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    if a.tiny:
        a.points, a.repeats = 20000, 1
    two, one = [], []
    for _ in range(a.repeats):  # interleaved
        two.append(run(a.points, 2))
        one.append(run(a.points, 1))
    ratio = statistics.median(two) / statistics.median(one)
    r = dict(points=a.points, two_processes=two, one_process=one, ratio=ratio, load=os.getloadavg()[0])
    if a.json:
        print(json.dumps(r))
        return
    print(f"GMM K=10 D=3 N={a.points}, 20 EM iterations, load average {r['load']:.1f}")
    print("2 processes: " + ", ".join(f"{t:.2f}" for t in two) + " s")
    print("1 process:   " + ", ".join(f"{t:.2f}" for t in one) + " s")
    print(f"ratio of the medians (2 / 1): {ratio:.2f}")


if __name__ == "__main__":
    main()
