"""A worktop scene around the simulated WAM (3.2, 4.2): table, task objects, the tool.

Conventions shared by every task in :mod:`torch_tpgmm.tasks`:

* world frame = the robot's base frame (z up); the table top is the plane ``z = table_z``;
* the tool is kept perpendicular to the worktop: its z axis points down and its **yaw**
  ``psi`` is the world angle of the tool's y axis (the broom head / rolling pin direction):
  ``R(psi) = Rz(psi - pi/2) diag(-1, 1, -1)`` (:func:`tool_rotation`, :func:`tool_yaw`);
* the **tool point** (broom-head centre, pin centre) sits ``tool_length`` m along the tool
  link's z axis; task data are tool-point positions and yaws, computed by FK from the joints;
* flat objects (dust areas, doughs) are ellipses with yaw = angle of the major axis, full
  axis lengths ``major >= minor`` (m); the pan is a box with low walls, yaw = angle of its
  local x axis (its smallest dimension).

Objects are PyBullet bodies; their poses are read back from PyBullet (:meth:`Scene.object_pose`)
so that frames are built from what the simulation holds. The tool is either

* **kinematic** (``add_tool(..., held=False)``, the pizza task's rolling pin): a mass-less body moved
  onto the tool link before every physics step (:meth:`Scene.sync_tool`); it pushes loose bodies
  through contact without loading the robot's dynamics; or
* **held** (``held=True``, the dust-sweeping broom): a dynamic body (the broom head with its
  collision box, mass ``head_mass``) held to the tool link by a fixed constraint, so that every
  contact force on it (table, grains, the pan) acts on the robot through the constraint; its
  contacts are soft (``contact_stiffness`` N/m and ``contact_damping`` N s/m per contact point: the
  bristles' compliance). It is placed onto the tool link when the robot is reset
  (:meth:`Scene.reset`) and never teleported afterwards.

A recessed pan (:meth:`Scene.add_recessed_pan`) is a tray sunk into the table: the table becomes
a slab with a hole of the pan's outer footprint, the pan's floor lies ``depth`` m below the table
top, its front lip is flush with the table top (open: grains pushed over it fall in) and its
three other walls rise ``rim`` m above the table.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Tuple

import numpy as np

from ..core.validation import numpy_rng
from ..sim.harness import RobotSim

__all__ = ["Scene", "SceneObject", "Tool", "tool_rotation", "tool_yaw", "rot_z", "yaw_of", "rect_reach"]

_DOWN = np.diag([-1.0, 1.0, -1.0])
_LOOSE_GROUP = 0x40                      # collision filter group of the loose bodies
_ALL_BUT_LOOSE = 0x7FFFFFFF ^ _LOOSE_GROUP


def rot_z(yaw) -> np.ndarray:
    """Rotation about world z.

    Parameters
    ----------
    yaw : array-like (...)
        Angles (rad).

    Returns
    -------
    ndarray (..., 3, 3)
    """
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros(yaw.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def yaw_of(R) -> np.ndarray:
    """Yaw of rotations about z: ``atan2(R_10, R_00)``.

    Parameters
    ----------
    R : array-like (..., 3, 3)

    Returns
    -------
    ndarray (...)
    """
    R = np.asarray(R, dtype=np.float64)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def tool_rotation(yaw) -> np.ndarray:
    """Tool orientation perpendicular to the worktop with yaw ``psi``: ``Rz(psi - pi/2) diag(-1, 1, -1)``
    (z down, tool y axis at world angle psi).

    Parameters
    ----------
    yaw : array-like (...)
        ``psi`` (rad).

    Returns
    -------
    ndarray (..., 3, 3)
    """
    return rot_z(np.asarray(yaw, dtype=np.float64) - np.pi / 2) @ _DOWN


def tool_yaw(R) -> np.ndarray:
    """Yaw of tool orientations: the world angle of the tool's y axis (inverse of :func:`tool_rotation`).

    Parameters
    ----------
    R : array-like (..., 3, 3)

    Returns
    -------
    ndarray (...)
    """
    R = np.asarray(R, dtype=np.float64)
    return np.arctan2(R[..., 1, 1], R[..., 0, 1])


@dataclass
class SceneObject:
    """A body of the scene.

    Attributes
    ----------
    name : str
    kind : {"ellipse", "pan", "recessed_pan", "box"}
    size : (float, float, float)
        (major, minor, height) for ellipses, (x, y, height) for pans/boxes (full lengths, m).
    body : int
        PyBullet id.
    """
    name: str
    kind: str
    size: Tuple[float, float, float]
    body: int

    @property
    def radius(self) -> float:
        """Radius of the bounding circle in the table plane (m)."""
        a, b = self.size[0], self.size[1]
        return 0.5 * (max(a, b) if self.kind == "ellipse" else float(np.hypot(a, b)))


@dataclass
class Tool:
    """The tool on the WAM's tool link.

    Attributes
    ----------
    kind : {"broom", "rolling_pin"}
    length : float
        m from the flange to the tool point along the tool z axis.
    width : float
        m, the head / pin length along the tool y axis.
    body : int
        PyBullet id.
    mount : ndarray (3, 3)
        The tool frame in the tool-link frame (a handle tilted by ``Ry(tilt)``).
    held : bool
        A dynamic body held by a fixed constraint (module docstring).
    constraint : int
        PyBullet id of that constraint (-1 if none).
    com : ndarray (3,)
        The body's COM in the tool-link frame.
    head : (float, float)
        Head depth (along tool x) and height (m).
    """
    kind: str
    length: float
    width: float
    body: int
    mount: np.ndarray = field(default_factory=lambda: np.eye(3))
    held: bool = False                   # a dynamic body held by a fixed constraint (module docstring)
    constraint: int = -1                 # PyBullet id of that constraint
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))   # the body's COM in the tool-link frame
    head: Tuple[float, float] = (0.03, 0.024)   # head depth (along tool x) and height (m)

    @property
    def offset(self) -> np.ndarray:
        """Tool point in the tool-link frame (3,)."""
        return np.array([0.0, 0.0, self.length])


def rect_reach(x: float, y: float, yaw: float, hx: float, hy: float) -> Tuple[float, float]:
    """(nearest, farthest) distance (m) from the base axis (the world z axis) of the rectangle
    ``|u| <= hx, |v| <= hy`` in the table-plane frame (x, y, yaw); nearest 0 if it contains the axis."""
    R = rot_z(yaw)[:2, :2]
    corners = np.array([[sx * hx, sy * hy] for sx in (-1, 1) for sy in (-1, 1)]) @ R.T + [x, y]
    far = float(np.hypot(*corners.T).max())
    loc = R.T @ -np.array([x, y], dtype=np.float64)              # the base axis in the rectangle's frame
    near = float(np.hypot(max(abs(loc[0]) - hx, 0.0), max(abs(loc[1]) - hy, 0.0)))
    return near, far


def _quat_z(yaw: float) -> list:
    """Quaternion (x, y, z, w) of a rotation by ``yaw`` rad about z."""
    return [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))]


def _ellipse_mesh(major: float, minor: float, height: float, n: int = 32):
    """Vertices and triangle indices of an elliptic cylinder centred at the origin, major axis x."""
    th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([0.5 * major * np.cos(th), 0.5 * minor * np.sin(th)], -1)
    v = np.concatenate([np.c_[ring, np.full(n, -height / 2)], np.c_[ring, np.full(n, height / 2)],
                        [[0, 0, -height / 2], [0, 0, height / 2]]])
    idx = []
    for i in range(n):
        j = (i + 1) % n
        idx += [i, j, n + j, i, n + j, n + i]          # side
        idx += [2 * n, j, i, 2 * n + 1, n + i, n + j]  # bottom, top
    return v.tolist(), idx


class Scene:
    """A WAM on a table with task objects and a tool (module docstring).

    Parameters
    ----------
    sim : RobotSim, optional
        An existing :class:`~torch_tpgmm.sim.RobotSim` (default: a new WAM with ``dt`` and
        ``random_state``).
    dt : float, default 1e-3
        Simulation step (s) of a new simulator.
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        Randomness of a new simulator (passed on as its ``random_state``,
        :func:`~torch_tpgmm.core.validation.numpy_rng`: an int draws the same numbers in every scene
        built with it); unused when ``sim`` is given.
    table_z : float, default 0.0
        Height of the table top (m).
    reach : (float, float), default (0.35, 0.85)
        (r_min, r_max) radii (m) from the base axis within which objects must lie
        (:meth:`check_reachable`).
    solver_iterations : int, optional
        PyBullet's ``numSolverIterations`` (>= 1): passes of the contact solver per step; default
        PyBullet's (50).
    friction_cone : bool, default True
        Coulomb's friction cone (PyBullet's default) or, False, its pyramid approximation (the two
        friction directions solved independently, as in MuJoCo's and ODE's defaults; cheaper per
        contact point).

    Raises
    ------
    ValueError
        Naming ``solver_iterations`` when below 1, ``random_state`` when not one of the above.
    """

    def __init__(self, sim: RobotSim | None = None, dt: float = 1e-3, random_state=0, table_z: float = 0.0,
                 reach: Tuple[float, float] = (0.35, 0.85), solver_iterations: int | None = None,
                 friction_cone: bool = True):
        self.sim = RobotSim("wam", dt=dt, random_state=random_state) if sim is None else sim
        self.p, self.cid = self.sim.p, self.sim.cid
        self.table_z = float(table_z)
        self.reach = (float(reach[0]), float(reach[1]))
        self.objects: Dict[str, SceneObject] = {}
        self.loose: Dict[str, List[int]] = {}
        self._asleep: Dict[int, tuple | None] = {}   # managed loose body -> its position while asleep, None awake
        self.tool: Tool | None = None
        self._tool_link = self.sim.ee_indices[0]
        if solver_iterations is not None:
            # PyBullet's default is 50 iterations of the contact solver; the robot's joints are solved
            # exactly (Featherstone) whatever this is, it only sets how many passes the contacts and
            # constraints (a held tool, loose grains) get
            if int(solver_iterations) < 1:
                raise ValueError(f"solver_iterations: expected >= 1, got {solver_iterations}")
            self.p.setPhysicsEngineParameter(numSolverIterations=int(solver_iterations), physicsClientId=self.cid)
        if not friction_cone:
            # Coulomb's cone replaced by its pyramid (two friction directions solved independently, as
            # MuJoCo's default pyramidal cone and ODE do): cheaper per contact point
            self.p.setPhysicsEngineParameter(enableConeFriction=0, physicsClientId=self.cid)
        self.table = self._make_table()

    # ------------------------------------------------------------------------------ helpers
    def _make_table(self, hole=None) -> int:
        """The table top (z <= table_z, 4 cm thick, friction 0.5): a 1.6 m square slab centred 0.45 m in
        front of the base, or with ``hole = (x, y, yaw, hx, hy_front, hy_back)`` a slab with a
        rectangular hole ``|u| <= hx``, ``-hy_front <= v <= hy_back`` in the frame (x, y, yaw): one slab
        for ``v < -hy_front`` (the whole width: a tool sliding towards the hole along +v crosses no
        joint between boxes, whose edges would catch a tool pressed into the surface by its soft
        contact), two strips beside the hole and one slab behind it, 1.6 m from its centre."""
        p, cid, t = self.p, self.cid, 0.02
        if hole is None:
            parts, pose = [([0.8, 0.8, t], [0.0, 0.0, 0.0])], ([0.45, 0.0, self.table_z - t], 0.0)
        else:
            x, y, yaw, hx, hf, hb = map(float, hole)
            S = 1.6
            parts = [([S, (S - hf) / 2, t], [0.0, -(S + hf) / 2, 0.0]),      # in front of the hole
                     ([S, (S - hb) / 2, t], [0.0, (S + hb) / 2, 0.0]),       # behind it
                     ([(S - hx) / 2, (hf + hb) / 2, t], [(S + hx) / 2, (hb - hf) / 2, 0.0]),    # beside it
                     ([(S - hx) / 2, (hf + hb) / 2, t], [-(S + hx) / 2, (hb - hf) / 2, 0.0])]
            pose = ([x, y, self.table_z - t], yaw)
        he, pos = [a for a, _ in parts], [b for _, b in parts]
        col = p.createCollisionShapeArray([p.GEOM_BOX] * len(parts), halfExtents=he, collisionFramePositions=pos,
                                          physicsClientId=cid)
        vis = p.createVisualShapeArray([p.GEOM_BOX] * len(parts), halfExtents=he, visualFramePositions=pos,
                                       rgbaColors=[[0.75, 0.6, 0.45, 1]] * len(parts), physicsClientId=cid)
        body = p.createMultiBody(0.0, col, vis, pose[0], _quat_z(pose[1]), physicsClientId=cid)
        p.changeDynamics(body, -1, lateralFriction=0.5, physicsClientId=cid)
        self._no_robot_contact(body)
        return body

    def _set_table(self, hole=None) -> None:
        """Replace the table top (:meth:`_make_table`)."""
        self.p.removeBody(self.table, physicsClientId=self.cid)
        self.table = self._make_table(hole)

    def _no_robot_contact(self, body: int) -> None:
        for li in range(-1, self.p.getNumJoints(self.sim.body, physicsClientId=self.cid)):
            self.p.setCollisionFilterPair(self.sim.body, body, li, -1, 0, physicsClientId=self.cid)

    def _check_name(self, name: str) -> None:
        if name in self.objects:
            raise ValueError(f"name: object {name!r} exists")

    def _pose(self, body: int, x: float, y: float, z: float, yaw: float) -> None:
        self.p.resetBasePositionAndOrientation(body, [float(x), float(y), float(z)], _quat_z(yaw), physicsClientId=self.cid)

    def check_reachable(self, name: str, x: float, y: float, radius: float = 0.0) -> None:
        """ValueError naming ``name`` if its footprint leaves the reachable annulus ``reach``.

        Parameters
        ----------
        name : str
            The object, for the message.
        x, y : float
            Its centre in the table plane (m).
        radius : float, default 0.0
            Radius of its footprint (m).

        Raises
        ------
        ValueError
            Naming ``name`` when the footprint leaves the annulus.
        """
        r = float(np.hypot(x, y))
        if not np.isfinite(r) or r - radius < self.reach[0] or r + radius > self.reach[1]:
            raise ValueError(f"{name}: at ({x:.3f}, {y:.3f}) m (radius {radius:.3f} m) is outside the reachable "
                             f"workspace {self.reach[0]:.2f}..{self.reach[1]:.2f} m from the robot's base axis")

    # ------------------------------------------------------------------------------ objects
    def add_ellipse(self, name: str, x: float, y: float, yaw: float, major: float, minor: float,
                    height: float = 0.001, color=(0.45, 0.4, 0.35, 1.0), collision: bool = False) -> SceneObject:
        """A flat elliptic cylinder lying on the table (dust area: ``collision=False``, a decal;
        dough: ``collision=True``). yaw = angle of the major axis; full axis lengths (m).

        Parameters
        ----------
        name : str
            A new object name.
        x, y, yaw : float
            Centre (m) and major-axis angle (rad).
        major, minor : float
            Full axis lengths (m), ``major >= minor > 0``.
        height : float, default 0.001
            Thickness (m), > 0.
        color : (float, float, float, float), default (0.45, 0.4, 0.35, 1.0)
            RGBA.
        collision : bool, default False
            Give it a collision mesh.

        Returns
        -------
        SceneObject

        Raises
        ------
        ValueError
            Naming ``name`` (exists, bad sizes, unreachable).
        """
        self._check_name(name)
        if not (major >= minor > 0 and height > 0):
            raise ValueError(f"{name}: expected major >= minor > 0 and height > 0, got {major}, {minor}, {height}")
        self.check_reachable(name, x, y, 0.5 * major)
        p, cid = self.p, self.cid
        v, idx = _ellipse_mesh(major, minor, height)
        vis = p.createVisualShape(p.GEOM_MESH, vertices=v, indices=idx, rgbaColor=list(color), physicsClientId=cid)
        colid = p.createCollisionShape(p.GEOM_MESH, vertices=v, physicsClientId=cid) if collision else -1
        body = p.createMultiBody(0.0, colid, vis, [x, y, self.table_z + height / 2], physicsClientId=cid)
        self._pose(body, x, y, self.table_z + height / 2, yaw)
        self._no_robot_contact(body)
        obj = self.objects[name] = SceneObject(name, "ellipse", (float(major), float(minor), float(height)), body)
        return obj

    def add_pan(self, name: str, x: float, y: float, yaw: float, size=(0.14, 0.22), wall: float = 0.012,
                color=(0.3, 0.3, 0.35, 1.0)) -> SceneObject:
        """A dust pan: a plate with walls on three sides (open towards local -y), footprint
        ``size`` = (x, y) full lengths (m), walls ``wall`` m high. Frame origin: plate centre.

        Parameters
        ----------
        name : str
        x, y, yaw : float
            Plate centre (m) and yaw of its local x axis (rad).
        size : (float, float), default (0.14, 0.22)
            Footprint (x, y) full lengths (m).
        wall : float, default 0.012
            Wall height (m).
        color : (float, float, float, float), default (0.3, 0.3, 0.35, 1.0)

        Returns
        -------
        SceneObject

        Raises
        ------
        ValueError
            Naming ``name`` (exists, unreachable).
        """
        self._check_name(name)
        sx, sy = map(float, size)
        self.check_reachable(name, x, y, 0.5 * float(np.hypot(sx, sy)))
        p, cid, t = self.p, self.cid, 0.002
        parts = [([sx / 2, sy / 2, t / 2], [0, 0, t / 2]),
                 ([t / 2, sy / 2, wall / 2], [-sx / 2, 0, wall / 2]), ([t / 2, sy / 2, wall / 2], [sx / 2, 0, wall / 2]),
                 ([sx / 2, t / 2, wall / 2], [0, sy / 2, wall / 2])]
        he, pos = [a for a, _ in parts], [b for _, b in parts]
        col = p.createCollisionShapeArray([p.GEOM_BOX] * 4, halfExtents=he, collisionFramePositions=pos,
                                          physicsClientId=cid)
        vis = p.createVisualShapeArray([p.GEOM_BOX] * 4, halfExtents=he, visualFramePositions=pos,
                                       rgbaColors=[list(color)] * 4, physicsClientId=cid)
        body = p.createMultiBody(0.0, col, vis, [x, y, self.table_z], physicsClientId=cid)
        self._pose(body, x, y, self.table_z, yaw)
        self._no_robot_contact(body)
        obj = self.objects[name] = SceneObject(name, "pan", (sx, sy, wall), body)
        return obj

    def add_recessed_pan(self, name: str, x: float, y: float, yaw: float, inner=(0.25, 0.28), depth: float = 0.025,
                         rim: float = 0.015, wall: float = 0.004, color=(0.3, 0.3, 0.35, 1.0)) -> SceneObject:
        """A dust pan sunk into the table (module docstring): inner footprint ``inner`` = (x, y) full
        lengths (m) in its frame (x, y, yaw) at the table top, floor ``depth`` m below the table top,
        the walls at local -x, +x, +y rising ``rim`` m above it, walls and floor ``wall`` m thick. The
        table gets a hole of the pan's outer footprint; towards local -y the pan is open: its front edge
        is the table's edge at ``v = -inner_y / 2`` (flush, no lip of its own: a separate lip box would
        leave a joint that catches a broom head pressed into the table top). Frame origin: the centre of
        the inner footprint at table height. Only one recessed pan at a time (ValueError otherwise).
        ``SceneObject.size`` = (inner x, inner y, rim).

        Parameters
        ----------
        name : str
        x, y, yaw : float
            Centre of the inner footprint at table height (m) and its yaw (rad).
        inner : (float, float), default (0.25, 0.28)
            Inner footprint (x, y) full lengths (m).
        depth : float, default 0.025
            Floor depth below the table top (m).
        rim : float, default 0.015
            Wall height above the table (m), >= 0.
        wall : float, default 0.004
            Wall and floor thickness (m).
        color : (float, float, float, float), default (0.3, 0.3, 0.35, 1.0)

        Returns
        -------
        SceneObject

        Raises
        ------
        ValueError
            Naming ``name`` (exists, a second recessed pan, bad sizes, unreachable footprint).
        """
        self._check_name(name)
        if any(o.kind == "recessed_pan" for o in self.objects.values()):
            raise ValueError(f"{name}: the table already has a recessed pan")
        ix, iy = 0.5 * float(inner[0]), 0.5 * float(inner[1])
        depth, rim, w = float(depth), float(rim), float(wall)
        if not (ix > 0 and iy > 0 and depth > 0 and rim >= 0 and w > 0):
            raise ValueError(f"{name}: expected positive inner size, depth, wall and rim >= 0, got {inner}, {depth}, {w}, {rim}")
        self._check_footprint(name, x, y, yaw, ix + w, iy + w)
        p, cid = self.p, self.cid
        h = depth + rim
        parts = [([ix + w, iy + w / 2, w / 2], [0.0, w / 2, -depth - w / 2]),         # floor
                 ([w / 2, iy + w / 2, h / 2], [-ix - w / 2, w / 2, (rim - depth) / 2]),  # side walls
                 ([w / 2, iy + w / 2, h / 2], [ix + w / 2, w / 2, (rim - depth) / 2]),
                 ([ix, w / 2, h / 2], [0.0, iy + w / 2, (rim - depth) / 2])]             # back wall
        he, pos = [a for a, _ in parts], [b for _, b in parts]
        col = p.createCollisionShapeArray([p.GEOM_BOX] * len(parts), halfExtents=he, collisionFramePositions=pos,
                                          physicsClientId=cid)
        vis = p.createVisualShapeArray([p.GEOM_BOX] * len(parts), halfExtents=he, visualFramePositions=pos,
                                       rgbaColors=[list(color)] * len(parts), physicsClientId=cid)
        body = p.createMultiBody(0.0, col, vis, [x, y, self.table_z], _quat_z(yaw), physicsClientId=cid)
        p.changeDynamics(body, -1, lateralFriction=0.5, physicsClientId=cid)
        self._no_robot_contact(body)
        self._set_table((x, y, yaw, ix + w, iy, iy + w))
        obj = self.objects[name] = SceneObject(name, "recessed_pan", (2 * ix, 2 * iy, rim), body)
        return obj

    def _check_footprint(self, name: str, x: float, y: float, yaw: float, hx: float, hy: float) -> None:
        """ValueError naming ``name`` if a corner of the rectangle |u| <= hx, |v| <= hy in the frame
        (x, y, yaw) lies beyond ``reach[1]`` or its nearest point nearer than ``reach[0]`` to the base axis."""
        near, far = rect_reach(x, y, yaw, hx, hy)
        if not np.isfinite(far) or far > self.reach[1] or near < self.reach[0]:
            raise ValueError(f"{name}: footprint at ({x:.3f}, {y:.3f}) m, yaw {yaw:.2f} rad reaches {near:.3f}..{far:.3f} m "
                             f"from the robot's base axis, outside the reachable workspace "
                             f"{self.reach[0]:.2f}..{self.reach[1]:.2f} m")

    def remove(self, name: str) -> None:
        """Remove an object (and the loose bodies put on it); a recessed pan's hole in the table closes.

        Parameters
        ----------
        name : str

        Raises
        ------
        ValueError
            Naming ``name`` when there is no such object.
        """
        if name not in self.objects:
            raise ValueError(f"name: no object {name!r}; objects: {sorted(self.objects)}")
        if self.objects[name].kind == "recessed_pan":
            self._set_table(None)
        self.p.removeBody(self.objects.pop(name).body, physicsClientId=self.cid)
        for b in self.loose.pop(name, []):
            self.p.removeBody(b, physicsClientId=self.cid)
            self._asleep.pop(b, None)

    def clear(self) -> None:
        """Remove every object and loose body (the table and the tool stay)."""
        for name in list(self.objects):
            self.remove(name)

    def object_pose(self, name: str) -> Tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), p (3,)) of an object as PyBullet holds it: x_world = R x_local + p.

        Parameters
        ----------
        name : str

        Returns
        -------
        R : ndarray (3, 3)
        p : ndarray (3,)

        Raises
        ------
        ValueError
            Naming ``name`` when there is no such object.
        """
        if name not in self.objects:
            raise ValueError(f"name: no object {name!r}; objects: {sorted(self.objects)}")
        pos, orn = self.p.getBasePositionAndOrientation(self.objects[name].body, physicsClientId=self.cid)
        return np.array(self.p.getMatrixFromQuaternion(orn)).reshape(3, 3), np.array(pos)

    def check_overlap(self, margin: float = 0.01) -> None:
        """ValueError naming two objects whose bounding circles (plus ``margin`` m) overlap.

        Parameters
        ----------
        margin : float, default 0.01
            Extra clearance (m).

        Raises
        ------
        ValueError
            Naming the two objects.
        """
        names = list(self.objects)
        for i, a in enumerate(names):
            pa = self.object_pose(a)[1]
            for b in names[i + 1:]:
                pb = self.object_pose(b)[1]
                d = float(np.hypot(*(pa - pb)[:2]))
                if d < self.objects[a].radius + self.objects[b].radius + margin:
                    raise ValueError(f"situation: objects {a!r} and {b!r} overlap ({d:.3f} m apart)")

    # ------------------------------------------------------------------------------ loose bodies
    def add_loose_bodies(self, name: str, n: int, random_state, size: float = 0.01,
                         mass: float = 0.002, color=(0.2, 0.2, 0.2, 1.0), shape: str = "sphere",
                         collide_each_other: bool = False, sleep: bool = True, thickness: float = 0.003,
                         friction: float = 0.4, maximal: bool = False, fill: float = 0.85) -> List[int]:
        """``n`` small bodies dropped inside the ellipse ``name`` (their centres uniform over the ellipse
        scaled by ``fill``, apart from each other): "sphere" of diameter ``size`` m, "box" of edge ``size``, or "flat"
        (a dust grain: a ``size`` x ``size`` x ``thickness`` m plate lying flat, random yaw); ``mass`` kg,
        lateral friction ``friction`` (PyBullet multiplies the two bodies' coefficients). Spheres:
        rolling and spinning friction keep them where they lie. They collide with the table, the
        objects and the tool; with each other only if ``collide_each_other`` (default off: every grain
        is pushed by the tool itself, and the particle pairs were ~60 % of the dust's cost per physics
        step). ``sleep``: they start asleep and out of the collision detection, and :meth:`update_loose`
        wakes those the tool comes near and puts those at rest away from it back to sleep; with grains
        not colliding with each other the tool is the only thing that can move a resting grain on the
        static table, so this changes nothing but the solver's resting jitter (30 grains cost ~100 us
        per step awake, ~5 us asleep). ``maximal``: the bodies are PyBullet rigid bodies (maximal
        coordinates) instead of one-link multibodies (same physics, cheaper to step).

        Parameters
        ----------
        name : str
            An ellipse of the scene.
        n : int
            Number of bodies (>= 1).
        random_state : None, int, torch.Generator or numpy.random.Generator
            Draws their positions (and yaws) (:func:`~torch_tpgmm.core.validation.numpy_rng`: an
            int gives the same bodies at every call; a NumPy generator is used as it is and advances).
        size : float, default 0.01
        mass : float, default 0.002
        color : (float, float, float, float), default (0.2, 0.2, 0.2, 1.0)
        shape : {"sphere", "box", "flat"}, default "sphere"
        collide_each_other : bool, default False
        sleep : bool, default True
        thickness : float, default 0.003
            Of a "flat" grain (m).
        friction : float, default 0.4
        maximal : bool, default False
        fill : float, default 0.85
            In (0, 1]: the scale of the ellipse the centres are drawn in.

        Returns
        -------
        list of int
            The PyBullet ids.

        Raises
        ------
        ValueError
            Naming ``shape``, ``n`` (also when they do not fit apart), ``fill`` or ``random_state``.
        """
        if shape not in ("sphere", "box", "flat"):
            raise ValueError(f"shape: expected 'sphere', 'box' or 'flat', got {shape!r}")
        if int(n) < 1:
            raise ValueError(f"n: expected >= 1 bodies, got {n}")
        if not 0 < fill <= 1:
            raise ValueError(f"fill: expected 0 < fill <= 1, got {fill}")
        rng = numpy_rng(random_state)
        obj = self.objects[name]
        R, c = self.object_pose(name)
        a, b = 0.5 * obj.size[0], 0.5 * obj.size[1]
        # rejection sampling: bodies start apart (more than their bounding circles: 1.2 size for
        # spheres and cubes as before, 1.03 x the diagonal for flat grains of any yaw), else the solver
        # pushes overlapping bodies apart at the first step and they fly off the table
        gap = 1.03 * np.sqrt(2.0) * size if shape == "flat" else 1.2 * size
        r, th = fill * np.sqrt(rng.uniform(0, 1, 50 * n)), rng.uniform(0, 2 * np.pi, 50 * n)
        cand = np.stack([a * r * np.cos(th), b * r * np.sin(th)], -1)
        keep: List[np.ndarray] = []
        for pt in cand:
            if len(keep) == n:
                break
            if not keep or np.min(np.hypot(*(np.array(keep) - pt).T)) > gap:
                keep.append(pt)
        if len(keep) < n:
            raise ValueError(f"n: {n} bodies of size {size} m do not fit apart on {name!r}")
        half_h = thickness / 2 if shape == "flat" else size / 2
        local = np.c_[np.array(keep), np.full(n, half_h + 1e-4)]
        world = local @ R.T + np.array([c[0], c[1], self.table_z])
        yaws = rng.uniform(0.0, np.pi, n) if shape == "flat" else np.zeros(n)
        p, cid = self.p, self.cid
        if shape == "sphere":
            col = p.createCollisionShape(p.GEOM_SPHERE, radius=size / 2, physicsClientId=cid)
            vis = p.createVisualShape(p.GEOM_SPHERE, radius=size / 2, rgbaColor=list(color), physicsClientId=cid)
        else:
            he = [size / 2, size / 2, half_h]
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=he, physicsClientId=cid)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=he, rgbaColor=list(color), physicsClientId=cid)
        ids = [p.createMultiBody(mass, col, vis, w.tolist(), _quat_z(g), useMaximalCoordinates=bool(maximal),
                                 physicsClientId=cid) for w, g in zip(world, yaws)]
        for i in ids:
            p.changeDynamics(i, -1, lateralFriction=friction, rollingFriction=0.002 if shape == "sphere" else 0.0,
                             spinningFriction=0.002 if shape == "sphere" else 0.0, physicsClientId=cid)
            if not collide_each_other:   # own filter group, masked out of its own mask
                p.setCollisionFilterGroupMask(i, -1, _LOOSE_GROUP, _ALL_BUT_LOOSE, physicsClientId=cid)
        if sleep:
            for i, w in zip(ids, world.tolist()):
                self._sleep(i, w)
        self.loose.setdefault(name, []).extend(ids)
        return ids

    def update_loose(self, wake_radius: float | None = None, wake_height: float = 0.015, rest_speed: float = 2e-3,
                     rest_spin: float = 0.5, wake_margin: float = 0.04) -> None:
        """Sleep management of the loose bodies put down with ``sleep`` (call every ~10 physics steps).
        A sleeping body is out of the simulation (asleep, and no collision at all: filter mask 0, so the
        broadphase skips it; ~0.1 us per step instead of ~7 us for a flat grain awake on the table). It
        is woken (collisions back, sleep disabled) when it lies in the **wake zone** and less than
        ``wake_height`` m below the tool point; an awake body outside that zone and at rest (speed below
        ``rest_speed`` m/s, spin below ``rest_spin`` rad/s) is put back to sleep. The wake zone, in the
        table plane: with a tool, the rectangle of its head (``width`` along the tool's y axis, head
        depth along its x axis, centred on the tool point) grown by ``wake_margin`` m on every side
        (default 0.04: a grain's half diagonal 5 mm + 3.5 cm, i.e. 10 steps of tool motion at up to
        3.5 m/s; vertically: a grain's top is 5 mm above its centre, the head's lowest point is the tool
        point, + 1 cm = 10 steps at 1 m/s downwards); with ``wake_radius`` given, the disc of that
        radius about the tool point instead. The head can only touch what lies in its footprint, so a
        body outside the zone cannot be reached within the 10 steps, and with the bodies not colliding
        with each other the tool is the only thing that moves a resting one.

        Parameters
        ----------
        wake_radius : float, optional
            Radius (m) of a disc wake zone about the tool point instead of the head's rectangle.
        wake_height : float, default 0.015
            Vertical wake distance (m).
        rest_speed : float, default 2e-3
            m/s below which an awake body is at rest.
        rest_spin : float, default 0.5
            rad/s below which an awake body is at rest.
        wake_margin : float, default 0.04
            Growth (m) of the tool head's rectangle on every side (the wake zone above).
        """
        if not self._asleep:
            return
        import math
        p, cid = self.p, self.cid
        if self.tool is None:
            tx = ty = tz = math.inf
            ux, uy, hu, hv = 1.0, 0.0, 0.0, 0.0
        else:
            st = p.getLinkState(self.sim.body, self._tool_link, computeForwardKinematics=True, physicsClientId=cid)
            Rt = np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3) @ self.tool.mount   # the tool frame
            tx, ty, tz = np.array(st[4]) + Rt @ self.tool.offset
            ux, uy = float(Rt[0, 1]), float(Rt[1, 1])      # the head's axis (tool y) in the table plane
            norm = math.hypot(ux, uy)
            ux, uy = (ux / norm, uy / norm) if norm > 1e-9 else (1.0, 0.0)
            hu, hv = 0.5 * self.tool.width + wake_margin, 0.5 * self.tool.head[0] + wake_margin
        if wake_radius is not None:
            r2 = float(wake_radius) ** 2

            def near(pos):
                return tz - pos[2] < wake_height and (tx - pos[0]) ** 2 + (ty - pos[1]) ** 2 < r2
        else:
            def near(pos):
                dx, dy = pos[0] - tx, pos[1] - ty
                return tz - pos[2] < wake_height and abs(dx * ux + dy * uy) < hu and abs(dy * ux - dx * uy) < hv
        for i, pos in self._asleep.items():
            if pos is not None:     # asleep at pos
                if near(pos):
                    p.setCollisionFilterGroupMask(i, -1, _LOOSE_GROUP, _ALL_BUT_LOOSE, physicsClientId=cid)
                    p.changeDynamics(i, -1, activationState=p.ACTIVATION_STATE_WAKE_UP
                                     | p.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=cid)
                    self._asleep[i] = None
                continue
            pos = p.getBasePositionAndOrientation(i, physicsClientId=cid)[0]
            if near(pos):
                continue            # the tool may touch it: stays awake
            v, w = p.getBaseVelocity(i, physicsClientId=cid)
            if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] < rest_speed ** 2 and w[0] * w[0] + w[1] * w[1] + w[2] * w[2] < rest_spin ** 2:
                self._sleep(i, pos)

    def _sleep(self, body: int, pos) -> None:
        """Put a loose body to sleep and out of the collision detection (:meth:`update_loose`)."""
        p, cid = self.p, self.cid
        p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING | p.ACTIVATION_STATE_SLEEP,
                         physicsClientId=cid)
        p.setCollisionFilterGroupMask(body, -1, 0, 0, physicsClientId=cid)
        self._asleep[body] = tuple(pos)

    def loose_positions(self) -> Dict[str, np.ndarray]:
        """World positions (n, 3) of the loose bodies, per object they were put on.

        Returns
        -------
        dict of str to ndarray (n, 3)
        """
        return {k: np.array([self.p.getBasePositionAndOrientation(i, physicsClientId=self.cid)[0] for i in v]).reshape(-1, 3)
                for k, v in self.loose.items()}

    def inside(self, name: str, points) -> np.ndarray:
        """Which table-plane points (n, >=2) lie inside the footprint of object ``name`` (n,) bool.

        Parameters
        ----------
        name : str
        points : array-like (n, >=2)
            Table-plane points (x, y first).

        Returns
        -------
        ndarray (n,) of bool
        """
        obj = self.objects[name]
        R, c = self.object_pose(name)
        loc = (np.asarray(points, dtype=np.float64)[:, :2] - c[:2]) @ R[:2, :2]
        a, b = 0.5 * obj.size[0], 0.5 * obj.size[1]
        if obj.kind == "ellipse":
            return (loc[:, 0] / a) ** 2 + (loc[:, 1] / b) ** 2 <= 1.0
        return (np.abs(loc[:, 0]) <= a) & (np.abs(loc[:, 1]) <= b)

    # ------------------------------------------------------------------------------ tool
    def add_tool(self, kind: str = "broom", length: float = 0.15, width: float = 0.16, tool_mass: float = 0.3,
                 tilt: float = 0.7, held: bool = False, head=(0.03, 0.024), head_mass: float = 0.05,
                 tilt_axis: str = "y",
                 contact_stiffness: float | None = None, contact_damping: float | None = None,
                 friction: float = 0.5, max_force: float = 500.0) -> Tool:
        """The tool on the tool link: "broom" (handle + head box ``head`` = (depth along the tool x
        axis, height) m, ``width`` m long along the tool y axis, collision on the head; its bottom face
        at the tool point) or "rolling_pin" (handle + cylinder along the tool y axis, collision on the
        pin); ``tool_mass`` kg is added to the tool link (inertia ``tool_mass length^2 / 3`` about each
        axis). The flange is tilted by ``tilt`` rad about the tool's ``tilt_axis`` ("y": the head's
        axis, "x": the sweep direction) from the handle (as a broom is held): with the tool
        perpendicular to the worktop the WAM's wrist then stays away from its singularity (joints 5
        and 7 aligned); which axis keeps it away depends on the yaws the task uses.

        ``held=False``: a kinematic body moved onto the tool link every step (:meth:`sync_tool`).
        ``held=True`` (broom only): a dynamic body of ``head_mass`` kg (COM at the head's centre)
        held to the tool link by a fixed constraint of at most ``max_force`` N (module docstring),
        lateral friction ``friction``, soft contacts ``contact_stiffness`` N/m / ``contact_damping``
        N s/m per contact point if given (the bristles' compliance).

        Parameters
        ----------
        kind : {"broom", "rolling_pin"}, default "broom"
        length : float, default 0.15
            Flange to tool point (m).
        width : float, default 0.16
            Head / pin length (m).
        tool_mass : float, default 0.3
            Added to the tool link (kg).
        tilt : float, default 0.7
            Handle tilt (rad).
        held : bool, default False
        head : (float, float), default (0.03, 0.024)
            Broom head depth and height (m).
        head_mass : float, default 0.05
        tilt_axis : {"x", "y"}, default "y"
        contact_stiffness, contact_damping : float, optional
            Both or neither.
        friction : float, default 0.5
        max_force : float, default 500.0
            Of the holding constraint (N).

        Returns
        -------
        Tool

        Raises
        ------
        ValueError
            Naming ``kind``, ``tool`` (one is held already), ``held``, ``head_mass``/``max_force``,
            ``tilt_axis`` or ``contact_stiffness``/``contact_damping``.
        """
        if kind not in ("broom", "rolling_pin"):
            raise ValueError(f"kind: expected 'broom' or 'rolling_pin', got {kind!r}")
        if self.tool is not None:
            raise ValueError("tool: the robot already holds a tool")
        if held and kind != "broom":
            raise ValueError("held: only the broom is a held (dynamic) tool")
        if held and not (head_mass > 0 and max_force > 0):
            raise ValueError(f"head_mass, max_force: expected > 0, got {head_mass}, {max_force}")
        if tilt_axis not in ("x", "y"):
            raise ValueError(f"tilt_axis: expected 'x' or 'y', got {tilt_axis!r}")
        if (contact_stiffness is None) != (contact_damping is None):
            raise ValueError("contact_stiffness, contact_damping: give both or neither")
        p, cid = self.p, self.cid
        c, s = float(np.cos(tilt)), float(np.sin(tilt))
        if tilt_axis == "y":
            mount = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
            qm = [0.0, float(np.sin(tilt / 2)), 0.0, float(np.cos(tilt / 2))]
        else:
            mount = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
            qm = [float(np.sin(tilt / 2)), 0.0, 0.0, float(np.cos(tilt / 2))]
        def at(v):  # a point of the tool frame in the tool-link frame
            return (mount @ np.asarray(v, dtype=np.float64)).tolist()
        handle = ([0.01, 0.01, length / 2], at([0, 0, length / 2]))
        com = np.zeros(3)
        hd, hh = float(head[0]), float(head[1])
        if kind == "broom":
            head_c = at([0, 0, length - hh / 2])
            he = [hd / 2, width / 2, hh / 2]
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=he, collisionFramePosition=head_c,
                                         collisionFrameOrientation=qm, physicsClientId=cid)
            vis = p.createVisualShapeArray([p.GEOM_BOX, p.GEOM_BOX], halfExtents=[handle[0], he],
                                           visualFramePositions=[handle[1], head_c],
                                           visualFrameOrientations=[qm, qm],
                                           rgbaColors=[[0.6, 0.4, 0.2, 1], [0.9, 0.8, 0.2, 1]], physicsClientId=cid)
            com = np.array(head_c)
        else:
            r = 0.02
            orn = p.multiplyTransforms([0, 0, 0], qm, [0, 0, 0], [float(np.sin(np.pi / 4)), 0.0, 0.0,
                                                                   float(np.cos(np.pi / 4))])[1]  # cylinder axis z -> y
            col = p.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=width, collisionFramePosition=at([0, 0, length - r]),
                                         collisionFrameOrientation=orn, physicsClientId=cid)
            vis = p.createVisualShapeArray([p.GEOM_BOX, p.GEOM_CYLINDER], halfExtents=[handle[0], [0, 0, 0]],
                                           radii=[0, r], lengths=[0, width], visualFramePositions=[handle[1], at([0, 0, length - r])],
                                           visualFrameOrientations=[qm, orn],
                                           rgbaColors=[[0.6, 0.4, 0.2, 1], [0.85, 0.7, 0.5, 1]], physicsClientId=cid)
        st = p.getLinkState(self.sim.body, self._tool_link, computeForwardKinematics=True, physicsClientId=cid)
        if held:
            # PyBullet reports and constrains a body by its COM frame: the head's COM is at the head's
            # centre, so the body frame (= the tool-link frame) sits at -com in it
            body = p.createMultiBody(float(head_mass), col, vis, st[4], st[5], baseInertialFramePosition=com.tolist(),
                                     physicsClientId=cid)
            dyn = dict(lateralFriction=friction, linearDamping=0.0, angularDamping=0.0,
                       activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING)
            if contact_stiffness is not None:
                if not (contact_stiffness > 0 and contact_damping >= 0):
                    raise ValueError(f"contact_stiffness, contact_damping: expected > 0 and >= 0, got "
                                     f"{contact_stiffness}, {contact_damping}")
                dyn.update(contactStiffness=float(contact_stiffness), contactDamping=float(contact_damping))
            p.changeDynamics(body, -1, physicsClientId=cid, **dyn)
            # the constraint's parent frame is given in the tool link's COM frame (PyBullet's convention):
            # the link frame sits at -R_i^T c_i in it (c_i, R_i: the link's inertial offset and rotation)
            info = p.getDynamicsInfo(self.sim.body, self._tool_link, physicsClientId=cid)
            Ri = np.array(p.getMatrixFromQuaternion(info[4])).reshape(3, 3)
            cons = p.createConstraint(self.sim.body, self._tool_link, body, -1, p.JOINT_FIXED, [0, 0, 0],
                                      (-Ri.T @ np.asarray(info[3])).tolist(), (-com).tolist(),
                                      parentFrameOrientation=p.invertTransform([0, 0, 0], info[4])[1],
                                      physicsClientId=cid)
            p.changeConstraint(cons, maxForce=float(max_force), physicsClientId=cid)
        else:
            body = p.createMultiBody(0.0, col, vis, [0, 0, 0], physicsClientId=cid)
            cons = -1
        self._no_robot_contact(body)
        # the tool's inertia joins the tool link (the robot's dynamics in PyBullet, hence gravity
        # compensation and the impedance model, include it; without it the wrist's 8e-5 kg m^2
        # makes the 1 kHz hand guidance numerically unstable)
        p.changeDynamics(self.sim.body, self._tool_link, mass=tool_mass,
                         localInertiaDiagonal=[tool_mass * length ** 2 / 3] * 3, physicsClientId=cid)
        self.tool = Tool(kind, float(length), float(width), body, mount, bool(held), cons, com, (hd, hh))
        self.place_tool()
        return self.tool

    def sync_tool(self) -> None:
        """Move a kinematic tool body onto the tool link (call before every physics step); a held tool
        moves with the physics (nothing to do)."""
        if self.tool is None or self.tool.held:
            return
        st = self.p.getLinkState(self.sim.body, self._tool_link, computeForwardKinematics=True, physicsClientId=self.cid)
        self.p.resetBasePositionAndOrientation(self.tool.body, st[4], st[5], physicsClientId=self.cid)

    def place_tool(self) -> None:
        """Put the tool body onto the tool link at rest (after the robot was teleported): a held
        tool's COM frame at the link pose + its COM offset, zero velocity; a kinematic one synced."""
        if self.tool is None:
            return
        if not self.tool.held:
            self.sync_tool()
            return
        p, cid = self.p, self.cid
        st = p.getLinkState(self.sim.body, self._tool_link, computeForwardKinematics=True, physicsClientId=cid)
        R = np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        p.resetBasePositionAndOrientation(self.tool.body, (np.asarray(st[4]) + R @ self.tool.com).tolist(), st[5],
                                          physicsClientId=cid)
        p.resetBaseVelocity(self.tool.body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=cid)

    def reset(self, q, qd=None) -> None:
        """Teleport the robot to joint angles ``q (n,)`` (:meth:`RobotSim.reset`, at rest unless ``qd``)
        and put the tool onto its link (:meth:`place_tool`).

        Parameters
        ----------
        q : array-like (n,)
            Joint angles.
        qd : array-like (n,), optional
            Joint velocities (default at rest).
        """
        self.sim.reset(q, qd)
        self.place_tool()

    def tool_point(self, pose) -> Tuple[np.ndarray, np.ndarray]:
        """Tool-link poses (..., 4, 4) -> tool-point positions (..., 3) and yaws (...,).

        Parameters
        ----------
        pose : array-like (..., 4, 4)
            Tool-link poses.

        Returns
        -------
        positions : ndarray (..., 3)
        yaws : ndarray (...)
        """
        pose = np.asarray(pose, dtype=np.float64)
        off, mount = (np.zeros(3), np.eye(3)) if self.tool is None else (self.tool.offset, self.tool.mount)
        Rt = pose[..., :3, :3] @ mount
        return pose[..., :3, 3] + Rt @ off, tool_yaw(Rt)

    def flange_target(self, x, yaw) -> Tuple[np.ndarray, np.ndarray]:
        """Tool-point targets x (..., 3), yaw (...,) (tool perpendicular to the worktop) -> tool-link
        positions (..., 3), rotations (..., 3, 3).

        Parameters
        ----------
        x : array-like (..., 3)
            Tool-point positions.
        yaw : array-like (...)
            Tool yaws (rad).

        Returns
        -------
        positions : ndarray (..., 3)
            Tool-link positions.
        rotations : ndarray (..., 3, 3)
            Tool-link rotations.
        """
        R = tool_rotation(yaw)
        off, mount = (np.zeros(3), np.eye(3)) if self.tool is None else (self.tool.offset, self.tool.mount)
        return np.asarray(x, dtype=np.float64) - R @ off, R @ mount.T

    def step(self, tau) -> None:
        """Sync a kinematic tool, then one physics step of the robot with torques ``tau``.

        Parameters
        ----------
        tau : array-like (n,)
            Joint torques (N m).
        """
        self.sync_tool()
        self.sim.step(tau)

    def close(self) -> None:
        """Close the simulator's PyBullet client."""
        self.sim.close()
