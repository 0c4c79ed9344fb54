"""The humanoid's bimanual skills of thesis 3.3 on the simulated COMAN (fixed-base upper body).

Three skills, each learned from scripted demonstrations recorded in PyBullet through the
forward kinematics of the joint states (``RobotSim.record_demonstration``: the teacher's
hands drag the gravity-compensated arms), and reproduced by DS-GMR at 1 kHz
(:mod:`torch_tpgmm.tasks.humanoid_control`). Every arm has the thesis's candidate frames: the
upper torso (robot frame), a box (object frame) and the other hand, ``A = blockdiag(I, R_other)``,
``b = (0, x_other)`` (3.16)-(3.19).

* **clapping** (Figs. 3.10-3.11): time-driven, P = 3, K = 4; 5 demonstrations with different
  clapping centres and human-like wiggles, a box moving along its own S-shaped path; a push
  (30 N for 0.2 s on one hand) during the reproduction. The model is the upper body on a
  *fixed base* (no legs, no balance: the push only moves the arm). The other-hand frame is
  learned with the demonstrated rotations; in reproduction it takes the other hand's executed
  position and its demonstrated rotation at that step (:func:`reproduce_bimanual`).
* **tracking** (Figs. 3.12-3.13): time-invariant, the input is the box position ``o``
  (3-D), K = 3, P = 3 per arm (:func:`tracking_frames`), one continuous demonstration: the box
  visits the robot's right, the middle and its left in random order; the right hand points at
  the box when it is on the right or in the middle band, the left hand when it is on the left
  or in the middle band; an unused hand goes back to its rest pose. "Pointing": the hand stops
  at a fixed offset in front of the box, or at its side when both hands point
  (:func:`pointing_targets`). EM as :class:`TPGMM` does by default.
* **sweeping** (Fig. 3.14): time-driven, P = 3, K = 6; both hands hold a broom (one PyBullet
  body pinned to both hands by point-to-point constraints) whose head is on the floor under the
  standing robot (:data:`FLOOR_Z`, friction, soft contact), in the demonstrations and in the
  reproduction; the teacher sweeps lateral strokes at several places in front of the robot,
  pressing the broom down. Frame importance per output direction (4.7) on the one-dimensional
  marginals.

Coordinates: the robot (torso) frame, x forward, y to the robot's left, z up (m). The
robot's right is ``y < 0``. Hand order everywhere: (right, left) = ``robot.end_links``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..dynamics.bimanual import BimanualSystem
from ..dynamics.spring_damper import SpringDamperSystem, demonstration_attractors
from ..mixtures.frames import Frames
from ..mixtures.tpgmm import TPGMM
from ..sim.harness import RobotSim
from .humanoid_control import BimanualController, Broom, BroomSpec, HumanoidRun, StepTPGMR, arm_dofs
from ..core.validation import numpy_rng

__all__ = ["FRAME_NAMES", "Q_READY", "Q_REST", "BOX_WORKSPACE", "s_path", "check_box_path", "random_box_path",
           "clapping_teacher", "record_bimanual_demos", "learn_bimanual", "bimanual_frames", "reproduce_bimanual",
           "start_posture", "importance_along", "pointing_targets", "tracking_rule", "tracking_demo_box",
           "learn_tracking", "reproduce_tracking", "sweeping_teacher", "BimanualTask", "DT_SAMPLE",
           "FLOOR_Z", "POINT_OFFSET", "TRACK_ZONES", "TRACKING_REG_COVAR", "tracking_phases", "output_importance", "SWEEP_GRIPS", "sweeping_broom", "record_sweeping_demos", "demonstrated_schedule",
           "ROTATION_MODES", "POSTURE_MODES", "coupling_loop_gain"]

#: candidate frames of each hand in the time-driven skills (the other hand is last)
FRAME_NAMES = ("torso", "box", "other hand")
#: arms forward, elbows bent (right arm, left arm); (n,) in ``robot.joint_names`` order
Q_READY = np.array([-0.5, -0.1, 0.5, -1.4, -0.5, 0.1, -0.5, -1.4])
#: arms down by the sides, slightly bent
Q_REST = np.array([-0.2, -0.2, 0.0, -1.2, -0.2, 0.2, 0.0, -1.2])
#: where a box may be for the reproductions (robot frame, m): [[x_lo, x_hi], [y_lo, y_hi], [z_lo, z_hi]]
BOX_WORKSPACE = np.array([[0.15, 0.8], [-0.6, 0.6], [-0.4, 0.4]])
DT_SAMPLE = 0.01        # demonstrations are sampled every 10 ms
#: the floor under the standing COMAN (robot frame, m): its soles with straight legs, from IIT's
#: leg and waist lengths (robots/make_urdfs.py ``COMAN_SOLE_Z``; the base is fixed, the legs are drawn)
FLOOR_Z = -0.68662052
#: the sweeping teacher's nominal grips (right hand, left hand) on the broom (robot frame, m)
SWEEP_GRIPS = ((0.27, -0.07, -0.05), (0.20, -0.02, 0.09))
#: pointing (tracking): a hand's offset from the box when it points alone, and the right and the
#: left hand's when both point (robot frame, m)
POINT_OFFSET = np.array([[-0.26, 0.0, -0.05], [-0.20, -0.10, 0.08], [-0.20, 0.10, 0.08]])
#: the tracking demonstration's box zones (robot frame y, m): the robot's right, the middle band, its left
TRACK_ZONES = np.array([[-0.30, -0.11], [-0.09, 0.09], [0.11, 0.30]])
#: the tracking models' covariance floor (the TP-GMM's ``reg_covar``, m^2, added to every local
#: covariance): (3.2 cm)^2. One demonstration gives covariances of 1-3 mm (the teacher's wiggle);
#: the product of two such frames (box and other hand, or torso and box) pins each component's
#: input marginal to 2 mm around a box position set by the *other hand's* position (3.2)-(3.3),
#: so a hand's GMR weights (3.8) switch only once the other hand has arrived (0.57 Mahalanobis
#: units per cm of the other hand, measured) and the coupled attractors wait for each other in the
#: middle band (closed-loop hand selection 0.83-0.96). With this floor the marginals are 1.5-3 cm
#: wide and the closed loop selects as the attractors alone do (docs/humanoid.md: the sweep over
#: ``reg_covar`` and seeds).
TRACKING_REG_COVAR = 1e-3


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u ** 2)


def s_path(n_steps: int, y_start: float = -0.35, y_end: float = 0.35, x0: float = 0.5, amplitude: float = 0.08,
           z: float = 0.05) -> np.ndarray:
    """An S-shaped box path from the robot's right (``y_start``) to its left: (n_steps, 3);
    ``y`` follows a minimum-jerk profile, ``x = x0 + amplitude sin(2 pi y-progress)``."""
    u = np.linspace(0.0, 1.0, n_steps)
    s = _smooth(u)
    return np.stack([x0 + amplitude * np.sin(2 * np.pi * s), y_start + (y_end - y_start) * s,
                     np.full(n_steps, z)], -1)


def check_box_path(box_path, name: str = "box_path") -> np.ndarray:
    """A finite (T, 3) path inside :data:`BOX_WORKSPACE`, else ValueError naming ``name``."""
    b = np.asarray(box_path, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 3 or b.shape[0] < 2:
        raise ValueError(f"{name}: expected (T, 3) positions, got shape {b.shape}")
    if not np.all(np.isfinite(b)):
        raise ValueError(f"{name}: contains NaN or Inf")
    out = (b < BOX_WORKSPACE[:, 0]) | (b > BOX_WORKSPACE[:, 1])
    if np.any(out):
        i, j = np.argwhere(out)[0]
        raise ValueError(f"{name}: step {i} ({b[i].round(3).tolist()}) is outside the reachable workspace "
                         f"{BOX_WORKSPACE.tolist()} (axis {'xyz'[j]})")
    return b


def random_box_path(random_state, n_steps: int, wobble: float = 0.05, wobble_hz: float = 2.0,
                    dt: float = 1e-3) -> tuple:
    """The box of a demonstration: its own S-shaped path between random points in front of the
    robot, turning about z (independent of the hands), shaken all along by ``wobble`` m sines
    per axis (frequencies ``wobble_hz`` times 0.8-1.25, random phases; samples every ``dt`` s):
    positions (T, 3), rotations (T, 3, 3).

    Why the shaking: the time-driven skills condition on time, and a box path that is smooth in
    time is, within one component's time window (0.5-1 s), nearly an affine function of time,
    so each demonstration adds about one point to the box frame's time-conditioned covariance.
    With 3-5 demonstrations that covariance has a spuriously tight direction (7 mm measured,
    tighter than the torso frame's horizontal 1-2 cm): the product then anchors the hands
    along it to a box that is elsewhere in the reproduction, and they drift (the sweeping
    broom lifted, a clapping reproduction diverged; docs/humanoid.md). Shaken a few times per
    component window, the box shows within every demonstration that it does not matter.

    ``random_state``: None, an int, a ``torch.Generator`` or a ``numpy.random.Generator``
    (:func:`~torch_tpgmm.core.validation.numpy_rng`; a NumPy generator is used as it is, so one
    stream can be threaded through several teachers)."""
    rng = numpy_rng(random_state)
    lo, hi = np.array([0.35, -0.4, -0.1]), np.array([0.65, 0.4, 0.2])
    a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
    u = np.linspace(0, 1, n_steps)
    s = _smooth(u)[:, None]
    perp = np.array([-(b - a)[1], (b - a)[0], 0.0])
    pos = a + (b - a) * s + 0.3 * perp * np.sin(2 * np.pi * u)[:, None]
    ang = rng.uniform(-np.pi, np.pi) + rng.uniform(-np.pi / 2, np.pi / 2) * s[:, 0]
    if wobble:
        freq, phase = wobble_hz * rng.uniform(0.8, 1.25, 3), rng.uniform(0.0, 2 * np.pi, 3)
        pos = pos + wobble * np.sin(2 * np.pi * freq * dt * np.arange(n_steps)[:, None] + phase)
    pos = np.clip(pos, BOX_WORKSPACE[:, 0] + 0.01, BOX_WORKSPACE[:, 1] - 0.01)
    c, sn = np.cos(ang), np.sin(ang)
    R = np.zeros((n_steps, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -sn, sn, c, 1.0
    return pos, R


def _wiggle(rng: np.random.Generator, amplitude: float, duration: float, n: int = 3) -> Callable:
    """Smooth human-like deviation t -> (2, 3): a few low-frequency sines per hand and axis,
    vanishing (with their first three derivatives) at t = 0 and t = duration."""
    a = amplitude * rng.standard_normal((n, 2, 3)) / np.arange(1, n + 1)[:, None, None]
    a2, freq = a.reshape(n, 6), np.pi * np.arange(1, n + 1)

    def f(t):   # a scalar t (the teachers call it every 1 ms step: a few calls) or an array (...)
        if np.ndim(t) == 0:
            return ((np.sin(freq * min(max(t / duration, 0.0), 1.0)) ** 4) @ a2).reshape(2, 3)
        u = np.clip(np.asarray(t, dtype=np.float64) / duration, 0.0, 1.0)
        return ((np.sin(freq * u[..., None]) ** 4) @ a2).reshape(u.shape + (2, 3))
    return f


# ----------------------------------------------------------------------------------------
# scripted teachers and recording
# ----------------------------------------------------------------------------------------
def clapping_teacher(random_state, duration: float = 3.0, n_claps: int = 1, d_open: float = 0.30,
                     d_closed: float = 0.07, rise: float = 0.05, centre=(0.24, 0.0, 0.0),
                     centre_std=(0.01, 0.015, 0.01), wiggle: float = 0.003, profile: float = 1.0) -> tuple:
    """A clapping demonstrator: t -> hand targets (2, 3) (right, left). The hands close to
    ``d_closed`` (centre to centre; the hand spheres touch at 0.06) ``n_claps`` times
    around a centre drawn around ``centre``, rising by ``rise``; smooth per-demonstration
    wiggles of ``wiggle`` m. Returns (teacher, contact distance).

    Hand distance ``d_open - a (d_open - d_closed) (1 - |cos(pi n_claps u)|^profile)``
    (``u = t / duration``, ``a`` the demonstration's amplitude, ``1 +- 2 %``). With the default
    ``profile = 1`` the hands approach at a nearly constant speed and meet in a V, as in a
    real clap (the teacher's spring rounds the turn). This is the shape K = 4 time-driven
    components reproduce at the clap: each phase (closing, opening) is nearly linear in
    ``t``, as each component's conditional mean is. A slow, rounded approach
    (``sin^4``, the first version) put the clap where two linear pieces met and extrapolated
    below the rounded valley: the reproduced hands came 1.7-2.0 cm closer than demonstrated
    (quick mode, seeds 0-2; 0.1-0.5 cm with the V).

    ``random_state``: None, an int, a ``torch.Generator`` or a ``numpy.random.Generator``
    (:func:`~torch_tpgmm.core.validation.numpy_rng`; a NumPy generator is used as it is, so one
    stream can be threaded through several teachers)."""
    rng = numpy_rng(random_state)
    c = np.asarray(centre) + rng.standard_normal(3) * np.asarray(centre_std)
    amp = 1.0 + 0.02 * rng.standard_normal()
    wig = _wiggle(rng, wiggle, duration)

    def teacher(t):
        u = min(max(t / duration, 0.0), 1.0)
        sep = d_open - amp * (d_open - d_closed) * (1.0 - abs(math.cos(math.pi * n_claps * u)) ** profile)
        h = rise * math.sin(math.pi * u) ** 4
        off = np.array([[0.0, -sep / 2, h], [0.0, sep / 2, h]])
        return c + off + wig(t)
    return teacher, d_open - amp * (d_open - d_closed)


def sweeping_broom(**options) -> BroomSpec:
    """The broom of the sweeping task: held at :data:`SWEEP_GRIPS`, its head's bottom on the
    floor (:data:`FLOOR_Z`) when the hands are there (``options`` go to
    :meth:`~torch_tpgmm.tasks.humanoid_control.BroomSpec.for_grips`)."""
    return BroomSpec.for_grips(*SWEEP_GRIPS, FLOOR_Z, **options)


def sweeping_teacher(random_state, duration: float = 4.0, n_strokes: int = 3, stroke: float = 0.04,
                     place_std: float = 0.03, grips=SWEEP_GRIPS, press: float = 0.008,
                     vertical_noise: float = 0.003, relative_noise: float = 0.0007) -> Callable:
    """A sweeping demonstrator holding the broom (:func:`sweeping_broom`): t -> hand targets
    (2, 3) at its two grips. Lateral strokes ``stroke`` m (with a forward component) at a place
    drawn with std ``place_std`` (x and y) in front of the robot; the teacher pushes the broom
    down, aiming ``press`` m below the grips' floor contact level (reached within the first
    ``0.2`` s; at t = 0 the head just touches the floor), up to ``vertical_noise`` per hand
    (independent, smaller than ``press``: the head stays on the floor and the floor, not the
    teacher, sets the hands' height); the relative hand position (the broom) up to
    ``relative_noise``.

    ``random_state``: None, an int, a ``torch.Generator`` or a ``numpy.random.Generator``
    (:func:`~torch_tpgmm.core.validation.numpy_rng`; a NumPy generator is used as it is, so one
    stream can be threaded through several teachers)."""
    rng = numpy_rng(random_state)
    place = np.array([0.8, 1.0, 0.0]) * place_std * rng.standard_normal(3)
    grips = np.array(grips)
    wz = _wiggle(rng, vertical_noise, duration)
    wr = _wiggle(rng, relative_noise, duration)

    def teacher(t):
        u = min(max(t / duration, 0.0), 1.0)
        env = math.sin(math.pi * u) ** 2
        lat = stroke * env * math.sin(2 * math.pi * n_strokes * u)
        off = place + np.array([0.3 * lat, lat, -press * float(_smooth(t / 0.2))])
        w = wz(t) * np.array([0.0, 0.0, 1.0]) + wr(t) * np.array([1.0, 1.0, 0.0])
        return grips + off + w
    return teacher


def start_posture(robot, x, q_guess=Q_READY, tol: float = 0.03) -> np.ndarray:
    """IK of both hands' positions x (2, 3) from ``q_guess`` -> q (n,) (the nearest posture
    within the joint limits; the controller starts from the hands it reaches). ValueError if
    a hand stays more than ``tol`` m away."""
    res = robot.inverse_kinematics(torch.as_tensor(np.asarray(x, dtype=np.float64)), q0=torch.as_tensor(q_guess),
                                   on_failure="return")
    if float(res.position_error.max()) > tol:
        raise ValueError(f"x: hand positions {np.round(x, 3).tolist()} are out of reach "
                         f"(IK error {res.position_error.numpy().round(4).tolist()} m)")
    return res.q.numpy()


def _box_motion(sim, box_path):
    """``object_motion`` of ``RobotSim.record_demonstration``: the box along ``(positions (T, 3),
    rotations (T, 3, 3))`` sampled every ``sim.dt``."""
    pos, R = box_path

    def motion(t):
        i = min(int(round(t / sim.dt)), len(pos) - 1)
        return {"box": (pos[i], R[i])}
    return motion


def record_bimanual_demos(sim: RobotSim, teachers: Sequence[Callable], duration: float,
                          box_paths: Sequence[tuple] | None = None) -> list:
    """Record one demonstration per teacher (``RobotSim.record_demonstration``), the box
    "box" moving along ``box_paths[m] = (positions (T, 3), rotations (T, 3, 3))`` sampled at
    1 kHz. Returns a list of ``sim.Demonstration`` (sampled every :data:`DT_SAMPLE`)."""
    if "box" not in sim.objects:
        sim.add_object("box", (0.5, 0.0, 0.0), size=(0.08, 0.08, 0.08))
    demos = []
    for m, teacher in enumerate(teachers):
        q0 = start_posture(sim.robot, teacher(0.0))
        motion = None if box_paths is None else _box_motion(sim, box_paths[m])
        demos.append(sim.record_demonstration(teacher, duration, q0, sample_dt=DT_SAMPLE, object_motion=motion))
    return demos


def record_sweeping_demos(sim: RobotSim, teachers: Sequence[Callable], duration: float, box_paths: Sequence[tuple],
                          broom: BroomSpec, floor: tuple) -> tuple:
    """Sweeping demonstrations with the broom in the teacher's (the robot's) hands: before each
    one the arms are placed at the teacher's start, a :class:`~.humanoid_control.Broom` is pinned
    to the hands and the head rests on ``floor = (body, top z)``; the teacher's hand springs then
    drag the arms and the broom along the floor (friction, contact). Returns (demonstrations,
    broom records): per demonstration an array (T, 3) read from PyBullet at every sample,
    [head height above the floor, contact penetration, normal force] (:meth:`Broom.state`)."""
    if "box" not in sim.objects:
        sim.add_object("box", (0.5, 0.0, 0.0), size=(0.08, 0.08, 0.08))
    every = int(round(DT_SAMPLE / sim.dt))
    demos, records = [], []
    for m, teacher in enumerate(teachers):
        q0 = start_posture(sim.robot, teacher(0.0))
        sim.reset(q0)
        b = Broom.attach(sim, broom, *floor)
        box = _box_motion(sim, box_paths[m])
        rec, step = [], [0]

        def motion(t, b=b, box=box, rec=rec, step=step):      # called once per 1 kHz step, before it
            if step[0] % every == 0:
                rec.append(b.state(sim)[1])
            step[0] += 1
            return box(t)
        try:
            demos.append(sim.record_demonstration(teacher, duration, q0, sample_dt=DT_SAMPLE, object_motion=motion))
        finally:
            b.detach(sim)
        records.append(np.array(rec))
    return demos, records


def bimanual_frames(box_position, box_rotation) -> Frames:
    """The shared frames (torso, box) of the time-driven skills, D = 4 (``[t, x, y, z]``):
    box_position (..., 3), box_rotation (..., 3, 3) -> Frames with batch (...) and 2 frames,
    ``A = blockdiag(1, R)``, ``b = (0, p)`` (3.2.1)."""
    pos = torch.as_tensor(np.array(box_position, dtype=np.float64))
    R = torch.as_tensor(np.array(box_rotation, dtype=np.float64))
    eye = torch.eye(3, dtype=pos.dtype).expand(R.shape)
    return Frames.from_poses(torch.stack([torch.zeros_like(pos), pos], -2), torch.stack([eye, R], -3))


def learn_bimanual(demos: list, n_components: int, kP: float = 100.0, **options) -> BimanualSystem:
    """Fit both hands' DS-GMR (3.15)-(3.19) on ``[t, y]``: frames torso, box (``demo.A``,
    ``demo.b`` of the object "box") and the other hand with its position and rotation
    (3.17)/(3.19) (the demonstrated end-link poses; appended last). Returns a
    ``BimanualSystem(left, right)``."""
    t = np.concatenate([d.t for d in demos])
    x = np.concatenate([d.x for d in demos])                      # (N, 2, 3): right, left
    R = np.concatenate([d.pose[..., :3, :3] for d in demos])      # (N, 2, 3, 3)
    A = np.concatenate([d.A[:, 0] for d in demos])
    b = np.concatenate([d.b[:, 0] for d in demos])
    lengths = [len(d.t) for d in demos]
    frames = bimanual_frames(b, A)
    inputs = torch.as_tensor(t)[:, None]
    # the library's EM budget (max_iter=500): the full humanoid run's fits converge within 100
    # iterations (so its numbers are those of the former max_iter=100), the quick run's need more
    fit = dict(init="kbins", reg_covar=1e-5)
    fit.update(options.pop("model_options", {}))
    return BimanualSystem.from_demonstrations(inputs, torch.as_tensor(x[:, 1]), torch.as_tensor(x[:, 0]), frames,
                                              lengths=lengths, dt=DT_SAMPLE, n_components=n_components,
                                              rotation_left=torch.as_tensor(R[:, 1]),
                                              rotation_right=torch.as_tensor(R[:, 0]), kP=kP, model_options=fit,
                                              **options)


@dataclass
class BimanualTask:
    """A learned time-driven bimanual skill and its reproduction settings."""

    system: BimanualSystem
    duration: float
    demos: list

    @property
    def hands(self) -> tuple:
        """(right, left) SpringDamperSystem."""
        return self.system.right, self.system.left


def demonstrated_schedule(demos: Sequence, t: np.ndarray) -> tuple:
    """The demonstrations' mean hand rotations (T, 2, 3, 3) (the element-wise mean projected back
    onto the rotations, SVD) and mean joint posture (T, n) at the times ``t (T,)`` (the nearest
    demonstration sample; demonstrations of equal duration, time-driven skills)."""
    Rm = np.mean([d.pose[..., :3, :3] for d in demos], 0)
    U, _, Vt = np.linalg.svd(Rm)
    Rm = U @ Vt
    qm = np.mean([d.q for d in demos], 0)
    i = np.minimum(np.round(np.asarray(t) / DT_SAMPLE).astype(int), len(Rm) - 1)
    return Rm[i], qm[i]


#: how the reproduction's other-hand frames get the other hand's rotation (3.17)/(3.19)
ROTATION_MODES = ("demonstrated", "executed", "identity")
#: the arms' null-space task in a time-driven reproduction (:func:`reproduce_bimanual`)
POSTURE_MODES = ("demonstrated", "start", "orientation")


def reproduce_bimanual(sim: RobotSim, task: BimanualTask, box_path, box_rotation=None, pushes=(),
                       broom: BroomSpec | None = None, floor: tuple | None = None, kr_scale: float = 9.0,
                       record_every: int = 1, rotation: str = "demonstrated", posture: str = "demonstrated"
                       ) -> HumanoidRun:
    """Reproduce a time-driven skill at 1 kHz with the box on ``box_path (T, 3)`` (T = steps
    of ``sim.dt``; checked against :data:`BOX_WORKSPACE`), ``box_rotation (T, 3, 3)``
    (default identity), ``pushes``: ``(link, force (3,), t_start, t_end)`` tuples; ``broom``:
    the hands hold that broom, its head on ``floor = (body, top z)``.

    rotation: the other-hand frame (3.17)/(3.19) is at the other hand's executed position with
        its rotation ``R_n`` taken as (``"demonstrated"``, default) the rotation that hand had
        at step n in the demonstrations (their mean), (``"executed"``) its executed rotation,
        read from PyBullet (the literal closed loop; on this 4-DOF arm a common displacement of
        both hands rotates both forearms and with them the frames, which pushes the other hand
        further: measured unstable, docs/humanoid.md), or (``"identity"``) no rotation.
    posture: the arms' null-space task: (``"demonstrated"``) the demonstrations' mean joint
        posture at each step (the redundant elbow as demonstrated), (``"start"``) the start
        posture, or (``"orientation"``) the hands' orientations held at the demonstrations' mean
        rotation at each step, as far as each arm's one redundant joint can
        (:meth:`~.humanoid_control.BimanualController.orientation_null_space`): with
        ``rotation="executed"`` the frames then take a rotation that follows the hand's
        position at 2.6 degrees per cm in two axes instead of three, and the loop is stable
        (measured, docs/humanoid.md).
    The run's ``frame_rotation`` (T, 2, 3, 3) holds the rotations the frames used (right, left)."""
    if rotation not in ROTATION_MODES:
        raise ValueError(f"rotation: expected one of {ROTATION_MODES}, got {rotation!r}")
    if posture not in POSTURE_MODES:
        raise ValueError(f"posture: expected one of {POSTURE_MODES}, got {posture!r}")
    box_path = check_box_path(box_path)
    T = len(box_path)
    R = np.broadcast_to(np.eye(3), (T, 3, 3)) if box_rotation is None else np.asarray(box_rotation, dtype=np.float64)
    if R.shape != (T, 3, 3):
        raise ValueError(f"box_rotation: expected ({T}, 3, 3), got {R.shape}")
    t = sim.dt * np.arange(T)
    reg = StepTPGMR(task.hands, torch.as_tensor(t)[:, None], bimanual_frames(box_path, R),
                    other_frame=task.system.other_frame)
    R_demo, q_demo = demonstrated_schedule(task.demos, t)
    rotations = {"demonstrated": R_demo, "executed": None,
                 "identity": np.broadcast_to(np.eye(3), (T, 2, 3, 3))}[rotation]
    # start at rest at the demonstrations' mean start (the virtual systems start there too;
    # iterating TP-GMR for a fixed point lets the weakly anchored common mode drift)
    q0 = start_posture(sim.robot, np.mean([d.x[0] for d in task.demos], 0))
    sim.pushes.clear()
    for push in pushes:
        sim.add_push(*push)
    if "box" not in sim.objects:
        sim.add_object("box", box_path[0], size=(0.08, 0.08, 0.08))
    if rotations is not None:                                  # known before the run
        reg.set_rotations(np.ascontiguousarray(rotations[:, ::-1]))   # row h: the hand serving as hand h's frame
    try:
        ctl = BimanualController(sim, task.hands, kr_scale=kr_scale)
        run = ctl.run(reg, q0, q_rest=q_demo if posture == "demonstrated" else None, box_path=box_path, broom=broom,
                      floor=floor, record_every=record_every,
                      orientation_targets=R_demo if posture == "orientation" else None)
    finally:
        sim.pushes.clear()
    run.frame_rotation = run.R if rotations is None else np.ascontiguousarray(rotations[::record_every])
    return run


