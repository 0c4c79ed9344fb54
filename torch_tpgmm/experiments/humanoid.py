"""The humanoid's bimanual skills (thesis 3.3) on the simulated COMAN: clapping with a push,
box tracking with hand switching, floor sweeping with a broom on the floor.

    python -m torch_tpgmm.experiments.humanoid --out DIR [--quick] [--seed 0] [--workers N] [--backend process|ray]
        [--skills clapping tracking sweeping]

writes ``DIR/metrics.json`` (contract below), figures (PNG) and rendered, titled PyBullet
snapshots cropped to the robot (TinyRenderer, headless). The robot is the COMAN upper body on a
**fixed base** (the legs are drawn, not simulated: a push only moves the arm, there is no
balance, Fig. 3.11 is not reproduced). Everything runs at 1 kHz.

The three skills are independent evaluation units (:func:`evaluate_skill`): each builds its own
PyBullet world and its own random generators from the run's ``random_state``, so ``--workers N``
(:func:`~torch_tpgmm.experiments.parallel.pool_map`: spawned processes, or Ray tasks with
``--backend ray``) writes the serial run's ``metrics.json`` apart from the measured times
(``timing``, ``sweeping.real_time_factor``).

``metrics.json``:

* ``clapping``: ``hand_distance_at_clap_m`` (executed hand distance at the reproduction's
  clap instants, mean), ``demonstrated_contact_distance_m``, ``clap_distance_error_m`` (max
  over claps), ``other_hand_importance_mean``, ``torso_importance_mean``,
  ``box_importance_max`` (both hands, along the reproduction), ``push_peak_deviation_m``
  (pushed hand vs the unpushed reproduction), ``push_relative_recovery_m`` (hand-to-hand
  vector, pushed vs unpushed, 0.5 s after the push ends), ``push_other_hand_deviation_m``;
  ``other_hand_rotation`` (how the reproduction's other-hand frame gets the other hand's
  rotation (3.17)/(3.19): "demonstrated"), ``executed_rotation`` (the same reproduction with
  the executed rotation, the arms' redundant joints holding the demonstrated hand orientations:
  clap, deviation from the demonstrations, ``diverged``, the push; ``with_posture_null_space``:
  the executed rotation with the null space on the joint posture; ``loop_gain_max``: the
  coupling's quasi-static loop gain in the three cases, ``H.coupling_loop_gain``);
* ``tracking``: ``n_frames`` (3: torso, box, other hand per arm), ``n_components`` (3),
  ``hand_selection_accuracy`` (fraction of steps where the hands in use, a hand being "in
  use" when nearer its pointing target than its rest position, equal the demonstrated rule),
  ``hand_selection_accuracy_open_loop`` (the attractors with the other-hand frame at the
  demonstrated rule's other hand: a diagnostic), ``pointing_error_m``,
  ``max_joint_acceleration`` (rad/s^2, after the first 0.2 s),
  ``importance_by_phase`` ``{box_right | box_middle | box_left: {right_hand | left_hand: {box,
  torso, other_hand: mean importance}}}`` (the measure of the thesis's humanoid figures, Fig.
  3.10's caption; ``importance_by_phase_conditional`` with (4.7)-(4.9)), ``thesis_pattern``
  (the thesis's reading of Figs. 3.12-3.13 as claims: ``claim``, ``held``, ``numbers``),
  ``executed_rotation`` (the skill with the other hand's rotation in its frame);
* ``sweeping``: ``broom_floor_contact_fraction`` (samples with the broom head's lowest point at
  most 5 mm above the floor), ``broom_penetration_max_m`` (PyBullet's head-floor contact
  points), ``broom_head_height_mean_m`` (height above the floor), ``broom_normal_force_mean_N``,
  the demonstrations' contact fraction, ``robot_frame_importance_vertical`` /
  ``_horizontal`` (per-direction importance (4.7), time- and hand-averaged; horizontal: the
  larger of x, y), ``other_hand_importance_horizontal``, ``importance_per_direction``,
  ``box_importance_max``, ``real_time_factor`` of the reproduction (with the contacts);
* ``tracking_rms_m``: RMS distance between executed hands and their impedance attractors
  (the virtual spring-damper states (3.15)) over the unpushed reproductions of the skills run (all
  three by default);
* ``timing``: seconds per skill (``clapping_s``, ``tracking_s``, ``sweeping_s``, each measured in
  the process that ran it), ``wall_s`` (the whole run), ``workers`` and ``backend``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..sim.harness import RobotSim
from ..tasks import humanoid as H
from ..tasks import render
from ..tasks.humanoid_control import Broom, add_floor
from .parallel import BACKENDS, check_backend, pool_map

__all__ = ["SKILLS", "evaluate_skill", "run", "snapshot", "main"]

PUSH_FORCE = 30.0       # N
PUSH_DURATION = 0.2     # s
CONTACT_HEIGHT = 0.005  # the broom head "in contact": its lowest point at most this far above the floor (m)
#: the experiment's skills, in the order of ``metrics.json`` and of :func:`run`'s jobs
SKILLS = ("clapping", "tracking", "sweeping")


def snapshot(sim: RobotSim, path, title: str, width: int = 480, height: int = 480, target=(0.2, 0.0, -0.25),
             distance: float = 1.5, yaw: float = 60.0, pitch: float = -15.0, exclude=()) -> np.ndarray:
    """Render the current PyBullet scene headless (TinyRenderer), cropped to the robot and the
    bodies it works with (every body but those in ``exclude``, e.g. the floor), titled, into
    ``path`` (PNG); returns the cropped RGB image.

    A body named ``"box"`` in ``sim.objects`` is recoloured wood brown first.

    Parameters
    ----------
    sim : RobotSim
        The simulation rendered.
    path : str or path-like
        The PNG file written (100 dpi).
    title : str
        Figure title (wrapped to the figure's width).
    width : int, default 480
        Rendered image width (px), before cropping.
    height : int, default 480
        Rendered image height (px), before cropping.
    target : sequence of float (3,), default (0.2, 0.0, -0.25)
        The point the camera looks at (m, world frame).
    distance : float, default 1.5
        Camera distance from ``target`` (m).
    yaw : float, default 60.0
        Camera yaw (deg).
    pitch : float, default -15.0
        Camera pitch (deg).
    exclude : sequence of int, default ()
        PyBullet body ids left out of the crop.

    Returns
    -------
    numpy.ndarray (h, w, 3)
        The cropped image, uint8 RGB (:func:`~torch_tpgmm.tasks.render.cropped_snapshot`).
    """
    import matplotlib.pyplot as plt
    p, cid = sim.p, sim.cid
    if "box" in sim.objects:                                     # the wooden box of the thesis's scenes
        p.changeVisualShape(sim.objects["box"], -1, rgbaColor=[0.76, 0.55, 0.3, 1.0], physicsClientId=cid)
    bodies = [b for b in (p.getBodyUniqueId(i, physicsClientId=cid) for i in range(p.getNumBodies(physicsClientId=cid)))
              if b not in exclude]
    rgb = render.cropped_snapshot(sim, render.Camera(target=tuple(target), distance=distance, yaw=yaw, pitch=pitch,
                                                     width=width, height=height), bodies)
    import textwrap
    h, w = rgb.shape[:2]
    width = max(4.2, 4.2 * w / h)
    fig, ax = plt.subplots(figsize=(width, 4.8))
    ax.imshow(rgb)
    ax.set_axis_off()
    ax.set_title("\n".join(textwrap.wrap(title, int(10.5 * width))), fontsize=10)
    fig.tight_layout()
    fig.savefig(str(path), dpi=100)
    plt.close(fig)
    return rgb


def _pose_robot(sim: RobotSim, q) -> None:
    for j, a in zip(sim.joint_indices, q):
        sim.p.resetJointState(sim.body, j, float(a), 0.0, physicsClientId=sim.cid)


def _floor(sim: RobotSim, z: float) -> None:
    vis = sim.p.createVisualShape(sim.p.GEOM_BOX, halfExtents=[0.5, 0.6, 0.002], rgbaColor=[0.75, 0.75, 0.7, 1],
                                  physicsClientId=sim.cid)
    sim.p.createMultiBody(0.0, -1, vis, [0.45, 0.0, z - 0.002], physicsClientId=sim.cid)


# ----------------------------------------------------------------------------------------
def _clap_executed(sim, task, box, demos, dur, n_claps, contact_per_clap, t_push, nominal) -> dict:
    """The clapping reproduction with the other hand's *executed* rotation in its frame
    (3.17)/(3.19) (``reproduce_bimanual(rotation="executed")``), the arms' redundant joints
    holding the demonstrated hand orientations (``posture="orientation"``): the clap, how far
    the hands went from the demonstrations (their mean path at the same time), the push; the same
    with the null space on the demonstrated joint posture (``with_posture_null_space``: the loop
    read literally, unstable); the coupling's loop gain (``H.coupling_loop_gain``) along the
    nominal run in the three cases (max over the run)."""
    from ..tasks.humanoid_control import SimulationError
    xm = np.mean([d.x for d in demos], 0)
    spread = float(max(np.linalg.norm(d.x - xm, axis=-1).max() for d in demos))

    def measure(run):
        dist = np.linalg.norm(run.x[:, 0] - run.x[:, 1], axis=-1)
        win = np.minimum((run.t / dur * n_claps).astype(int), n_claps - 1)
        claps = [float(dist[win == i].min()) for i in range(n_claps)]
        i = np.minimum(np.round(run.t / H.DT_SAMPLE).astype(int), len(xm) - 1)
        dev = float(np.linalg.norm(run.x - xm[i], axis=-1).max())
        return dict(hand_distance_at_clap_m=float(np.mean(claps)),
                    clap_distance_error_m=float(np.max(np.abs(np.array(claps) - contact_per_clap))),
                    tracking_rms_m=run.tracking_rms(), max_deviation_from_demonstrations_m=dev,
                    demonstrations_max_deviation_from_their_mean_m=spread, diverged=bool(dev > 5 * spread))

    out = {}
    for posture in ("orientation", "demonstrated"):
        try:
            run = H.reproduce_bimanual(sim, task, box, rotation="executed", posture=posture)
        except SimulationError as err:
            out[posture] = dict(failed=str(err), diverged=True)
            continue
        out[posture] = measure(run)
        if posture == "orientation":
            R_demo = H.demonstrated_schedule(demos, run.t)[0]
            err = np.einsum("tkij,tkil->tkjl", R_demo, run.R)                  # R_demo^T R
            ang = np.degrees(np.arccos(np.clip(0.5 * (np.trace(err, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)))
            out[posture]["hand_rotation_error_max_deg"] = float(ang.max())
            try:
                pushed = H.reproduce_bimanual(sim, task, box, rotation="executed", posture=posture,
                                              pushes=[("LHand", [0.0, PUSH_FORCE, 0.0], t_push, t_push + PUSH_DURATION)])
                rel = (pushed.x[:, 0] - pushed.x[:, 1]) - (run.x[:, 0] - run.x[:, 1])
                k_rec = min(int(round((t_push + PUSH_DURATION + 0.5) / sim.dt)), len(rel) - 1)
                out[posture].update(
                    push_peak_deviation_m=float(np.linalg.norm(pushed.x[:, 1] - run.x[:, 1], axis=-1).max()),
                    push_relative_recovery_m=float(np.linalg.norm(rel[k_rec])),
                    push_relative_recovery_1s_m=float(np.linalg.norm(rel[min(k_rec + 500, len(rel) - 1)])))
            except SimulationError as err:
                out[posture]["push_failed"] = str(err)
    gain = H.coupling_loop_gain(sim, task, nominal, box)
    return dict(out["orientation"], posture="orientation", with_posture_null_space=out["demonstrated"],
                loop_gain_max={k: float(gain[k].max()) for k in ("fixed_rotation", "executed_posture",
                                                                 "executed_orientation")},
                rotation_per_position_deg_per_cm=float(gain["rotation_per_position_deg_per_cm"].max()))


def _clapping(out: Path, cfg: dict, random_state: int) -> tuple:
    sim = RobotSim("coman", random_state=random_state, collision=False)    # nothing touches the robot
    rng = np.random.default_rng(random_state)
    dur = cfg["clap_duration"]
    n = int(round(dur / sim.dt))
    n_claps = cfg["claps"]
    teach = [H.clapping_teacher(rng, dur, n_claps=n_claps) for _ in range(cfg["clap_demos"])]
    boxes = [H.random_box_path(rng, n + 1) for _ in teach]
    demos = H.record_bimanual_demos(sim, [a for a, _ in teach], dur, boxes)
    task = H.BimanualTask(H.learn_bimanual(demos, 4, kP=400.0), dur, demos)
    box = H.s_path(n)
    nominal = H.reproduce_bimanual(sim, task, box)
    t_push = 0.45 * dur
    pushed = H.reproduce_bimanual(sim, task, box, pushes=[("LHand", [0.0, PUSH_FORCE, 0.0], t_push,
                                                           t_push + PUSH_DURATION)])
    # clap instants: the minimum of the hand distance within each clap's time window
    # ([i, i + 1] dur / n_claps), in the reproduction and in every demonstration
    dist = np.linalg.norm(nominal.x[:, 0] - nominal.x[:, 1], axis=-1)
    win = np.minimum((nominal.t / dur * n_claps).astype(int), n_claps - 1)
    is_min = [int(np.flatnonzero(win == i)[np.argmin(dist[win == i])]) for i in range(n_claps)]
    demo_contact = []
    for d in demos:
        dd = np.linalg.norm(d.x[:, 0] - d.x[:, 1], axis=-1)
        w = np.minimum((d.t / dur * n_claps).astype(int), n_claps - 1)
        demo_contact.append([float(dd[w == i].min()) for i in range(n_claps)])
    contact_per_clap = np.mean(demo_contact, 0)
    contact = float(contact_per_clap.mean())
    imp = H.importance_along(task, nominal, box, every=20)              # (T', 2, P)
    rel = (pushed.x[:, 0] - pushed.x[:, 1]) - (nominal.x[:, 0] - nominal.x[:, 1])
    k_rec = int(round((t_push + PUSH_DURATION + 0.5) / sim.dt))
    m = dict(
        hand_distance_at_clap_m=float(np.mean(dist[is_min])),
        demonstrated_contact_distance_m=contact,
        clap_distance_error_m=float(np.max(np.abs(dist[is_min] - contact_per_clap))),
        demonstrated_contact_distance_per_clap_m=contact_per_clap.tolist(),
        n_claps=len(is_min), clap_distances_m=[float(v) for v in dist[is_min]],
        demonstrated_contact_distances_m=demo_contact,
        other_hand_importance_mean=float(imp[..., 2].mean()),
        torso_importance_mean=float(imp[..., 0].mean()),
        box_importance_max=float(imp[..., 1].max()),
        push_force_N=PUSH_FORCE, push_duration_s=PUSH_DURATION, push_start_s=t_push,
        push_peak_deviation_m=float(np.linalg.norm(pushed.x[:, 1] - nominal.x[:, 1], axis=-1).max()),
        push_other_hand_deviation_m=float(np.linalg.norm(pushed.x[:, 0] - nominal.x[:, 0], axis=-1).max()),
        push_relative_recovery_m=float(np.linalg.norm(rel[min(k_rec, len(rel) - 1)])),
        tracking_rms_m=nominal.tracking_rms(),
        other_hand_rotation="demonstrated",
        executed_rotation=_clap_executed(sim, task, box, demos, dur, n_claps, contact_per_clap, t_push, nominal),
    )
    _plot_clapping(out, demos, nominal, pushed, box, imp, t_push, is_min)
    _pose_robot(sim, nominal.q[is_min[0]])
    sim.set_object_pose("box", box[is_min[0]])
    snapshot(sim, out / "snapshot_clapping.png", f"Clapping (Fig. 3.10): the clap, t = {nominal.t[is_min[0]]:.2f} s")
    sim.close()
    return m, nominal


PHASES = ("box_right", "box_middle", "box_left")
HANDS = ("right_hand", "left_hand")
FRAME_KEYS = ("torso", "box", "other_hand")        # H.FRAME_NAMES order


def _tracking_importance(systems, path, run, every: int = 20) -> tuple:
    """Frame importance of both hands along a tracking reproduction, by phase: the thesis's
    humanoid-figure measure (:func:`~torch_tpgmm.tasks.humanoid.output_importance`) and (4.7)-(4.9)
    (``TPGMM.frame_importance``): two dicts ``{phase: {hand: {frame: mean}}}`` and the time series
    (T', 2, 3) of the first."""
    idx = np.arange(0, len(run.t), every)
    ph = H.tracking_phases(path[idx])
    series = {"output": [], "conditional": []}
    for h, s in enumerate(systems):
        fr = H.tracking_frames(path[idx], None, run.x[idx, 1 - h], run.frame_rotation[idx, 1 - h])
        series["output"].append(H.output_importance(s.model, path[idx], fr, [0, 1, 2], [3, 4, 5]))
        with torch.no_grad():
            series["conditional"].append(s.model.frame_importance(torch.as_tensor(path[idx]), fr, [0, 1, 2],
                                                                  [3, 4, 5]).numpy())
    out = {}
    for kind, v in series.items():
        v = np.stack(v, 1)                                                    # (T', 2, 3)
        out[kind] = {p: {HANDS[h]: {f: float(v[ph == k, h, j].mean()) for j, f in enumerate(FRAME_KEYS)}
                         for h in range(2)} for k, p in enumerate(PHASES) if np.any(ph == k)}
    return out["output"], out["conditional"], np.stack(series["output"], 1), run.t[idx]


def _thesis_tracking_pattern(imp: dict) -> list:
    """The thesis's reading of Figs. 3.12-3.13 (3.3.1.3) as claims on ``imp`` (by phase), each with
    ``held`` and the numbers it compares. "Most important": the largest of the three; "relevant" /
    "important": at least the uniform share 1/3, "not relevant": below it."""
    share = 1.0 / len(FRAME_KEYS)

    def top(phase, hand):
        d = imp[phase][hand]
        return max(d, key=d.get)

    claims = []
    for phase, pointing, resting in (("box_right", "right_hand", "left_hand"), ("box_left", "left_hand", "right_hand")):
        if phase not in imp:
            continue
        claims.append(dict(claim=f"{phase}: the object (box) frame is the most important for the pointing hand "
                                 f"({pointing})", held=top(phase, pointing) == "box", numbers=imp[phase][pointing]))
        claims.append(dict(claim=f"{phase}: the robot (torso) frame is the most important for the resting hand "
                                 f"({resting})", held=top(phase, resting) == "torso", numbers=imp[phase][resting]))
        claims.append(dict(claim=f"{phase}: the other hand's frame is not relevant for either hand (below 1/3)",
                           held=all(imp[phase][h]["other_hand"] < share for h in HANDS),
                           numbers={h: imp[phase][h]["other_hand"] for h in HANDS}))
    if "box_middle" in imp:
        mid = imp["box_middle"]
        claims.append(dict(claim="box_middle: the box frame and the other hand's frame are both important for each "
                                 "hand (each at least 1/3)",
                           held=all(mid[h]["box"] >= share and mid[h]["other_hand"] >= share for h in HANDS),
                           numbers=mid))
    return claims


def _tracking(out: Path, cfg: dict, random_state: int) -> tuple:
    sim = RobotSim("coman", random_state=random_state, collision=False)    # nothing touches the robot
    rng = np.random.default_rng(random_state + 1)
    demo_box = H.tracking_demo_box(rng, n_visits=cfg["track_visits"])
    systems, demo = H.learn_tracking(sim, demo_box, random_state=random_state)
    n = int(round(cfg["track_duration"] / sim.dt))
    path = H.s_path(n, y_start=-0.28, y_end=0.28, x0=0.46, amplitude=0.04)
    run = H.reproduce_tracking(sim, systems, path)
    rule = H.tracking_rule(path)
    point = H.pointing_targets(path)
    rest = H.rest_hands(sim.robot)

    def selection(x):
        used = np.linalg.norm(x - point[: len(x)], axis=-1) < np.linalg.norm(x - rest, axis=-1)
        return used, float(np.mean(np.all(used == rule[: len(x)], -1)))
    used, accuracy = selection(run.x)
    err = np.linalg.norm(run.x - point, axis=-1)
    qdd = np.abs(run.joint_acceleration)
    late = run.t >= 0.2
    switch = np.flatnonzero(np.any(np.diff(rule.astype(int), axis=0) != 0, axis=1))
    near = np.zeros(len(run.t), bool)
    for k in switch:
        near[max(0, k - 500):k + 500] = True
    # diagnostic: the attractors with each hand's other-hand frame at the demonstrated rule's other hand
    teacher = H.tracking_teacher(sim.robot, path, sim.dt)
    idx = np.arange(0, n, 10)
    att = []
    for h, s in enumerate(systems):
        fr = H.tracking_frames(path[idx], None, teacher[idx, 1 - h], None)
        with torch.no_grad():
            att.append(s.model.regress(torch.as_tensor(path[idx]), fr, [0, 1, 2], [3, 4, 5])[0].numpy())
    used_ol = (np.linalg.norm(np.stack(att, 1) - point[idx], axis=-1) < np.linalg.norm(np.stack(att, 1) - rest, axis=-1))
    imp, imp_cond, imp_series, t_imp = _tracking_importance(systems, path, run)
    pattern = _thesis_tracking_pattern(imp)
    # the same skill with the other hand's executed rotation in its frame (3.17)/(3.19), learned and reproduced so
    systems_r, _ = H.learn_tracking(sim, demo_box, random_state=random_state, rotation=True)
    run_r = H.reproduce_tracking(sim, systems_r, path, rotation="executed")
    m = dict(
        hand_selection_accuracy=accuracy,
        hand_selection_accuracy_per_hand=np.mean(used == rule, 0).tolist(),
        hand_selection_accuracy_open_loop=float(np.mean(np.all(used_ol == rule[idx], -1))),
        pointing_error_m=float(np.sqrt(np.mean(err[rule] ** 2))),
        pointing_error_median_m=float(np.median(err[rule])),
        max_joint_acceleration=float(qdd[late].max()),
        max_joint_acceleration_switching=float(qdd[late & near].max()) if np.any(late & near) else 0.0,
        tracking_rms_m=run.tracking_rms(),
        n_frames=int(systems[0].model.n_frames),
        frames=list(FRAME_KEYS),
        n_components=int(systems[0].model.n_components),
        em_init="kbins (TPGMM.fit default)",
        em_iterations=[int(s.model.n_iter_) for s in systems],
        component_box_y_m=[s.model.means[0, :, 1].detach().numpy().round(4).tolist() for s in systems],
        importance_by_phase=imp,
        importance_measure="Fig. 3.10 caption: |Sigma^-1| ratio of the frames' output covariances (GMR-weighted)",
        importance_by_phase_conditional=imp_cond,
        thesis_pattern=pattern,
        thesis_pattern_held=all(c["held"] for c in pattern),
        executed_rotation=dict(hand_selection_accuracy=selection(run_r.x)[1], tracking_rms_m=run_r.tracking_rms(),
                               note="other-hand frame with the other hand's rotation (3.17)/(3.19), learned from the "
                                    "demonstrated and reproduced with the executed rotations"),
    )
    _plot_tracking(out, systems, demo, run, path, used, rule, imp_series, t_imp)
    k = len(run.t) // 2
    _pose_robot(sim, run.q[k])
    sim.set_object_pose("box", path[k])
    snapshot(sim, out / "snapshot_tracking.png", f"Box tracking (Fig. 3.13): the box in the middle band, "
             f"t = {run.t[k]:.1f} s", target=(0.25, 0.0, -0.2), yaw=50.0)
    sim.close()
    return m, run


def _sweeping(out: Path, cfg: dict, random_state: int) -> tuple:
    sim = RobotSim("coman", random_state=random_state, collision=False)    # the robot touches nothing; the broom touches the floor
    rng = np.random.default_rng(random_state + 1)
    dur = cfg["sweep_duration"]
    n = int(round(dur / sim.dt))
    floor = (add_floor(sim, H.FLOOR_Z), H.FLOOR_Z)
    broom = H.sweeping_broom()
    teachers = [H.sweeping_teacher(rng, dur) for _ in range(cfg["sweep_demos"])]
    boxes = [H.random_box_path(rng, n + 1) for _ in teachers]
    demos, demo_floor = H.record_sweeping_demos(sim, teachers, dur, boxes, broom, floor)
    task = H.BimanualTask(H.learn_bimanual(demos, 6, model_options=dict(reg_covar=1e-6)), dur, demos)
    box = H.s_path(n)
    run = H.reproduce_bimanual(sim, task, box, broom=broom, floor=floor)
    imp = H.importance_along(task, run, box, every=20, per_dimension=True)   # (T', 2, P, 3)
    mean = imp.mean((0, 1))                                                  # (P, 3)
    height, pen, force = run.broom_floor.T                                   # read from PyBullet at every step
    m = dict(
        broom_floor_contact_fraction=float(np.mean(height <= CONTACT_HEIGHT)),
        broom_penetration_max_m=float(pen.max()),
        broom_head_height_mean_m=float(height.mean()),
        broom_head_height_max_m=float(height.max()),
        broom_contact_points_fraction=float(np.mean(force > 0)),
        broom_normal_force_mean_N=float(force.mean()),
        demo_broom_floor_contact_fraction=[float(np.mean(r[:, 0] <= CONTACT_HEIGHT)) for r in demo_floor],
        demo_broom_penetration_max_m=float(max(r[:, 1].max() for r in demo_floor)),
        vertical_std_m=float(height.std()),
        robot_frame_importance_vertical=float(mean[0, 2]),
        robot_frame_importance_horizontal=float(mean[0, :2].max()),
        other_hand_importance_horizontal=float(mean[2, :2].min()),
        other_hand_importance_vertical=float(mean[2, 2]),
        box_importance_max=float(imp[:, :, 1].max()),
        importance_per_direction={f: dict(zip(("x", "y", "z"), map(float, mean[j])))
                                  for j, f in enumerate(("torso", "box", "other_hand"))},
        tracking_rms_m=run.tracking_rms(),
        real_time_factor=float(dur / max(1e-9, run.timing["control_s"] + run.timing["record_and_step_s"])),
    )
    _plot_sweeping(out, run, imp)
    k = len(run.t) // 2
    _pose_robot(sim, run.q[k])
    sim.set_object_pose("box", box[k])
    still = Broom.attach(sim, broom, *floor)              # the broom in the hands at that instant (picture)
    snapshot(sim, out / "snapshot_sweeping.png", title=f"Sweeping the floor (Fig. 3.14), t = {run.t[k]:.1f} s",
             target=(0.3, -0.1, -0.35), distance=1.7, yaw=50.0, pitch=-20.0, exclude=(floor[0],))
    still.detach(sim)
    sim.close()
    return m, run


# ----------------------------------------------------------------------------------------
def _plot_clapping(out, demos, nominal, pushed, box, imp, t_push, claps):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    for d in demos:
        for h, c in ((0, "tab:red"), (1, "tab:blue")):
            ax[0, 0].plot(d.x[:, h, 1], d.x[:, h, 2], color=c, alpha=0.25, lw=0.8)
    for h, (c, name) in enumerate((("tab:red", "right hand"), ("tab:blue", "left hand"))):
        ax[0, 0].plot(nominal.x[:, h, 1], nominal.x[:, h, 2], color=c, lw=2, label=f"{name} (reproduction)")
        ax[0, 1].plot(nominal.x[:, h, 0], nominal.x[:, h, 1], color=c, lw=2, label=name)
    ax[0, 1].plot(box[:, 0], box[:, 1], "k--", label="box (new S-path)")
    ax[0, 0].set(xlabel="y (m, robot's left +)", ylabel="z (m)", title="Clapping: hand trails, front view "
                 "(thin: demonstrations)")
    ax[0, 1].set(xlabel="x (m, forward)", ylabel="y (m)", title="Top view: hands and the box")
    ax[0, 0].legend(fontsize=7)
    ax[0, 1].legend(fontsize=7)
    ti = nominal.t[::20][: imp.shape[0]]
    for j, (name, c) in enumerate(zip(H.FRAME_NAMES, ("tab:green", "tab:orange", "tab:purple"))):
        ax[1, 0].plot(ti, imp[:, 0, j], color=c, label=f"{name} (right hand)")
        ax[1, 0].plot(ti, imp[:, 1, j], color=c, ls=":", label=f"{name} (left hand)")
    ax[1, 0].set(xlabel="t (s)", ylabel="importance (4.7)", title="Frame importance along the reproduction")
    ax[1, 0].legend(fontsize=7)
    dn = np.linalg.norm(nominal.x[:, 0] - nominal.x[:, 1], axis=-1)
    dp = np.linalg.norm(pushed.x[:, 0] - pushed.x[:, 1], axis=-1)
    ax[1, 1].plot(nominal.t, dn, label="hand distance, no push")
    ax[1, 1].plot(pushed.t, dp, label="hand distance, pushed")
    ax[1, 1].plot(pushed.t, np.linalg.norm(pushed.x[:, 1] - nominal.x[:, 1], axis=-1), label="pushed (left) hand deviation")
    ax[1, 1].plot(pushed.t, np.linalg.norm(pushed.x[:, 0] - nominal.x[:, 0], axis=-1), label="right hand deviation")
    ax[1, 1].axvspan(t_push, t_push + PUSH_DURATION, color="0.85", label=f"{PUSH_FORCE:.0f} N push")
    ax[1, 1].plot(nominal.t[claps], dn[claps], "kv", label="clap instants")
    ax[1, 1].set(xlabel="t (s)", ylabel="distance (m)", title="Push on the left hand (Fig. 3.11, fixed base)")
    ax[1, 1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "clapping.png", dpi=90)
    plt.close(fig)


def _plot_tracking(out, systems, demo, run, path, used, rule, imp, t_imp):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    ax = ax.ravel()
    ax[0].plot(demo.b[:, 0, 0], demo.b[:, 0, 1], color="0.6", lw=0.8, label="box, demonstration")
    ax[0].plot(path[:, 0], path[:, 1], "k--", label="box, reproduction (S-path)")
    tt = np.linspace(0, 2 * np.pi, 100)
    for h, (ls, hand) in enumerate((("-", "right"), (":", "left"))):
        model = systems[h].model
        mu = model.means[0].detach().numpy()
        cov = model.covariances[0].detach().numpy()
        for k, c in enumerate(("tab:red", "tab:green", "tab:blue")):
            w, V = np.linalg.eigh(cov[k, :2, :2])
            ell = mu[k, :2, None] + 2 * V @ (np.sqrt(w)[:, None] * np.stack([np.cos(tt), np.sin(tt)]))
            ax[0].plot(ell[0], ell[1], color=c, ls=ls, label=f"{hand} hand, Gaussian {k + 1} (2 sd)")
    ax[0].set(xlabel="box x (m, forward)", ylabel="box y (m, robot's left +)",
              title="Activation regions of the box position (Fig. 3.12)")
    ax[0].legend(fontsize=6, ncol=2)
    for h, (c, name) in enumerate((("tab:red", "right"), ("tab:blue", "left"))):
        sd = np.sqrt(run.covariance[:, h, 1, 1])
        ax[1].fill_between(path[:, 1], run.attractor[:, h, 1] - 2 * sd, run.attractor[:, h, 1] + 2 * sd, color=c,
                           alpha=0.25, label=f"{name} hand: TP-GMR attractor, mean +- 2 sd")
        ax[1].plot(path[:, 1], run.x[:, h, 1], color=c, lw=1.5, label=f"{name} hand executed")
    ax[1].axvspan(-0.1, 0.1, color="0.9", label="middle band (both hands)")
    ax[1].set(xlabel="box y (m)", ylabel="hand y (m)", title="Attractor given the box (Fig. 3.13)")
    ax[1].legend(fontsize=7)
    ax[2].plot(run.t, used[:, 0] + 0.02, "tab:red", label="right hand in use")
    ax[2].plot(run.t, used[:, 1] - 0.02, "tab:blue", label="left hand in use")
    ax[2].plot(run.t, rule[:, 0] + 0.04, "tab:red", ls=":", label="rule: right")
    ax[2].plot(run.t, rule[:, 1] - 0.04, "tab:blue", ls=":", label="rule: left")
    ax[2].set(xlabel="t (s)", ylabel="in use (0 / 1)", title="Hand selection vs the demonstrated rule")
    ax[2].legend(fontsize=7)
    for j, (fname, c) in enumerate(zip(H.FRAME_NAMES, ("tab:green", "tab:orange", "tab:purple"))):
        ax[3].plot(t_imp, imp[:, 0, j], color=c, label=f"{fname} (right hand)")
        ax[3].plot(t_imp, imp[:, 1, j], color=c, ls=":", label=f"{fname} (left hand)")
    ax[3].set(xlabel="t (s)", ylabel="importance (Fig. 3.10 measure)", ylim=(-0.02, 1.02),
              title="Frame importance along the reproduction (box: right -> left)")
    ax[3].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "tracking.png", dpi=90)
    plt.close(fig)


def _plot_sweeping(out, run, imp):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.8))
    ti = run.t[::20][: imp.shape[0]]
    for d, name in enumerate(("x (forward)", "y (lateral)", "z (vertical)")):
        for j, (fname, c) in enumerate(zip(H.FRAME_NAMES, ("tab:green", "tab:orange", "tab:purple"))):
            ax[d].plot(ti, imp[:, 0, j, d], color=c, label=f"{fname}")
        ax[d].set(xlabel="t (s)", ylabel="importance (4.7), 1-D marginal", title=f"Right hand, direction {name}",
                  ylim=(-0.02, 1.02))
        ax[d].legend(fontsize=7)
    h, _, f = run.broom_floor.T
    ax[3].plot(run.t, 1e3 * h, color="tab:brown", label="broom head: lowest point above the floor")
    ax[3].axhline(1e3 * CONTACT_HEIGHT, color="k", ls=":", lw=0.8, label=f"contact threshold {1e3 * CONTACT_HEIGHT:.0f} mm")
    ax[3].axhline(0.0, color="0.5", lw=0.8)
    ax[3].set(xlabel="t (s)", ylabel="height above the floor (mm)", title="Broom head on the floor (PyBullet)")
    tw = ax[3].twinx()
    tw.plot(run.t, f, color="tab:blue", lw=0.6, alpha=0.6, label="contact normal force")
    tw.set_ylabel("normal force (N)")
    lines = ax[3].get_legend_handles_labels()
    lines2 = tw.get_legend_handles_labels()
    ax[3].legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=7, loc="center right")
    fig.suptitle("Sweeping the floor (Fig. 3.14): frame importance per direction and the broom's contact")
    fig.tight_layout()
    fig.savefig(out / "sweeping.png", dpi=90)
    plt.close(fig)


