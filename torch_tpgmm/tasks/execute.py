"""Reproduction on the simulated WAM (3.2.1): TP-GMR attractor + precision -> impedance at 1 kHz.

For the frames of a new situation, TP-GMR (3.8)-(3.9) on the time input gives per control step
the attractor ``mu_t`` (tool point ``[x1, x2, x3]`` and, when modelled, the yaw) and its
covariance ``Sigma_t``. The virtual spring-damper (3.14)-(3.15)

    xdd = K^P_t (mu_t - x) + K^V_t (mud_t - xd) + mudd_t,    K^V_t = 2 sqrtm(K^P_t)

has its stiffness from the precision of the position block (:func:`dynamics.stiffness_from_covariance`,
eigenvalues of ``Sigma_t^{-1}`` mapped log-linearly into ``[kP_min, kP_max]``); the attractor's
velocity and acceleration are feed-forward terms (``feedforward=False`` gives the thesis's
``xdd = K^P (mu - x) - K^V xd`` exactly). :meth:`RobotSim.impedance` realises it by operational-space
inertia shaping at every 1 kHz physics step, with the tool held perpendicular to the worktop and
turned to the model's yaw (rotational spring ``k_rot``). The time input is open loop, so the TP-GMR
of all control steps is computed in one batched call before the loop (identical numbers to one
call per step; ``bench/bench_tasks.py`` times both).

A reproduction the robot cannot follow is stopped or flagged, never an exception that aborts the
caller's job and never a silent NaN: ``Reproduction.followed`` False, ``reason`` one of
``REASONS`` and ``message`` with the numbers. Reasons: ``"start_unreachable"`` (no IK solution for
the attractor's start with the tool perpendicular to the worktop: the robot starts from the
closest posture IK finds and the reproduction is executed and flagged), ``"joint_speed"``
(non-finite or above ``qd_max``: stopped), ``"simulation"`` (the physics step refused the
torques: stopped), ``"joint_limit"`` (a tracking error above ``follow_tol`` while a joint sat at
its limit), ``"tracking_error"`` (above ``follow_tol`` otherwise).
"""
from __future__ import annotations

import gc
import time
from dataclasses import dataclass, field
from typing import List, Sequence

import numpy as np
import torch

from ..control.tracking import lqt_gains
from ..dynamics.stiffness import damping_from_stiffness, stiffness_from_covariance
from ..mixtures.frames import Frames
from ..mixtures.tpgmm import TPGMM
from .scene import Scene
from .teacher import start_posture
from .render import snapshot

__all__ = ["Reproduction", "attractor", "pose_attractor", "reproduce", "lqt_impedance", "OnlineTPGMR", "REASONS", "GAINS"]

GAINS = ("stiffness", "lqt")      # how reproduce turns the TP-GMR precision into feedback gains
REASONS = ("start_unreachable", "joint_speed", "simulation", "joint_limit", "tracking_error")
LIMIT_TOL = 1e-3                 # rad: a joint within this of its limit sits at the limit


class OnlineTPGMR:
    """TP-GMR (3.8)-(3.9) for one scalar input (time) per call, for a controller that queries it
    every control step.

    The product of the observed frames (3.1)-(3.3)/(4.1)-(4.3) is computed once
    (:meth:`TPGMM.product_parameters`, fixed frames), then each call is the 1-D-input GMR in
    numpy: ``h_i ∝ w_i N(t; mu_i^t, S_i^tt)``, ``mu = sum_i h_i (mu_i^O + S_i^Ot (t - mu_i^t) / S_i^tt)``,
    covariance by exact moment matching. ~20 us per call instead of ~1 ms for a ``regress`` call.
    Input dimension 0 is the input (time), dimensions ``1..D-1`` the outputs.

    Parameters
    ----------
    model : TPGMM
        A fitted TP-GMM with ``D`` features, feature 0 the time input.
    frames : Frames
        One fixed set of the model's frames (no leading batch dimensions).

    Raises
    ------
    ValueError
        If ``frames`` carries leading batch dimensions (the product is not one ``(K, D)`` mixture).
    """

    def __init__(self, model: TPGMM, frames: Frames):
        with torch.no_grad():
            w, mu, cov = model.product_parameters(frames)
        w, mu, cov = w.double().numpy(), mu.double().numpy(), cov.double().numpy()
        if mu.ndim != 2:
            raise ValueError("frames: expected one fixed set of frames (no leading dims)")
        self.s_tt = cov[:, 0, 0]                                   # (K,)
        self.mu_t = mu[:, 0]
        self.gain = cov[:, 1:, 0] / self.s_tt[:, None]             # (K, Do)
        self.mu_o = mu[:, 1:]
        self.cond = cov[:, 1:, 1:] - self.gain[:, :, None] * cov[:, None, 0, 1:]   # (K, Do, Do)
        self.logc = np.log(w) - 0.5 * np.log(2 * np.pi * self.s_tt)
        self._cond_flat = self.cond.reshape(len(w), -1)            # (K, Do*Do): one matmul per call
        self._neg_half_inv_s = -0.5 / self.s_tt

    def __call__(self, t: float):
        """GMR (3.9) of the outputs at one input value.

        Parameters
        ----------
        t : float
            The input (time, s).

        Returns
        -------
        mean : numpy.ndarray (D-1,)
            Conditional mean of the outputs, float64.
        covariance : numpy.ndarray (D-1, D-1)
            Conditional covariance of the outputs (moment-matched mixture), float64.
        """
        d = t - self.mu_t
        lh = self.logc + self._neg_half_inv_s * d * d
        h = np.exp(lh - lh.max())
        h /= h.sum()
        m = self.mu_o + self.gain * d[:, None]                     # (K, Do)
        mean = h @ m
        dm = m - mean
        cov = (h @ self._cond_flat).reshape(dm.shape[1], dm.shape[1]) + (dm.T * h) @ dm
        return mean, cov