def coupling_loop_gain(sim: RobotSim, task: BimanualTask, run: HumanoidRun, box_path, every: int = 200,
                       eps: float = 1e-6) -> dict:
    """The quasi-static loop gain of the two hands' coupling through the other-hand frames
    (3.16)-(3.19) along a reproduction: a diagnostic of its stability.

    Each hand's attractor is ``y_h = F_h(x_o, R_o)``, the TP-GMR mean with the other hand's
    frame at its position ``x_o`` and rotation ``R_o``. When the arms track their attractors
    (quasi-statically), a displacement ``dx`` of both hands returns as ``dy = G dx``,
    ``G = [[0, A_R], [A_L, 0]]`` (6, 6), ``A_h = dF_h/dx_o + dF_h/dw_o W_o``: ``W_o = dw/dx``
    is how the other hand's rotation (rotation vector ``w``, world) follows its position. The
    spring-damper systems (3.15) are stable about the reproduction when every eigenvalue of
    ``G`` has real part below 1 (the loop gain ``rho = max Re eig G``); ``rho >= 1``: a common
    displacement of the hands comes back amplified, and grows.

    Three cases at the run's states (every ``every``-th step): the frame's rotation fixed
    (``rotation="demonstrated"``, ``W = 0``); the executed rotation with the arms' null space
    on a joint posture (``W = J_w J^#``, ``J^# = M^-1 J_v^T (J_v M^-1 J_v^T)^-1`` the
    dynamically consistent inverse of each 4-DOF arm: the posture's equilibrium); the executed
    rotation with the null space holding the orientation
    (:meth:`~.humanoid_control.BimanualController.orientation_null_space`:
    ``W = (I - c c^T / |c|^2) J_w J^#``, the component ``c`` the redundant joint turns is held).
    ``dF/dx_o`` and ``dF/dw_o`` by central differences (step ``eps``) of ``TPGMM.regress`` at the
    run's inputs (``run.inputs``) and the box at ``box_path`` (T, 3) (rotation identity).
    Returns ``{"t": (T',), "fixed_rotation", "executed_posture", "executed_orientation": (T',)
    rho, "rotation_per_position_deg_per_cm": (T', 2)}`` (``|W|_2`` of each arm under the
    posture null space)."""
    box_path = np.asarray(box_path, dtype=np.float64)
    idx = np.arange(0, len(run.t), every)
    dofs = arm_dofs(sim.robot.joint_names)
    R_frame = run.R if run.frame_rotation is None else run.frame_rotation
    eye = np.eye(3)
    steps = np.concatenate([eps * eye, -eps * eye])                                  # (6, 3)
    out = {k: [] for k in ("fixed_rotation", "executed_posture", "executed_orientation",
                           "rotation_per_position_deg_per_cm")}
    inputs = np.asarray(run.inputs, dtype=np.float64)
    for k in idx:
        t = torch.as_tensor(inputs[k]).expand(13, -1)
        shared = bimanual_frames(np.broadcast_to(box_path[k], (13, 3)), np.broadcast_to(eye, (13, 3, 3)))
        dpos, drot = [], []
        for h, system in enumerate(task.hands):
            o = 1 - h
            xo = np.concatenate([np.broadcast_to(run.x[k, o], (7, 3)), run.x[k, o] + steps])   # base, +-dx
            Ro = np.concatenate([R_frame[k, o][None], Rotation.from_rotvec(steps).as_matrix() @ R_frame[k, o], np.repeat(
                R_frame[k, o][None], 6, 0)])                                                  # base, +-dw, base
            fr = Frames.cat([shared, BimanualSystem.other_hand_frames(torch.as_tensor(xo), 1, torch.as_tensor(Ro))],
                            dim="frames")
            with torch.no_grad():
                y = system.model.regress(t, fr, [0], [1, 2, 3])[0].numpy()                   # (13, 3)
            drot.append(((y[1:4] - y[4:7]) / (2 * eps)).T)                                   # dF/dw (3, 3)
            dpos.append(((y[7:10] - y[10:13]) / (2 * eps)).T)                                # dF/dx (3, 3)
        J, M, Jw = sim.jacobians_and_inertia(run.q[k].tolist(), angular=True)
        W_post, W_orient, gain = [], [], []
        for h in range(2):
            d = dofs[h]
            Jv, Ja, Mh = J[3 * h:3 * h + 3, d], Jw[3 * h:3 * h + 3, d], M[np.ix_(d, d)]
            MiJ = np.linalg.solve(Mh, Jv.T)
            W = Ja @ MiJ @ np.linalg.inv(Jv @ MiJ)
            c = Ja @ np.linalg.svd(Jv)[2][-1]
            W_post.append(W)
            W_orient.append((eye - np.outer(c, c) / (c @ c)) @ W)
            gain.append(np.degrees(np.linalg.norm(W, 2)) / 100.0)

        def rho(Ws):
            G = np.zeros((6, 6))
            for h in range(2):
                A = dpos[h] if Ws is None else dpos[h] + drot[h] @ Ws[1 - h]
                G[3 * h:3 * h + 3, 3 * (1 - h):3 * (1 - h) + 3] = A
            return float(np.linalg.eigvals(G).real.max())
        out["fixed_rotation"].append(rho(None))
        out["executed_posture"].append(rho(W_post))
        out["executed_orientation"].append(rho(W_orient))
        out["rotation_per_position_deg_per_cm"].append(gain)
    res = {k: np.array(v) for k, v in out.items()}
    res["t"] = run.t[idx]
    return res


