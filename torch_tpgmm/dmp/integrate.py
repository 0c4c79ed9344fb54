"""Open-loop integration of the DMP transformation system (5.1)/(5.4).

Given the forcing term sampled on the rollout's time grid (the phase is known in closed
form, :mod:`.canonical`), the transformation system

    tau^2 y'' = alpha_z (beta_z (g - y) - tau y') + f(t)                      (5.1), (5.4)

is *linear and time-invariant* in the error ``e = y - g``. Written in normalised time
``u = t / tau`` with state ``s = [e, tau y']`` it is ``s' = A s + b f`` with
``A = [[0, 1], [-alpha_z beta_z, -alpha_z]]`` and ``b = [0, 1]``, the same 2 x 2 system for
every output dimension.

**Integration scheme (stated):** exact discretisation of this linear system with the
forcing held *first-order* (linear interpolation) between consecutive samples
(first-order hold, FOH): ``s_{k+1} = Phi s_k + Gamma_0 f_k + Gamma_1 f_{k+1}`` with
``Phi = exp(A h)``, ``h = dt / tau``, and ``Gamma_0``, ``Gamma_1`` read off one 4 x 4 matrix
exponential of the augmented system. The only approximation is the FOH of ``f``
(local error O(h^3 f'')); ``substeps > 1`` in :meth:`DMP.rollout` evaluates the forcing
on a finer grid. Velocities are exact for that forcing; accelerations come from (5.1)
at each sample.

**No loop over time:** the recurrence is unrolled as ``s_k = Phi^k (s_0 - Gamma_1 f_0)
+ sum_{j<=k} K_{k-j} f_j`` with the two scalar kernels ``K_0 = Gamma_1``,
``K_m = Phi^{m-1} Gamma_0 + Phi^m Gamma_1``; ``Phi^m = exp(A h m)`` is evaluated in
closed form for all ``m`` at once (:func:`impulse_response`) and the causal convolution
is done with real FFTs (O(T log T), zero-padded to a linear convolution). Everything is differentiable (forcing, start,
start velocity, goal, tau) and batched over any leading dims.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["discretise", "impulse_response", "integrate", "integrate_recurrence"]


def _system(alpha_z: float, beta_z: float, dtype, device) -> Tensor:
    return torch.tensor([[0.0, 1.0], [-alpha_z * beta_z, -alpha_z]], dtype=dtype, device=device)


def discretise(h: Tensor, alpha_z: float, beta_z: float) -> tuple[Tensor, Tensor, Tensor]:
    """Exact FOH discretisation of the normalised system over one step ``h = dt / tau``.

    h (...) -> Phi (..., 2, 2), Gamma0 (..., 2), Gamma1 (..., 2), from
    ``expm([[A h, b h, 0], [0, 0, 1], [0, 0, 0]]) = [[Phi, G_a, G_b], ...]`` and
    ``Gamma0 = G_a - G_b``, ``Gamma1 = G_b``.
    """
    A = _system(alpha_z, beta_z, h.dtype, h.device)
    M = torch.zeros(*h.shape, 4, 4, dtype=h.dtype, device=h.device)
    hh = h[..., None, None]
    M = M + torch.nn.functional.pad(A * hh, (0, 2, 0, 2))
    Bh = torch.zeros(4, 4, dtype=h.dtype, device=h.device)
    Bh[1, 2] = 1.0
    M = M + Bh * hh
    M[..., 2, 3] = 1.0
    E = torch.linalg.matrix_exp(M)
    Phi = E[..., :2, :2]
    Ga, Gb = E[..., :2, 2], E[..., :2, 3]
    return Phi, Ga - Gb, Gb


def _impulse_entries(h: Tensor, n: int, alpha_z: float, beta_z: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Entries ``(p00, p01, p10, p11)`` of ``Phi^m = exp(A h m)``, each (..., n)."""
    m = torch.arange(n, dtype=h.dtype, device=h.device)
    t = h.unsqueeze(-1) * m  # (..., n)
    mu = -0.5 * alpha_z
    q2 = 0.25 * alpha_z**2 - alpha_z * beta_z
    if abs(q2) <= 1e-12 * alpha_z**2:
        C, S = torch.ones_like(t), t
    elif q2 > 0:
        q = math.sqrt(q2)
        C, S = torch.cosh(q * t), torch.sinh(q * t) / q
    else:
        q = math.sqrt(-q2)
        C, S = torch.cos(q * t), torch.sin(q * t) / q
    e = torch.exp(mu * t)
    eS = e * S
    # A - mu I = [[-mu, 1], [-alpha beta, -alpha - mu]]
    return e * C - mu * eS, eS, (-alpha_z * beta_z) * eS, e * C + (-alpha_z - mu) * eS


