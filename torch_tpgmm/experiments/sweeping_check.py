"""Attractor check of the dust-sweeping experiment (4.2): the geometric visit test on the TP-GMR attractor.

``python -m torch_tpgmm.experiments.sweeping_check --seeds 0-4 [--quick] [--workers N] [--json PATH]``

For each seed it records the demonstrations (with their dust-in-pan check), fits the TP-GMM and draws
the reproduction cases exactly as ``python -m torch_tpgmm.experiments.sweeping --seed S`` does (the
same functions of :mod:`torch_tpgmm.experiments.sweeping`, the same random streams, so the same
situations and the same model), then applies the geometric visit test
(:func:`~torch_tpgmm.tasks.sweeping.visit_test`, the experiment's ``visit_rate`` diagnostic) to the
TP-GMR attractor (3.8)-(3.9) itself: the mean of the regression given the time, on the 1 kHz grid
the controller follows. Printed per seed: the demonstrated situations (all frames, one dust area
absent), the new situations with all frames (interpolation / extrapolation) and with one dust area
absent; then, over all seeds given, the visits of the new all-frames situations by how far (rad) a
dust area's yaw lies outside the yaws that area was demonstrated with.

What it measures: whether the motion the model asks for passes over each present area's centre, on
the table, with the area's yaw, in order, and ends over the pan. It is not the experiment's success
test (the grains in the pan, which needs the physics): nothing is executed, so it says nothing about
tracking, joint limits, the grains or the pan. It costs the demonstrations (~6 x 5.4 s simulated,
run in ``--workers`` processes) and ~1 s for the attractors per seed instead of the full run's
~80 reproductions.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from ..core.validation import int_seed
from ..tasks.execute import attractor
from ..tasks.sweeping import SweepingTask, visit_test
from .parallel import BACKENDS, default_workers
from .sweeping import (KINDS, N_NEW, N_NEW_QUICK, case_frames, fit_model, record_demonstrations,
                       reproduction_cases)

__all__ = ["check_seed", "yaw_excess", "yaw_table", "parse_seeds", "seed_line", "summary", "to_json", "main",
           "YAW_BINS"]

CHECKED = KINDS[:4]                       # the kinds whose frames say where the dust is
# yaw-excess bins (lo, hi) in rad: the first holds excess 0 (within the demonstrated yaws), the others lo <= excess < hi
YAW_BINS = ((0.0, 0.0), (0.0, 0.1), (0.1, 0.2), (0.2, 0.3), (0.3, np.inf))


def yaw_excess(sit, demos) -> float:
    """How far (rad) the yaw of an observed dust area of ``sit`` lies outside the yaws that area has
    in the demonstrations where it is present: max_j max(yaw_j - max_m yaw_mj, min_m yaw_mj - yaw_j, 0).

    Parameters
    ----------
    sit : Situation
    demos : list of Situation
        The demonstrations' situations.

    Returns
    -------
    float
    """
    out = 0.0
    for j in range(2):
        if not sit.observed[2 + j]:
            continue
        yaws = np.array([d.dust[j, 2] for d in demos if d.observed[2 + j]])
        y = float(sit.dust[j, 2])
        out = max(out, y - yaws.max(), yaws.min() - y)
    return float(out)


def check_seed(random_state=0, quick: bool = False, n_new: int | None = None, dt: float = 1e-3, close: bool = True,
               workers: int = 1, backend: str = "process") -> dict:
    """Attractor check of one seed (module docstring); ``workers`` processes (or Ray tasks, ``backend="ray"``)
    record the demonstrations.
    Returns a dict: ``counts`` {kind: [visits, cases]}, ``by_region`` {kind_region: [visits, cases]},
    ``cases`` (list of dicts: kind, region, visited (the visit test on the attractor), yaw_excess_rad
    (new all-frames cases), situation, frames, attractor (T, 4)), ``demonstrations_redone``,
    ``em_iterations``, ``log_likelihood``, ``cpu_s``, ``wall_s``; with ``close=False`` also ``task``
    and ``model`` (the scene left open, e.g. to execute a case).

    Parameters
    ----------
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The experiment's randomness, one integer seed (:func:`~torch_tpgmm.core.validation.int_seed`:
        an int is used as it is) as ``python -m torch_tpgmm.experiments.sweeping --seed`` takes it;
        the result's ``seed``.
    quick : bool, default False
        The experiment's quick cases.
    n_new : int, optional
        New situations (default the experiment's).
    dt : float, default 1e-3
        Time step of the attractor (s), > 0.
    close : bool, default True
        Close the scene at the end.
    workers : int, default 1
    backend : {"process", "ray"}, default "process"
        Where the workers run (:func:`~torch_tpgmm.experiments.parallel.pool_map`).

    Returns
    -------
    dict

    Raises
    ------
    ValueError
        Naming ``dt`` when not positive, ``random_state`` when not one of the above.
    """
    if dt <= 0:
        raise ValueError(f"dt: expected > 0, got {dt}")
    seed = int_seed(random_state)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    task = SweepingTask(random_state=seed)
    n_new = (N_NEW_QUICK if quick else N_NEW) if n_new is None else int(n_new)
    try:
        demos, recs = record_demonstrations(task, workers, backend)
        model, _, _ = fit_model(task, recs)
        rows = []
        for kind, sit, region in reproduction_cases(task, demos, n_new, quick):
            if kind not in CHECKED:
                continue
            frames = case_frames(task, kind, sit, grains=False)
            _, mean, _ = attractor(model, frames, task.duration, dt)
            ok = visit_test(mean, sit, table_z=task.scene.table_z)
            rows.append(dict(kind=kind, region=region, visited=bool(ok["visited"]), situation=sit, frames=frames,
                             attractor=mean,
                             yaw_excess_rad=yaw_excess(sit, demos) if kind == "new_all_frames" else None))
    finally:
        if close:
            task.scene.close()
    counts = {k: [sum(r["visited"] for r in rows if r["kind"] == k), sum(r["kind"] == k for r in rows)]
              for k in CHECKED}
    by_region = {}
    for kind in ("new_all_frames", "new_one_missing"):
        for reg in ("interpolation", "extrapolation"):
            rs = [r["visited"] for r in rows if r["kind"] == kind and r["region"] == reg]
            by_region[f"{kind}_{reg}"] = [sum(rs), len(rs)]
    out = dict(seed=seed, counts=counts, by_region=by_region, cases=rows, em_iterations=int(model.n_iter_),
               demonstrations_redone=int(sum(r["attempts"] - 1 for r in recs)),
               log_likelihood=float(model.best_log_likelihood_), cpu_s=time.process_time() - cpu0,
               wall_s=time.perf_counter() - wall0)
    if not close:
        out.update(task=task, model=model)
    return out


def yaw_table(results) -> list:
    """Visits (the attractor's visit test) of the new all-frames situations of ``results`` (list of
    :func:`check_seed` dicts) per ``YAW_BINS`` bin of :func:`yaw_excess`: list of (lo, hi, {region:
    [visits, cases]}).

    Parameters
    ----------
    results : list of dict
        :func:`check_seed` results.

    Returns
    -------
    list of (float, float, dict)
    """
    rows = [r for res in results for r in res["cases"] if r["kind"] == "new_all_frames"]
    table = []
    for lo, hi in YAW_BINS:
        cell = {}
        for reg in ("extrapolation", "interpolation"):
            ex = [(r["visited"], r["yaw_excess_rad"]) for r in rows if r["region"] == reg]
            sel = [ok for ok, e in ex if (e == 0.0 if hi == 0.0 else 0.0 < e and lo <= e < hi)]
            cell[reg] = [sum(sel), len(sel)]
        table.append((lo, hi, cell))
    return table


def parse_seeds(spec: str) -> list:
    """'0-4' -> [0, 1, 2, 3, 4]; '0,3,5-6' -> [0, 3, 5, 6].

    Parameters
    ----------
    spec : str

    Returns
    -------
    list of int

    Raises
    ------
    ValueError
        Naming ``seeds`` for a malformed spec.
    """
    seeds = []
    try:
        for part in spec.split(","):
            a, _, b = part.strip().partition("-")
            lo, hi = int(a), int(b) if b else int(a)
            if hi < lo:
                raise ValueError
            seeds.extend(range(lo, hi + 1))
    except ValueError:
        raise ValueError(f"seeds: expected e.g. '0-4' or '0,3,5-9' (non-negative, increasing ranges), "
                         f"got {spec!r}") from None
    return seeds


def _frac(c) -> str:
    return f"{c[0]}/{c[1]}" if c[1] else "-"


def _bin_name(lo, hi) -> str:
    if hi == 0.0:
        return "within the demonstrated yaws"
    if np.isinf(hi):
        return f"{lo:.1f} rad outside and more"
    return f"{lo:.1f}-{hi:.1f} rad outside" if lo > 0.0 else f"up to {hi:.1f} rad outside"


def seed_line(r: dict) -> str:
    """One line of the report for a :func:`check_seed` result.

    Parameters
    ----------
    r : dict

    Returns
    -------
    str
    """
    c, g = r["counts"], r["by_region"]
    return (f"seed {r['seed']}: demonstrated all frames {_frac(c['same_all_frames'])}, one missing "
            f"{_frac(c['same_one_missing'])}; new all frames {_frac(c['new_all_frames'])} (interpolation "
            f"{_frac(g['new_all_frames_interpolation'])}, extrapolation {_frac(g['new_all_frames_extrapolation'])}); "
            f"new one frame missing {_frac(c['new_one_missing'])} ({_frac(g['new_one_missing_interpolation'])}, "
            f"{_frac(g['new_one_missing_extrapolation'])}) visit the areas and end over the pan; demonstrations "
            f"redone {r['demonstrations_redone']}; EM {r['em_iterations']} it, log-lik "
            f"{r['log_likelihood']:.4f}; {r['cpu_s']:.1f} s CPU")


def summary(results) -> str:
    """The totals over the seeds of ``results`` and the yaw-excess table (:func:`yaw_table`).

    Parameters
    ----------
    results : list of dict
        :func:`check_seed` results.

    Returns
    -------
    str
    """
    total = {k: [sum(r["counts"][k][i] for r in results) for i in (0, 1)] for k in CHECKED}
    lines = [f"seeds {','.join(str(r['seed']) for r in results)}: "
             + ", ".join(f"{k} {_frac(v)}" for k, v in total.items()),
             "new situations, all frames, by the largest dust yaw outside its demonstrated range:"]
    for lo, hi, cell in yaw_table(results):
        lines.append(f"  {_bin_name(lo, hi):30s} extrapolation {_frac(cell['extrapolation']):>7s}   "
                     f"interpolation {_frac(cell['interpolation']):>7s}")
    return "\n".join(lines)


def to_json(results) -> dict:
    """The counts, the yaw-excess table and the per-case verdicts of ``results``, JSON-serialisable.

    Parameters
    ----------
    results : list of dict
        :func:`check_seed` results.

    Returns
    -------
    dict
    """
    keep = ("kind", "region", "visited", "yaw_excess_rad")
    return dict(totals={k: [sum(r["counts"][k][i] for r in results) for i in (0, 1)] for k in CHECKED},
                yaw_table=[dict(lo=lo, hi=None if np.isinf(hi) else hi, **cell) for lo, hi, cell in yaw_table(results)],
                per_seed=[dict(seed=r["seed"], counts=r["counts"], by_region=r["by_region"],
                               em_iterations=r["em_iterations"], log_likelihood=r["log_likelihood"],
                               cases=[{k: c[k] for k in keep} for c in r["cases"]]) for r in results])


def main(argv=None) -> int:
    """The command line: ``python -m torch_tpgmm.experiments.sweeping_check [--seeds 0-4] [--quick]
    [--n-new N] [--workers N] [--json FILE]``; runs :func:`check_seed` per seed and prints the report.

    Parameters
    ----------
    argv : list of str, optional
        Default ``sys.argv[1:]``.

    Returns
    -------
    int
        The exit status (0).
    """
    parser = argparse.ArgumentParser(prog="python -m torch_tpgmm.experiments.sweeping_check", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0", help="seeds, e.g. 0-4 or 0,3,5-9 (default 0)")
    parser.add_argument("--quick", action="store_true",
                        help="the experiment's --quick cases (2 demonstrated, 1 with a frame missing, 2 new)")
    parser.add_argument("--n-new", type=int, default=None, help="new situations per seed (default 20, 2 with --quick)")
    parser.add_argument("--workers", type=int, default=None,
                        help=f"processes recording the demonstrations (default {default_workers()}; results do not depend on it)")
    parser.add_argument("--backend", choices=BACKENDS, default="process",
                        help="where the workers run: local processes, or Ray tasks (pip install 'torch_tpgmm[ray]')")
    parser.add_argument("--json", default=None, help="also write the counts and per-case verdicts to this file")
    args = parser.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        parser.error(str(e))
    cpu0, wall0 = time.process_time(), time.perf_counter()
    results = []
    for s in seeds:
        results.append(check_seed(s, quick=args.quick, n_new=args.n_new,
                                  workers=default_workers() if args.workers is None else max(1, args.workers),
                                  backend=args.backend))
        print(seed_line(results[-1]), flush=True)
    print(summary(results))
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(f"{len(seeds)} seed(s) in {wall:.1f} s wall, {cpu:.1f} s CPU of this process (attractor only, nothing executed)")
    if args.json:
        doc = dict(seeds=seeds, quick=args.quick, **to_json(results))
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
