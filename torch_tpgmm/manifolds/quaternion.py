"""Unit quaternions: the Hamilton product, and the exponential and logarithm at the identity.

Convention: ``q = (w, x, y, z)``, scalar first, Hamilton's product (``i j = k``), the
rotation of a vector ``v`` is ``q (0, v) q*``. (PyBullet and SciPy write ``(x, y, z, w)``:
convert with :func:`from_xyzw` / :func:`to_xyzw`.)

The tangent space of ``S^3`` at the identity is identified with ``R^3`` (the vector part of
a pure quaternion). With Zeestraten et al. (RA-L 2017; riepybdlib's
``quat_exp_e`` / ``quat_log_e_star``):

    exp_e(u) = (cos |u|, sin |u| u / |u|),                              |u| = theta / 2,
    log_e(q) = arccos*(w) v / |v|,   arccos*(w) = arccos(w) - pi if w < 0 else arccos(w),

with ``theta`` the rotation angle. ``arccos*`` makes ``log_e(q) = log_e(-q)``: ``q`` and ``-q``
(the same orientation) have the same logarithm, the one of the representative with ``w >= 0``,
so ``|log_e(q)| <= pi / 2``. Here it is computed as ``atan2(|v|, w)`` on that representative
(accurate at both ends of the range, no clamping of ``w``), with the series of
``atan(s / w) / s`` and ``sin(m) / m`` near zero so that values and gradients stay finite
at the identity. The tangent norm is half the rotation angle (the geodesic distance on
``S^3``); ``2 log_e(q)`` is the rotation vector.

Shapes: ``(..., 4)`` quaternions, ``(..., 3)`` tangent vectors, broadcast as usual.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["multiply", "conjugate", "exp_identity", "log_identity", "canonical", "skew",
           "from_xyzw", "to_xyzw", "from_axis_angle", "to_rotation_matrix", "from_rotation_matrix"]

#: below this ratio |v| / w (resp. |u|) the logarithm (exponential) uses its series
_SERIES = 1e-3


def multiply(p: Tensor, q: Tensor) -> Tensor:
    """Hamilton product ``p q = (pw qw - pv.qv, pw qv + qw pv + pv x qv)`` (broadcast).

    Parameters
    ----------
    p : Tensor (..., 4)
    q : Tensor (..., 4)

    Returns
    -------
    Tensor (..., 4)
    """
    p, q = torch.broadcast_tensors(p, q)
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - (pv * qv).sum(-1, keepdim=True)
    v = pw * qv + qw * pv + torch.linalg.cross(pv, qv, dim=-1)
    return torch.cat([w, v], -1)


def conjugate(q: Tensor) -> Tensor:
    """``q* = (w, -v)``, the inverse of a unit quaternion.

    Parameters
    ----------
    q : Tensor (..., 4)

    Returns
    -------
    Tensor (..., 4)
    """
    return torch.cat([q[..., :1], -q[..., 1:]], -1)


def canonical(q: Tensor) -> Tensor:
    """The representative with ``w >= 0`` of ``{q, -q}``.

    Parameters
    ----------
    q : Tensor (..., 4)
        Quaternions ``(w, x, y, z)``.

    Returns
    -------
    Tensor (..., 4)
    """
    return torch.where(q[..., :1] < 0, -q, q)


def _sinc(m: Tensor) -> Tensor:
    """``sin(m) / m`` with its series near 0 (finite value and gradient at 0)."""
    small = m < _SERIES
    safe = torch.where(small, torch.ones_like(m), m)
    m2 = m * m
    return torch.where(small, 1 - m2 / 6 + m2 * m2 / 120, torch.sin(safe) / safe)


def exp_identity(u: Tensor) -> Tensor:
    """``exp_e(u) = (cos |u|, sin(|u|) / |u| u)``.

    Parameters
    ----------
    u : Tensor (..., 3)
        Tangent vectors at the identity.

    Returns
    -------
    Tensor (..., 4)
        Unit quaternions.
    """
    m = _norm(u)
    return torch.cat([torch.cos(m), _sinc(m) * u], -1)


def log_identity(q: Tensor) -> Tensor:
    """``log_e(q)`` of the representative with ``w >= 0`` (``log_e(q) = log_e(-q)``).

    ``atan2(|v|, w) v / |v|``; for ``|v| < 1e-3 w`` the series ``(1 - r^2/3 + r^4/5) / w`` of
    ``atan(r) / (r w)``, ``r = |v| / w``.

    Parameters
    ----------
    q : Tensor (..., 4)
        Unit quaternions.

    Returns
    -------
    Tensor (..., 3)
    """
    q = canonical(q)
    w, v = q[..., :1], q[..., 1:]
    s = _norm(v)
    small = s < _SERIES * w
    safe_s = torch.where(small, torch.ones_like(s), s)
    safe_w = torch.where(small, w, torch.ones_like(w))
    r2 = (s / safe_w) ** 2
    factor = torch.where(small, (1 - r2 / 3 + r2 * r2 / 5) / safe_w, torch.atan2(s, w) / safe_s)
    return factor * v


def _norm(u: Tensor) -> Tensor:
    """``|u|`` over the last dimension, keepdim, with a finite gradient at 0 (zero there)."""
    sq = (u * u).sum(-1, keepdim=True)
    zero = sq == 0
    return torch.where(zero, torch.zeros_like(sq), torch.where(zero, torch.ones_like(sq), sq).sqrt())


def skew(u: Tensor) -> Tensor:
    """The cross-product matrix ``[u]x`` (``[u]x v = u x v``).

    Parameters
    ----------
    u : Tensor (..., 3)

    Returns
    -------
    Tensor (..., 3, 3)
    """
    x, y, z = u.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2)


def from_xyzw(q: Tensor) -> Tensor:
    """``(x, y, z, w)`` (PyBullet, SciPy) to ``(w, x, y, z)``.

    Parameters
    ----------
    q : Tensor (..., 4)

    Returns
    -------
    Tensor (..., 4)
    """
    return torch.cat([q[..., 3:], q[..., :3]], -1)


def to_xyzw(q: Tensor) -> Tensor:
    """``(w, x, y, z)`` to ``(x, y, z, w)`` (PyBullet, SciPy).

    Parameters
    ----------
    q : Tensor (..., 4)

    Returns
    -------
    Tensor (..., 4)
    """
    return torch.cat([q[..., 1:], q[..., :1]], -1)


def from_axis_angle(axis: Tensor, angle: Tensor) -> Tensor:
    """The rotation by ``angle`` about the unit ``axis``: ``(cos(a/2), sin(a/2) axis)``.

    Parameters
    ----------
    axis : Tensor (..., 3)
        Unit axes.
    angle : Tensor (...) or float
        Angles (rad).

    Returns
    -------
    Tensor (..., 4)
    """
    half = 0.5 * torch.as_tensor(angle, dtype=axis.dtype, device=axis.device).unsqueeze(-1)
    return torch.cat([torch.cos(half).expand(*axis.shape[:-1], 1), torch.sin(half) * axis], -1)


def to_rotation_matrix(q: Tensor) -> Tensor:
    """Rotation matrix of a unit quaternion, ``R v = vec(q (0, v) q*)``.

    Parameters
    ----------
    q : Tensor (..., 4)

    Returns
    -------
    Tensor (..., 3, 3)
    """
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def from_rotation_matrix(R: Tensor) -> Tensor:
    """A unit quaternion (``w >= 0``) of a rotation matrix.

    The eigenvector of the largest eigenvalue of Bar-Itzhack's symmetric 4 x 4 matrix ``K(R)``
    (robust for every rotation, including half turns).

    Parameters
    ----------
    R : Tensor (..., 3, 3)
        Rotation matrices.

    Returns
    -------
    Tensor (..., 4)
    """
    m = R
    k = torch.stack([
        torch.stack([m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2], m[..., 2, 1] - m[..., 1, 2],
                     m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                     m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                     m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                     m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1]], -1),
    ], -2) / 3.0
    _, vecs = torch.linalg.eigh(k)
    return canonical(vecs[..., -1])
