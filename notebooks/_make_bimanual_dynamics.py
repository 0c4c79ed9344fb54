"""Builds notebooks/bimanual_dynamics.ipynb with nbformat (run: python notebooks/_make_bimanual_dynamics.py).

Executes it once with nbclient when called with --execute (checks that it runs)."""
import sys
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _nbbuild import notebook, write_and_run  # noqa: E402

md = nbf.v4.new_markdown_cell
code = nbf.v4.new_code_cell

cells = [
    md("""# Statistical dynamical systems: a clapping-like bimanual task (thesis 3.3)

Each hand is a unit virtual mass pulled by a spring towards a moving attractor (3.15),
`x'' = K^P (y_hat - x) - kV x'`. The demonstrations are turned into attractor paths
`y = x''/kP + x' kV/kP + x`, a TP-GMM is learned on `[t, y]` for each hand with three
candidate frames — a **box** that moves independently of the hands (irrelevant by
construction), the **torso**, and the **other hand** (3.16)-(3.19) — and the reproduction
integrates both hands jointly, each hand's other-hand frame being built at every step from
the other hand's current position. The stiffness `K^P` comes from the TP-GMR covariance
(bounded, log-linear in the precision)."""),
    code("""import time
import matplotlib
import matplotlib.pyplot as plt
import torch

import torch_tpgmm as tg
from torch_tpgmm.datasets.bimanual import FRAME_NAMES, clapping_task
from torch_tpgmm.dynamics import BimanualSystem, SpringDamperSystem, push
from torch_tpgmm.plotting import plot_frame_importance

torch.set_num_threads(1)
OUT = None  # a folder to save the figures to, e.g. pathlib.Path("figures")
demo = clapping_task(n_demos=5, n_steps=200, random_state=0)
M, T, dt = demo.n_demos, demo.n_steps, demo.dt
print(M, "demonstrations of", T, "steps; frames:", FRAME_NAMES)"""),
    code("""fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
for m in range(M):
    ax[0].plot(demo.x_left[m, :, 0], demo.x_left[m, :, 1], color="tab:blue", lw=1)
    ax[0].plot(demo.x_right[m, :, 0], demo.x_right[m, :, 1], color="tab:red", lw=1)
    ax[0].plot(demo.box_position[m, :, 0], demo.box_position[m, :, 1], color="k", lw=0.6, alpha=0.5)
ax[0].set_title("demonstrations (blue: left, red: right, black: box)"); ax[0].set_aspect("equal")
sep_demo = (demo.x_right - demo.x_left).norm(dim=-1)
ax[1].plot(demo.t, sep_demo.T, color="gray", lw=1)
ax[1].set_xlabel("t [s]"); ax[1].set_ylabel("hand distance"); ax[1].set_title("distance between the hands")
fig.tight_layout()"""),
    md("## Learning: a TP-GMM on [t, y] per hand, the other hand as a candidate frame"),
    code("""t_all = demo.t.expand(M, T).reshape(-1, 1)
fx = demo.fixed_frames()  # box and torso, per datapoint (M, T)
fixed = tg.Frames(fx.A.reshape(M * T, 2, 3, 3), fx.b.reshape(M * T, 2, 3))
t0 = time.perf_counter()
system = BimanualSystem.from_demonstrations(t_all, demo.x_left.reshape(-1, 2), demo.x_right.reshape(-1, 2),
                                            fixed, lengths=demo.lengths, dt=dt, n_components=10,
                                            model_options=dict(max_iter=300))  # EM converges in ~120 iterations
print(f"fitted both hands in {time.perf_counter() - t0:.2f} s")
print(system.left)"""),
    code("""fig, ax = plt.subplots(1, 2, figsize=(9, 2.8), sharey=True)
with torch.no_grad():
    for a, hand, s in zip(ax, ("left", "right"), (system.left, system.right)):
        imp = s.model.frame_importance(demo.t[:, None], demo.hand_frames(hand)[0], [0], [1, 2])
        plot_frame_importance(a, demo.t, imp, labels=list(FRAME_NAMES))
        a.set_title(f"{hand} hand: frame importance (demo 1)")
        print(hand, "mean importance", dict(zip(FRAME_NAMES, imp.mean(0).tolist())))
fig.tight_layout()"""),
    md("""## Reproduction in a new situation, with a push

The box follows a path never demonstrated. At t = 0.5 s the right hand is pushed sideways
(an extra acceleration of 6 m/s² for 0.1 s). The left hand adapts to keep the demonstrated
hand-to-hand relation; the box has no influence."""),
    code("""new = clapping_task(n_demos=1, random_state=11).fixed_frames()[0]  # (T, 2) frames: a new box path
u = push(T, dt, start=0.5, duration=0.1, acceleration=[6.0, 0.0], dtype=torch.float64)
t0 = time.perf_counter()
with torch.no_grad():
    left, right = system.rollout(T, dt, frames=new)
    pl, pr = system.rollout(T, dt, frames=new, perturbation_right=u)
print(f"two closed-loop bimanual rollouts of {T} steps: {time.perf_counter() - t0:.2f} s")
sep, sep_p = (right.x - left.x).norm(dim=-1), (pr.x - pl.x).norm(dim=-1)
print(f"hand distance vs demonstrations: RMS {float((sep - sep_demo.mean(0)).pow(2).mean().sqrt()):.4f} "
      f"(demonstrated range {float(sep_demo.min()):.3f}-{float(sep_demo.max()):.3f})")
dr, dl = (pr.x - right.x).norm(dim=-1), (pl.x - left.x).norm(dim=-1)
print(f"push: right hand displaced by up to {float(dr.max()):.4f}; at the end right {float(dr[-1]):.4f}, "
      f"left {float(dl[-1]):.4f} (it followed); distance deviation at the end {float((sep_p - sep).abs()[-1]):.1e}")

fig, ax = plt.subplots(1, 3, figsize=(13, 3.5))
ax[0].plot(new.b[:, 0, 1], new.b[:, 0, 2], "k", lw=0.8, label="box")
ax[0].plot(left.x[:, 0], left.x[:, 1], "tab:blue", label="left")
ax[0].plot(right.x[:, 0], right.x[:, 1], "tab:red", label="right")
ax[0].plot(pl.x[:, 0], pl.x[:, 1], "tab:blue", ls="--", label="left (push on right)")
ax[0].plot(pr.x[:, 0], pr.x[:, 1], "tab:red", ls="--", label="right (pushed)")
ax[0].set_aspect("equal"); ax[0].legend(fontsize=7); ax[0].set_title("reproduction")
ax[1].plot(demo.t, sep_demo.T, color="gray", lw=0.8)
ax[1].plot(demo.t, sep, "k", label="reproduction"); ax[1].plot(demo.t, sep_p, "g--", label="with push")
ax[1].axvspan(0.5, 0.6, color="orange", alpha=0.3); ax[1].legend(fontsize=7); ax[1].set_title("hand distance")
ax[2].plot(demo.t, dr, "tab:red", label="right (pushed)"); ax[2].plot(demo.t, dl, "tab:blue", label="left")
ax[2].axvspan(0.5, 0.6, color="orange", alpha=0.3); ax[2].legend(fontsize=7)
ax[2].set_title("displacement from the unperturbed reproduction"); ax[2].set_xlabel("t [s]")
fig.tight_layout()"""),
    code("""fig, ax = plt.subplots(1, 2, figsize=(9, 2.8), sharey=True)
with torch.no_grad():
    for a, hand, s, other in zip(ax, ("left", "right"), (system.left, system.right), (pr, pl)):
        imp = s.model.frame_importance(demo.t[:, None], system.frames_along(other, new), [0], [1, 2])
        plot_frame_importance(a, demo.t, imp, labels=list(FRAME_NAMES))
        a.axvspan(0.5, 0.6, color="orange", alpha=0.3)
        a.set_title(f"{hand} hand: importance along the pushed reproduction")
fig.tight_layout()"""),
    md("""## One hand alone: back to the learned path after a push

Without the other-hand frame (box and torso only), a pushed hand returns to its
time-indexed path; 64 pushes in random directions run as one batched rollout."""),
    code("""solo = SpringDamperSystem.from_demonstrations(t_all, demo.x_left.reshape(-1, 2), fixed, lengths=demo.lengths,
                                             dt=dt, n_components=10)
x0 = demo.x_left[:, 0].mean(0)
g = torch.Generator().manual_seed(0)
U = push(T, dt, 0.5, 0.1, 8 * torch.nn.functional.normalize(torch.randn(64, 2, generator=g, dtype=torch.float64), dim=-1),
         dtype=torch.float64)
with torch.no_grad():
    free = solo.rollout(T, dt, new, x0=x0)
    batch = solo.rollout(T, dt, new, x0=x0, perturbation=U)
dist = (batch.x - free.x).norm(dim=-1)  # (64, T)
print(f"distance to the learned path: before the push {float(dist[:, :50].max()):.1e}, peak {float(dist.max()):.4f}, "
      f"0.5 s after the push {float(dist[:, 110:].max()):.4f}, at the end {float(dist[:, -1].max()):.1e}")
k = torch.linalg.eigvalsh(free.stiffness)
fig, ax = plt.subplots(1, 2, figsize=(9, 2.8))
ax[0].plot(demo.t, dist.T, color="tab:purple", lw=0.5, alpha=0.5); ax[0].axvspan(0.5, 0.6, color="orange", alpha=0.3)
ax[0].set_title("64 pushed rollouts: distance to the path"); ax[0].set_xlabel("t [s]")
ax[1].plot(demo.t, k); ax[1].set_title("stiffness eigenvalues K^P [1/s²]"); ax[1].set_xlabel("t [s]")
fig.tight_layout()
if OUT is not None:
    OUT.mkdir(parents=True, exist_ok=True)
    for i in plt.get_fignums():
        plt.figure(i).savefig(OUT / f"bimanual_dynamics_{i}.png", dpi=100)"""),
]

write_and_run(notebook(cells), HERE / "bimanual_dynamics.ipynb", execute="--execute" in sys.argv)