@dataclass
class Reproduction:
    """One executed reproduction, one row per 1 kHz control step.

    Attributes
    ----------
    t : numpy.ndarray (T,)
        Time of each control step (s).
    q : numpy.ndarray (T, n)
        Joint angles (rad).
    x : numpy.ndarray (T, Do)
        Executed tool point ``[x1, x2, x3(, yaw)]`` (m, rad), FK of ``q``.
    attractor : numpy.ndarray (T, Do)
        The TP-GMR mean (3.9).
    covariance : numpy.ndarray (T, Do, Do)
        The TP-GMR covariance (3.9).
    stiffness : numpy.ndarray (T, 3, 3)
        Position stiffness ``K^P_t`` (1/s^2).
    error : numpy.ndarray (T,)
        Position tracking error (m).
    followed : bool
        Whether the robot could follow the attractor.
    message : str
        If not followed, why, with the numbers (``""`` otherwise).
    images : list of numpy.ndarray (h, w, 3)
        Snapshots taken during the reproduction (uint8 RGB), empty if none.
    image_times : list of float
        Time of each snapshot (s).
    timings : dict
        Wall-clock time of the preparation (``"prepare_s"``) and of the control loop (``"loop_s"``),
        s; the process CPU time of the control loop (``"loop_cpu_s"``, s); the number of executed
        steps (``"steps"``); with LQT gains also ``"lqt_r"``.
    reason : str
        One of ``REASONS`` if not followed, ``""`` otherwise.
    gains : str
        ``"stiffness"`` or ``"lqt"``: how the feedback gains were made (:func:`reproduce`).
    control_effort : float
        The mean squared task-space acceleration the control law commanded along the executed
        states, ``mean_t |u_t|^2`` (m^2/s^4), the effort term of the LQT cost, measured the same way
        for both gains (NaN until set).
    orientation : numpy.ndarray (T, 4) or None
        With a quaternion model (:func:`pose_attractor`): the executed head orientation
        (:func:`~.tool_orientation.head_quaternion` of FK), ``(w, x, y, z)``; None otherwise. ``x`` then
        holds ``[x1, x2, x3, yaw]`` with the executed head's yaw, ``attractor`` the target position and
        its orientation's yaw, ``covariance`` the (T, 6, 6) tangent covariance.
    orientation_target : numpy.ndarray (T, 4) or None
        The TP-GMR orientation target (unit quaternions), with a quaternion model.
    orientation_error : numpy.ndarray (T,) or None
        Rotation angle between executed and target orientation (rad), with a quaternion model.
    """
    t: np.ndarray
    q: np.ndarray
    x: np.ndarray
    attractor: np.ndarray
    covariance: np.ndarray
    stiffness: np.ndarray
    error: np.ndarray
    followed: bool
    message: str = ""
    images: List[np.ndarray] = field(default_factory=list)
    image_times: List[float] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    reason: str = ""
    gains: str = "stiffness"
    control_effort: float = float("nan")
    orientation: np.ndarray | None = None
    orientation_target: np.ndarray | None = None
    orientation_error: np.ndarray | None = None

    @property
    def tracking_rms(self) -> float:
        """RMS position tracking error (m) over the executed steps."""
        return float(np.sqrt(np.mean(self.error ** 2)))

    @property
    def max_error(self) -> float:
        """Largest position tracking error (m) over the executed steps."""
        return float(self.error.max())


def attractor(model: TPGMM, frames: Frames, duration: float, dt: float = 1e-3, missing: str | None = None):
    """TP-GMR (3.8)-(3.9) of the outputs on the time grid ``t_k = k dt``, ``k = 0..round(duration / dt)``.

    Input dimension 0 of the model is time, dimensions ``1..D-1`` the outputs; one batched
    :meth:`TPGMM.regress` call over the whole grid.

    Parameters
    ----------
    model : TPGMM
        A fitted TP-GMM with ``D`` features, feature 0 the time input.
    frames : Frames
        One fixed set of the model's ``P`` frames (no leading batch dimensions).
    duration : float
        Length of the time grid (s).
    dt : float, default 1e-3
        Grid step (s).
    missing : str, optional
        How unobserved frames enter the regression (:meth:`TPGMM.regress`'s ``missing``: ``"observed"``,
        ``"mean"``, ``"broad"``, ``"infer"``); None: its default (the thesis's rule).

    Returns
    -------
    t : numpy.ndarray (T,)
        The time grid (s), ``T = round(duration / dt) + 1``.
    mean : numpy.ndarray (T, D-1)
        Attractor: the conditional mean of the outputs, float64.
    covariance : numpy.ndarray (T, D-1, D-1)
        Its conditional covariance, float64.

    Raises
    ------
    TypeError
        If ``frames`` is not a :class:`Frames`.
    ValueError
        If ``frames`` has a different number of frames than the model or leading batch dimensions,
        or if the regression gives non-finite values (named ``model``).
    """
    if not isinstance(frames, Frames):
        raise TypeError(f"frames: expected a Frames, got {type(frames).__name__}")
    return _grid_regression(model, frames, duration, dt, list(range(1, model.n_features)), "TP-GMR", missing)


