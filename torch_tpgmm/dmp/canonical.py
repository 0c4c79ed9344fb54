"""Canonical systems of the DMP (thesis 5.1): the phase that drives the forcing term.

- Discrete movements, (5.2): ``tau x' = -alpha_x x`` with ``x(0) = x0`` (default 1), so
  ``x(t) = x0 exp(-alpha_x t / tau)`` in closed form.
- Periodic movements, (5.5): ``tau phi' = 1``, so ``phi(t) = phi0 + t / tau`` and one
  period of the oscillation lasts ``2 pi tau`` (``tau = period / (2 pi)``).

Both are evaluated in closed form on a whole time grid (no integration, no loop): an
open-loop rollout knows its phase in advance. Shapes broadcast: ``t (..., T)``,
``tau (...)`` -> ``(..., T)``. Differentiable w.r.t. ``tau``, ``x0``/``phi0`` and ``t``.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

TWO_PI = 2.0 * math.pi

__all__ = ["discrete_phase", "periodic_phase", "time_grid", "TWO_PI"]


def discrete_phase(t: Tensor, tau: Tensor | float, alpha_x: float, x0: Tensor | float = 1.0) -> Tensor:
    """Closed-form solution of the discrete canonical system (5.2): ``x(t) = x0 exp(-alpha_x t / tau)``.

    Parameters
    ----------
    t : Tensor (..., T)
        Times.
    tau : Tensor (...) or float
        Temporal scaling.
    alpha_x : float
        Decay rate.
    x0 : Tensor (...) or float, default 1.0
        Initial phase.

    Returns
    -------
    Tensor (..., T)
        The phase, in t's dtype and device.
    """
    tau = torch.as_tensor(tau, dtype=t.dtype, device=t.device)
    x0 = torch.as_tensor(x0, dtype=t.dtype, device=t.device)
    return x0.unsqueeze(-1) * torch.exp(-alpha_x * t / tau.unsqueeze(-1))


def periodic_phase(t: Tensor, tau: Tensor | float, phi0: Tensor | float = 0.0, wrap: bool = True) -> Tensor:
    """Closed-form solution of the periodic canonical system (5.5): ``phi(t) = phi0 + t / tau``.

    Parameters
    ----------
    t : Tensor (..., T)
        Times.
    tau : Tensor (...) or float
        ``period / (2 pi)``.
    phi0 : Tensor (...) or float, default 0.0
        Initial phase.
    wrap : bool, default True
        Wrap to ``[0, 2 pi)``; False keeps the unwrapped angle.

    Returns
    -------
    Tensor (..., T)
    """
    tau = torch.as_tensor(tau, dtype=t.dtype, device=t.device)
    phi0 = torch.as_tensor(phi0, dtype=t.dtype, device=t.device)
    phi = phi0.unsqueeze(-1) + t / tau.unsqueeze(-1)
    return torch.remainder(phi, TWO_PI) if wrap else phi


def time_grid(n_steps: int, dt: Tensor, dtype=None, device=None) -> Tensor:
    """The time grid ``t_k = k dt`` for ``k = 0..n_steps-1``.

    Parameters
    ----------
    n_steps : int
    dt : Tensor (...) or float
        Time step(s).
    dtype : torch.dtype, optional
    device : torch.device or str, optional

    Returns
    -------
    Tensor (..., n_steps)
    """
    if device is None and torch.is_tensor(dt):
        device = dt.device  # dt's own device, whatever the default device
    dt = torch.as_tensor(dt, dtype=dtype, device=device)
    k = torch.arange(n_steps, dtype=dt.dtype, device=dt.device)
    return dt.unsqueeze(-1) * k
