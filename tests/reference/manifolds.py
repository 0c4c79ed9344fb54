"""Quaternions, parallel transport and linear quadratic tracking in NumPy: the references of
the manifold and LQT tests (not the library's code).

- quaternion algebra written from the component formulas (``(w, x, y, z)``, Hamilton);
- parallel transport on S^3 embedded in R^4 (Absil et al. 2008): ``v + (ub.v)((cos m - 1) ub - sin m g)``,
  converted to body coordinates ``vec(h* v)``;
- linear quadratic tracking as one dense KKT system over states and controls.
"""
from __future__ import annotations

import numpy as np


def qmul(p, q):
    """Hamilton product from the component formulas: (..., 4) x (..., 4)."""
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], -1)


def qconj(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def body_log(x, g):
    """Zeestraten's Log_g(x) = arccos*(w) v/|v| of g* x (riepybdlib's quat_log_star)."""
    q = qmul(qconj(g), x)
    w, v = q[0], q[1:]
    s = np.linalg.norm(v)
    if s < 1e-15:
        return np.zeros(3)
    a = np.arccos(np.clip(w, -1, 1))
    if w < 0:
        a = a - np.pi
    return a * v / s


def transport_r4(u, g, h):
    """Parallel transport of body coordinates ``u`` at ``g`` to body coordinates at ``h``,
    computed in R^4 along the great circle from g to the representative of h nearest g."""
    if np.dot(g, h) < 0:
        h = -h
    v = qmul(g, np.concatenate([[0.0], u]))  # the tangent vector in R^4
    xi = h - np.dot(g, h) * g  # direction of the geodesic
    m = np.arccos(np.clip(np.dot(g, h), -1, 1))
    if np.linalg.norm(xi) < 1e-15:
        w4 = v
    else:
        ub = xi / np.linalg.norm(xi)
        w4 = v + np.dot(ub, v) * ((np.cos(m) - 1) * ub - np.sin(m) * g)
    return qmul(qconj(h), w4)[1:]


def double_integrator(d, dt):
    I, Z = np.eye(d), np.zeros((d, d))
    A = np.block([[I, dt * I], [Z, I]])
    B = np.vstack([0.5 * dt * dt * I, dt * I])
    return A, B


def lqt_kkt(mu, Q, x0, dt, r):
    """LQT as an equality-constrained QP over z = [x_1..x_T, u_0..u_{T-1}], solved by one dense
    KKT system: min z^T H z / 2 + f^T z s.t. x_{t+1} - A x_t - B u_t = 0 (x_0 given).
    mu (T, 2d), Q (T, 2d, 2d), x0 (2d,) -> x (T+1, 2d), u (T, d)."""
    T, n = mu.shape
    d = n // 2
    A, B = double_integrator(d, dt)
    nx, nu = T * n, T * d
    H = np.zeros((nx + nu, nx + nu))
    f = np.zeros(nx + nu)
    for t in range(T):
        H[t * n:(t + 1) * n, t * n:(t + 1) * n] = 2 * Q[t]
        f[t * n:(t + 1) * n] = -2 * Q[t] @ mu[t]
    H[nx:, nx:] = 2 * r * np.eye(nu)
    C = np.zeros((nx, nx + nu))
    c = np.zeros(nx)
    for t in range(T):  # x_{t+1} - A x_t - B u_t = 0, rows of step t+1
        C[t * n:(t + 1) * n, t * n:(t + 1) * n] = np.eye(n)
        if t > 0:
            C[t * n:(t + 1) * n, (t - 1) * n:t * n] = -A
        else:
            c[:n] = A @ x0
        C[t * n:(t + 1) * n, nx + t * d:nx + (t + 1) * d] = -B
    K = np.block([[H, C.T], [C, np.zeros((nx, nx))]])
    sol = np.linalg.solve(K, np.concatenate([-f, c]))
    z = sol[:nx + nu]
    x = np.vstack([x0[None], z[:nx].reshape(T, n)])
    return x, z[nx:].reshape(T, d)


def lqt_cost(x, u, mu, Q, r):
    e = x[1:] - mu
    return float(np.einsum("ti,tij,tj->", e, Q, e) + r * (u ** 2).sum())
