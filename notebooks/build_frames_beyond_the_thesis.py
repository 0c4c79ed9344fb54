"""Build notebooks/frames_beyond_the_thesis.ipynb with nbformat (and optionally execute it).

    python notebooks/build_frames_beyond_the_thesis.py            # write the notebook
    python notebooks/build_frames_beyond_the_thesis.py --execute  # write and run it with nbclient
    python notebooks/build_frames_beyond_the_thesis.py --save     # write, run, and keep the outputs in the file
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _nbbuild import notebook, write_and_run  # noqa: E402

OUT = HERE / "frames_beyond_the_thesis.ipynb"

cells = [
    ("md", """# Frames beyond the thesis: behaviour by observed frames, missing-frame strategies, inferred frames

The thesis ends (Ch. 6) with open questions on partially observable frames. This notebook shows,
on synthetic data whose ground truth is known, the library's answers (`docs/frames_beyond_the_thesis.md`
has the equations):

1. **Behaviour that depends on which frames are observed** (`tg.PatternTPGMM`): the mixing
   weights are gated by the observation pattern, learned by EM with the Gaussians; one model goes
   via both objects, to the one it sees, or stays put when it sees none.
2. **Missing-frame strategies** (`TPGMM.regress(..., missing=...)`, `tg.mixtures.impute_frames`):
   the thesis's rule, the demonstrations' mean frame, a broad frame, a frame inferred from a movement.
3. **Frames inferred from an observed movement** (`TPGMM.infer_frames`): the inverse problem.

and, briefly, 4. a role repeated for more frames than demonstrated (`tg.mixtures.repeat_role`) and
5. frame selection (`tg.mixtures.select_frames`)."""),
    ("code", """%matplotlib inline
import time
import warnings
import torch
import matplotlib.pyplot as plt
import torch_tpgmm as tg
from torch_tpgmm.plotting import plot_frames
from torch_tpgmm.datasets.observation_patterns import (observation_pattern_task, observation_pattern_ground_truth,
                                                       sample_observation_pattern_situations)
from torch_tpgmm.datasets.via_points import via_point_task, via_point_ground_truth, sample_via_point_situations
from torch_tpgmm.mixtures import impute_frames, broad_scale, repeat_role, role_instance_frames, select_frames

torch.set_num_threads(1)
F64 = torch.float64
T0 = time.perf_counter()"""),
    ("md", """## 1. Behaviour that depends on which frames are observed

Demonstrations (8 of each): with objects **A and B** present the movement leaves the start, passes
through A at mid-time and arrives at B; with **only A** it goes to A; with **neither** the teacher
**stays put**. Frames: robot (0, the start), A (1), B (2); an absent object's frame is unobserved.

`PatternTPGMM` gates the priors by the pattern `s_n` of observed frames:
`p(x_n | s_n) = sum_i pi_{i|s_n} N(x_n | mu_{n,i}, Sigma_{n,i})`, the products over the observed
frames as in (4.1)-(4.3). EM: the responsibilities include `pi_{i|s_n}`; the M-step of the gate is
`pi_{i|s} = (n_{i,s} + alpha pi_bar_i) / (N_s + alpha)` (Dirichlet prior of `alpha` pseudo-datapoints
centred on the pooled weights). The thesis's model, fitted on the same demonstrations, is the
baseline."""),
    ("code", """demos = observation_pattern_task(8, ("both", "only_a", "none"), 100, random_state=0)
gated = tg.PatternTPGMM(15, 3, 3, pattern_prior=1.0, components_per_pattern={(0, 1, 2): 8, (0, 1): 6, (0,): 1},
                        dtype=F64).fit(demos.X, demos.frames, lengths=demos.lengths)
with warnings.catch_warnings():  # the baseline is stopped at 100 EM iterations (it only serves as a comparison)
    warnings.simplefilter("ignore", tg.ConvergenceWarning)
    thesis = tg.TPGMM(15, 3, 3, max_iter=100, dtype=F64).fit(demos.X, demos.frames, lengths=demos.lengths)
print("demonstrated patterns (robot, A, B):", gated.patterns.int().tolist())

sit = sample_observation_pattern_situations(10, torch.Generator().manual_seed(9))
behaviours = ["both", "only_a", "none", "only_b"]
runs = {}
with torch.no_grad():
    for beh in behaviours:
        X, fr = observation_pattern_ground_truth(sit, beh, 100)
        for name, model in [("pattern-gated", gated), ("thesis", thesis)]:
            runs[beh, name] = torch.stack([model.regress(X[k, :, :1], fr[k], [0], [1, 2])[0] for k in range(10)])
        runs[beh, "truth"] = X[..., 1:]