def impulse_response(h: Tensor, n: int, alpha_z: float, beta_z: float) -> Tensor:
    """``Phi^m = exp(A h m)`` for ``m = 0..n-1``: h (...) -> (..., n, 2, 2), in closed form.

    For the 2 x 2 matrix ``A`` with ``mu = tr(A) / 2 = -alpha_z / 2`` and
    ``q^2 = mu^2 - det(A) = alpha_z^2 / 4 - alpha_z beta_z``,
    ``exp(A t) = e^{mu t} (C(t) I + S(t) (A - mu I))`` with ``C = cosh(q t)``,
    ``S = sinh(q t) / q`` (overdamped), ``C = cos(|q| t)``, ``S = sin(|q| t) / |q|``
    (underdamped) and ``C = 1``, ``S = t`` (critically damped, ``beta_z = alpha_z / 4``).
    Elementwise, so O(n) and differentiable w.r.t. ``h``.
    """
    p00, p01, p10, p11 = _impulse_entries(h, n, alpha_z, beta_z)
    return torch.stack([torch.stack([p00, p01], -1), torch.stack([p10, p11], -1)], -2)


def _fft_size(n: int) -> int:
    """Smallest 2^a 3^b 5^c >= n (fast FFT lengths)."""
    best = 1 << max(0, (n - 1).bit_length())
    f5 = 1
    while f5 < best:
        f35 = f5
        while f35 < best:
            f = f35
            while f < n:
                f *= 2
            best = min(best, f)
            f35 *= 3
        f5 *= 5
    return best


def _prepare(force, y0, goal, tau, dt, yd0):
    like = force
    tau = torch.as_tensor(tau, dtype=like.dtype, device=like.device)
    dt = torch.as_tensor(dt, dtype=like.dtype, device=like.device)
    if yd0 is None:
        yd0 = torch.zeros_like(y0)
    e0 = y0 - goal
    v0 = tau.unsqueeze(-1) * yd0  # tau y'(0): velocity in normalised time
    s0 = torch.stack(torch.broadcast_tensors(e0, v0), -1)  # (..., D, 2)
    return tau, dt, s0