def _grid_regression(model, frames, duration: float, dt: float, output_dims, name: str, missing: str | None = None):
    """``model.regress`` of ``output_dims`` on the time grid ``k dt`` (one fixed set of ``frames``, checked)
    -> t (T,), mean (T, .), covariance (T, ., .) float64; ``missing``: passed to ``regress`` when given;
    ValueError naming ``frames`` or ``model``."""
    if frames.n_frames != model.n_frames:
        raise ValueError(f"frames: expected {model.n_frames} frames for this model, got {frames.n_frames}")
    if frames.batch_shape:
        raise ValueError(f"frames: expected one fixed set of frames (no leading dims), got {tuple(frames.batch_shape)}")
    n = int(round(duration / dt)) + 1
    t = np.arange(n) * dt
    with torch.no_grad():
        tt = torch.as_tensor(t, dtype=model.means.dtype)[:, None]
        kw = {} if missing is None else {"missing": missing}
        mean, cov = model.regress(tt, frames, [0], output_dims, **kw)
    mean, cov = mean.double().numpy(), cov.double().numpy()
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ValueError(f"model: {name} gave non-finite attractors for these frames")
    return t, mean, cov


def pose_attractor(model, frames, duration: float, dt: float = 1e-3):
    """TP-GMR on the manifold (Zeestraten et al. 2017; thesis (3.8)-(3.9) in ``R^D``) of a
    :class:`~torch_tpgmm.manifolds.RiemannianTPGMM` on ``Product(Euclidean(1), Euclidean(3), Sphere3())``
    (time, tool point, head orientation) on the time grid ``t_k = k dt``: per step the product of the
    frames' Gaussians on the manifold, then GMR on the manifold (one batched ``regress`` call).

    Parameters
    ----------
    model : RiemannianTPGMM
        Fitted, on ``[t, x1, x2, x3, qw, qx, qy, qz]``.
    frames : ManifoldFrames
        One fixed set of the model's ``P`` frames (no leading batch dimensions).
    duration : float
        Length of the time grid (s).
    dt : float, default 1e-3
        Grid step (s).

    Returns
    -------
    t : numpy.ndarray (T,)
        The time grid (s).
    position : numpy.ndarray (T, 3)
        Tool-point attractor (m).
    orientation : numpy.ndarray (T, 4)
        Head-orientation attractor, unit quaternions ``(w, x, y, z)``.
    covariance : numpy.ndarray (T, 6, 6)
        In the tangent space at ``[position, orientation]``: position (m^2), then the orientation's
        body coordinates (half rotation angles, rad^2).

    Raises
    ------
    TypeError
        If ``frames`` is not a :class:`~torch_tpgmm.manifolds.ManifoldFrames`.
    ValueError
        Naming the argument: another manifold, frames with leading dimensions or another number of
        frames, non-finite regression output (``model``).
    """
    from ..manifolds import Euclidean, ManifoldFrames, Product, Sphere3
    if model.manifold != Product(Euclidean(1), Euclidean(3), Sphere3()):
        raise ValueError(f"model: expected a model on Product(Euclidean(1), Euclidean(3), Sphere3()), got "
                         f"{model.manifold!r}")
    if not isinstance(frames, ManifoldFrames):
        raise TypeError(f"frames: expected a ManifoldFrames, got {type(frames).__name__}")
    t, mean, cov = _grid_regression(model, frames, duration, dt, list(range(1, 8)), "TP-GMR on the manifold")
    return t, mean[:, :3], mean[:, 3:], cov


def _is_pose_model(model) -> bool:
    """Whether ``model`` is a Riemannian TP-GMM (time, position, orientation on ``S^3``) for :func:`reproduce`."""
    from ..manifolds import RiemannianTPGMM
    return isinstance(model, RiemannianTPGMM)