def importance_along(task: BimanualTask, run: HumanoidRun, box_path, every: int = 20,
                     per_dimension: bool = False) -> np.ndarray:
    """Frame importance (4.7)-(4.9) of both hands along a reproduction (the other hand's
    frame at its executed position with the rotation the reproduction used, ``run.frame_rotation``,
    else the executed one): (T', 2, P) or, per output direction, (T', 2, P, 3)."""
    idx = np.arange(0, len(run.t), every)
    box = np.asarray(box_path)[::1][: len(run.t)][idx]
    shared = bimanual_frames(box, np.broadcast_to(np.eye(3), (len(idx), 3, 3)))
    out = []
    for h, system in enumerate(task.hands):
        Rf = getattr(run, "frame_rotation", None)
        other = BimanualSystem.other_hand_frames(torch.as_tensor(run.x[idx, 1 - h]), 1,
                                                 torch.as_tensor((run.R if Rf is None else Rf)[idx, 1 - h]))
        fr = Frames.cat([shared, other], dim="frames")
        kw = dict(per_dimension=True) if per_dimension else {}
        out.append(system.model.frame_importance(torch.as_tensor(run.t[idx])[:, None], fr, [0], [1, 2, 3], **kw)
                   .detach().numpy())
    return np.stack(out, 1)


