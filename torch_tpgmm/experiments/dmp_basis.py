"""Thesis 5.4 / Figs. 5.7-5.9: RMS error of DMP reproductions vs number of basis functions
and vs number of stored parameters, for WLS, GMR1 and GMR2.

Discrete: the 30 LASA handwriting shapes (7 human demonstrations each, 1000 samples, 2-D).
Every demonstration gets its own DMP (as in the thesis, one demonstration per model),
with ``tau`` = its duration, start and goal = its first and last samples, start velocity
its recorded one; the reproduction is the open-loop rollout on the demonstration's own
time grid, and its RMS error is ``sqrt(mean_t,d (y_demo - y_repro)^2)``. A shape's error
is the mean over its 7 demonstrations. All DMPs of one (learner, N) pair are fitted and
rolled out as one batch (``DMP(batch_shape=(n_demos,))``).

Periodic: the project's walking (12-D, 3 periods) and clapping (6-D, 5 periods) data.
Fixture: the Chapter-5 code release's demonstration ``dmp-gmr-v1.0/Data.mat``, from the folder
given by ``--data`` (a clone's ``tests/data``; not shipped with the package).

One command produces the full table and the figures::

    python -m torch_tpgmm.experiments.dmp_basis --out results/dmp_basis [--plot] [--data tests/data]

(``--shapes Angle Sine`` or ``--n-basis 2 3 4`` for a subset; ``--step`` subsamples the
1000 recorded samples, default 2; ``--threads 1`` avoids OpenMP contention on shared CPUs).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Sequence

import torch

from ..dmp.model import DMP, n_parameters
from ..datasets.dmp import lasa_shapes, load_lasa, periodic_dataset, load_dmp_gmr_fixture

FORCINGS = ("wls", "gmr1", "gmr2")

__all__ = [
    "lasa_arrays",
    "rms_errors",
    "lasa_experiment",
    "periodic_experiment",
    "summarise",
    "format_table",
    "equal_parameter_comparison",
    "plot",
    "main",
]


def lasa_arrays(shapes: Sequence[str] | None = None, demos: Sequence[int] | None = None, step: int = 1,
                dtype=torch.float64):
    """LASA as arrays (:func:`~torch_tpgmm.datasets.dmp.load_lasa` per shape).

    Parameters
    ----------
    shapes : sequence of str, optional
        The ``S`` LASA shape names; all 30 (:func:`~torch_tpgmm.datasets.dmp.lasa_shapes`) if None.
    demos : sequence of int, optional
        Indices of the ``M`` demonstrations of each shape; all 7 if None.
    step : int, default 1
        Keep every ``step``-th of the 1000 recorded samples (``dt`` scaled by it).
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    Y : Tensor (S, M, T, 2)
        Positions.
    YD : Tensor (S, M, T, 2)
        Recorded velocities.
    dt : Tensor (S, M)
        Sampling steps (s).
    names : list of str
        The ``S`` shape names.

    Raises
    ------
    ValueError
        From :func:`~torch_tpgmm.datasets.dmp.load_lasa`: an unknown shape, a bad ``step`` or
        ``demos`` index.
    """

    names = list(shapes) if shapes is not None else lasa_shapes()
    Y, YD, DTS = [], [], []
    for name in names:
        ds = load_lasa(name, demos=demos, step=step, dtype=dtype)
        Y.append(torch.stack([d["pos"] for d in ds]))
        YD.append(torch.stack([d["vel"] for d in ds]))
        DTS.append(torch.tensor([d["dt"] for d in ds], dtype=dtype))
    return torch.stack(Y), torch.stack(YD), torch.stack(DTS), names


def rms_errors(Y: torch.Tensor, dt: torch.Tensor, n_basis: Sequence[int], forcings: Sequence[str] = FORCINGS,
               periodic: bool = False, n_periods: float = 1.0, yd0: torch.Tensor | None = None,
               progress: bool = False, **dmp_kwargs) -> torch.Tensor:
    """Per-demonstration RMS error of the reproduction, ``sqrt(mean_t,d (y_demo - y_repro)^2)``.

    For each learner and N, one batched :class:`DMP` (one member per demonstration) is fitted
    and rolled out open loop for ``T`` steps.

    Parameters
    ----------
    Y : Tensor (B, T, D)
        Demonstrations, one DMP each.
    dt : Tensor (B,)
        Their sampling steps (s).
    n_basis : sequence of int
        Numbers of basis functions N.
    forcings : sequence of str, default ("wls", "gmr1", "gmr2")
        The learners: WLS (5.6), GMR with diagonal (5.9) or full (5.10) covariances.
    periodic : bool, default False
        Periodic DMPs (5.4).
    n_periods : float, default 1.0
        Periods covered by each demonstration (periodic).
    yd0 : Tensor (B, D), optional
        Start velocities of the rollout; if None the DMP's own (from :meth:`DMP.fit`:
        finite differences of the data).
    progress : bool, default False
        Print the mean RMS and time of each (learner, N).
    **dmp_kwargs
        Go to :class:`DMP` (e.g. ``alpha_z``, and the GMR learners' EM hyperparameters
        ``max_iter``, ``tol``, ``reg_covar``).

    Returns
    -------
    Tensor (len(forcings), len(n_basis), B)
        The RMS errors (units of ``Y``).
    """
    B, T, D = Y.shape
    out = torch.empty(len(forcings), len(n_basis), B, dtype=Y.dtype)
    for a, forcing in enumerate(forcings):
        for b, N in enumerate(n_basis):
            t0 = time.perf_counter()
            dmp = DMP(D, N, forcing=forcing, periodic=periodic, batch_shape=(B,), dtype=Y.dtype, **dmp_kwargs)
            dmp.fit(Y, dt=dt, n_periods=n_periods)
            with torch.no_grad():
                yr = dmp.rollout(T, yd0=yd0)[0]
            out[a, b] = (yr - Y).pow(2).mean((-1, -2)).sqrt()
            if progress:
                print(f"  {forcing:5s} N={N:2d}: mean RMS {float(out[a, b].mean()):.4g}  "
                      f"({time.perf_counter() - t0:.1f} s)", flush=True)
    return out


def lasa_experiment(shapes: Sequence[str] | None = None, n_basis: Sequence[int] = tuple(range(2, 21)),
                    demos: Sequence[int] | None = None, step: int = 2, forcings: Sequence[str] = FORCINGS,
                    progress: bool = False, max_iter: int = 100, tol: float = 1e-5, **dmp_kwargs) -> dict:
    """The LASA table: dict with ``rms`` (S, F, Nb) (mean over demos), ``rms_demo`` (S, M, F, Nb),
    ``shapes``, ``n_basis``, ``forcings``, ``n_parameters`` (F, Nb), ``n_dims``, ``seconds``.

    ``step`` subsamples the 1000 recorded samples (default 2: 500 per demo, dt doubled);
    EM stops after ``max_iter`` iterations or when the mean log-likelihood per datapoint
    (standardised data) changes by less than ``tol`` (the RMS errors change by < 1% between
    ``tol=1e-5`` and ``1e-8``).

    Parameters
    ----------
    shapes : sequence of str, optional
        The ``S`` LASA shapes; all 30 if None.
    n_basis : sequence of int, default 2..20
        Numbers of basis functions ``N`` (``Nb`` of them).
    demos : sequence of int, optional
        Indices of the ``M`` demonstrations per shape; all 7 if None.
    step : int, default 2
        Subsampling of the recorded samples.
    forcings : sequence of str, default ("wls", "gmr1", "gmr2")
        The ``F`` learners (:func:`rms_errors`).
    progress : bool, default False
        Print progress per (learner, N).
    max_iter : int, default 100
        EM iterations at most.
    tol : float, default 1e-5
        EM tolerance.
    **dmp_kwargs
        Passed to :func:`rms_errors`.

    Returns
    -------
    dict
        ``"rms"`` Tensor (S, F, Nb), ``"rms_demo"`` Tensor (S, M, F, Nb), ``"shapes"`` list of str,
        ``"n_basis"``, ``"forcings"`` lists, ``"n_parameters"`` Tensor (F, Nb) (5.4.1),
        ``"n_dims"`` int (2), ``"seconds"`` float (wall-clock).
    """
    dmp_kwargs.update(max_iter=max_iter, tol=tol)
    t0 = time.perf_counter()
    Y, YD, dt, names = lasa_arrays(shapes, demos, step)
    S, M, T, D = Y.shape
    rms = rms_errors(Y.reshape(S * M, T, D), dt.reshape(S * M), n_basis, forcings,
                     yd0=YD[:, :, 0].reshape(S * M, D), progress=progress, **dmp_kwargs)
    rms_demo = rms.reshape(len(forcings), len(n_basis), S, M).permute(2, 3, 0, 1)
    return {
        "rms": rms_demo.mean(1),
        "rms_demo": rms_demo,
        "shapes": names,
        "n_basis": list(n_basis),
        "forcings": list(forcings),
        "n_parameters": torch.tensor([[n_parameters(f, N, D) for N in n_basis] for f in forcings]),
        "n_dims": D,
        "seconds": time.perf_counter() - t0,
    }


def periodic_experiment(names: Sequence[str] = ("walking", "clapping"), n_basis: Sequence[int] = tuple(range(2, 21)),
                        forcings: Sequence[str] = FORCINGS, progress: bool = False, max_iter: int = 100,
                        tol: float = 1e-5, **dmp_kwargs) -> dict:
    """Periodic table on the project's walking / clapping data
    (:func:`~torch_tpgmm.datasets.dmp.periodic_dataset`, one demonstration per set).

    Parameters
    ----------
    names : sequence of str, default ("walking", "clapping")
        The ``S`` data sets.
    n_basis : sequence of int, default 2..20
        Numbers of basis functions ``N`` (``Nb`` of them).
    forcings : sequence of str, default ("wls", "gmr1", "gmr2")
        The ``F`` learners (:func:`rms_errors`).
    progress : bool, default False
        Print progress per (learner, N).
    max_iter : int, default 100
        EM iterations at most.
    tol : float, default 1e-5
        EM tolerance.
    **dmp_kwargs
        Passed to :func:`rms_errors`.

    Returns
    -------
    dict
        ``"rms"`` Tensor (S, F, Nb), ``"shapes"``, ``"n_basis"``, ``"forcings"`` lists,
        ``"n_parameters"`` list of ``S`` Tensors (F, Nb) (the sets differ in dimension),
        ``"n_dims"`` list of int, ``"seconds"`` float (wall-clock).
    """
    dmp_kwargs.update(max_iter=max_iter, tol=tol)

    t0 = time.perf_counter()
    rows, dims = [], []
    for name in names:
        d = periodic_dataset(name)
        y = d["y"]
        r = rms_errors(y[None], torch.tensor([d["dt"]], dtype=y.dtype), n_basis, forcings, periodic=True,
                       n_periods=d["n_periods"], progress=progress, **dict(dmp_kwargs))
        rows.append(r[..., 0])
        dims.append(y.shape[-1])
    return {
        "rms": torch.stack(rows),
        "shapes": list(names),
        "n_basis": list(n_basis),
        "forcings": list(forcings),
        "n_parameters": [torch.tensor([[n_parameters(f, N, D) for N in n_basis] for f in forcings]) for D in dims],
        "n_dims": dims,
        "seconds": time.perf_counter() - t0,
    }


def fixture_experiment(fixtures_dir, n_basis: Sequence[int] = tuple(range(2, 21)), forcings: Sequence[str] = FORCINGS,
                       max_iter: int = 100, tol: float = 1e-5, **dmp_kwargs) -> dict:
    """The Chapter-5 code release's demonstration (``dmp-gmr-v1.0/Data.mat``, 2-D, 200
    samples, recorded velocities and accelerations): ``rms`` (1, F, Nb).

    One DMP per learner and N, fitted with the recorded velocities and accelerations and rolled
    out on the demonstration's grid.

    Parameters
    ----------
    fixtures_dir : str or path-like
        Folder holding ``dmp-gmr-v1.0/Data.mat`` (a clone's ``tests/data``).
    n_basis : sequence of int, default 2..20
        Numbers of basis functions ``N`` (``Nb`` of them).
    forcings : sequence of str, default ("wls", "gmr1", "gmr2")
        The ``F`` learners.
    max_iter : int, default 100
        EM iterations at most.
    tol : float, default 1e-5
        EM tolerance.
    **dmp_kwargs
        Passed to :class:`DMP`.

    Returns
    -------
    dict
        ``"rms"`` Tensor (1, F, Nb), ``"shapes"`` (``["dmp-gmr-v1.0"]``), ``"n_basis"``,
        ``"forcings"``, ``"n_parameters"`` Tensor (F, Nb), ``"n_dims"`` int.

    Raises
    ------
    ValueError
        If the file is not in ``fixtures_dir``.
    """

    d = load_dmp_gmr_fixture(fixtures_dir)
    y = d["pos"]
    B, T, D = 1, y.shape[0], y.shape[1]
    out = torch.empty(len(forcings), len(n_basis), dtype=y.dtype)
    for a, forcing in enumerate(forcings):
        for b, N in enumerate(n_basis):
            dmp = DMP(D, N, forcing=forcing, max_iter=max_iter, tol=tol, dtype=y.dtype, **dmp_kwargs)
            dmp.fit(y, dt=d["dt"], yd=d["vel"], ydd=d["acc"])
            with torch.no_grad():
                out[a, b] = (dmp.rollout(T)[0] - y).pow(2).mean().sqrt()
    return {"rms": out[None], "shapes": ["dmp-gmr-v1.0"], "n_basis": list(n_basis), "forcings": list(forcings),
            "n_parameters": torch.tensor([[n_parameters(f, N, D) for N in n_basis] for f in forcings]), "n_dims": D}


def equal_parameter_comparison(rms: torch.Tensor, n_params: torch.Tensor) -> dict:
    """Which learner wins at equal stored parameters (5.4.1, Fig. 5.9).

    For every budget ``P`` in the range all learners can meet, each learner uses its largest N
    with ``n_params <= P``.

    Parameters
    ----------
    rms : Tensor (S, F, Nb)
        RMS errors per shape, learner and N.
    n_params : Tensor (F, Nb)
        Stored parameters per learner and N, increasing along N.

    Returns
    -------
    dict
        ``"budgets"`` Tensor (n_budgets,) long, ``max_f n_params[f, 0]`` to
        ``min_f n_params[f, -1]``; ``"winner"`` Tensor (S, n_budgets), index into the learners;
        ``"wins_per_budget"`` Tensor (F,), counts over (shape, budget) pairs;
        ``"shape_majority"`` Tensor (F,), counts of shapes each learner wins at the most
        budgets; ``"rms_at_budget"`` Tensor (S, F, n_budgets), each learner's RMS at each budget.
    """
    lo = int(n_params[:, 0].max())
    hi = int(n_params[:, -1].min())
    budgets = torch.arange(lo, hi + 1)
    S, F_, _ = rms.shape
    picked = torch.empty(S, F_, len(budgets), dtype=rms.dtype)
    for f in range(F_):
        idx = torch.searchsorted(n_params[f].contiguous(), budgets, right=True) - 1  # largest N within budget
        picked[:, f] = rms[:, f, idx]
    winner = picked.argmin(1)  # (S, n_budgets)
    wins = torch.stack([(winner == f).sum() for f in range(F_)])
    per_shape = torch.stack([(winner == f).sum(-1) for f in range(F_)], -1)  # (S, F)
    majority = torch.stack([(per_shape.argmax(-1) == f).sum() for f in range(F_)])
    return {"budgets": budgets, "winner": winner, "wins_per_budget": wins, "shape_majority": majority,
            "rms_at_budget": picked}


def summarise(result: dict, small_n: int = 6) -> dict:
    """Counts for the closing note: over shapes, how often GMR2 < GMR1 < WLS for N <= small_n.

    Parameters
    ----------
    result : dict
        A result of :func:`lasa_experiment` or :func:`periodic_experiment`.
    small_n : int, default 6
        The largest N counted.

    Returns
    -------
    dict
        ``"n_shapes"``, ``"small_n"``; when the result has all three learners and some
        ``N <= small_n``, also ``"order_all_small_n"`` (shapes where the order holds for every such
        N), ``"order_mean_small_n"`` (shapes where it holds for the mean over them),
        ``"order_pairs"`` / ``"n_pairs"`` (over (shape, N) pairs), ``"gmr2_best_pairs"``,
        ``"gmr1_below_wls_pairs"``, and the equal-parameter counts of
        :func:`equal_parameter_comparison`: ``"equal_params_budgets"`` (first and last budget,
        one pair per parameter table), ``"equal_params_wins"`` and
        ``"equal_params_shape_majority"`` (learner name -> count).
    """
    rms, nb, fs = result["rms"], result["n_basis"], result["forcings"]
    i = {f: fs.index(f) for f in fs}
    sel = [k for k, N in enumerate(nb) if N <= small_n]
    out = {"n_shapes": rms.shape[0], "small_n": small_n}
    if all(f in i for f in FORCINGS) and sel:
        w, g1, g2 = (rms[:, i[f]][:, sel] for f in FORCINGS)
        order = (g2 < g1) & (g1 < w)  # (S, n_small)
        out["order_all_small_n"] = int(order.all(-1).sum())  # shapes where it holds for every N <= small_n
        mean = lambda r: r.mean(-1)  # noqa: E731
        out["order_mean_small_n"] = int(((mean(g2) < mean(g1)) & (mean(g1) < mean(w))).sum())
        out["order_pairs"] = int(order.sum())
        out["n_pairs"] = int(order.numel())
        out["gmr2_best_pairs"] = int(((g2 < g1) & (g2 < w)).sum())
        out["gmr1_below_wls_pairs"] = int((g1 < w).sum())
        n_params = result["n_parameters"]
        # one parameter table for all shapes, or one per shape (periodic sets differ in D)
        groups = [(rms, n_params)] if torch.is_tensor(n_params) else [(rms[k:k + 1], n) for k, n in enumerate(n_params)]
        wins = torch.zeros(len(fs), dtype=torch.long)
        majority = torch.zeros(len(fs), dtype=torch.long)
        budgets = []
        for r, n in groups:
            eq = equal_parameter_comparison(r, n)
            wins += eq["wins_per_budget"]
            majority += eq["shape_majority"]
            budgets.append([int(eq["budgets"][0]), int(eq["budgets"][-1])])
        out["equal_params_budgets"] = budgets[0] if len(budgets) == 1 else budgets
        out["equal_params_wins"] = {f: int(wins[k]) for k, f in enumerate(fs)}
        out["equal_params_shape_majority"] = {f: int(majority[k]) for k, f in enumerate(fs)}
    return out


def format_table(result: dict, digits: int = 3) -> str:
    """A compact text table: one row per shape and learner, RMS for each N, then the mean over shapes.

    Parameters
    ----------
    result : dict
        A result with ``"rms"`` (S, F, Nb), ``"n_basis"``, ``"forcings"`` and ``"shapes"``.
    digits : int, default 3
        Significant digits of each entry.

    Returns
    -------
    str
    """
    rms, nb, fs, names = result["rms"], result["n_basis"], result["forcings"], result["shapes"]
    head = f"{'shape':18s} {'':5s}" + "".join(f"{N:>8d}" for N in nb)
    lines = [head]
    for s, name in enumerate(names):
        for k, f in enumerate(fs):
            lines.append(f"{(name if k == 0 else ''):18s} {f:5s}" + "".join(f"{float(v):8.{digits}g}" for v in rms[s, k]))
    lines.append(f"{'mean':18s}")
    for k, f in enumerate(fs):
        lines.append(f"{'':18s} {f:5s}" + "".join(f"{float(v):8.{digits}g}" for v in rms[:, k].mean(0)))
    return "\n".join(lines)


def plot(result: dict, out_dir: str | Path, tag: str = "lasa") -> list[Path]:
    """Figs. 5.7 and 5.9 analogues (mean RMS over shapes vs N and vs stored parameters), as PNGs.

    Parameters
    ----------
    result : dict
        A result of :func:`lasa_experiment` or :func:`periodic_experiment` (for a list of
        parameter tables, the first one is the x axis of the second figure).
    out_dir : str or path-like
        Folder the figures are written to (created if missing).
    tag : str, default "lasa"
        File-name prefix: ``<tag>_rms_vs_basis.png``, ``<tag>_rms_vs_parameters.png``.

    Returns
    -------
    list of pathlib.Path
        The two files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rms, nb, fs = result["rms"], result["n_basis"], result["forcings"]
    n_params = result["n_parameters"]
    n_params = n_params[0] if isinstance(n_params, list) else n_params
    paths = []
    for kind in ("basis", "parameters"):
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for k, f in enumerate(fs):
            x = nb if kind == "basis" else n_params[k].tolist()
            ax.semilogy(x, rms[:, k].mean(0).tolist(), marker="o", ms=3, label=f.upper())
        ax.set_xlabel("number of basis functions N" if kind == "basis" else "number of stored parameters")
        ax.set_ylabel("RMS error (mean over shapes)")
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        p = out_dir / f"{tag}_rms_vs_{kind}.png"
        fig.savefig(p, dpi=120)
        plt.close(fig)
        paths.append(p)
    return paths


def _to_json(result: dict) -> dict:
    out = {}
    for k, v in result.items():
        if torch.is_tensor(v):
            out[k] = v.tolist()
        elif isinstance(v, list) and v and torch.is_tensor(v[0]):
            out[k] = [t.tolist() for t in v]
        else:
            out[k] = v
    return out


def main(argv: Sequence[str] | None = None) -> dict:
    """The command line: LASA, periodic and (with ``--data``) fixture tables, printed and saved.

    Parameters
    ----------
    argv : sequence of str, optional
        Command-line arguments (``sys.argv[1:]`` if None); ``--help`` lists them.

    Returns
    -------
    dict
        ``"lasa"``, ``"summary"`` (of the LASA table), ``"periodic"`` and ``"fixture"`` results
        (None when not run).
    """
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None, help="folder for table.txt, results.json and figures")
    p.add_argument("--shapes", nargs="*", default=None, help="LASA shapes (default: all 30)")
    p.add_argument("--demos", type=int, nargs="*", default=None, help="demo indices (default: all 7)")
    p.add_argument("--n-basis", type=int, nargs="*", default=list(range(2, 21)))
    p.add_argument("--step", type=int, default=2, help="keep every step-th of the 1000 samples (default 2)")
    p.add_argument("--max-iter", type=int, default=100, help="EM iterations at most")
    p.add_argument("--tol", type=float, default=1e-5, help="EM tolerance (mean log-likelihood, standardised data)")
    p.add_argument("--no-periodic", action="store_true", help="skip the periodic table")
    p.add_argument("--data", type=Path, default=None,
                   help="folder with dmp-gmr-v1.0/Data.mat (a clone's tests/data) for the fixture table")
    p.add_argument("--plot", action="store_true")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: unchanged)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    res = lasa_experiment(args.shapes, args.n_basis, args.demos, args.step, progress=True, max_iter=args.max_iter,
                          tol=args.tol)
    summ = summarise(res)
    text = [f"LASA: RMS error (mean over {len(args.demos) if args.demos else 7} demos) vs N", format_table(res),
            json.dumps(summ)]
    per = None
    if not args.no_periodic:
        per = periodic_experiment(n_basis=args.n_basis, progress=True, max_iter=args.max_iter, tol=args.tol)
        text += ["Periodic (project data): RMS error vs N", format_table(per, 3), json.dumps(summarise(per))]
    fix = None
    if args.data is not None:  # a folder that lacks the file is a ValueError naming it
        fix = fixture_experiment(args.data, args.n_basis, max_iter=args.max_iter, tol=args.tol)
        text += ["Fixture dmp-gmr-v1.0/Data.mat: RMS error vs N", format_table(fix, 3)]
    else:
        text += ["Fixture dmp-gmr-v1.0/Data.mat: not run (pass --data, a folder with dmp-gmr-v1.0/Data.mat)"]
    report = "\n".join(text)
    print(report)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "table.txt").write_text(report + "\n")
        (args.out / "results.json").write_text(json.dumps({"lasa": _to_json(res), "summary": summ,
                                                           "periodic": _to_json(per) if per else None,
                                                           "fixture": _to_json(fix) if fix else None}))
        if args.plot:
            plot(res, args.out, "lasa")
            if per is not None:
                plot(per, args.out, "periodic")
    return {"lasa": res, "summary": summ, "periodic": per, "fixture": fix}


if __name__ == "__main__":
    main()