def _lean_kernel(sim, flange, V6, A6, K6, D6, R, q_rest, k_null, orientation_error: str = "matrix"):
    """The impedance step of :meth:`RobotSim._impedance_core` (one end link, position and orientation,
    operational-space inertia shaping with a null-space posture spring) with few small numpy calls:
    the PyBullet C++ calls (``calculateJacobian``, ``calculateMassMatrix``, ``calculateInverseDynamics``)
    as lists, the feed-forward term ``D6 v6 + a6`` of every step precomputed, the orientation error
    ``0.5 vee(R* R^T - R R*^T)`` from the six entries it needs, the two SPD solves straight through
    LAPACK ``dposv``, and the posture term without a third solve: with ``tau0 = M y``,
    ``y = k_null (q_rest - q) - d_null qd``, ``J M^-1 tau0 = J y`` and ``tau0 + c + g`` is one inverse
    dynamics call at ``qdd = y``::

        tau = J^T F + ID(q, qd, y),   (J M^-1 J^T + 1e-8 I) F = K6 e + D6 (v6 - J qd) + a6 - J y

    Same numbers as the core to rounding (1e-15 relative, ``tests/test_tasks_infra.py``).
    ``orientation_error="log"`` (the full-orientation target of a quaternion model): the rotational
    error is instead the rotation vector of ``R* R^T`` from the quaternion log map,
    :func:`~.tool_orientation.rotation_log_error` (equal to the matrix form to second order).
    flange (T, 3), V6 / A6 (T, 6) or None, K6 / D6 (T, 6, 6), R (T, 3, 3). Returns
    ``torque(k, q, qd, ql, qdl, st) -> tau (n,)`` with ql / qdl the joint angles / speeds as lists
    (q / qd, the same as arrays, are not used: the signature is the controllers') and ``st`` the tool
    link's ``getLinkState`` (forward kinematics computed) at q."""
    from scipy.linalg import lapack
    p, body, cid = sim.p, sim.body, sim.cid
    li, loc, n = sim.ee_indices[0], list(sim._ee_local[0]), sim.n
    z = [0.0] * n
    T = len(flange)
    ff = np.zeros((T, 6))
    if V6 is not None:
        ff += np.einsum("kij,kj->ki", D6, V6)
    if A6 is not None:
        ff += A6
    xs = np.ascontiguousarray(flange).tolist()
    K6, D6 = np.ascontiguousarray(K6), np.ascontiguousarray(D6)
    Rd = np.ascontiguousarray(R).tolist()
    kn, dn = float(k_null), 2.0 * float(np.sqrt(k_null))
    kq = (kn * np.asarray(q_rest, dtype=np.float64)).tolist()
    eps = 1e-8 * np.eye(6)
    dposv, jac = lapack.dposv, p.calculateJacobian
    mass, invdyn, quat = p.calculateMassMatrix, p.calculateInverseDynamics, p.getMatrixFromQuaternion
    array, solve_general = np.array, np.linalg.solve
    if orientation_error not in ("matrix", "log"):
        raise ValueError(f"orientation_error: expected 'matrix' or 'log', got {orientation_error!r}")
    log_error = orientation_error == "log"
    if log_error:                                                       # desired flange quaternions (w, x, y, z)
        from ..manifolds.quaternion import from_rotation_matrix
        from .tool_orientation import rotation_log_error
        Qd = from_rotation_matrix(torch.as_tensor(np.asarray(R, dtype=np.float64))).numpy().tolist()

    def torque(k, q, qd, ql, qdl, st):
        jl, ja = jac(body, li, loc, ql, z, z, physicsClientId=cid)
        J = array(jl + ja)                                              # (6, n) [v; omega]
        x, xe = st[4], xs[k]
        if log_error:
            e = array([xe[0] - x[0], xe[1] - x[1], xe[2] - x[2], *rotation_log_error(Qd[k], st[5])])
        else:
            r0, r1, r2, r3, r4, r5, r6, r7, r8 = quat(st[5])            # R, rows
            (d0, d1, d2), (d3, d4, d5), (d6, d7, d8) = Rd[k]            # R*, rows; S = R* R^T
            e = array([xe[0] - x[0], xe[1] - x[1], xe[2] - x[2],
                       0.5 * ((d6 * r3 + d7 * r4 + d8 * r5) - (d3 * r6 + d4 * r7 + d5 * r8)),
                       0.5 * ((d0 * r6 + d1 * r7 + d2 * r8) - (d6 * r0 + d7 * r1 + d8 * r2)),
                       0.5 * ((d3 * r0 + d4 * r1 + d5 * r2) - (d0 * r3 + d1 * r4 + d2 * r5))])
        yl = [a - kn * b - dn * c for a, b, c in zip(kq, ql, qdl)]     # M^-1 tau0: the posture spring
        Jqy = J @ array([qdl, yl]).T                                     # (6, 2): J qd, J y
        rhs = K6[k] @ e - D6[k] @ Jqy[:, 0] + ff[k] - Jqy[:, 1]          # a - J M^-1 tau0
        M = array(mass(body, ql, physicsClientId=cid))
        JT = J.T
        _, X, info = dposv(M, JT)                                        # M^-1 J^T (n, 6)
        if info:
            X = solve_general(M, JT)
        L = J @ X + eps
        _, F, info = dposv(L, rhs)
        if info:
            F = solve_general(L, rhs)
        return JT @ F + array(invdyn(body, ql, qdl, yl, physicsClientId=cid))   # + M y + c + g
    return torque


def _lean_controller(sim, flange, V6, A6, K6, D6, R, q_rest, k_null):
    """:func:`_lean_kernel` as a controller ``f(k, q, qd) -> tau (n,)`` (reads the tool link's state
    itself); ~3x cheaper per step than :meth:`RobotSim._impedance_core` (``bench/bench_tasks.py``)."""
    p, body, cid, li = sim.p, sim.body, sim.cid, sim.ee_indices[0]
    torque = _lean_kernel(sim, flange, V6, A6, K6, D6, R, q_rest, k_null)

    def f(k, q, qd):
        st = p.getLinkState(body, li, computeForwardKinematics=True, physicsClientId=cid)
        return torque(k, q, qd, q.tolist(), qd.tolist(), st)
    return f


def _lean_stepper(scene: Scene, torque, Q: np.ndarray, qd_max: float):
    """One whole 1 kHz step of :func:`reproduce` for :func:`_lean_kernel`'s torques, with the PyBullet
    calls cut to one of each: ``getJointStates`` (q, qd as lists and arrays; q stored in ``Q[k]``), the
    joint-speed check, the torque, the tool body moved onto the tool link from the same
    ``getLinkState`` the controller read (:meth:`Scene.sync_tool` would read it again: same state),
    the torques and ``stepSimulation`` (:meth:`RobotSim.step` without its checks, which are done
    here: finite torques; only used without torque noise and pushes). Same numbers as
    ``sim.state`` + controller + ``scene.step``. Returns ``advance(k) -> ""`` or the reason to stop."""
    import math
    sim = scene.sim
    p, body, cid, li, idx = sim.p, sim.body, sim.cid, sim.ee_indices[0], list(sim.joint_indices)
    getjs, getls, reset_base = p.getJointStates, p.getLinkState, p.resetBasePositionAndOrientation
    motors, step, TORQUE = p.setJointMotorControlArray, p.stepSimulation, p.TORQUE_CONTROL
    tool = None if scene.tool is None or scene.tool.held else scene.tool.body   # a kinematic tool is moved
    array, absolute, isfinite, dt = np.array, np.abs, math.isfinite, sim.dt
    vmin, vmax, vsum = min, max, sum

    def advance(k):
        js = getjs(body, idx, physicsClientId=cid)
        ql, qdl = [s[0] for s in js], [s[1] for s in js]
        Q[k] = ql
        if not (-qd_max <= vmin(qdl) and vmax(qdl) <= qd_max and isfinite(vsum(qdl))):   # NaN fails (the sum)
            return f"joint speed {absolute(array(qdl)).max():.3g} rad/s above qd_max at t = {k * dt:.3f} s"
        st = getls(body, li, computeForwardKinematics=True, physicsClientId=cid)
        forces = torque(k, None, None, ql, qdl, st).tolist()
        if not isfinite(sum(forces)):
            return f"t = {k * dt:.3f} s: tau: contains NaN or Inf"
        if tool is not None:
            reset_base(tool, st[4], st[5], physicsClientId=cid)
        motors(body, idx, TORQUE, forces=forces, physicsClientId=cid)
        step(physicsClientId=cid)
        sim.t += dt
        sim._step_count += 1
        return ""
    return advance


