"""Shared pieces of the DMP-based baselines (parametric DMP (2.20)-(2.22), DMP-GPR (2.23)-(2.27)).

- :func:`split_demos`: ``X (N, D)`` with ``lengths`` -> list of demonstrations.
- :func:`query_points` (from :mod:`._query_gp`): the task-parameter vector ``q_m`` of each demonstration, built
  from its frames **at the demonstration's first datapoint**:
  ``q_m = [vec(A_{m,1}), b_{m,1}, ..., vec(A_{m,P}), b_{m,P}]`` (row-major ``vec``,
  ``pgmm.task_parameter_vector``, the same vector as the other baselines, Table 3.3/3.4).
  A DMP sees its task parameters once, when the movement starts.
- :func:`time_scale`: the alignment step of Matsubara's parametric DMP (step 1 of 2.2.2),
  linear-interpolation resampling of a demonstration to ``C`` samples over its own
  duration.
- :func:`rollout_with`: a batched rollout of ``tg.DMP`` with per-query weights, start,
  start velocity, goal and time constant (``torch.func.functional_call`` on the weights).
- :class:`GPDMPBase`: the options, fit preamble (demonstrations, time column) and
  reproduction (GP query, rollout, time column back) of both models.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from torch import nn

from ..core.estimator import Estimator
from ..core.validation import (check_data, check_float, check_lengths, check_positive_float, check_positive_int,
                               check_positive_ints)
from ..dmp.model import DMP
from ._query_gp import QueryGPMixin, check_query_gp_params, query_points

__all__ = ["split_demos", "time_scale", "rollout_with",
           "check_time_dim", "detect_time_dim", "insert_time", "GPDMPBase"]


#: a DMP's targets (5.7) are finite differences: every demonstration needs three samples
MIN_DEMO_LENGTH = 3


def split_demos(X: Tensor, n_features: int, lengths) -> tuple[list, list]:
    """X (N, D) -> (list of (T_m, D) demonstrations, lengths)."""
    X = check_data(X, n_features)
    lens = check_lengths(lengths, X.shape[0], min_length=MIN_DEMO_LENGTH)
    return list(torch.split(X, lens)), lens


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

    return functional_call(dmp, {"forcing_weights": weights}, (n_steps, dt),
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


class GPDMPBase(QueryGPMixin, Estimator, nn.Module):
    """Base of ``DMPGPR`` and ``ParametricDMP``: a WLS ``tg.DMP`` whose parameters come from
    a GP on the task parameters (:class:`~._query_gp.QueryGPMixin`).

    Constructor arguments shared by both (validated by :meth:`_check_params`): ``n_frames``,
    ``n_features``, ``n_basis``, the DMP gains ``alpha_z``, ``beta_z``, ``alpha_x``, the GP options
    and ``time_dim`` ("auto", None or a column). After fit: ``time_dim_`` (the time column found,
    or None), ``n_dims`` (the DMP's dimension), ``dt_`` and ``dmp`` (the template DMP).
    Subclasses register the ``t0`` buffer (mean start time of the demonstrations).

    Saving and loading (:class:`~torch_tpgmm.core.persistence.PersistentModel`): the constructor's
    arguments, the fitted plain attributes (``_fitted_attrs``: the time column, the DMP's
    dimension, the sampling step) and the ``state_dict`` (buffers, the template DMP, the feature
    map and the GP, rebuilt before loading) round-trip bit for bit.
    """

    _structural_params = ("n_frames", "n_features", "n_basis", "alpha_z", "beta_z", "alpha_x", "time_dim")
    _fitted_attrs = ("time_dim_", "n_dims", "dt_")
    _free_shape_keys = ("database", "queries", "W", "center")

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params.update(check_positive_ints(params, ("n_frames", "n_features", "n_basis")))
        params["alpha_z"] = check_float(params["alpha_z"], "alpha_z", minimum=0.0, strict_minimum=True)
        for k in ("beta_z", "alpha_x"):
            if params[k] is not None:
                params[k] = check_float(params[k], k, minimum=0.0, strict_minimum=True)
        params.update(check_query_gp_params(params))
        params["time_dim"] = check_time_dim(params["time_dim"], params["n_features"])
        return params

    def _build(self, dtype, device) -> None:
        self._reset_query_gp()
        self.time_dim_ = None
        self.n_dims = self.n_features
        self.dmp = None  # template DMP (basis and gains), built at fit

    @property
    def dmp_options(self) -> dict:
        """The DMP gains given to the constructor (``alpha_z``, ``beta_z``, ``alpha_x``)."""
        return dict(alpha_z=self.alpha_z, beta_z=self.beta_z, alpha_x=self.alpha_x)

    @property
    def dtype(self):
        """The dtype of the buffers (that of ``t0``)."""
        return self.t0.dtype

    def _dmp_columns(self, X: Tensor) -> Tensor:
        """X (..., D) -> (..., D_dmp): every column but the time column."""
        if self.time_dim_ is None:
            return X
        return X[..., [d for d in range(self.n_features) if d != self.time_dim_]]

    def _start_fit(self, X: Tensor, frames, lengths, dt, who: str):
        """Checks and the common first steps of ``fit``: X (N, D) and frames -> (demos [(T_m, D)],
        lengths, dt, query points Q (M, q)); every argument is checked first (a refused call
        changes nothing), then the module moves to X's dtype/device, finds the time column, sets
        ``n_dims``, ``t0`` and the template ``dmp``. Needs M >= 2 demonstrations."""
        if dt is None:
            raise ValueError("dt: the sampling step is required")
        dt = check_positive_float(dt, "dt")
        demos, lens = split_demos(X, self.n_features, lengths)
        if len(demos) < 2:
            raise ValueError(f"lengths: {who} needs at least two demonstrations")
        X = demos[0]
        Q = query_points(frames, self.n_frames, self.n_features, lens, X.dtype)
        if X.dtype != self.dtype or X.device != self.t0.device:
            self.to(dtype=X.dtype, device=X.device)
        self.time_dim_ = detect_time_dim(demos, dt) if self.time_dim == "auto" else self.time_dim
        self.n_dims = self.n_features - (self.time_dim_ is not None)
        if self.time_dim_ is not None:
            self.t0 = torch.stack([d[0, self.time_dim_] for d in demos]).mean()
        # template DMP: basis and gains; its weights are replaced at every rollout
        self.dmp = DMP(self.n_dims, self.n_basis, forcing="wls", **self.dmp_options, dtype=X.dtype, device=X.device)
        self.dmp._mark_fitted()  # a template: basis and gains are set, the weights come with every call
        return demos, lens, dt, Q

    def _query_features(self, frames) -> Tensor:
        """frames with batch () or (S,) -> GP inputs (r,) or (S, r)."""
        self._check_gp_fitted()
        return self._gp_features(query_points(frames, self.n_frames, self.n_features, None, self.dtype))

    def _reproduce_args(self, n_steps, dt):
        n_steps = check_positive_int(n_steps, "n_steps")
        return n_steps, check_positive_float(self.dt_ if dt is None and self.gp is not None else dt, "dt")

    def _rollout(self, p: dict, y0, n_steps: int, dt: float, return_derivatives: bool):
        """Roll out the DMP (5.1) with p = dict(weights (..., N, D), y0, yd0, goal (..., D), tau (...));
        ``y0`` (..., D_dmp) overrides p["y0"]. -> y (..., n_steps, D) [, yd, ydd], the time column put back."""
        if y0 is not None:
            y0 = torch.as_tensor(y0, dtype=self.dtype, device=self.t0.device)
            if y0.shape[-1:] != (self.n_dims,) or not bool(torch.isfinite(y0).all()):
                raise ValueError(f"y0: expected a finite tensor (..., {self.n_dims})")
            p["y0"] = y0
        y, yd, ydd = rollout_with(self.dmp, p["weights"], p["y0"], p["yd0"], p["goal"], p["tau"], n_steps, dt)
        y, yd, ydd = (insert_time(v, self.time_dim_, self.t0, dt, k) for k, v in enumerate((y, yd, ydd)))
        return (y, yd, ydd) if return_derivatives else y
