"""Shared pieces of the DMP-based baselines (parametric DMP (2.20)-(2.22), DMP-GPR (2.23)-(2.27)).

- :func:`split_demos`: ``X (N, D)`` with ``lengths`` -> list of demonstrations.
- :func:`query_points`: the task-parameter vector ``q_m`` of each demonstration, built
  from its frames **at the demonstration's first datapoint**:
  ``q_m = [vec(A_{m,1}), b_{m,1}, ..., vec(A_{m,P}), b_{m,P}]`` (row-major ``vec``,
  ``pgmm.task_parameter_vector``, the same vector as the other baselines, Table 3.3/3.4).
  A DMP sees its task parameters once, when the movement starts.
- :func:`time_scale`: the alignment step of Matsubara's parametric DMP (step 1 of 2.2.2),
  linear-interpolation resampling of a demonstration to ``C`` samples over its own
  duration.
- :func:`rollout_with`: a batched rollout of ``tg.DMP`` with per-query weights, start,
  start velocity, goal and time constant (``torch.func.functional_call`` on the weights).
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor

from .. import init as initialisers
from .pgmm import check_data, check_frames, task_parameter_vector

__all__ = ["split_demos", "query_points", "time_scale", "rollout_with", "check_dt", "check_lengths",
           "check_time_dim", "detect_time_dim", "insert_time"]


def check_dt(dt, name: str = "dt") -> float:
    try:
        v = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a positive number, got {dt!r}") from None
    if not (v > 0) or v != v or v == float("inf"):
        raise ValueError(f"{name}: expected a positive finite number, got {dt!r}")
    return v


def check_lengths(lengths, N: int, min_length: int = 3) -> list:
    if lengths is None:
        lengths = [N]
    lens = initialisers.check_lengths(lengths, N)
    if min(lens) < min_length:
        raise ValueError(f"lengths: every demonstration needs at least {min_length} samples, got {min(lens)}")
    return lens


def split_demos(X: Tensor, n_features: int, lengths) -> tuple[list, list]:
    """X (N, D) -> (list of (T_m, D) demonstrations, lengths)."""
    X = check_data(X, n_features)
    lens = check_lengths(lengths, X.shape[0])
    return list(torch.split(X, lens)), lens


def query_points(frames, n_frames: int, n_features: int, lengths: Optional[Sequence[int]], dtype) -> Tensor:
    """Task-parameter vectors of the demonstrations (or of new situations).

    With ``lengths`` (fit): frames with batch ``(N,)`` (per datapoint: the first datapoint
    of each demonstration is used) or ``(M,)`` (one set per demonstration) -> Q (M, q).
    Without (reproduce): frames with batch ``()`` -> (q,), or ``(S,)`` -> (S, q) (one
    query per frame set). ``q = P (D Dj + D)``.
    """
    A, b, _ = check_frames(frames, n_frames, n_features)
    if lengths is not None:
        N, M = sum(lengths), len(lengths)
        start = torch.tensor([0] + list(lengths[:-1])).cumsum(0)
        if A.shape[:-3] == torch.Size([N]):
            A, b = A[start], b[start]
        elif A.shape[:-3] != torch.Size([M]):
            raise ValueError(f"frames: batch shape must be ({N},) (per datapoint) or ({M},) (per demonstration), "
                             f"got {tuple(A.shape[:-3])}")
    elif A.dim() > 4:
        raise ValueError(f"frames: expected batch shape () or (S,) (one query per frame set), got {tuple(A.shape[:-3])}")
    return task_parameter_vector(A, b).to(dtype)


def time_scale(y: Tensor, n_samples: int) -> Tensor:
    """Resample a demonstration uniformly over its duration: y (T, D) -> (n_samples, D).

    Linear interpolation at ``u_c = c (T - 1) / (n_samples - 1)``; the time step of the
    result is ``dt (T - 1) / (n_samples - 1)`` (the ratio ``T_n / T_m`` of step 1 of 2.2.2).
    """
    T = y.shape[0]
    if T == n_samples:
        return y
    u = torch.linspace(0, T - 1, n_samples, dtype=y.dtype, device=y.device)
    i0 = u.floor().long().clamp(0, T - 2)
    w = (u - i0.to(y.dtype)).unsqueeze(-1)
    return (1 - w) * y[i0] + w * y[i0 + 1]


def rollout_with(dmp, weights: Tensor, y0: Tensor, yd0: Tensor, goal: Tensor, tau: Tensor, n_steps: int, dt: float):
    """Roll out ``dmp`` (a WLS ``tg.DMP``) with other weights: weights (..., N, D), y0, yd0, goal
    (..., D), tau (...) -> y, yd, ydd (..., n_steps, D). Differentiable in every input."""
    from torch.func import functional_call

    return functional_call(dmp, {"weights": weights}, (n_steps, dt),
                           dict(y0=y0, yd0=yd0, goal=goal, tau=tau.clamp_min(1e-6)))


def check_time_dim(time_dim, n_features: int):
    """``None``, ``"auto"`` or a column index (normalised to ``0..D-1``)."""
    if time_dim is None or time_dim == "auto":
        return time_dim
    if isinstance(time_dim, bool) or not isinstance(time_dim, int) or not -n_features <= time_dim < n_features:
        raise ValueError(f"time_dim: expected None, 'auto' or a column index of X (D={n_features}), got {time_dim!r}")
    return time_dim % n_features


def detect_time_dim(demos: Sequence[Tensor], dt: float):
    """The first column that grows by exactly ``dt`` (up to rounding of the stamps) at every
    sample of every demonstration (a time stamp column, e.g. PbDlib's row 1), or None."""
    D = demos[0].shape[-1]

    def is_time(col: Tensor) -> bool:
        # rounding of the stamps themselves: a few ulps of their magnitude
        atol = 16 * torch.finfo(col.dtype).eps * float(col.abs().max()) + 1e-9 * dt
        return bool((torch.diff(col) - dt).abs().max() <= atol + 1e-6 * dt)

    for c in range(D):
        if all(is_time(d[:, c]) for d in demos):
            return c
    return None


def insert_time(v: Tensor, time_dim, t0: Tensor, dt: float, order: int) -> Tensor:
    """Put the time column back: v (..., T, D_dmp) -> (..., T, D_dmp + 1) with ``t0 + k dt``
    (order 0), 1 (velocity) or 0 (acceleration) at ``time_dim``."""
    if time_dim is None:
        return v
    T = v.shape[-2]
    if order == 0:
        t = t0.to(v) + dt * torch.arange(T, dtype=v.dtype, device=v.device)
    else:
        t = torch.full((T,), 1.0 if order == 1 else 0.0, dtype=v.dtype, device=v.device)
    t = t.expand(*v.shape[:-1]).unsqueeze(-1)
    return torch.cat([v[..., :time_dim], t, v[..., time_dim:]], -1)