def _controller(sim, flange, vel, acc, K, Dm, R, k_rot, q_rest, k_null, lean: bool = True):
    """Per-step impedance torques ``f(k, q, qd)``. The task-space gain blocks of all steps are built
    once (:meth:`RobotSim.impedance_gains`, batched) and handed to the sim's impedance kernel, which
    saves ~40 % of the per-step cost of :meth:`RobotSim.impedance`; the public method is the
    fallback if the kernel is not available."""
    core = getattr(sim, "_impedance_core", None)
    if core is not None:
        try:
            K6, D6 = sim.impedance_gains(K[:, None], Dm[:, None], k_rot, 1.0, True)
            V6 = None if vel is None else sim._task_vector(vel[:, None], True)
            A6 = None if acc is None else sim._task_vector(acc[:, None], True)
            Rr = R[:, None]
            xs = flange[:, None]
            if lean and len(sim.ee_indices) == 1 and getattr(sim, "_same_order", False):
                return _lean_controller(sim, flange, V6, A6, K6, D6, R, q_rest, k_null)
            probe = core(q_rest, np.zeros_like(q_rest), xs[0], None if V6 is None else V6[0], None if A6 is None else A6[0],
                         K6[0], D6[0], Rr[0], q_rest, k_null)
            if np.shape(probe) == np.shape(q_rest):
                if V6 is None:
                    return lambda k, q, qd: core(q, qd, xs[k], None, None, K6[k], D6[k], Rr[k], q_rest, k_null)
                return lambda k, q, qd: core(q, qd, xs[k], V6[k], A6[k], K6[k], D6[k], Rr[k], q_rest, k_null)
        except (TypeError, AttributeError, ValueError):  # pragma: no cover - sim internals changed
            pass
    ff = vel is not None

    def public(k, q, qd):
        return sim.impedance(q, qd, flange[k], vel[k] if ff else None, acc[k] if ff else None, K=K[k], D=Dm[k],
                             R_des=R[k], k_rot=k_rot, q_rest=q_rest, k_null=k_null, feedforward=ff)
    return public


def _stepper(scene: Scene, flange, vel, acc, K, Dm, R, k_rot, q_rest, k_null, Q: np.ndarray, qd_max: float,
             orientation_error: str = "matrix"):
    """``advance(k) -> ""`` or the reason to stop: one 1 kHz step of :func:`reproduce` (read the joint
    state into ``Q[k]``, check the joint speeds, impedance torque, tool sync, physics step). The lean
    path (:func:`_lean_stepper`) for one end link without torque noise or pushes, else the sim's
    public calls (``sim.state``, :func:`_controller`, ``scene.step``; their orientation error is the
    matrix form, ``orientation_error`` is the lean kernel's)."""
    sim = scene.sim
    if (getattr(sim, "_impedance_core", None) is not None and len(sim.ee_indices) == 1
            and getattr(sim, "_same_order", False) and not sim.pushes and sim.torque_noise == 0):
        K6, D6 = sim.impedance_gains(K[:, None], Dm[:, None], k_rot, 1.0, True)
        V6 = None if vel is None else sim._task_vector(vel[:, None], True)
        A6 = None if acc is None else sim._task_vector(acc[:, None], True)
        return _lean_stepper(scene, _lean_kernel(sim, flange, V6, A6, K6, D6, R, q_rest, k_null, orientation_error),
                             Q, qd_max)
    ctrl = _controller(sim, flange, vel, acc, K, Dm, R, k_rot, q_rest, k_null)

    def advance(k):
        q, qd = sim.state()
        Q[k] = q
        if not np.all(np.isfinite(qd)) or np.abs(qd).max() > qd_max:
            return f"joint speed {np.abs(qd).max():.3g} rad/s above qd_max at t = {k * sim.dt:.3f} s"
        try:
            scene.step(ctrl(k, q, qd))
        except ValueError as e:
            return f"t = {k * sim.dt:.3f} s: {e}"
        return ""
    return advance


