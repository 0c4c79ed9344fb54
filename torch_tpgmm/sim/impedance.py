"""Task-space impedance control on a robot (3.2.1, (3.15)): gains and the control law, as plain functions.

The end effector follows the virtual spring-damper ``xdd = K (mu - x) + D (mud - xd) + mudd``
with attractor ``mu`` = GMR mean, stiffness ``K`` from the GMR precision
(:func:`~torch_tpgmm.dynamics.stiffness.stiffness_from_covariance`, gains in 1/s^2) and damping
``D = 2 zeta sqrtm(K)``; it is realised by operational-space inertia shaping
``tau = J^T Lambda xdd + g + c + N^T M (Kn (q_rest - q) - Dn qd)``, ``Lambda = (J M^-1 J^T)^-1``,
``N^T = I - J^T Lambda J M^-1``. ``feedforward=False`` gives the thesis's form
``xdd = K (mu - x) - D xd`` exactly; a rotational spring holds the tool orientation.

Everything here works on the arrays it is given (task vectors, gains, Jacobian, inertia, bias);
:class:`~torch_tpgmm.sim.harness.RobotSim` reads them from PyBullet (``RobotSim.impedance``).
Per end link the task vector is ``[v_e; omega_e]`` (6) with orientation, ``v_e`` (3) without;
``m = 6 E`` or ``3 E`` in all.
"""
from __future__ import annotations

import numpy as np

from ..dynamics.stiffness import damping_from_stiffness
from ..robot.ik import orientation_error

__all__ = ["impedance_gains", "task_vector", "task_error", "impedance_torque"]

try:
    from scipy.linalg import lapack as _LAPACK
except ImportError:  # pragma: no cover
    _LAPACK = None


def _spd_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve A X = B for symmetric positive definite A (LAPACK dposv: Cholesky; ~4x less
    call overhead than numpy.linalg.solve on 7x7 systems); falls back to a general solve."""
    if _LAPACK is None:
        return np.linalg.solve(A, B)
    _, x, info = _LAPACK.dposv(A, B)
    return x if info == 0 else np.linalg.solve(A, B)


def task_vector(v: np.ndarray, orientation: bool) -> np.ndarray:
    """(..., E, 3) translational part -> task vector (..., 6E) [v_e; 0] per end link, or (..., 3E)."""
    if orientation:
        v = np.concatenate([v, np.zeros_like(v)], -1)
    return v.reshape(v.shape[:-2] + (-1,))


def impedance_gains(n_end_links: int, K=None, D=None, k_rot: float = 400.0, zeta: float = 1.0,
                    orientation: bool = True):
    """Block task-space gains (m, m), m = 6E (per end link [position; orientation]) or 3E.

    Args:
        n_end_links: E.
        K: stiffness, scalar | (3, 3) | (E, 3, 3) | (..., E, 3, 3) for whole trajectories (1/s^2,
            default 900).
        D: damping of the same shape, default ``2 zeta sqrtm(K)``.
        k_rot: the rotational block ``k_rot I`` and its damping ``2 zeta sqrt(k_rot) I``.

    Returns:
        (K6, D6), each (..., m, m).
    """
    E = n_end_links
    K = 900.0 if K is None else K
    K = np.asarray(np.eye(3) * float(K) if np.ndim(K) == 0 else K, dtype=np.float64)
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K: expected a scalar, (3, 3), (E, 3, 3) or (..., E, 3, 3), got {K.shape}")
    if K.ndim == 2:
        K = np.broadcast_to(K, (E, 3, 3))
    elif K.shape[-3] != E:
        if K.shape[-3] != 1:
            raise ValueError(f"K: expected {E} end-link blocks, got shape {K.shape}")
        K = np.broadcast_to(K, K.shape[:-3] + (E, 3, 3))
    D = damping_from_stiffness(K, zeta) if D is None else np.broadcast_to(np.asarray(D, dtype=np.float64), K.shape)
    b = 6 if orientation else 3
    lead = K.shape[:-3]
    K6 = np.zeros(lead + (b * E, b * E))
    D6 = np.zeros(lead + (b * E, b * E))
    for e in range(E):
        i = b * e
        K6[..., i:i + 3, i:i + 3] = K[..., e, :, :]
        D6[..., i:i + 3, i:i + 3] = D[..., e, :, :]
        if orientation:
            K6[..., i + 3:i + 6, i + 3:i + 6] = k_rot * np.eye(3)
            D6[..., i + 3:i + 6, i + 3:i + 6] = 2.0 * zeta * np.sqrt(k_rot) * np.eye(3)
    return K6, D6


def task_error(x_des, positions, rotations=None, R_des=None) -> list:
    """The task error ``[x* - x; 0.5 vee(R* R^T - R R*^T)]`` per end link (without orientation
    ``x* - x``), stacked as a list of m floats.

    x_des (E, 3) targets, positions: E points (3,) (sequences of floats), rotations: E (3, 3)
    arrays and R_des (E, 3, 3) targets, or both None (position only).
    """
    errs = []
    for e, x in enumerate(positions):
        xe = x_des[e]
        errs += [xe[0] - x[0], xe[1] - x[1], xe[2] - x[2]]
        if R_des is not None:
            errs += orientation_error(rotations[e], R_des[e]).tolist()
    return errs


def impedance_torque(J: np.ndarray, err, q, qd, M: np.ndarray, bias: np.ndarray, K6: np.ndarray, D6: np.ndarray,
                     v6: np.ndarray | None, a6: np.ndarray | None, q_rest, k_null: float,
                     eps: np.ndarray) -> np.ndarray:
    """One step of the operational-space impedance law (module docstring).

    Args:
        J: (m, n) task Jacobian (rows as the task vector); err: (m,) :func:`task_error`.
        q, qd: (n,) joint state; M: (n, n) inertia; bias: (n,) ``g + c = ID(q, qd, 0)``.
        K6, D6: (m, m) gains (:func:`impedance_gains`); v6, a6: (m,) the attractor's velocity and
            acceleration (:func:`task_vector`) or None (no feed-forward).
        q_rest: (n,) null-space posture, gain ``k_null`` (1/s^2, critically damped).
        eps: (m, m) regularisation of ``J M^-1 J^T`` (``1e-8 I``).

    Returns:
        tau (n,) = ``J^T Lambda (a - J M^-1 tau0) + tau0 + bias``, ``tau0 = M (k_null (q_rest - q) - d qd)``.
    """
    a = K6 @ np.array(err) - D6 @ (J @ qd if v6 is None else J @ qd - v6)
    if a6 is not None:
        a = a + a6
    MinvJT = _spd_solve(M, J.T)                                        # (n, m)
    tau0 = M @ (k_null * (q_rest - q) - 2.0 * np.sqrt(k_null) * qd)
    # J^T Lam (a - J M^-1 tau0) + tau0 = J^T Lam a + N^T tau0, N^T = I - J^T Lam J M^-1
    F = _spd_solve(J @ MinvJT + eps, a - MinvJT.T @ tau0)
    return J.T @ F + tau0 + bias