# ----------------------------------------------------------------------------------------
# tracking: time-invariant, input = box position
# ----------------------------------------------------------------------------------------
def pointing_targets(box, both=None) -> np.ndarray:
    """Each hand's pointing position for box positions (..., 3): (..., 2, 3) (right, left). A hand
    pointing alone reaches towards the box and stops in front of it (:data:`POINT_OFFSET` row 0,
    the box's side towards the robot); when both hands point (``both`` (...,) in [0, 1], default
    the rule's middle band, :func:`tracking_rule`) they go to the box's right and left sides
    (rows 1-2: the left hand "moves to the left side of the box", thesis 3.3.1.3). A pointing hand
    keeps a fixed relation to the box, and two pointing hands to each other."""
    o = np.asarray(box, dtype=np.float64)[..., None, :]
    both = tracking_rule(box).all(-1) if both is None else both
    w = np.asarray(both, dtype=np.float64)[..., None, None]
    return o + (1.0 - w) * POINT_OFFSET[0] + w * POINT_OFFSET[1:]


def tracking_rule(box, band: float = 0.1) -> np.ndarray:
    """Demonstrated rule: which hands point, (..., 2) bool (right, left): the right hand when
    the box is on the right or in the middle band ``|y| < band``, the left one likewise."""
    y = np.asarray(box, dtype=np.float64)[..., 1]
    return np.stack([y < band, y > -band], -1)


