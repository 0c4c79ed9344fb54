"""Build notebooks/tpgmm_missing_frames.ipynb with nbformat (and optionally execute it).

    python notebooks/build_tpgmm_missing_frames.py            # write the notebook
    python notebooks/build_tpgmm_missing_frames.py --execute  # write and run it with nbclient
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _nbbuild import notebook, write_and_run  # noqa: E402

OUT = HERE / "tpgmm_missing_frames.ipynb"

cells = [
    ("md", """# TP-GMM with partially observable frames (thesis Ch. 4)

A via-point task on built-in data (`torch_tpgmm.datasets.via_points`): the movement leaves the
fixed **robot** frame, passes through a **via** point along the via frame's x-axis at mid-time,
and arrives at a **goal** frame. Frames are `A = blockdiag(1, R)`, `b = (0, p)` (3.2.1).
The via frame was **not seen in two of the six demonstrations** (its pose is NaN there): the
E-step uses the product over the observed frames only (4.1)-(4.4), the M-step for a frame
sums over the datapoints where it is observed (4.5)-(4.6). During reproduction frames can be
missing too: the model then uses the frames it has."""),
    ("code", """import time
import torch
import matplotlib
import matplotlib.pyplot as plt
import torch_tpgmm as tg
from torch_tpgmm.plotting import task_parameterized as pt
from torch_tpgmm.datasets.via_points import via_point_task, via_point_ground_truth, sample_via_point_situations

torch.set_num_threads(1)
task = via_point_task(n_demos=6, n_steps=100)          # via frame hidden in demos 1 and 2
print(task.frames)
print("via frame observed per demo:", task.situations["mask"][:, 1].tolist())"""),
    ("code", """t0 = time.perf_counter()
tp = tg.TPGMM(n_components=6, n_frames=3, n_features=3, dtype=torch.float64)
tp.fit(task.X, task.frames, lengths=task.lengths, max_iter=100)      # thesis E-step (3.4)/(4.4)
h = tp.log_likelihood_history_
dips = (h[:-1] - h[1:]).clamp_min(0)
print(f"EM: {tp.n_iter_} iterations in {time.perf_counter() - t0:.2f} s, "
      f"mean log-likelihood {h[-1]:.4f}, {int((dips > 0).sum())} dips (largest {dips.max():.2g})")"""),
    ("md", """## Fig. 4.3: the demonstrations and the model seen from each frame
Each panel shows the data projected in one frame, `z = A^{-1}(x - b)`, and the local
Gaussians `Z^mu_{i,j}, Z^Sigma_{i,j}`. The via frame has data from 4 demonstrations only,
yet gets its parameters from them: its Gaussian at mid-movement is small (the via point),
those far from it are wide."""),
    ("code", """fig, axes = pt.plot_demos_in_frames(tp, task.X, task.frames, lengths=task.lengths, frame_labels=["robot", "via", "goal"])
fig.tight_layout()"""),
    ("md", """## Fig. 4.4: reproductions in new situations, with and without the via frame
New via and goal poses; the ground-truth movement of each situation is known
(`via_point_ground_truth`). Columns: all frames observed; the via frame missing during the
whole reproduction; only the robot frame (Fig. 4.9: the average movement)."""),
    ("code", """g = torch.Generator().manual_seed(7)
new = sample_via_point_situations(1, g)
X_true, frames_new = via_point_ground_truth(new, 100)
X_true, frames_new = X_true[0], frames_new[0]                       # (100, 3), frames (100, 3)
t = X_true[:, :1]
situations = [frames_new,
              frames_new.with_mask(torch.tensor([True, False, True])),
              frames_new.with_mask(torch.tensor([True, False, False]))]
fig, axes = pt.plot_tpgmm_overview(tp, t, situations, [0], [1, 2], demos=[X_true] * 3,
                                   frame_labels=["robot", "via", "goal"])"""),
    ("code", """def rel_rms(pred, target):
    ext = (target.max(0).values - target.min(0).values).norm()
    return float(((pred - target) ** 2).sum(-1).mean().sqrt() / ext)

with torch.no_grad():
    for name, fr in zip(["all frames", "no via frame", "robot frame only"], situations):
        mu, _ = tp.regress(t, fr, [0], [1, 2])
        print(f"{name:17s}: RMS error to the ground truth {100 * rel_rms(mu, X_true[:, 1:]):5.1f} % of the extent, "
              f"distance to the via point at t=0.5: {float((mu[50] - new['via_pos'][0]).norm()):.3f}")
    mu0, _ = tp.regress(t, situations[2], [0], [1, 2])
    mean = task.X.reshape(6, 100, 3).mean(0)[:, 1:]
    print(f"robot frame only vs the demonstrations' mean (Fig. 4.9): {100 * rel_rms(mu0, mean):.2f} %")"""),
    ("md", """## Fig. 4.8: the precision measure
