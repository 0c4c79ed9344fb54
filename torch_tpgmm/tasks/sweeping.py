"""Dust sweeping with missing frames (4.2, Figs. 4.1-4.9) on the simulated WAM: dust that is swept.

"The aim is to sweep a set of dust spots with a broom on a table and bring the dust inside a dust
pan" (4.2). The scene (:meth:`SweepingTask.build`): two flat elongated dust areas, each holding
``n_grains`` loose flat grains (``GRAIN_SIZE`` x ``GRAIN_SIZE`` x ``GRAIN_THICKNESS`` m,
``GRAIN_MASS`` kg) placed inside its ellipse, and a dust pan sunk into the table
(:meth:`Scene.add_recessed_pan`: inner footprint ``PAN_INNER``, floor ``PAN_DEPTH`` below the table
top, the front lip flush with the table, walls ``PAN_RIM`` above it on the other three sides). The
broom (:meth:`Scene.add_tool` with ``held=True``) is a dynamic head ``HEAD_WIDTH`` m long, held to the
WAM's tool link by a fixed constraint, so the table and the grains push back on the robot; its
contacts are soft (``CONTACT_STIFFNESS`` N/m, ``CONTACT_DAMPING`` N s/m per contact point: the
bristles give ~3.5 mm under the ~4 N the teacher presses with).

Layout: the pan and the two areas lie roughly on one line along the sweep direction (a broom
carries the pile; measured, ``robots.md``: a flat head keeps a pile on a straight path and loses
8-17 % of it through a 30 degree turn), dust 1 farthest from the pan. The situations vary the
layout's rotation about the robot's base axis, its distance from it, each object's position along
and across the line and its yaw (:meth:`SweepingTask.layout`).

Task variables (D = 4 + time): ``[t, x1, x2, x3, alpha]``, the broom-head position (m) and yaw
(rad; the head lies along world angle alpha and is pushed along ``sweep_direction(alpha)``).
Frames (4.2.1), in the order ``FRAME_NAMES`` = robot, pan, dust 1, dust 2: ``A_1 = I, b_1 = 0``;
``A_j = blockdiag(1, R_j, 1)``, ``b_j = [0, p_j, alpha_j]`` with ``R_j``, ``p_j`` the object's rotation
and position read back from PyBullet and ``alpha_j`` its yaw. A dust area may be absent: it is not
in the scene and its frame is unobserved (mask False, NaN pose).

Success is physical (:func:`dust_in_pan`, :func:`collected_fractions`, :func:`physical_success`):
every present dust area has at least ``SUCCESS_FRACTION`` of its grains inside the pan's inner
footprint and below its rim at the end, read from PyBullet. The geometric test of the earlier
version (the broom passed over each area's centre, low, with its yaw, and ended over the pan) is
kept as a diagnostic, :func:`visit_test` (``visit_rate`` in the experiment's metrics).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence, Tuple

import numpy as np
import torch

from ..core.validation import check_bool, check_random_state, int_seed, numpy_rng
from ..mixtures.frames import Frames
from ..sim.harness import RobotSim
from .scene import Scene, rect_reach, rot_z, yaw_of
from .teacher import Recording, minimum_jerk, record_kinesthetic, smooth_noise, start_posture, vary_timing

__all__ = ["FRAME_NAMES", "Situation", "SweepingTask", "frames_from_scene", "dust_in_pan", "collected_fractions",
           "teacher_waypoints",
           "physical_success", "visit_test", "situation_error", "sweep_direction", "PAN_INNER", "PAN_RIM",
           "PAN_DEPTH", "TABLE_Z", "SUCCESS_FRACTION", "DEMO_MIN_FRACTION"]

FRAME_NAMES = ("robot", "pan", "dust1", "dust2")
TABLE_Z = 0.0                     # table top (m), the robot's base plane
# the pan (Scene.add_recessed_pan): inner footprint along its x axis (across: the broom lies along it, "the
# smallest elongation", 4.2) and its y axis (depth; open towards local -y), floor depth, rim above the table
PAN_INNER = (0.25, 0.28)
PAN_DEPTH, PAN_RIM, PAN_WALL = 0.025, 0.015, 0.004
# the broom head (Scene.add_tool, held=True): length along the tool y axis, depth along the sweep, height (m)
HEAD_WIDTH, HEAD_DEPTH, HEAD_HEIGHT, HEAD_MASS = 0.18, 0.03, 0.024, 0.05
CONTACT_STIFFNESS = 300.0         # N/m per contact point (a box on the table has 4): bristle compliance
CONTACT_DAMPING = 2.0 * float(np.sqrt(CONTACT_STIFFNESS * HEAD_MASS))   # N s/m, critical for the head's mass
HEAD_FRICTION = 0.5
# the WAM's flange tilted about the sweep direction (tool x) from the vertical handle: with the head along
# the line's normal (yaws near 0) a tilt about the head's axis left joint 6 near 0 (joints 5 and 7 aligned) and
# the impedance swung joints 5 and 7 through their limits (measured); tilted about x by -0.35 rad, IK over the
# layout keeps q6 in 0.42..1.32 rad (margins >= 0.28 rad to every joint's limits)
TILT = -0.35
# PyBullet's contact solver passes per step (default 50, see Scene): measured on one reproduction with 40
# grains (loaded machine, medians of 3): 50 -> 10 -> 5 passes 780 -> 430 -> 350 us per step, the grains
# collected and the tracking (3.2 mm RMS) the same; 5 -> 3 passes: the same grains collected in 8
# reproductions (4 interpolated situations x 2 grain placements, bench/bench_tasks.py's model: the smallest
# area fraction 0.969 on average with both), ~10 % less CPU per reproduction (loaded machine); the seeds'
# results in docs/sweeping.md are with 3
SOLVER_ITERATIONS = 3
# friction stays Coulomb's cone: its pyramid (Scene(friction_cone=False)) made the grains' contacts ~30 %
# cheaper per step (bench/bench_tasks.py, quiet machine) but the teacher's sweeps lost grains (seed 0: 15
# demonstration attempts redone, 3 situations replaced) and the reproductions succeeded less (new all
# frames 14/20 instead of 17/20)
# dust grains (Scene.add_loose_bodies, shape "flat")
N_GRAINS = 20
GRAIN_SIZE, GRAIN_THICKNESS, GRAIN_MASS, GRAIN_FRICTION = 0.007, 0.003, 3e-4, 0.4
GRAIN_FILL = 0.92                 # grain centres uniform over the area's ellipse scaled by this
MAJOR_RANGE, MINOR_RANGE = (0.14, 0.17), (0.055, 0.075)
SUCCESS_FRACTION = 0.8            # a reproduction succeeds when every present area has >= this in the pan
DEMO_MIN_FRACTION = 0.95          # a demonstration is kept when every present area has >= this in the pan
# the teacher: start pose (robot frame), heights, sweep margins (m)
START = np.array([0.45, -0.22, 0.10, 0.0])
H_UP = 0.04                       # approach / lift height of the head above the table
PRESS = 0.005                     # the teacher's hand holds the head this far below the table top (~4 N)
SWEEP_MARGIN = 0.02               # a sweep starts / ends this far beyond the area's minor half-axis
# ... except dust 1's: the broom lands this far behind it (in extrapolated situations the attractor came
# down 2-4 cm late, on the area, and left the grains behind it, with 2 cm: measured, seed 0; with 5 cm in the
# wider layouts below 3-5 of 10 extrapolations still left 20-100 % of dust 1 behind, with 7 cm 0-1 of 10,
# seeds 0-1)
LAND_MARGIN = 0.07
PAST_LIP = 0.03                   # the head's centre this far past the pan's lip: the pile is over it
STOP_PAST_LIP = 0.08              # ... and stops this far past it, then lifts (as one sweeps into a pan: just in)
# the layout (SweepingTask.layout): the unrotated line x = LINE_X, sweep along +y; positions along it
LINE_X = 0.57
ALONG = {"dust1": -0.30, "dust2": -0.05, "pan": 0.22}
# demonstration region (+-): the layout's rotation about the base axis ``phi`` and about dust 2's nominal
# position ``psi`` (rad: dust 1 and the pan move across the line in opposite directions), the line's
# offset ``rho`` (m), per object: along the line, across it (m; one half-range for all three objects or one
# each: dust 1, dust 2, pan), yaw (rad). Wide enough that the frames matter: with rho 0.10, across 0.025 and
# the pan +-0.04 along the line the robot-frame-only sweep (the mean movement) collected the dust in 8 of 20
# new situations (7 of 10 interpolations, seed 0): a long sweep along the line tolerates objects moved along
# it, so the pan moves +-8 cm along the line and the line +-15 cm across; 3 of 20 then (seed 0), but 7 of 20
# on seeds 1 and 4 with psi +-0.38 (interpolated dust 1 a median 4-5 cm from its mean demonstrated position):
# psi, which moves dust 1 and the pan across the line, is +-0.50 (median 7-8 cm on seeds 1 and 4)
DEMO_RANGE = dict(phi=0.25, psi=0.50, rho=0.15, along=(0.04, 0.04, 0.08), across=0.035, yaw=0.16)
EXTRAP_RANGE = dict(phi=0.32, psi=0.56, rho=0.17, along=(0.045, 0.045, 0.10), across=0.04, yaw=0.2)
# an extrapolated situation extrapolates positions; every object's yaw stays within YAW_EXTRA rad of the yaws
# it was demonstrated with ("moderate yaws"): with yaws 0.5 rad beyond them the hold -> approach switch of the
# TP-GMR attractor jumped at 5 m/s and the arm stopped on its joint-speed limit (measured, seed 0)
YAW_EXTRA = 0.15
DUST_REACH_MIN = 0.45             # dust centres at least this far (m) from the base axis
# the sweep's points on the table within this annulus (m): IK with the broom upright on the table failed
# at 0.81 m (5 of 60 layout points) and a reproduction whose dust-1 sweep started 0.81 m out straightened the
# elbow and stopped on a joint-speed limit (measured)
PATH_REACH = (0.40, 0.77)
# nominal segment durations (s) of teacher_waypoints: hold, approach, down, sweep 1, transit, sweep 2,
# transit to past the lip, into the pan, lift, hold (5.3 s). The start is held 0.6 s, most of the first of
# the six equal time slices of the k-bins initialisation (K = 6, 0.88 s each), so that one Gaussian holds
# the start, precise in the robot frame, as in the thesis's Fig. 4.3: with a 0.2 s hold and the approach in
# the same slice the attractor's start moved 3-7 cm (median; up to 50 cm in an extrapolated situation) away
# from the demonstrated start, with 0.6 s 0.7-1.3 cm (median over the 54 cases of seeds 0-2, attractor check)
# the teacher's hand turns the broom with this torsional stiffness (N m/rad; record_kinesthetic's default 40 is
# a light touch): measured on seeds 0-1 (12 demonstrations), a head held with 40 N m/rad rocked up to ~6 degrees
# on the table and let grains under it (9-11 of 12 demonstrations kept, for 3000-300 N/m contact
# stiffness), with 150 N m/rad 12 of 12 collected every grain
TEACHER_WRIST_STIFFNESS = 150.0
DURATIONS = np.array([0.6, 0.6, 0.25, 0.55, 0.8, 0.8, 0.8, 0.55, 0.25, 0.1])


def sweep_direction(yaw) -> np.ndarray:
    """Direction (..., 2) the broom is pushed in when its head lies along world angle ``yaw`` (...,):
    the tool's x axis, ``(-sin yaw, cos yaw)`` (:mod:`.scene` conventions; for a dust area the
    direction across its minor axis, for the pan its local +y, into it)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([-np.sin(yaw), np.cos(yaw)], -1)


