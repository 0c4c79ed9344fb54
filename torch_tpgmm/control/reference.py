"""The tracking reference ``(mu, Q)`` of :func:`~torch_tpgmm.control.lqt` from a GMR / TP-GMR.

A TP-GMR (3.8)-(3.9) of positions on time gives, at every step ``t = 0..T-1``, a mean
``p_hat_t`` and a covariance ``Sigma_t``. The position part of the reference is
``mu_t^p = p_hat_t`` with weight ``Q_t^pp = Sigma_t^{-1}`` (the precision: tight where the
demonstrations agree, loose where they vary; Calinon's minimal-intervention LQT). The
velocity part, which the regression of positions does not give, is one of:

- ``velocity="finite_difference"`` (default): ``v_hat_t`` the central difference
  ``(p_hat_{t+1} - p_hat_{t-1}) / (2 dt)`` (one-sided ``(p_hat_1 - p_hat_0) / dt`` and
  ``(p_hat_{T-1} - p_hat_{T-2}) / dt`` at the ends). Its weight is the precision of that
  difference of Gaussians when the positions of different steps are taken independent,
  ``Cov(v_t) = (Sigma_{t+1} + Sigma_{t-1}) / (2 dt)^2`` (ends ``(Sigma_1 + Sigma_0) / dt^2``),
  ``Q_t^vv = Cov(v_t)^{-1}``, and ``Q_t^pv = 0`` (under independence ``Cov(p_t, v_t) = 0``).
  No free parameter; relative to the position weight it is of order ``2 dt^2``, so the
  velocity reference shapes the motion without overriding the positions. (Successive
  positions of a trajectory are in fact positively correlated, which would make the true
  velocity variance smaller: this weight is the cautious, lower one.)
- ``velocity="zero"``: ``v_hat_t = 0`` with weight ``Q_t^vv = velocity_precision I`` (a small
  number: a damping-like cost on speed).

Returns ``mu (..., T, 2d) = [p_hat_t, v_hat_t]`` and ``Q (..., T, 2d, 2d) = blockdiag(Q^pp, Q^vv)``
for the steps ``t = 0..T-1`` of the regression. :func:`~torch_tpgmm.control.lqt` tracks the
steps ``1..T`` from a state ``x0`` at step 0: ``lqt(mu[..., 1:, :], Q[..., 1:, :, :], x0, ...)``.
"""
from __future__ import annotations

import torch
from torch import Tensor

from ..core import gaussian as G
from ..core.validation import check_positive_float, check_tensor

__all__ = ["tracking_reference", "reference_from_regression", "VELOCITIES"]

VELOCITIES = ("finite_difference", "zero")


