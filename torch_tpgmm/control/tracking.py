"""Linear quadratic tracking (LQT) of a time-varying reference by a double integrator.

System (``d`` spatial dimensions, state ``x = [p, v]``, control ``u`` an acceleration):

    x_{t+1} = A x_t + B u_t,   A = [[I, dt I], [0, I]],   B = [[dt^2/2 I], [dt I]],

cost (the reference ``mu_t`` and the weights ``Q_t``, e.g. a TP-GMR's means and precisions:
the "minimal intervention" controller of Calinon's PbDlib and the robotics-codes-from-scratch
LQT examples):

    J(u) = sum_{t=1..T} (x_t - mu_t)^T Q_t (x_t - mu_t) + r sum_{t=0..T-1} |u_t|^2.

Two exact solutions, equal to rounding:

- **batch** (least squares over the whole control sequence): with ``x = S_x x_0 + S_u u``
  stacked over ``t = 1..T`` (``S_x`` rows ``A^t``, ``S_u`` blocks ``A^{t-1-s} B`` for
  ``s < t``; for this system ``A^k = [[I, k dt I], [0, I]]`` and
  ``A^k B = [[(k + 1/2) dt^2 I], [dt I]]``), the minimiser solves the normal equations
  ``(S_u^T Q S_u + r I) u = S_u^T Q (mu - S_x x_0)`` by a Cholesky solve
  (``Q = blockdiag(Q_1..Q_T)``; ``r > 0`` makes the matrix positive definite).
  ``O((T d)^3)``: for short horizons.
- **Riccati** (dynamic programming; the cost-to-go ``V_t(x) = x^T P_t x - 2 p_t^T x + c_t``):
  ``P_T = Q_T``, ``p_T = Q_T mu_T``, and for ``t = T-1, ..., 0``

      M_t = r I + B^T P_{t+1} B,
      K_t = M_t^{-1} B^T P_{t+1} A,     k_t = M_t^{-1} B^T p_{t+1},
      P_t = Q_t + A^T P_{t+1} (A - B K_t),   p_t = Q_t mu_t + (A - B K_t)^T p_{t+1}   (t >= 1),

  (minimise ``r |u|^2 + V_{t+1}(A x + B u)`` over ``u``: ``M_t u = B^T p_{t+1} - B^T P_{t+1} A x``),
  the optimal control is the time-varying affine feedback

      u_t = k_t - K_t x_t,

  equivalently ``u_t = u*_t + K_t (x*_t - x_t)`` around the optimal trajectory ``(x*, u*)`` from
  ``x_0`` (``k_t = u*_t + K_t x*_t``): the form for a feedback controller that tracks the plan
  and rejects perturbations with the gains ``K_t``. ``O(T d^3)``; the backward recursion and
  the rollout loop over time steps (sequential by nature), batched over leading dims.

The batch form adds one step of iterative refinement (Björck's corrected semi-normal
equations: the gradient of ``J`` at the first solution, computed from ``S_u`` and ``Q`` rather
than from the normal matrix, solved with the same Cholesky factor): the normal equations
square the condition number of the least-squares problem, and without the step the two
forms differed by 1.4e-9 (T = 800) and 2.5e-9 (precisions up to 6e4, r = 1e-5); with it by
2e-12 and 5e-14 (``bench/manifolds_checks.py``).

Shapes: ``mu (..., T, 2d)``, ``Q (..., T, 2d, 2d)``, ``x0 (..., 2d)`` (leading dims broadcast)
-> ``x (..., T+1, 2d)`` (with ``x0``), ``u (..., T, d)``. Differentiable w.r.t. ``mu``, ``Q``, ``x0``.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ..core import gaussian as G
from ..core.validation import check_positive_float, check_tensor

__all__ = ["double_integrator", "lqt", "lqt_gains", "lqt_cost", "rollout", "LQTGains", "METHODS"]

METHODS = ("riccati", "batch")


class LQTGains(NamedTuple):
    """The optimal feedback law ``u_t = k_t - K_t x_t`` (module docstring).

    Attributes
    ----------
    K : Tensor (..., T, d, 2d)
        Feedback gains.
    k : Tensor (..., T, d)
        Feed-forward terms.
    dt : float
        The time step (s).
    """

    K: Tensor
    k: Tensor
    dt: float

    def control(self, t: int, x: Tensor) -> Tensor:
        """The control ``u_t = k_t - K_t x`` at step ``t``.

        Parameters
        ----------
        t : int
            Step, ``0 <= t < T``.
        x : Tensor (..., 2d)
            State ``[p, v]`` at that step.

        Returns
        -------
        Tensor (..., d)
            The control (acceleration).
        """
        return self.k[..., t, :] - (self.K[..., t, :, :] @ x.unsqueeze(-1)).squeeze(-1)


def double_integrator(d: int, dt: float, dtype=None, device=None) -> tuple[Tensor, Tensor]:
    """The discrete double integrator of ``d`` dimensions.

    Parameters
    ----------
    d : int
        Number of position dimensions.
    dt : float
        Time step (s).
    dtype : torch.dtype or None, default None
    device : torch.device or None, default None

    Returns
    -------
    A : Tensor (2d, 2d)
        ``[[I, dt I], [0, I]]``.
    B : Tensor (2d, d)
        ``[[dt^2/2 I], [dt I]]``.
    """
    eye = torch.eye(d, dtype=dtype, device=device)
    zero = torch.zeros(d, d, dtype=dtype, device=device)
    A = torch.cat([torch.cat([eye, dt * eye], 1), torch.cat([zero, eye], 1)], 0)
    B = torch.cat([0.5 * dt * dt * eye, dt * eye], 0)
    return A, B


def _check(mu, Q, x0, dt, r):
    """Validated ``(mu, Q, x0, dt, r, d, batch)``; ``ValueError`` naming the argument."""
    mu = check_tensor(mu, "mu")
    Q = check_tensor(Q, "Q", dtype=mu.dtype, device=mu.device)
    dt = check_positive_float(dt, "dt")
    r = check_positive_float(r, "r")
    if mu.dim() < 2 or mu.shape[-1] % 2 or mu.shape[-2] < 1:
        raise ValueError(f"mu: expected (..., T, 2d) with T >= 1, got {tuple(mu.shape)}")
    T, n = mu.shape[-2:]
    if Q.dim() < 3 or Q.shape[-3:] != (T, n, n):
        raise ValueError(f"Q: expected (..., {T}, {n}, {n}) to match mu, got {tuple(Q.shape)}")
    scale = Q.detach().abs().amax((-1, -2), keepdim=True).clamp_min(torch.finfo(Q.dtype).tiny)
    if bool(((Q - Q.transpose(-1, -2)).detach().abs() > 1e3 * torch.finfo(Q.dtype).eps * scale).any()):
        raise ValueError("Q: every Q_t must be symmetric")
    lam_min = torch.linalg.eigvalsh(Q.detach())[..., 0]
    if bool((lam_min < -1e3 * torch.finfo(Q.dtype).eps * scale[..., 0, 0]).any()):
        raise ValueError(f"Q: every Q_t must be positive semi-definite (smallest eigenvalue {float(lam_min.min()):.3g})")
    if x0 is not None:
        x0 = check_tensor(x0, "x0", dtype=mu.dtype, device=mu.device)
        if x0.dim() < 1 or x0.shape[-1] != n:
            raise ValueError(f"x0: expected (..., {n}), got {tuple(x0.shape)}")
    try:
        batch = torch.broadcast_shapes(mu.shape[:-2], Q.shape[:-3], *(() if x0 is None else (x0.shape[:-1],)))
    except RuntimeError:
        raise ValueError(f"mu, Q, x0: leading shapes {tuple(mu.shape[:-2])}, {tuple(Q.shape[:-3])}, "
                         f"{None if x0 is None else tuple(x0.shape[:-1])} do not broadcast") from None
    return mu, Q, x0, dt, r, n // 2, batch


def lqt_gains(mu: Tensor, Q: Tensor, *, dt: float, r: float) -> LQTGains:
    """The Riccati recursion (module docstring): gains of ``u_t = k_t - K_t x_t``.

    Parameters
    ----------
    mu : Tensor (..., T, 2d)
        Reference states for ``t = 1..T``.
    Q : Tensor (..., T, 2d, 2d)
        Weights.
    dt : float
        Time step (s), > 0.
    r : float
        Control cost, > 0.

    Returns
    -------
    LQTGains
        ``K (..., T, d, 2d)`` and ``k (..., T, d)``: optimal from any state.

    Raises
    ------
    ValueError
        Naming the argument, on bad shapes or values.
    """
    mu, Q, _, dt, r, d, batch = _check(mu, Q, None, dt, r)
    return _gains(mu, Q, dt, r, d, batch)


def _gains(mu, Q, dt, r, d, batch) -> LQTGains:
    T = mu.shape[-2]
    A, B = double_integrator(d, dt, mu.dtype, mu.device)
    At, Bt = A.transpose(0, 1), B.transpose(0, 1)
    rI = r * torch.eye(d, dtype=mu.dtype, device=mu.device)
    mu = mu.expand(*batch, *mu.shape[-2:])
    Q = Q.expand(*batch, *Q.shape[-3:])
    Qmu = (Q @ mu.unsqueeze(-1))  # (..., T, 2d, 1): Q_t mu_t for every step at once
    P = Q[..., T - 1, :, :]
    p = Qmu[..., T - 1, :, :]  # (..., 2d, 1)
    Ks, ks, infos = [None] * T, [None] * T, []
    for t in range(T - 1, -1, -1):
        BtP = Bt @ P  # (..., d, 2d)
        # r I + B^T P B is positive definite by construction (r > 0, P >= 0): factored without
        # a per-step check (one check of every factorisation after the loop)
        L, info = torch.linalg.cholesky_ex(rI + BtP @ B)
        infos.append(info)
        K = torch.cholesky_solve(BtP @ A, L)  # (..., d, 2d)
        Ks[t] = K
        ks[t] = torch.cholesky_solve(Bt @ p, L).squeeze(-1)
        if t >= 1:
            Acl = A - B @ K  # (..., 2d, 2d)
            P = G.symmetrize(Q[..., t - 1, :, :] + At @ P @ Acl)
            p = Qmu[..., t - 1, :, :] + Acl.transpose(-1, -2) @ p
    K, k = torch.stack(Ks, -3), torch.stack(ks, -2)
    if bool(torch.stack(infos).any()) or not bool(torch.isfinite(K).all()):
        raise ValueError("Q: the Riccati recursion failed (r I + B^T P B not positive definite; non-finite weights?)")
    return LQTGains(K, k, dt)


def rollout(gains: LQTGains, x0: Tensor) -> tuple[Tensor, Tensor]:
    """The closed loop ``u_t = k_t - K_t x_t``, ``x_{t+1} = A x_t + B u_t``.

    Parameters
    ----------
    gains : LQTGains
        From :func:`lqt_gains`.
    x0 : Tensor (..., 2d)
        Initial state.

    Returns
    -------
    x : Tensor (..., T+1, 2d)
        States, ``x[..., 0, :] = x0``.
    u : Tensor (..., T, d)
        Controls.
    """
    K, k = gains.K, gains.k
    d, T = K.shape[-2], K.shape[-3]
    A, B = double_integrator(d, gains.dt, K.dtype, K.device)
    batch = torch.broadcast_shapes(K.shape[:-3], x0.shape[:-1])
    x = x0.expand(*batch, 2 * d)
    xs, us = [x], []
    for t in range(T):
        u = k[..., t, :] - (K[..., t, :, :] @ x.unsqueeze(-1)).squeeze(-1)
        x = x @ A.transpose(0, 1) + u @ B.transpose(0, 1)
        xs.append(x)
        us.append(u)
    return torch.stack(xs, -2), torch.stack(us, -2)


def _batch_matrices(T: int, d: int, dt: float, dtype, device) -> tuple[Tensor, Tensor]:
    """``S_x (2dT, 2d)`` and ``S_u (2dT, dT)`` of the stacked states ``x_1..x_T`` (module docstring),
    as Kronecker products of the one-dimensional matrices with ``I_d``."""
    t = torch.arange(1, T + 1, dtype=dtype, device=device)  # rows: t = 1..T
    s = torch.arange(T, dtype=dtype, device=device)  # columns: s = 0..T-1
    k = t[:, None] - 1 - s[None, :]  # power of A in A^{t-1-s} B
    causal = k >= 0
    pos = torch.where(causal, (k + 0.5) * dt * dt, torch.zeros_like(k))
    vel = torch.where(causal, torch.full_like(k, dt), torch.zeros_like(k))
    S1 = torch.stack([pos, vel], 1).reshape(2 * T, T)  # rows (t, [p, v])
    Sx1 = torch.stack([torch.stack([torch.ones_like(t), t * dt], -1),
                       torch.stack([torch.zeros_like(t), torch.ones_like(t)], -1)], 1).reshape(2 * T, 2)
    eye = torch.eye(d, dtype=dtype, device=device)
    return torch.kron(Sx1, eye), torch.kron(S1, eye)


def _lqt_batch(mu, Q, x0, dt, r, d, batch):
    T, n = mu.shape[-2:]
    Sx, Su = _batch_matrices(T, d, dt, mu.dtype, mu.device)
    Su3 = Su.reshape(T, n, T * d)
    QSu = Q @ Su3  # (..., T, 2d, T d)
    H = torch.einsum("tia,...tib->...ab", Su3, QSu)
    H = G.symmetrize(H) + r * torch.eye(T * d, dtype=mu.dtype, device=mu.device)
    free = (x0 @ Sx.transpose(0, 1)).unflatten(-1, (T, n))  # (..., T, 2d): S_x x0
    e = (Q @ (mu - free).unsqueeze(-1)).squeeze(-1)  # Q (mu - S_x x0)
    rhs = torch.einsum("tia,...ti->...a", Su3, e.expand(*batch, T, n))
    L = G.cholesky(H.expand(*batch, T * d, T * d), "S_u^T Q S_u + r I")
    u = torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)  # (..., T d)
    # one step of iterative refinement on the gradient of J computed from the factors
    # (S_u^T Q (mu - x(u)) - r u, not from H: Bjorck's corrected semi-normal equations)
    x = free.expand(*batch, T, n) + (u @ Su.transpose(0, 1)).unflatten(-1, (T, n))
    grad = torch.einsum("tia,...ti->...a", Su3, (Q @ (mu - x).unsqueeze(-1)).squeeze(-1)) - r * u
    u = u + torch.cholesky_solve(grad.unsqueeze(-1), L).squeeze(-1)
    x = free.expand(*batch, T, n) + (u @ Su.transpose(0, 1)).unflatten(-1, (T, n))
    x = torch.cat([x0.expand(*batch, n).unsqueeze(-2), x], -2)
    return x, u.unflatten(-1, (T, d))


def lqt(mu: Tensor, Q: Tensor, x0: Tensor, *, dt: float, r: float, method: str = "riccati") -> tuple[Tensor, Tensor]:
    """Linear quadratic tracking (module docstring): the controls minimising ``J`` from ``x0``.

    Parameters
    ----------
    mu : Tensor (..., T, 2d)
        Reference states ``[p_t, v_t]`` for ``t = 1..T``.
    Q : Tensor (..., T, 2d, 2d)
        Symmetric positive semi-definite weights.
    x0 : Tensor (..., 2d)
        Initial state.
    dt : float
        Time step (s), > 0.
    r : float
        Control cost, > 0.
    method : {"riccati", "batch"}, default "riccati"
        The Riccati recursion (``O(T d^3)``) or the least-squares solution over the whole
        sequence (``O((T d)^3)``); both give the same optimum.

    Returns
    -------
    x : Tensor (..., T+1, 2d)
        States, ``x[..., 0, :] = x0``.
    u : Tensor (..., T, d)
        Controls.

    Raises
    ------
    ValueError
        Naming the argument: wrong shapes, non-finite values, ``dt`` or ``r`` not positive, an
        unknown ``method``.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    mu, Q, x0, dt, r, d, batch = _check(mu, Q, x0, dt, r)
    if method == "batch":
        return _lqt_batch(mu, Q, x0, dt, r, d, batch)
    return rollout(_gains(mu, Q, dt, r, d, batch), x0)


def lqt_cost(x: Tensor, u: Tensor, mu: Tensor, Q: Tensor, r: float) -> Tensor:
    """The tracking cost ``J = sum_{t=1..T} (x_t - mu_t)^T Q_t (x_t - mu_t) + r sum_t |u_t|^2``.

    Parameters
    ----------
    x : Tensor (..., T+1, 2d)
        States, including the initial one.
    u : Tensor (..., T, d)
        Controls.
    mu : Tensor (..., T, 2d)
        Reference states.
    Q : Tensor (..., T, 2d, 2d)
        Weights.
    r : float
        Control cost.

    Returns
    -------
    Tensor (...)
        ``J``.
    """
    e = (x[..., 1:, :] - mu).unsqueeze(-1)
    return (e.transpose(-1, -2) @ Q @ e).squeeze(-1).squeeze(-1).sum(-1) + r * u.pow(2).sum((-1, -2))