def lqt_impedance(position: np.ndarray, covariance: np.ndarray, dt: float, r: float | None = None,
                  kP_range=(200.0, 1600.0), r_scale: float = 1.0) -> tuple:
    """Feedback gains from a TP-GMR by linear quadratic tracking (minimal intervention).

    The tool point is a double integrator ``x = [p, v]``, ``x_{t+1} = A x_t + B u_t`` (the
    acceleration ``u`` is what the task-space impedance realises); the cost
    ``sum_t (x_t - mu_t)^T Q_t (x_t - mu_t) + r sum_t |u_t|^2`` tracks the attractor
    ``mu_t = [p_t, pd_t]`` (TP-GMR mean (3.8) and its finite-difference velocity) with
    ``Q_t = blockdiag(Sigma_t^{-1}, 0)``, the precision of the TP-GMR covariance (3.9): tight
    where the demonstrations agree, loose where they vary (Calinon's minimal-intervention
    controller; :func:`torch_tpgmm.control.lqt_gains`, the backward Riccati recursion). The
    optimal law ``u_t = k_t - K_t x_t``, ``K_t = [K^P_t, K^V_t]``, is the impedance
    ``u_t = a_t + K^P_t (p_t - x) + K^V_t (pd_t - xd)`` with the feed-forward acceleration
    ``a_t = k_t - K^P_t p_t - K^V_t pd_t``.

    Parameters
    ----------
    position : numpy.ndarray (T, 3)
        Attractor positions, one per control step.
    covariance : numpy.ndarray (T, 3, 3)
        Their TP-GMR covariances.
    dt : float
        Control period (s).
    r : float or None, default None
        Control cost (s^4). Default: the value that makes a constant precision equal to the
        median eigenvalue of ``Sigma_t^{-1}`` give the stiffness ``sqrt(kP_min kP_max)``: for the
        continuous double integrator the stationary gain is ``K^P = sqrt(q / r)``, so
        ``r = median(lambda) / (kP_min kP_max)``.
    kP_range : tuple of float, default (200.0, 1600.0)
        Only used for the default ``r`` (1/s^2).
    r_scale : float, default 1.0
        Factor on the default ``r`` (smaller: stiffer, closer tracking, more effort).

    Returns
    -------
    K : numpy.ndarray (T, 3, 3)
        ``K^P_t`` (1/s^2).
    D : numpy.ndarray (T, 3, 3)
        ``K^V_t`` (1/s).
    acceleration : numpy.ndarray (T, 3)
        ``a_t`` (m/s^2).
    r : float
        The control cost used.

    Raises
    ------
    ValueError
        If a covariance is not positive definite, or ``r`` is not positive.
    """
    p = torch.as_tensor(np.asarray(position, dtype=np.float64))
    c = torch.as_tensor(np.asarray(covariance, dtype=np.float64))
    L, info = torch.linalg.cholesky_ex(c)
    if bool((info != 0).any()):
        raise ValueError("covariance: the TP-GMR covariances must be positive definite")
    lam = torch.cholesky_inverse(L)                                  # Sigma_t^{-1} (T, 3, 3)
    if r is None:
        r = r_scale * float(torch.linalg.eigvalsh(lam).median()) / (float(kP_range[0]) * float(kP_range[1]))
    v = torch.as_tensor(np.gradient(p.numpy(), dt, axis=0))
    T = p.shape[0]
    Q = torch.zeros(T, 6, 6, dtype=torch.float64)
    Q[:, :3, :3] = lam
    g = lqt_gains(torch.cat([p, v], -1), Q, dt=dt, r=r)
    Kp, Kv = g.K[..., :3].numpy(), g.K[..., 3:].numpy()
    a = g.k.numpy() - np.einsum("tij,tj->ti", Kp, p.numpy()) - np.einsum("tij,tj->ti", Kv, v.numpy())
    return Kp, Kv, a, float(r)