print(f"{'behaviour':9s} {'model':14s} {'min dist to A':>14s} {'end dist to B':>14s} {'max excursion from start':>26s}")
for beh in behaviours:
    for name in ["pattern-gated", "thesis"]:
        mu = runs[beh, name]
        dA = (mu - sit["a_pos"][:, None]).norm(dim=-1).amin(1).max()
        dB = (mu[:, -1] - sit["b_pos"]).norm(dim=-1).max()
        exc = mu.norm(dim=-1).amax(1).max()
        print(f"{beh:9s} {name:14s} {dA:14.3f} {dB:14.3f} {exc:26.3f}")
stay = runs["none", "pattern-gated"].norm(dim=-1).amax(1)
print(f"stay put (within 0.03 of the start for the whole reproduction): {int((stay < 0.03).sum())}/10 situations "
      f"(thesis's model: {int((runs['none', 'thesis'].norm(dim=-1).amax(1) < 0.03).sum())}/10)")
print("'only_b' was never demonstrated: its gate is that of the smallest demonstrated superset (both objects).")"""),
    ("code", """fig, axes = plt.subplots(2, 4, figsize=(14, 6.4), sharex=True, sharey=True)
for col, beh in enumerate(behaviours):
    X, fr = observation_pattern_ground_truth(sit, beh, 100)
    for row, name in enumerate(["pattern-gated", "thesis"]):
        ax = axes[row, col]
        for k in range(3):
            ax.plot(*runs[beh, "truth"][k].T, color="0.6", lw=1, label="ground truth" if k == 0 else None)
            ax.plot(*runs[beh, name][k].T, color=f"C{k}", lw=2, label=f"reproduction {k}")
            plot_frames(ax, fr[k, 0], scale=0.08, dims=(1, 2))
        ax.plot(0, 0, "ks", ms=6, label="start")
        if beh == "none":
            exc = float(runs[beh, name].norm(dim=-1).amax(1).max())
            ax.text(0.35, 0.45, f"farthest from the start: {1000 * exc:.0f} mm", fontsize=8)
        ax.set_title(f"{name}: {beh}" + (" (never demonstrated)" if beh == "only_b" else ""), fontsize=9)
        ax.set_xlabel("x1 (m)")
        ax.set_ylabel("x2 (m)")
axes[0, 0].legend(fontsize=7, loc="lower right")
fig.suptitle("One model, three demonstrated behaviours: via A and B, to A, stay put (top); the thesis's model (bottom)")
fig.tight_layout()"""),
    ("code", """fig, ax = plt.subplots(figsize=(8, 2.2))
im = ax.imshow(gated.pattern_log_weights.exp().numpy(), aspect="auto", cmap="viridis")
ax.set_yticks(range(3), [str(p) for p in gated.patterns.int().tolist()])
ax.set_xlabel("component i")
ax.set_ylabel("pattern s (robot, A, B)")
ax.set_title("the gate pi_{i|s}: each pattern uses its own components")
fig.colorbar(im, ax=ax, label="pi_{i|s}")
fig.tight_layout()"""),
    ("md", """## 2. Missing-frame strategies

The via-point task (robot, via, goal; the via frame unseen in 2 of 8 demonstrations). In a new
situation the via frame is hidden during the whole reproduction. Strategies of
`regress(..., missing=...)`: `"observed"` (the thesis's rule), `"mean"` (the demonstrations' mean
frame, polar mean of the rotations, kept by `fit` in the state_dict), `"broad"` (the mean frame
scaled by `s`, with `s` derived so that it changes every product by less than `tol`), and
`"infer"` with a watched movement (the frame recognised from an observed execution)."""),
    ("code", """task = via_point_task(8, 100, missing={1: [0, 1]}, random_state=0)
tp = tg.TPGMM(6, 3, 3, dtype=F64).fit(task.X, task.frames, lengths=task.lengths)
new = sample_via_point_situations(10, torch.Generator().manual_seed(2024))
X_new, fr_new = via_point_ground_truth(new, 100)
watched = X_new + 0.005 * torch.randn(X_new.shape, generator=torch.Generator().manual_seed(1), dtype=F64) \\
    * torch.tensor([0, 1, 1], dtype=F64)
hide_via = torch.tensor([True, False, True])

def reproduce(k, strategy):
    frames = tg.Frames(fr_new.A[k, 0], fr_new.b[k, 0], hide_via)
    t = X_new[k, :, :1]
    with torch.no_grad():
        if strategy == "infer (watched)":
            full = impute_frames(tp, frames, "infer", X=watched[k], rotation="planar", rotation_dims=[1, 2])
            return tp.regress(t, full, [0], [1, 2])[0]
        return tp.regress(t, frames, [0], [1, 2], missing=strategy)[0]

