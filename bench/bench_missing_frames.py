"""Benchmark of issue 23, item 2: missing-frame strategies compared (error and time per call).

    python bench/bench_missing_frames.py           # 20 new situations, 5 timing repeats
    python bench/bench_missing_frames.py --tiny    # smoke run (seconds)

The via-point task (``datasets.via_points``: robot, via, goal frames; the via frame unseen in 2
of 8 demonstrations), K = 6, thesis EM. In new situations whose ground-truth movement is known,
frames are hidden during the whole reproduction (the via frame; the goal frame; both) and
TP-GMR (time -> position) is run with each strategy of ``TPGMM.regress(..., missing=...)``:

- ``observed``: the thesis's rule, the product over the observed frames (4.1)-(4.3);
- ``mean``: the demonstrations' mean frame;
- ``broad``: a broad frame at the mean position, scale from ``broad_scale`` (tol 1e-3);
- ``infer (self)``: the pose that maximises the likelihood of the model's own reproduction with
  the observed frames (no extra information: where the model expects the frame);
- ``infer (watched)``: the pose inferred from the watched movement (the ground truth with
  noise 0.005): the frame recognised from an observed execution, then TP-GMR with it. It uses
  information the other strategies do not have, so it is an upper reference, not a peer.

Error: RMS distance of the reproduction to the ground-truth movement, in % of the workspace
(the diagonal of the ground truth's bounding box), mean over situations. Time: median of
``--repeats`` calls of the strategy (imputation + TP-GMR of 100 steps), one thread, float64,
on a shared machine (load printed in the header).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import limit_blas_threads, load_average, median_time  # noqa: E402

limit_blas_threads()

import torch  # noqa: E402

from torch_tpgmm.datasets.via_points import (sample_via_point_situations, via_point_ground_truth,  # noqa: E402
                                             via_point_task)
from torch_tpgmm.exceptions import ConvergenceWarning  # noqa: E402
from torch_tpgmm.mixtures.frames import Frames  # noqa: E402
from torch_tpgmm.mixtures.missing_frames import impute_frames  # noqa: E402
from torch_tpgmm.mixtures.tpgmm import TPGMM  # noqa: E402

F64 = torch.float64
HIDDEN = {"via hidden": [1], "goal hidden": [2], "via+goal hidden": [1, 2]}
STRATEGIES = ("observed", "mean", "broad", "infer (self)", "infer (watched)")


def reproduce(tp, strategy, t, frames, watched):
    with torch.no_grad():
        if strategy == "infer (watched)":
            full = impute_frames(tp, frames, "infer", X=watched, rotation="planar", rotation_dims=[1, 2])
            return tp.regress(t, full, [0], [1, 2])[0]
        name = "infer" if strategy == "infer (self)" else strategy
        return tp.regress(t, frames, [0], [1, 2], missing=name)[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--situations", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    n_sit, repeats = (2, 1) if args.tiny else (args.situations, args.repeats)
    hidden = dict(list(HIDDEN.items())[:1]) if args.tiny else HIDDEN
    torch.set_num_threads(args.threads)
    task = via_point_task(8, 100, missing={1: [0, 1]}, random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        tp = TPGMM(6, 3, 3, dtype=F64).fit(task.X, task.frames, lengths=task.lengths)
    sit = sample_via_point_situations(n_sit, torch.Generator().manual_seed(2024))
    X_true, fr = via_point_ground_truth(sit, 100)
    noise = torch.Generator().manual_seed(1)
    watched = X_true + 0.005 * torch.randn(X_true.shape, generator=noise, dtype=F64) * torch.tensor([0, 1, 1], dtype=F64)
    print(f"missing-frame strategies on the via-point task: {n_sit} new situations, K = 6, "
          f"{args.threads} thread(s), {load_average()}")
    print(f"{'hidden':18s} {'strategy':16s} {'RMS error (% workspace)':>24s} {'worst':>8s} {'ms per call':>12s}")
    for label, hide in hidden.items():
        mask = torch.ones(3, dtype=torch.bool)
        mask[hide] = False
        for strategy in STRATEGIES:
            errs = []
            for k in range(n_sit):
                frames = Frames(fr.A[k, 0], fr.b[k, 0], mask)
                t = X_true[k, :, :1]
                mu = reproduce(tp, strategy, t, frames, watched[k])
                target = X_true[k, :, 1:]
                extent = (target.max(0).values - target.min(0).values).norm()
                errs.append(float(((mu - target) ** 2).sum(-1).mean().sqrt() / extent))
            frames0 = Frames(fr.A[0, 0], fr.b[0, 0], mask)
            ms = 1e3 * median_time(lambda: reproduce(tp, strategy, X_true[0, :, :1], frames0, watched[0]), repeats)
            print(f"{label:18s} {strategy:16s} {100 * statistics.mean(errs):24.2f} {100 * max(errs):8.2f} {ms:12.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
