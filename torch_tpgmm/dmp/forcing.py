"""Forcing terms of the DMP and their data: target force (5.7), WLS (5.6), basis functions.

Shapes: ``N`` basis functions, ``D`` output dimensions, ``P``/``T`` datapoints or time
steps, ``*b`` batch dims of independent DMPs, ``...`` any leading dims.

How the phase factor ``x`` of (5.3) is handled (``phase_factor``):

- **WLS** (5.3)/(5.6), default ``phase_factor=True``: ``f(x) = x sum_i Psi_i(x) w_i / sum_i Psi_i(x)``;
  each weight solves its own weighted least-squares problem with regressor ``x``,
  ``w_i = sum_t Psi_i(t) x_t f_t / sum_t Psi_i(t) x_t^2`` (5.6), so the forcing vanishes as
  ``x -> 0`` and the discrete DMP converges to its goal.
- **GMR1 / GMR2** (5.8)-(5.11), default ``phase_factor=False`` (the thesis): the GMM is
  fitted on ``(x, f_target)`` directly and ``f(x) = sum_i h_i(x) w_i(x)`` (5.9)/(5.11) has
  *no* factor ``x``; with GMR2 each local linear model ``w_i(x)`` can itself represent
  the decay. ``phase_factor=True`` instead fits the GMM on ``(x, f_target / x)`` and
  multiplies the regression by ``x``: then GMR1 with equal priors and variances is term
  by term the WLS forcing (the representation check, footnote 2 of 5.3.1).
- **Periodic** (5.4): no phase factor; the amplitude ``r`` multiplies the forcing, and
  the learners see ``f_target / r`` (``r = 1`` for the demonstration).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "finite_differences",
    "target_force",
    "rbf_centres",
    "rbf_widths",
    "von_mises_centres",
    "von_mises_widths",
    "normalised_rbf",
    "normalised_von_mises",
    "rbf_log_activations",
    "von_mises_log_activations",
    "fit_wls",
    "fit_global_ls",
    "forcing_basis",
]


# ----------------------------------------------------------------------------- data
def finite_differences(y: Tensor, dt: Tensor, periodic: bool = False) -> tuple[Tensor, Tensor]:
    """Velocity and acceleration of sampled positions (for the target force (5.7)).

    Second-order central differences in the interior and second-order one-sided ones at the two
    ends (``torch.gradient`` with ``edge_order=2``), applied twice; with ``periodic=True`` the
    samples are taken to cover whole periods and the central differences wrap around
    (``y[T] = y[0]``).

    Parameters
    ----------
    y : Tensor (..., T, D)
        Positions, ``T >= 3``.
    dt : Tensor (...) or float
        Sampling period.
    periodic : bool, default False

    Returns
    -------
    yd : Tensor (..., T, D)
    ydd : Tensor (..., T, D)
    """
    dt = torch.as_tensor(dt, dtype=y.dtype, device=y.device)[..., None, None]
    if periodic:
        yd = (torch.roll(y, -1, -2) - torch.roll(y, 1, -2)) / (2 * dt)
        ydd = (torch.roll(y, -1, -2) - 2 * y + torch.roll(y, 1, -2)) / dt**2
        return yd, ydd
    yd = torch.gradient(y, dim=-2, edge_order=2)[0] / dt
    ydd = torch.gradient(yd, dim=-2, edge_order=2)[0] / dt
    return yd, ydd


def target_force(y: Tensor, yd: Tensor, ydd: Tensor, goal: Tensor, tau: Tensor, alpha_z: float, beta_z: float) -> Tensor:
    """Target forcing term (5.7): ``f = tau^2 y'' - alpha_z (beta_z (g - y) - tau y')``.

    Parameters
    ----------
    y, yd, ydd : Tensor (..., T, D)
        Positions, velocities, accelerations.
    goal : Tensor (..., D)
    tau : Tensor (...)
    alpha_z, beta_z : float
        The transformation system's gains (5.1).

    Returns
    -------
    Tensor (..., T, D)
    """
    tau = tau[..., None, None]
    return tau**2 * ydd - alpha_z * (beta_z * (goal.unsqueeze(-2) - y) - tau * yd)


# ----------------------------------------------------------------------------- bases
def rbf_centres(n_basis: int, alpha_x: float, dtype=None, device=None) -> Tensor:
    """Centres of the discrete basis: equally spaced in time over ``[0, tau]``, mapped
    through (5.2): ``c_i = exp(-alpha_x i / (N - 1))`` (N,); ``c = [exp(-alpha_x / 2)]`` for N = 1."""
    if n_basis == 1:
        return torch.full((1,), math.exp(-alpha_x / 2), dtype=dtype, device=device)
    i = torch.arange(n_basis, dtype=dtype or torch.get_default_dtype(), device=device)
    return torch.exp(-alpha_x * i / (n_basis - 1))


def rbf_widths(centres: Tensor, width_factor: float = 0.55) -> Tensor:
    """Standard deviations ``sigma_i = width_factor |c_{i+1} - c_i|`` (the last basis reuses
    the previous spacing), the convention of Ijspeert et al.'s reference code
    (``width_factor = 0.55``: neighbours cross at ``exp(-1/(2*0.55^2)) = 0.19``). (N,) -> (N,)."""
    if centres.shape[-1] == 1:
        return torch.full_like(centres, 0.5)
    d = (centres[..., 1:] - centres[..., :-1]).abs()
    d = torch.cat([d, d[..., -1:]], -1)
    return width_factor * d


def von_mises_centres(n_basis: int, dtype=None, device=None) -> Tensor:
    """Periodic centres ``c_i = 2 pi i / N`` (N,)."""
    i = torch.arange(n_basis, dtype=dtype or torch.get_default_dtype(), device=device)
    return 2 * math.pi * i / n_basis


def von_mises_widths(n_basis: int, overlap: float = math.exp(-1 / (2 * 0.55**2)), dtype=None, device=None) -> Tensor:
    """Concentrations ``h_i`` of ``Psi_i(phi) = exp(h_i (cos(phi - c_i) - 1))`` (5.4) such that
    a basis has value ``overlap`` at its neighbours' centres (same overlap as the discrete
    default): ``h = -log(overlap) / (1 - cos(2 pi / N))`` (N,)."""
    h = -math.log(overlap) / (1 - math.cos(2 * math.pi / max(n_basis, 2)))
    return torch.full((n_basis,), h, dtype=dtype or torch.get_default_dtype(), device=device)


def rbf_log_activations(x: Tensor, centres: Tensor, widths: Tensor) -> Tensor:
    """``log Psi_i(x) = -(x - c_i)^2 / (2 sigma_i^2)`` (5.3): x (..., T), centres/widths (*b, N) -> (..., T, N)."""
    return -0.5 * ((x.unsqueeze(-1) - centres.unsqueeze(-2)) / widths.unsqueeze(-2)) ** 2


def von_mises_log_activations(phi: Tensor, centres: Tensor, widths: Tensor) -> Tensor:
    """``log Psi_i(phi) = h_i (cos(phi - c_i) - 1)`` (5.4): phi (..., T) -> (..., T, N)."""
    return widths.unsqueeze(-2) * (torch.cos(phi.unsqueeze(-1) - centres.unsqueeze(-2)) - 1)


def normalised_rbf(x: Tensor, centres: Tensor, widths: Tensor) -> Tensor:
    """``Psi_i(x) / sum_k Psi_k(x)`` computed as a softmax (no underflow far from the centres)."""
    return torch.softmax(rbf_log_activations(x, centres, widths), -1)


def normalised_von_mises(phi: Tensor, centres: Tensor, widths: Tensor) -> Tensor:
    """``Psi_i(phi) / sum_k Psi_k(phi)`` for the von Mises basis of (5.4)."""
    return torch.softmax(von_mises_log_activations(phi, centres, widths), -1)


def forcing_basis(s: Tensor, centres: Tensor, widths: Tensor, periodic: bool) -> Tensor:
    """Normalised activations on the discrete (5.3) or periodic (5.4) basis: (..., T) -> (..., T, N)."""
    return normalised_von_mises(s, centres, widths) if periodic else normalised_rbf(s, centres, widths)


# ----------------------------------------------------------------------------- WLS
def fit_wls(s: Tensor, f: Tensor, centres: Tensor, widths: Tensor, periodic: bool = False,
            phase_factor: bool = True, mask: Tensor | None = None) -> Tensor:
    """Per-basis weighted least squares (5.6).

    ``w_i = (X^T Gamma_i X)^{-1} X^T Gamma_i F``, with ``X`` the column of regressors
    (``x_t`` for a discrete DMP with the phase factor of (5.3), ones otherwise: for a
    periodic DMP (5.4) the demonstration has amplitude ``r = 1``), ``Gamma_i`` the
    diagonal of the *unnormalised* activations ``Psi_i(t)`` (rescaled per basis by their
    maximum over the data, which leaves ``w_i`` unchanged and avoids underflow).

    s (*b, P) phases, f (*b, P, D) target forces, centres/widths (N,), mask (*b, P) bool
    (False = padding) -> weights (*b, N, D). A basis (or a batch member) that sees no
    data gets weight 0.
    """
    logpsi = (von_mises_log_activations if periodic else rbf_log_activations)(s, centres, widths)  # (*b, P, N)
    if mask is not None:
        logpsi = logpsi.masked_fill(~mask.unsqueeze(-1), -math.inf)
    top = logpsi.amax(-2, keepdim=True)
    # a member whose every sample is masked: max -inf; 0 keeps exp(-inf) = 0 (weights 0, not NaN)
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    psi = torch.exp(logpsi - top)
    X = s if (phase_factor and not periodic) else torch.ones_like(s)  # (*b, P)
    num = (psi * X.unsqueeze(-1)).transpose(-1, -2) @ f  # (*b, N, D)
    den = (psi * X.unsqueeze(-1).pow(2)).sum(-2)  # (*b, N)
    den = den.clamp_min(torch.finfo(den.dtype).tiny)  # a basis that sees no data gets weight 0
    return num / den.unsqueeze(-1)


def fit_global_ls(s: Tensor, f: Tensor, centres: Tensor, widths: Tensor, periodic: bool = False,
                  phase_factor: bool = True, regularization: float = 0.0) -> Tensor:
    """Global (ridge) least squares on the normalised basis, as ``movement_primitives``
    does: minimise ``||F - Phi W||^2 + lambda ||W||^2`` with ``Phi_ti = x_t Psi_i / sum Psi``.

    s (*b, P), f (*b, P, D) -> weights (*b, N, D). Not the thesis's (5.6); offered for
    cross-checks (``DMP(..., wls_solver="global")``).
    """
    Phi = forcing_basis(s, centres, widths, periodic)
    if phase_factor and not periodic:
        Phi = Phi * s.unsqueeze(-1)
    A = Phi.transpose(-1, -2) @ Phi
    A = A + regularization * torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    return torch.linalg.lstsq(A, Phi.transpose(-1, -2) @ f).solution
