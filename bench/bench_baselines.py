"""Benchmark of issue 6: time per reproduction step, TP-GMM vs multi-streams GMR, P = 2..6.

    python bench/bench_baselines.py          # P = 2..6, T = 200, medians of 9 runs
    python bench/bench_baselines.py --tiny   # smoke run (seconds)

Both models are fitted on the same synthetic demonstrations (time + 2-D position, P random
scaled-rotation frames) with the same K and timed, in the same process, on one batched
reproduction of T steps (multi-streams: a GMR per frame, projection back, product of the
P projected Gaussians; TP-GMM: one product per component, then one GMR). The thesis
reports TP-GMM faster because it needs fewer Gaussian products (3.2). The peer here is
our own multi-streams implementation (no PyPI package implements it).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torch_tpgmm.experiments.comparison import step_time_vs_frames  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tiny", action="store_true")
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args(argv)
    frames = (2, 3) if args.tiny else (2, 3, 4, 5, 6)
    T = 50 if args.tiny else 200
    rows = step_time_vs_frames(frames, n_components=3, T=T, n_timing=3 if args.tiny else args.repeats)
    print(f"time per reproduction step (batched over T={T} steps), median of runs, torch {torch.__version__}")
    print(f"{'P':>3} {'TP-GMM us/step':>15} {'multi-streams us/step':>22} {'ratio ours/theirs':>18}")
    for r in rows:
        print(f"{r['P']:>3} {r['tpgmm_us']:>15.2f} {r['multistream_us']:>22.2f} {r['ratio']:>18.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