strategies = ["observed", "mean", "broad", "infer (watched)"]
errors = {s: [] for s in strategies}
for s in strategies:
    for k in range(10):
        mu, target = reproduce(k, s), X_new[k, :, 1:]
        extent = (target.max(0).values - target.min(0).values).norm()
        errors[s].append(float(((mu - target) ** 2).sum(-1).mean().sqrt() / extent))
for s in strategies:
    e = torch.tensor(errors[s])
    print(f"{s:16s} RMS error to the ground truth: mean {100 * e.mean():5.2f} %, worst {100 * e.max():5.2f} % of the workspace")
frames0 = tg.Frames(fr_new.A[0, 0], fr_new.b[0, 0], hide_via)
print(f"derived broad scale s (tol 1e-3): {float(broad_scale(tp, frames0, [1])[0]):.3g}")"""),
    ("code", """fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
ax = axes[0]
k = 0
ax.plot(*X_new[k, :, 1:].T, color="0.5", lw=3, label="ground truth")
for s, c in zip(strategies, ["C0", "C1", "C2", "C3"]):
    ax.plot(*reproduce(k, s).T, color=c, lw=1.5, ls="--" if s == "broad" else "-", label=s)
plot_frames(ax, tg.Frames(fr_new.A[k, 0], fr_new.b[k, 0], hide_via), scale=0.08, dims=(1, 2))
ax.plot(*new["via_pos"][k], "kx", ms=9, label="hidden via point")
ax.set_xlabel("x1 (m)")
ax.set_ylabel("x2 (m)")
ax.set_title("via frame hidden: reproductions by strategy")
ax.legend(fontsize=8)
ax = axes[1]
t = X_new[0, :, :1]
with torch.no_grad():
    ref = tp.regress(t, frames0, [0], [1, 2])[0]
    scales = torch.logspace(0, 6, 13)
    gap = [float((tp.regress(t, impute_frames(tp, frames0, "broad", scale=s), [0], [1, 2])[0] - ref).norm(dim=-1).max())
           for s in scales]
ax.loglog(scales, gap, "o-", label="broad frame vs the thesis's rule")
ax.loglog(scales, gap[6] * scales[6] / scales, "k:", label="1 / s")
ax.axvline(float(broad_scale(tp, frames0, [1])[0]), color="C3", label="derived s (tol 1e-3)")
ax.set_xlabel("scale s of the broad frame")
ax.set_ylabel("max |TP-GMR difference| (m)")
ax.set_title("a broad frame tends to the thesis's rule as 1/s")
ax.legend(fontsize=8)
fig.tight_layout()"""),
    ("md", """## 3. Frames inferred from an observed movement

