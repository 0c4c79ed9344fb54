"""Build notebooks/pizza_dough.ipynb with nbformat (and optionally execute it).

    python notebooks/build_pizza_dough.py            # write the notebook
    python notebooks/build_pizza_dough.py --execute  # write and run it with nbclient

The notebook runs the experiment in its fast mode (``quick=True``: the thesis's four methods)
unless the environment variable ``PIZZA_FULL=1`` is set; the measured full-size table is in
docs/pizza.md.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _nbbuild import notebook, write_and_run  # noqa: E402

OUT = HERE / "pizza_dough.ipynb"

cells = [
    ("md", """# Rolling out a pizza dough on the simulated WAM (thesis 3.2, Figs. 3.2-3.6)

The rolling pin moves from its initial pose to the centre of an elliptic dough, back and forth
along the dough's **minor** axis, then lifts. Input `t`, output the pin position (D = 3 + t);
two frames (P = 2) exactly as (3.2): the robot, `A_1 = I, b_1 = 0`, and the dough,
`A_2 = blockdiag(1, R_n), b_2 = [0, p_n]`, read from the dough's pose in PyBullet.
Four kinesthetic demonstrations (a scripted teacher's hand guides the gravity-compensated
WAM; the data are the robot's joint states through FK, at 100 Hz), K = 6.

Every method's regressed mean is the attractor of a virtual spring-damper (3.14)-(3.15) with
stiffness from its precision, **executed on the WAM in PyBullet at 1 kHz** (task-space
impedance, the pin held horizontal)."""),
    ("code", """import os, json, tempfile, time
import numpy as np
import torch
import matplotlib.pyplot as plt
from IPython.display import Image, Markdown, display
from torch_tpgmm.tasks import pizza as pz
from torch_tpgmm.experiments import pizza as ex

torch.set_num_threads(1)
QUICK = os.environ.get("PIZZA_FULL") != "1"
print("methods registered:", list(ex.METHODS))
OUT = tempfile.mkdtemp(prefix="pizza_")  # figures, metrics.json, reproductions.npz
print("fast mode" if QUICK else "full run")"""),
    ("md", """## Frames from the scene

A dough is `[x, y, angle, major, minor]` (m, rad, full axis lengths). The frames are built
from the pose PyBullet reports for the dough body:"""),
    ("code", """scene = pz.PizzaScene()
dough = [0.56, 0.04, 0.5, 0.2, 0.12]
scene.set_dough(dough)
A, b = scene.dough_frames()
print("A_2 =\\n", A[1].numpy().round(4), "\\nb_2 =", b[1].numpy().round(4))
scene.close()
demo = pz.sample_situations("demo", 4, random_state=0)
for region in ("interp", "extrap"):
    s = pz.sample_situations(region, 3, random_state=1, demo_doughs=demo)
    print(region, "inside the hull of the demonstrated positions:", pz.in_hull(s[:, :2], demo[:, :2]))
try:
    pz.check_dough([0.2, 0.0, 0.0, 0.2, 0.12])
except ValueError as e:
    print("ValueError:", e)"""),
    ("md", """## The comparison of Fig. 3.6

`ex.run` records the demonstrations, fits every method of the registry, executes every
reproduction (the 4 demonstrated situations and the new ones) and writes the figures,
`metrics.json`, `table.md` and `reproductions.npz`. The headline rows are the thesis's four
methods (`thesis_method: true`): TP-GMM, multi-streams GMR built from GMMs, the standard PGMM,
and GPR with a trajectory-models database whose GP hyper-parameters are chosen for
extrapolation by leave-one-situation-out over the demonstrations
(`GPRTrajectoryDatabase(hyperparameters="leave_one_out")`); the full run adds the
marginal-likelihood database and the Ch. 2 models as extra rows. Below the table: the thesis's
claim beside each measure, whether it holds here, and the measured reason where it does not."""),
    ("code", """t0 = time.perf_counter()
# fast mode: 3-s movements, 1 + 1 new situations, the thesis's four methods;
# PIZZA_FULL=1: every registered method, 10 + 10 new situations
metrics = ex.run(OUT, quick=QUICK, verbose=False)
print(f"{time.perf_counter() - t0:.0f} s;", json.dumps(metrics["timings_s"], indent=None))
print("tracking RMS (executed vs attractor, all reproductions):", f"{metrics['tracking_rms_m']:.2e} m")
display(Markdown(ex.table(metrics)))"""),
    ("md", """Demonstrations (dashed) and executed reproductions in the demonstrated situations (Fig. 3.4):"""),
    ("code", """display(Image(f"{OUT}/fig_3_4_same_situations.png"))"""),
    ("md", """New situations: interpolation (blue, inside the hull of the '+') and extrapolation (red) (Fig. 3.5):"""),
    ("code", """display(Image(f"{OUT}/fig_3_5_new_situations.png"))"""),
    ("md", """The four measures (Fig. 3.6). The elongation score (caption of Fig. 3.6): over the datapoints
of the executed path on the dough surface, the cumulated distance along the minor axis minus that
along the major axis (m; higher is better)."""),
    ("code", """display(Image(f"{OUT}/fig_3_6_comparison.png"))"""),
    ("md", """The thesis's first two graphs on their own: RMS error and likelihood in the demonstrated
situations (error bars: one standard deviation over the situations, resp. the datapoints):"""),
    ("code", """display(Image(f"{OUT}/fig_3_6_rms_same.png"))
display(Image(f"{OUT}/fig_3_6_loglik_same.png"))
g = metrics["methods"]["GPR + GMM database"]["gpr_hyperparameters"]
print("GPR database, leave-one-out: length-scale", round(g["loo_selected_lengthscale"], 5), "noise ratio",
      g["loo_selected_noise_ratio"], "; criterion (RMS of the left-out demonstration)",
      round(g["loo_criterion_min_m"], 4), "to", round(g["loo_criterion_max_m"], 4), "m over the grid")"""),
    ("md", """The score recomputed from `reproductions.npz` for one reproduction, and the surface datapoints:"""),
    ("code", """z = np.load(f"{OUT}/reproductions.npz")
r = next(i for i in range(10**6) if str(z[f"kind_{i}"]) == "extrap")
path, d = z[f"exec_{r}"], z[f"dough_{r}"]
on = pz.surface_mask(path, d)
print(z[f"method_{r}"], "elongation", round(pz.elongation_score(path, d), 4), "m over", int(on.sum()), "datapoints")
fig, ax = plt.subplots(figsize=(4, 4))
e = pz.dough_outline(d)
ax.plot(e[:, 0], e[:, 1], color="0.5", label="dough")
ax.plot(path[:, 0], path[:, 1], lw=0.8, label="executed path")
ax.plot(path[on, 0], path[on, 1], ".", ms=2, label="on the surface")
ax.set_aspect("equal"); ax.set_xlabel("x1 (m)"); ax.set_ylabel("x2 (m)"); ax.legend(fontsize=7)
ax.set_title("Datapoints counted by the elongation score")
import io
buf = io.BytesIO()
fig.savefig(buf, format="png", dpi=80)
plt.close(fig)
display(Image(data=buf.getvalue()))"""),
    ("md", """Rendered snapshots (PyBullet TinyRenderer, headless) of TP-GMM's reproduction in an
extrapolation situation:"""),
    ("code", """display(Image(f"{OUT}/snapshots_tpgmm.png"))"""),
]


def build() -> nbf.NotebookNode:
    return notebook(cells)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--execute", action="store_true")
    args = ap.parse_args()
    write_and_run(build(), OUT, execute=False)
    if args.execute:  # commit the notebook with its outputs (figures show without running it)
        from nbclient import NotebookClient

        nb = nbf.read(OUT, as_version=4)
        NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(HERE)}}).execute()
        nbf.write(nb, OUT)
        print(f"wrote {OUT} with outputs")


if __name__ == "__main__":
    main()
