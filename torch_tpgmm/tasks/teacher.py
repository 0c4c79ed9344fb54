"""The scripted kinesthetic teacher (3.2, 4.2): minimum-jerk hand paths guiding the WAM.

A demonstration is a list of task waypoints ``(M, 4)`` = ``[x1, x2, x3, yaw]`` of the tool
point (:mod:`.scene` conventions) and segment durations ``(M - 1,)`` s. The teacher varies the
timing per demonstration (:func:`vary_timing`), moves its hand along minimum-jerk segments
(:func:`minimum_jerk`) with a small smooth tremor, and guides the robot as
:meth:`RobotSim.record_demonstration` does: the robot is gravity compensated with light joint
damping, the hand pulls the tool link with a spring-damper force and turns it with a torsional
spring, a weak posture spring keeps the elbow. The recording (100 Hz) is taken **from the joint
states through FK** (:meth:`Robot.forward_kinematics`): the data are what the robot did.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..core.validation import numpy_rng
from .scene import Scene

__all__ = ["minimum_jerk", "vary_timing", "smooth_noise", "Recording", "record_kinesthetic", "start_posture"]


def minimum_jerk(waypoints, durations, dt: float) -> np.ndarray:
    """Rest-to-rest minimum-jerk segments through waypoints, sampled on a fixed time grid.

    Each segment: ``x = x_a + (x_b - x_a) (10 s^3 - 15 s^4 + 6 s^5)``, ``s = elapsed / duration``
    (Flash & Hogan).

    Parameters
    ----------
    waypoints : array_like (M, d)
        The ``M >= 2`` waypoints, finite.
    durations : array_like (M-1,)
        Duration of each segment (s), positive.
    dt : float
        Sampling step (s).

    Returns
    -------
    numpy.ndarray (T, d)
        The path at ``t_k = k dt``, float64, ``T = round(sum(durations) / dt) + 1``.

    Raises
    ------
    ValueError
        If ``waypoints`` is not 2-D with at least two rows, ``durations`` does not have ``M - 1``
        entries (both named ``durations``), a waypoint is not finite or a duration not positive.
    """
    W = np.asarray(waypoints, dtype=np.float64)
    d = np.asarray(durations, dtype=np.float64)
    if W.ndim != 2 or len(W) < 2:
        raise ValueError(f"waypoints: expected (n, d) with n >= 2 waypoints, got shape {W.shape}")
    if d.shape != (len(W) - 1,):
        raise ValueError(f"durations: expected {len(W) - 1} segment durations for {len(W)} waypoints, got shape {d.shape}")
    if not (np.all(np.isfinite(W)) and np.all(d > 0)):
        raise ValueError("waypoints/durations: need finite waypoints and positive durations")
    edges = np.concatenate([[0.0], np.cumsum(d)])
    t = np.arange(int(round(edges[-1] / dt)) + 1) * dt
    seg = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(d) - 1)
    s = np.clip((t - edges[seg]) / d[seg], 0.0, 1.0)[:, None]
    return W[seg] + (W[seg + 1] - W[seg]) * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)


def vary_timing(durations, random_state, spread: float = 0.1, keep_total: bool = True) -> np.ndarray:
    """Per-demonstration timing: each segment scaled by ``1 + spread N(0, 1)`` (clipped to
    [0.6, 1.4]); with ``keep_total`` renormalised to the same total duration.

    Parameters
    ----------
    durations : array_like (M-1,)
        Segment durations (s).
    random_state : None, int, torch.Generator or numpy.random.Generator
        Source of the normal draws (one per segment; :func:`~torch_tpgmm.core.validation.numpy_rng`:
        an int draws the same numbers at every call, a NumPy generator is used as it is and advances).
    spread : float, default 0.1
        Standard deviation of the relative scaling.
    keep_total : bool, default True
        Rescale the varied durations to the sum of ``durations``.

    Returns
    -------
    numpy.ndarray (M-1,)
        The varied durations (s), float64.

    Raises
    ------
    ValueError
        Naming ``random_state`` when it is not one of the above.
    """
    rng = numpy_rng(random_state)
    d = np.asarray(durations, dtype=np.float64)
    v = d * np.clip(1.0 + spread * rng.standard_normal(d.shape), 0.6, 1.4)
    return v * d.sum() / v.sum() if keep_total else v


def smooth_noise(n: int, dim: int, random_state, std: float, dt: float, cutoff_hz: float = 2.0) -> np.ndarray:
    """Smooth tremor: white noise through a 2nd-order low-pass (zero-phase, FFT), scaled to
    standard deviation ``std`` per dimension.

    The filter's gain is ``1 / (1 + (f / cutoff_hz)^4)`` at frequency ``f`` (Hz).

    Parameters
    ----------
    n : int
        Number of samples.
    dim : int
        Number of dimensions.
    random_state : None, int, torch.Generator or numpy.random.Generator
        Source of the white noise (:func:`~torch_tpgmm.core.validation.numpy_rng`: an int draws the
        same noise at every call, a NumPy generator is used as it is and advances; nothing is drawn
        when ``std == 0`` or ``n < 2``).
    std : float
        Standard deviation of the result per dimension (its units).
    dt : float
        Sampling step (s).
    cutoff_hz : float, default 2.0
        Cut-off frequency of the low-pass (Hz).

    Returns
    -------
    numpy.ndarray (n, dim)
        The tremor, float64; zeros if ``std == 0`` or ``n < 2``.

    Raises
    ------
    ValueError
        Naming ``random_state`` when it is not one of the above.
    """
    rng = numpy_rng(random_state)
    if std == 0 or n < 2:
        return np.zeros((n, dim))
    w = rng.standard_normal((n, dim))
    f = np.fft.rfftfreq(n, dt)
    H = 1.0 / (1.0 + (f / cutoff_hz) ** 4)
    y = np.fft.irfft(np.fft.rfft(w, axis=0) * H[:, None], n, axis=0)
    return y * (std / np.maximum(y.std(0), 1e-12))


@dataclass
class Recording:
    """A recorded demonstration (:func:`record_kinesthetic`).

    Attributes
    ----------
    t : numpy.ndarray (T,)
        Sample times (s).
    q : numpy.ndarray (T, n)
        Joint angles (rad).
    pose : numpy.ndarray (T, 4, 4)
        Tool-link poses, FK of ``q`` (m).
    x : numpy.ndarray (T, 4)
        Tool point ``[x1, x2, x3, yaw]`` (m, rad; yaw unwrapped along time), from ``pose``.
    target : numpy.ndarray (T, 4)
        The teacher's hand path ``[x1, x2, x3, yaw]`` at the same instants.
    """
    t: np.ndarray
    q: np.ndarray
    pose: np.ndarray
    x: np.ndarray
    target: np.ndarray


def start_posture(scene: Scene, x, yaw: float, q_guess=None) -> np.ndarray:
    """Joint angles putting the tool point at ``x`` with yaw ``yaw``, the tool perpendicular to
    the worktop (IK of the tool-link pose, :meth:`Scene.flange_target`).

    Parameters
    ----------
    scene : Scene
        The scene whose robot and tool are used.
    x : array_like (3,)
        Tool-point position (m, world frame).
    yaw : float
        Tool yaw about world z (rad).
    q_guess : array_like (n,), optional
        IK start; ``[0, 0.9, 0, 1.6, 0, 0.6, 0]`` (rad, the WAM's 7 joints) if None.

    Returns
    -------
    numpy.ndarray (n,)
        Joint angles (rad), float64.

    Raises
    ------
    ValueError
        If IK finds no solution (named ``x``: the pose is outside the reachable workspace).
    """
    robot = scene.sim.robot
    p, R = scene.flange_target(np.asarray(x, dtype=np.float64), yaw)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    q0 = torch.tensor([0.0, 0.9, 0.0, 1.6, 0.0, 0.6, 0.0] if q_guess is None else q_guess, dtype=torch.float64)
    try:
        return robot.inverse_kinematics(torch.as_tensor(T), q0=q0).q.numpy()
    except ValueError as e:
        raise ValueError(f"x: tool pose {np.round(x, 3).tolist()}, yaw {yaw:.3f} is outside the reachable workspace ({e})")


def record_kinesthetic(scene: Scene, path, q0, sample_dt: float = 0.01, hand_stiffness: float = 3000.0,
                       wrist_stiffness: float = 40.0, wrist_inertia: float = 0.003, posture_stiffness: float = 2.0,
                       joint_damping: float = 0.5, manage_loose: bool = False) -> Recording:
    """Kinesthetic demonstration of a tool-point path, starting at rest at ``q0``.

    Per physics step: ``tau = g(q) - d qd + k_q (q0 - q)`` (gravity compensation, joint damping
    ``joint_damping`` N m s/rad, posture ``posture_stiffness`` N m/rad); the hand applies
    ``f = k_h (p* - p) - 2 sqrt(k_h) v`` (N) at the tool link and the torque
    ``k_w 0.5 sum_i r_i x r*_i - 2 sqrt(k_w I_w) omega`` (N m, critically damped for the wrist
    inertia ``wrist_inertia`` kg m^2) towards the tool orientation
    ``R* = tool_rotation(yaw*)``; the wrench enters the joints as ``J^T [f; m]``. Every
    ``sample_dt`` s the joint angles are recorded; poses and tool points are FK of those joint
    angles.

    Parameters
    ----------
    scene : Scene
        The scene (its ``sim`` is reset to ``q0`` and stepped).
    path : array_like (T, 4) or (T, 3)
        The teacher's hand path ``[x1, x2, x3(, yaw)]`` (m, rad), one row per physics step
        (``scene.sim.dt`` s apart); with 3 columns the yaw is held at the tool's yaw at ``q0``.
    q0 : array_like (n,)
        Start posture (rad), within the joint limits.
    sample_dt : float, default 0.01
        Recording step (s), rounded to a whole number of physics steps (at least one).
    hand_stiffness : float, default 3000.0
        ``k_h``, the hand's translational spring (N/m).
    wrist_stiffness : float, default 40.0
        ``k_w``, the hand's torsional spring (N m/rad).
    wrist_inertia : float, default 0.003
        ``I_w``, the inertia the torsional damping is critical for (kg m^2).
    posture_stiffness : float, default 2.0
        ``k_q``, the joint spring towards ``q0`` (N m/rad).
    joint_damping : float, default 0.5
        ``d``, the joint damping (N m s/rad).
    manage_loose : bool, default False
        Manage the scene's sleeping loose bodies every 10 physics steps
        (:meth:`Scene.update_loose`), as in a reproduction.

    Returns
    -------
    Recording
        ``T'`` samples, ``T' = ceil(T / every)``, ``every = max(1, round(sample_dt / scene.sim.dt))``.

    Raises
    ------
    ValueError
        If ``path`` is not (T, 3) or (T, 4) with ``T >= 2``, or not finite; if ``q0`` does not
        have shape (n,), is not finite or lies outside the joint limits.
    """
    sim = scene.sim
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] not in (3, 4) or len(path) < 2:
        raise ValueError(f"path: expected (T, 3) or (T, 4), got {path.shape}")
    if not np.all(np.isfinite(path)):
        raise ValueError("path: contains NaN or Inf")
    q0 = sim._check_q(q0, "q0")
    scene.reset(q0)
    if path.shape[1] == 3:
        yaw0 = float(scene.tool_point(sim.robot.forward_kinematics(torch.as_tensor(q0)).numpy())[1])
        path = np.c_[path, np.full(len(path), yaw0)]
    flange, Rs = scene.flange_target(path[:, :3], path[:, 3])
    every = max(1, int(round(sample_dt / sim.dt)))
    hd = 2.0 * np.sqrt(hand_stiffness)
    wd = 2.0 * np.sqrt(wrist_stiffness * wrist_inertia)
    qs, ks = [], []
    manage = manage_loose and bool(scene._asleep)
    for k in range(len(path)):
        if manage and k % 10 == 0:
            scene.update_loose()
        q, qd = sim.state()
        if k % every == 0:
            qs.append(q)
            ks.append(k)
        x, R, J, tw = sim.end_effector(q, qd)
        f = hand_stiffness * (flange[k] - x[0]) - hd * tw[0, :3]
        eo = 0.5 * (np.cross(R[0][:, 0], Rs[k][:, 0]) + np.cross(R[0][:, 1], Rs[k][:, 1]) + np.cross(R[0][:, 2], Rs[k][:, 2]))
        m = wrist_stiffness * eo - wd * tw[0, 3:]
        # the hand's wrench [f; m] on the tool link enters the joints as J^T [f; m] (the same
        # generalized force as p.applyExternalForce/Torque; PyBullet 3.2.7 ignored the torque here)
        tau_hand = J[0].T @ np.concatenate([f, m])
        scene.step(sim.gravity_compensation(q, qd, joint_damping) + posture_stiffness * (q0 - q) + tau_hand)
    Q = np.array(qs)
    pose = sim.robot.forward_kinematics(torch.as_tensor(Q), limits="clamp").numpy().reshape(len(Q), 4, 4)
    xt, yaw = scene.tool_point(pose)
    return Recording(np.array(ks) * sim.dt, Q, pose, np.c_[xt, np.unwrap(yaw)], path[ks])
