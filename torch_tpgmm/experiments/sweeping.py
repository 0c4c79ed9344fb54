"""Dust sweeping with missing frames (4.2) end to end on the simulated WAM; the main job.

``python -m torch_tpgmm.experiments.sweeping --out DIR [--quick] [--seed S] [--workers N]
[--orientation yaw|quaternion]`` (and ``python -m torch_tpgmm demo --out DIR``):

1. 6 kinesthetic demonstrations (2 with one dust area absent) by the scripted teacher, each checked
   by the dust-in-pan test (:func:`~torch_tpgmm.tasks.sweeping.collected_fractions`): one that
   brings less than ``DEMO_MIN_FRACTION`` of any present area's grains into the pan is not kept and
   redone (``demonstrations_redone``), a situation where every attempt fails is replaced
   (``demonstration_situations_replaced``); recorded through FK at 100 Hz;
2. TP-GMM with P = 4 frames (robot, pan, dust 1, dust 2), D = 4 + time, K = 6 (EM with the thesis's
   E-step, k-bins initialisation);
3. reproductions executed in PyBullet at 1 kHz (TP-GMR attractor + precision-derived stiffness,
   task-space impedance) with the grains in the scene: the demonstrated situations with all frames
   (Fig. 4.4) and with one dust area absent (4.5), 20 new situations (10 interpolation, 10
   extrapolation) with all frames (4.6), with one dust area absent (4.7), with both dust areas and
   the pan in the scene but only the robot frame given (the mean movement, 4.9:
   ``new_robot_frame_only``), and 10 new situations without any dust (both areas absent, Fig. 4.8 c/d:
   ``new_both_missing``);
   with ``--orientation quaternion`` the model has the broom head's full orientation as a unit
   quaternion instead of the yaw (a Riemannian TP-GMM on time, position and S^3:
   :func:`fit_model_quaternion`), executed with a full-orientation target
   (``docs/manifolds_and_control.md``);
4. success per reproduction by the physical test (every present area has at least
   ``SUCCESS_FRACTION`` of its grains in the pan at the end, read from PyBullet), the geometric visit
   test as a diagnostic (``visit_rate``), frame importance (4.7)-(4.9), the precision measure of Fig.
   4.8; figures, rendered snapshots and a video, ``metrics.json``, ``reproductions.npz``,
   ``model_state_dict.pt``.

Every demonstration attempt and every reproduction builds its own PyBullet world from its own seeds,
so the cases run in ``--workers`` processes give the same numbers as a serial run.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ..core.validation import int_seed
from ..mixtures.frames import Frames
from ..tasks.execute import reproduce
from ..tasks.render import Camera, save_strip, save_video
from ..tasks.sweeping import (DEMO_MIN_FRACTION, FRAME_NAMES, PAN_INNER, PAN_RIM, SUCCESS_FRACTION, TABLE_Z, Situation,
                              SweepingTask, collected_fractions, physical_success, visit_test)
from ..mixtures.tpgmm import TPGMM
from .parallel import BACKENDS, check_backend, default_workers, pool_map as _pool_map  # _pool_map: the helpers' name

__all__ = ["run", "main", "KINDS", "record_demonstrations", "fit_model", "reproduction_cases", "case_frames",
           "run_case", "KP_RANGE", "K_ROT", "ORIENTATIONS", "pose_manifold", "demonstration_poses",
           "manifold_frames", "fit_model_quaternion"]
ORIENTATIONS = ("yaw", "quaternion")   # the broom head's orientation in the model: its yaw, or on S^3

KINDS = ("same_all_frames", "same_one_missing", "new_all_frames", "new_one_missing", "new_robot_frame_only",
         "new_both_missing")
REC_EVERY = 10                   # 1 kHz control steps per 100 Hz sample in reproductions.npz
N_NEW, N_NEW_QUICK = 20, 2       # new situations per run (half interpolation, half extrapolation)
N_BOTH, N_BOTH_QUICK = 10, 1     # new situations without dust (both areas absent)
MAX_DEMO_ATTEMPTS = 4            # teacher attempts per demonstration situation
# ... after which the situation is replaced by another one of the demonstration region (at most this many
# times per demonstration): in some layouts of the region the scripted teacher's sweep from dust 1 sheds
# 10-30 % of the pile in every attempt (dust 1's major axis turned ~15-18 degrees from the heading to dust 2
# and the line turning the other way at dust 2, measured on seeds 0 and 1)
MAX_DEMO_REPLACEMENTS = 4
# stiffness range of the impedance (1/s^2, :func:`stiffness_from_covariance`): the controller shapes the
# robot's apparent inertia, which is ~0.3 kg at the flange in its softest direction, so with the library's
# (200, 1600) the 0.4-0.5 N of broom-table friction dragged the head 13-14 mm behind its attractor
# (measured); (1000, 8000) keeps it within ~3 mm RMS. K_ROT for the head's orientation, likewise.
KP_RANGE = (1000.0, 8000.0)
K_ROT = 6400.0
VIDEO_FPS = 10
COLORS = {"robot": "k", "pan": "tab:blue", "dust1": "tab:red", "dust2": "tab:green"}
CAMERA = Camera(target=(0.52, -0.08, 0.0), distance=0.95, yaw=90.0, pitch=-58.0, width=512, height=384, fov=50.0)


# ---------------------------------------------------------------------------------------- the cases
def _sit_arrays(sit: Situation):
    return np.asarray(sit.pan, dtype=np.float64), np.asarray(sit.dust, dtype=np.float64)


def _frames_arrays(frames: Frames):
    return frames.A.numpy(), frames.b.numpy(), frames.mask.numpy()


def _frames_of(arrays) -> Frames:
    A, b, m = arrays
    return Frames(torch.as_tensor(A), torch.as_tensor(b), torch.as_tensor(m))


def _robot_only(frames: Frames) -> Frames:
    A, b = frames.A.clone(), frames.b.clone()
    A[1:], b[1:] = torch.nan, torch.nan
    return Frames(A, b, torch.tensor([True, False, False, False]))


def record_demo(job: dict) -> dict:
    """One demonstration situation (worker side): up to ``MAX_DEMO_ATTEMPTS`` teacher attempts, each in
    a fresh scene (teacher generator ``[seed, 100 + index, attempt]``, grains ``[seed, 200 + index]``),
    until one brings at least ``DEMO_MIN_FRACTION`` of every present area's grains into the pan.
    job: seed, index, pan (3,), dust (2, 5), n_grains. Returns a dict: t (T,), x (T, 4), q (T, 7),
    frames (A, b, mask) arrays read from PyBullet, collected (2,), attempts, rejected (list of (2,));
    t, x, q and frames are None when no attempt passed (the situation is then replaced, see
    :func:`record_demonstrations`)."""
    cpu0 = time.process_time()
    sit = Situation(np.asarray(job["pan"]), np.asarray(job["dust"]))
    rejected = []
    for attempt in range(MAX_DEMO_ATTEMPTS):
        task = SweepingTask(random_state=job["seed"], n_grains=job["n_grains"])
        try:
            rec, frac = task.demonstrate(sit, np.random.default_rng([job["seed"], 100 + job["index"], attempt]),
                                         grain_random_state=np.random.default_rng([job["seed"], 200 + job["index"]]))
            frames = task.frames(sit.observed)
        finally:
            task.scene.close()
        if np.all(frac[np.isfinite(frac)] >= DEMO_MIN_FRACTION):
            return dict(t=rec.t, x=rec.x, q=rec.q, frames=_frames_arrays(frames), collected=frac, attempts=attempt + 1,
                        rejected=rejected, cpu_s=time.process_time() - cpu0)
        rejected.append(frac)
    return dict(t=None, x=None, q=None, frames=None, collected=rejected[-1], attempts=MAX_DEMO_ATTEMPTS,
                rejected=rejected, cpu_s=time.process_time() - cpu0)


def _model_from(params) -> TPGMM:
    w, mu, cov = (torch.as_tensor(a) for a in params)
    return TPGMM.from_parameters(w, mu, cov)


def case_frames(task: SweepingTask, kind: str, sit: Situation, grains: bool = True, grain_random_state=0) -> Frames:
    """Build the scene of one case (:meth:`SweepingTask.build`) and return the frames the reproduction is
    given, read from the PyBullet poses: (4, 5, 5) / (4, 5); only the robot frame for
    ``new_robot_frame_only`` (the dust areas and the pan are in the scene, not given to the model).

    Parameters
    ----------
    task : SweepingTask
    kind : str
        One of ``KINDS``.
    sit : Situation
    grains : bool, default True
        Put the dust grains down.
    grain_random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The grains' positions (:meth:`SweepingTask.build`).

    Returns
    -------
    Frames

    Raises
    ------
    ValueError
        As :meth:`SweepingTask.build`.
    """
    task.build(sit, grains=grains, grain_random_state=grain_random_state)
    frames = task.frames(sit.observed)
    return _robot_only(frames) if kind == "new_robot_frame_only" else frames


def run_case(job: dict) -> dict:
    """One reproduction (worker side) in a fresh scene: build the case's situation with its grains
    (generator ``[seed, 1000 + index]``), execute the TP-GMR reproduction (:func:`reproduce`, ``KP_RANGE``,
    ``K_ROT``), read the grains back. job: seed, index, kind, pan, dust, n_grains, params (the model's
    weights, means, covariances), duration, render (bool), optionally gains / lqt_r_scale
    (:func:`reproduce`'s, default the stiffness map), missing (:func:`reproduce`'s), model (a fitted model
    object used instead of params), build (a module-level ``f(task, kind, sit, grains, grain_random_state)
    -> Frames`` used instead of :func:`case_frames`, or a ``functools.partial`` of one). Returns a dict with x (T, 4) 1 kHz, attractor,
    error (T,), followed, reason, message, timings, frames arrays, grains_start / grains_end (G, 3),
    grain_area (G,), collected (2,), images / image_times when rendered.

    Parameters
    ----------
    job : dict
        As above.

    Returns
    -------
    dict
    """
    cpu0 = time.process_time()
    sit = Situation(np.asarray(job["pan"]), np.asarray(job["dust"]))
    task = SweepingTask(random_state=job["seed"], n_grains=job["n_grains"])
    try:
        build = job.get("build", case_frames)
        frames = build(task, job["kind"], sit, grains=True,
                       grain_random_state=np.random.default_rng([job["seed"], 1000 + job["index"]]))
        g0, area = task.grains()
        quaternion = job.get("orientation", "yaw") == "quaternion"
        if quaternion:                    # the head's full orientation on S^3 (run(orientation="quaternion"))
            model, model_frames = _quaternion_model_from(job["params"]), manifold_frames(frames)
        else:
            model, model_frames = (job["model"] if "model" in job else _model_from(job["params"])), frames
        snaps = np.arange(0.0, job["duration"] + 1e-9, 1.0 / VIDEO_FPS) if job["render"] else ()
        rep = reproduce(task.scene, model, model_frames, job["duration"], kP_range=KP_RANGE, k_rot=K_ROT,
                        camera=CAMERA if job["render"] else None, snapshot_times=snaps,
                        gains=job.get("gains", "stiffness"), lqt_r_scale=job.get("lqt_r_scale", 1.0),
                        missing=job.get("missing"))
        if job["render"]:      # the last picture: after the reproduction's last step
            from ..tasks.render import snapshot
            rep.images.append(snapshot(task.scene, CAMERA))
            rep.image_times.append(float(rep.t[-1]) + task.scene.sim.dt)
        g1, _ = task.grains()
    finally:
        task.scene.close()
    frac = collected_fractions(g1, area, sit.pan, sit.observed, table_z=TABLE_Z)     # NaN for an area without grains
    extra = {}
    if rep.orientation is not None:        # quaternion model: executed / target head orientation, their angle
        extra = dict(orientation=rep.orientation[::REC_EVERY], orientation_target=rep.orientation_target[::REC_EVERY],
                     orientation_error=rep.orientation_error)
    return dict(**extra, index=job["index"], x=rep.x, attractor=rep.attractor, covariance=rep.covariance[::REC_EVERY],
                error=rep.error, followed=rep.followed, reason=rep.reason, message=rep.message, timings=rep.timings,
                frames=_frames_arrays(frames), grains_start=g0, grains_end=g1, grain_area=area, collected=frac,
                images=rep.images, image_times=rep.image_times, q=rep.q[::REC_EVERY], cpu_s=time.process_time() - cpu0,
                control_effort=rep.control_effort, stiffness_mean=float(np.trace(rep.stiffness, axis1=1, axis2=2).mean() / 3))


def record_demonstrations(task: SweepingTask, workers: int = 1, backend: str = "process"):
    """Step 1: the teacher's ``task.n_demos`` situations (2 with one dust area absent, drawn from
    ``task.rng``) and their checked kinesthetic recordings (:func:`record_demo`). Returns (demos: list
    of Situation, recs: list of dicts with t (T_m,) and x (T_m, 4) at 100 Hz, frames, collected,
    attempts, rejected, situations_replaced). A situation in which ``MAX_DEMO_ATTEMPTS`` teacher attempts
    all fail the dust-in-pan test is replaced by another one of the demonstration region with the same
    observed frames (:meth:`SweepingTask.redraw_demonstration`), at most ``MAX_DEMO_REPLACEMENTS`` times;
    RuntimeError if that is not enough.

    Parameters
    ----------
    task : SweepingTask
    workers : int, default 1
        Worker processes.
    backend : {"process", "ray"}, default "process"
        Where the workers run (:func:`~torch_tpgmm.experiments.parallel.pool_map`).

    Returns
    -------
    demos : list of Situation
    recs : list of dict

    Raises
    ------
    RuntimeError
        When the replacements do not suffice.
    """
    demos = task.sample_demonstrations(task.n_demos, n_missing=2)
    jobs = [dict(seed=task.seed, index=i, pan=s.pan, dust=s.dust, n_grains=task.n_grains) for i, s in enumerate(demos)]
    recs = _pool_map(record_demo, jobs, workers, backend)
    for r in recs:
        r["situations_replaced"] = 0
    for round_ in range(1, MAX_DEMO_REPLACEMENTS + 1):
        failed = [i for i, r in enumerate(recs) if r["x"] is None]
        if not failed:
            break
        for i in failed:                              # drawn in order from task.rng: the same with any workers
            demos[i] = task.redraw_demonstration(demos, i)
        # new teacher and grain generators for a replacement (index offset by the round)
        jobs = [dict(seed=task.seed, index=i + 1000 * round_, pan=demos[i].pan, dust=demos[i].dust,
                     n_grains=task.n_grains) for i in failed]
        for i, r in zip(failed, _pool_map(record_demo, jobs, workers, backend)):
            r["attempts"] += recs[i]["attempts"]
            r["rejected"] = recs[i]["rejected"] + r["rejected"]
            r["situations_replaced"] = recs[i]["situations_replaced"] + 1
            recs[i] = r
    bad = [i for i, r in enumerate(recs) if r["x"] is None]
    if bad:
        raise RuntimeError(f"demonstrations {bad}: the teacher collected less than {DEMO_MIN_FRACTION} of the dust in "
                           f"{MAX_DEMO_ATTEMPTS} attempts in each of {MAX_DEMO_REPLACEMENTS + 1} situations")
    return demos, recs


def _stack_frames(frames_list, lengths=None) -> Frames:
    """Per-demonstration frames (M of them, each (P, D, D)) -> Frames with leading dim M."""
    A = torch.stack([f.A for f in frames_list])
    b = torch.stack([f.b for f in frames_list])
    m = torch.stack([f.mask for f in frames_list])
    return Frames(A, b, m)


def fit_model(task: SweepingTask, recs):
    """Step 2: TP-GMM (P = 4 frames, D = 5 = [t, x1, x2, x3, yaw], K = ``task.n_components``) fitted by
    EM (4.1)-(4.4), the thesis's E-step, k-bins initialisation, on the stacked recordings
    X (sum_m T_m, 5). Returns (model, frames_demo: Frames with leading dim M, lengths: list of T_m).

    Parameters
    ----------
    task : SweepingTask
    recs : list of dict
        From :func:`record_demonstrations`.

    Returns
    -------
    model : TPGMM
    frames_demo : Frames
        Leading dim M.
    lengths : list of int
    """
    X = torch.as_tensor(np.concatenate([np.c_[r["t"], r["x"]] for r in recs]))
    lengths = [len(r["t"]) for r in recs]
    frames_demo = _stack_frames([_frames_of(r["frames"]) for r in recs])
    model = TPGMM(task.n_components, task.n_frames, task.n_features, e_step="thesis", init="kbins", max_iter=500,
                  tol=1e-6, reg_covar=1e-6, dtype=torch.float64)
    model.fit(X, frames_demo, lengths=lengths)
    return model, frames_demo, lengths


# ------------------------------------------------------------------- the head's orientation on S^3
def pose_manifold():
    """The data's manifold with the head's full orientation: ``Product(Euclidean(1), Euclidean(3), Sphere3())``
    (time, tool point, head orientation), points ``[t, x1, x2, x3, qw, qx, qy, qz]``.

    Returns
    -------
    Product
    """
    from ..manifolds import Euclidean, Product, Sphere3
    return Product(Euclidean(1), Euclidean(3), Sphere3())


def demonstration_poses(task: SweepingTask, rec: dict) -> np.ndarray:
    """One recorded demonstration as points of :func:`pose_manifold`: FK of its joint angles ``rec["q"]``
    (T, 7) on ``task``'s robot, the tool point and the head's full orientation
    (:func:`~torch_tpgmm.tasks.tool_orientation.head_quaternion`, relative to the upright head at yaw 0; its
    sign left to the manifold).

    Parameters
    ----------
    task : SweepingTask
    rec : dict
        A recording (:func:`record_demo`): ``t`` (T,), ``q`` (T, 7).

    Returns
    -------
    ndarray (T, 8)
        ``[t, x1, x2, x3, qw, qx, qy, qz]``.
    """
    from ..tasks.tool_orientation import head_quaternion
    q = np.asarray(rec["q"], dtype=np.float64)
    pose = task.scene.sim.robot.forward_kinematics(torch.as_tensor(q), limits="clamp").numpy().reshape(len(q), 4, 4)
    xt, _ = task.scene.tool_point(pose)
    return np.c_[np.asarray(rec["t"], dtype=np.float64), xt, head_quaternion(task.scene, pose)]


def manifold_frames(frames: Frames):
    """The frames (4.2.1) read from PyBullet (:func:`~torch_tpgmm.tasks.sweeping.frames_from_scene`:
    ``A = blockdiag(1, R_j, 1)``, ``b = [0, p_j, alpha_j]``, leading dims ``...``) acting on
    :func:`pose_manifold`: ``blockdiag(1, R_j)`` and ``p_j`` on time and position, and on the head's
    orientation the left quaternion product with the frame's yaw rotation
    ``(cos alpha_j/2, 0, 0, sin alpha_j/2)`` (:class:`~torch_tpgmm.manifolds.ManifoldFrames`).

    Parameters
    ----------
    frames : Frames
        A (..., 4, 5, 5), b (..., 4, 5).

    Returns
    -------
    ManifoldFrames
        b (..., 4, 8), A (..., 4, 4, 4), the same mask.
    """
    from ..manifolds import ManifoldFrames
    from ..tasks.tool_orientation import yaw_quaternion
    b = frames.b.detach().numpy()
    bq = np.concatenate([b[..., :4], yaw_quaternion(b[..., 4])], -1)
    return ManifoldFrames(pose_manifold(), torch.as_tensor(bq, dtype=frames.b.dtype), frames.A[..., :4, :4].clone(),
                          frames.mask.clone())


def fit_model_quaternion(task: SweepingTask, recs):
    """Step 2 with the head's full orientation: a Riemannian TP-GMM on :func:`pose_manifold` (P = 4
    frames acting by :func:`manifold_frames`, K = ``task.n_components``) fitted by EM in tangent spaces
    (Zeestraten et al. 2017): the thesis's E-step (3.4) (responsibilities from the product of the
    frames' Gaussians on the manifold, in global coordinates), k-bins initialisation (equal time
    bins of every demonstration), the M-step (3.5)-(3.6) per frame as Karcher means and tangent
    covariances of the local projections (:class:`~torch_tpgmm.manifolds.RiemannianTPGMM`); the same
    ``max_iter``, ``tol``, ``reg_covar`` as :func:`fit_model`.

    Parameters
    ----------
    task : SweepingTask
    recs : list of dict
        The kept recordings (:func:`record_demonstrations`).

    Returns
    -------
    model : RiemannianTPGMM
    frames_demo : Frames
        The Euclidean frames, leading dim M (for the figures).
    manifold_frames : ManifoldFrames
        Leading dim M.
    lengths : list of int
    X : Tensor (N, 8)
    """
    from ..manifolds import RiemannianTPGMM
    X = torch.as_tensor(np.concatenate([demonstration_poses(task, r) for r in recs]))
    lengths = [len(r["t"]) for r in recs]
    frames_demo = _stack_frames([_frames_of(r["frames"]) for r in recs])
    mframes = manifold_frames(frames_demo)
    model = RiemannianTPGMM(task.n_components, task.n_frames, pose_manifold(), e_step="thesis", init="kbins",
                            max_iter=500, tol=1e-6, reg_covar=1e-6, dtype=torch.float64)
    model.fit(X, mframes, lengths=lengths)
    return model, frames_demo, mframes, lengths, X


def _quaternion_model_from(params):
    from ..manifolds import RiemannianTPGMM
    w, mu, cov = (torch.as_tensor(a) for a in params)
    return RiemannianTPGMM.from_parameters(pose_manifold(), w, mu, cov)


def _position_part(model) -> TPGMM:
    """The time-and-position marginal of a Riemannian TP-GMM on :func:`pose_manifold` as a Euclidean
    TP-GMM on ``[t, x1, x2, x3]`` (the Euclidean factors' coordinates and tangent block): for the frame
    importance (4.7) of the positions, a diagnostic."""
    return TPGMM.from_parameters(model.weights.detach(), model.means.detach()[..., :4],
                                 model.covariances.detach()[..., :4, :4])


def reproduction_cases(task: SweepingTask, demos, n_new: int, quick: bool = False, n_both: int | None = None) -> list:
    """Step 3's cases, in the experiment's order: list of (kind, situation, region) with kind in ``KINDS``;
    the ``n_new`` new situations (half interpolation, half extrapolation) and the ``n_both`` situations
    without dust are drawn from ``task.rng`` here, after the demonstrations.

    Parameters
    ----------
    task : SweepingTask
    demos : list of Situation
        The demonstrations' situations.
    n_new : int
        New situations.
    quick : bool, default False
        Fewer cases (for the tests).
    n_both : int, optional
        Situations without dust (default ``N_BOTH``, ``N_BOTH_QUICK`` when quick).

    Returns
    -------
    list of (str, Situation, str)
    """
    n_both = (N_BOTH_QUICK if quick else N_BOTH) if n_both is None else n_both
    cases = []
    same_idx = list(range(len(demos))) if not quick else [0, len(demos) - 1]
    for i in same_idx:
        cases.append(("same_all_frames", demos[i], "demonstrated"))
    both = [i for i, s in enumerate(demos) if s.observed.all()]
    for n, i in enumerate(both if not quick else both[:1]):
        cases.append(("same_one_missing", demos[i].without(n % 2), "demonstrated"))
    new = (task.sample_new(demos, n_new // 2, "interpolation")
           + task.sample_new(demos, n_new - n_new // 2, "extrapolation"))
    regions = ["interpolation"] * (n_new // 2) + ["extrapolation"] * (n_new - n_new // 2)
    for sit, reg in zip(new, regions):
        cases.append(("new_all_frames", sit, reg))
    for n, (sit, reg) in enumerate(zip(new, regions)):
        cases.append(("new_one_missing", sit.without(n % 2), reg))
    for sit, reg in zip(new, regions):
        cases.append(("new_robot_frame_only", sit, reg))
    nb = (task.sample_new(demos, n_both - n_both // 2, "interpolation")
          + task.sample_new(demos, n_both // 2, "extrapolation"))
    for sit, reg in zip(nb, ["interpolation"] * (n_both - n_both // 2) + ["extrapolation"] * (n_both // 2)):
        cases.append(("new_both_missing", sit.without(0).without(1), reg))
    return cases


# ---------------------------------------------------------------------------------------- the run
def run(out="results", quick: bool = False, random_state=0, n_new: int | None = None, render: bool = True,
        progress: bool = False, workers: int | None = None, backend: str = "process", orientation: str = "yaw") -> dict:
    """Run the experiment (module docstring); write everything into ``out``; return the metrics.
    workers: processes for the demonstrations and the reproductions (default :func:`default_workers`;
    the numbers do not depend on it).

    Parameters
    ----------
    out : str or Path, default "results"
        Output folder.
    quick : bool, default False
        Fewer reproductions (for the tests).
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The experiment's randomness, one integer seed (:func:`~torch_tpgmm.core.validation.int_seed`:
        an int is used as it is, a generator gives one draw) that every stream derives from
        (``SweepingTask(random_state=seed)``, the jobs' ``[seed, ...]`` generators); the CLI's
        ``--seed``.
    n_new : int, optional
        New situations (default ``N_NEW``, ``N_NEW_QUICK`` when quick).
    render : bool, default True
        Rendered snapshots and the video.
    progress : bool, default False
        Print progress.
    workers : int, optional
    backend : {"process", "ray"}, default "process"
        Where the workers run (:func:`~torch_tpgmm.experiments.parallel.pool_map`).
    orientation : {"yaw", "quaternion"}, default "yaw"
        ``"yaw"``: the thesis's model, D = 4 + time; ``"quaternion"``: the head's full orientation
        on S^3 (:func:`fit_model_quaternion`, the reproductions with a full-orientation target;
        ``metrics.json`` then also has ``orientation`` and the orientation tracking error,
        ``reproductions.npz`` ``exec_quat_i`` / ``target_quat_i`` (T, 4)).

    Returns
    -------
    dict
        The metrics (also written to ``metrics.json``).

    Raises
    ------
    ValueError
        If ``backend`` is not one of ``BACKENDS`` (or Ray is not installed for ``"ray"``), or
        ``orientation`` is not one of ``ORIENTATIONS``; naming ``random_state`` when not one of the
        above.
    """
    check_backend(backend)
    seed = int_seed(random_state)
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation: expected one of {ORIENTATIONS}, got {orientation!r}")
    quaternion = orientation == "quaternion"
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    workers = default_workers() if workers is None else max(1, int(workers))
    timings = {}
    wall0, cpu0 = time.perf_counter(), time.process_time()
    say = print if progress else (lambda *a, **k: None)
    task = SweepingTask(random_state=seed)
    n_new = (N_NEW_QUICK if quick else N_NEW) if n_new is None else n_new

    # 1. demonstrations ----------------------------------------------------------------------------
    t0 = time.perf_counter()
    demos, recs = record_demonstrations(task, workers, backend)
    timings["recording_s"] = time.perf_counter() - t0
    redone = int(sum(r["attempts"] - 1 for r in recs))
    replaced = int(sum(r["situations_replaced"] for r in recs))
    say(f"recorded {len(recs)} demonstrations in {timings['recording_s']:.1f} s ({redone} redone, {replaced} "
        f"situations replaced)", flush=True)

    # 2. model -------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    if quaternion:
        model, frames_demo, mframes_demo, lengths, _ = fit_model_quaternion(task, recs)
    else:
        model, frames_demo, lengths = fit_model(task, recs)
    timings["fitting_s"] = time.perf_counter() - t0
    say(f"fitted in {timings['fitting_s']:.2f} s ({model.n_iter_} EM iterations)", flush=True)

    # 3. reproductions -----------------------------------------------------------------------------
    cases = reproduction_cases(task, demos, n_new, quick)
    task.scene.close()
    params = tuple(a.detach().numpy() for a in (model.weights, model.means, model.covariances))
    video_case = next((i for i, c in enumerate(cases) if c[0] == "new_all_frames" and c[2] == "extrapolation"),
                      next(i for i, c in enumerate(cases) if c[0] == "new_all_frames"))
    jobs = [dict(seed=seed, index=i, kind=k, pan=s.pan, dust=s.dust, n_grains=task.n_grains, params=params,
                 duration=task.duration, render=bool(render and i == video_case)) for i, (k, s, _) in enumerate(cases)]
    if quaternion:
        for j in jobs:
            j["orientation"] = orientation
        position_model = _position_part(model)
    t0 = time.perf_counter()
    outs = _pool_map(run_case, jobs, workers, backend)
    timings["reproduction_s"] = time.perf_counter() - t0
    t_grid = torch.as_tensor(recs[0]["t"])[:, None]
    npz, results = {}, []
    for (kind, sit, region), o in zip(cases, outs):
        frames = _frames_of(o["frames"])
        present = np.array([np.any(o["grain_area"] == j) for j in range(2)])
        ok = physical_success(o["collected"])
        if quaternion:       # importance of the positions' frames; precision 1/det of the 6-d tangent covariance
            imp, prec = _quaternion_diagnostics(model, position_model, t_grid, frames)
        else:
            with torch.no_grad():
                imp = model.frame_importance(t_grid, frames, [0], [1, 2, 3, 4]).numpy()
                prec = model.precision(t_grid, frames, [0], [1, 2, 3, 4]).numpy()
        visit = visit_test(o["x"], sit) if sit.observed[2:].any() else None
        results.append(dict(kind=kind, sit=sit, region=region, out=o, ok=ok, imp=imp, prec=prec, frames=frames,
                            present=present, visit=visit))
        r = o["index"]
        npz[f"exec_{r}"] = o["x"][::REC_EVERY]
        npz[f"attractor_{r}"] = o["attractor"][::REC_EVERY]
        npz[f"kind_{r}"] = np.array(kind)
        npz[f"region_{r}"] = np.array(region)
        npz[f"method_{r}"] = np.array("TP-GMM")
        npz[f"pan_{r}"] = sit.pan
        npz[f"dust_{r}"] = sit.dust
        npz[f"observed_{r}"] = frames.mask.numpy()
        npz[f"grains_start_{r}"] = o["grains_start"]
        npz[f"grains_end_{r}"] = o["grains_end"]
        npz[f"grain_area_{r}"] = o["grain_area"]
        if quaternion:
            npz[f"exec_quat_{r}"] = o["orientation"]
            npz[f"target_quat_{r}"] = o["orientation_target"]
        say(f"{r:2d} {kind:20s} {region:13s} collected {np.round(o['collected'], 2)} success={ok} "
            f"tracking {1e3 * float(np.sqrt(np.mean(o['error'] ** 2))):.1f} mm"
            + ("" if o["followed"] else f" ({o['reason']})"), flush=True)
    np.savez(out / "reproductions.npz", **npz)
    torch.save(model.state_dict(), out / "model_state_dict.pt")
    timings["n_control_steps"] = int(sum(x["out"]["timings"]["steps"] for x in results))
    timings["control_loop_s"] = float(sum(x["out"]["timings"]["loop_s"] for x in results))
    timings["real_time_factor"] = timings["n_control_steps"] * 1e-3 / timings["control_loop_s"]
    timings["reproduction_cpu_s"] = float(sum(x["out"]["cpu_s"] for x in results))    # summed over the workers
    timings["recording_cpu_s"] = float(sum(r["cpu_s"] for r in recs))
    timings["real_time_factor_cpu"] = timings["n_control_steps"] * 1e-3 / timings["reproduction_cpu_s"]
    timings["workers"] = workers

    # 4. metrics and figures -----------------------------------------------------------------------
    metrics = _metrics(task, model, recs, results, redone)
    if quaternion:
        metrics.update(_orientation_metrics(results))
    t1 = time.perf_counter()
    vid = results[video_case]["out"]
    if render and vid["images"]:
        save_video(vid["images"], out / "sweeping.webp", fps=VIDEO_FPS)
        if importlib.util.find_spec("imageio_ffmpeg") is not None:       # the optional extra [video]
            save_video(vid["images"], out / "sweeping.mp4", fps=VIDEO_FPS)
        picks = np.linspace(0, len(vid["images"]) - 1, 6).round().astype(int)
        save_strip([vid["images"][i] for i in picks], out / "snapshots.png", [vid["image_times"][i] for i in picks],
                   title=f"Reproduction {video_case} (new situation, {cases[video_case][2]}, all frames): the grains "
                         f"swept into the pan (PyBullet TinyRenderer)", columns=3, native=True)
    _figures(out, task, model, recs, demos, frames_demo, results, video_case)
    timings["figures_s"] = time.perf_counter() - t1
    timings["total_wall_s"] = time.perf_counter() - wall0
    timings["main_process_cpu_s"] = time.process_time() - cpu0
    metrics["timings_s"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in timings.items()}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def _quaternion_diagnostics(model, position_model: TPGMM, t_grid, frames: Frames):
    """Frame importance (4.7) of the position marginal (:func:`_position_part`) (T, P) and the
    precision ``1/det(Sigma_hat)`` (T,) of the TP-GMR on the manifold (the 6-d tangent covariance:
    position and orientation) on ``t_grid`` (T, 1) for one case's Euclidean ``frames``."""
    with torch.no_grad():
        fp = Frames(frames.A[:, :4, :4], frames.b[:, :4], frames.mask)
        imp = position_model.frame_importance(t_grid, fp, [0], [1, 2, 3]).numpy()
        _, cov = model.regress(t_grid, manifold_frames(frames), [0], list(range(1, 8)))
    return imp, 1.0 / np.linalg.det(cov.numpy())


def _orientation_metrics(results) -> dict:
    """``metrics.json``'s entries of the quaternion variant: the orientation, the rotation angle
    between the executed and the target head orientation (rad; RMS and max over all executed 1 kHz
    steps, and per kind), and the target's tilt from upright (the angle of its z axis from the world's,
    100 Hz samples; 0 for a yaw-only target)."""
    err = np.concatenate([x["out"]["orientation_error"] for x in results])
    # tilt of the target head orientation from upright (its z axis from the world's): what the yaw cannot say
    qt = torch.as_tensor(np.concatenate([x["out"]["orientation_target"] for x in results]))
    from ..manifolds.quaternion import to_rotation_matrix
    tilt = np.arccos(np.clip(to_rotation_matrix(qt)[:, 2, 2].numpy(), -1.0, 1.0))
    per = {}
    for kind in KINDS:
        e = [x["out"]["orientation_error"] for x in results if x["kind"] == kind]
        if e:
            e = np.concatenate(e)
            per[kind] = {"rms": float(np.sqrt(np.mean(e ** 2))), "max": float(e.max())}
    return {"orientation": "quaternion",
            "model": "Riemannian TP-GMM on Product(Euclidean(1), Euclidean(3), Sphere3()) (time, tool point, head "
                     "orientation), P = 4, K = 6, thesis E-step (3.4) on the manifold, k-bins initialisation",
            "orientation_tracking_rms_rad": float(np.sqrt(np.mean(err ** 2))),
            "orientation_tracking_max_rad": float(err.max()),
            "orientation_tracking_by_kind_rad": per,
            "orientation_target_tilt_rad": {"rms": float(np.sqrt(np.mean(tilt ** 2))), "max": float(tilt.max())}}


def _mean(v):
    v = [float(a) for a in v if a is not None and np.isfinite(a)]
    return float(np.mean(v)) if v else None


def _metrics(task, model, recs, results, redone) -> dict:
    succ, n, coll, visit = {}, {}, {}, {}
    for kind in KINDS:
        rs = [x for x in results if x["kind"] == kind]
        n[kind] = len(rs)
        succ[kind] = float(np.mean([x["ok"] for x in rs])) if rs else None
        # mean over the reproductions of the fraction of the scene's grains (all of the present areas) in the pan
        coll[kind] = _mean([float(np.mean(_in_pan(x))) if len(x["out"]["grain_area"]) else None for x in rs])
        vs = [x["visit"]["visited"] for x in rs if x["visit"] is not None]
        visit[kind] = float(np.mean(vs)) if vs else None
    err = np.concatenate([x["out"]["error"] for x in results])
    full = [x for x in results if x["kind"] == "same_all_frames" and x["sit"].observed.all()]
    mean_imp = np.mean([x["imp"] for x in full], 0) if full else np.mean([x["imp"] for x in results[:1]], 0)
    peaks = np.argmax(mean_imp, 0)
    order = [FRAME_NAMES[j] for j in np.argsort(peaks, kind="stable")]
    miss = [x["imp"][:, ~x["frames"].mask.numpy()] for x in results if not x["frames"].mask.all()]
    miss_max = float(max(m.max() for m in miss)) if miss else 0.0
    T = min(len(r["x"]) for r in recs)
    mean_demo = np.mean([r["x"][:T, :3] for r in recs], 0)
    ro = [x for x in results if x["kind"] == "new_robot_frame_only"]
    rms_ro = None
    if ro:
        ex = ro[0]["out"]["x"][::REC_EVERY, :3][:T]
        rms_ro = float(np.sqrt(np.mean(np.sum((ex - mean_demo[: len(ex)]) ** 2, -1))))
    extent = float((mean_demo.max(0) - mean_demo.min(0)).max())
    not_followed = [dict(index=i, kind=x["kind"], region=x["region"], reason=x["out"]["reason"],
                         message=x["out"]["message"], max_error_m=float(x["out"]["error"].max()))
                    for i, x in enumerate(results) if not x["out"]["followed"]]
    by_region = {}
    for kind in ("new_all_frames", "new_one_missing", "new_robot_frame_only"):
        for reg in ("interpolation", "extrapolation"):
            rs = [x["ok"] for x in results if x["kind"] == kind and x["region"] == reg]
            if rs:
                by_region[f"{kind}_{reg}"] = float(np.mean(rs))
    both = [x for x in results if x["kind"] == "new_both_missing"]
    return {
        "success_rate": succ,
        "dust_collected_mean": coll,
        "n_reproductions": n,
        "success_rate_by_region": by_region,
        "success_test": (f"physical: every dust area present in the scene has >= {SUCCESS_FRACTION} of its grains "
                         f"inside the pan's inner footprint and not above its rim at the end (PyBullet state; "
                         f"tasks.sweeping.dust_in_pan); vacuous for new_both_missing (no dust in the scene)"),
        "success_fraction": SUCCESS_FRACTION,
        "demonstrations_dust_collected": [float(np.nanmin(r["collected"])) for r in recs],
        "demonstrations_redone": redone,
        "demonstration_situations_replaced": int(sum(r["situations_replaced"] for r in recs)),
        "demonstration_min_fraction": DEMO_MIN_FRACTION,
        "visit_rate": visit,
        "pan_inner_size_m": [float(PAN_INNER[0]), float(PAN_INNER[1])],
        "pan_rim_height_m": float(PAN_RIM),
        "table_height_m": float(task.scene.table_z),
        "grains_per_area": int(task.n_grains),
        "both_missing_behaviour": _both_missing_summary(both),
        "tracking_rms_m": float(np.sqrt(np.mean(err ** 2))),
        "tracking_max_m": float(err.max()),
        "n_not_followed": len(not_followed),
        "not_followed": not_followed,
        "importance_peak_order": order,
        "importance_peak_time_s": {FRAME_NAMES[j]: float(recs[0]["t"][peaks[j]]) for j in range(4)},
        "missing_frame_importance_max": miss_max,
        "robot_frame_only_rms_to_mean_demo_m": rms_ro,
        "mean_demo_extent_m": extent,
        "robot_frame_only_rms_over_extent": None if rms_ro is None else rms_ro / extent,
        "stiffness_range_per_s2": list(KP_RANGE),
        "n_demonstrations": len(recs),
        "n_components": model.n_components,
        "em_iterations": int(model.n_iter_),
        "demo_duration_s": float(task.duration),
    }


def _in_pan(x) -> np.ndarray:
    from ..tasks.sweeping import dust_in_pan
    g = x["out"]["grains_end"]
    return dust_in_pan(g, x["sit"].pan, table_z=TABLE_Z) if len(g) else np.zeros(0, bool)


def _both_missing_summary(both) -> dict | None:
    """What the robot does with both dust areas absent (robot and pan frames only): where its broom
    was on the table (below 1 cm) and whether it ended over the pan."""
    if not both:
        return None
    on_table, ends_in_pan, path_len = [], [], []
    for x in both:
        ex = x["out"]["x"]
        low = ex[:, 2] - TABLE_Z < 0.01
        on_table.append(float(low.mean() * len(ex) * 1e-3))
        loc = (ex[-1, :2] - x["sit"].pan[:2]) @ np.array([[np.cos(x["sit"].pan[2]), -np.sin(x["sit"].pan[2])],
                                                           [np.sin(x["sit"].pan[2]), np.cos(x["sit"].pan[2])]])
        ends_in_pan.append(bool(abs(loc[0]) <= PAN_INNER[0] / 2 and abs(loc[1]) <= PAN_INNER[1] / 2))
        path_len.append(float(np.sum(np.linalg.norm(np.diff(ex[low, :2], axis=0), axis=1))) if low.sum() > 1 else 0.0)
    return {"n": len(both), "time_on_table_s_mean": float(np.mean(on_table)),
            "table_path_length_m_mean": float(np.mean(path_len)),
            "ends_over_pan_fraction": float(np.mean(ends_in_pan)),
            "note": "no dust in the scene; the model has the robot and pan frames only: it performs the mean "
                    "sweep (start, down onto the table, along the line into the pan) wherever the missing "
                    "frames' roles are taken by the robot and pan frames"}


# ---------------------------------------------------------------------------------------- figures
def _draw_objects(ax, sit: Situation, observed=None, legend: bool = False):
    """The pan (its inner footprint; the open edge dashed) and the present dust areas (ellipses) in a
    top view; ``observed`` (4,) frame flags: an area in the scene but not given to the model is
    drawn dotted."""
    from matplotlib.patches import Ellipse, Polygon
    observed = sit.observed if observed is None else observed
    x, y, yaw = sit.pan
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    hx, hy = 0.5 * PAN_INNER[0], 0.5 * PAN_INNER[1]
    walls = np.array([[-hx, -hy], [-hx, hy], [hx, hy], [hx, -hy]]) @ R.T + [x, y]
    ax.add_patch(Polygon(walls, closed=False, fill=False, ec=COLORS["pan"], lw=1.8,
                         ls="-" if observed[1] else ":", label="pan (walls)" if legend else None))
    ax.plot(walls[[0, 3], 0], walls[[0, 3], 1], color=COLORS["pan"], lw=1.0, ls="--",
            label="pan's open edge" if legend else None)
    for j in range(2):
        if np.isfinite(sit.dust[j, 0]):
            d = sit.dust[j]
            ax.add_patch(Ellipse(d[:2], d[3], d[4], angle=np.degrees(d[2]), fc=COLORS[f"dust{j + 1}"],
                                 alpha=0.3 if observed[2 + j] else 0.1, ec=COLORS[f"dust{j + 1}"],
                                 ls="-" if observed[2 + j] else ":",
                                 label=(f"dust {j + 1}" + ("" if observed[2 + j] else " (frame not given)")) if legend else None))


def _draw_path(ax, x, color="k", every=400, seg=0.05, label=None):
    """A broom path x (T, 4) in a top view: the tool point's path, grey segments for the head's yaw every
    ``every`` samples, a square at the start; on the table (below 1 cm) solid, in the air thin."""
    low = x[:, 2] - TABLE_Z < 0.01
    ax.plot(x[:, 0], x[:, 1], color=color, lw=0.6, alpha=0.6)
    xl = np.where(low[:, None], x[:, :2], np.nan)
    ax.plot(xl[:, 0], xl[:, 1], color=color, lw=1.6, label=label)
    p = x[::every]
    d = 0.5 * seg * np.stack([np.cos(p[:, 3]), np.sin(p[:, 3])], -1)
    segs = np.stack([p[:, :2] - d, p[:, :2] + d, np.full_like(d, np.nan)], 1).reshape(-1, 2)   # one line, NaN-separated
    ax.plot(segs[:, 0], segs[:, 1], color="0.35", lw=1.2)
    ax.plot(*x[0, :2], "ks", ms=4)


def _limits(sits, paths=(), margin: float = 0.03):
    """Common top-view limits (x0, x1, y0, y1) covering the situations' objects (pan walls, ellipses)
    and the paths' table-plane points, plus ``margin`` m."""
    from ..tasks.sweeping import _ellipse_polygon, _pan_polygon
    pts = [np.zeros((0, 2))]
    for sit in sits:
        pts.append(_pan_polygon(sit.pan))
        pts += [_ellipse_polygon(d) for d in sit.dust if np.isfinite(d[0])]
    pts += [np.asarray(x)[:, :2] for x in paths]
    P = np.concatenate(pts)
    return P[:, 0].min() - margin, P[:, 0].max() + margin, P[:, 1].min() - margin, P[:, 1].max() + margin


def _top_axes(ax, title=None, limits=None):
    ax.set_xlabel("x1 (m)")
    ax.set_ylabel("x2 (m)")
    ax.set_aspect("equal")
    if limits is not None:
        ax.set_xlim(limits[0], limits[1])
        ax.set_ylim(limits[2], limits[3])
    if title:
        ax.set_title(title, fontsize=8)


def _legend_handles():
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    return [Patch(fc=COLORS["dust1"], alpha=0.3, label="dust area 1"), Patch(fc=COLORS["dust2"], alpha=0.3, label="dust area 2"),
            Line2D([], [], color=COLORS["pan"], lw=1.8, label="pan walls (3 sides)"),
            Line2D([], [], color=COLORS["pan"], lw=1.0, ls="--", label="pan's open edge"),
            Line2D([], [], color="k", marker="s", ls="", ms=4, label="start"),
            Line2D([], [], color="k", lw=1.6, label="broom on the table"), Line2D([], [], color="k", lw=0.6, alpha=0.6, label="broom in the air"),
            Line2D([], [], color="0.35", lw=1.2, label="broom head (yaw)"),
            Line2D([], [], color="0.25", marker="o", ls="", ms=3, mfc="none", label="grain at the start"),
            Line2D([], [], color="k", marker="o", ls="", ms=3, label="grain at the end")]


def _grains(ax, x, start=True):
    o = x["out"]
    if not len(o["grains_end"]):
        return
    if start:
        ax.plot(o["grains_start"][:, 0], o["grains_start"][:, 1], "o", ms=2.2, mfc="none", mec="0.25", mew=0.5)
    ax.plot(o["grains_end"][:, 0], o["grains_end"][:, 1], "o", ms=1.8, color="k")


def _verdict(x) -> str:
    f = x["out"]["collected"]
    parts = [f"d{j + 1} {100 * f[j]:.0f}%" for j in range(2) if np.isfinite(f[j])]
    return ("success" if x["ok"] else "FAIL") + (" (" + ", ".join(parts) + " in the pan)" if parts else " (no dust)")


def _reproduction_grid(path, results, title, cols=5, importance=False):
    """Top views of ``results`` (one panel each: objects, the executed path, the grains at the start and
    the end), titled with the region and the physical verdict; with ``importance`` a row of frame
    importances (4.7) under each panel."""
    import matplotlib.pyplot as plt
    if not results:
        return
    n = len(results)
    cols = min(cols, n)
    rows = -(-n // cols)
    lim = _limits([x["sit"] for x in results], [x["out"]["x"][::10] for x in results])
    w, wl = 2.2, 1.9                                      # panel width, legend width (in)
    hp = w * (lim[3] - lim[2]) / (lim[1] - lim[0])        # equal aspect
    h = [hp] * rows if not importance else [v for _ in range(rows) for v in (hp, 1.1)]
    top, gap, left, bottom = 0.75, 0.75, 0.7, 0.45        # margins (in): title, between rows (panel titles), axes labels
    W, H = left + w * cols + 0.25 * (cols - 1) + wl, top + sum(h) + gap * (len(h) - 1) + bottom
    fig = plt.figure(figsize=(W, H))
    # fixed layout (no tight_layout: it draws every panel once more)
    gs = fig.add_gridspec(len(h), cols, height_ratios=h, left=left / W, right=(W - wl) / W, bottom=bottom / H,
                          top=1 - top / H, wspace=0.25 / w, hspace=gap / np.mean(h))
    for i, x in enumerate(results):
        r, c = divmod(i, cols)
        ax = fig.add_subplot(gs[2 * r if importance else r, c])
        _draw_objects(ax, x["sit"], x["frames"].mask.numpy() if x["kind"] != "new_robot_frame_only" else
                      np.array([True, False, False, False]))
        _grains(ax, x)
        _draw_path(ax, x["out"]["x"][::REC_EVERY], every=40)     # 100 Hz is plenty for a drawing
        _top_axes(ax, f"#{x['out']['index']} {x['region']}\n{_verdict(x)}", lim)
        ax.tick_params(labelsize=7)
        if c:
            ax.set_ylabel("")
        if importance:
            ai = fig.add_subplot(gs[2 * r + 1, c])
            t = np.arange(len(x["imp"])) * 0.01
            for j, name in enumerate(FRAME_NAMES):
                ai.plot(t, x["imp"][:, j], color=COLORS[name], label=name)
            ai.set_xlabel("t (s)", fontsize=8)
            ai.set_ylabel("importance (4.7)" if not c else "", fontsize=7)
            ai.set_ylim(-0.02, 1.02)
            ai.tick_params(labelsize=7)
            if i == 0:
                ai.legend(fontsize=6, ncol=2)
    fig.legend(handles=_legend_handles(), loc="center right", fontsize=7, frameon=False)
    fig.suptitle(title, fontsize=10, y=1 - 0.1 / H, va="top")     # above the panels' two-line titles
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _figures(out, task, model, recs, demos, frames_demo, results, video_case):
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    # Fig. 4.3: data and model seen from each frame (x1-x2 of the local coordinates)
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8))
    for j, name in enumerate(FRAME_NAMES):
        ax = axes[j]
        for m, r in enumerate(recs):
            if not bool(frames_demo.mask[m, j]):
                continue
            A, b = frames_demo.A[m, j].numpy(), frames_demo.b[m, j].numpy()
            z = np.linalg.solve(A, (np.c_[r["t"], r["x"]] - b).T).T
            ax.plot(z[:, 1], z[:, 2], color=COLORS[name], lw=0.8, alpha=0.7)
            ax.plot(z[0, 1], z[0, 2], "ks", ms=3)
        mu = model.means[j].detach().numpy()
        S = model.covariances[j].detach().numpy()
        for k in range(model.n_components):
            w, V = np.linalg.eigh(S[k][1:3, 1:3])
            ax.add_patch(Ellipse(mu[k, 1:3], *(2 * 2 * np.sqrt(w[::-1])), angle=np.degrees(np.arctan2(V[1, 1], V[0, 1])),
                                 fc="none", ec="0.2", lw=1))
        ax.set_title(f"observed from frame {j + 1} ({name})", fontsize=9)
        ax.set_xlabel("local x1 (m)")
        ax.set_ylabel("local x2 (m)")
        ax.set_aspect("equal", "datalim")
    axes[0].plot([], [], "k-", label="demonstrations")
    axes[0].plot([], [], "ks", ms=3, label="start")
    axes[0].plot([], [], "o", mfc="none", mec="0.2", label="Gaussians (2 sd)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Fig. 4.3: demonstrations and TP-GMM (K = 6) seen from each frame", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "model_in_frames.png", dpi=80)
    plt.close(fig)

    # demonstrations (top view)
    lim = _limits(demos, [r["x"] for r in recs])
    hp = 0.8 * 2.6 * (lim[3] - lim[2]) / (lim[1] - lim[0]) + 0.6
    fig, axes = plt.subplots(1, len(demos), figsize=(2.6 * len(demos) + 1.9, hp + 0.5), squeeze=False)
    for ax, sit, r in zip(axes[0], demos, recs):
        _draw_objects(ax, sit)
        _draw_path(ax, r["x"], every=40)
        got = ", ".join(f"d{j + 1} {100 * r['collected'][j]:.0f}%" for j in range(2) if np.isfinite(r["collected"][j]))
        _top_axes(ax, ("both dust areas" if sit.observed.all() else "one dust area absent")
                  + f"\n{got} in the pan, attempt {r['attempts']}", lim)
    fig.legend(handles=_legend_handles()[:8], loc="center right", fontsize=7, frameon=False)
    fig.suptitle("Kinesthetic demonstrations (recorded through FK), each checked by the dust-in-pan test", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1 - 1.8 / (2.6 * len(demos) + 1.9), 1 - 0.45 / (hp + 0.5)))
    fig.savefig(out / "demonstrations.png", dpi=80)
    plt.close(fig)

    by = {k: [x for x in results if x["kind"] == k] for k in KINDS}
    _reproduction_grid(out / "reproductions_same_all_frames.png", by["same_all_frames"],
                       "Fig. 4.4: demonstrated situations, all frames: executed paths, grains before (hollow) and after (filled)",
                       cols=6, importance=True)
    _reproduction_grid(out / "reproductions_same_one_missing.png", by["same_one_missing"],
                       "Fig. 4.5: demonstrated situations, one dust area absent (its frame unobserved)", cols=4,
                       importance=True)
    _reproduction_grid(out / "reproductions_new_all_frames.png", by["new_all_frames"],
                       "Fig. 4.6: new situations (first row(s) interpolation, then extrapolation), all frames", cols=5)
    _reproduction_grid(out / "reproductions_new_one_missing.png", by["new_one_missing"],
                       "Fig. 4.7: the same new situations, one dust area absent (its frame unobserved)", cols=5)
    _reproduction_grid(out / "reproductions_new_robot_frame_only.png", by["new_robot_frame_only"],
                       "The same new situations, dust and pan in the scene but only the robot frame given (the mean movement)",
                       cols=5)
    _reproduction_grid(out / "reproductions_new_both_missing.png", by["new_both_missing"],
                       "New situations without dust (both areas absent): robot and pan frames only", cols=5)

    # Fig. 4.9: only the robot frame (the first new situation)
    ro = by["new_robot_frame_only"]
    if ro:
        T = min(len(r["x"]) for r in recs)
        mean_demo = np.mean([r["x"][:T] for r in recs], 0)
        fig, ax = plt.subplots(figsize=(5.6, 4.8))
        for r in recs:
            ax.plot(r["x"][:, 0], r["x"][:, 1], color="0.75", lw=0.8)
        ax.plot(mean_demo[:, 0], mean_demo[:, 1], "k--", lw=1.5, label="mean of the demonstrations")
        for x in ro:
            ax.plot(x["out"]["x"][::REC_EVERY, 0], x["out"]["x"][::REC_EVERY, 1], color="tab:purple", lw=0.8, alpha=0.7)
        ax.plot([], [], color="tab:purple", label=f"executed, robot frame only ({len(ro)} new situations)")
        ax.plot([], [], color="0.75", label="demonstrations")
        _top_axes(ax, f"Fig. 4.9: only the robot frame observed: {sum(x['ok'] for x in ro)} of {len(ro)} collect the dust",
                  _limits([], [r["x"] for r in recs] + [x["out"]["x"][::10] for x in ro]))
        ax.legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        fig.savefig(out / "robot_frame_only.png", dpi=80)
        plt.close(fig)

    # Fig. 4.8: precision measure 1/det(Sigma_hat), averaged per case
    kinds = [k for k in ("same_all_frames", "new_all_frames", "same_one_missing", "new_one_missing", "new_both_missing") if by[k]]
    fig, axes = plt.subplots(1, len(kinds), figsize=(3.4 * len(kinds), 3.2), sharey=True, squeeze=False)
    t = np.arange(len(results[0]["prec"])) * 0.01
    for ax, kind in zip(axes[0], kinds):
        rs = by[kind]
        ax.semilogy(t, np.mean([x["prec"] for x in rs], 0), color="k", label="mean over reproductions")
        ax.set_title(f"{kind.replace('_', ' ')} (mean of {len(rs)})", fontsize=9)
        ax.set_xlabel("t (s)")
    axes[0, 0].set_ylabel("precision 1/|Sigma_hat| (m^-6 rad^-2)" if isinstance(model, TPGMM) else
                          "precision 1/|Sigma_hat| (m^-6 rad^-3, tangent space)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Fig. 4.8: precision of the TP-GMR estimate along the movement", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "precision.png", dpi=80)
    plt.close(fig)

    # grains before and after: the video's reproduction and the first one-missing new situation
    picks = [results[video_case]] + [x for x in by["new_one_missing"][:1]] + [x for x in ro[:1]]
    fig, axes = plt.subplots(1, len(picks), figsize=(3.6 * len(picks) + 1.9, 5.6), squeeze=False)
    for ax, x in zip(axes[0], picks):
        _draw_objects(ax, x["sit"], x["frames"].mask.numpy() if x["kind"] != "new_robot_frame_only"
                      else np.array([True, False, False, False]))
        o = x["out"]
        for j, c in enumerate(("tab:red", "tab:green")):
            m = o["grain_area"] == j
            ax.plot(o["grains_start"][m, 0], o["grains_start"][m, 1], "o", ms=3, mfc="none", mec=c, mew=0.8)
            ax.plot(o["grains_end"][m, 0], o["grains_end"][m, 1], "o", ms=3, color=c)
        _draw_path(ax, o["x"][::REC_EVERY], every=10 ** 9)
        _top_axes(ax, f"#{o['index']} {x['kind'].replace('_', ' ')}, {x['region']}\n{_verdict(x)}",
                  _limits([x["sit"]], [o["grains_start"], o["grains_end"]], margin=0.02))
    from matplotlib.lines import Line2D
    fig.legend(handles=[Line2D([], [], marker="o", ls="", mfc="none", mec="k", label="grain at the start"),
                        Line2D([], [], marker="o", ls="", color="k", label="grain at the end"),
                        Line2D([], [], color="tab:red", lw=4, label="grains of dust area 1"),
                        Line2D([], [], color="tab:green", lw=4, label="grains of dust area 2")] + _legend_handles()[2:6],
               loc="center right", fontsize=7, frameon=False)
    fig.suptitle("Grain positions before and after the reproduction (read from PyBullet)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1 - 1.8 / (3.6 * len(picks) + 1.9), 0.95))
    fig.savefig(out / "grains_before_after.png", dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    """The command line: ``python -m torch_tpgmm.experiments.sweeping [--out DIR] [--quick] [--seed N]
    [--no-render] [--workers N]``; runs :func:`run` and prints the main metrics.

    Parameters
    ----------
    argv : list of str, optional
        Default ``sys.argv[1:]``.

    Returns
    -------
    int
        The exit status (0).
    """
    parser = argparse.ArgumentParser(prog="python -m torch_tpgmm.experiments.sweeping", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/sweeping", help="output folder")
    parser.add_argument("--quick", action="store_true", help="fewer reproductions (for the tests)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-render", action="store_true", help="skip the rendered snapshots and the video")
    parser.add_argument("--orientation", choices=ORIENTATIONS, default="yaw",
                        help="the broom head's orientation in the model: its yaw (the thesis's) or the full "
                             "orientation as a unit quaternion on S^3 (default yaw)")
    parser.add_argument("--workers", type=int, default=None,
                        help=f"worker processes (default {default_workers()} on this machine; results do not depend on it)")
    parser.add_argument("--backend", choices=BACKENDS, default="process",
                        help="where the workers run: local processes, or Ray tasks (pip install 'torch_tpgmm[ray]')")
    args = parser.parse_args(argv)
    metrics = run(args.out, quick=args.quick, random_state=args.seed, render=not args.no_render, progress=True,
                  workers=args.workers, backend=args.backend, orientation=args.orientation)
    keys = ("success_rate", "dust_collected_mean", "n_reproductions", "visit_rate", "demonstrations_dust_collected",
            "demonstrations_redone", "tracking_rms_m", "n_not_followed", "importance_peak_order",
            "missing_frame_importance_max", "timings_s")
    keys += ("orientation", "orientation_tracking_rms_rad", "orientation_tracking_max_rad") if "orientation" in metrics else ()
    print(json.dumps({k: metrics[k] for k in keys}, indent=2))
    print(f"figures, snapshots, video, metrics.json, reproductions.npz and model_state_dict.pt written to {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