`TPGMM.infer_frames(X, frames, which=[1], ...)` maximises the exact product likelihood of the
watched rows over the via frame's pose: its origin by the normal equations (the product's mean is
affine in `b_j` for fixed `A` and responsibilities), its angle by Newton steps, alternated with the
E-step (an ECM, so the likelihood never decreases); it starts from the best of a grid around the
demonstrations' mean frame."""),
    ("code", """M = 6
Xw = watched[:M].reshape(-1, 3)
fr_all = tg.Frames(fr_new.A[:M].reshape(-1, 3, 3, 3), fr_new.b[:M].reshape(-1, 3, 3))
t0 = time.perf_counter()
est, res = tp.infer_frames(Xw, fr_all.with_mask(hide_via), which=[1], lengths=[100] * M, b_dims=[1, 2],
                           rotation="planar", rotation_dims=[1, 2], return_result=True)
elapsed = time.perf_counter() - t0
pos_err = (res.b[:, 0, 1:] - new["via_pos"][:M]).norm(dim=-1)
ang_err = (res.angle[:, 0] - new["via_angle"][:M]).abs()
print(f"{M} watched movements, {elapsed:.2f} s: via position error median {1000 * pos_err.median():.1f} mm "
      f"(max {1000 * pos_err.max():.1f} mm), angle error median {ang_err.median():.3f} rad (max {ang_err.max():.3f}); "
      f"ECM iterations {res.n_iter}, all converged: {bool(res.converged.all())}")
with torch.no_grad():
    truth_ll = torch.stack([tg.mixtures.frame_log_likelihood(tp, watched[m], tg.Frames(fr_new.A[m], fr_new.b[m])).mean()
                            for m in range(M)])
print("log-likelihood per row, estimate - truth:", [round(float(v), 4) for v in res.log_likelihood - truth_ll])"""),
    ("code", """fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
ax = axes[0]
for m in range(3):
    ax.plot(*watched[m, :, 1:].T, color=f"C{m}", lw=1, label=f"watched movement {m}")
    plot_frames(ax, (fr_new.A[m, 0, 1], fr_new.b[m, 0, 1]), scale=0.1, dims=(1, 2), alpha=0.4)
    plot_frames(ax, (res.A[m, 0], res.b[m, 0]), scale=0.1, dims=(1, 2), colors=("k", "k"), width=0.002)
plot_frames(ax, (tp.reference_A[1], tp.reference_b[1]), scale=0.1, dims=(1, 2), colors=("0.6", "0.6"))
ax.set_xlabel("x1 (m)")
ax.set_ylabel("x2 (m)")
ax.set_title("via frames: true (red/green), inferred (black), start = mean (grey)")
ax.legend(fontsize=8)
ax = axes[1]
for m in range(M):
    ax.plot(res.history[:, m], "o-", ms=3, label=f"movement {m}")
ax.axhline(float(truth_ll.mean()), color="k", ls=":", label="mean at the true frames")
ax.set_xlabel("ECM iteration")
ax.set_ylabel("mean log-likelihood per row")
ax.set_title("the likelihood never decreases")
ax.legend(fontsize=7)
fig.tight_layout()"""),
    ("md", """## 4-5. A role repeated, and frame selection

`repeat_role(tp, role_frame=1, n_instances=2)` runs the via role's components once per via
point, in order, on a stretched time axis; `select_frames` drops a frame posed at random in each
demonstration (a distractor) by backward elimination on BIC, and keeps the task's frames."""),
    ("code", """rep = repeat_role(tp, role_frame=1, n_instances=2)
pos = torch.tensor([[0.0, 0.0], [0.35, 0.30], [1.0, 0.0]], dtype=F64)
frames2 = role_instance_frames(tg.Frames.from_poses(pos, torch.tensor([0.0, 0.2, -0.6], dtype=F64)), 1,
                               [tg.Frames.from_poses(torch.tensor([[0.75, 0.40]], dtype=F64), torch.tensor([-0.2], dtype=F64))])
t2 = torch.linspace(0, rep.duration, 200, dtype=F64)[:, None]
with torch.no_grad():
    mu2 = rep.model.regress(t2, frames2, [0], [1, 2])[0]
fig, ax = plt.subplots(figsize=(5.5, 4))
ax.plot(*mu2.T, "C0", lw=2, label="reproduction, two via points")
plot_frames(ax, frames2, scale=0.08, dims=(1, 2))
ax.set_xlabel("x1 (m)")
ax.set_ylabel("x2 (m)")
ax.set_title(f"a model of one via point, run twice (segment {rep.segment[0]:.2f}-{rep.segment[1]:.2f})")
ax.legend(fontsize=8)
fig.tight_layout()
for v in ([0.35, 0.30], [0.75, 0.40]):
    print(f"closest approach to via point {v}: {1000 * float((mu2 - torch.tensor(v, dtype=F64)).norm(dim=-1).min()):.1f} mm")

g = torch.Generator().manual_seed(101)
dpos = torch.rand(8, 2, generator=g, dtype=F64) * torch.tensor([1.2, 0.8], dtype=F64) - torch.tensor([0.1, 0.4], dtype=F64)
distractor = tg.Frames.from_poses(dpos[:, None], ((torch.rand(8, generator=g, dtype=F64) * 2 - 1) * 3.1)[:, None])
full = via_point_task(8, 100, missing={}, random_state=0)
candidates = tg.Frames.cat([full.frames, distractor.repeat_interleave([100] * 8)], dim="frames")
sel = select_frames(full.X, candidates, lengths=full.lengths, n_components=6)
print("kept frames:", sel.kept, "(0 robot, 1 via, 2 goal, 3 distractor)")
print("relevance (4.7) averaged over the task:", [round(float(r), 4) for r in sel.relevance])
print("BIC of each frame set:", {k: round(v) for k, v in sel.criterion.items()})
print(f"notebook ran in {time.perf_counter() - T0:.1f} s")"""),
]


def build() -> nbf.NotebookNode:
    return notebook(cells)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--execute", action="store_true")
    ap.add_argument("--save", action="store_true", help="execute and write the notebook with its outputs")
    args = ap.parse_args()
    if not args.save:
        write_and_run(build(), OUT, execute=args.execute, raise_on_error=True)
        return
    import os
    import time

    from nbclient import NotebookClient

    os.environ.setdefault("MPLBACKEND", "Agg")
    nb = build()
    t0 = time.perf_counter()
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(HERE)}}).execute()
    nbf.write(nb, OUT)
    print(f"wrote {OUT} with outputs (executed in {time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
