"""The thesis's stiffness map against minimal-intervention LQT gains on the robot (issue 25, item 3).

    python -m torch_tpgmm.experiments.lqt_comparison --out DIR [--task pizza|sweeping] [--quick] [--seed 0]

One TP-GMM (the thesis's settings of the task) is learned from the task's kinesthetic
demonstrations; every situation (the demonstrated ones, then new ones: interpolation and
extrapolation) is executed twice on the simulated WAM at 1 kHz with the same TP-GMR attractor
(3.8)-(3.9), once per way of turning its precision into feedback gains
(:func:`torch_tpgmm.tasks.execute.reproduce`, ``gains=``):

- ``"stiffness"``: the thesis's heuristic, the precision's eigenvalues mapped log-linearly into
  ``[kP_min, kP_max]`` (3.14)-(3.15), critical damping, the attractor's velocity and
  acceleration as feed-forward terms;
- ``"lqt"``: linear quadratic tracking of the attractor weighted by its precision
  (:func:`torch_tpgmm.tasks.execute.lqt_impedance`: ``Q_t = blockdiag(Sigma_t^{-1}, 0)``, control
  cost ``r`` chosen so that the median precision gets the stiffness ``sqrt(kP_min kP_max)``),
  its time-varying gains ``K^P_t``, ``K^V_t`` and feed-forward term from the Riccati recursion.

``--task sweeping``: the main job's demonstrations and TP-GMM, new situations with all frames, the
dust-in-pan test (:func:`run_sweeping`). Per situation and gains (``metrics.json -> runs``): whether
the robot followed, the task's success measure (pizza: the elongation score of the executed pin path,
:func:`torch_tpgmm.tasks.pizza.elongation_score`, m, higher is better; sweeping: the dust-in-pan test
and ``dust_collected``, the smallest area's fraction of grains in the pan), the tracking error
(executed tool point vs attractor, RMS, m), the control effort (mean squared commanded task
acceleration, m^2/s^4) and the mean stiffness (trace / 3, 1/s^2). ``metrics.json -> summary``:
means per gains and region. ``comparison.png``: the three measures per situation.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..core.validation import int_seed
from ..mixtures.frames import Frames
from ..mixtures.tpgmm import TPGMM
from ..tasks import pizza as pz
from ..tasks.sweeping import SweepingTask, physical_success
from . import sweeping as sw

__all__ = ["run", "run_pizza", "main", "TASKS"]

TASKS = ("pizza", "sweeping")
START_BRANCHES = 4   # start postures tried until one is followed (as the pizza experiment)


def _variants(r_scales: Sequence[float]) -> list:
    """``[(label, gains, r_scale)]``: the stiffness map, then LQT at each factor on its default ``r``."""
    return [("stiffness", "stiffness", 1.0)] + [(f"lqt r x{s:g}", "lqt", float(s)) for s in r_scales]


def _summary(runs: list) -> dict:
    """Means per variant over each region (``same``, ``interp``, ``extrap``, ``new`` = both)."""
    out = {}
    for g in dict.fromkeys(r["gains"] for r in runs):
        rows = [r for r in runs if r["gains"] == g]
        out[g] = {}
        for region, kinds in (("same", ("same",)), ("interp", ("interp",)), ("extrap", ("extrap",)),
                              ("new", ("interp", "extrap"))):
            sel = [r for r in rows if r["kind"] in kinds]
            followed = [r for r in sel if r["followed"]]

            def mean(key, rs=followed):
                vals = [r[key] for r in rs if r[key] is not None]
                return float(np.mean(vals)) if vals else None
            out[g][region] = {"n": len(sel), "followed": len(followed),
                              "success_mean": float(np.mean([r["success"] for r in sel])) if sel else None,
                              "tracking_rms_m": mean("tracking_rms_m"), "control_effort": mean("control_effort"),
                              "stiffness_mean": mean("stiffness_mean")}
    return out


def run_pizza(out: Path, quick: bool = False, random_state=0, n_new: int | None = None, verbose: bool = True,
              r_scales: Sequence[float] = (1.0, 0.1, 0.01)) -> dict:
    """The pizza-dough task (thesis 3.2): 4 demonstrations, TP-GMM with K = 6, P = 2, D = 3 + t.

    Parameters
    ----------
    out : pathlib.Path
        Output folder, which must exist (:func:`run` creates it); ``paths.npz`` (the executed pin
        paths at 100 Hz, one per situation and gains) is written into it.
    quick : bool, default False
        Short movements (3 s) and one new situation per region.
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        One integer seed (:func:`~torch_tpgmm.core.validation.int_seed`: an int is used as it is) of
        the situations (``seed``, ``seed + 1``, ``seed + 2``), the scene and the teacher (``seed + 100``);
        the metrics' ``seed``.
    n_new : int or None, default None
        New situations per region (default 1 quick, 5 otherwise).
    verbose : bool, default True
        Print progress.
    r_scales : sequence of float, default (1.0, 0.1, 0.01)
        Factors on LQT's default control cost, one LQT variant each.

    Returns
    -------
    dict
        The metrics: the settings, ``"gains"`` (the variants' labels), ``"runs"`` (one row per
        situation and gains) and ``"summary"`` (means per gains and region); :func:`run` adds
        ``"wall_s"`` and writes them to ``out / "metrics.json"``.

    Raises
    ------
    ValueError
        Naming ``random_state`` when not one of the above.
    """
    seed = int_seed(random_state)
    log = print if verbose else (lambda *a, **k: None)
    n_new = (1 if quick else 5) if n_new is None else int(n_new)
    duration = 3.0 if quick else pz.DURATION
    scene = pz.PizzaScene(random_state=seed)
    try:
        demo_doughs = pz.sample_situations("demo", pz.SETTINGS["n_demos"], random_state=seed)
        situations = [("same", d) for d in demo_doughs]
        situations += [("interp", d) for d in pz.sample_situations("interp", n_new, seed + 1, demo_doughs)]
        situations += [("extrap", d) for d in pz.sample_situations("extrap", n_new, seed + 2, demo_doughs)]
        rng = np.random.default_rng(seed + 100)
        t0 = time.perf_counter()
        demos = [scene.record_demonstration(d, rng, duration=duration) for d in demo_doughs]
        X, frames, lengths = pz.task_data(demos)
        model = TPGMM(pz.SETTINGS["n_components"], pz.SETTINGS["n_frames"], pz.SETTINGS["n_features"]).fit(
            X, frames, lengths=lengths)
        log(f"pizza: {len(demos)} demonstrations recorded and the TP-GMM fitted in {time.perf_counter() - t0:.1f} s")
        sub = int(round(pz.SAMPLE_DT / scene.sim.dt))
        runs, paths = [], []
        for s, (kind, d) in enumerate(situations):
            scene.set_dough(d)
            A, b = scene.dough_frames()
            for g, gains, scale in _variants(r_scales):
                t1 = time.perf_counter()
                rep = scene.execute(model, Frames(A, b), duration=duration, branches=START_BRANCHES, gains=gains,
                                    lqt_r_scale=scale)
                path = rep.x[::sub, :3]
                row = {"situation": s, "kind": kind, "gains": g, "followed": bool(rep.followed),
                       "success": float(pz.elongation_score(path, d)) if rep.followed else 0.0,
                       "tracking_rms_m": rep.tracking_rms if rep.followed else None,
                       "control_effort": rep.control_effort if rep.followed else None,
                       "stiffness_mean": float(np.trace(rep.stiffness, axis1=1, axis2=2).mean() / 3),
                       "lqt_r": rep.timings.get("lqt_r"), "message": rep.message, "wall_s": time.perf_counter() - t1}
                runs.append(row)
                paths.append(path)
                log(f"  {kind:6s} {s:2d} {g:12s}: followed {row['followed']}, elongation {row['success']:.3f} m, "
                    f"tracking {row['tracking_rms_m']}, effort {row['control_effort']}")
    finally:
        scene.close()                 # the PyBullet client
    metrics = {"task": "pizza", "success_measure": "elongation score of the executed pin path (m, higher is better)",
               "seed": seed, "quick": quick, "n_new_per_region": n_new, "duration_s": duration,
               "gains": [v[0] for v in _variants(r_scales)], "runs": runs, "summary": _summary(runs)}
    np.savez_compressed(out / "paths.npz", **{f"path_{i}": p for i, p in enumerate(paths)})
    return metrics


def run_sweeping(out: Path, quick: bool = False, random_state=0, n_new: int | None = None, verbose: bool = True,
                 r_scales: Sequence[float] = (1.0, 0.1, 0.01), workers: int = 1) -> dict:
    """The dust-sweeping task (thesis 4.2, the main job's): its demonstrations and TP-GMM
    (:func:`torch_tpgmm.experiments.sweeping.record_demonstrations`, ``fit_model``), then new
    situations with all frames (half interpolation, half extrapolation) executed with each gains
    variant; success by the dust-in-pan test (every present area >= 80 % of its grains in the pan).

    Parameters
    ----------
    out : pathlib.Path
        Output folder (``paths.npz``).
    quick : bool, default False
        Two new situations.
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The sweeping task's randomness, one integer seed (:func:`~torch_tpgmm.core.validation.int_seed`;
        its demonstrations and situations as the main job's with the same int); the metrics' ``seed``.
    n_new : int or None, default None
        New situations (default 2 quick, 10 otherwise).
    verbose : bool, default True
        Print progress.
    r_scales : sequence of float, default (1.0, 0.1, 0.01)
        Factors on LQT's default control cost, one variant each.
    workers : int, default 1
        Processes for the reproductions (the numbers do not depend on it).

    Returns
    -------
    dict
        The metrics (``run`` writes them).

    Raises
    ------
    ValueError
        Naming ``random_state`` when not one of the above.
    """
    seed = int_seed(random_state)
    log = print if verbose else (lambda *a, **k: None)
    n_new = (2 if quick else 10) if n_new is None else int(n_new)
    task = SweepingTask(random_state=seed)
    t0 = time.perf_counter()
    demos, recs = sw.record_demonstrations(task, workers)
    model, _, _ = sw.fit_model(task, recs)
    new = task.sample_new(demos, n_new // 2, "interpolation") + task.sample_new(demos, n_new - n_new // 2,
                                                                                "extrapolation")
    kinds = ["interp"] * (n_new // 2) + ["extrap"] * (n_new - n_new // 2)
    task.scene.close()
    log(f"sweeping: {len(recs)} demonstrations recorded and the TP-GMM fitted in {time.perf_counter() - t0:.1f} s")
    params = tuple(a.detach().numpy() for a in (model.weights, model.means, model.covariances))
    variants = _variants(r_scales)
    jobs = [dict(seed=seed, index=i, kind="new_all_frames", pan=sit.pan, dust=sit.dust, n_grains=task.n_grains,
                 params=params, duration=task.duration, render=False, gains=gains, lqt_r_scale=scale)
            for i, sit in enumerate(new) for _, gains, scale in variants]
    outs = sw._pool_map(sw.run_case, jobs, workers)
    runs, paths = [], []
    for j, o in enumerate(outs):
        i, (g, _, _) = divmod(j, len(variants))[0], variants[j % len(variants)]
        row = {"situation": i, "kind": kinds[i], "gains": g, "followed": bool(o["followed"]),
               "success": float(physical_success(o["collected"])),
               "dust_collected": float(np.nanmin(o["collected"])),
               "tracking_rms_m": float(np.sqrt(np.mean(o["error"] ** 2))) if o["followed"] else None,
               "control_effort": o["control_effort"] if o["followed"] else None,
               "stiffness_mean": o["stiffness_mean"], "lqt_r": o["timings"].get("lqt_r"), "message": o["message"]}
        runs.append(row)
        paths.append(o["x"][::10])
        log(f"  {row['kind']:6s} {i:2d} {g:12s}: followed {row['followed']}, in the pan {row['dust_collected']:.2f}, "
            f"tracking {row['tracking_rms_m']}, effort {row['control_effort']}")
    np.savez_compressed(out / "paths.npz", **{f"path_{i}": p for i, p in enumerate(paths)})
    return {"task": "sweeping", "success_measure": "dust-in-pan test (1 = every present area >= 80 % in the pan)",
            "seed": seed, "quick": quick, "n_new": n_new, "duration_s": task.duration,
            "gains": [v[0] for v in variants], "runs": runs, "summary": _summary(runs)}


def _figure(metrics: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = metrics["runs"]
    n = max(r["situation"] for r in runs) + 1
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    first = ("success", "elongation score (m)") if metrics["task"] == "pizza" else \
        ("dust_collected", "fraction of the grains in the pan (smallest area)")
    keys = (first, ("tracking_rms_m", "tracking error RMS (m)"),
            ("control_effort", "control effort mean |u|^2 (m^2/s^4)"))
    for ax, (key, label) in zip(axes, keys):
        variants = metrics["gains"]
        for j, (g, marker) in enumerate(zip(variants, "osD^v<>")):
            xs = [r["situation"] + (j - (len(variants) - 1) / 2) * 0.18 for r in runs if r["gains"] == g]
            ys = [np.nan if r[key] is None else r[key] for r in runs if r["gains"] == g]
            ax.plot(xs, ys, marker, label="stiffness map (3.14)" if g == "stiffness" else f"LQT, {g[4:]}")
        kinds = {r["situation"]: r["kind"] for r in runs}
        ax.set_xticks(range(n))
        ax.set_xticklabels([f"{kinds[i][:1]}{i}" for i in range(n)], fontsize=7)
        ax.set_xlabel("situation (s: demonstrated, i: interpolation, e: extrapolation)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[2].set_yscale("log")
    fig.suptitle(f"{metrics['task']}: the thesis's stiffness map vs LQT feedback gains, executed in PyBullet "
                 f"(seed {metrics['seed']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(out, task: str = "pizza", quick: bool = False, random_state=0, n_new: int | None = None,
        verbose: bool = True, r_scales: Sequence[float] = (1.0, 0.1, 0.01), workers: int = 1) -> dict:
    """Run the comparison on ``task`` and write ``metrics.json``, ``comparison.png``, ``paths.npz``.

    Parameters
    ----------
    out : str or pathlib.Path
        Output folder (created if missing).
    task : str, default "pizza"
        One of :data:`TASKS`.
    quick : bool, default False
        Short movements, one new situation per region.
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The run's randomness (:func:`run_pizza`, :func:`run_sweeping`); the CLI's ``--seed``.
    n_new : int or None, default None
        New situations per region.
    verbose : bool, default True
    r_scales : sequence of float, default (1.0, 0.1, 0.01)
        Factors on LQT's default control cost.
    workers : int, default 1
        Processes for the sweeping reproductions.

    Returns
    -------
    dict
        The metrics.

    Raises
    ------
    ValueError
        On an unknown task; naming ``random_state`` when not one of the above.
    """
    if task not in TASKS:
        raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    metrics = (run_pizza(out, quick, random_state, n_new, verbose, r_scales) if task == "pizza"
               else run_sweeping(out, quick, random_state, n_new, verbose, r_scales, workers))
    metrics["wall_s"] = time.perf_counter() - t0
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    _figure(metrics, out / "comparison.png")
    return metrics


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (module docstring): :func:`run`, then one summary line per gains on the new situations.

    Parameters
    ----------
    argv : sequence of str, optional
        Command-line arguments (``sys.argv[1:]`` if None); ``--help`` lists them.

    Returns
    -------
    int
        The exit status, 0.
    """
    ap = argparse.ArgumentParser(prog="python -m torch_tpgmm.experiments.lqt_comparison",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--task", default="pizza", choices=TASKS)
    ap.add_argument("--quick", action="store_true", help="short movements, 1 + 1 new situations")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-new", type=int, default=None, help="new situations per region")
    ap.add_argument("--lqt-r-scale", type=float, nargs="+", default=[1.0, 0.1, 0.01],
                    help="factors on LQT's default control cost, one LQT variant each")
    ap.add_argument("--workers", type=int, default=1, help="processes for the sweeping reproductions")
    a = ap.parse_args(argv)
    m = run(a.out, a.task, a.quick, a.seed, a.n_new, r_scales=a.lqt_r_scale, workers=a.workers)
    for g, regions in m["summary"].items():
        s = regions["new"]
        print(f"{g}: new situations followed {s['followed']}/{s['n']}, success {s['success_mean']}, "
              f"tracking {s['tracking_rms_m']}, effort {s['control_effort']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