`1 / det(Sigma_hat_n)` of the TP-GMR output at each step, averaged over a few new
situations. With the via frame the movement is precise around the via point (the peak
at mid-time); without it there is no reason to be precise there."""),
    ("code", """sit = sample_via_point_situations(4, g)
frames4 = via_point_ground_truth(sit, 100)[1]                         # (4, 100, 3)
with torch.no_grad():
    p_all = torch.stack([tp.precision(t, frames4[m], [0], [1, 2]) for m in range(4)])
    p_novia = torch.stack([tp.precision(t, frames4[m].with_mask(torch.tensor([True, False, True])), [0], [1, 2])
                           for m in range(4)])
fig, ax = plt.subplots(figsize=(6, 3))
pt.plot_precision(ax, t, p_all, label="all frames")
pt.plot_precision(ax, t, p_novia, label="via frame missing", color="C3")
print(f"precision at t=0.5: {p_all[:, 50].mean():.3g} with the via frame, {p_novia[:, 50].mean():.3g} without")"""),
    ("md", """## A frame that disappears during the reproduction
The via frame is occluded for `0.3 <= t < 0.45` only: importance drops to 0 there and the
other frames take over; then it comes back."""),
    ("code", """mask = torch.ones(100, 3, dtype=torch.bool)
mask[30:45, 1] = False
fig, axes = pt.plot_tpgmm_overview(tp, t, [frames_new.with_mask(mask)], [0], [1, 2], frame_labels=["robot", "via", "goal"])
F = tp.frame_importance(t, frames_new.with_mask(mask), [0], [1, 2]).detach()
print("importance rows sum to 1:", bool(torch.allclose(F.sum(-1), torch.ones(100, dtype=F.dtype))),
      "| via frame while occluded:", float(F[30:45, 1].max()))"""),
    ("md", """## Refining the exact product likelihood
With two or more frames the thesis's M-step does not maximise the product likelihood
exactly (design.md, "Two E-steps"); `refine` climbs it by gradient (here L-BFGS) and keeps
the best parameters seen, so it never ends below EM."""),
    ("code", """em = float(tp.score(task.X, task.frames, lengths=task.lengths).detach())
tp.refine(task.X, task.frames, lengths=task.lengths, steps=5, lr=1.0, optimizer="lbfgs")
print(f"mean log-likelihood: EM {em:.4f} -> refine {float(tp.score(task.X, task.frames, lengths=task.lengths).detach()):.4f}")"""),
    ("md", """## Likelihood or reproduction
EM and `refine` maximise the likelihood of the demonstrations; nothing makes TP-GMR pass
close to each of them. `refine_reproduction` climbs the likelihood minus `weight` times
the fraction of the output variance that TP-GMR, run on each demonstration from its own
frames, leaves unexplained. It fits the demonstrations at hand better; whether it
reproduces the *task* better is a separate question, answered here on new situations
whose ground truth is known."""),
    ("code", """import copy

def errors(model, X_all, frames_all):
    with torch.no_grad():
        return torch.tensor([rel_rms(model.regress(X[:, :1], fr, [0], [1, 2])[0], X[:, 1:])
                             for X, fr in zip(X_all, frames_all)])

demos = [task.demo(m) for m in range(task.n_demos)]
X_new, frames_new8 = via_point_ground_truth(sample_via_point_situations(8, torch.Generator().manual_seed(11)), 100)
tp_r = copy.deepcopy(tp).refine_reproduction(task.X, task.frames, [0], [1, 2], lengths=task.lengths, steps=10)
for name, m in [("EM + refine", tp), ("+ refine_reproduction", tp_r)]:
    e_demo = errors(m, [d[0] for d in demos], [d[1] for d in demos])
    e_new = errors(m, X_new, frames_new8)
    print(f"{name:22s} demonstrations: mean {100 * e_demo.mean():.2f} %, worst {100 * e_demo.max():.2f} % | "
          f"new situations (truth): mean {100 * e_new.mean():.2f} % | "
          f"log-likelihood {float(m.score(task.X, task.frames, lengths=task.lengths).detach()):.3f}")"""),
    ("md", """On this task, as on PbDlib's Data02 (README), the refined model reproduces the
demonstrations more closely and new situations less well: with few demonstrations it fits
them, not the task. It is the tool when the demonstrated movements themselves must be
replayed closely from their frames; for generalisation, EM's likelihood is the better
criterion."""),
]


def build() -> nbf.NotebookNode:
    return notebook(cells)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--execute", action="store_true")
    args = ap.parse_args()
    write_and_run(build(), OUT, execute=args.execute, raise_on_error=True)


if __name__ == "__main__":
    main()
