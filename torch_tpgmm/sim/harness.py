"""PyBullet harness for the thesis's robots (3.2, 4.2): torque control, impedance, demos, replay.

The simulation loads the same URDF as :mod:`torch_tpgmm.robot.kinematics` (``robot.urdf_path``)
with ``URDF_USE_INERTIA_FROM_FILE``, maps joints **by name** (PyBullet interleaves fixed joints
in its indices), disables the default velocity motors and all default damping, and runs in
``DIRECT`` mode unless ``gui=True``. Everything is deterministic: the only randomness (optional
torque noise, scripted-teacher variations) comes from the simulator's ``rng``
(:func:`~torch_tpgmm.core.validation.numpy_rng` of ``random_state``).

Controllers (torques ``tau (n,)``; ``g + c = ID(q, qd, 0)`` from PyBullet's inverse dynamics):

* gravity compensation: ``tau = g(q)`` (+ optional joint damping ``-d qd``);
* joint-space computed torque: ``tau = ID(q, qd, qdd* + Kp (q* - q) + Kd (qd* - qd))``;
* task-space impedance (3.2.1, (3.15)): the end effector follows the virtual spring-damper
  ``xdd = K (mu - x) + D (mud - xd) + mudd`` with attractor ``mu`` = GMR mean, stiffness ``K``
  from the GMR precision (:func:`~torch_tpgmm.dynamics.stiffness.stiffness_from_covariance`, gains in 1/s^2) and damping
  ``D = 2 zeta sqrtm(K)``; realised by operational-space inertia shaping
  ``tau = J^T Lambda xdd + g + c + N^T M (Kn (q_rest - q) - Dn qd)``, Lambda = (J M^-1 J^T)^-1,
  N^T = I - J^T Lambda J M^-1. ``feedforward=False`` gives the thesis's form
  ``xdd = K (mu - x) - D xd`` exactly. The WAM also holds its tool orientation (the thesis's
  wrench keeping the rolling pin perpendicular to the worktop) with a rotational spring.
"""
from __future__ import annotations

import itertools
import math
from typing import Callable, Dict, List, Sequence, Tuple

import numpy as np
import torch

from .impedance import impedance_gains, impedance_torque, task_error, task_vector
from ..robot.kinematics import Robot, load_robot
from ..robot.ik import orientation_error
from .records import Demonstration, Execution, Push, resample
from ..core.validation import numpy_rng

__all__ = ["RobotSim"]


