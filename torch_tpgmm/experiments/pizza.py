"""The pizza-dough experiment on the simulated WAM and the Fig. 3.6 comparison (thesis 3.2).

    python -m torch_tpgmm.experiments.pizza --out DIR [--quick] [--seed 0] [--workers N] [--backend process|ray]

1. Four kinesthetic demonstrations in four dough situations (:mod:`torch_tpgmm.tasks.pizza`),
   recorded at 100 Hz from the WAM's joint states through FK.
2. Every method of the registry (:data:`METHODS`) is fitted on the same data, ``K = 6``
   components (``P = 2`` frames (3.2), ``D = 3 + t``). The headline rows are the thesis's four
   methods of Fig. 3.6 (``REQUIRED``, ``metrics.json -> methods -> name -> thesis_method: true``):
   TP-GMM, multi-streams GMR built from one GMM per frame, standard PGMM, GPR with a
   trajectory-models database whose GP hyper-parameters are chosen for extrapolation by
   leave-one-situation-out over the demonstrations (``GPRTrajectoryDatabase(
   hyperparameters="leave_one_out")``, p. 33). Extra rows (``thesis_method: false``): the
   database with marginal-likelihood hyper-parameters, and the models of the thesis's Ch. 2
   review that apply (multi-streams HMM, parametric DMP, DMP-GPR, style HMM, parametric HMM).
3. Each method reproduces the 4 demonstrated situations and the new ones (10 interpolation,
   10 extrapolation; ``--quick``: 1 + 1): its regressed mean is the attractor and its
   precision the stiffness of the impedance controller, **executed in PyBullet at 1 kHz**.
4. The four measures of Fig. 3.6 per method (``metrics.json``, ``table.md``), the figures
   as Figs. 3.4-3.6, rendered snapshots, and ``reproductions.npz``.

Measures (``metrics.json -> methods -> name``):

- ``rms_same_m``: RMS distance between the *executed* pin path (sampled at 100 Hz) and the
  demonstration, mean over the 4 demonstrated situations (model fitted on all four;
  ``rms_same_std_m`` the standard deviation over them); ``rms_same_attractor_m`` the same for
  the regressed mean.
- ``loglik_same``: ``mean_t log N(x_t | mu_t, Sigma_t)`` of the demonstration under the
  retrieved distribution, mean over the demonstrated situations (``loglik_same_std`` the
  standard deviation over all their datapoints; null for methods that give no covariance: the
  DMP-based ones; see ``notes``).
- ``gpr_hyperparameters`` (GPR databases): how the GP's hyper-parameters were chosen and their
  values (leave-one-out: the grid, the criterion's range, the selected pair), and
  ``own_gmm_relative_residual``: how closely the GP returns each demonstration's own GMM at its
  own task parameters.
- ``ms_per_step``: time of one reproduction (regression over all T steps, batched, median of
  ``n_timing`` runs) divided by T, milliseconds. ``ms_per_step_online``: one single-step
  ``regress`` call (what a control loop calling the model at every step pays; null for the
  DMP-based methods, which roll out a whole trajectory).
- ``elongation_{interp,extrap}_{mean,std}``: the simulated surface elongation score (caption
  of Fig. 3.6; :func:`~torch_tpgmm.tasks.pizza.elongation_score`, m, higher is better) of the
  executed paths, mean and (population) standard deviation over the new situations of each
  region; ``elongation_same_mean`` in the demonstrated situations.
- ``tracking_rms_m`` (top level): executed tool position vs the attractor, RMS over every
  1 kHz step of every reproduction the robot followed; per method ``tracking_rms_m`` too.
- ``failed_reproductions``: per method, the reproductions the robot could not start (attractor
  out of reach) or follow (:func:`~torch_tpgmm.tasks.execute.reproduce`'s checks), with the
  reason (after trying up to ``START_BRANCHES`` start postures of the same pin pose: another wrist
  branch, the pin turned by pi, another IK solution; ``start_posture_retries`` lists the
  reproductions that needed another one) and a diagnosis (``cause``: the attractor outside the task's reachable workspace, jumping,
  or an execution failure on a smooth reachable attractor; ``attractor``: its radius / height range,
  largest 10 ms jump and the arm's wrist angle and joint-limit margin when it stopped, see
  :func:`_diagnose`); they score 0 elongation (the dough was not rolled) and are not in ``reproductions.npz``.

``metrics.json -> claims``: beside each of the four measures the thesis's claim (p. 35: the
lowest RMS and the best likelihood in the demonstrated situations, less computation per step
than multi-streams, the best and the most consistent extrapolation), whether it holds on the
thesis's four methods here, the numbers, and the measured reason where it does not. Figures:
``fig_3_6_rms_same.png`` and ``fig_3_6_loglik_same.png`` (the first two graphs of Fig. 3.6),
``fig_3_6_comparison.png`` (all four), Figs. 3.4-3.5 and rendered snapshots.

Timings were measured on a shared 2-core machine (noisy; medians, wall clock).
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Sequence

import numpy as np
import torch

from ..core.validation import int_seed
from ..mixtures.frames import Frames
from ..tasks import pizza as pz
from .. import baselines
from .comparison import default_methods
from ..core import gaussian as G
from ..mixtures.tpgmm import TPGMM
from . import _pizza_plots as pp
from .parallel import BACKENDS, check_backend, pool_map

__all__ = ["METHODS", "MethodSpec", "register_method", "default_method_names", "run", "main"]

from .comparison import THESIS_METHODS as REQUIRED  # noqa: E402  (the four methods of Fig. 3.6)
START_BRANCHES = 4   # start postures tried (PizzaScene.start_postures: the same pin pose) until one is followed


# ------------------------------------------------------------------------------ method registry
@dataclass
class MethodSpec:
    """A comparison method of the registry (:data:`METHODS`).

    Attributes
    ----------
    factory : callable
        ``factory(n_frames, n_features, dt) -> model`` with ``fit(X, frames, lengths=)`` and
        ``regress(x_in, frames, input_dims, output_dims) -> (mean, cov or None)``.
    whole_trajectory : bool, default False
        The method rolls out a whole trajectory (no per-step call).
    note : str, default ""
        A note stored with the method's results (``metrics.json -> methods -> name -> note``; none if empty).
    fit_options : dict, default {}
        Hyperparameters set on the model (``set_params``) before its ``fit`` (e.g. an EM budget).
    """
    factory: Callable
    whole_trajectory: bool = False
    note: str = ""
    fit_options: dict = field(default_factory=dict)


METHODS: Dict[str, MethodSpec] = {}


def register_method(name: str, factory: Callable, whole_trajectory: bool = False, note: str = "",
                    fit_options: dict | None = None) -> None:
    """Add (or replace) a method of the comparison in :data:`METHODS`.

    Parameters
    ----------
    name : str
        The method's name (its row in the results).
    factory : callable
        ``factory(n_frames, n_features, dt) -> model`` (:class:`MethodSpec`).
    whole_trajectory : bool, default False
        The method rolls out a whole trajectory (no per-step call).
    note : str, default ""
        A note stored with the method's results (``metrics.json -> methods -> name -> note``; none if empty).
    fit_options : dict, optional
        Hyperparameters set on the model (``set_params``) before its ``fit`` (copied).
    """
    METHODS[name] = MethodSpec(factory, whole_trajectory, note, dict(fit_options or {}))


#: the README table's EM budget for the GPR database's per-demonstration GMMs: the table was
#: measured when the library's default ``max_iter`` was 100, and on this task 2 of the 4 GMMs
#: reach it (the library default is now 500; with it the row would move). Every other
#: method's EM converges below 100 iterations here, so the library default leaves it as it was.
GPR_DATABASE_FIT = {"max_iter": 100}


def _register_defaults() -> None:

    K = pz.SETTINGS["n_components"]
    base = default_methods(K, include_dmp=True, dt=pz.SAMPLE_DT, include_hmm=True, include_gpr_marginal_likelihood=True)
    for name, f in base.items():
        dmp = name in ("parametric DMP", "DMP-GPR")
        register_method(name, (lambda f=f: lambda P, D, dt: f(P, D))(), whole_trajectory=dmp,
                        note="no covariance: log-likelihood n/a, constant stiffness" if dmp else "",
                        fit_options=GPR_DATABASE_FIT if name.startswith("GPR + GMM database") else None)
    # the HMM-based parametric models (branch hmm-models), same interface as PGMM
    for name, cls in (("style HMM", "StyleHMM"), ("parametric HMM", "ParametricHMM")):
        try:
            C = getattr(baselines, cls)
        except AttributeError:
            continue
        register_method(name, (lambda C=C: lambda P, D, dt: C(K, P, D))())


_register_defaults()


def default_method_names(quick: bool = False) -> List[str]:
    """The methods run by default: every registered one (``quick``: the four of Fig. 3.6).

    Parameters
    ----------
    quick : bool, default False
        Only the four methods of Fig. 3.6 (``REQUIRED``).

    Returns
    -------
    list of str
        Method names, in registration order (or Fig. 3.6's).
    """
    return list(REQUIRED) if quick else list(METHODS)


# ------------------------------------------------------------------------------ helpers
def _gauss_loglik(x: np.ndarray, mean: np.ndarray, cov: np.ndarray | None, per_point: bool = False):
    """mean_t log N(x_t | mean_t, cov_t): x, mean (T, 3), cov (T, 3, 3); None without cov
    (``per_point``: the (T,) values)."""
    if cov is None:
        return None

    L, info = torch.linalg.cholesky_ex(G.symmetrize(torch.as_tensor(cov)))
    if bool((info != 0).any()):
        return None
    lp = G.log_prob(torch.as_tensor(x), torch.as_tensor(mean), L)
    return lp.numpy() if per_point else float(lp.mean())


def _gpr_hyperparameters(model) -> dict:
    """How a GPR database's GP hyper-parameters were chosen, and the values."""
    gp = model.gp
    out = {"selection": model.hyperparameters, "lengthscale": gp.lengthscale.detach().tolist(),
           "signal_std": float(gp.signal_std.detach()), "noise_std": float(gp.noise_std.detach())}
    if model.loo_selected_ is not None:
        crit = torch.nan_to_num(model.loo_criterion_, nan=float("inf"))
        lss, rhos = model.loo_grid_
        a, c = divmod(int(crit.argmin()), len(rhos))
        out.update(loo_selected_lengthscale=model.loo_selected_[0], loo_selected_noise_ratio=model.loo_selected_[1],
                   loo_criterion_min_m=float(crit.min()), loo_criterion_max_m=float(crit[torch.isfinite(crit)].max()),
                   loo_lengthscale_grid=[float(v) for v in lss], loo_noise_ratio_grid=[float(v) for v in rhos],
                   loo_selected_at_grid_edge=bool(a in (0, len(lss) - 1)))
    # does the GP return each demonstration's own GMM at its own task parameters? (relative residual)
    with torch.no_grad():
        Q = model.queries
        F = model._gp_features(Q)
        pred = model._gp_predict(F, return_cov=False)
        db = model.database
        out["own_gmm_relative_residual"] = float(((pred - db).norm(dim=-1) / (db - db.mean(0)).norm(dim=-1)).mean())
    return out


def _median_time(fn, n: int) -> float:
    fn()
    ts = []
    for _ in range(max(1, n)):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _mean_std(v: Sequence[float]):
    v = [x for x in v if x is not None and math.isfinite(x)]
    if not v:
        return None, None
    return float(np.mean(v)), float(np.std(v))


def _tpgmm_of(model):
    """The TPGMM inside a comparison method (the harness wraps it), or None."""

    m = getattr(model, "model", model)
    return m if isinstance(m, TPGMM) else None


def _regress(model, t: torch.Tensor, A: torch.Tensor, b: torch.Tensor):
    """Reproduction in one situation: t (T, 1), frames A (2, 4, 4), b (2, 4) -> mean (T, 3), cov (T, 3, 3) | None."""
    if A.shape[-3] != pz.SETTINGS["n_frames"] or b.shape[-2] != pz.SETTINGS["n_frames"]:
        raise ValueError(f"frames: expected {pz.SETTINGS['n_frames']} frames (robot, dough), got A {tuple(A.shape)}")
    with torch.no_grad():
        mean, cov = model.regress(t, Frames(A, b), [0], [1, 2, 3])
    mean = np.asarray(torch.as_tensor(mean).detach(), dtype=np.float64)
    cov = None if cov is None else np.asarray(torch.as_tensor(cov).detach(), dtype=np.float64)
    return mean, cov


def _diagnose(mean: np.ndarray | None, rep, sim) -> dict:
    """Why a reproduction failed: the method's attractor (100 Hz mean (T, 3)) against the task's
    workspace and the arm's state when it stopped. Returns ``{"cause": str, "attractor": {...}}``:
    ``radius_m`` (min, max) horizontal distance from the robot's axis (the task's reachable band is
    ``REACH_RADIUS``), ``z_min_m`` (the worktop is at ``TABLE_Z``), ``max_step_m`` the largest jump
    between 100 Hz samples; ``wrist_q6_rad`` |q6| when the arm stopped (0: joints 5 and 7 aligned, the
    WAM's wrist singularity) and ``joint_limit_margin_rad`` its smallest distance to a joint limit.
    cause: "attractor outside the reachable workspace", "attractor jumps" (> 5 cm in 10 ms), else
    "execution" (a smooth, reachable attractor the controller could not follow: see the arm's state)."""
    if mean is None or not np.all(np.isfinite(mean)):
        return {"cause": "no attractor (the method's regression failed or is not finite)", "attractor": None}
    m = np.asarray(mean, dtype=np.float64)
    r = np.hypot(m[:, 0], m[:, 1])
    step = float(np.linalg.norm(np.diff(m, axis=0), axis=1).max()) if len(m) > 1 else 0.0
    att = {"radius_m": [float(r.min()), float(r.max())], "z_min_m": float(m[:, 2].min()), "max_step_m": step}
    if rep is not None and len(rep.q):
        q = rep.q[-1]
        att["wrist_q6_rad"] = float(abs(q[5])) if len(q) == 7 else None
        att["joint_limit_margin_rad"] = float(np.minimum(q - sim.lower, sim.upper - q).min())
    tol = 0.02
    if r.min() < pz.REACH_RADIUS[0] - tol or r.max() > pz.REACH_RADIUS[1] + tol or m[:, 2].min() < pz.TABLE_Z - 0.005:
        cause = "attractor outside the reachable workspace"
    elif step > 0.05:
        cause = "attractor jumps"
    else:
        cause = "execution"
    return {"cause": cause, "attractor": att}


# ------------------------------------------------------------------------------ experiment
def evaluate_method(job: dict) -> dict:
    """One method of the comparison (a :func:`~torch_tpgmm.experiments.parallel.pool_map` job): fit it on
    the demonstrations, time its regression, reproduce every situation in a scene of its own
    (``PizzaScene(random_state=job["seed"])``), so its numbers do not depend on where or after what it runs.

    Parameters
    ----------
    job : dict
        ``name`` (a registered method), ``seed``, ``duration``, the demonstrations' ``X``, ``frames``
        (A, b, mask) and ``lengths``, ``situations`` [(kind, dough)], ``sit_frames`` [(A, b)],
        ``t_grid`` (T, 1), ``n_timing``, ``demo_x`` (the demonstrated paths).

    Returns
    -------
    dict
        ``row`` (the method's measures), ``records`` (its reproductions), ``track_sq`` / ``track_n``
        (summed squared tracking errors and their count), ``exec_s`` (execution wall time).
    """
    torch.set_num_threads(1)
    name, duration, n_timing = job["name"], job["duration"], job["n_timing"]
    X, lengths, situations, sit_frames, t_grid = (job[k] for k in ("X", "lengths", "situations", "sit_frames",
                                                                  "t_grid"))
    frames = Frames(*job["frames"])
    T = t_grid.shape[0]
    scene = pz.PizzaScene(random_state=job["seed"])
    records, all_track_sq, all_track_n, t_exec_total = [], 0.0, 0, 0.0
    try:
        spec = METHODS[name]
        row = {"errors": []}
        t1 = time.perf_counter()
        try:
            model = spec.factory(pz.SETTINGS["n_frames"], pz.SETTINGS["n_features"], pz.SAMPLE_DT)
            model.set_params(**spec.fit_options).fit(X, frames, lengths=lengths)
        except Exception as exc:  # a method failing is a result, not a crash
            row["errors"].append(f"fit: {type(exc).__name__}: {exc}")
            model = None
        row["fit_s"] = time.perf_counter() - t1
        scores = {"same": [], "interp": [], "extrap": []}
        rms, rms_att, ll, track, ll_points = [], [], [], [], []
        failed, retried = [], []
        if model is not None:
            A0, b0 = sit_frames[0]
            try:
                row["ms_per_step"] = 1e3 * _median_time(lambda: _regress(model, t_grid, A0, b0), n_timing) / T
            except Exception as exc:
                row["errors"].append(f"timing: {type(exc).__name__}: {exc}")
            if not spec.whole_trajectory:
                t1s = t_grid[T // 2:T // 2 + 1].clone()
                try:
                    row["ms_per_step_online"] = 1e3 * _median_time(lambda: _regress(model, t1s, A0, b0), n_timing)
                except Exception as exc:
                    row["errors"].append(f"online timing: {type(exc).__name__}: {exc}")
            tp = _tpgmm_of(model)
            sub = int(round(pz.SAMPLE_DT / scene.sim.dt))
            for s, ((kind, d), (A, b)) in enumerate(zip(situations, sit_frames)):
                mean = None
                try:
                    mean, cov = _regress(model, t_grid, A, b)
                    scene.set_dough(d)
                    t2 = time.perf_counter()
                    # TP-GMM: TP-GMR at every 1 kHz control step; the others: their regressed
                    # trajectory (100 Hz) interpolated to the control rate
                    rep = (scene.execute(tp, Frames(A, b), duration=duration, branches=START_BRANCHES) if tp is not None
                           else scene.execute((mean, cov), branches=START_BRANCHES))
                    t_exec_total += time.perf_counter() - t2
                except ValueError as exc:  # e.g. the attractor's start is out of the robot's reach
                    rep, msg = None, f"{type(exc).__name__}: {exc}"
                if rep is not None and rep.timings.get("start_branch", 0):
                    retried.append({"situation": s, "kind": kind, "start_branch": rep.timings["start_branch"],
                                    "followed": rep.followed, "earlier": rep.timings["branch_messages"]})
                if rep is not None and not rep.followed:
                    msg = f"not followed: {rep.message}"
                    if rep.timings.get("branch_messages"):
                        msg += f" (and from {len(rep.timings['branch_messages'])} other start postures)"
                if rep is None or not rep.followed:
                    row["errors"].append(f"{kind} situation {s}: {msg}")
                    failed.append({"situation": s, "kind": kind, "reason": msg, **_diagnose(mean, rep, scene.sim)})
                    scores[kind].append(0.0)  # the dough was not rolled
                    continue
                path = rep.x[::sub, :3]
                err = rep.error
                all_track_sq += float((err ** 2).sum())
                all_track_n += err.size
                track.append(rep.tracking_rms)
                scores[kind].append(pz.elongation_score(path, d))
                if kind == "same":
                    demo_x = job["demo_x"][s]
                    rms.append(float(np.sqrt(((path - demo_x) ** 2).sum(-1).mean())))
                    rms_att.append(float(np.sqrt(((mean - demo_x) ** 2).sum(-1).mean())))
                    ll.append(_gauss_loglik(demo_x, mean, cov))
                    ll_points.append(_gauss_loglik(demo_x, mean, cov, per_point=True))
                records.append({"exec": path, "q": rep.q[::sub], "attractor": rep.attractor[::sub, :3], "kind": kind,
                                "method": name, "dough": d, "situation": s})
        row["thesis_method"] = name in REQUIRED
        row["rms_same_m"], row["rms_same_std_m"] = _mean_std(rms)     # std over the demonstrated situations
        row["rms_same_attractor_m"] = _mean_std(rms_att)[0]
        row["loglik_same"] = _mean_std(ll)[0] if ll and all(v is not None for v in ll) else None
        pts = [v for v in ll_points if v is not None]
        row["loglik_same_std"] = (float(np.std(np.concatenate(pts))) if pts and len(pts) == len(ll_points)
                                  and row["loglik_same"] is not None else None)   # over the datapoints
        if model is not None and hasattr(model, "loo_selected_"):
            row["gpr_hyperparameters"] = _gpr_hyperparameters(model)
        for kind in ("interp", "extrap"):
            row[f"elongation_{kind}_mean"], row[f"elongation_{kind}_std"] = _mean_std(scores[kind])
            row[f"elongation_{kind}_scores"] = [float(v) for v in scores[kind]]
            row[f"n_{kind}"] = len(scores[kind])
        row["elongation_same_mean"] = _mean_std(scores["same"])[0]
        row["tracking_rms_m"] = float(np.sqrt(np.mean(np.square(track)))) if track else None
        row["failed_reproductions"] = failed
        row["start_posture_retries"] = retried
        row.setdefault("ms_per_step", None)
        row.setdefault("ms_per_step_online", None)
        if spec.note:
            row["note"] = spec.note
    finally:
        scene.close()
    return dict(row=row, records=records, track_sq=all_track_sq, track_n=all_track_n, exec_s=t_exec_total)


def run(out, quick: bool = False, random_state=0, methods: Sequence[str] | None = None,
        n_new: int | None = None, n_timing: int = 5, snapshots: bool = True, verbose: bool = True,
        workers: int = 1, backend: str = "process") -> dict:
    """Run the experiment, write every output into ``out``; return the metrics dict.

    Writes ``metrics.json``, ``table.md``, ``reproductions.npz``, the figures
    ``fig_3_4_same_situations.png``, ``fig_3_5_new_situations.png``, ``fig_3_6_comparison.png``,
    ``fig_3_6_rms_same.png``, ``fig_3_6_loglik_same.png`` and, with ``snapshots``,
    ``snapshots_tpgmm.png`` (the first method's reproduction of the first extrapolation
    situation). Sets torch to one thread (``torch.set_num_threads(1)``).

    Parameters
    ----------
    out : str or path-like
        Output folder (created if missing).
    quick : bool, default False
        Short movements (3 s), one new situation per region, the four Fig. 3.6 methods.
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The run's randomness, one integer seed (:func:`~torch_tpgmm.core.validation.int_seed`: an int
        is used as it is, a generator gives one draw) of the situations (``seed``, ``seed + 1``,
        ``seed + 2``), the scenes and the teacher's variations (``seed + 100``); the metrics'
        ``settings.seed`` and the CLI's ``--seed``.
    methods : sequence of str, optional
        Names of registered methods (:data:`METHODS`); :func:`default_method_names` if None.
    n_new : int, optional
        New situations per region (interpolation, extrapolation); 1 (``quick``) or 10 if None.
    n_timing : int, default 5
        Timed runs (after one warm-up) whose median gives ``ms_per_step`` and ``ms_per_step_online``.
    snapshots : bool, default True
        Render the snapshot strip.
    verbose : bool, default True
        Print progress.
    workers : int, default 1
        Parallel workers for the methods (:func:`evaluate_method`, one job per method: its fit and
        its reproductions, each in a scene of its own); the metrics do not depend on it (apart from
        the timings). Methods registered at run time (:func:`register_method`) need ``workers=1``:
        spawned workers know the default registry only.
    backend : {"process", "ray"}, default "process"
        Where the workers run (:func:`~torch_tpgmm.experiments.parallel.pool_map`).

    Returns
    -------
    dict
        The metrics written to ``metrics.json`` (the measures of the module docstring under
        ``"methods"``, the ``"claims"``, ``"settings"``, ``"situations"``, ``"timings_s"``, ...).

    Raises
    ------
    ValueError
        If ``methods`` is empty or names a method that is not registered; naming ``random_state``
        when not one of the above.
    """
    seed = int_seed(random_state)
    names = default_method_names(quick) if methods is None else list(methods)
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise ValueError(f"methods: unknown {unknown or names}; registered: {list(METHODS)}")
    check_backend(backend)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    n_new = (1 if quick else 10) if n_new is None else int(n_new)
    duration = 3.0 if quick else pz.DURATION
    timings = {}
    log = print if verbose else (lambda *a, **k: None)

    # ---- situations and demonstrations
    t0 = time.perf_counter()
    scene = pz.PizzaScene(random_state=seed)
    demo_doughs = pz.sample_situations("demo", pz.SETTINGS["n_demos"], random_state=seed)
    situations = [("same", d) for d in demo_doughs]
    situations += [("interp", d) for d in pz.sample_situations("interp", n_new, seed + 1, demo_doughs)]
    situations += [("extrap", d) for d in pz.sample_situations("extrap", n_new, seed + 2, demo_doughs)]
    rng = np.random.default_rng(seed + 100)
    demos = [scene.record_demonstration(d, rng, duration=duration) for d in demo_doughs]
    X, frames, lengths = pz.task_data(demos)
    fk = scene.sim.robot.forward_kinematics(torch.as_tensor(np.concatenate([d.q for d in demos])), limits="clamp")
    fk_err = float(np.abs(scene.scene.tool_point(fk.numpy().reshape(-1, 4, 4))[0] - X[:, 1:].numpy()).max())
    timings["recording_s"] = time.perf_counter() - t0
    log(f"recorded {len(demos)} demonstrations in {timings['recording_s']:.1f} s (FK check {fk_err:.1e} m)")
    sit_frames = []
    for kind, d in situations:
        scene.set_dough(d)
        sit_frames.append(scene.dough_frames())
    t_grid = demos[0].data[:, :1].clone()
    T = t_grid.shape[0]

    # ---- methods: one job each (its fit and every situation, in its own scene), serially or in workers
    jobs = [dict(name=name, seed=seed, duration=duration, X=X, frames=(frames.A, frames.b, frames.mask),
                 lengths=lengths, situations=situations, sit_frames=sit_frames, t_grid=t_grid, n_timing=n_timing,
                 demo_x=[d.x for d in demos]) for name in names]
    outs = pool_map(evaluate_method, jobs, workers, backend)
    results, records = {}, []
    all_track_sq, all_track_n = 0.0, 0
    t_fit_total, t_exec_total = 0.0, 0.0
    for name, o in zip(names, outs):
        row = o["row"]
        results[name] = row
        records += o["records"]
        all_track_sq += o["track_sq"]
        all_track_n += o["track_n"]
        t_fit_total += row["fit_s"]
        t_exec_total += o["exec_s"]
        log(f"{name}: fit {row['fit_s']:.2f} s, rms {row['rms_same_m']}, loglik {row['loglik_same']}, "
            f"elong interp {row['elongation_interp_mean']}, extrap {row['elongation_extrap_mean']}, "
            f"errors {row['errors'][:2]}")
    timings["fitting_s"] = t_fit_total
    timings["execution_s"] = t_exec_total
    demo_scores = [pz.elongation_score(d.x, d.dough) for d in demos]
    claims = thesis_claims(results)

    metrics = {
        "methods": results,
        "tracking_rms_m": float(math.sqrt(all_track_sq / all_track_n)) if all_track_n else None,
        "n_reproductions": {k: sum(r["kind"] == k for r in records) for k in ("same", "interp", "extrap")},
        "n_failed_reproductions": sum(len(r["failed_reproductions"]) for r in results.values()),
        "failed_by_cause": {c: sum(f["cause"] == c for r in results.values() for f in r["failed_reproductions"])
                            for c in sorted({f["cause"] for r in results.values() for f in r["failed_reproductions"]})},
        "claims": claims,
        "thesis_methods": [n for n in REQUIRED if n in results],
        "fk_check_max_abs_m": fk_err,
        "demo_elongation_mean": float(np.mean(demo_scores)),
        "settings": {**pz.SETTINGS, "duration_s": duration, "sample_dt_s": pz.SAMPLE_DT, "control_dt_s": scene.sim.dt,
                     "n_interp": n_new, "n_extrap": n_new, "quick": quick, "seed": seed},
        "situations": {"demo": demo_doughs.tolist(), **{k: [d.tolist() for kk, d in situations if kk == k]
                                                          for k in ("interp", "extrap")}},
        "notes": {"loglik_same": "null for methods without an output covariance (DMP-based)",
                  "ms_per_step": "batched regression over the whole movement / T (ms), wall clock, shared machine",
                  "ms_per_step_online": "one single-step regress call (ms); null for whole-trajectory methods",
                  "elongation": "Fig. 3.6 caption: over datapoints on the dough surface, cumulated distance along "
                                "the minor axis minus along the major axis (m), executed paths at 100 Hz"},
    }

    # ---- outputs
    t3 = time.perf_counter()
    npz = {}
    for r, rec in enumerate(records):
        npz[f"exec_{r}"] = rec["exec"]
        npz[f"attractor_{r}"] = rec["attractor"]
        npz[f"kind_{r}"] = np.array(rec["kind"])
        npz[f"method_{r}"] = np.array(rec["method"])
        npz[f"dough_{r}"] = np.asarray(rec["dough"])
    for m, d in enumerate(demos):
        npz[f"demo_{m}"] = d.x
    np.savez_compressed(out / "reproductions.npz", **npz)
    (out / "table.md").write_text(table(metrics) + "\n")

    pp.fig_same(out / "fig_3_4_same_situations.png", demos, records, names)
    pp.fig_new(out / "fig_3_5_new_situations.png", demos, records, names)
    pp.fig_comparison(out / "fig_3_6_comparison.png", metrics, names)
    pp.fig_rms_same(out / "fig_3_6_rms_same.png", metrics, names)
    pp.fig_loglik_same(out / "fig_3_6_loglik_same.png", metrics, names)
    if snapshots:
        rec = next((r for r in records if r["method"] == names[0] and r["kind"] == "extrap"), None)
        if rec is not None:
            pp.snapshots(out / "snapshots_tpgmm.png", scene, rec)
    timings["outputs_s"] = time.perf_counter() - t3
    metrics["timings_s"] = timings
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    scene.close()
    return metrics


def thesis_claims(results: dict) -> list:
    """Fig. 3.6's claims (thesis 3.2.2, p. 35) on the four thesis methods' rows of ``results``.

    Parameters
    ----------
    results : dict
        Method name -> row of measures (``metrics.json -> methods``).

    Returns
    -------
    list of dict
        One ``{measure, claim, held, numbers, reason}`` per claim (``numbers``: the four methods'
        values; ``reason``: what was measured where the claim does not hold, None where it
        holds). Empty when a thesis method is missing.
    """
    if not all(n in results for n in REQUIRED):
        return []
    R = {n: results[n] for n in REQUIRED}
    tp = R["TP-GMM"]

    def val(n, k):
        v = R[n].get(k)
        return None if v is None else float(v)

    def numbers(k):
        return {n: val(n, k) for n in REQUIRED}

    def best(k, sign):
        """The method with the strictly best value (None on a tie for the best)."""
        vals = {n: v for n, v in numbers(k).items() if v is not None}
        if not vals:
            return None
        w = min(vals, key=lambda n: sign * vals[n])
        return None if sum(vals[n] == vals[w] for n in vals) > 1 else w

    def gpr_reason(n):
        g = R[n].get("gpr_hyperparameters") or {}
        r = g.get("own_gmm_relative_residual")
        if r is None:
            return ""
        return (f"; at a demonstrated situation the {n}'s GP returns that demonstration's own GMM up to a relative "
                f"residual of {r:.3f} (it is fitted to it), while TP-GMM's single model of the four demonstrations "
                f"reproduces each one from the shared local structure")

    claims = []
    for measure, key, sign, text in (
            ("rms_same_m", "rms_same_m", 1.0, "In the demonstrated situations TP-GMM regenerates movements closely matching "
                                             "the demonstrations: the lowest RMS error of the four methods"),
            ("loglik_same", "loglik_same", -1.0, "TP-GMM gives the best likelihood fit of the four methods in the "
                                                 "demonstrated situations")):
        w = best(key, sign)
        held = w == "TP-GMM"
        reason = None if held else ("a tie for the best value" if w is None else
                                    f"{w} scores {val(w, key):.4g} against TP-GMM's {val('TP-GMM', key):.4g}"
                                    + (gpr_reason(w) if w.startswith("GPR") else ""))
        claims.append(dict(measure=measure, claim=text, held=held, numbers=numbers(key), reason=reason))
    ms, tpms = R["multi-streams GMR"], tp
    held = all(tpms.get(k) is not None and ms.get(k) is not None and tpms[k] < ms[k]
               for k in ("ms_per_step", "ms_per_step_online"))
    claims.append(dict(measure="ms_per_step", claim="TP-GMM needs less computation per reproduction step than the "
                                                     "multi-streams approach (fewer Gaussian products)", held=held,
                       numbers={k: {"TP-GMM": tpms.get(k), "multi-streams GMR": ms.get(k)}
                                for k in ("ms_per_step", "ms_per_step_online")},
                       reason=None if held else "multi-streams GMR is not slower per step here (numbers)"))
    w = best("elongation_extrap_mean", -1.0)
    held = w == "TP-GMM"
    claims.append(dict(measure="elongation_extrap_mean", claim="TP-GMM has on average the best extrapolation "
                                                               "capability (elongation score in new situations outside "
                                                               "the demonstrated ones)", held=held,
                       numbers=numbers("elongation_extrap_mean"),
                       reason=None if held else "a tie for the best value" if w is None else
                       f"{w} scores {val(w, 'elongation_extrap_mean'):.3f} against TP-GMM's "
                       f"{val('TP-GMM', 'elongation_extrap_mean'):.3f}"))
    w = best("elongation_extrap_std", 1.0)
    held = w == "TP-GMM"
    reason = None
    if w is None:
        reason = ("a tie for the smallest standard deviation" + (" (one extrapolation per method: no spread)"
                                                                  if tp.get("n_extrap") == 1 else ""))
    elif not held:
        n_fail = len([f for f in R[w]["failed_reproductions"] if f["kind"] == "extrap"])
        n_zero = sum(v < 0.01 for v in R[w].get("elongation_extrap_scores", []))
        reason = (f"{w} has the smaller standard deviation ({val(w, 'elongation_extrap_std'):.3f} against TP-GMM's "
                  f"{val('TP-GMM', 'elongation_extrap_std'):.3f}) around a mean of {val(w, 'elongation_extrap_mean'):.3f} "
                  f"(TP-GMM {val('TP-GMM', 'elongation_extrap_mean'):.3f}): {n_zero} of its {R[w]['n_extrap']} "
                  f"extrapolations score below 0.01 m (the pin does not roll the dough; {n_fail} not followed), a "
                  f"consistency of failures")
    claims.append(dict(measure="elongation_extrap_std", claim="TP-GMM's extrapolation results are more consistent than "
                                                              "the other approaches' (the smallest standard deviation)",
                       held=held, numbers=numbers("elongation_extrap_std"), reason=reason))
    return claims


def table(metrics: dict) -> str:
    """The Fig. 3.6 table in markdown (mean ± std over the new situations for the elongation).

    Thesis methods first; then the demonstrations' own elongation score and the tracking RMS,
    and the table of the claims when there are any.

    Parameters
    ----------
    metrics : dict
        The metrics of :func:`run`.

    Returns
    -------
    str
    """
    def f(v, fmt):
        return "n/a" if v is None else fmt.format(v)

    rows = ["| method | thesis method | RMS same (m) | log-lik same | ms/step (batched) | ms/step (1-step call) | "
            "elongation interp (m) | elongation extrap (m) |", "|---|---|---|---|---|---|---|---|"]
    order = sorted(metrics["methods"], key=lambda n: not metrics["methods"][n].get("thesis_method", False))
    for name in order:
        r = metrics["methods"][name]
        rows.append(f"| {name} | {'yes' if r.get('thesis_method') else 'no'} | {f(r['rms_same_m'], '{:.4f}')} | "
                    f"{f(r['loglik_same'], '{:.2f}')} | "
                    f"{f(r['ms_per_step'], '{:.4f}')} | {f(r['ms_per_step_online'], '{:.3f}')} | "
                    f"{f(r['elongation_interp_mean'], '{:.3f}')} ± {f(r['elongation_interp_std'], '{:.3f}')} | "
                    f"{f(r['elongation_extrap_mean'], '{:.3f}')} ± {f(r['elongation_extrap_std'], '{:.3f}')} |")
    rows.append(f"\nDemonstrations' own elongation score: {metrics['demo_elongation_mean']:.3f} m; "
                "tracking RMS over all reproductions: " + ("none followed" if metrics["tracking_rms_m"] is None
                                                           else f"{metrics['tracking_rms_m']:.2e} m") + ".")
    if metrics.get("claims"):
        rows.append("\n| measure | the thesis's claim (Fig. 3.6, p. 35) | holds here | measured reason where it does not |")
        rows.append("|---|---|---|---|")
        for c in metrics["claims"]:
            rows.append(f"| {c['measure']} | {c['claim']} | {'yes' if c['held'] else 'no'} | {c['reason'] or ''} |")
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    """The command line: :func:`run` with ``--out``, ``--quick``, ``--seed``, ``--methods``, ``--workers``,
    ``--backend``; prints the table.

    Parameters
    ----------
    argv : sequence of str, optional
        Command-line arguments (``sys.argv[1:]`` if None); ``--help`` lists them.

    Returns
    -------
    int
        The exit status, 0.
    """
    ap = argparse.ArgumentParser(prog="python -m torch_tpgmm.experiments.pizza", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--quick", action="store_true", help="short movements, 1 + 1 new situations, the four Fig. 3.6 methods")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", nargs="*", default=None, help=f"subset of {list(METHODS)}")
    ap.add_argument("--workers", type=int, default=1,
                    help="parallel workers, one method each (results do not depend on it, timings do)")
    ap.add_argument("--backend", choices=BACKENDS, default="process",
                    help="where the workers run: local processes, or Ray tasks (pip install 'torch_tpgmm[ray]')")
    args = ap.parse_args(argv)
    metrics = run(args.out, quick=args.quick, random_state=args.seed, methods=args.methods, workers=max(1, args.workers),
                  backend=args.backend)
    print(table(metrics))
    print(f"timings (s): {json.dumps({k: round(v, 1) for k, v in metrics['timings_s'].items()})}")
    print(f"outputs written to {args.out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
