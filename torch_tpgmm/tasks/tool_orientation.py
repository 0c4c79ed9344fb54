"""The tool's full orientation as a unit quaternion (issue 25, item 3: sweeping on ``S^3``).

The task layer holds the tool "perpendicular to the worktop at a yaw" (:func:`~.scene.tool_rotation`:
``R_tool(psi) = Rz(psi - pi/2) diag(-1, 1, -1)``). Its full orientation is written relative to the
upright tool at yaw 0, ``R_ref = R_tool(0)``, as the world rotation

    R_head = R_tool R_ref^T,         q_head = quat(R_head)   (w, x, y, z),

so that an upright tool at yaw ``psi`` has ``R_head = Rz(psi)``, ``q_head = (cos psi/2, 0, 0, sin psi/2)``
(up to sign), and any tilt of the handle shows in the quaternion's x, y parts. A frame with rotation
``R_j = Rz(alpha_j)`` sees ``q_j* q_head``, i.e. ``R_j^T R_head``: the relative head orientation, the
yaw variant's ``psi - alpha_j`` when upright (:class:`~torch_tpgmm.manifolds.ManifoldFrames`, left
quaternion product). The sign of a quaternion is not chosen here beyond
:func:`~torch_tpgmm.manifolds.quaternion.from_rotation_matrix`'s ``w >= 0``: the manifold's maps treat
``q`` and ``-q`` alike.

The orientation error the reproduction's impedance uses with a quaternion target
(:func:`rotation_log_error`) is the rotation vector of ``R_des R^T`` in world coordinates,
``2 Log_e(q_des q*)`` (the quaternion log map, Zeestraten et al., RA-L 2017; :mod:`torch_tpgmm.manifolds`);
for small errors it equals the matrix form ``0.5 vee(R_des R^T - R R_des^T)`` the yaw path uses.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..manifolds import quaternion as Q
from .scene import Scene, tool_rotation, tool_yaw

__all__ = ["R_REF", "yaw_quaternion", "head_quaternion", "quaternion_yaw", "flange_target_quaternion",
           "orientation_error_angle", "rotation_log_error"]

R_REF = tool_rotation(0.0)       # (3, 3): the upright tool at yaw 0, the reference of the head's orientation


def yaw_quaternion(yaw) -> np.ndarray:
    """Quaternion of a rotation about world z: yaw (...,) rad -> (..., 4) ``(cos y/2, 0, 0, sin y/2)``."""
    yaw = np.asarray(yaw, dtype=np.float64)
    q = np.zeros(yaw.shape + (4,))
    q[..., 0], q[..., 3] = np.cos(yaw / 2), np.sin(yaw / 2)
    return q


def head_quaternion(scene: Scene, pose) -> np.ndarray:
    """Full head orientation of tool-link poses (..., 4, 4) (FK): ``quat(R_link mount R_ref^T)`` (..., 4),
    ``(w, x, y, z)`` with ``w >= 0`` (module docstring)."""
    pose = np.asarray(pose, dtype=np.float64)
    mount = np.eye(3) if scene.tool is None else scene.tool.mount
    R = pose[..., :3, :3] @ mount @ R_REF.T
    return Q.from_rotation_matrix(torch.as_tensor(R)).numpy()


def quaternion_yaw(q) -> np.ndarray:
    """Yaw (...,) of head orientations q (..., 4): the world angle of the tool's y axis of
    ``R(q) R_ref`` (:func:`~.scene.tool_yaw`); for ``q = yaw_quaternion(psi)`` it is ``psi``."""
    R = Q.to_rotation_matrix(torch.as_tensor(np.asarray(q, dtype=np.float64))).numpy()
    return tool_yaw(R @ R_REF)


def flange_target_quaternion(scene: Scene, x, q):
    """Tool-point targets x (..., 3) with full head orientations q (..., 4) -> tool-link positions
    (..., 3) and rotations (..., 3, 3): ``R_tool = R(q) R_ref``, flange ``x - R_tool offset``, rotation
    ``R_tool mount^T``. With ``q = yaw_quaternion(psi)`` the same as :meth:`Scene.flange_target`."""
    R = Q.to_rotation_matrix(torch.as_tensor(np.asarray(q, dtype=np.float64))).numpy() @ R_REF
    off, mount = (np.zeros(3), np.eye(3)) if scene.tool is None else (scene.tool.offset, scene.tool.mount)
    return np.asarray(x, dtype=np.float64) - R @ off, R @ mount.T


def orientation_error_angle(q_target, q) -> np.ndarray:
    """Rotation angle (rad, in [0, pi]) between orientations (..., 4) and (..., 4): ``2 |Log_e(q_t* q)|``
    (Zeestraten's ``arccos*`` log, sign-invariant)."""
    qt = torch.as_tensor(np.asarray(q_target, dtype=np.float64))
    qq = torch.as_tensor(np.asarray(q, dtype=np.float64))
    return (2.0 * torch.linalg.vector_norm(Q.log_identity(Q.multiply(Q.conjugate(qt), qq)), dim=-1)).numpy()


def rotation_log_error(qd, qc) -> tuple:
    """Orientation error for the impedance: the rotation vector (world coordinates) taking the
    current orientation to the desired one, ``2 Log_e(q_d q_c*)`` (module docstring), in floats for the
    1 kHz loop.

    Parameters
    ----------
    qd : sequence of 4 floats
        Desired orientation ``(w, x, y, z)``.
    qc : sequence of 4 floats
        Current orientation in PyBullet's order ``(x, y, z, w)`` (``getLinkState``'s).

    Returns
    -------
    tuple of 3 floats
        ``theta n`` with ``theta`` in [0, pi] and ``n`` the unit axis of ``R_d R_c^T``.
    """
    dw, dx, dy, dz = qd
    cx, cy, cz, cw = qc
    # q_d q_c* (Hamilton product with the conjugate (cw, -cx, -cy, -cz))
    w = dw * cw + dx * cx + dy * cy + dz * cz
    x = -dw * cx + dx * cw - dy * cz + dz * cy
    y = -dw * cy + dx * cz + dy * cw - dz * cx
    z = -dw * cz - dx * cy + dy * cx + dz * cw
    if w < 0.0:                                  # the representative with w >= 0 (q and -q the same rotation)
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    f = 2.0 * math.atan2(s, w) / s if s > 1e-12 else 2.0 / w     # 2 atan(s/w)/s -> 2/w at s -> 0
    return f * x, f * y, f * z