@dataclass
class Situation:
    """Object poses: pan (3,) [x, y, yaw]; dust (2, 5) [x, y, yaw, major, minor] (NaN row: absent)."""
    pan: np.ndarray
    dust: np.ndarray

    @property
    def observed(self) -> np.ndarray:
        """(4,) bool in ``FRAME_NAMES`` order."""
        return np.array([True, True, bool(np.isfinite(self.dust[0, 0])), bool(np.isfinite(self.dust[1, 0]))])

    def without(self, j: int) -> "Situation":
        """The same situation with dust area ``j`` (0 or 1) absent."""
        d = self.dust.copy()
        d[j] = np.nan
        return Situation(self.pan.copy(), d)


# ---------------------------------------------------------------------------------------- success
def dust_in_pan(grains_end, pan_pose, inner_size=PAN_INNER, rim_height: float = PAN_RIM,
                table_z: float = TABLE_Z) -> np.ndarray:
    """Which grains lie in the pan: ``grains_end (G, 3)`` world positions (m), ``pan_pose (3,)`` =
    [x, y, yaw] of the pan frame (centre of its inner footprint, yaw of its x axis), ``inner_size`` =
    (along the pan's x, along its y) full lengths (m), ``rim_height`` m above ``table_z``. A grain is in
    the pan when its centre's table-plane coordinates in the pan frame lie inside the inner footprint
    (``|u| <= inner_x / 2``, ``|v| <= inner_y / 2``) and its height is at most ``table_z + rim_height``
    (not above the rim, e.g. carried on the broom). Returns (G,) bool. ValueError for bad shapes or
    non-finite input."""
    g = np.asarray(grains_end, dtype=np.float64)
    pose = np.asarray(pan_pose, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] != 3:
        raise ValueError(f"grains_end: expected shape (G, 3), got {g.shape}")
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pan_pose: expected 3 finite numbers [x, y, yaw], got {pose}")
    if not np.all(np.isfinite(g)):
        raise ValueError("grains_end: contains NaN or Inf")
    ix, iy = (0.5 * float(v) for v in inner_size)
    if not (ix > 0 and iy > 0 and np.isfinite(rim_height)):
        raise ValueError(f"inner_size, rim_height: expected positive sizes and a finite rim, got {inner_size}, {rim_height}")
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = g[:, :2] - pose[:2]
    u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return (np.abs(u) <= ix) & (np.abs(v) <= iy) & (g[:, 2] <= table_z + rim_height)


