"""Rolling out a pizza dough with the Barrett WAM (thesis 3.2, Figs. 3.2-3.6), in PyBullet.

The task: move the rolling pin from its initial pose to the centre of an elliptic dough,
roll it back and forth along the dough's **minor** axis (to make the dough circular), then
lift it. Input ``t``, output the pin position ``x (3,)``: ``D = 1 + 3``; two frames
(``P = 2``), exactly as (3.2)::

    A_{n,1} = I (4 x 4),              b_{n,1} = 0                (robot)
    A_{n,2} = blockdiag(1, R_n),      b_{n,2} = [0, p_n]         (dough; time not modulated)

with ``p_n`` the dough position and ``R_n`` its rotation (a yaw ``angle`` about the
vertical), read back from the PyBullet body (:meth:`PizzaScene.dough_frames`). The thesis's
settings: 4 demonstrations, K = 6 (:data:`SETTINGS`).

What lives here (the task layer: it imports ``sim`` and the models, nothing imports it
from below):

- the **scene** (:class:`PizzaScene`, on the shared :class:`~.scene.Scene`): a table, the dough
  as an elliptic cylinder (a convex mesh, with collision geometry) and the rolling pin on the
  WAM's tool (kinematic: no force is applied to the dough, as in the thesis's experiment);
- situations ``dough = [x, y, angle, major, minor]`` (m, rad, full axis lengths in m),
  checked by :func:`check_dough` (on the table, clear of the robot's base, reachable with
  the pin horizontal: otherwise ``ValueError`` naming ``dough``) and drawn by the seeded
  :func:`sample_situations` in three regions: ``demo`` (the box the demonstrations come
  from), ``interp`` (inside the convex hull of the demonstrated dough positions, angle and
  axes inside the demonstrated ranges) and ``extrap`` (outside the hull by at least
  ``EXTRAP_MARGIN``, still reachable);
- the **kinesthetic teacher** (:func:`teacher_waypoints`): minimum-jerk segments through the
  task's waypoints with per-demonstration timing and amplitude variation and a small smooth
  tremor, guiding the gravity-compensated WAM through the shared :mod:`.teacher`
  (:func:`~.teacher.record_kinesthetic`), recorded at 100 Hz from the joint states through FK
  (:meth:`PizzaScene.record_demonstration`);
- **reproduction** (:meth:`PizzaScene.execute`, the shared :func:`~.execute.reproduce`): the
  attractor (TP-GMR (3.8)-(3.9) per control step, or any method's regressed mean) and a
  stiffness from its precision drive the virtual spring-damper (3.14)-(3.15) realised by
  task-space impedance control at 1 kHz, the pin kept horizontal (tool z down) with its axis
  along the dough's major axis (the controller's wrench, not learned: D = 3 + t);
- the **surface elongation score** of Fig. 3.6 (:func:`elongation_score`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Sequence, Tuple

import numpy as np
import torch

from ..mixtures.frames import Frames
from .execute import Reproduction, reproduce
from .render import Camera, snapshot
from .scene import Scene
from .teacher import minimum_jerk, record_kinesthetic, smooth_noise, start_posture, vary_timing
from ..core.validation import numpy_rng

__all__ = ["SETTINGS", "TABLE_Z", "DOUGH_THICKNESS", "TOOL_LENGTH", "PIN_LENGTH", "START", "DURATION",
           "SAMPLE_DT", "check_dough", "sample_situations", "in_hull", "frames_from_poses", "yaw_rotation",
           "dough_outline", "minimum_jerk", "teacher_waypoints", "elongation_score", "surface_mask",
           "PizzaScene", "PizzaDemo", "task_data"]

# ------------------------------------------------------------------------------ constants
SETTINGS = {"n_demos": 4, "n_frames": 2, "n_features": 4, "n_components": 6}  # thesis 3.2: M=4, P=2, D=3+t, K=6
TABLE_Z = 0.0                # worktop height (m), the WAM's base stands on it
TABLE_EXTENT = ((-0.3, 1.0), (-0.55, 0.55))  # worktop x, y ranges (m); the WAM stands on it at the origin
DOUGH_THICKNESS = 0.02       # m
PIN_LENGTH = 0.32            # m (the shared rolling-pin tool: radius 0.02 m)
TOOL_LENGTH = 0.15           # m from the flange to the tool point (the pin's lowest line)
BASE_CLEARANCE = 0.30        # m: no dough point closer than this to the robot's vertical axis
REACH_RADIUS = (0.33, 0.82)  # m: horizontal distance of every dough point from the robot's axis
START = np.array([0.38, 0.0, 0.32])  # the pin's nominal initial position (m)
DURATION = 8.0               # s
SAMPLE_DT = 0.01             # s (100 Hz)
SURFACE_Z = TABLE_Z + DOUGH_THICKNESS  # tool-point height when the pin lies on the dough
SURFACE_TOL = 0.01           # m: a datapoint is "on the dough surface" below SURFACE_Z + SURFACE_TOL
DEMO_BOX = ((0.50, 0.62), (-0.14, 0.14))  # x, y ranges (m) of the demonstrated dough positions
DEMO_ANGLE = (-0.6, 0.6)     # rad, yaw of the major axis in the demonstrations
DEMO_AXES = ((0.18, 0.24), (0.10, 0.14))  # major, minor (full lengths, m)
EXTRAP_MARGIN = 0.04         # m outside the hull of the demonstrated positions
EXTRAP_BOX = ((0.40, 0.76), (-0.36, 0.36))


def yaw_rotation(angle) -> np.ndarray:
    """Rotation about the vertical: angle (...) -> R_z (..., 3, 3)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _as_dough(dough, name: str = "dough") -> np.ndarray:
    d = np.asarray(dough, dtype=np.float64)
    if d.shape[-1:] != (5,):
        raise ValueError(f"{name}: expected [x, y, angle, major, minor] (..., 5), got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return d


def dough_outline(dough, n: int = 64) -> np.ndarray:
    """Points on the dough's ellipse (top view): dough (5,) -> (n, 2) world x, y (m)."""
    x, y, a, major, minor = _as_dough(dough)
    th = np.linspace(0.0, 2.0 * np.pi, n)
    loc = np.stack([0.5 * major * np.cos(th), 0.5 * minor * np.sin(th)], -1)
    return loc @ yaw_rotation(a)[:2, :2].T + np.array([x, y])


def check_dough(dough, name: str = "dough") -> np.ndarray:
    """Validate one situation ``[x, y, angle, major, minor]``; return it as (5,) float64.

    Raises ValueError naming ``name`` when the axes are not ``major >= minor > 0`` (and at
    most 0.4 m), the dough leaves the worktop, overlaps the robot's base (a point closer
    than ``BASE_CLEARANCE`` to its vertical axis) or lies outside the reachable workspace
    (a point beyond ``REACH_RADIUS`` horizontally from the robot's axis).
    """
    d = _as_dough(dough, name)
    if d.shape != (5,):
        raise ValueError(f"{name}: expected one situation (5,), got shape {d.shape}")
    x, y, a, major, minor = d
    if not (0.0 < minor <= major <= 0.4):
        raise ValueError(f"{name}: axes must satisfy 0 < minor <= major <= 0.4 m, got major={major}, minor={minor}")
    pts = dough_outline(d, 90)
    r = np.linalg.norm(pts, axis=-1)
    (x0, x1), (y0, y1) = TABLE_EXTENT
    if r.min() < BASE_CLEARANCE:
        raise ValueError(f"{name}: the dough at ({x:.3f}, {y:.3f}) overlaps the robot's base "
                         f"(closest point {r.min():.3f} m from its axis, need >= {BASE_CLEARANCE} m)")
    if pts[:, 0].min() < x0 or pts[:, 0].max() > x1 or pts[:, 1].min() < y0 or pts[:, 1].max() > y1:
        raise ValueError(f"{name}: the dough at ({x:.3f}, {y:.3f}) leaves the worktop {TABLE_EXTENT}")
    if r.min() < REACH_RADIUS[0] or r.max() > REACH_RADIUS[1]:
        raise ValueError(f"{name}: the dough at ({x:.3f}, {y:.3f}) is outside the reachable workspace "
                         f"(its points span {r.min():.3f}-{r.max():.3f} m from the robot's axis, "
                         f"reachable with the pin horizontal: {REACH_RADIUS[0]}-{REACH_RADIUS[1]} m)")
    return d


def in_hull(points, hull_points) -> np.ndarray:
    """True where points (N, 2) lie inside the convex hull of hull_points (M, 2) (M >= 3)."""
    from scipy.spatial import Delaunay

    return Delaunay(np.asarray(hull_points, dtype=np.float64)).find_simplex(np.asarray(points, dtype=np.float64)) >= 0


def _hull_distance(points, hull_points) -> np.ndarray:
    """Distance (N,) from points (N, 2) outside a convex hull to its boundary (0 inside)."""
    from scipy.spatial import ConvexHull

    H = np.asarray(hull_points, dtype=np.float64)
    v = H[ConvexHull(H).vertices]
    a, b = v, np.roll(v, -1, 0)
    P = np.asarray(points, dtype=np.float64)[:, None, :]
    ab = b - a
    s = np.clip(((P - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    d = np.linalg.norm(P - (a + s[..., None] * ab), axis=-1).min(-1)
    return np.where(in_hull(points, H), 0.0, d)


def sample_situations(region: str, n: int, random_state=0, demo_doughs=None, max_tries: int = 20000) -> np.ndarray:
    """Random situations (n, 5) ``[x, y, angle, major, minor]``, each passing :func:`check_dough`.

    region "demo": positions uniform in ``DEMO_BOX``, angles in ``DEMO_ANGLE``, axes in
    ``DEMO_AXES`` (the first four are spread over the box's quadrants, so that their hull
    covers it); "interp": position inside the convex hull of ``demo_doughs``' positions,
    angle and axes inside their ranges; "extrap": position in ``EXTRAP_BOX`` at least
    ``EXTRAP_MARGIN`` outside the hull, angle anywhere in (-pi/2, pi/2], axes in ``DEMO_AXES``.

    Parameters
    ----------
    region : {"demo", "interp", "extrap"}
    n : int
        Number of situations (>= 0).
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The draws (:func:`~torch_tpgmm.core.validation.numpy_rng`: an int draws the same numbers at
        every call, a generator advances).
    demo_doughs : array (M, 5), optional
        The demonstrations' situations (``"interp"``, ``"extrap"``).
    max_tries : int, default 20000
        Candidate draws in all (interp / extrap) before giving up.

    Returns
    -------
    ndarray (n, 5)

    Raises
    ------
    ValueError
        Naming ``region``, ``n``, ``demo_doughs`` (missing, fewer than 3) or ``random_state``; naming
        ``region`` when ``max_tries`` draws gave fewer than ``n`` valid situations.
    """
    if region not in ("demo", "interp", "extrap"):
        raise ValueError(f"region: expected 'demo', 'interp' or 'extrap', got {region!r}")
    if not (isinstance(n, (int, np.integer)) and n >= 0):
        raise ValueError(f"n: expected a non-negative integer, got {n!r}")
    rng = numpy_rng(random_state)
    (mj0, mj1), (mn0, mn1) = DEMO_AXES
    out = []
    if region == "demo":
        (x0, x1), (y0, y1) = DEMO_BOX
        for k in range(n):
            qx, qy = (k % 2, (k // 2) % 2) if k < 4 else (rng.uniform(), rng.uniform())
            fx = 0.5 * qx + 0.5 * rng.uniform() if k < 4 else qx
            fy = 0.5 * qy + 0.5 * rng.uniform() if k < 4 else qy
            out.append([x0 + fx * (x1 - x0), y0 + fy * (y1 - y0), rng.uniform(*DEMO_ANGLE),
                        rng.uniform(mj0, mj1), rng.uniform(mn0, mn1)])
        return np.array([check_dough(d) for d in out]).reshape(n, 5)
    if demo_doughs is None:
        raise ValueError("demo_doughs: the interpolation / extrapolation regions are defined by the demonstrated doughs")
    demo = _as_dough(demo_doughs, "demo_doughs").reshape(-1, 5)
    if len(demo) < 3:
        raise ValueError("demo_doughs: need at least 3 demonstrated doughs for a convex hull")
    H = demo[:, :2]
    lo, hi = demo.min(0), demo.max(0)
    for _ in range(max_tries):
        if len(out) == n:
            break
        if region == "interp":
            xy = rng.uniform(lo[:2], hi[:2])
            if not in_hull(xy[None], H)[0]:
                continue
            cand = [xy[0], xy[1], rng.uniform(lo[2], hi[2]), rng.uniform(lo[3], hi[3]), rng.uniform(lo[4], hi[4])]
        else:
            (x0, x1), (y0, y1) = EXTRAP_BOX
            xy = rng.uniform([x0, y0], [x1, y1])
            if _hull_distance(xy[None], H)[0] < EXTRAP_MARGIN:
                continue
            cand = [xy[0], xy[1], rng.uniform(-0.5 * np.pi, 0.5 * np.pi), rng.uniform(mj0, mj1), rng.uniform(mn0, mn1)]
            if cand[4] > cand[3]:
                cand[3], cand[4] = cand[4], cand[3]
        try:
            out.append(check_dough(cand))
        except ValueError:
            continue
    if len(out) < n:
        raise ValueError(f"region: could only draw {len(out)} of {n} valid {region!r} situations")
    return np.array(out).reshape(n, 5)


# ------------------------------------------------------------------------------ frames (3.2)
def frames_from_poses(positions, rotations, dtype=torch.float64):
    """Task frames (3.2) from dough poses.

    positions (M, 3) dough positions ``p_n`` (m), rotations (M, 3, 3) ``R_n``
    -> ``A (M, 2, 4, 4)``, ``b (M, 2, 4)``: frame 1 (robot) ``A = I, b = 0``; frame 2
    (dough) ``A = blockdiag(1, R_n)``, ``b = [0, p_n]`` (time is not modulated).
    Raises ValueError naming ``positions`` / ``rotations`` on wrong shapes, non-finite
    values or a rotation that is not orthonormal with det +1 (to 1e-6).
    """
    p = np.asarray(positions, dtype=np.float64)
    R = np.asarray(rotations, dtype=np.float64)
    if p.ndim != 2 or p.shape[-1] != 3:
        raise ValueError(f"positions: expected (M, 3) dough positions, got shape {p.shape}")
    if R.shape != (len(p), 3, 3):
        raise ValueError(f"rotations: expected ({len(p)}, 3, 3) to match positions, got shape {R.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
        raise ValueError("positions: dough poses contain NaN or Inf")
    if np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max() > 1e-6 or np.any(np.linalg.det(R) < 0):
        raise ValueError("rotations: not rotation matrices")
    M = len(p)
    A = np.zeros((M, 2, 4, 4))
    A[:, 0] = np.eye(4)
    A[:, 1, 0, 0] = 1.0
    A[:, 1, 1:, 1:] = R
    b = np.zeros((M, 2, 4))
    b[:, 1, 1:] = p
    return torch.as_tensor(A, dtype=dtype), torch.as_tensor(b, dtype=dtype)


# ------------------------------------------------------------------------------ teacher
NOMINAL_SEGMENTS = np.array([2.2, 0.6, 0.6, 1.0, 1.0, 1.0, 0.6, 1.0])  # s, scaled to the duration


def teacher_waypoints(dough, random_state=0, variability: float = 1.0,
                      duration: float = DURATION) -> Tuple[np.ndarray, np.ndarray]:
    """The teacher's plan for one dough: waypoints (W, 4) ``[x1, x2, x3, yaw]`` of the tool point
    (the pin's lowest line, :mod:`.scene` conventions) and segment durations (W - 1,) s.

    Start (``START`` with a few cm of variation), above the dough centre, down onto the
    surface, back and forth twice along the minor axis (amplitude 0.4 of the minor axis
    beyond the centre on each side, varied by +-15 %), back to the centre, lift 0.15 m; the
    pin's yaw along the dough's major axis throughout. Segment durations vary by
    :func:`~.teacher.vary_timing` (10 %) and sum to ``duration - 0.3`` s (0.3 s of rest at the
    end). ``variability=0``: the nominal plan.

    Parameters
    ----------
    dough : array (5,)
        ``[x, y, angle, major, minor]`` (:func:`check_dough`).
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The variations (:func:`~torch_tpgmm.core.validation.numpy_rng`: an int draws the same numbers at
        every call, a generator advances).
    variability : float, default 1.0
        Scale of the variations (0: the nominal plan).
    duration : float, default DURATION
        Total duration (s).

    Returns
    -------
    waypoints : ndarray (W, 4)
    durations : ndarray (W - 1,)
    """
    x, y, a, major, minor = check_dough(dough)
    rng = numpy_rng(random_state)
    v = float(variability)
    c = np.array([x, y, SURFACE_Z])
    u_minor = yaw_rotation(a)[:, 1]  # the minor axis direction (the local y axis)
    amp = 0.4 * minor * (1.0 + v * rng.uniform(-0.15, 0.15))
    start = START + v * rng.uniform(-0.03, 0.03, 3) * np.array([1.0, 1.0, 0.5])
    pts = [start, c + np.array([0.0, 0.0, 0.06]), c]
    pts += [c + sign * amp * u_minor for sign in (1, -1, 1, -1)]
    pts += [c, c + np.array([0.0, 0.0, 0.15])] * 1 + [c + np.array([0.0, 0.0, 0.15])]  # rest at the end
    seg = NOMINAL_SEGMENTS * ((duration - 0.3) / NOMINAL_SEGMENTS.sum())
    seg = vary_timing(seg, rng, 0.1 * v) if v > 0 else seg
    W = np.c_[np.array(pts), np.full(len(pts), a)]
    return W, np.r_[seg, 0.3]


# ------------------------------------------------------------------------------ elongation score
def surface_mask(path, dough, tol: float = SURFACE_TOL) -> np.ndarray:
    """True where the pin lies on the dough surface: path (T, 3) -> (T,) bool.

    On the surface = the pin axis above the ellipse (top view) and no higher than
    ``SURFACE_Z + tol`` (the pin touching the dough's top).
    """
    d = check_dough(dough)
    X = np.asarray(path, dtype=np.float64)
    loc = (X[:, :2] - d[:2]) @ yaw_rotation(d[2])[:2, :2]  # (T, 2) [major, minor] coordinates
    inside = (loc[:, 0] / (0.5 * d[3])) ** 2 + (loc[:, 1] / (0.5 * d[4])) ** 2 <= 1.0
    return inside & (X[:, 2] <= SURFACE_Z + tol)


def elongation_score(path, dough, tol: float = SURFACE_TOL) -> float:
    """Simulated surface elongation score (caption of Fig. 3.6), in m (higher is better).

    Over the datapoints on the dough surface (:func:`surface_mask`), the cumulated distance
    along the minor axis minus the cumulated distance along the major axis:
    ``sum_t |dv_t| - sum_t |du_t|`` with ``(u, v)`` the pin position in the dough's
    [major, minor] axes and ``d.`` the displacement between consecutive datapoints that are
    both on the surface. path (T, 3) world positions (m); dough (5,).
    """
    X = np.asarray(path, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or len(X) < 2:
        raise ValueError(f"path: expected (T >= 2, 3) positions, got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("path: contains NaN or Inf")
    d = check_dough(dough)
    on = surface_mask(X, d, tol)
    loc = (X[:, :2] - d[:2]) @ yaw_rotation(d[2])[:2, :2]
    both = on[1:] & on[:-1]
    step = np.abs(np.diff(loc, axis=0))[both]
    return float(step[:, 1].sum() - step[:, 0].sum())


# ------------------------------------------------------------------------------ scene
@dataclass
class PizzaDemo:
    """One recorded demonstration: t (T,) s, q (T, 7) joint states, x (T, 3) the pin position
    from FK of q, frames ``A (2, 4, 4)``, ``b (2, 4)`` from the PyBullet dough pose, the
    situation ``dough (5,)``, the teacher's plan (``waypoints``, ``durations``) and the tool-link
    poses ``pose (T, 4, 4)`` (FK of q)."""
    t: np.ndarray
    q: np.ndarray
    x: np.ndarray
    A: torch.Tensor
    b: torch.Tensor
    dough: np.ndarray
    waypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    durations: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pose: np.ndarray | None = None

    @property
    def data(self) -> torch.Tensor:
        """(T, 4) rows ``[t, x1, x2, x3]``."""
        return torch.as_tensor(np.concatenate([self.t[:, None], self.x], 1))


def task_data(demos: Sequence[PizzaDemo], dtype=torch.float64):
    """Stack demonstrations for the models: X (N, 4), Frames (N, 2) per datapoint, lengths."""

    X = torch.cat([d.data for d in demos]).to(dtype)
    A = torch.cat([d.A.to(dtype).expand(len(d.t), 2, 4, 4) for d in demos])
    b = torch.cat([d.b.to(dtype).expand(len(d.t), 2, 4) for d in demos])
    return X, Frames(A, b), [len(d.t) for d in demos]


class PizzaScene:
    """The WAM, a table, one dough and the rolling pin: a :class:`~.scene.Scene` with the tool
    ``"rolling_pin"`` (``PIN_LENGTH`` m long, its tool point the pin's lowest line) and the dough
    as an elliptic cylinder with collision geometry (the pin is kinematic: contact never loads
    the robot, as in the thesis no force is applied to the dough).

    ``scene.scene`` is the :class:`~.scene.Scene`, ``scene.sim`` its :class:`~torch_tpgmm.sim.RobotSim`.
    :meth:`set_dough` places (or replaces) the dough; :meth:`dough_frames` reads its pose back from
    PyBullet and builds the frames (3.2); :meth:`record_demonstration` and :meth:`execute` run the robot.
    """

    def __init__(self, random_state=0, dt: float = 1e-3):
        # the Scene's own reach check (bounding circles) is looser than check_dough's
        self.scene = Scene(dt=dt, random_state=numpy_rng(random_state), table_z=TABLE_Z, reach=(0.2, REACH_RADIUS[1] + 0.1))
        # handle along the flange axis (tilt 0): with the pin horizontal the forearm then leans
        # over the dough and joint 6 stays away from 0 (joints 5 and 7 aligned) in this workspace
        self.scene.add_tool("rolling_pin", length=TOOL_LENGTH, width=PIN_LENGTH, tilt=0.0)
        self.sim, self.p, self.cid = self.scene.sim, self.scene.p, self.scene.cid
        self.dough: np.ndarray | None = None

    def close(self) -> None:
        self.scene.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -------------------------------------------------------------------------- objects
    def set_dough(self, dough) -> int:
        """Place the dough ``[x, y, angle, major, minor]`` (checked by :func:`check_dough`) on
        the table, replacing the previous one; returns its body id."""
        d = check_dough(dough)
        if "dough" in self.scene.objects:
            self.scene.remove("dough")
        obj = self.scene.add_ellipse("dough", d[0], d[1], d[2], d[3], d[4], height=DOUGH_THICKNESS,
                                     color=(0.96, 0.87, 0.62, 1.0), collision=True)
        self.dough = d
        return obj.body

    def dough_pose(self) -> Tuple[np.ndarray, np.ndarray]:
        """(position (3,), rotation (3, 3)) of the dough body, read from PyBullet."""
        if self.dough is None:
            raise ValueError("dough: no dough in the scene (call set_dough first)")
        R, pos = self.scene.object_pose("dough")
        return pos, R

    def dough_frames(self, dtype=torch.float64):
        """The frames (3.2) of the current dough from its PyBullet pose: A (2, 4, 4), b (2, 4)."""
        pos, R = self.dough_pose()
        A, b = frames_from_poses(pos[None], R[None], dtype)
        return A[0], b[0]

    # -------------------------------------------------------------------------- robot
    def posture(self, x, yaw: float) -> Tuple[np.ndarray, float]:
        """Start posture for the tool point ``x (3,)`` with the pin at ``yaw`` (or ``yaw + pi``:
        the pin is symmetric): IK (:func:`~.teacher.start_posture`) from an elbow-up guess (then
        a few others); of the wrist's two branches (q5 -/+ pi, -q6, q7 +/- pi: the same tool
        pose) the one with q5 farther from its limits (its range is -4.76..1.24 rad); then the
        pin turned by pi if that brings q7 nearer 0 (its range is +-3 rad, rolling turns it).
        Returns (q (7,), yaw used). ValueError naming ``x`` if no IK converges."""
        err = None
        for g in _GUESSES:
            try:
                q = start_posture(self.scene, x, yaw, q_guess=g)
            except ValueError as e:
                err = e
                continue
            best = q
            for s5 in (-np.pi, np.pi):
                alt = q.copy()
                alt[4] += s5
                alt[5] = -alt[5]
                alt[6] = _wrap(alt[6] + np.pi)
                if np.all(alt >= self.sim.lower) and np.all(alt <= self.sim.upper) and \
                        self._margin(alt, 4) > self._margin(best, 4):
                    best = alt
            if abs(best[6]) > 0.5 * np.pi:  # tool z is joint 7's axis (tilt 0): q7 +- pi turns the pin by pi
                best = best.copy()
                best[6] = _wrap(best[6] + np.pi)
                yaw = _wrap(yaw + np.pi)
            return best, float(yaw)
        raise err

    def start_postures(self, x, yaw: float) -> List[Tuple[np.ndarray, float]]:
        """Every start posture found for the tool point ``x (3,)`` with the pin at ``yaw`` (the pin is
        symmetric: ``yaw + pi`` is the same task): :meth:`posture`'s choice first, then :meth:`posture`
        at ``yaw + pi`` (IK may land on another arm configuration), then for each their other wrist
        branch (q5 -/+ pi, -q6, q7 +/- pi) and the pin turned (q7 +/- pi, yaw + pi); within the joint
        limits, duplicates dropped. ValueError naming ``x`` if no IK converges."""
        out: List[Tuple[np.ndarray, float]] = []
        err, firsts = None, []
        for y0 in (yaw, yaw + np.pi):
            try:
                firsts.append(self.posture(x, y0))
            except ValueError as e:
                err = e
        variants = list(firsts)
        for q, y in firsts:
            wrist = q.copy()
            wrist[4] += -np.pi if wrist[4] > self.sim.lower[4] + np.pi else np.pi
            wrist[5], wrist[6] = -wrist[5], _wrap(wrist[6] + np.pi)
            for c in (q, wrist):
                turned = c.copy()
                turned[6] = c[6] - np.pi if c[6] > 0 else c[6] + np.pi
                variants += [(wrist, y), (turned, _wrap(y + np.pi))] if c is q else [(turned, _wrap(y + np.pi))]
        for cand, ycand in variants:
            if np.all(cand >= self.sim.lower) and np.all(cand <= self.sim.upper) and \
                    not any(np.abs(cand - o).max() < 1e-3 for o, _ in out):
                out.append((cand, float(ycand)))
        if not out:
            raise err
        return out

    def _margin(self, q, j: int) -> float:
        """Distance (rad) of joint ``j`` (0-based) of ``q (7,)`` to its nearer limit."""
        return float(min(q[j] - self.sim.lower[j], self.sim.upper[j] - q[j]))

    def record_demonstration(self, dough, random_state=0, variability: float = 1.0,
                             noise: float = 0.002, duration: float = DURATION) -> PizzaDemo:
        """One kinesthetic demonstration for ``dough``: the teacher's hand guides the
        gravity-compensated WAM along the minimum-jerk plan (:func:`teacher_waypoints`, +
        :func:`~.teacher.smooth_noise` of std ``noise`` m per axis), :func:`~.teacher.record_kinesthetic`
        records the joint states at 100 Hz and the tool point by FK of them. ``random_state``: the
        teacher's variations and noise (:func:`~torch_tpgmm.core.validation.numpy_rng`; one stream
        for both)."""
        rng = numpy_rng(random_state)
        self.set_dough(dough)
        W, dur = teacher_waypoints(self.dough, rng, variability, duration)
        dt = self.sim.dt
        path = minimum_jerk(W, dur, dt)
        path[:, :3] += smooth_noise(len(path), 3, rng, noise * (variability > 0), dt)
        q0, path[:, 3] = self.posture(path[0, :3], float(path[0, 3]))
        rec = record_kinesthetic(self.scene, path, q0, sample_dt=SAMPLE_DT)
        A, b = self.dough_frames()
        t = np.round(rec.t / SAMPLE_DT) * SAMPLE_DT
        return PizzaDemo(t=t, q=rec.q, x=rec.x[:, :3], A=A, b=b, dough=self.dough.copy(), waypoints=W,
                         durations=dur, pose=rec.pose)

    def execute(self, model, frames=None, duration: float | None = None, branches: int = 1,
                **options) -> Reproduction:
        """Reproduce on the WAM with the shared executor :func:`~.execute.reproduce`: the
        attractor and its precision-derived stiffness (3.14)-(3.15) at every 1 kHz control step,
        task-space impedance, the pin horizontal with its yaw along the dough's major axis.

        model: a :class:`~torch_tpgmm.mixtures.tpgmm.TPGMM` on ``[t, x1, x2, x3]`` (TP-GMR (3.8)-(3.9) per
        step), or a regressed trajectory ``(mean (T, 3), cov (T, 3, 3) | None)`` sampled every
        ``SAMPLE_DT`` s (any method's output; linearly interpolated to the control rate; without a
        covariance the stiffness is constant). frames: ``Frames`` of the current situation (default
        :meth:`dough_frames`). branches: how many start postures of :meth:`start_postures` (the same
        pin pose, another arm / wrist configuration) to try, in order, until the robot follows (1: the
        first only); the returned reproduction's ``timings["start_branch"]`` is the one used and
        ``timings["branch_messages"]`` why the earlier ones were not followed. Raises ValueError
        naming ``attractor`` on NaN/Inf.
        """
        if self.dough is None:
            raise ValueError("dough: no dough in the scene (call set_dough first)")
        if frames is None:
            A, b = self.dough_frames()
            frames = Frames(A, b)
        if isinstance(model, tuple):
            model = _Trajectory(*model)
            duration = model.duration if duration is None else duration
            options.setdefault("precision_range", model.precision_range)
            start = model.mu[0]
        else:
            duration = DURATION if duration is None else duration
            with torch.no_grad():
                start = model.regress(torch.zeros(1, 1, dtype=model.means.dtype), frames, [0], [1, 2, 3])[0][0]
        x0 = np.asarray(start, dtype=np.float64)
        cands = [self.posture(x0, float(self.dough[2]))] if branches <= 1 else \
            self.start_postures(x0, float(self.dough[2]))[:branches]
        messages = []
        for i, (q0, yaw) in enumerate(cands):
            rep = reproduce(self.scene, _FixedYaw(model, yaw), frames, duration, q0=q0, **options)
            rep.timings["start_branch"] = i
            rep.timings["branch_messages"] = list(messages)
            if rep.followed:
                break
            messages.append(rep.message)
        return rep

    def snapshot(self, q, camera: Camera | None = None) -> np.ndarray:
        """Headless render (TinyRenderer) of the robot at joint angles ``q`` with the pin: (H, W, 3) uint8."""
        for j, a in zip(self.sim.joint_indices, q):
            self.p.resetJointState(self.sim.body, j, float(a), 0.0, physicsClientId=self.cid)
        self.scene.sync_tool()
        return snapshot(self.scene, camera or CAMERA)


_GUESSES = ([0.0, 0.9, 0.0, 2.0, 0.0, 0.2, 0.0], [0.0, 0.6, 0.0, 2.0, 0.0, 0.9, 0.0],
            [0.0, 0.9, 0.0, 1.6, 0.0, 0.6, 0.0])
CAMERA = Camera(target=(0.4, 0.0, 0.25), distance=1.45, yaw=120.0, pitch=-28.0)


def _wrap(a: float) -> float:
    """Angle wrapped into [-pi, pi)."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)


class _Trajectory:
    """A regressed trajectory as a "model" for :func:`~.execute.reproduce`: ``regress`` at any
    times interpolates ``mean (T, 3)`` and ``cov (T, 3, 3)`` (sampled every ``SAMPLE_DT`` s)
    linearly; without a covariance, a constant isotropic one (constant, maximal stiffness)."""

    n_features, n_frames = 4, 2

    def __init__(self, mean, cov=None):
        mu = np.asarray(getattr(mean, "detach", lambda: mean)(), dtype=np.float64)
        if mu.ndim != 2 or mu.shape[1] != 3 or len(mu) < 2:
            raise ValueError(f"attractor: expected (T >= 2, 3), got shape {mu.shape}")
        if not np.all(np.isfinite(mu)):
            raise ValueError("attractor: contains NaN or Inf (the method produced no valid reproduction)")
        if cov is None:
            C = np.broadcast_to(1e-4 * np.eye(3), (len(mu), 3, 3)).copy()
            self.precision_range = (1e4, 1e4)
        else:
            C = np.asarray(getattr(cov, "detach", lambda: cov)(), dtype=np.float64)
            if C.shape != (len(mu), 3, 3) or not np.all(np.isfinite(C)):
                raise ValueError(f"attractor: covariance must be finite ({len(mu)}, 3, 3), got shape {C.shape}")
            self.precision_range = None
        self.mu, self.C = mu, C
        self.t = np.arange(len(mu)) * SAMPLE_DT
        self.duration = float(self.t[-1])
        self.means = torch.zeros(1, dtype=torch.float64)

    def regress(self, x_in, frames, input_dims, output_dims):
        t = np.asarray(x_in, dtype=np.float64)[:, 0]
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 2)
        w = np.clip((t - self.t[i]) / SAMPLE_DT, 0.0, 1.0)
        mu = self.mu[i] + w[:, None] * (self.mu[i + 1] - self.mu[i])
        C = self.C[i] + w[:, None, None] * (self.C[i + 1] - self.C[i])
        return torch.as_tensor(mu), torch.as_tensor(C)


class _FixedYaw:
    """Wraps a position model for :func:`~.execute.reproduce`: the yaw output is the fixed pin yaw
    (the controller's, from the situation), with a small constant variance."""

    n_frames = 2
    n_features = 5

    def __init__(self, model, yaw: float):
        self.model, self.yaw = model, yaw
        self.means = getattr(model, "means", torch.zeros(1, dtype=torch.float64))

    def regress(self, x_in, frames, input_dims, output_dims):
        mean, cov = self.model.regress(x_in, frames, [0], [1, 2, 3])
        mean, cov = torch.as_tensor(mean, dtype=torch.float64), torch.as_tensor(cov, dtype=torch.float64)
        T = mean.shape[0]
        m = torch.cat([mean, torch.full((T, 1), self.yaw, dtype=torch.float64)], 1)
        C = torch.zeros(T, 4, 4, dtype=torch.float64)
        C[:, :3, :3] = cov
        C[:, 3, 3] = 1e-4
        return m, C
