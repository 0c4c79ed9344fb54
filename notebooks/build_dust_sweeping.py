"""Build notebooks/dust_sweeping.ipynb with nbformat (and optionally execute it).

    python notebooks/build_dust_sweeping.py            # write the notebook
    python notebooks/build_dust_sweeping.py --execute  # write and run it with nbclient
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _nbbuild import notebook, write_and_run  # noqa: E402

OUT = HERE / "dust_sweeping.ipynb"

cells = [
    ("md", """# Dust sweeping with missing frames on the simulated WAM (thesis Sec. 4.2)

"The aim is to sweep a set of dust spots with a broom on a table and bring the dust inside a dust pan"
(4.2). The whole loop of `torch_tpgmm.tasks`, small enough to run in about a minute: a PyBullet scene (a
table with a dust pan sunk into it, two dust areas of 20 loose flat grains each, a broom whose head is a
dynamic body held to the WAM's tool link), 6 kinesthetic demonstrations by a scripted teacher that sweeps
dust 1 towards dust 2 and both into the pan (in 2 of them one dust area is absent: its frame is
unobserved; each demonstration is kept only if >= 95 % of the dust ends in the pan), a TP-GMM with P = 4
frames (robot, pan, dust 1, dust 2), D = 4 + time, K = 6, and reproductions executed on the robot at
1 kHz (TP-GMR attractor, stiffness from its precision, task-space impedance) in a new situation with all
frames and with a dust area absent. Success is where the grains end up: every present area has >= 80 %
of its grains inside the pan. The full experiment is `python -m torch_tpgmm.experiments.sweeping --out DIR`
(the main job; report in `docs/sweeping.md`)."""),
    ("code", """%matplotlib inline
import time
import numpy as np
import torch
import matplotlib.pyplot as plt
from torch_tpgmm.tasks import Camera, reproduce, snapshot
from torch_tpgmm.tasks.sweeping import FRAME_NAMES, SweepingTask, physical_success
from torch_tpgmm.experiments.sweeping import (COLORS, K_ROT, KP_RANGE, _draw_objects, _draw_path, _top_axes,
                                              case_frames, fit_model, record_demonstrations)

torch.set_num_threads(1)
task = SweepingTask(random_state=0)"""),
    ("md", """## Demonstrations, checked by the dust-in-pan test and recorded through FK
The teacher's hand guides the gravity-compensated robot along minimum-jerk segments (timing and
amplitude varied per demonstration, small tremor), pressing the broom lightly onto the table; the data
are the tool points computed by FK from the recorded joint angles at 100 Hz. Frames follow (4.2.1):
`A_j = blockdiag(1, R_j, 1)`, `b_j = [0, p_j, alpha_j]`, built from the poses PyBullet holds."""),
    ("code", """t0 = time.perf_counter()
demos, recs = record_demonstrations(task, workers=1)
print(f"recorded {len(recs)} demonstrations ({len(recs[0]['t'])} samples each) in {time.perf_counter() - t0:.0f} s")
for s, r in zip(demos, recs):
    print("frames observed", s.observed.tolist(), "| fraction of each area's grains in the pan",
          np.round(r["collected"], 2).tolist(), "| attempts", r["attempts"])
model, frames_demo, lengths = fit_model(task, recs)
print(f"EM: {model.n_iter_} iterations")"""),
    ("code", """fig, axes = plt.subplots(1, 6, figsize=(17, 3.6))
for ax, s, r in zip(axes, demos, recs):
    _draw_objects(ax, s, legend=ax is axes[0]); _draw_path(ax, r["x"], every=40, label="broom on the table")
    _top_axes(ax, "both dust areas" if s.observed.all() else "one dust area absent")
axes[0].legend(fontsize=6, loc="lower left")
fig.suptitle("demonstrations (top view; grey segments: broom head)"); fig.tight_layout()"""),
    ("md", """## Reproductions on the robot in a new situation
With all frames, then with dust 1 absent (its frame unobserved: importance exactly 0). The grains are read
back from PyBullet before and after."""),
    ("code", """new = task.sample_new(demos, 1, "interpolation")[0]
t_grid = torch.as_tensor(recs[0]["t"])[:, None]
fig, axes = plt.subplots(2, 2, figsize=(10, 8), gridspec_kw={"height_ratios": [2, 1]})
for c, sit in enumerate([new, new.without(0)]):
    frames = case_frames(task, "new_all_frames", sit, grain_random_state=np.random.default_rng([0, 5]))
    g0, area = task.grains()
    rep = reproduce(task.scene, model, frames, task.duration, kP_range=KP_RANGE, k_rot=K_ROT)
    g1, _ = task.grains()
    frac = task.collected(sit)
    with torch.no_grad():
        imp = model.frame_importance(t_grid, frames, [0], [1, 2, 3, 4]).numpy()
    print(f"{'all frames' if c == 0 else 'dust 1 absent'}: fraction in the pan per area {np.round(frac, 2).tolist()}, "
          f"success {physical_success(frac)}, tracking RMS {1e3 * rep.tracking_rms:.1f} mm, "
          f"importance of the missing frames {imp[:, ~sit.observed].max() if not sit.observed.all() else 0.0}")
    ax = axes[0, c]
    _draw_objects(ax, sit, legend=c == 0); _draw_path(ax, rep.x, label="broom on the table")
    ax.plot(g0[:, 0], g0[:, 1], "o", ms=2, mfc="none", mec="0.5", label="grains before")
    ax.plot(g1[:, 0], g1[:, 1], "o", ms=2, color="k", label="grains after")
    _top_axes(ax, "all frames" if c == 0 else "dust 1 absent"); ax.legend(fontsize=6, loc="lower left")
    for j, name in enumerate(FRAME_NAMES):
        axes[1, c].plot(recs[0]["t"], imp[:, j], color=COLORS[name], label=name)
    axes[1, c].set_xlabel("t (s)"); axes[1, c].set_ylabel("importance (4.7)")
axes[1, 0].legend(fontsize=7); fig.tight_layout()"""),
    ("code", """img = snapshot(task.scene, Camera(target=(0.52, -0.05, 0.0), distance=0.95, yaw=90.0, pitch=-58.0, width=640, height=480))
plt.figure(figsize=(7, 5.3)); plt.imshow(img); plt.axis("off")
plt.title("end of the last reproduction: the grains in the pan (TinyRenderer)");"""),
]


def build() -> nbf.NotebookNode:
    return notebook(cells)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--execute", action="store_true")
    args = ap.parse_args()
    write_and_run(build(), OUT, execute=False)
    if args.execute:   # run once more and commit the notebook WITH its outputs (figures show on GitHub)
        import os
        from nbclient import NotebookClient
        os.environ.setdefault("MPLBACKEND", "Agg")
        nb = nbf.read(OUT, as_version=4)
        NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(HERE)}}).execute()
        nbf.write(nb, OUT)
        print(f"executed and saved with outputs: {OUT}")


if __name__ == "__main__":
    main()