def collected_fractions(grains_end, grain_area, pan_pose, observed=None, **pan) -> np.ndarray:
    """Per dust area (2,): the fraction of its grains (``grain_area (G,)`` int, 0 or 1: the area a
    grain started in) that :func:`dust_in_pan` finds in the pan; NaN for an area without grains or
    marked absent in ``observed`` ((4,) frame flags or (2,) area flags). ``pan``: the pan geometry
    keywords of :func:`dust_in_pan`."""
    inside = dust_in_pan(grains_end, pan_pose, **pan)
    area = np.asarray(grain_area)
    if area.shape != inside.shape:
        raise ValueError(f"grain_area: expected shape {inside.shape}, got {area.shape}")
    present = np.ones(2, bool)
    if observed is not None:
        obs = np.asarray(observed, dtype=bool)
        present = obs[-2:] if obs.shape in ((4,), (2,)) else present
    out = np.full(2, np.nan)
    for j in range(2):
        if present[j] and np.any(area == j):
            out[j] = float(inside[area == j].mean())
    return out


def physical_success(fractions, threshold: float = SUCCESS_FRACTION) -> bool:
    """A reproduction succeeds when every present area (finite entry of ``fractions (2,)``) has at least
    ``threshold`` of its grains in the pan. With no area present the condition holds vacuously (True:
    there was nothing to collect; the experiment reports that case for what the robot did, not as a
    success of sweeping)."""
    f = np.asarray(fractions, dtype=np.float64)
    if f.shape != (2,):
        raise ValueError(f"fractions: expected shape (2,), got {f.shape}")
    present = np.isfinite(f)
    return bool(np.all(f[present] >= threshold))


# ---------------------------------------------------------------------------------------- geometry
def _ellipse_polygon(row, n: int = 24) -> np.ndarray:
    """Vertices (n, 2) of a dust ellipse ``row`` = [x, y, yaw, major, minor]."""
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    loc = np.stack([0.5 * row[3] * np.cos(th), 0.5 * row[4] * np.sin(th)], -1)
    return loc @ rot_z(row[2])[:2, :2].T + row[:2]


