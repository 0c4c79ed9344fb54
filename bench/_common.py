"""Timing helpers shared by the benchmarks (``bench/bench_*.py``); not a benchmark itself.

- :func:`limit_blas_threads`: the thread count for numpy's BLAS and OpenMP, from
  ``--threads`` on the command line (default 1), set in the environment before numpy is
  imported (call it before ``import numpy``);
- :func:`median_time`: median wall (or process CPU) time of several runs after a warm-up;
- :func:`row`: one result line, ours [theirs, ratio ours/theirs];
- :func:`load_average`: the 1-minute load average and the CPU count, for the header.

``python bench/_common.py --tiny`` times a no-op (so the benchmark smoke test can run it).
"""
from __future__ import annotations

import os
import statistics
import sys
import time


def limit_blas_threads(default: str = "1") -> str:
    """``OMP/OPENBLAS/MKL_NUM_THREADS`` (unless already set) from ``--threads N`` in ``sys.argv``."""
    threads = sys.argv[sys.argv.index("--threads") + 1] if "--threads" in sys.argv[:-1] else default
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(v, threads)
    return threads


def median_time(fn, repeats: int, warmup: int = 1, timer=time.perf_counter) -> float:
    """Median of ``max(repeats, 1)`` timings of ``fn()`` (seconds) after ``warmup`` untimed calls.
    ``timer=time.process_time`` gives this process's CPU time (on a shared, oversubscribed CPU
    the wall time also counts the time the process waits for a core)."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(max(repeats, 1)):
        t0 = timer()
        fn()
        ts.append(timer() - t0)
    return statistics.median(ts)


def row(name: str, ours: float, theirs: float | None = None, width: int = 52, digits: int = 2) -> None:
    """Print ``name  ours ms [theirs ms  ratio ours/theirs]`` (times in seconds)."""
    line = f"{name:{width}s} {ours * 1e3:10.{digits}f} ms"
    if theirs is not None:
        line += f" {theirs * 1e3:10.{digits}f} ms   ratio ours/theirs {ours / theirs:6.3f}"
    print(line)


def load_average() -> str:
    """``"load average L on C CPUs"`` (empty where the platform has no load average)."""
    try:
        return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    except (AttributeError, OSError):  # pragma: no cover
        return ""


if __name__ == "__main__":
    row("median_time of a no-op (timer overhead)", median_time(lambda: None, 5))