def integrate(force: Tensor, y0: Tensor, goal: Tensor, tau, dt, alpha_z: float, beta_z: float,
              yd0: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Roll out the transformation system (5.1)/(5.4) for a forcing term sampled on ``t_k = k dt``.

    Scheme: exact first-order-hold discretisation + FFT convolution (module docstring); all
    leading dims broadcast; differentiable.

    Parameters
    ----------
    force : Tensor (..., T, D)
        Forcing term sampled on ``t_k = k dt``.
    y0 : Tensor (..., D)
        Start.
    goal : Tensor (..., D)
    tau : Tensor (...) or float
        Temporal scaling.
    dt : Tensor (...) or float
        Time step.
    alpha_z, beta_z : float
        Gains of (5.1).
    yd0 : Tensor (..., D), optional
        Start velocity (default 0).

    Returns
    -------
    y, yd, ydd : Tensor (..., T, D)
        Transposed views of time-last buffers (call ``.contiguous()`` if needed).
    """
    tau = torch.as_tensor(tau, dtype=force.dtype, device=force.device)
    dt = torch.as_tensor(dt, dtype=force.dtype, device=force.device)
    T = force.shape[-2]
    h = dt / tau
    p00, p01, p10, p11 = (p.unsqueeze(-2) for p in _impulse_entries(h, T, alpha_z, beta_z))  # (..., 1, T)
    _, G0, G1 = discretise(h, alpha_z, beta_z)  # (..., 2)
    g00, g01, g10, g11 = (g[..., None, None] for g in (G0[..., 0], G0[..., 1], G1[..., 0], G1[..., 1]))
    # Time is the last axis from here on: (..., D, T).
    # s_k = Phi^k (s_0 - G1 f_0) + sum_{j<=k} K_{k-j} f_j  with  K_0 = G1,
    # K_m = Phi^{m-1} G0 + Phi^m G1: the FOH recurrence unrolled (two scalar kernels).
    pad = torch.nn.functional.pad
    K0 = p00 * g10 + p01 * g11 + pad((p00 * g00 + p01 * g01)[..., :-1], (1, 0))  # (..., 1, T)
    K1 = p10 * g10 + p11 * g11 + pad((p10 * g00 + p11 * g01)[..., :-1], (1, 0))
    fT = force.transpose(-1, -2)  # (..., D, T)
    e0 = (y0 - goal).unsqueeze(-1) - fT[..., :1] * g10  # (..., D, 1): s_0 - G1 f_0
    v0 = (tau.unsqueeze(-1) * (torch.zeros_like(y0) if yd0 is None else yd0)).unsqueeze(-1) - fT[..., :1] * g11
    nfft = _fft_size(2 * T - 1)  # linear (not circular) convolution of two length-T signals
    ff = torch.fft.rfft(fT, n=nfft)  # (..., D, F)
    Kf = torch.fft.rfft(torch.cat([K0, K1], -2), n=nfft)  # (..., 2, F)
    ce = torch.fft.irfft(ff * Kf[..., :1, :], n=nfft)[..., :T]
    cv = torch.fft.irfft(ff * Kf[..., 1:, :], n=nfft)[..., :T]
    e = p00 * e0 + p01 * v0 + ce  # (..., D, T)
    v = p10 * e0 + p11 * v0 + cv
    y, yd, ydd = _outputs(e, v, fT, goal.unsqueeze(-1), tau, alpha_z, beta_z)
    return y.transpose(-1, -2), yd.transpose(-1, -2), ydd.transpose(-1, -2)


def _outputs(e, v, force, goal, tau, alpha_z, beta_z):
    """Position, velocity and acceleration from the state ``e = y - g``, ``v = tau y'`` and the forcing:
    ``y = e + g``, ``y' = v / tau``, ``y'' = (alpha_z (-beta_z e - v) + f) / tau^2`` (5.1). ``e``, ``v``,
    ``force`` share one layout, (..., T, D) or (..., D, T); ``goal`` broadcasts against it; tau (...)."""
    tau_ = tau[..., None, None]
    y = e + goal
    yd = v / tau_
    ydd = (alpha_z * (-beta_z * e - v) + force) / tau_**2
    return y, yd, ydd


def integrate_recurrence(force: Tensor, y0: Tensor, goal: Tensor, tau, dt, alpha_z: float, beta_z: float,
                         yd0: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """The same exact FOH recurrence as :func:`integrate`, stepped in a Python loop over time.

    Reference implementation for tests (slow for long rollouts).

    Parameters
    ----------
    force : Tensor (..., T, D)
        Forcing term sampled on ``t_k = k dt``.
    y0 : Tensor (..., D)
        Start.
    goal : Tensor (..., D)
    tau : Tensor (...) or float
        Temporal scaling.
    dt : Tensor (...) or float
        Time step.
    alpha_z, beta_z : float
        Gains of (5.1).
    yd0 : Tensor (..., D), optional
        Start velocity (default 0).

    Returns
    -------
    y, yd, ydd : Tensor (..., T, D)
    """
    tau, dt, s0 = _prepare(force, y0, goal, tau, dt, yd0)
    h = dt / tau
    Phi, G0, G1 = discretise(h, alpha_z, beta_z)
    T = force.shape[-2]
    states = [s0.expand(*torch.broadcast_shapes(s0.shape, force.shape[:-2] + s0.shape[-2:]))]
    for k in range(T - 1):
        w = force[..., k, :, None] * G0[..., None, :] + force[..., k + 1, :, None] * G1[..., None, :]
        states.append(torch.einsum("...ab,...db->...da", Phi, states[-1]) + w)
    s = torch.stack(states, -3)
    return _outputs(s[..., 0], s[..., 1], force, goal.unsqueeze(-2), tau, alpha_z, beta_z)