def reproduce(scene: Scene, model: TPGMM, frames: Frames, duration: float, q0=None,
              kP_range=(200.0, 1600.0), precision_range=None, k_rot: float = 1600.0, k_null: float = 25.0,
              feedforward: bool = True, follow_tol: float = 0.05, qd_max: float = 20.0,
              camera=None, snapshot_times: Sequence[float] = (), yaw: float | None = None,
              gains: str = "stiffness", lqt_r: float | None = None, lqt_r_scale: float = 1.0,
              missing: str | None = None) -> Reproduction:
    """Execute the TP-GMR reproduction (3.8)-(3.9) for ``frames`` on ``scene``'s robot, under
    task-space impedance control whose stiffness follows the reproduction's precision (3.15)
    (module docstring).

    With a :class:`~torch_tpgmm.manifolds.RiemannianTPGMM` on ``[t, x1, x2, x3, q]`` (``q`` the head's
    full orientation on ``S^3``, :mod:`.tool_orientation`) and :class:`~torch_tpgmm.manifolds.ManifoldFrames`:
    the attractor is the TP-GMR on the manifold (:func:`pose_attractor`), the impedance holds the
    head at the target orientation (flange targets :func:`~.tool_orientation.flange_target_quaternion`,
    rotational spring ``k_rot`` on the quaternion log-map error, ``orientation_error="log"`` of the
    lean kernel), the start posture is IK of the first full pose, and the result carries the
    executed and target orientations and their angle (``Reproduction.orientation*``).

    Parameters
    ----------
    scene : Scene
        The task's scene (its simulator, tool and objects).
    model : TPGMM or RiemannianTPGMM
        TP-GMM on ``[t, x1, x2, x3]`` or ``[t, x1, x2, x3, yaw]`` (tool point, yaw in rad), or a
        Riemannian TP-GMM on ``[t, x1, x2, x3, q]`` (above).
    frames : Frames or ManifoldFrames
        The situation's frames (fixed, or per step).
    duration : float
        s.
    q0 : array-like (n,), optional
        Start posture (default: IK of the first attractor point).
    kP_range : (float, float), default (200.0, 1600.0)
        (kP_min, kP_max) 1/s^2.
    precision_range : (float, float), optional
        (lambda_lo, lambda_hi) of the position precision (default: its extremes along this
        reproduction).
    k_rot : float, default 1600.0
        Orientation stiffness.
    k_null : float, default 25.0
        Null-space posture gain.
    feedforward : bool, default True
        Add the attractor's velocity and acceleration (must stay True with ``gains="lqt"``).
    follow_tol : float, default 0.05
        Tracking error (m) beyond which the execution did not follow the attractor.
    qd_max : float, default 20.0
        Joint-speed limit (rad/s) that stops the execution.
    camera : optional
        Rendered frames (:func:`render.snapshot`) at ``snapshot_times``, in ``images``.
    snapshot_times : sequence of float, default ()
        s.
    yaw : float, optional
        The fixed tool yaw (rad) for a ``[t, x]`` model (default: the yaw of ``q0``, else pi/2).
    gains : {"stiffness", "lqt"}, default "stiffness"
        The precision's eigenvalues mapped into ``kP_range``
        (:func:`dynamics.stiffness_from_covariance`, critically damped), or linear quadratic
        tracking of the attractor weighted by its precision (:func:`lqt_impedance`).
    lqt_r : float, optional
        LQT control cost (default its rule times ``lqt_r_scale``).
    lqt_r_scale : float, default 1.0
    missing : {None, "observed", "mean", "broad", "infer"}, optional
        How unobserved frames enter the TP-GMR (:func:`attractor`; None: the model's default,
        the thesis's product over the observed frames).

    Returns
    -------
    Reproduction

    Raises
    ------
    ValueError
        Naming ``gains``, ``feedforward`` (False with LQT) or ``model`` (not 4 or 5 features).
    """
    sim = scene.sim
    if gains not in GAINS:
        raise ValueError(f"gains: expected one of {GAINS}, got {gains!r}")
    if gains == "lqt" and not feedforward:
        raise ValueError("feedforward: the LQT law has its own feed-forward term; feedforward=False is for "
                         "gains='stiffness'")
    pose_model = _is_pose_model(model)
    if not pose_model and model.n_features not in (4, 5):
        raise ValueError(f"model: expected n_features 4 ([t, x]) or 5 ([t, x, yaw]), got {model.n_features}")
    t0 = time.perf_counter()
    if pose_model:
        from .tool_orientation import flange_target_quaternion, quaternion_yaw
        t, pos, quat_target, cov = pose_attractor(model, frames, duration, sim.dt)
        yaw = np.unwrap(quaternion_yaw(quat_target))
        mean = np.c_[pos, yaw]
    else:
        t, mean, cov = attractor(model, frames, duration, sim.dt, missing)
        pos = mean[:, :3]
    if mean.shape[1] == 4:
        yaw = mean[:, 3]
    else:
        if yaw is None:
            yaw = np.pi / 2 if q0 is None else float(scene.tool_point(sim.robot.forward_kinematics(
                torch.as_tensor(np.asarray(q0, dtype=np.float64))).numpy())[1])
        yaw = np.full(len(t), float(yaw))
    c3 = torch.as_tensor(cov[:, :3, :3])
    if precision_range is None:
        lam = 1.0 / np.linalg.eigvalsh(cov[:, :3, :3])
        precision_range = (float(lam.min()), float(lam.max()))
    flange, R = flange_target_quaternion(scene, pos, quat_target) if pose_model else scene.flange_target(pos, yaw)
    vel = np.gradient(flange, sim.dt, axis=0)
    if gains == "lqt":
        # the law u = a + K^P (p - x) + K^V (pd - xd) in the tool point's coordinates, realised on
        # the flange: with the orientation held, flange and tool point differ by a rotated
        # constant offset, so p - x and the flange's error differ by that offset's change only
        K, Dm, acc, lqt_r = lqt_impedance(pos, cov[:, :3, :3], sim.dt, lqt_r, kP_range, lqt_r_scale)
    else:
        K = stiffness_from_covariance(c3, kP_range[0], kP_range[1], precision_range).numpy()
        Dm = damping_from_stiffness(K)
        acc = np.gradient(vel, sim.dt, axis=0)
    if not feedforward:
        vel = acc = None
    followed, reason, message = True, "", ""
    if q0 is None:
        q0, message = (_start_pose_or_closest(scene, flange[0], R[0]) if pose_model else
                       _start_posture_or_closest(scene, pos[0], float(yaw[0])))
        if message:
            followed, reason = False, "start_unreachable"
    q0 = np.asarray(q0, dtype=np.float64)
    scene.reset(q0)
    n = len(t)
    Q = np.empty((n, sim.n))
    advance = _stepper(scene, flange, vel, acc, K, Dm, R, k_rot, q0, k_null, Q, qd_max,
                       "log" if pose_model else "matrix")
    t_prep = time.perf_counter() - t0
    snaps = sorted(int(round(s / sim.dt)) for s in snapshot_times)
    images, image_times = [], []
    manage_loose = bool(getattr(scene, "_asleep", None))   # sleeping loose bodies (Scene.update_loose)
    t1, c1 = time.perf_counter(), time.process_time()
    k = 0
    # the loop allocates only short-lived objects: Python's cyclic garbage collector, which would
    # otherwise traverse every tracked object of the process (~3e5 with torch loaded) every few
    # thousand steps, is paused for it (reference counting still frees everything)
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for k in range(n):
            if snaps and k == snaps[0]:
                snaps.pop(0)
                scene.sync_tool()
                images.append(snapshot(scene, camera))
                image_times.append(k * sim.dt)
            if manage_loose and k % 10 == 0:
                scene.update_loose()
            step_message = advance(k)
            if step_message:
                followed = False
                reason = reason or ("joint_speed" if step_message.startswith("joint speed") else "simulation")
                message = _join(message, step_message)
                break
        else:
            k = n
    finally:
        if gc_was_enabled:
            gc.enable()
    t_loop, c_loop = time.perf_counter() - t1, time.process_time() - c1
    m = max(k, 1)
    pose = sim.robot.forward_kinematics(torch.as_tensor(Q[:m]), limits="clamp").numpy().reshape(m, 4, 4)
    xt, yw = scene.tool_point(pose)
    yw = np.unwrap(yw)
    yw += 2 * np.pi * np.round((yaw[0] - yw[0]) / (2 * np.pi))
    x = np.c_[xt, yw] if mean.shape[1] == 4 else xt
    err = np.linalg.norm(xt - pos[:m], axis=-1)
    effort = _control_effort(xt, pos[:m], sim.dt, K[:m], Dm[:m], None if acc is None else acc[:m],
                             gains == "lqt" or feedforward)
    if err.max() > follow_tol:
        limit = _limit_contact(Q[:m], sim.lower, sim.upper, sim.dt)
        message = _join(message, f"tracking error {err.max():.3g} m above follow_tol {follow_tol} m at "
                                 f"t = {int(err.argmax()) * sim.dt:.3f} s" + (f" ({limit})" if limit else ""))
        followed, reason = False, reason or ("joint_limit" if limit else "tracking_error")
    timings = {"prepare_s": t_prep, "loop_s": t_loop, "loop_cpu_s": c_loop, "steps": m}
    if gains == "lqt":
        timings["lqt_r"] = lqt_r
    rep = Reproduction(t[:m], Q[:m], x, mean[:m], cov[:m], K[:m], err, followed, message, images, image_times,
                       timings, reason, gains, effort)
    if pose_model:
        from .tool_orientation import head_quaternion, orientation_error_angle
        rep.orientation = head_quaternion(scene, pose)
        rep.orientation_target = quat_target[:m]
        rep.orientation_error = orientation_error_angle(quat_target[:m], rep.orientation)
    return rep