def rest_hands(robot) -> np.ndarray:
    """Hand positions (2, 3) at :data:`Q_REST`."""
    return robot.forward_kinematics(torch.as_tensor(Q_REST))[..., :3, 3].numpy()


def tracking_demo_box(random_state, n_visits: int = 6, move: float = 0.5, sweep: float = 1.6,
                      dt: float = 1e-3, x_amplitude: float = 0.06, z_amplitude: float = 0.03) -> np.ndarray:
    """The box of the tracking demonstration: it visits the robot's right, the middle band and
    its left (:data:`TRACK_ZONES`) in random order, moving there in ``move`` s and then slowly
    across the zone in ``sweep`` s (random direction): positions (T, 3) every ``dt``.

    Balanced coverage: the visits are whole random permutations of the three zones
    (``n_visits`` is rounded up to a multiple of 3, so every zone gets the same time), and
    all along, moves included, the box's ``x`` and ``z`` swing as ``0.46 +- x_amplitude
    cos(2 pi t / (sweep / f_x))``, ``0.05 +- z_amplitude cos(...)`` (``{f_x, f_z} = {2, 3}`` in
    random order, random phases and +-10 % amplitudes): every zone's data have the same
    ``x`` / ``z`` spread and no ``x``-``y`` tilt, and no part of the demonstration is a straight
    line (a move at constant ``x``, ``z`` is a degenerate set that EM fits a component of its
    own to).

    ``random_state``: None, an int, a ``torch.Generator`` or a ``numpy.random.Generator``
    (:func:`~torch_tpgmm.core.validation.numpy_rng`; a NumPy generator is used as it is, so one
    stream can be threaded through several teachers)."""
    rng = numpy_rng(random_state)
    if n_visits < 3:
        raise ValueError(f"n_visits: expected >= 3 (every zone once), got {n_visits}")
    # each zone reaches within 1 cm of the rule's band edges |y| = 0.1: the demonstration shows
    # where the rule switches
    zones = TRACK_ZONES
    order = [int(z) for _ in range(-(-n_visits // 3)) for z in rng.permutation(3)]
    n_move, n_sweep = int(round(move / dt)), int(round(sweep / dt))
    y_cur = 0.0
    segs = [np.zeros(n_move // 2)]
    for z in order:
        ys = zones[z][:: (1 if rng.random() < 0.5 else -1)]
        segs.append(y_cur + (ys[0] - y_cur) * _smooth(np.linspace(0, 1, n_move)))
        segs.append(np.linspace(ys[0], ys[1], n_sweep))
        y_cur = ys[1]
    y = np.concatenate(segs)
    t = dt * np.arange(len(y))
    fx, fz = rng.permutation([2, 3])
    ax, az = x_amplitude * rng.uniform(0.9, 1.1), z_amplitude * rng.uniform(0.9, 1.1)
    px, pz = rng.uniform(0, 2 * np.pi, 2)
    return np.stack([0.46 + ax * np.cos(2 * np.pi * fx * t / sweep + px), y,
                     0.05 + az * np.cos(2 * np.pi * fz * t / sweep + pz)], -1)


def _teacher_switch(active: np.ndarray, dt: float, tau: float = 0.08) -> np.ndarray:
    """Human-like smooth switching of the 0/1 rule (T, 2): a zero-phase Gaussian smoothing
    of width ``tau`` s (the teacher anticipates the box crossing the band edge, so that the
    switch is centred on the crossing; scipy.ndimage.gaussian_filter1d)."""
    from scipy.ndimage import gaussian_filter1d
    return gaussian_filter1d(active.astype(np.float64), tau / dt, axis=0, mode="nearest")


def tracking_teacher(robot, box: np.ndarray, dt: float = 1e-3, rng=None, wiggle: float = 0.002) -> np.ndarray:
    """Hand targets (T, 2, 3) of the tracking demonstrator for a box path (T, 3) every ``dt``."""
    rule = tracking_rule(box)
    act = _teacher_switch(rule, dt)[..., None]
    both = _teacher_switch(rule.all(-1, keepdims=True), dt)[..., 0]
    tgt = act * pointing_targets(box, both) + (1 - act) * rest_hands(robot)
    if rng is not None:
        tgt = tgt + _wiggle(rng, wiggle, len(box) * dt)(dt * np.arange(len(box)))
    return tgt


def tracking_frames(box, box_rotation=None, other_position=None, other_rotation=None) -> Frames:
    """The thesis's candidate frames of one arm in the tracking skill (3.3.1.1), D = 6 (``[o, y]``,
    the box position ``o`` is the input): the upper torso (identity), the box
    (``A = blockdiag(I_3, R_box)``, ``b = (0, o)``) and, if ``other_position`` is given, the other
    hand (``A = blockdiag(I_3, R_other)``, ``b = (0, x_other)``, (3.17)/(3.19) with the box position
    as the input). box (N, 3), box_rotation (N, 3, 3) (default identity), other_position (N, 3),
    other_rotation (N, 3, 3) (default identity) -> Frames with batch (N,) and 2 or 3 frames
    (order: torso, box, other hand, as :data:`FRAME_NAMES`)."""
    o = torch.as_tensor(np.asarray(box, dtype=np.float64))
    N = o.shape[0]
    eye = torch.eye(3, dtype=o.dtype).expand(N, 3, 3)
    Rb = eye if box_rotation is None else torch.as_tensor(np.asarray(box_rotation, dtype=np.float64))
    pos, rot = [torch.zeros_like(o), o], [eye, Rb]
    if other_position is not None:
        pos.append(torch.as_tensor(np.asarray(other_position, dtype=np.float64)))
        rot.append(eye if other_rotation is None else torch.as_tensor(np.asarray(other_rotation, dtype=np.float64)))
    return Frames.from_poses(torch.stack(pos, -2), torch.stack(rot, -3), n_leading=3)


def learn_tracking(sim: RobotSim, box: np.ndarray, n_components: int = 3, kP: float = 400.0,
                   random_state=0, kP_min: float | None = None, model_options: dict | None = None,
                   wiggle: float = 0.002, rotation: bool = False) -> tuple:
    """One continuous demonstration of the tracking skill (box path (T, 3) every ``sim.dt``),
    then a time-invariant SpringDamperSystem per hand on ``[o, y]`` (o = box position, D = 6)
    with the thesis's three candidate frames per arm (:func:`tracking_frames`: the torso, the
    box, the other hand at its demonstrated position, with its demonstrated rotation if
    ``rotation``), K = 3, fitted by ``TPGMM.fit`` as the library does for any user (its default
    initialisation, k-bins over the one demonstration) with the covariance floor
    ``reg_covar =`` :data:`TRACKING_REG_COVAR` (``model_options``: the TP-GMM's hyperparameters,
    which override it). Returns ((right, left) systems, Demonstration).

    The other hand's rotation is off by default: the demonstrator's elbow (the 4-DOF arm's
    redundant joint, dragged by the teacher's hand) and the reproduction's null-space posture
    differ, so the executed forearm rotations differ from the demonstrated ones by more than
    the demonstrations vary and the other-hand frame rotates the prediction away
    (measured, docs/humanoid.md).

    Stiffness from the precision in ``[kP_min, 2 kP]`` with ``kP_min`` default ``kP`` (not the
    systems' default ``kP / 2``): when the hands switch, the GMR covariance is the mixture's
    (large: the two components' attractors are 20 cm apart), the stiffness drops to its
    floor, and below the gain ``kP`` the attractors were computed with (3.15) the
    overdamped spring (``kV = 2 sqrt(kP)``) lags them by ``~kV / K`` (0.2 s at ``kP / 2``): the
    executed switch came 2-4 cm of box travel after the attractor's. ``random_state``: the teacher's
    wiggles (:func:`~torch_tpgmm.core.validation.numpy_rng`)."""
    rng = numpy_rng(random_state)
    targets = tracking_teacher(sim.robot, box, sim.dt)
    wig = _wiggle(rng, wiggle, len(box) * sim.dt)
    if "box" not in sim.objects:
        sim.add_object("box", box[0], size=(0.08, 0.08, 0.08))
    n = len(box)

    def teacher(t):
        i = min(int(round(t / sim.dt)), n - 1)
        return targets[i] + wig(t)

    def motion(t):
        return {"box": (box[min(int(round(t / sim.dt)), n - 1)], None)}
    q0 = start_posture(sim.robot, targets[0])
    demo = sim.record_demonstration(teacher, (n - 1) * sim.dt, q0, sample_dt=DT_SAMPLE, object_motion=motion)
    o = torch.as_tensor(demo.b[:, 0])
    systems = []
    for h in range(2):
        frames = tracking_frames(demo.b[:, 0], demo.A[:, 0], demo.x[:, 1 - h],
                                 demo.pose[:, 1 - h, :3, :3] if rotation else None)
        y, _, _ = demonstration_attractors(torch.as_tensor(demo.x[:, h]), lengths=[len(o)], dt=DT_SAMPLE, kP=kP,
                                           kV=2 * math.sqrt(kP))
        X = torch.cat([o, y], -1)
        options = dict(reg_covar=TRACKING_REG_COVAR)
        options.update(model_options or {})
        model = TPGMM(n_components, 3, 6, **options, dtype=X.dtype).fit(X, frames, lengths=[len(o)])
        system = SpringDamperSystem(model, n_inputs=3, kP=kP, kP_min=kP if kP_min is None else kP_min)
        system.calibrate(o, frames)
        systems.append(system)
    return tuple(systems), demo


def reproduce_tracking(sim: RobotSim, systems: Sequence[SpringDamperSystem], box_path, kr_scale: float = 9.0,
                       rotation: str = "identity") -> HumanoidRun:
    """Reproduce the tracking skill at 1 kHz along ``box_path (T, 3)`` (the input at every step;
    the box frame at the box, the other-hand frame at the other hand's executed position with
    its executed rotation, ``rotation="executed"``, or without rotation, ``"identity"``, as the
    models were learned by :func:`learn_tracking` with ``rotation=True`` / ``False``)."""
    box_path = check_box_path(box_path)
    s0 = systems[0]
    if s0.n_inputs != 3 or s0.model.n_frames != 3:
        raise ValueError("systems: expected time-invariant models on the box position (3 inputs) with 3 frames")
    if rotation not in ("executed", "identity"):
        raise ValueError(f"rotation: expected 'executed' or 'identity', got {rotation!r}")
    T = len(box_path)
    reg = StepTPGMR(systems, torch.as_tensor(box_path), tracking_frames(box_path), other_frame=-1)
    # the start: the demonstrated rule's hands at the first box position, then a few rounds of
    # both hands' TP-GMR with each hand's other-hand frame at the other's current estimate (its
    # rotation from the IK posture of those hands)
    x0 = tracking_teacher(sim.robot, box_path[:1], sim.dt)[0]
    dofs = arm_dofs(sim.robot.joint_names)
    for _ in range(10):
        # IK from the rest posture for a hand at rest (the same branch as the null-space
        # posture), from the ready posture for a pointing hand
        at_rest = np.linalg.norm(x0 - rest_hands(sim.robot), axis=-1) < 0.05
        guess = Q_READY.copy()
        for h in range(2):
            if at_rest[h]:
                guess[dofs[h]] = Q_REST[dofs[h]]
        q0 = start_posture(sim.robot, x0, q_guess=guess)
        if rotation == "executed":
            with torch.no_grad():
                R0 = sim.robot.forward_kinematics(torch.as_tensor(q0))[..., :3, :3].numpy()
            reg.set_rotation(0, R0[::-1])
        x0 = reg.regress(0, x0[::-1])[0]
    q0 = start_posture(sim.robot, x0, q_guess=guess)
    if "box" not in sim.objects:
        sim.add_object("box", box_path[0], size=(0.08, 0.08, 0.08))
    ctl = BimanualController(sim, systems, kr_scale=kr_scale)
    rotations = None if rotation == "executed" else np.broadcast_to(np.eye(3), (T, 2, 3, 3))
    if rotations is not None:
        reg.set_rotations(rotations)
    run = ctl.run(reg, q0, q_rest=Q_REST, box_path=box_path)
    run.frame_rotation = run.R if rotations is None else rotations
    return run


def tracking_phases(box) -> np.ndarray:
    """The phase of each box position (..., 3): 0 box_right (``y < -0.1``), 1 box_middle, 2 box_left
    (``y > 0.1``) -> (...,) int (the rule's bands, :func:`tracking_rule`)."""
    return np.digitize(np.asarray(box, dtype=np.float64)[..., 1], [-0.1, 0.1])


def output_importance(model: TPGMM, x_in, frames: Frames, input_dims, output_dims) -> np.ndarray:
    """Relative importance of each frame as the thesis's humanoid figures compute it (caption of
    Fig. 3.10, used by Figs. 3.12-3.14): the ratio of the precision determinants of the frames'
    *output* covariances, ``F_{n,j} = |Sigma_{n,j}^-1| / sum_k |Sigma_{n,k}^-1|`` with
    ``Sigma_{n,j} = sum_i h_i(x_I) (A_{n,j} Z^Sigma_{i,j} A_{n,j}^T)^O`` (the output block of
    each component in frame j, weighted by the product model's GMR weights ``h_i``); (4.7)-(4.9)
    (``TPGMM.frame_importance``) use the output covariance *conditioned* on the input instead.
    x_in (T, Di), frames with batch (T,) -> (T, P) NumPy, rows summing to 1."""
    x_in = torch.as_tensor(np.asarray(x_in, dtype=np.float64))
    with torch.no_grad():
        _, _, h = model.regress(x_in, frames, input_dims, output_dims, return_weights=True)   # (T, K)
        o = torch.as_tensor(list(output_dims))
        A = frames.A.unsqueeze(-3)                                                            # (T, P, 1, D, D)
        cov = (A @ model.covariances @ A.transpose(-1, -2))[..., o[:, None], o]              # (T, P, K, Do, Do)
        sig = (h[:, None, :, None, None] * cov).sum(-3)                                      # (T, P, Do, Do)
        logits = -torch.linalg.slogdet(sig)[1]
        return torch.softmax(logits, -1).numpy()