def _quaternion_xyzw(R: np.ndarray) -> list:
    """Unit quaternion (x, y, z, w) of a rotation matrix (3, 3) (Shepperd's method)."""
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"rotation: expected a finite (3, 3) matrix, got shape {R.shape}")
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax([R[0, 0], R[1, 1], R[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    n = float(np.sqrt(sum(v * v for v in q)))
    return [float(v) / n for v in q]


def _pb():
    import pybullet
    return pybullet


class RobotSim:
    """A robot in its own PyBullet physics client (DIRECT by default).

    Parameters
    ----------
    robot : {"wam", "coman"} or Robot, default "wam"
        The robot; the same URDF as the kinematics.
    dt : float, default 1e-3
        Simulation step (s).
    gui : bool, default False
        Open PyBullet's GUI instead of a DIRECT client.
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The randomness of the optional torque noise and of the scripted teacher (``self.rng``,
        :func:`~torch_tpgmm.core.validation.numpy_rng`: an int draws the same numbers in every
        simulator built with it).
    gravity : (float, float, float), default (0.0, 0.0, -9.81)
        Gravity (m/s^2).
    torque_noise : float, default 0.0
        Standard deviation (N m) of Gaussian noise added to every commanded torque.
    collision : bool, default True
        Give the robot's links their URDF collision shapes. ``False`` loads the URDF without
        them: nothing can touch the robot (constraints, e.g. a held tool, still act), the dynamics
        are unchanged and a step skips the robot's collision detection.

    Raises
    ------
    ValueError
        If ``dt`` is not positive or the robot is unknown; naming ``random_state`` for anything but
        None, an int >= 0, a ``torch.Generator`` or a ``numpy.random.Generator``.
    """

    def __init__(self, robot: str | Robot = "wam", dt: float = 1e-3, gui: bool = False,
                 random_state=0, gravity: Sequence[float] = (0.0, 0.0, -9.81), torque_noise: float = 0.0,
                 collision: bool = True):
        p = _pb()
        self.p = p
        self.robot = load_robot(robot) if isinstance(robot, str) else robot
        if not (dt > 0):
            raise ValueError(f"dt: must be > 0, got {dt}")
        self.dt = float(dt)
        self.rng = numpy_rng(random_state)
        self.torque_noise = float(torque_noise)
        self.cid = p.connect(p.GUI if gui else p.DIRECT)
        p.resetSimulation(physicsClientId=self.cid)
        p.setGravity(*gravity, physicsClientId=self.cid)
        p.setTimeStep(self.dt, physicsClientId=self.cid)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=self.cid)
        self.collision = bool(collision)
        flags = p.URDF_USE_INERTIA_FROM_FILE | (0 if self.collision else p.URDF_IGNORE_COLLISION_SHAPES)
        self.body = p.loadURDF(str(self.robot.urdf_path), useFixedBase=True, flags=flags, physicsClientId=self.cid)
        nj = p.getNumJoints(self.body, physicsClientId=self.cid)
        info = [p.getJointInfo(self.body, i, physicsClientId=self.cid) for i in range(nj)]
        self._jmap = {x[1].decode(): x[0] for x in info}
        self._lmap = {x[12].decode(): x[0] for x in info}
        self._lmap[self.robot.base_link] = -1
        movable = [x[0] for x in info if x[2] != p.JOINT_FIXED]
        missing = [n for n in self.robot.joint_names if n not in self._jmap]
        if missing:
            raise ValueError(f"robot.joint_names: {missing} not found in the PyBullet model of "
                             f"{self.robot.urdf_path.name}; it has {sorted(self._jmap)}")
        self.joint_indices = [self._jmap[n] for n in self.robot.joint_names]
        if sorted(self.joint_indices) != sorted(movable):
            raise ValueError("robot.joint_names: must name every movable joint of the URDF "
                             "(PyBullet's inverse dynamics uses all of them)")
        # PyBullet's dynamics calls take all DoFs in index order; q uses joint_names order
        self._dof_order = np.argsort(self.joint_indices)      # pb dof k <- q[_dof_order[k]]
        self._q_of_dof = np.argsort(self._dof_order)           # q[i] <- pb dof _q_of_dof[i]
        self._same_order = bool(np.all(self._dof_order == np.arange(len(self._dof_order))))
        missing_links = [l for l in self.robot.end_links if l not in self._lmap]
        if missing_links:
            raise ValueError(f"robot.end_links: {missing_links} not in the PyBullet model")
        self.ee_indices = [self._lmap[l] for l in self.robot.end_links]
        for i in range(-1, nj):
            p.changeDynamics(self.body, i, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                             physicsClientId=self.cid)
        p.setJointMotorControlArray(self.body, self.joint_indices, p.VELOCITY_CONTROL,
                                    forces=[0.0] * len(self.joint_indices), physicsClientId=self.cid)
        # calculateJacobian's localPosition: measured with PyBullet 3.2.7, the point is taken in
        # the URDF link frame (not the COM frame its docs mention), so the link origin is (0, 0, 0);
        # tests/test_sim.py::test_sim_jacobian_matches_kinematics guards this against kinematics.
        self._ee_local = [[0.0, 0.0, 0.0] for _ in self.ee_indices]
        self._step_count = 0
        self._eye_cache: Dict[int, np.ndarray] = {}
        self._ee_cache = (-1, None, None)
        self.pushes: List[Push] = []
        self.objects: Dict[str, int] = {}
        self.t = 0.0
        lo, hi = self.robot.joint_limits()
        self.lower, self.upper = lo.numpy(), hi.numpy()
        self.n = len(self.joint_indices)
        self._zeros = np.zeros(self.n)
        self._zeros_list = [0.0] * self.n
        self.reset(np.clip(np.zeros(self.n), self.lower, self.upper))

    # ------------------------------------------------------------------------------ basics
    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        if self.cid is not None:
            self.p.disconnect(self.cid)
            self.cid = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):  # pragma: no cover
        try:
            self.close()
        except Exception:
            pass

    def _check_q(self, q, name="q", clamp=False):
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.n,):
            raise ValueError(f"{name}: expected shape ({self.n},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"{name}: contains NaN or Inf")
        if clamp:
            return np.clip(q, self.lower, self.upper)
        bad = (q < self.lower - 1e-9) | (q > self.upper + 1e-9)
        if np.any(bad):
            j = int(np.argmax(bad))
            raise ValueError(f"{name}: joint {self.robot.joint_names[j]!r} = {q[j]:.6g} outside "
                             f"[{self.lower[j]:.6g}, {self.upper[j]:.6g}]")
        return q

    def reset(self, q, qd=None) -> None:
        """Teleport to joint angles ``q`` with velocities ``qd``; the simulation time restarts at 0.

        Parameters
        ----------
        q : array-like (n,)
            Joint angles, within the limits.
        qd : array-like (n,) or None, default None
            Joint velocities (default 0).

        Raises
        ------
        ValueError
            If ``q`` has the wrong shape or is outside the joint limits.
        """
        q = self._check_q(q)
        qd = np.zeros(self.n) if qd is None else np.asarray(qd, dtype=np.float64)
        for j, a, v in zip(self.joint_indices, q, qd):
            self.p.resetJointState(self.body, j, float(a), float(v), physicsClientId=self.cid)
        self.t = 0.0

    def state(self) -> Tuple[np.ndarray, np.ndarray]:
        """The current joint state, ``robot.joint_names`` order.

        Returns
        -------
        q : numpy.ndarray (n,)
        qd : numpy.ndarray (n,)
        """
        st = self.p.getJointStates(self.body, self.joint_indices, physicsClientId=self.cid)
        q, qd = np.empty(self.n), np.empty(self.n)
        for i, s in enumerate(st):
            q[i], qd[i] = s[0], s[1]
        return q, qd

    def _to_pb(self, v) -> list:
        if self._same_order:
            return np.asarray(v, dtype=np.float64).tolist()
        return np.asarray(v, dtype=np.float64)[self._dof_order].tolist()

    def task_dynamics(self, q, qd) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The terms of a task-space controller at ``(q, qd)`` in one go (the sim's own state is not used).

        Parameters
        ----------
        q : array-like (n,)
            Joint angles, ``robot.joint_names`` order.
        qd : array-like (n,)
            Joint velocities.

        Returns
        -------
        J : numpy.ndarray (3E, n)
            The end links' positional Jacobians stacked.
        M : numpy.ndarray (n, n)
            Joint-space inertia.
        bias : numpy.ndarray (n,)
            ``g(q) + c(q, qd) = ID(q, qd, 0)``.
        """
        J, M = self.jacobians_and_inertia(q)
        bias = np.array(self.inverse_dynamics_list(q, qd, self._zeros_list))
        return J, M, bias

    def jacobians_and_inertia(self, q, angular: bool = False) -> tuple:
        """The end links' positional Jacobians and the joint-space inertia at ``q``.

        Both are views of one array made from PyBullet's ``calculateJacobian`` (per end link) and
        ``calculateMassMatrix``.

        Parameters
        ----------
        q : list of float or array-like (n,)
            Joint angles (a list is fastest), ``robot.joint_names`` order.
        angular : bool, default False
            Also return the angular Jacobians (world frame, from the same ``calculateJacobian``
            calls).

        Returns
        -------
        J : numpy.ndarray (3E, n)
            Rows ``[v_1; ...; v_E]`` at the end-link origins.
        M : numpy.ndarray (n, n)
        J_angular : numpy.ndarray (3E, n)
            Rows ``[omega_1; ...]``; only with ``angular``.
        """
        p, body, cid, z = self.p, self.body, self.cid, self._zeros_list
        ql = self._list_pb(q)
        rows, ang = (), ()
        for li, loc in zip(self.ee_indices, self._ee_local):
            jl, ja = p.calculateJacobian(body, li, loc, ql, z, z, physicsClientId=cid)
            rows += jl
            ang += ja
        rows += tuple(p.calculateMassMatrix(body, ql, physicsClientId=cid))
        if angular:
            rows += ang
        n, E3 = len(ql), 3 * len(self.ee_indices)   # (fromiter on the flattened rows: ~2x faster than np.array)
        JM = np.fromiter(itertools.chain.from_iterable(rows), np.float64, len(rows) * n).reshape(len(rows), n)
        if not self._same_order:
            o = self._q_of_dof
            idx = np.r_[np.arange(E3), E3 + o] if not angular else np.r_[np.arange(E3), E3 + o, E3 + n + np.arange(E3)]
            JM = JM[:, o][idx]
        if angular:
            return JM[:E3], JM[E3:E3 + n], JM[E3 + n:]
        return JM[:E3], JM[E3:]

    def inverse_dynamics_list(self, q, qd, qdd) -> list:
        """:meth:`inverse_dynamics` in the control-loop form (no array conversions).

        PyBullet's recursive Newton-Euler.

        Parameters
        ----------
        q : list of float or array-like (n,)
            Joint angles (lists are fastest), ``robot.joint_names`` order.
        qd : list of float or array-like (n,)
            Joint velocities.
        qdd : list of float or array-like (n,)
            Joint accelerations.

        Returns
        -------
        list of float
            ``tau`` (n,).
        """
        tau = self.p.calculateInverseDynamics(self.body, self._list_pb(q), self._list_pb(qd), self._list_pb(qdd),
                                              physicsClientId=self.cid)
        return list(tau) if self._same_order else [tau[i] for i in self._q_of_dof]

    def _list_pb(self, v) -> list:
        """A list in PyBullet's DOF order from ``v`` (n,) in ``robot.joint_names`` order (lists pass as they are)."""
        if self._same_order and type(v) is list:
            return v
        return self._to_pb(v)

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """``tau = M(q) qdd + c(q, qd) + g(q)`` from PyBullet.

        Parameters
        ----------
        q : array-like (n,)
            Joint angles, ``robot.joint_names`` order.
        qd : array-like (n,)
            Joint velocities.
        qdd : array-like (n,)
            Joint accelerations.

        Returns
        -------
        numpy.ndarray (n,)
        """
        return np.array(self.inverse_dynamics_list(q, qd, qdd))

    def gravity_torque(self, q) -> np.ndarray:
        """Gravity compensation torque ``g(q)``: inverse dynamics at rest.

        Parameters
        ----------
        q : array-like (n,)
            Joint angles.

        Returns
        -------
        numpy.ndarray (n,)
        """
        z = np.zeros(self.n)
        return self.inverse_dynamics(q, z, z)

    def mass_matrix(self, q) -> np.ndarray:
        """Joint-space inertia ``M(q)``, rows and columns in ``robot.joint_names`` order.

        Parameters
        ----------
        q : array-like (n,)
            Joint angles.

        Returns
        -------
        numpy.ndarray (n, n)
        """
        M = np.array(self.p.calculateMassMatrix(self.body, self._to_pb(q), physicsClientId=self.cid))
        return M if self._same_order else M[np.ix_(self._q_of_dof, self._q_of_dof)]

    def end_effector(self, q, qd):
        """Per end link: position, orientation, Jacobian and twist (the sim must be at ``(q, qd)``).

        Parameters
        ----------
        q : array-like (n,)
            Joint angles, ``robot.joint_names`` order.
        qd : array-like (n,)
            Joint velocities.

        Returns
        -------
        x : numpy.ndarray (E, 3)
        R : numpy.ndarray (E, 3, 3)
        J : numpy.ndarray (E, 6, n)
            Rows ``[v; omega]`` at the link origin.
        twist : numpy.ndarray (E, 6)
        """
        p = self.p
        xs, Rs, Js = [], [], []
        ql, z = self._to_pb(q), [0.0] * self.n
        for li, loc in zip(self.ee_indices, self._ee_local):
            st = p.getLinkState(self.body, li, computeForwardKinematics=True, physicsClientId=self.cid)
            xs.append(st[4])
            Rs.append(p.getMatrixFromQuaternion(st[5]))
            jl, ja = p.calculateJacobian(self.body, li, loc, ql, z, z, physicsClientId=self.cid)
            Js.append(jl + ja)
        J = np.array(Js)
        if not self._same_order:
            J = J[:, :, self._q_of_dof]
        X, RR = np.array(xs), np.array(Rs).reshape(-1, 3, 3)
        self._ee_cache = (self._step_count, X, RR)
        return X, RR, J, J @ qd

    def add_push(self, link: str, force: Sequence[float], t_start: float, t_end: float) -> Push:
        """Register an external force on ``link`` for the time window ``[t_start, t_end)``.

        Parameters
        ----------
        link : str
            A link of the robot.
        force : sequence of 3 floats
            Force (N), world frame, at the link's frame origin.
        t_start : float
            Start (s of simulation time).
        t_end : float
            End (s), > ``t_start``.

        Returns
        -------
        Push

        Raises
        ------
        ValueError
            If the link is unknown, the force is not 3 finite numbers, or ``t_end <= t_start``.
        """
        if link not in self._lmap:
            raise ValueError(f"link: {link!r} is not a link of {self.robot.name}")
        f = np.asarray(force, dtype=np.float64)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ValueError(f"force: expected 3 finite numbers, got {force}")
        if not t_end > t_start:
            raise ValueError("t_end: must be greater than t_start")
        push = Push(link, f.tolist(), float(t_start), float(t_end))
        self.pushes.append(push)
        return push

    def step(self, tau) -> None:
        """Apply torques for one step of ``dt`` (plus the torque noise and the active pushes).

        Parameters
        ----------
        tau : array-like (n,) or list of n floats
            Joint torques (N m), ``robot.joint_names`` order; a list or tuple is taken as it is (the
            control loops' form).

        Raises
        ------
        ValueError
            If ``tau`` has the wrong shape or holds NaN/Inf.
        """
        p = self.p
        if type(tau) in (list, tuple) and len(tau) == self.n:
            taul = tau
        else:
            tau = np.asarray(tau, dtype=np.float64)
            if tau.shape != (self.n,):
                raise ValueError(f"tau: expected shape ({self.n},) (one torque per joint of robot.joint_names), "
                                 f"got {tau.shape}")
            taul = tau.tolist()
        if not math.isfinite(sum(taul)):        # (one scalar check: inf - inf and NaN propagate)
            if not np.all(np.isfinite(np.asarray(taul, dtype=np.float64))):
                raise ValueError("tau: contains NaN or Inf")
        if self.torque_noise > 0:
            taul = (np.asarray(taul, dtype=np.float64) + self.rng.normal(0.0, self.torque_noise, self.n)).tolist()
        for push in self.pushes:
            if push.t_start <= self.t < push.t_end:
                li = self._lmap[push.link]
                pos = (p.getLinkState(self.body, li, computeForwardKinematics=True, physicsClientId=self.cid)[4]
                       if li >= 0 else p.getBasePositionAndOrientation(self.body, physicsClientId=self.cid)[0])
                p.applyExternalForce(self.body, li, push.force, pos, p.WORLD_FRAME, physicsClientId=self.cid)
        p.setJointMotorControlArray(self.body, self.joint_indices, p.TORQUE_CONTROL, forces=taul,
                                    physicsClientId=self.cid)
        p.stepSimulation(physicsClientId=self.cid)
        self.t += self.dt
        self._step_count += 1

    # ------------------------------------------------------------------------------ controllers
    def gravity_compensation(self, q, qd, damping: float = 0.0) -> np.ndarray:
        """``tau = g(q) - damping qd``.

        Parameters
        ----------
        q : array-like (n,)
            Joint angles, ``robot.joint_names`` order.
        qd : array-like (n,)
            Joint velocities.
        damping : float, default 0.0
            Viscous joint damping (N m s/rad).

        Returns
        -------
        numpy.ndarray (n,)
        """
        return self.gravity_torque(q) - damping * qd

    def computed_torque(self, q, qd, q_des, qd_des, qdd_des, kp: float = 400.0, kd: float | None = None):
        """Computed-torque control ``tau = ID(q, qd, qdd* + kp (q* - q) + kd (qd* - qd))``.

        Parameters
        ----------
        q : array-like (n,)
            Joint angles, ``robot.joint_names`` order.
        qd : array-like (n,)
            Joint velocities.
        q_des : array-like (n,)
            Desired joint angles.
        qd_des : array-like (n,)
            Desired velocities.
        qdd_des : array-like (n,)
            Desired accelerations.
        kp : float, default 400.0
            Position gain (1/s^2).
        kd : float or None, default None
            Velocity gain (1/s); default ``2 sqrt(kp)`` (critical).

        Returns
        -------
        numpy.ndarray (n,)
        """
        kd = 2.0 * np.sqrt(kp) if kd is None else kd
        return self.inverse_dynamics(q, qd, qdd_des + kp * (q_des - q) + kd * (qd_des - qd))

    def impedance(self, q, qd, x_des, xd_des=None, xdd_des=None, K=None, D=None, R_des=None,
                  k_rot: float = 400.0, zeta: float = 1.0, q_rest=None, k_null: float = 25.0,
                  feedforward: bool = True, orientation: bool | None = None) -> np.ndarray:
        """Task-space impedance torques (:mod:`torch_tpgmm.sim.impedance`), one control step.

        Parameters
        ----------
        q : array-like (n,)
            Joint angles, ``robot.joint_names`` order.
        qd : array-like (n,)
            Joint velocities.
        x_des : array-like (E, 3)
            The attractor (e.g. the GMR mean).
        xd_des : array-like (E, 3) or None, default None
            Its velocity (feed-forward).
        xdd_des : array-like (E, 3) or None, default None
            Its acceleration (feed-forward).
        K : float, array-like (3, 3) or (E, 3, 3), or None, default None
            Stiffness (1/s^2; default 900 I).
        D : array-like or None, default None
            Damping (default ``2 zeta sqrtm(K)``; pass it precomputed in loops).
        R_des : array-like (E, 3, 3) or None, default None
            Orientation targets, held with gain ``k_rot`` when ``orientation``.
        k_rot : float, default 400.0
            Rotational stiffness (1/s^2).
        zeta : float, default 1.0
            Damping ratio.
        q_rest : array-like (n,) or None, default None
            Null-space posture (default the current ``q``).
        k_null : float, default 25.0
            Null-space gain (1/s^2).
        feedforward : bool, default True
            Use the attractor's derivatives; False gives the thesis's (3.15) ``xdd = K (mu - x) - D xd``.
        orientation : bool or None, default None
            Control the orientation (default: when ``R_des`` is given).

        Returns
        -------
        numpy.ndarray (n,)
            Joint torques.
        """
        E = len(self.ee_indices)
        orientation = (R_des is not None) if orientation is None else orientation
        K6, D6 = self.impedance_gains(K, D, k_rot, zeta, orientation)
        x_des = np.asarray(x_des, dtype=np.float64).reshape(E, 3)
        v6 = a6 = None
        if feedforward and xd_des is not None:
            v6 = task_vector(np.asarray(xd_des, dtype=np.float64).reshape(E, 3), orientation)
        if feedforward and xdd_des is not None:
            a6 = task_vector(np.asarray(xdd_des, dtype=np.float64).reshape(E, 3), orientation)
        R_des = None if not orientation else np.broadcast_to(np.asarray(R_des, dtype=np.float64), (E, 3, 3))
        return self._impedance_core(q, qd, x_des, v6, a6, K6, D6, R_des, q if q_rest is None else q_rest, k_null)

    def impedance_gains(self, K=None, D=None, k_rot: float = 400.0, zeta: float = 1.0, orientation: bool = True):
        """Block task-space gains of this robot's end links (:func:`torch_tpgmm.sim.impedance.impedance_gains`).

        Parameters
        ----------
        K : float, array-like (3, 3) or (E, 3, 3), or None, default None
            Translational stiffness (1/s^2; default 900 I).
        D : array-like or None, default None
            Translational damping (default ``2 zeta sqrtm(K)``).
        k_rot : float, default 400.0
            Rotational stiffness (1/s^2).
        zeta : float, default 1.0
            Damping ratio.
        orientation : bool, default True
            Include the rotational block.

        Returns
        -------
        K6 : numpy.ndarray (m, m)
        D6 : numpy.ndarray (m, m)
            ``m = 6E`` with orientation, ``3E`` without.
        """
        return impedance_gains(len(self.ee_indices), K, D, k_rot, zeta, orientation)

    def _task_vector(self, v: np.ndarray, orientation: bool) -> np.ndarray:
        """:func:`~torch_tpgmm.sim.impedance.task_vector` (the task layer's fast controllers call it here)."""
        return task_vector(v, orientation)

    def _impedance_core(self, q, qd, x_des, v6, a6, K6, D6, R_des, q_rest, k_null):
        """One impedance step with prepared (m,) task vectors and (m, m) gains (:meth:`impedance`):
        the end links' states and Jacobians at ``q`` from PyBullet, then
        :func:`~torch_tpgmm.sim.impedance.impedance_torque`."""
        p, body, cid = self.p, self.body, self.cid
        ql, z = self._to_pb(q), self._zeros_list
        xs, Rs, Js = [], [], []
        for e, li in enumerate(self.ee_indices):
            st = p.getLinkState(body, li, computeForwardKinematics=True, physicsClientId=cid)
            jl, ja = p.calculateJacobian(body, li, self._ee_local[e], ql, z, z, physicsClientId=cid)
            xs.append(st[4])
            if R_des is None:
                Js += jl
            else:
                Rs.append(np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3))
                Js += jl + ja
        Jt = np.array(Js)
        if not self._same_order:
            Jt = Jt[:, self._q_of_dof]
        err = task_error(x_des, xs, Rs, R_des)
        M = self.mass_matrix(q)
        bias = self.inverse_dynamics(q, qd, self._zeros)
        return impedance_torque(Jt, err, q, qd, M, bias, K6, D6, v6, a6, q_rest, k_null, self._eps_eye(Jt.shape[0]))

    def _eps_eye(self, m: int) -> np.ndarray:
        e = self._eye_cache.get(m)
        if e is None:
            e = self._eye_cache[m] = 1e-8 * np.eye(m)
        return e

    # ------------------------------------------------------------------------------ execution
    def _record(self, n_steps, control, x_ref, q_ref=None) -> Execution:
        E = len(self.ee_indices)
        t = np.empty(n_steps)
        Q, QD, TAU = (np.empty((n_steps, self.n)) for _ in range(3))
        X, RR = np.empty((n_steps, E, 3)), np.empty((n_steps, E, 3, 3))
        p = self.p
        for k in range(n_steps):
            q, qd = self.state()
            tau = control(k, q, qd)
            t[k], Q[k], QD[k], TAU[k] = self.t, q, qd, tau
            if self._ee_cache[0] == self._step_count:   # the controller already read the end links
                X[k], RR[k] = self._ee_cache[1], self._ee_cache[2]
            else:
                for e, li in enumerate(self.ee_indices):
                    st = p.getLinkState(self.body, li, computeForwardKinematics=True, physicsClientId=self.cid)
                    X[k, e] = st[4]
                    RR[k, e] = np.reshape(p.getMatrixFromQuaternion(st[5]), (3, 3))
            self.step(tau)
        return Execution(t, Q, QD, TAU, X, RR, x_ref, q_ref)

    def hold(self, q, duration: float, damping: float = 0.0) -> Execution:
        """Start at rest at ``q`` and apply gravity compensation only, for ``duration`` s.

        Parameters
        ----------
        q : array-like (n,)
            Joint angles.
        duration : float
            Time (s).
        damping : float, default 0.0
            Viscous joint damping (N m s/rad).

        Returns
        -------
        Execution
        """
        self.reset(q)
        n = int(round(duration / self.dt))
        T0 = self.robot.forward_kinematics(torch.as_tensor(np.asarray(q, dtype=np.float64)))
        x0 = T0[..., :3, 3].numpy().reshape(1, -1, 3).repeat(n, 0)
        return self._record(n, lambda k, q_, qd_: self.gravity_compensation(q_, qd_, damping), x0,
                            np.repeat(np.asarray(q, dtype=np.float64)[None], n, 0))

    def track_joint_trajectory(self, q_traj, dt_traj: float, kp: float = 400.0, kd: float | None = None,
                               settle: float = 0.0, clamp: bool = True) -> Execution:
        """Computed-torque tracking of a joint trajectory, then ``settle`` s holding its last sample.

        Starts at rest at ``q_traj[0]``.

        Parameters
        ----------
        q_traj : array-like (T, n)
            Joint trajectory.
        dt_traj : float
            Its sampling step (s).
        kp : float, default 400.0
            Position gain (1/s^2).
        kd : float or None, default None
            Velocity gain (default ``2 sqrt(kp)``).
        settle : float, default 0.0
            Time held at the end (s).
        clamp : bool, default True
            Clamp samples outside the joint limits into them (else they raise).

        Returns
        -------
        Execution

        Raises
        ------
        ValueError
            If ``q_traj`` has the wrong shape, holds NaN/Inf, or (``clamp=False``) leaves the limits.
        """
        q_traj = np.asarray(getattr(q_traj, "detach", lambda: q_traj)(), dtype=np.float64)
        if q_traj.ndim != 2 or q_traj.shape[1] != self.n:
            raise ValueError(f"q_traj: expected (T, {self.n}), got {q_traj.shape}")
        if not np.all(np.isfinite(q_traj)):
            raise ValueError("q_traj: contains NaN or Inf")
        q_traj = np.clip(q_traj, self.lower, self.upper) if clamp else np.stack([self._check_q(x, "q_traj") for x in q_traj])
        n = int(round(((len(q_traj) - 1) * dt_traj + settle) / self.dt)) + 1
        qs, qds, qdds = resample(q_traj, dt_traj, n, self.dt)
        x_ref = self.robot.forward_kinematics(torch.as_tensor(qs), limits="clamp")[..., :3, 3].numpy().reshape(n, -1, 3)
        self.reset(q_traj[0], qds[0])
        return self._record(n, lambda k, q, qd: self.computed_torque(q, qd, qs[k], qds[k], qdds[k], kp, kd),
                            x_ref, qs)

    def track_task_trajectory(self, x_traj, dt_traj: float, stiffness=None, q0=None, R_des=None,
                              settle: float = 0.0, **impedance_options) -> Execution:
        """Task-space impedance execution of a reference path (e.g. a GMR mean) as the attractor.

        The stiffness is interpolated per step; the robot starts at rest at ``q0``; pushes
        registered with :meth:`add_push` act during the run.

        Parameters
        ----------
        x_traj : array-like (T, 3) or (T, E, 3)
            The reference.
        dt_traj : float
            Its sampling step (s).
        stiffness : array-like (T, 3, 3) or (T, E, 3, 3), or None, default None
            Gains (1/s^2), e.g. :func:`~torch_tpgmm.dynamics.stiffness.stiffness_from_covariance` of
            the GMR covariances; default 900 I.
        q0 : array-like (n,) or None, default None
            Start (default: IK of the first point from the current posture).
        R_des : array-like (E, 3, 3) or None, default None
            Orientation targets (default: the start orientation, for one end link).
        settle : float, default 0.0
            Time held at the end (s).
        **impedance_options
            ``zeta``, ``k_rot``, ``k_null``, ``feedforward``, ``orientation`` of :meth:`impedance`.

        Returns
        -------
        Execution

        Raises
        ------
        ValueError
            If ``x_traj`` holds NaN/Inf or an option is unknown.
        """
        E = len(self.ee_indices)
        x_traj = np.asarray(getattr(x_traj, "detach", lambda: x_traj)(), dtype=np.float64)
        x_traj = x_traj.reshape(len(x_traj), E, 3)
        if not np.all(np.isfinite(x_traj)):
            raise ValueError("x_traj: contains NaN or Inf")
        n = int(round(((len(x_traj) - 1) * dt_traj + settle) / self.dt)) + 1
        xs, xds, xdds = resample(x_traj, dt_traj, n, self.dt)
        zeta = impedance_options.pop("zeta", 1.0)
        k_rot = impedance_options.pop("k_rot", 400.0)
        k_null = impedance_options.pop("k_null", 25.0)
        feedforward = impedance_options.pop("feedforward", True)
        orientation = impedance_options.pop("orientation", E == 1)
        if impedance_options:
            raise ValueError(f"impedance_options: unknown {sorted(impedance_options)}")
        if stiffness is None or np.ndim(stiffness) == 0:
            K6, D6 = self.impedance_gains(900.0 if stiffness is None else stiffness, None, k_rot, zeta, orientation)
            K6s, D6s = np.broadcast_to(K6, (n,) + K6.shape), np.broadcast_to(D6, (n,) + D6.shape)
        else:
            Kt = np.asarray(stiffness, dtype=np.float64).reshape(len(x_traj), -1, 3, 3)
            Ks = resample(np.broadcast_to(Kt, (len(x_traj), E, 3, 3)), dt_traj, n, self.dt)[0]
            K6s, D6s = self.impedance_gains(Ks, None, k_rot, zeta, orientation)
        if feedforward:
            V6, A6 = task_vector(xds, orientation), task_vector(xdds, orientation)  # (n, m)
        if q0 is None:
            cur = torch.as_tensor(self.state()[0])
            q0 = self.robot.inverse_kinematics(torch.as_tensor(x_traj[0] if E > 1 else x_traj[0, 0]),
                                               q0=cur).q.numpy()
        self.reset(q0)
        if orientation:
            R_des = self.end_effector(*self.state())[1] if R_des is None else \
                np.broadcast_to(np.asarray(R_des, dtype=np.float64), (E, 3, 3))
        else:
            R_des = None
        q_rest = np.asarray(q0, dtype=np.float64)
        if feedforward:
            def control(k, q, qd):
                return self._impedance_core(q, qd, xs[k], V6[k], A6[k], K6s[k], D6s[k], R_des, q_rest, k_null)
        else:
            def control(k, q, qd):
                return self._impedance_core(q, qd, xs[k], None, None, K6s[k], D6s[k], R_des, q_rest, k_null)
        return self._record(n, control, xs)

    # ------------------------------------------------------------------------------ demos
    def add_object(self, name: str, position=(0.0, 0.0, 0.0), rotation=None, size=(0.05, 0.05, 0.01)) -> int:
        """A tracked object (a visual-only box, no collision, no mass) whose pose is a task frame.

        Parameters
        ----------
        name : str
            Its name (unique).
        position : (float, float, float), default (0.0, 0.0, 0.0)
            Position (m).
        rotation : array-like (3, 3) or None, default None
            Rotation matrix (identity when None).
        size : (float, float, float), default (0.05, 0.05, 0.01)
            The box's extents (m).

        Returns
        -------
        int
            The PyBullet body id.

        Raises
        ------
        ValueError
            If the name exists.
        """
        p = self.p
        if name in self.objects:
            raise ValueError(f"name: object {name!r} exists")
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[s / 2 for s in size], physicsClientId=self.cid)
        bid = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=vis,
                                basePosition=list(position), physicsClientId=self.cid)
        self.objects[name] = bid
        self.set_object_pose(name, position, rotation)
        return bid

    def set_object_pose(self, name: str, position, rotation=None) -> None:
        """Teleport a tracked object.

        Parameters
        ----------
        name : str
            The object.
        position : array-like (3,)
            Position (m).
        rotation : array-like (3, 3) or None, default None
            Rotation matrix (identity when None).

        Raises
        ------
        ValueError
            If there is no object of that name.
        """
        if name not in self.objects:
            raise ValueError(f"name: no object {name!r}; objects: {sorted(self.objects)}")
        q = [0.0, 0.0, 0.0, 1.0] if rotation is None else _quaternion_xyzw(np.asarray(rotation, dtype=np.float64))
        self.p.resetBasePositionAndOrientation(self.objects[name], [float(v) for v in position], q,
                                               physicsClientId=self.cid)

    def object_frame(self, name: str) -> Tuple[np.ndarray, np.ndarray]:
        """The frame of a tracked object, ``x = A z + b``.

        Parameters
        ----------
        name : str
            The object.

        Returns
        -------
        A : numpy.ndarray (3, 3)
            Its rotation.
        b : numpy.ndarray (3,)
            Its position.
        """
        pos, orn = self.p.getBasePositionAndOrientation(self.objects[name], physicsClientId=self.cid)
        return np.array(self.p.getMatrixFromQuaternion(orn)).reshape(3, 3), np.array(pos)

    def record_demonstration(self, teacher: Callable[[float], np.ndarray], duration: float, q0,
                             sample_dt: float = 0.01, object_motion: Callable[[float], Dict] | None = None,
                             hand_stiffness: float = 3000.0, hand_damping: float | None = None,
                             wrist_stiffness: float = 20.0, posture_stiffness: float = 2.0,
                             joint_damping: float = 0.5) -> Demonstration:
        """Kinesthetic-like demonstration from a scripted teacher.

        The robot is gravity compensated (plus viscous joint damping). The teacher's hand pulls each
        end link towards ``teacher(t)`` with an external spring-damper force, keeps the WAM's tool
        orientation with a torsional spring and guides the posture lightly towards ``q0``. Every
        ``sample_dt`` s the joint angles, end-link poses and object frames are recorded.

        Parameters
        ----------
        teacher : callable
            ``teacher(t) -> array (E, 3) or (3,)``, the hand's target at time ``t`` (s).
        duration : float
            Length of the demonstration (s).
        q0 : array-like (n,)
            Start posture.
        sample_dt : float, default 0.01
            Recording step (s).
        object_motion : callable or None, default None
            ``object_motion(t) -> {name: (position, rotation or None)}`` moves tracked objects.
        hand_stiffness : float, default 3000.0
            The teacher's pull (N/m).
        hand_damping : float or None, default None
            Its damping (N s/m; default critical for 1 kg).
        wrist_stiffness : float, default 20.0
            Torsional spring holding the tool orientation (N m/rad).
        posture_stiffness : float, default 2.0
            Pull towards ``q0`` (N m/rad).
        joint_damping : float, default 0.5
            Viscous joint damping (N m s/rad).

        Returns
        -------
        Demonstration
        """
        p = self.p
        E = len(self.ee_indices)
        self.reset(q0)
        hd = 2.0 * np.sqrt(hand_stiffness) if hand_damping is None else hand_damping
        n = int(round(duration / self.dt)) + 1
        every = max(1, int(round(sample_dt / self.dt)))
        names = list(self.objects)
        R0 = self.end_effector(*self.state())[1]
        q0 = np.asarray(q0, dtype=np.float64)
        ts, qs, As, bs = [], [], [], []
        for k in range(n):
            if object_motion is not None:
                for name, pose in object_motion(self.t).items():
                    self.set_object_pose(name, *pose) if isinstance(pose, tuple) else self.set_object_pose(name, pose)
            q, qd = self.state()
            if k % every == 0:
                ts.append(self.t)
                qs.append(q)
                fr = [self.object_frame(m) for m in names]
                As.append(np.array([f[0] for f in fr]).reshape(len(names), 3, 3))
                bs.append(np.array([f[1] for f in fr]).reshape(len(names), 3))
            target = np.asarray(teacher(self.t), dtype=np.float64).reshape(E, 3)
            x, R, J, tw = self.end_effector(q, qd)
            for e, li in enumerate(self.ee_indices):
                f = hand_stiffness * (target[e] - x[e]) - hd * tw[e, :3]
                p.applyExternalForce(self.body, li, f.tolist(), x[e].tolist(), p.WORLD_FRAME,
                                     physicsClientId=self.cid)
                if E == 1:
                    eo = orientation_error(R[e], R0[e])
                    tq = wrist_stiffness * eo - 2.0 * np.sqrt(wrist_stiffness) * 0.1 * tw[e, 3:]
                    p.applyExternalTorque(self.body, li, tq.tolist(), p.WORLD_FRAME, physicsClientId=self.cid)
            tau = self.gravity_compensation(q, qd, joint_damping) + posture_stiffness * (q0 - q)
            self.step(tau)
        Q = np.array(qs)
        pose = self.robot.forward_kinematics(torch.as_tensor(Q), limits="clamp").numpy().reshape(len(Q), E, 4, 4)
        return Demonstration(np.array(ts), Q, pose, np.array(As), np.array(bs), names)