def _control_effort(x: np.ndarray, p: np.ndarray, dt: float, K: np.ndarray, D: np.ndarray,
                    acc: np.ndarray | None, feedforward: bool) -> float:
    """``mean_t |u_t|^2`` of the law ``u_t = a_t + K_t (p_t - x_t) + D_t (pd_t - xd_t)`` along the
    executed tool points ``x`` (T, 3) (velocities by finite differences); ``a_t`` the feed-forward
    acceleration ``acc`` (T, 3) when used (the flange's for the stiffness map, the LQT's own term
    otherwise), the reference velocity ``pd_t`` from ``p`` (T, 3)."""
    if len(x) < 2:
        return float("nan")
    xd, pd = np.gradient(x, dt, axis=0), np.gradient(p, dt, axis=0)
    u = np.einsum("tij,tj->ti", K, p - x) + np.einsum("tij,tj->ti", D, (pd if feedforward else 0.0) - xd)
    if feedforward and acc is not None:
        u = u + acc
    return float(np.mean(np.sum(u * u, -1)))


def _join(a: str, b: str) -> str:
    return f"{a}; {b}" if a else b


def _start_posture_or_closest(scene: Scene, x, yaw: float):
    """(q0 (n,), "") from :func:`~.teacher.start_posture` for the tool point ``x (3,)`` and ``yaw``;
    if that pose has no IK solution: (the closest posture the IK finds, within the joint limits;
    a message with its position / orientation residuals)."""
    try:
        return start_posture(scene, x, yaw), ""
    except ValueError as e:
        p, R = scene.flange_target(np.asarray(x, dtype=np.float64), yaw)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        res = scene.sim.robot.inverse_kinematics(torch.as_tensor(T), q0=torch.tensor([0.0, 0.9, 0.0, 1.6, 0.0, 0.6, 0.0],
                                                 dtype=torch.float64), on_failure="return")
        return res.q.numpy(), (f"start pose unreachable ({e}); started from the closest IK posture "
                               f"({float(res.position_error.max()):.3g} m, {float(res.orientation_error.max()):.3g} rad off)")


def _start_pose_or_closest(scene: Scene, flange, R):
    """(q0 (n,), "") by IK of the tool-link pose ``flange (3,)``, ``R (3, 3)`` (a full-orientation
    start, the start guess of :func:`~.teacher.start_posture`); if it has no solution: (the closest
    posture the IK finds, a message with its residuals)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, flange
    q_guess = torch.tensor([0.0, 0.9, 0.0, 1.6, 0.0, 0.6, 0.0], dtype=torch.float64)
    robot = scene.sim.robot
    try:
        return robot.inverse_kinematics(torch.as_tensor(T), q0=q_guess).q.numpy(), ""
    except ValueError as e:
        res = robot.inverse_kinematics(torch.as_tensor(T), q0=q_guess, on_failure="return")
        return res.q.numpy(), (f"start pose unreachable ({e}); started from the closest IK posture "
                               f"({float(res.position_error.max()):.3g} m, {float(res.orientation_error.max()):.3g} rad off)")


def _limit_contact(Q, lower, upper, dt: float) -> str:
    """Which joints of the executed postures ``Q (T, n)`` sat at a limit (within ``LIMIT_TOL`` rad)
    and from when: "" if none."""
    lo, hi = Q <= lower + LIMIT_TOL, Q >= upper - LIMIT_TOL
    out = []
    for j in np.flatnonzero((lo | hi).any(0)):
        k = int(np.argmax(lo[:, j] | hi[:, j]))
        side = "lower" if lo[k, j] else "upper"
        out.append(f"joint {j + 1} at its {side} limit {(lower if lo[k, j] else upper)[j]:.3g} rad from t = {k * dt:.3f} s")
    return ", ".join(out)