def _pan_polygon(pan) -> np.ndarray:
    """Vertices (4, 2) of the pan's outer footprint (walls included), counter-clockwise."""
    hx, hy = 0.5 * PAN_INNER[0] + PAN_WALL, 0.5 * PAN_INNER[1] + PAN_WALL
    loc = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return loc @ rot_z(pan[2])[:2, :2].T + pan[:2]


def _polygon_gap(A: np.ndarray, B: np.ndarray) -> float:
    """Distance (m) between two convex polygons (n, 2), (m, 2); <= 0 if they overlap (separating axes)."""
    for P in (A, B):
        e = np.roll(P, -1, 0) - P
        nrm = np.stack([-e[:, 1], e[:, 0]], -1)
        pa, pb = A @ nrm.T, B @ nrm.T
        if np.any((pa.max(0) < pb.min(0)) | (pb.max(0) < pa.min(0))):
            break
    else:
        return -1.0

    def point_segments(P, Q):   # min distance of points P to the edges of Q
        a, b = Q, np.roll(Q, -1, 0)
        ab = b - a
        t = np.clip(np.einsum("pqd,qd->pq", P[:, None] - a, ab) / np.einsum("qd,qd->q", ab, ab), 0, 1)
        d = P[:, None] - (a + t[..., None] * ab)
        return np.sqrt((d ** 2).sum(-1)).min()
    return float(min(point_segments(A, B), point_segments(B, A)))


def situation_error(sit: Situation, reach=(0.35, 0.85), margin: float = 0.01,
                    dust_reach_min: float = DUST_REACH_MIN, path_reach=None) -> str | None:
    """The first problem of a situation (None if fine): wrong shapes, an object's footprint outside the
    reachable annulus ``reach`` (m from the base axis: a dust area's bounding circle, the pan's outer
    footprint corners and its nearest point), a dust centre nearer than ``dust_reach_min`` m to the base
    axis, objects closer than ``margin`` m to each other (ellipses as 24-gons, the pan's footprint), a
    point of the teacher's nominal sweep (:func:`teacher_waypoints`: on the table from dust 1's sweep
    start to the stop in the pan) outside ``path_reach`` (r_min, r_max) m from the base axis, if given
    (the samplers give ``PATH_REACH``; a case derived by removing an area is not re-checked)."""
    pan, dust = np.asarray(sit.pan, dtype=np.float64), np.asarray(sit.dust, dtype=np.float64)
    if pan.shape != (3,) or not np.all(np.isfinite(pan)):
        return f"situation.pan: expected 3 finite numbers [x, y, yaw], got {pan}"
    if dust.shape != (2, 5):
        return f"situation.dust: expected shape (2, 5), got {dust.shape}"
    polys = [("pan", _pan_polygon(pan))]
    near, far = rect_reach(*pan, 0.5 * PAN_INNER[0] + PAN_WALL, 0.5 * PAN_INNER[1] + PAN_WALL)   # as the scene checks it
    if far > reach[1] or near < reach[0]:
        return f"situation.pan: at ({pan[0]:.3f}, {pan[1]:.3f}) m is outside the reachable workspace"
    for j in range(2):
        if np.all(np.isnan(dust[j])):
            continue
        if not np.all(np.isfinite(dust[j])) or not (dust[j, 3] >= dust[j, 4] > 0):
            return f"situation.dust[{j}]: expected finite [x, y, yaw, major >= minor > 0] or all NaN, got {dust[j]}"
        d, r = float(np.hypot(*dust[j, :2])), 0.5 * dust[j, 3]
        if d - r < reach[0] or d + r > reach[1] or d < dust_reach_min:
            return f"situation.dust{j + 1}: at ({dust[j, 0]:.3f}, {dust[j, 1]:.3f}) m is outside the reachable workspace"
        polys.append((f"dust{j + 1}", _ellipse_polygon(dust[j])))
    for i, (na, A) in enumerate(polys):
        for nb, B in polys[i + 1:]:
            if _polygon_gap(A, B) < margin:
                return f"situation: objects {na!r} and {nb!r} overlap"
    if path_reach is not None and np.isfinite(dust[:, 0]).any():   # where the broom goes on the table
        W = teacher_waypoints(Situation(pan, dust), vary=False)
        r = np.hypot(W[2:-2, 0], W[2:-2, 1])
        if r.min() < path_reach[0] or r.max() > path_reach[1]:
            return (f"situation: the sweep reaches {r.min():.3f}..{r.max():.3f} m from the base axis, outside "
                    f"{path_reach[0]:.2f}..{path_reach[1]:.2f} m where the WAM holds the broom upright on the table")
    return None


def frames_from_scene(scene: Scene, observed: Sequence[bool], dtype=torch.float64) -> Frames:
    """Frames (4.2.1) from the object poses PyBullet holds: A (4, 5, 5), b (4, 5), mask (4,).
    Unobserved frames have NaN A, b (never read)."""
    observed = list(map(bool, observed))
    if len(observed) != len(FRAME_NAMES):
        raise ValueError(f"observed: expected {len(FRAME_NAMES)} flags (frames {FRAME_NAMES}), got {len(observed)}")
    A = np.full((4, 5, 5), np.nan)
    b = np.full((4, 5), np.nan)
    A[0], b[0] = np.eye(5), 0.0
    for j, name in enumerate(FRAME_NAMES[1:], start=1):
        if not observed[j]:
            continue
        R, p = scene.object_pose(name)
        A[j] = np.eye(5)
        A[j, 1:4, 1:4] = R
        b[j] = np.r_[0.0, p, yaw_of(R)]
    return Frames(torch.as_tensor(A, dtype=dtype), torch.as_tensor(b, dtype=dtype), torch.as_tensor(observed))