# ----------------------------------------------------------------------------------------
_SKILL_FUNCTIONS = {"clapping": _clapping, "tracking": _tracking, "sweeping": _sweeping}


def _config(quick: bool) -> dict:
    if quick:
        return dict(clap_demos=4, clap_duration=3.0, claps=1, track_visits=6, track_duration=6.0, sweep_demos=4,
                    sweep_duration=3.0)
    return dict(clap_demos=5, clap_duration=4.0, claps=1, track_visits=6, track_duration=10.0, sweep_demos=5,
                sweep_duration=4.0)


def evaluate_skill(job: dict) -> dict:
    """One skill of the experiment (a :func:`~torch_tpgmm.experiments.parallel.pool_map` job): record
    its demonstrations, learn it, reproduce it, write its figure and snapshot into ``job["out"]``.

    The skill builds its own PyBullet world (``RobotSim(random_state=job["random_state"])``) and its
    own NumPy generators from ``job["random_state"]``, so its numbers do not depend on the process it
    runs in or on what ran before it there. Sets torch to one thread.

    Parameters
    ----------
    job : dict
        ``skill`` (one of :data:`SKILLS`), ``out`` (the output folder, str or path-like, existing),
        ``config`` (the settings of :func:`run`: demonstrations, durations, visits) and
        ``random_state`` (int).

    Returns
    -------
    dict
        ``skill``; ``metrics`` (the skill's entry of ``metrics.json``); ``hand_tracking_sq_m2``,
        numpy.ndarray (T * 2,): squared distances between the executed hands and their impedance
        attractors over the skill's unpushed reproduction (the terms of ``tracking_rms_m``);
        ``seconds`` (wall time of the skill in its process).

    Raises
    ------
    ValueError
        If ``job["skill"]`` is not one of :data:`SKILLS`.
    """
    skill = job["skill"]
    if skill not in _SKILL_FUNCTIONS:
        raise ValueError(f"job: skill must be one of {SKILLS}, got {skill!r}")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    m, r = _SKILL_FUNCTIONS[skill](Path(job["out"]), dict(job["config"]), int(job["random_state"]))
    sq = np.linalg.norm(r.x - r.x_ref, axis=-1).ravel() ** 2
    return dict(skill=skill, metrics=m, hand_tracking_sq_m2=sq, seconds=time.perf_counter() - t0)


