"""Builds notebooks/humanoid_tasks.ipynb with nbformat (run: python notebooks/_make_humanoid_tasks.py --execute,
which also runs it and saves it with its outputs).

The notebook runs in a fast mode by default (``FAST = True``: the clapping skill with a push and
a short sweep with the broom on the floor); set ``FAST = False`` for all three skills at the
sizes of ``python -m torch_tpgmm.experiments.humanoid``."""
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _nbbuild import notebook, write_and_run  # noqa: E402

cells = [
    ("md", """# The humanoid's bimanual skills with statistical dynamical systems (thesis 3.3)

Both arms of the simulated COMAN (upper body on a **fixed base**) are driven at 1 kHz in
PyBullet by virtual spring-damper systems (3.15) whose attractor and stiffness come from
TP-GMR (3.8)-(3.9); each hand's candidate frames are the torso, a box moving along an
S-shaped path, and the **other hand** (3.16)-(3.19), `A = blockdiag(1, R_other)`,
`b = (0, x_other)`: learned with the demonstrated rotations; in reproduction the frame is at the
other hand's current position with the rotation it had in the demonstrations at that step (its
executed rotation makes the common motion of both hands unstable on this 4-DOF arm, see
`docs/humanoid.md`). The legs are drawn, the base is fixed (no balance). Task-space impedance
of each arm through its Jacobian plus gravity compensation realises the motion
(`torch_tpgmm.tasks.humanoid_control`). The demonstrations are scripted teachers that drag
the gravity-compensated arms; they are recorded through the forward kinematics of the
joint states (`RobotSim.record_demonstration`)."""),
    ("code", """import io
import time
import numpy as np
import matplotlib.pyplot as plt
import torch
from IPython.display import Image, display

from torch_tpgmm.sim import RobotSim
from torch_tpgmm.tasks import humanoid as H

torch.set_num_threads(1)
FAST = True   # False: all three skills, as `python -m torch_tpgmm.experiments.humanoid`
sim = RobotSim("coman", collision=False)  # nothing touches the robot: no collision shapes
rng = np.random.default_rng(0)
dur, n_demos = (2.5, 3) if FAST else (4.0, 5)
n = int(round(dur / sim.dt))
teachers = [H.clapping_teacher(rng, dur)[0] for _ in range(n_demos)]
boxes = [H.random_box_path(rng, n + 1) for _ in teachers]
t0 = time.perf_counter()
demos = H.record_bimanual_demos(sim, teachers, dur, boxes)
task = H.BimanualTask(H.learn_bimanual(demos, 4, kP=400.0), dur, demos)
print(f"{n_demos} clapping demonstrations of {dur} s recorded and learned (K = 4, P = 3) in "
      f"{time.perf_counter() - t0:.1f} s")"""),
    ("md", """## Reproduction with the box on a new S-path, then with a 30 N push on the left hand

The right hand follows the pushed left hand (its other-hand frame moved), so the clapping
goes on; 0.5 s after the push the hand-to-hand motion is back on the unpushed one."""),
    ("code", """box = H.s_path(n)
nominal = H.reproduce_bimanual(sim, task, box)
t_push = 0.45 * dur
pushed = H.reproduce_bimanual(sim, task, box, pushes=[("LHand", [0.0, 30.0, 0.0], t_push, t_push + 0.2)])
rel = (pushed.x[:, 0] - pushed.x[:, 1]) - (nominal.x[:, 0] - nominal.x[:, 1])
k = min(int(round((t_push + 0.7) / sim.dt)), n - 1)
print(f"executed hands vs impedance attractors: RMS {nominal.tracking_rms():.1e} m")
print(f"push: pushed-hand peak deviation {np.linalg.norm(pushed.x[:, 1] - nominal.x[:, 1], axis=-1).max():.3f} m, "
      f"other hand {np.linalg.norm(pushed.x[:, 0] - nominal.x[:, 0], axis=-1).max():.3f} m, "
      f"relative error 0.5 s after the push {np.linalg.norm(rel[k]):.1e} m")
imp = H.importance_along(task, nominal, box, every=20)
print("mean frame importance (torso, box, other hand):", imp.mean((0, 1)).round(3))

fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
for h, (c, name) in enumerate((("tab:red", "right"), ("tab:blue", "left"))):
    for d in demos:
        ax[0].plot(d.x[:, h, 1], d.x[:, h, 2], color=c, alpha=0.25, lw=0.8)
    ax[0].plot(nominal.x[:, h, 1], nominal.x[:, h, 2], color=c, lw=2, label=f"{name} hand")
ax[0].set(xlabel="y (m)", ylabel="z (m)", title="Hand trails, front view (thin: demonstrations)")
ax[0].legend()
ti = nominal.t[::20][: imp.shape[0]]
for j, name in enumerate(H.FRAME_NAMES):
    ax[1].plot(ti, imp[:, 0, j], label=name)
ax[1].set(xlabel="t (s)", ylabel="importance (4.7)", title="Right hand: frame importance")
ax[1].legend()
ax[2].plot(nominal.t, np.linalg.norm(nominal.x[:, 0] - nominal.x[:, 1], axis=-1), label="no push")
ax[2].plot(pushed.t, np.linalg.norm(pushed.x[:, 0] - pushed.x[:, 1], axis=-1), label="30 N push, left hand")
ax[2].axvspan(t_push, t_push + 0.2, color="0.85", label="push")
ax[2].set(xlabel="t (s)", ylabel="hand distance (m)", title="Clapping goes on after the push")
ax[2].legend()
fig.tight_layout()
buf = io.BytesIO()
fig.savefig(buf, format="png", dpi=70)
display(Image(buf.getvalue()))   # inline in any matplotlib backend (also Agg)
plt.close(fig)"""),
    ("md", """## Sweeping with the broom on the floor (Fig. 3.14)

The broom is one PyBullet body pinned to both hands; its head collides with the floor
(friction, soft contact) in the demonstrations and in the reproduction. The head's height
above the floor, the contact penetration and the normal force are read from PyBullet at every
step."""),
    ("code", """from torch_tpgmm.tasks.humanoid_control import add_floor
sim2 = RobotSim("coman", collision=False)
floor = (add_floor(sim2, H.FLOOR_Z), H.FLOOR_Z)
broom = H.sweeping_broom()
sdur = 3.0 if FAST else 4.0
ns = int(round(sdur / sim2.dt))
rng2 = np.random.default_rng(1)
sweepers = [H.sweeping_teacher(rng2, sdur) for _ in range(4 if FAST else 5)]
sdemos, sfloor = H.record_sweeping_demos(sim2, sweepers, sdur, [H.random_box_path(rng2, ns + 1) for _ in sweepers],
                                         broom, floor)
stask = H.BimanualTask(H.learn_bimanual(sdemos, 6, fit_options=dict(reg_covar=1e-6)), sdur, sdemos)
sbox = H.s_path(ns)
sweep = H.reproduce_bimanual(sim2, stask, sbox, broom=broom, floor=floor)
height, pen, force = sweep.broom_floor.T
print(f"demonstrations: head within 5 mm of the floor in {[round(float(np.mean(r[:, 0] <= 0.005)), 3) for r in sfloor]}")
print(f"reproduction: head within 5 mm of the floor in {np.mean(height <= 0.005):.3f} of the steps, "
      f"max penetration {1e3 * pen.max():.2f} mm, mean height {1e3 * height.mean():.2f} mm, mean normal force {force.mean():.1f} N")
simp = H.importance_along(stask, sweep, sbox, every=20, per_dimension=True).mean((0, 1))
print("importance per direction (rows torso, box, other hand; columns x, y, z):\\n", simp.round(3))
fig, ax = plt.subplots(figsize=(6, 3))
ax.plot(sweep.t, 1e3 * height, label="head: lowest point above the floor")
ax.axhline(5, color="k", ls=":", label="5 mm")
ax.set(xlabel="t (s)", ylabel="height above the floor (mm)", title="Broom head during the sweep (PyBullet)")
ax.legend(fontsize=7)
buf = io.BytesIO()
fig.savefig(buf, format="png", dpi=70)
display(Image(buf.getvalue()))
plt.close(fig)
sim2.close()"""),
    ("md", """## All three skills (tracking with hand switching, sweeping with a broom)

With `FAST = False` this runs the experiment (figures, PyBullet snapshots and `metrics.json`
in `results/humanoid`); see `python -m torch_tpgmm.experiments.humanoid --help`."""),
    ("code", """if not FAST:
    from torch_tpgmm.experiments.humanoid import run
    metrics = run("results/humanoid")
    print({k: metrics[k] for k in ("clapping", "tracking", "sweeping", "tracking_rms_m")})
else:
    print("FAST mode: set FAST = False to run tracking and sweeping too")
sim.close()"""),
]

OUT = HERE / "humanoid_tasks.ipynb"
write_and_run(notebook(cells), OUT, execute=False)
if "--execute" in sys.argv:  # commit the notebook with its outputs (figures show without running it)
    import os

    import nbformat as nbf
    from nbclient import NotebookClient

    os.environ.setdefault("MPLBACKEND", "Agg")
    nb = nbf.read(OUT, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(HERE)}}).execute()
    nbf.write(nb, OUT)
    for c in nb.cells:
        for o in c.get("outputs", []) if c.cell_type == "code" else []:
            if o.get("output_type") == "stream":
                print(o["text"], end="")
            elif o.get("output_type") == "error":
                print("ERROR", o["ename"], o["evalue"])
    print(f"wrote {OUT} with outputs")