def _wrap_pi(a):
    """Distance of angles to 0 modulo pi (a flat broom head is symmetric): (...,) -> [0, pi/2]."""
    return np.abs((np.asarray(a) + np.pi / 2) % np.pi - np.pi / 2)


def visit_test(x, sit: Situation, radius: float = 0.5 * MINOR_RANGE[0],
               yaw_tol: float = float(np.arcsin(MINOR_RANGE[0] / HEAD_WIDTH)), table_z: float = TABLE_Z,
               contact_height: float = 0.02) -> dict:
    """The geometric visit test (a diagnostic, not the success test) of a path ``x (T, 4)`` = [x1, x2,
    x3, yaw] in ``sit``: the tool point passes within ``radius`` m of every present dust area's centre
    in the table plane, at most ``contact_height`` m above the table, with the area's yaw (within
    ``yaw_tol`` modulo pi), in order, and ends inside the pan's inner footprint with the pan's yaw.
    Returns {"visited", "visits" (index of the first pass over each present area, NaN if none, None
    if absent), "in_pan", "order_ok"}."""
    x = np.asarray(x, dtype=np.float64)
    visits = []
    for j in range(2):
        if not sit.observed[2 + j]:
            visits.append(None)
            continue
        c, yaw = sit.dust[j, :2], sit.dust[j, 2]
        over = ((np.hypot(*(x[:, :2] - c).T) < radius) & (x[:, 2] - table_z < contact_height)
                & (_wrap_pi(x[:, 3] - yaw) < yaw_tol))
        visits.append(float(np.argmax(over)) if over.any() else np.nan)
    loc = rot_z(sit.pan[2])[:2, :2].T @ (x[-1, :2] - sit.pan[:2])
    in_pan = bool(abs(loc[0]) <= PAN_INNER[0] / 2 and abs(loc[1]) <= PAN_INNER[1] / 2
                  and _wrap_pi(x[-1, 3] - sit.pan[2]) < yaw_tol)
    times = [v for v in visits if v is not None]
    order_ok = all(np.isfinite(times)) and all(a < b for a, b in zip(times, times[1:]))
    return {"visited": bool(order_ok and in_pan), "visits": visits, "in_pan": in_pan, "order_ok": bool(order_ok)}


def teacher_waypoints(sit: Situation, random_state=0, vary: bool = True) -> np.ndarray:
    """The teacher's tool-point waypoints (11, 4) ``[x1, x2, x3, yaw]`` for ``sit``, one per end of
    the segments of ``DURATIONS``: start, hold; above dust 1's sweep start; down onto the table
    (``PRESS`` below its top) ``LAND_MARGIN`` behind dust 1; across its minor axis (head along its
    major axis) to ``SWEEP_MARGIN`` after the ellipse; on the table to dust 2's sweep start (carrying
    dust 1's pile); across dust 2; on, across the pan's lip, until the head is ``PAST_LIP`` past it
    (head across the pan's width, its yaw); on to ``STOP_PAST_LIP`` past it; up by ``H_UP``; hold. An
    absent area's sweep is done where the area would be relative to its neighbours: dust 1 0.25 m
    before dust 2 along dust 2's sweep direction, dust 2 half way between dust 1 and the pan's lip (the
    path stays the same line). With both areas absent the teacher stays put: every waypoint is the
    (varied) start (beyond the thesis, its Ch. 6: "it would be desirable for the system not to do
    anything and stay put").

    Parameters
    ----------
    sit : Situation
        The layout (pan (3,), dust (2, 5), observed (4,)).
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The teacher's amplitude variation (start, heights, sweep offsets, margins, yaws;
        :func:`~torch_tpgmm.core.validation.numpy_rng`: an int draws the same variation at every call,
        a NumPy generator is used as it is and advances, so one stream can be threaded through the
        teacher's helpers).
    vary : bool, default True
        Vary the plan; ``False``: the nominal plan (``random_state`` is checked, nothing is drawn).

    Returns
    -------
    numpy.ndarray (11, 4)
        The waypoints, float64.

    Raises
    ------
    ValueError
        Naming ``random_state`` or ``vary`` when not one of the above.
    """
    vary = check_bool(vary, "vary")
    if vary:
        rng = numpy_rng(random_state)
    elif not isinstance(random_state, np.random.Generator):
        check_random_state(random_state)
    g = (lambda s: rng.normal(0.0, s)) if vary else (lambda s: 0.0)
    start = START + np.r_[g(0.008), g(0.008), g(0.004), g(0.02)]
    pan = np.asarray(sit.pan, dtype=np.float64)
    n_p = sweep_direction(pan[2])
    lip = pan[:2] - n_p * (0.5 * PAN_INNER[1])
    rows = [None, None]
    for j in range(2):
        if sit.observed[2 + j]:
            rows[j] = np.asarray(sit.dust[j], dtype=np.float64)
    if rows[0] is None and rows[1] is None:    # nothing to sweep: the teacher holds the broom at its start
        return np.repeat(start[None], len(DURATIONS) + 1, axis=0)
    if rows[0] is None:
        r = rows[1].copy()
        r[:2] = r[:2] - 0.25 * sweep_direction(r[2])
        r[4] = np.mean(MINOR_RANGE)
        rows[0] = r
    if rows[1] is None:
        r = rows[0].copy()
        r[:2] = 0.5 * (rows[0][:2] + lip)
        r[2] = 0.5 * (rows[0][2] + pan[2])
        r[4] = np.mean(MINOR_RANGE)
        rows[1] = r
    z = -PRESS
    W = [start, start.copy()]
    for j in range(2):
        c, yaw, minor = rows[j][:2], rows[j][2] + g(0.03), rows[j][4]
        n_j = sweep_direction(rows[j][2])
        back = 0.5 * minor + (LAND_MARGIN if j == 0 else SWEEP_MARGIN) * (1.0 + g(0.15))
        front = 0.5 * minor + SWEEP_MARGIN * (1.0 + g(0.15))
        lat = g(0.005) * sweep_direction(rows[j][2] + np.pi / 2)      # along the head
        s, e = c + lat - back * n_j, c + lat + front * n_j
        if j == 0:
            W.append(np.r_[s, H_UP + g(0.004), yaw])
        W += [np.r_[s, z + g(0.001), yaw], np.r_[e, z + g(0.001), yaw]]
    yaw_p = pan[2] + g(0.02)
    lat = g(0.005) * sweep_direction(pan[2] + np.pi / 2)
    W.append(np.r_[lip + lat + (PAST_LIP + g(0.005)) * n_p, z + g(0.001), yaw_p])
    inside = lip + lat + (STOP_PAST_LIP + g(0.005)) * n_p
    W.append(np.r_[inside, z + g(0.001), yaw_p])
    W.append(np.r_[inside, H_UP + g(0.004), yaw_p])
    W.append(W[-1].copy())
    return np.array(W)