def tracking_reference(mean: Tensor, covariance: Tensor, *, dt: float, velocity: str = "finite_difference",
                       velocity_precision: float | None = None) -> tuple[Tensor, Tensor]:
    """The tracking reference ``(mu, Q)`` from position means and covariances (module docstring).

    Parameters
    ----------
    mean : Tensor (..., T, d)
        Position means ``p_hat_t`` (e.g. a TP-GMR's).
    covariance : Tensor (..., T, d, d)
        Their covariances ``Sigma_t``; the position weight is ``Sigma_t^{-1}``.
    dt : float
        Time step (s), > 0.
    velocity : {"finite_difference", "zero"}, default "finite_difference"
        The velocity reference: central differences of the means weighted by the precision of
        that difference, or zero with weight ``velocity_precision I`` (module docstring).
    velocity_precision : float or None, default None
        Weight of the zero-velocity reference; required with ``velocity="zero"``, refused
        otherwise.

    Returns
    -------
    mu : Tensor (..., T, 2d)
        Reference states ``[p_hat_t, v_hat_t]``.
    Q : Tensor (..., T, 2d, 2d)
        Weights ``blockdiag(Q^pp, Q^vv)``.

    Raises
    ------
    ValueError
        Naming the argument: wrong shapes, a covariance that is not positive definite, fewer
        than 2 steps with finite differences, an unknown ``velocity``, or a missing / refused
        ``velocity_precision``.
    """
    mean = check_tensor(mean, "mean")
    covariance = check_tensor(covariance, "covariance", dtype=mean.dtype, device=mean.device)
    dt = check_positive_float(dt, "dt")
    if mean.dim() < 2:
        raise ValueError(f"mean: expected (..., T, d), got {tuple(mean.shape)}")
    T, d = mean.shape[-2:]
    if covariance.shape[-3:] != (T, d, d):
        raise ValueError(f"covariance: expected (..., {T}, {d}, {d}), got {tuple(covariance.shape)}")
    if velocity not in VELOCITIES:
        raise ValueError(f"velocity: expected one of {VELOCITIES}, got {velocity!r}")
    Qp = torch.cholesky_inverse(G.cholesky(covariance, "covariance"))
    if velocity == "finite_difference":
        if T < 2:
            raise ValueError("mean: finite-difference velocities need T >= 2 steps")
        if velocity_precision is not None:
            raise ValueError("velocity_precision: only with velocity='zero' (finite differences derive their weight)")
        ahead = torch.cat([mean[..., 1:, :], mean[..., -1:, :]], -2)  # p_{t+1} (p_{T-1} at the end)
        behind = torch.cat([mean[..., :1, :], mean[..., :-1, :]], -2)  # p_{t-1} (p_0 at the start)
        steps = torch.full((T,), 2 * dt, dtype=mean.dtype, device=mean.device)
        steps[0] = steps[-1] = dt  # one-sided at the ends
        v = (ahead - behind) / steps.unsqueeze(-1)
        cov_ahead = torch.cat([covariance[..., 1:, :, :], covariance[..., -1:, :, :]], -3)
        cov_behind = torch.cat([covariance[..., :1, :, :], covariance[..., :-1, :, :]], -3)
        cov_v = (cov_ahead + cov_behind) / steps.pow(2)[:, None, None]
        Qv = torch.cholesky_inverse(G.cholesky(cov_v, "velocity covariance"))
    else:
        if velocity_precision is None:
            raise ValueError("velocity_precision: give the weight of the zero-velocity reference (a small number > 0)")
        lam = check_positive_float(velocity_precision, "velocity_precision")
        v = torch.zeros_like(mean)
        Qv = lam * torch.eye(d, dtype=mean.dtype, device=mean.device).expand_as(Qp)
    zero = torch.zeros_like(Qp)
    Q = torch.cat([torch.cat([Qp, zero], -1), torch.cat([zero, Qv], -1)], -2)
    return torch.cat([mean, v], -1), G.symmetrize(Q)


def reference_from_regression(model, x_in: Tensor, input_dims, output_dims, *, dt: float, frames=None,
                              velocity: str = "finite_difference", velocity_precision: float | None = None
                              ) -> tuple[Tensor, Tensor]:
    """:func:`tracking_reference` of a model's regression (GMR or TP-GMR).

    Parameters
    ----------
    model : GMM, TPGMM or any model with ``regress``
        With ``frames``: ``model.regress(x_in, frames, input_dims, output_dims)`` (TP-GMR);
        without: ``model.regress(x_in, input_dims, output_dims)`` (GMR).
    x_in : Tensor (T, Di)
        Query inputs, usually time.
    input_dims : sequence of int
        The model's input dimensions.
    output_dims : sequence of int
        The ``d`` position dimensions.
    dt : float
        Time step (s), > 0.
    velocity : {"finite_difference", "zero"}, default "finite_difference"
        The velocity reference: central differences of the means weighted by the precision of
        that difference, or zero with weight ``velocity_precision I`` (module docstring).
    velocity_precision : float or None, default None
        Weight of the zero-velocity reference; required with ``velocity="zero"``, refused
        otherwise.
    frames : Frames or None, default None
        The situation's frames, for a TP-GMR.

    Returns
    -------
    mu : Tensor (T, 2d)
        Reference states.
    Q : Tensor (T, 2d, 2d)
        Their weights.

    Raises
    ------
    ValueError
        As :func:`tracking_reference`, or from the model's ``regress``.
    """
    if frames is None:
        mean, cov = model.regress(x_in, input_dims, output_dims)
    else:
        mean, cov = model.regress(x_in, frames, input_dims, output_dims)
    return tracking_reference(mean, cov, dt=dt, velocity=velocity, velocity_precision=velocity_precision)
