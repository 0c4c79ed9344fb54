"""What the GP-based baselines share: task-parameter query points -> features -> GP.

``GPRTrajectoryDatabase`` (Table 3.4, (3.11)-(3.13)), ``DMPGPR`` (Table 2.1, (2.23)-(2.27))
and ``ParametricDMP`` (2.2.2) all map the query point ``q_m`` of each demonstration (its
frames, flattened by :func:`~.pgmm.task_parameter_vector`) to a parameter vector by one
Gaussian process (:class:`~.gpr.GaussianProcess`, SE kernel (2.27), marginal-likelihood
hyper-parameters). This module holds that pipeline once:

- :func:`query_points`: the query points of the demonstrations (``lengths`` given) or of
  new situations;
- :class:`QueryGPMixin`: the GP options (``features``, ``ard``, ``noise_std``,
  ``optimize_noise``, ``normalize_y``, ``gp_steps``), the fit (PCA-whitened or raw
  features, a constant query handled as one zero feature) and the prediction at one
  query (q,) or a batch (S, q).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from ..exceptions import NotFittedError
from .gpr import GaussianProcess
from ..core.validation import check_bool, check_choice, check_int, check_positive_float
from .pgmm import _Features, check_frames, task_parameter_vector

__all__ = ["query_points", "QueryGPMixin", "QUERY_GP_PARAMS", "check_query_gp_params"]

#: the GP options of the GP-based baselines (constructor arguments)
QUERY_GP_PARAMS = ("features", "ard", "noise_std", "optimize_noise", "normalize_y", "gp_steps")


def check_query_gp_params(params: dict) -> dict:
    """The :data:`QUERY_GP_PARAMS` among ``params``, validated (``ValueError`` naming the first bad one)."""
    out = {}
    out["features"] = check_choice(params["features"], "features", ("pca", "raw"))
    out["ard"] = check_bool(params["ard"], "ard")
    noise = params["noise_std"]
    out["noise_std"] = None if noise is None else check_positive_float(noise, "noise_std")
    out["optimize_noise"] = check_bool(params["optimize_noise"], "optimize_noise")
    out["normalize_y"] = check_bool(params["normalize_y"], "normalize_y")
    out["gp_steps"] = check_int(params["gp_steps"], "gp_steps", minimum=0)
    return out


def query_points(frames, n_frames: int, n_features: int, lengths: Sequence[int] | None, dtype,
                 any_batch: bool = False) -> Tensor:
    """Task-parameter vectors of the demonstrations (or of new situations).

    With ``lengths`` (fit): frames with batch ``(N,)`` (per datapoint: the first datapoint
    of each demonstration is used) or ``(M,)`` (one set per demonstration) -> Q (M, q).
    Without (reproduce): frames with batch ``()`` -> (q,), or ``(S,)`` -> (S, q) (one
    query per frame set; with ``any_batch`` any batch ``(...)`` -> (..., q)).
    ``q = P (D Dj + D)``.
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
    elif A.dim() > 4 and not any_batch:
        raise ValueError(f"frames: expected batch shape () or (S,) (one query per frame set), got {tuple(A.shape[:-3])}")
    return task_parameter_vector(A, b).to(dtype)


class QueryGPMixin:
    """GP from query points to parameter vectors, for an estimator with the constructor arguments
    :data:`QUERY_GP_PARAMS` (``features, ard, noise_std, optimize_noise, normalize_y, gp_steps``,
    checked by :func:`check_query_gp_params`). :meth:`_reset_query_gp` builds the unfitted state;
    after :meth:`_fit_query_gp`: ``queries (M, q)``, ``_feat``, ``_constant_query`` and ``gp``.
    """

    @property
    def _fitted(self) -> bool:
        """Fitted once the GP from the query points exists (set by :meth:`_fit_query_gp`)."""
        return self.gp is not None

    @_fitted.setter
    def _fitted(self, value) -> None:
        pass

    def _reset_query_gp(self) -> None:
        self.gp: GaussianProcess | None = None
        self._feat: _Features | None = None

    def _fit_query_gp(self, Q: Tensor, Y: Tensor, optimize: bool = True) -> GaussianProcess:
        """Q (M, q) query points, Y (M, O) targets: features, then the GP fit (2.24)/(3.11)
        (``optimize=False``: the GP keeps its initial hyper-parameters)."""
        M = Q.shape[0]
        with torch.no_grad():
            self.queries = Q
            self._feat = _Features(Q.shape[-1], dtype=Q.dtype, device=Q.device).fit(Q, self.features)
            F = self._feat(Q)
        self._constant_query = F.shape[-1] == 0
        if self._constant_query:  # every demonstration has the same task parameters
            F = torch.zeros(M, 1, dtype=Q.dtype, device=Q.device)
        self.gp = GaussianProcess(F.shape[-1], ard=self.ard, noise_std=self.noise_std,
                                  normalize_y=self.normalize_y, dtype=Q.dtype, device=Q.device)
        self.gp.fit(F, Y, steps=self.gp_steps, optimize=optimize and self.gp_steps > 0, optimize_noise=self.optimize_noise)
        return self.gp

    def _before_load(self, state_dict) -> None:
        """Rebuild what :meth:`_fit_query_gp` creates (the feature map and the GP) before loading."""
        c = state_dict.get("_feat.center")
        if self._feat is None and torch.is_tensor(c):
            self._feat = _Features(c.shape[-1], dtype=c.dtype, device=c.device)
        gp_state = state_dict.get("gp._extra_state")
        if self.gp is None and isinstance(gp_state, dict):
            self.gp = GaussianProcess._from_config(gp_state["config"], c.dtype if torch.is_tensor(c) else None)
        super()._before_load(state_dict)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """``nn.Module.load_state_dict``, then the constant-query flag restored from the feature map.

        Parameters
        ----------
        state_dict : dict
        strict : bool, default True
        assign : bool, default False
            As ``torch.nn.Module.load_state_dict``.

        Returns
        -------
        NamedTuple
            The missing and unexpected keys, as ``torch.nn.Module.load_state_dict``.
        """
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        if self._feat is not None:
            self._constant_query = self._feat.W.shape[-1] == 0
        return out

    def _check_gp_fitted(self) -> None:
        if self.gp is None:
            raise NotFittedError("frames: the model is not fitted; call fit first")

    def _gp_features(self, Q: Tensor) -> Tensor:
        """Q (..., q) -> GP inputs (..., r) (one zero column for a constant query)."""
        if self._constant_query:
            return torch.zeros(*Q.shape[:-1], 1, dtype=Q.dtype, device=Q.device)
        return self._feat(Q)

    def _gp_predict(self, F: Tensor, **options):
        """``gp.predict`` at F (S, r) or at one point F (r,) (outputs without the point dim)."""
        single = F.dim() == 1
        out = self.gp.predict(F.unsqueeze(0) if single else F, **options)
        if not single:
            return out
        return tuple(o.squeeze(0) for o in out) if isinstance(out, tuple) else out.squeeze(0)