# ---------------------------------------------------------------------------------------- the task
class SweepingTask:
    """The dust-sweeping task on a :class:`Scene` (module docstring): sampler, scene building with
    the grains, the scripted teacher, frames. ``random_state`` drives the situation sampler
    (``self.rng``) and a new scene's simulator; the grains' placement and the teacher's variations take
    their own ``random_state`` (:meth:`build`, :meth:`demonstrate`), so that any reproduction or
    demonstration can be run alone, in any order or process, with the same result.

    Parameters
    ----------
    scene : Scene, optional
        The scene to work in (default: a new WAM scene without robot collision shapes, the task's
        table height and solver passes).
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The task's randomness, reduced to one integer ``self.seed``
        (:func:`~torch_tpgmm.core.validation.int_seed`: an int is used as it is; a generator gives one
        draw): the situation sampler is ``numpy.random.default_rng(self.seed)``, a new scene's
        simulator gets ``random_state=self.seed``, and the experiments derive their per-job streams from
        ``self.seed`` (``[seed, 100 + index, attempt]`` and the like).
    n_grains : int, default N_GRAINS
        Grains per dust area (0: none).

    Raises
    ------
    ValueError
        Naming ``random_state`` when not one of the above.
    """

    n_frames, n_features, n_components, n_demos = 4, 5, 6, 6
    frame_names = FRAME_NAMES

    def __init__(self, scene: Scene | None = None, random_state=0, n_grains: int = N_GRAINS):
        seed = int_seed(random_state)
        if scene is None:
            # the robot's links need no collision shapes: only the held broom touches anything
            scene = Scene(sim=RobotSim("wam", random_state=seed, collision=False), table_z=TABLE_Z,
                          solver_iterations=SOLVER_ITERATIONS)
        self.scene = scene
        if self.scene.tool is None:
            self.scene.add_tool("broom", length=0.15, width=HEAD_WIDTH, tilt=TILT, tilt_axis="x", held=True,
                                head=(HEAD_DEPTH, HEAD_HEIGHT),
                                head_mass=HEAD_MASS, contact_stiffness=CONTACT_STIFFNESS,
                                contact_damping=CONTACT_DAMPING, friction=HEAD_FRICTION)
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.n_grains = int(n_grains)
        self.durations = DURATIONS.copy()
        self.duration = float(self.durations.sum())
        self.grain_ids: List[List[int]] = [[], []]

    # ------------------------------------------------------------------------------ situations
    @staticmethod
    def layout(phi: float, psi: float, rho: float, along, across, yaw, sizes) -> Situation:
        """A situation from layout parameters: the line ``x = LINE_X + rho`` (sweep along +y) with the
        objects at ``ALONG + along`` (3,) on it (dust 1, dust 2, pan), ``across`` (3,) m off it, yaws
        ``yaw`` (3,) rad; the whole turned by ``psi`` rad about dust 2's nominal position
        ``(LINE_X, ALONG["dust2"])``, then by ``phi`` rad about the base axis; ``sizes`` (2, 2) = (major,
        minor) of the two areas."""
        along, across, yaw = (np.asarray(v, dtype=np.float64) for v in (along, across, yaw))
        R, Rl = rot_z(phi)[:2, :2], rot_z(psi)[:2, :2]
        pivot = np.array([LINE_X, ALONG["dust2"]])
        pts = [R @ (pivot + Rl @ (np.array([LINE_X + rho + across[i], ALONG[k] + along[i]]) - pivot))
               for i, k in enumerate(("dust1", "dust2", "pan"))]
        dust = np.stack([np.r_[pts[j], phi + psi + yaw[j], sizes[j][0], sizes[j][1]] for j in range(2)])
        return Situation(np.r_[pts[2], phi + psi + yaw[2]], dust)

    def _draw(self, rng, rng_range, phi=None, psi=None, rho=None) -> Situation:
        g = lambda s, n=3: rng.uniform(-np.asarray(s, dtype=np.float64), s, n)   # s: one half-range or one per object
        phi = rng.uniform(-rng_range["phi"], rng_range["phi"]) if phi is None else phi
        psi = rng.uniform(-rng_range["psi"], rng_range["psi"]) if psi is None else psi
        rho = rng.uniform(-rng_range["rho"], rng_range["rho"]) if rho is None else rho
        sizes = [(rng.uniform(*MAJOR_RANGE), rng.uniform(*MINOR_RANGE)) for _ in range(2)]
        return self.layout(phi, psi, rho, g(rng_range["along"]), g(rng_range["across"]), g(rng_range["yaw"]), sizes)

    def sample_demonstrations(self, n: int = 6, n_missing: int = 2) -> List[Situation]:
        """``n`` situations of the demonstration region (``DEMO_RANGE``), the layout's two rotations and
        its offset spread across it (a Latin hypercube: each takes one value in each of ``n`` equal slices
        of its range, in random order; a situation that is not feasible is redrawn in its own slices,
        the whole set if one of them finds none), the rest uniform; in ``n_missing`` of them (the last
        ones) one dust area is absent (alternately dust 1, dust 2)."""
        rng = self.rng
        keys = ("phi", "psi", "rho")
        for _ in range(100):
            cells = np.stack([rng.permutation(n) for _ in keys], -1)
            sits = []
            for i in range(n):
                for _ in range(200):
                    u = (cells[i] + rng.uniform(0, 1, len(keys))) * 2 / n - 1
                    sit = self._draw(rng, DEMO_RANGE, *(u[k] * DEMO_RANGE[key] for k, key in enumerate(keys)))
                    if i >= n - n_missing:
                        sit = sit.without((n - 1 - i) % 2)
                    if situation_error(sit, self.scene.reach, path_reach=PATH_REACH) is None:
                        sits.append(sit)
                        break
                else:
                    break
            if len(sits) == n:
                return sits
        raise ValueError(f"n: could not place {n} feasible demonstration situations")  # pragma: no cover

    def redraw_demonstration(self, demos: Sequence[Situation], i: int) -> Situation:
        """A replacement for ``demos[i]`` (a situation the teacher could not sweep): a feasible layout
        drawn uniformly in the demonstration region (``DEMO_RANGE``) from ``self.rng``, with the dust
        areas that are absent in ``demos[i]`` absent."""
        if not 0 <= i < len(demos):
            raise ValueError(f"i: expected 0 <= i < {len(demos)}, got {i}")
        for _ in range(1000):
            sit = self._draw(self.rng, DEMO_RANGE)
            for j in range(2):
                if not demos[i].observed[2 + j]:
                    sit = sit.without(j)
            if situation_error(sit, self.scene.reach, path_reach=PATH_REACH) is None:
                return sit
        raise ValueError("demos: no feasible replacement situation found")  # pragma: no cover

    def sample_new(self, demos: Sequence[Situation], n: int, region: str) -> List[Situation]:
        """``n`` new situations: ``region`` "interpolation" (layouts drawn in the demonstration region,
        kept when the pan and every dust area lie inside the convex hull of the positions that object
        was demonstrated at) or "extrapolation" (layouts drawn in ``EXTRAP_RANGE``, kept when every dust
        area lies outside the convex hull of its demonstrated positions and every object's yaw within
        ``YAW_EXTRA`` rad of the yaws it was demonstrated with); reachable, not overlapping."""
        from scipy.spatial import Delaunay
        if region not in ("interpolation", "extrapolation"):
            raise ValueError(f"region: expected 'interpolation' or 'extrapolation', got {region!r}")
        rng = self.rng
        hulls = [Delaunay(np.array([d.pan[:2] for d in demos]))]
        hulls += [Delaunay(np.array([d.dust[j, :2] for d in demos if d.observed[2 + j]])) for j in range(2)]
        yaws = [np.array([d.pan[2] for d in demos])] + [np.array([d.dust[j, 2] for d in demos if d.observed[2 + j]])
                                                        for j in range(2)]
        out: List[Situation] = []
        for _ in range(100000):
            if len(out) == n:
                break
            sit = self._draw(rng, DEMO_RANGE if region == "interpolation" else EXTRAP_RANGE)
            pts = [sit.pan[:2], sit.dust[0, :2], sit.dust[1, :2]]
            ins = [h.find_simplex(p[None])[0] >= 0 for h, p in zip(hulls, pts)]
            ys = [sit.pan[2], sit.dust[0, 2], sit.dust[1, 2]]
            ok = all(ins) if region == "interpolation" else not (ins[1] or ins[2]) and all(
                y.min() - YAW_EXTRA <= v <= y.max() + YAW_EXTRA for y, v in zip(yaws, ys))
            if ok and situation_error(sit, self.scene.reach, path_reach=PATH_REACH) is None:
                out.append(sit)
        if len(out) < n:  # pragma: no cover
            raise ValueError(f"region: could not sample {n} {region} situations")
        return out

    # ------------------------------------------------------------------------------ scene
    def build(self, sit: Situation, grains: bool = True, grain_random_state=0) -> None:
        """Put the situation's objects on the table: the recessed pan, each present dust area (a decal,
        no collision) and, with ``grains``, its ``n_grains`` loose flat grains, asleep until the broom
        comes near (:meth:`Scene.update_loose`).

        Parameters
        ----------
        sit : Situation
            The layout.
        grains : bool, default True
            Put the grains down.
        grain_random_state : None, int, torch.Generator or numpy.random.Generator, default 0
            The grains' placement, dust 1's then dust 2's (:func:`~torch_tpgmm.core.validation.numpy_rng`:
            an int places the same grains at every build; a NumPy generator is used as it is, e.g.
            ``numpy.random.default_rng([seed, 200 + index])`` as the experiments derive it).

        Raises
        ------
        ValueError
            Naming the problem for overlapping or unreachable objects; naming ``grain_random_state``
            when not one of the above.
        """
        err = situation_error(sit, self.scene.reach)
        if err is not None:
            raise ValueError(err)
        sc = self.scene
        sc.clear()
        sc.add_recessed_pan("pan", *sit.pan, inner=PAN_INNER, depth=PAN_DEPTH, rim=PAN_RIM, wall=PAN_WALL,
                            color=(0.72, 0.76, 0.82, 1.0))
        rng = numpy_rng(grain_random_state, "grain_random_state")
        self.grain_ids = [[], []]
        for j in range(2):
            if sit.observed[2 + j]:
                sc.add_ellipse(f"dust{j + 1}", *sit.dust[j], color=(0.55, 0.45, 0.33, 1.0))
                if grains and self.n_grains:
                    self.grain_ids[j] = sc.add_loose_bodies(
                        f"dust{j + 1}", self.n_grains, rng, size=GRAIN_SIZE, thickness=GRAIN_THICKNESS, mass=GRAIN_MASS,
                        friction=GRAIN_FRICTION, shape="flat", color=(0.12, 0.12, 0.12, 1.0), maximal=True,
                        fill=GRAIN_FILL)

    def grains(self) -> Tuple[np.ndarray, np.ndarray]:
        """World positions (G, 3) of the grains of the built scene as PyBullet holds them, and the area
        (G,) int each was put on (0: dust 1, 1: dust 2)."""
        p, cid = self.scene.p, self.scene.cid
        ids = [i for g in self.grain_ids for i in g]        # areas in order (a third one appended by a caller)
        pos = np.array([p.getBasePositionAndOrientation(i, physicsClientId=cid)[0] for i in ids]).reshape(-1, 3)
        return pos, np.repeat(np.arange(len(self.grain_ids)), [len(g) for g in self.grain_ids]).astype(np.int64)

    def collected(self, sit: Situation) -> np.ndarray:
        """:func:`collected_fractions` (2,) of the built scene's grains now (NaN for absent areas)."""
        pos, area = self.grains()
        return collected_fractions(pos, area, sit.pan, sit.observed, table_z=self.scene.table_z)

    def frames(self, observed: Sequence[bool]) -> Frames:
        """Frames (4.2.1) of the current scene (:func:`frames_from_scene`)."""
        return frames_from_scene(self.scene, observed)

    # ------------------------------------------------------------------------------ teacher
    def waypoints(self, sit: Situation, random_state=0, vary: bool = True) -> np.ndarray:
        """The teacher's waypoints (11, 4) for ``sit`` (:func:`teacher_waypoints`).

        Parameters
        ----------
        sit : Situation
            The layout.
        random_state : None, int, torch.Generator or numpy.random.Generator, default 0
            The teacher's variation (:func:`teacher_waypoints`).
        vary : bool, default True
            ``False``: the nominal plan.

        Returns
        -------
        numpy.ndarray (11, 4)

        Raises
        ------
        ValueError
            Naming ``random_state`` or ``vary``.
        """
        return teacher_waypoints(sit, random_state, vary)

    def demonstrate(self, sit: Situation, random_state=0, grains: bool = True, grain_random_state=0):
        """One kinesthetic demonstration in ``sit``: builds the scene (with the grains), varies timing
        (:func:`vary_timing`, 10 %) and amplitude (:meth:`waypoints`), adds a smooth tremor
        (1.5 mm, 0.01 rad), guides the gravity-compensated robot along the minimum-jerk hand path
        (:func:`record_kinesthetic`, recorded through FK at 100 Hz) while the scene's grains are
        managed (:meth:`Scene.update_loose` every 10 ms).

        Parameters
        ----------
        sit : Situation
            The layout.
        random_state : None, int, torch.Generator or numpy.random.Generator, default 0
            The teacher's variations and tremor, one stream through :meth:`waypoints`,
            :func:`vary_timing` and :func:`smooth_noise` (:func:`~torch_tpgmm.core.validation.numpy_rng`).
        grains : bool, default True
            Put the grains down.
        grain_random_state : None, int, torch.Generator or numpy.random.Generator, default 0
            The grains' placement (:meth:`build`).

        Returns
        -------
        rec : Recording
            The demonstration (100 Hz, through FK).
        collected : numpy.ndarray (2,)
            :func:`collected_fractions`, NaN for an absent area.

        Raises
        ------
        ValueError
            As :meth:`build`; naming ``random_state``.
        """
        rng = numpy_rng(random_state)
        self.build(sit, grains=grains, grain_random_state=grain_random_state)
        W = self.waypoints(sit, rng)
        dur = vary_timing(self.durations, rng, 0.1)
        dt = self.scene.sim.dt
        path = minimum_jerk(W, dur, dt)
        path += np.c_[smooth_noise(len(path), 3, rng, 0.0015, dt), smooth_noise(len(path), 1, rng, 0.01, dt)]
        path[:, 2] = np.maximum(path[:, 2], -2 * PRESS)      # the hand never presses more than twice as hard
        q0 = start_posture(self.scene, path[0, :3], float(path[0, 3]))
        rec = record_kinesthetic(self.scene, path, q0, wrist_stiffness=TEACHER_WRIST_STIFFNESS, manage_loose=True)
        return rec, self.collected(sit)
