"""Beyond the thesis on the physical dust-sweeping task (issue 23, thesis Ch. 6's open questions).

``python -m torch_tpgmm.experiments.sweeping_beyond --out DIR [--seed S] [--quick] [--workers N] [--no-render]``

The scene, the teacher, the reproduction and the dust-in-pan test are the main job's
(:mod:`torch_tpgmm.experiments.sweeping`: :func:`record_demonstrations`, :func:`reproduction_cases`,
:func:`run_case`, :func:`_pool_map`); the same seed gives the same demonstrations and the same new
situations. On top of them:

1. **Stay put when there is nothing to sweep** (:class:`~torch_tpgmm.PatternTPGMM`). Beside the thesis's 6
   demonstrations (2 with one dust area absent), ``N_STAY_DEMOS`` kinesthetic demonstrations with both dust
   areas absent, in which the teacher holds the broom at its start pose for the whole 5.3 s (the pan is in
   the scene; :func:`~torch_tpgmm.tasks.sweeping.teacher_waypoints` with no area), recorded the same way.
   The two one-missing demonstrations' absent dust frames are first imputed from their movements
   (:func:`~torch_tpgmm.mixtures.frame_inference.impute_missing_demonstration_frames` under the thesis's
   model: where the teacher swept the absent area's line), so that the sweeping behaviour has one
   observation pattern (all four frames) and the stay-put one another (robot and pan). One
   ``PatternTPGMM(K = 6 + 1, P = 4, D = 5, components_per_pattern={(0, 1, 2, 3): 6, (0, 1): 1},
   pattern_prior=0)`` (the maximum-likelihood gate, see ``PATTERN_PRIOR``), the thesis's E-step, k-bins within each pattern, gates the priors by the observed
   pattern (P1)-(P3). At reproduction: both areas -> the sweeping gate; one area (a pattern never
   demonstrated) -> the ``"superset"`` rule, the sweeping gate with the thesis's product over the observed
   frames; no area -> the stay-put gate. Kinds: ``new_all_frames`` and ``new_one_missing`` on the main
   job's 20 new situations (dust-in-pan test), ``new_both_missing`` on its 10 situations without dust
   (stay-put test: the executed tool point, every 1 kHz sample, within ``STAY_PUT_RADIUS`` of its start,
   and the reproduction executed to its end); the thesis's TP-GMM (the main job's model) on the same
   both-missing situations, same test, for contrast.
2. **Missing-frame strategies** (``TPGMM.regress(..., missing=...)`` through
   :func:`~torch_tpgmm.tasks.execute.reproduce`): ``"observed"`` (the thesis's rule), ``"mean"``,
   ``"broad"``, ``"infer"`` with the thesis's TP-GMM on ``N_STRATEGY`` of the new one-missing situations
   (half interpolation, half extrapolation), dust-in-pan test; the time of each strategy's regress call on
   the 1 kHz grid.
3. **Where the dust was** (``TPGMM.infer_frames``): from each executed new all-frames reproduction of item
   1 (the tool point and yaw at 100 Hz), the robot and pan frames given, both dust frames hidden, their
   planar poses (origin in the table plane in closed form, yaw by Newton steps) estimated under the
   pattern model; errors against the poses PyBullet holds.
4. **A third dust area** (:func:`~torch_tpgmm.mixtures.frame_roles.repeat_role`): the thesis's model,
   learned with two areas, with dust 2's role run twice (dust 2, then dust 3), on ``N_THIRD`` layouts
   with three areas of grains on the line (``third_area_situations``), dust-in-pan test per area.
5. **Frame selection** (:func:`~torch_tpgmm.mixtures.frame_selection.select_frames`, K = 6): the
   thesis's 6 recorded demonstrations with a distractor frame (a random fixed planar pose per
   demonstration) added to the four task frames; the relevance rule (``criterion="relevance"``: a frame
   is removed only if irrelevant by (4.7)-(4.9) and BIC does not get worse) and, beside it, BIC alone.

Writes ``metrics.json``, ``reproductions.npz`` (per reproduction ``i``: ``exec_i`` (T, 4) 100 Hz,
``exec_1khz_i`` for the stay-put cases, ``label_i``, ``kind_i``, ``model_i``, ``strategy_i``, ``pan_i``,
``dust_i`` (2 or 3, 5), ``observed_i``, ``grains_start_i``, ``grains_end_i``, ``grain_area_i``) and the
figures ``stay_put_vs_thesis.png``, ``third_area.png``.
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ..core.validation import int_seed, numpy_rng
from ..mixtures.frame_inference import impute_missing_demonstration_frames
from ..mixtures.frame_roles import repeat_role, role_instance_frames
from ..mixtures.frame_selection import select_frames
from ..mixtures.frames import Frames
from ..mixtures.observation_patterns import PatternTPGMM
from ..tasks.scene import yaw_of
from ..tasks.sweeping import (DEMO_RANGE, FRAME_NAMES, GRAIN_FILL, GRAIN_FRICTION, GRAIN_MASS, GRAIN_SIZE,
                              GRAIN_THICKNESS, MAJOR_RANGE, MINOR_RANGE, N_GRAINS, PATH_REACH, SUCCESS_FRACTION, TABLE_Z,
                              Situation, SweepingTask, _ellipse_polygon, _polygon_gap, _wrap_pi, dust_in_pan,
                              physical_success, situation_error)
from . import sweeping as main_job
from .sweeping import (REC_EVERY, _frames_of, _pool_map, _stack_frames, case_frames, default_workers, fit_model,
                       record_demo, record_demonstrations, reproduction_cases, run_case)

__all__ = ["run", "main", "STRATEGIES", "record_stay_put", "fit_pattern_model", "stay_put_displacement",
           "third_area_situations", "third_area_frames", "situation_frames", "distractor_frames", "infer_dust_frames"]

N_STAY_DEMOS, N_STAY_DEMOS_QUICK = 3, 1      # stay-put demonstrations (both dust areas absent)
N_STRATEGY, N_STRATEGY_QUICK = 10, 1         # new one-missing situations per missing-frame strategy
N_THIRD, N_THIRD_QUICK = 5, 1                # layouts with three dust areas
N_DEMOS_QUICK, N_GRAINS_QUICK = 4, 6         # --quick: 4 demonstrations (2 one-missing) without grains; 6 grains per area
STRATEGIES = ("observed", "mean", "broad", "infer")
STAY_PUT_RADIUS = 0.03                       # m: the broom stays within this of its start
STAY_PATTERN, SWEEP_PATTERN = (0, 1), (0, 1, 2, 3)
N_STAY_COMPONENTS = 1
# the maximum-likelihood gate (alpha = 0 in (P3)): with alpha = 1 the stay-put component keeps a weight ~1e-4
# under the sweeping pattern, and its dust-frame local Gaussians, learned from (almost) no data (the dust frames
# are never observed in its pattern: reg_covar-sized covariances), made that component's product spike in time:
# the sweeping attractor jumped by 2.4 cm in one 1 ms step (24 m/s) and every reproduction stopped on the joint-speed
# limit (seed 0, measured); with alpha = 0 its weight there is 1e-304 and the sweeping attractor's peak speeds are
# the thesis's model's (0.6-3.3 m/s over the 40 new situations, for both)
PATTERN_PRIOR = 0.0
INFER_OPTIONS = dict(b_dims=[1, 2], rotation="planar", rotation_dims=[1, 2], b_angle_dim=4)
# three areas on one line (positions along it, m; the main job's dust 1 -> dust 2 spacing 0.25 m and dust 2 ->
# pan 0.27 m, with dust 3 at 0.20 m after dust 2: the role's segment of the thesis's model, 1.24 s, covers
# about that at the demonstrated speed), x = THIRD_LINE_X + rho, the whole turned by phi about the base axis
THIRD_ALONG = (-0.42, -0.17, 0.03, 0.30)
THIRD_LINE_X = 0.50
THIRD_RANGE = dict(phi=0.2, psi=0.2, rho=0.03, along=0.015, across=0.015, yaw=0.1)


# ---------------------------------------------------------------------------------------- pieces
def stay_put_displacement(x) -> float:
    """Largest distance (m) of the executed tool point ``x (T, >= 3)`` (every control sample) from its
    first sample: the stay-put test is ``stay_put_displacement(x) <= STAY_PUT_RADIUS``.

    Parameters
    ----------
    x : array (T, >= 3)
        Executed tool point (the first three columns are used), m.

    Returns
    -------
    float
        m.
    """
    x = np.asarray(x, dtype=np.float64)
    return float(np.linalg.norm(x[:, :3] - x[0, :3], axis=1).max())


def situation_frames(sit: Situation, dtype=torch.float64) -> Frames:
    """The frames (4.2.1) of ``sit`` from its nominal poses, without a simulator (the objects lie on the
    table, ``z = TABLE_Z``): A (4, 5, 5), b (4, 5), mask (4,); unobserved entries NaN.

    Parameters
    ----------
    sit : Situation
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    Frames
    """
    A, b = np.full((4, 5, 5), np.nan), np.full((4, 5), np.nan)
    A[0], b[0] = np.eye(5), 0.0
    poses = [sit.pan] + [sit.dust[j, :3] for j in range(2)]
    for j, (x, y, yaw) in enumerate(poses, start=1):
        if not sit.observed[j]:
            continue
        A[j] = np.eye(5)
        A[j, 1:3, 1:3] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        b[j] = [0.0, x, y, TABLE_Z, yaw]
    return Frames(torch.as_tensor(A, dtype=dtype), torch.as_tensor(b, dtype=dtype), torch.as_tensor(sit.observed))


def distractor_frames(frames: Frames, random_state=0) -> Frames:
    """``frames`` (M demonstrations, P frames) with one more frame: a random fixed planar pose per
    demonstration (origin uniform over x in [0.4, 0.7] m, y in [-0.35, 0.35] m on the table, yaw uniform
    over the circle), observed everywhere; (M, P + 1, 5, 5).

    Parameters
    ----------
    frames : Frames
        Leading dim (M,), P frames of dimension 5.
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        Draws the distractor poses (:func:`~torch_tpgmm.core.validation.numpy_rng`).

    Returns
    -------
    Frames
        Leading dim (M,), P + 1 frames (the distractor last).

    Raises
    ------
    ValueError
        Naming ``random_state`` when not one of the above.
    """
    rng = numpy_rng(random_state)
    M = frames.batch_shape[0]
    A, b = torch.zeros(M, 1, 5, 5, dtype=frames.dtype), torch.zeros(M, 1, 5, dtype=frames.dtype)
    for m in range(M):
        yaw = rng.uniform(-np.pi, np.pi)
        A[m, 0] = torch.eye(5, dtype=frames.dtype)
        A[m, 0, 1:3, 1:3] = torch.tensor([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        b[m, 0] = torch.tensor([0.0, rng.uniform(0.4, 0.7), rng.uniform(-0.35, 0.35), TABLE_Z, yaw])
    extra = Frames(A, b, torch.ones(M, 1, dtype=torch.bool))
    return Frames.cat([frames, extra], dim="frames")


def stay_put_situations(task: SweepingTask, n: int):
    """``n`` layouts of the demonstration region (``DEMO_RANGE``) with both dust areas absent, drawn from
    ``task.rng`` (after the main job's draws, so those stay the same)."""
    out = []
    while len(out) < n:
        sit = task._draw(task.rng, DEMO_RANGE).without(0).without(1)
        if situation_error(sit, task.scene.reach, path_reach=PATH_REACH) is None:
            out.append(sit)
    return out


def record_stay_put(task: SweepingTask, n: int, workers: int = 1):
    """``n`` stay-put demonstrations (:func:`record_demo` with both areas absent: the teacher holds the broom
    at its start, :func:`~torch_tpgmm.tasks.sweeping.teacher_waypoints`), teacher generators
    ``[seed, 600 + k, attempt]``.

    Parameters
    ----------
    task : SweepingTask
    n : int
        Number of stay-put demonstrations.
    workers : int, default 1
        Worker processes.

    Returns
    -------
    situations : list of Situation
    recordings : list of dict
        As :func:`record_demo`.
    """
    sits = stay_put_situations(task, n)
    jobs = [dict(seed=task.seed, index=500 + k, pan=s.pan, dust=s.dust, n_grains=task.n_grains) for k, s in enumerate(sits)]
    recs = _pool_map(record_demo, jobs, workers)
    if any(r["x"] is None for r in recs):  # pragma: no cover - nothing to collect: the test cannot fail
        raise RuntimeError("stay-put demonstrations: a recording failed")
    return sits, recs


def fit_pattern_model(task: SweepingTask, thesis, recs, frames_demo, stay_recs, *, lengths):
    """Item 1's model (module docstring): the one-missing demonstrations' absent dust frames imputed by
    inference under ``thesis`` (the main job's TP-GMM), then ``PatternTPGMM`` on the sweeping and the
    stay-put demonstrations.

    Parameters
    ----------
    task : SweepingTask
    thesis : TPGMM
        The main job's model (used to impute the absent dust frames, :func:`infer_frames`).
    recs : list of dict
        The sweeping demonstrations' recordings (``t`` (T_m,), ``x`` (T_m, 4), ``frames``).
    frames_demo : Frames
        Their frames, leading dim (M,).
    stay_recs : list of dict
        The stay-put recordings (same keys).
    lengths : list of int
        T_m (keyword-only).

    Returns
    -------
    model : PatternTPGMM
    imputed : Frames
        The sweeping demonstrations' frames with the absent dust frames imputed, leading dim (M,).
    """
    X6 = torch.as_tensor(np.concatenate([np.c_[r["t"], r["x"]] for r in recs]))
    imputed = impute_missing_demonstration_frames(thesis, X6, frames_demo, lengths=lengths, **INFER_OPTIONS)
    allr = list(recs) + list(stay_recs)
    X = torch.as_tensor(np.concatenate([np.c_[r["t"], r["x"]] for r in allr]))
    L = [len(r["t"]) for r in allr]
    stay = _stack_frames([_frames_of(r["frames"]) for r in stay_recs])
    frames = Frames(torch.cat([imputed.A, stay.A]), torch.cat([imputed.b, stay.b]), torch.cat([imputed.mask, stay.mask]))
    K = task.n_components + N_STAY_COMPONENTS
    model = PatternTPGMM(K, task.n_frames, task.n_features, pattern_prior=PATTERN_PRIOR, unseen="superset",
                         components_per_pattern={SWEEP_PATTERN: task.n_components, STAY_PATTERN: N_STAY_COMPONENTS},
                         e_step="thesis", init="kbins", max_iter=500, tol=1e-6, reg_covar=1e-6, dtype=torch.float64)
    model.fit(X, frames, lengths=L)
    return model, imputed


def infer_dust_frames(model, x, frames: Frames, dt: float):
    """Both dust frames estimated from an executed movement: rows ``[t, x]`` of ``x (T, 4)`` sampled every
    ``dt`` s, the robot and pan frames of ``frames`` given, the dust frames hidden
    (``model.infer_frames(..., which=[2, 3], **INFER_OPTIONS)``).

    Parameters
    ----------
    model : TPGMM
    x : array (T, 4)
        Executed ``[x1, x2, x3, yaw]``.
    frames : Frames
        The situation's frames (the dust frames' values are not used).
    dt : float
        Sampling period of ``x`` (s).

    Returns
    -------
    positions : ndarray (2, 2)
        Estimated dust origins (x, y), m.
    yaws : ndarray (2,)
        Estimated dust yaws, rad.
    seconds : float
        Time the inference took.
    """
    X = torch.as_tensor(np.c_[np.arange(len(x)) * dt, x])
    mask = frames.mask.clone()
    mask[2:] = False
    hidden = Frames(frames.A.clone(), frames.b.clone(), mask)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est, res = model.infer_frames(X, hidden, which=[2, 3], return_result=True, **INFER_OPTIONS)
    sec = time.perf_counter() - t0
    b = est.b.detach().numpy()
    return b[2:, 1:3], b[2:, 4], sec


def third_area_situations(task: SweepingTask, n: int, random_state=0):
    """``n`` layouts with three dust areas on one line (``THIRD_ALONG``: dust 1, dust 2, dust 3, pan;
    ``THIRD_RANGE``), drawn from ``numpy.random.default_rng([seed, 7])`` with ``seed`` the integer of
    ``random_state`` (:func:`~torch_tpgmm.core.validation.int_seed`): Situations with dust (3, 5),
    every pair of objects checked as the main job checks two (:func:`situation_error`), and every object
    reachable.

    Parameters
    ----------
    task : SweepingTask
    n : int
        Number of layouts.
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The experiment's randomness (an int: its seed).

    Returns
    -------
    list of Situation

    Raises
    ------
    ValueError
        Naming ``random_state`` when not one of the above.
    """
    rng = np.random.default_rng([int_seed(random_state), 7])
    out = []
    while len(out) < n:
        u = lambda s, k=4: rng.uniform(-s, s, k)
        phi, psi, rho = u(THIRD_RANGE["phi"], 1)[0], u(THIRD_RANGE["psi"], 1)[0], u(THIRD_RANGE["rho"], 1)[0]
        along, across, yaw = u(THIRD_RANGE["along"]), u(THIRD_RANGE["across"]), u(THIRD_RANGE["yaw"])
        R = lambda a: np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        pivot = np.array([THIRD_LINE_X, np.mean(THIRD_ALONG)])
        pts = [R(phi) @ (pivot + R(psi) @ (np.array([THIRD_LINE_X + rho + across[i], THIRD_ALONG[i] + along[i]]) - pivot))
               for i in range(4)]
        dust = np.stack([np.r_[pts[j], phi + psi + yaw[j], rng.uniform(*MAJOR_RANGE), rng.uniform(*MINOR_RANGE)]
                         for j in range(3)])
        pan = np.r_[pts[3], phi + psi + yaw[3]]
        ok = all(situation_error(Situation(pan, dust[list(pair)]), task.scene.reach) is None
                 for pair in ((0, 1), (1, 2), (0, 2)))
        # the sweep's far end (behind dust 1) within the reach where the WAM holds the broom upright
        back = dust[0, :2] - (0.5 * dust[0, 4] + 0.08) * np.array([-np.sin(dust[0, 2]), np.cos(dust[0, 2])])
        if ok and PATH_REACH[0] <= np.hypot(*back) <= PATH_REACH[1]:
            out.append(Situation(pan, dust))
    return out


def third_area_frames(task: SweepingTask, kind: str, sit: Situation, grains: bool = True, grain_random_state=0,
                      third_random_state=0) -> Frames:
    """Scene builder for :func:`run_case` (the ``build`` hook): the main job's scene of dust 1, dust 2 and the
    pan (:func:`case_frames`), plus a third area ``sit.dust[2]`` (its decal and ``task.n_grains`` grains,
    appended to ``task.grain_ids`` as area 2). Returns the frames of the role-repeated model
    (:func:`role_instance_frames`: robot, pan, dust 1, dust 2, dust 3): (5, 5, 5) / (5, 5).

    Parameters
    ----------
    task : SweepingTask
    kind : str
        The case's kind (as :func:`case_frames`).
    sit : Situation
        With three dust areas, dust (3, 5).
    grains : bool, default True
        Put the grains in the scene.
    grain_random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The placement of dust 1's and dust 2's grains (:meth:`SweepingTask.build`).
    third_random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The placement of dust 3's grains (:func:`~torch_tpgmm.core.validation.numpy_rng`; :func:`run`
        gives ``numpy.random.default_rng([seed, 1000 + index, 3])``).

    Returns
    -------
    Frames

    Raises
    ------
    ValueError
        As :func:`case_frames`; naming ``third_random_state``.
    """
    rng3 = numpy_rng(third_random_state, "third_random_state")
    two = Situation(sit.pan, sit.dust[:2])
    frames = case_frames(task, "new_all_frames", two, grains=grains, grain_random_state=grain_random_state)
    sc = task.scene
    d3 = sit.dust[2]
    sc.add_ellipse("dust3", *d3, color=(0.55, 0.45, 0.33, 1.0))
    ids = []
    if grains and task.n_grains:
        ids = sc.add_loose_bodies("dust3", task.n_grains, rng3, size=GRAIN_SIZE, thickness=GRAIN_THICKNESS, mass=GRAIN_MASS,
                                  friction=GRAIN_FRICTION, shape="flat", color=(0.12, 0.12, 0.12, 1.0), maximal=True,
                                  fill=GRAIN_FILL)
    task.grain_ids.append(ids)
    R, p = sc.object_pose("dust3")
    A3 = torch.eye(5, dtype=frames.dtype)
    A3[1:4, 1:4] = torch.as_tensor(R, dtype=frames.dtype)
    b3 = torch.tensor([0.0, *p, float(yaw_of(R))], dtype=frames.dtype)
    extra = Frames(A3[None], b3[None], torch.ones(1, dtype=torch.bool))
    return role_instance_frames(frames, 3, [extra])


def _area_fractions(o, pan, n_areas: int) -> list:
    inside = dust_in_pan(o["grains_end"], pan, table_z=TABLE_Z) if len(o["grains_end"]) else np.zeros(0, bool)
    return [float(inside[o["grain_area"] == j].mean()) if np.any(o["grain_area"] == j) else None for j in range(n_areas)]


def _params(model):
    return tuple(a.detach().numpy() for a in (model.weights, model.means, model.covariances))


# ---------------------------------------------------------------------------------------- the run
def run(out="results/sweeping_beyond", quick: bool = False, random_state=0, render: bool = True,
        progress: bool = False, workers: int | None = None) -> dict:
    """Run the experiment (module docstring); write everything into ``out``; return the metrics.

    Parameters
    ----------
    out : str or Path, default "results/sweeping_beyond"
        Output folder.
    quick : bool, default False
        Fewer demonstrations and reproductions (for the tests).
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The experiment's randomness, one integer seed (:func:`~torch_tpgmm.core.validation.int_seed`)
        that every stream derives from (the main job's run with the same int draws the same
        situations); the CLI's ``--seed``.
    render : bool, default True
        Write the figures.
    progress : bool, default False
        Print progress.
    workers : int, optional
        Worker processes (default :func:`default_workers`; the numbers do not depend on it).

    Returns
    -------
    dict
        The metrics (also written to ``metrics.json``).

    Raises
    ------
    ValueError
        Naming ``random_state`` when not one of the above.
    """
    seed = int_seed(random_state)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    workers = default_workers() if workers is None else max(1, int(workers))
    say = print if progress else (lambda *a, **k: None)
    wall0 = time.perf_counter()
    timings = {}
    task = SweepingTask(random_state=seed)
    if quick:    # the test's run: 4 demonstrations recorded without grains (none redone), in this process; 1 new situation
        task.n_demos, task.n_grains = N_DEMOS_QUICK, 0
    n_new = 1 if quick else main_job.N_NEW

    # demonstrations: the main job's, then the stay-put ones ---------------------------------------
    t0 = time.perf_counter()
    rec_workers = 1 if quick else workers                          # --quick: no process pool for 5 recordings
    demos, recs = record_demonstrations(task, rec_workers)
    cases = reproduction_cases(task, demos, n_new, quick)         # the main job's cases (same draws)
    stay_sits, stay_recs = record_stay_put(task, N_STAY_DEMOS_QUICK if quick else N_STAY_DEMOS, rec_workers)
    task.n_grains = N_GRAINS_QUICK if quick else N_GRAINS
    timings["recording_s"] = time.perf_counter() - t0
    say(f"recorded {len(recs)} + {len(stay_recs)} stay-put demonstrations in {timings['recording_s']:.1f} s", flush=True)

    # models ---------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    thesis, frames_demo, lengths = fit_model(task, recs)
    pattern, imputed = fit_pattern_model(task, thesis, recs, frames_demo, stay_recs, lengths=lengths)
    timings["fitting_s"] = time.perf_counter() - t0
    say(f"fitted the thesis's TP-GMM ({thesis.n_iter_} EM iterations) and the pattern model ({pattern.n_iter_}) "
        f"in {timings['fitting_s']:.1f} s", flush=True)

    # the reproductions ----------------------------------------------------------------------------
    main_idx = {k: [i for i, c in enumerate(cases) if c[0] == k] for k in main_job.KINDS}
    n_strat = N_STRATEGY_QUICK if quick else N_STRATEGY
    om = main_idx["new_one_missing"]
    half = len(om) // 2                                    # interpolations first, then extrapolations
    strat_idx = (om[:half][: (n_strat + 1) // 2] + om[half:][: n_strat // 2]) if len(om) > 1 else om[:n_strat]
    plan = []   # (label, kind, main case index, model name, strategy)
    for k in ("new_all_frames", "new_one_missing", "new_both_missing"):
        plan += [("pattern_" + k, k, i, "pattern", None) for i in main_idx[k]]
    plan += [("thesis_new_both_missing", "new_both_missing", i, "thesis", None) for i in main_idx["new_both_missing"]]
    for s in STRATEGIES:
        plan += [(f"strategy_{s}", "new_one_missing", i, "thesis", s) for i in strat_idx]
    third = third_area_situations(task, N_THIRD_QUICK if quick else N_THIRD, seed)
    rep = repeat_role(thesis, 3, 2)
    models = {"pattern": pattern, "thesis": thesis}
    jobs = []
    for label, kind, i, mname, strategy in plan:
        _, sit, _ = cases[i]
        job = dict(seed=seed, index=i, kind=kind, pan=sit.pan, dust=sit.dust, n_grains=task.n_grains,
                   duration=task.duration, render=False)
        if mname == "pattern" or strategy in ("mean", "broad", "infer"):
            job["model"] = models[mname]                   # the gate / the mean frames travel with the model
        else:
            job["params"] = _params(models[mname])
        if strategy is not None:
            job["missing"] = strategy
        jobs.append(job)
    for k, sit in enumerate(third):
        plan.append(("third_area", "third_area", 5000 + k, "thesis_repeated_role", None))
        jobs.append(dict(seed=seed, index=5000 + k, kind="third_area", pan=sit.pan, dust=sit.dust, n_grains=task.n_grains,
                         duration=rep.duration, render=False, params=_params(rep.model),
                         build=functools.partial(third_area_frames,   # run_case's grains: [seed, 1000 + index]
                                                 third_random_state=np.random.default_rng([seed, 1000 + 5000 + k, 3]))))
    task.scene.close()
    say(f"{len(jobs)} reproductions on {workers} worker(s) ...", flush=True)
    t0 = time.perf_counter()
    outs = _pool_map(run_case, jobs, workers)
    timings["reproduction_s"] = time.perf_counter() - t0
    timings["n_reproductions"] = len(outs)
    timings["reproduction_cpu_s"] = float(sum(o["cpu_s"] for o in outs))

    results, npz = [], {}
    for r, ((label, kind, i, mname, strategy), job, o) in enumerate(zip(plan, jobs, outs)):
        sit = Situation(np.asarray(job["pan"]), np.asarray(job["dust"]))
        x = dict(label=label, kind=kind, case=i, model=mname, strategy=strategy, sit=sit, out=o,
                 region=cases[i][2] if i < len(cases) else "three areas")
        if kind == "new_both_missing":
            x["displacement"] = stay_put_displacement(o["x"])
            x["ok"] = bool(o["followed"] and x["displacement"] <= STAY_PUT_RADIUS)
        elif kind == "third_area":
            x["fractions"] = _area_fractions(o, sit.pan, 3)
            x["ok"] = bool(all(f is not None and f >= SUCCESS_FRACTION for f in x["fractions"]))
        else:
            x["ok"] = physical_success(o["collected"])
        results.append(x)
        npz[f"exec_{r}"] = o["x"][::REC_EVERY]
        if kind == "new_both_missing":
            npz[f"exec_1khz_{r}"] = o["x"]
        for key, v in (("label", label), ("kind", kind), ("model", mname), ("strategy", strategy or ""),
                       ("region", x["region"])):
            npz[f"{key}_{r}"] = np.array(v)
        npz[f"followed_{r}"] = np.array(bool(o["followed"]))
        npz[f"pan_{r}"], npz[f"dust_{r}"] = sit.pan, sit.dust
        npz[f"observed_{r}"] = _frames_of(o["frames"]).mask.numpy()
        npz[f"grains_start_{r}"], npz[f"grains_end_{r}"], npz[f"grain_area_{r}"] = (o["grains_start"], o["grains_end"],
                                                                                   o["grain_area"])
        extra = (f" displacement {1e3 * x['displacement']:.1f} mm" if "displacement" in x else
                 f" per area {np.round([f if f is not None else np.nan for f in x['fractions']], 2)}" if "fractions" in x
                 else f" collected {np.round(o['collected'], 2)}")
        say(f"{r:3d} {label:26s} {x['region']:13s}{extra} success={x['ok']}"
            + ("" if o["followed"] else f" ({o['reason']})"), flush=True)
    np.savez(out / "reproductions.npz", **npz)
    torch.save(pattern.state_dict(), out / "pattern_model_state_dict.pt")

    # frame inference from the executed all-frames reproductions -----------------------------------
    t0 = time.perf_counter()
    inference = _frame_inference([x for x in results if x["label"] == "pattern_new_all_frames"], pattern)
    timings["frame_inference_s"] = time.perf_counter() - t0
    say(f"frame inference: median position error {inference['position_error_m_median']:.4f} m over "
        f"{inference['n']} areas", flush=True)

    # missing-frame strategies: the regress call's time --------------------------------------------
    strategy_ms = _strategy_timings(thesis, [x for x in results if x["label"] == "strategy_observed"], task.duration)

    # frame selection ------------------------------------------------------------------------------
    t0 = time.perf_counter()
    selection = _frame_selection(recs, frames_demo, lengths, task.n_components, seed, [4] if quick else None)
    timings["frame_selection_s"] = time.perf_counter() - t0
    say(f"frame selection: kept {selection['kept']} of {selection['frames']}", flush=True)

    metrics = _metrics(task, thesis, pattern, recs, stay_recs, results, inference, strategy_ms, selection, rep, imputed,
                       frames_demo, n_strat)
    if render:
        t0 = time.perf_counter()
        _figures(out, results)
        timings["figures_s"] = time.perf_counter() - t0
    timings["total_wall_s"] = time.perf_counter() - wall0
    timings["workers"] = workers
    metrics["timings_s"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in timings.items()}
    metrics["command"] = (f"python -m torch_tpgmm.experiments.sweeping_beyond --out DIR --seed {seed}"
                          + (" --quick" if quick else ""))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def _frame_inference(rs, model) -> dict:
    pos, yaw, names, where, secs = [], [], [], [], []
    for x in rs:
        o = x["out"]
        frames = _frames_of(o["frames"])
        p, a, sec = infer_dust_frames(model, o["x"][::REC_EVERY], frames, REC_EVERY * 1e-3)
        b = frames.b.numpy()
        for j in range(2):
            pos.append(float(np.linalg.norm(p[j] - b[2 + j, 1:3])))
            yaw.append(float(_wrap_pi(a[j] - b[2 + j, 4])))     # an area's frame is symmetric under a half turn
            names.append(FRAME_NAMES[2 + j])
            where.append(x["region"])
        secs.append(sec)
    med = lambda v: float(np.median(v)) if v else None
    return {"position_error_m_median": med(pos), "yaw_error_rad_median": med(yaw), "n": len(pos),
            "position_error_m": pos, "yaw_error_rad": yaw, "frame": names, "region": where,
            "position_error_m_max": float(max(pos)) if pos else None,
            "seconds_per_situation_median": med(secs),
            "model": "the pattern model (item 1) that executed the movement",
            "method": ("model.infer_frames(X, frames, which=[2, 3], b_dims=[1, 2], rotation='planar', "
                       "rotation_dims=[1, 2], b_angle_dim=4): X = [t, tool point, yaw] of the executed "
                       "reproduction at 100 Hz, robot and pan frames given, both dust frames hidden; "
                       "errors against the poses PyBullet holds (yaw modulo pi)")}


def _strategy_timings(model, rs, duration) -> dict:
    """Median ms of one ``model.regress`` call on the 1 kHz grid per strategy (interleaved over the
    situations, main process)."""
    from ..tasks.execute import attractor
    times = {s: [] for s in STRATEGIES}
    for x in rs[:3]:
        frames = _frames_of(x["out"]["frames"])
        for s in STRATEGIES:
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                attractor(model, frames, duration, 1e-3, s)
            times[s].append(1e3 * (time.perf_counter() - t0))
    return {s: (float(np.median(v)) if v else None) for s, v in times.items()}


def _frame_selection(recs, frames_demo, lengths, K, seed, candidates=None, min_relevance=0.1) -> dict:
    """select_frames on the demonstrations + a distractor, by the relevance rule (``criterion="relevance"``:
    removed only if below ``min_relevance`` of the uniform share and BIC does not get worse) and, beside it
    in ``["bic"]``, by BIC alone."""
    X = torch.as_tensor(np.concatenate([np.c_[r["t"], r["x"]] for r in recs]))
    frames = distractor_frames(frames_demo, np.random.default_rng([seed, 11]))
    names = list(FRAME_NAMES) + ["distractor"]

    def run(criterion):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            kw = {"min_relevance": min_relevance} if criterion == "relevance" else {}
            sel = select_frames(X, frames, candidates, lengths=lengths, n_components=K, criterion=criterion, **kw)
        return {"kept": sel.kept, "kept_names": [names[j] for j in sel.kept],
                "dropped": [j for j in range(len(names)) if j not in sel.kept], "frames": names,
                "relevance": [float(v) for v in sel.relevance], "criterion": sel.name,
                "criterion_by_subset": {",".join(map(str, k)): float(v) for k, v in sel.criterion.items()},
                "path": [[int(j), float(v)] for j, v in sel.path],
                "task_frames_kept_and_distractor_dropped": sel.kept == [0, 1, 2, 3],
                "candidates": "all" if candidates is None else candidates,
                "relevance_by_subset": {",".join(map(str, k)): [float(v) for v in r]
                                        for k, r in sel.relevance_by_subset.items()}}

    out = run("relevance")
    out["relevance_threshold"] = min_relevance / len(names)
    out["setup"] = (f"select_frames(X, frames + distractor, lengths, n_components={K}, criterion='relevance', "
                    f"min_relevance={min_relevance}) on the {len(recs)} recorded thesis demonstrations (a frame is "
                    f"removed only if its relevance (4.7)-(4.9) is below {min_relevance} / |S| and BIC does not get "
                    "worse); ['bic']: the same with criterion='bic'; distractor: a random fixed planar pose per "
                    "demonstration (x in [0.4, 0.7] m, y in [-0.35, 0.35] m, yaw uniform)")
    out["bic"] = run("bic")
    return out


def _rate(rs):
    return float(np.mean([x["ok"] for x in rs])) if rs else None


def _metrics(task, thesis, pattern, recs, stay_recs, results, inference, strategy_ms, selection, rep, imputed,
             frames_demo, n_strat) -> dict:
    by = lambda label: [x for x in results if x["label"] == label]
    kinds = ("new_all_frames", "new_one_missing", "new_both_missing")
    succ = {k: _rate(by("pattern_" + k)) for k in kinds}
    n = {k: len(by("pattern_" + k)) for k in kinds}
    # as the main job's: per reproduction the fraction of all the scene's grains in the pan, averaged
    coll = {k: main_job._mean([float(np.mean(dust_in_pan(x["out"]["grains_end"], x["sit"].pan, table_z=TABLE_Z)))
                               for x in by("pattern_" + k) if len(x["out"]["grains_end"])]) for k in kinds[:2]}
    th = by("thesis_new_both_missing")
    strategies = {s: {"new_one_missing": _rate(by(f"strategy_{s}"))} for s in STRATEGIES}
    third = by("third_area")
    fr = [x["fractions"] for x in third]
    imputed_frames = []
    for m in range(frames_demo.batch_shape[0]):
        miss = [j for j in (2, 3) if not bool(frames_demo.mask[m, j])]
        for j in miss:
            imputed_frames.append({"demonstration": m, "frame": FRAME_NAMES[j],
                                   "b_xy_yaw": [float(v) for v in imputed.b[m, j, [1, 2, 4]]]})
    gate = pattern.pattern_log_weights.exp().detach().numpy()
    pats = [[int(j) for j in np.nonzero(p)[0]] for p in pattern.patterns.numpy()]
    return {
        "success_rate": succ,
        "n_reproductions": n,
        "dust_collected_mean": coll,
        "success_test": ("new_all_frames, new_one_missing: physical, every dust area present has >= "
                         f"{SUCCESS_FRACTION} of its grains in the pan at the end (tasks.sweeping.physical_success); "
                         "new_both_missing: the stay-put test"),
        "stay_put_test": (f"the broom's tool point, executed (FK of PyBullet's joint state at every 1 kHz control "
                          f"step), stays within {STAY_PUT_RADIUS} m of its first sample for the whole reproduction "
                          f"(max_t |p(t) - p(0)| <= {STAY_PUT_RADIUS}), and the reproduction runs to its end "
                          "(no safety stop)"),
        "stay_put_radius_m": STAY_PUT_RADIUS,
        "stay_put_displacement_m": [x["displacement"] for x in by("pattern_new_both_missing")],
        "thesis_model_both_missing": {
            "success_rate": _rate(th), "n_reproductions": len(th),
            "stay_put_displacement_m": [x["displacement"] for x in th],
            "note": "the main job's TP-GMM (6 demonstrations) on the same both-missing situations, same stay-put test"},
        "missing_frame_strategies": strategies,
        "missing_frame_strategies_n": {"new_one_missing": len(by("strategy_observed"))},
        "missing_frame_strategies_regress_ms": strategy_ms,
        "missing_frame_strategies_setup": (
            f"the thesis's TP-GMM (the main job's model, 6 demonstrations) on {n_strat} of the 20 new one-missing "
            "situations (half interpolation, half extrapolation: the first of each region), "
            "reproduce(..., missing=name) -> TPGMM.regress(..., missing=name), dust-in-pan test; regress_ms: one "
            "TP-GMR call on the 1 kHz grid (5301 steps), median over 3 situations, main process, loaded machine"),
        "frame_inference": inference,
        "third_area": {
            "success_rate": _rate(third), "n": len(third),
            "collected_fraction_per_area": fr,
            "collected_fraction_mean_per_area": [main_job._mean([f[j] for f in fr]) for j in range(3)] if fr else None,
            "success_test": f"every one of the three areas has >= {SUCCESS_FRACTION} of its grains in the pan",
            "method": ("repeat_role(thesis TP-GMM, role_frame=3 (dust 2), n_instances=2): dust 2's components run "
                       "once for dust 2 and once for dust 3, in order, on a time axis stretched by the role's "
                       "segment; frames robot, pan, dust 1, dust 2, dust 3 (role_instance_frames)"),
            "segment_s": [float(v) for v in rep.segment], "shift_s": float(rep.shift),
            "duration_s": float(rep.duration),
            "layout": {"along_m": list(THIRD_ALONG), "line_x_m": THIRD_LINE_X, "range": THIRD_RANGE}},
        "frame_selection": selection,
        "settings": {
            "n_demonstrations": len(recs), "n_one_missing_demonstrations": int(sum(not bool(m.all()) for m in frames_demo.mask)),
            "n_stay_put_demonstrations": len(stay_recs),
            "stay_put_demonstration": "the teacher holds the broom at its (varied) start pose for the whole 5.3 s, "
                                      "tremor 1.5 mm / 0.01 rad; the pan in the scene, no dust; kinesthetic on the "
                                      "gravity-compensated WAM, FK at 100 Hz, as the sweeping demonstrations",
            "pattern_model": {
                "class": "PatternTPGMM", "n_components": pattern.n_components, "n_frames": pattern.n_frames,
                "n_features": pattern.n_features,
                "components_per_pattern": {str(SWEEP_PATTERN): task.n_components, str(STAY_PATTERN): N_STAY_COMPONENTS},
                "pattern_prior": PATTERN_PRIOR, "unseen": "superset", "e_step": "thesis", "init": "kbins",
                "max_iter": 500, "tol": 1e-6, "reg_covar": 1e-6, "em_iterations": int(pattern.n_iter_),
                "patterns": pats, "gate": gate.tolist(),
                "one_missing_demonstrations": ("their absent dust frame imputed from the movement by "
                                               "impute_missing_demonstration_frames under the thesis's model "
                                               "(b_dims [1, 2], planar rotation) before the fit"),
                "imputed_frames": imputed_frames},
            "thesis_model": {"class": "TPGMM", "n_components": thesis.n_components, "e_step": "thesis", "init": "kbins",
                             "em_iterations": int(thesis.n_iter_)},
            "grains_per_area": int(task.n_grains),
        },
    }


# ---------------------------------------------------------------------------------------- figures
def _figures(out, results):
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Ellipse

    from .sweeping import _draw_objects, _draw_path, _legend_handles, _limits, _top_axes

    pat = [x for x in results if x["label"] == "pattern_new_both_missing"]
    th = {x["case"]: x for x in results if x["label"] == "thesis_new_both_missing"}
    if pat and pat[0]["case"] in th:
        a, b = pat[0], th[pat[0]["case"]]
        fig, axes = plt.subplots(1, 2, figsize=(9.5, 5.0))
        lim = _limits([a["sit"]], [a["out"]["x"][::10], b["out"]["x"][::10]])
        for ax, x, name in zip(axes, (a, b), ("pattern-gated TP-GMM (with stay-put demonstrations)",
                                              "thesis's TP-GMM (6 sweeping demonstrations)")):
            _draw_objects(ax, x["sit"])
            ex = x["out"]["x"]
            _draw_path(ax, ex[::REC_EVERY], every=40)
            ax.add_patch(plt.Circle(ex[0, :2], STAY_PUT_RADIUS, fc="none", ec="tab:orange", ls="--"))
            _top_axes(ax, f"{name}\nmax displacement {100 * x['displacement']:.1f} cm: "
                          f"{'stays put' if x['ok'] else 'moves'}", lim)
        handles = _legend_handles()[:8] + [Line2D([], [], color="tab:orange", ls="--",
                                                  label=f"{100 * STAY_PUT_RADIUS:.0f} cm around the start")]
        fig.legend(handles=[h for i, h in enumerate(handles) if i not in (0, 1)], loc="lower center", ncol=4, fontsize=7,
                   frameon=False)
        fig.suptitle(f"Both dust areas absent (new situation {a['case']}): executed broom paths, top view", fontsize=10)
        fig.tight_layout(rect=(0, 0.1, 1, 0.95))
        fig.savefig(out / "stay_put_vs_thesis.png", dpi=90)
        plt.close(fig)

    third = [x for x in results if x["label"] == "third_area"]
    if third:
        fig, axes = plt.subplots(1, len(third), figsize=(3.6 * len(third) + 0.5, 5.2), squeeze=False)
        colors = ("tab:red", "tab:green", "tab:purple")
        for ax, x in zip(axes[0], third):
            sit, o = x["sit"], x["out"]
            _draw_objects(ax, Situation(sit.pan, sit.dust[:2]))
            d = sit.dust[2]
            ax.add_patch(Ellipse(d[:2], d[3], d[4], angle=np.degrees(d[2]), fc=colors[2], alpha=0.3, ec=colors[2]))
            for j, c in enumerate(colors):
                m = o["grain_area"] == j
                ax.plot(o["grains_start"][m, 0], o["grains_start"][m, 1], "o", ms=2.5, mfc="none", mec=c, mew=0.6)
                ax.plot(o["grains_end"][m, 0], o["grains_end"][m, 1], "o", ms=2.5, color=c)
            _draw_path(ax, o["x"][::REC_EVERY], every=40)
            fr = ", ".join(f"d{j + 1} {100 * f:.0f}%" for j, f in enumerate(x["fractions"]) if f is not None)
            pts = [o["grains_start"], o["grains_end"], o["x"][::10, :2]]
            from ..tasks.sweeping import _pan_polygon
            P = np.concatenate([p[:, :2] for p in pts] + [_pan_polygon(sit.pan)] + [_ellipse_polygon(r) for r in sit.dust])
            _top_axes(ax, f"three areas, layout {x['case'] - 5000}\n{'success' if x['ok'] else 'FAIL'} ({fr} in the pan)",
                      (P[:, 0].min() - 0.02, P[:, 0].max() + 0.02, P[:, 1].min() - 0.02, P[:, 1].max() + 0.02))
        handles = [Line2D([], [], color=c, lw=4, alpha=0.5, label=f"dust area {j + 1}") for j, c in enumerate(colors)]
        handles += [Line2D([], [], marker="o", ls="", mfc="none", mec="k", label="grain at the start"),
                    Line2D([], [], marker="o", ls="", color="k", label="grain at the end")] + _legend_handles()[2:8]
        fig.legend(handles=handles, loc="lower center", ncol=6, fontsize=7, frameon=False)
        fig.suptitle("A third dust area at reproduction, model learned with two (dust 2's role run twice, "
                     "repeat_role): executed paths and grains", fontsize=10)
        fig.tight_layout(rect=(0, 0.12, 1, 0.95))
        fig.savefig(out / "third_area.png", dpi=90)
        plt.close(fig)


def main(argv=None) -> int:
    """The command line (module docstring): :func:`run` with ``--out``, ``--seed``, ``--quick``, ``--workers``,
    ``--no-render``.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status (0).
    """
    parser = argparse.ArgumentParser(prog="python -m torch_tpgmm.experiments.sweeping_beyond", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/sweeping_beyond", help="output folder")
    parser.add_argument("--quick", action="store_true", help="fewer demonstrations, grains and reproductions (tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-render", action="store_true", help="skip the figures")
    parser.add_argument("--workers", type=int, default=None,
                        help=f"worker processes (default {default_workers()}; results do not depend on it)")
    args = parser.parse_args(argv)
    m = run(args.out, quick=args.quick, random_state=args.seed, render=not args.no_render, progress=True, workers=args.workers)
    keys = ("success_rate", "n_reproductions", "thesis_model_both_missing", "missing_frame_strategies",
            "missing_frame_strategies_regress_ms", "third_area", "timings_s")
    short = {k: m[k] for k in keys}
    short["frame_inference"] = {k: m["frame_inference"][k] for k in ("position_error_m_median", "yaw_error_rad_median", "n")}
    short["frame_selection"] = {k: m["frame_selection"][k] for k in ("kept_names", "relevance")}
    short["frame_selection"]["bic_kept_names"] = m["frame_selection"]["bic"]["kept_names"]
    print(json.dumps(short, indent=2))
    print(f"metrics.json, reproductions.npz and figures written to {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