def run(out="results/humanoid", quick: bool = False, random_state: int = 0, workers: int = 1,
        backend: str = "process", skills: Sequence[str] | None = None) -> dict:
    """Run the three skills (or ``skills``); write figures, snapshots and ``metrics.json`` into ``out``.

    The skills (:data:`SKILLS`) are independent jobs (:func:`evaluate_skill`), run one after the
    other or in ``workers`` parallel workers; ``metrics.json`` is the same either way apart from
    the measured times (``timing``, ``sweeping.real_time_factor``). Sets torch to one thread (``torch.set_num_threads(1)``) for the run.

    Parameters
    ----------
    out : str or path-like, default "results/humanoid"
        Output folder (created if missing).
    quick : bool, default False
        Fewer, shorter demonstrations and reproductions (4 demonstrations of 3 s for clapping and
        sweeping, 6 s of tracking, instead of 5 of 4 s and 10 s).
    random_state : int, default 0
        Seed of the simulations and of the demonstrations' random variations (``config.seed`` in
        ``metrics.json``; ``--seed`` on the command line).
    workers : int, default 1
        Parallel workers, one skill per job; ``1`` runs the skills in this process. With 2 workers
        the wall time is about that of the longest skill (clapping) plus the workers' start-up.
    backend : {"process", "ray"}, default "process"
        Where the workers run (:func:`~torch_tpgmm.experiments.parallel.pool_map`): spawned local
        processes, or Ray tasks (``pip install "torch_tpgmm[ray]"``).
    skills : sequence of str, optional
        The skills run, a subset of :data:`SKILLS` (run and written in that order); all if None.
        A skill's numbers do not depend on which others run.

    Returns
    -------
    dict
        The metrics written to ``metrics.json`` (the contract of the module docstring), with
        ``"config"``: the settings, ``quick``, ``seed``, ``control_rate_hz`` and ``fixed_base``.

    Raises
    ------
    ValueError
        If ``random_state`` is not an int, ``workers`` is not a positive int, ``backend`` is not
        one of :data:`~torch_tpgmm.experiments.parallel.BACKENDS` (or Ray is not installed for
        ``"ray"``), or ``skills`` is empty or names a skill not in :data:`SKILLS`.
    """
    if isinstance(random_state, bool) or not isinstance(random_state, (int, np.integer)):
        raise ValueError(f"random_state: expected an int, got {random_state!r}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers: expected a positive int, got {workers!r}")
    check_backend(backend)
    names = SKILLS if skills is None else tuple(skills)
    if not names or any(n not in SKILLS for n in names):
        raise ValueError(f"skills: expected a non-empty subset of {SKILLS}, got {skills!r}")
    names = tuple(n for n in SKILLS if n in names)
    random_state, workers = int(random_state), int(workers)
    t_run = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    cfg = _config(quick)
    jobs = [dict(skill=name, out=str(out.resolve()), config=cfg, random_state=random_state) for name in names]
    results = pool_map(evaluate_skill, jobs, workers, backend)
    metrics = {r["skill"]: r["metrics"] for r in results}
    timing = {f"{r['skill']}_s": r["seconds"] for r in results}
    err2 = np.concatenate([r["hand_tracking_sq_m2"] for r in results])
    metrics["tracking_rms_m"] = float(np.sqrt(err2.mean()))
    metrics["timing"] = dict(timing, wall_s=time.perf_counter() - t_run, workers=workers, backend=backend)
    metrics["config"] = dict(cfg, quick=quick, seed=random_state, control_rate_hz=1000, fixed_base=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def main(argv=None) -> int:
    """The command line: :func:`run` with ``--out``, ``--quick``, ``--seed`` (its ``random_state``),
    ``--workers``, ``--backend``, ``--skills``; prints the metrics as JSON.

    Parameters
    ----------
    argv : sequence of str, optional
        Command-line arguments (``sys.argv[1:]`` if None).

    Returns
    -------
    int
        The exit status, 0.
    """
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/humanoid")
    ap.add_argument("--quick", action="store_true", help="fewer, shorter demonstrations and reproductions")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulations and demonstrations (random_state)")
    ap.add_argument("--workers", type=int, default=1,
                    help="parallel workers, one skill each (results do not depend on it, timings do)")
    ap.add_argument("--backend", choices=BACKENDS, default="process",
                    help="where the workers run: local processes, or Ray tasks (pip install 'torch_tpgmm[ray]')")
    ap.add_argument("--skills", nargs="+", choices=SKILLS, default=None, help="the skills run (default: all three)")
    a = ap.parse_args(argv)
    m = run(a.out, quick=a.quick, random_state=a.seed, workers=max(1, a.workers), backend=a.backend, skills=a.skills)
    print(json.dumps({k: v for k, v in m.items() if k != "config"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
