"""DMP-GPR with a trajectory database (Ude et al. 2010, Forte et al. 2012; thesis 2.2.3, Table 2.1, (2.23)-(2.27)).

Model fitting (Table 2.1, step 2): one WLS DMP (5.1)-(5.6) per demonstration ``m``,
``Theta_m = {w_m, g_m, tau_m}``, associated with the demonstration's query point ``q_m``
(its task parameters); then a Gaussian process with the squared-exponential kernel
(2.27) from ``q`` to ``Theta`` (2.23)-(2.24), hyper-parameters ``sigma_f, l, sigma_n`` by
maximising the marginal likelihood, and ``[K(Q, Q) + sigma_n^2 I]^{-1} Theta`` precomputed.

Reproduction (step 3): the posterior mean (2.25) at the new query point gives the DMP's
parameters; the DMP is rolled out (batched, loop-free, :class:`torch_tpgmm.DMP`).

Stated choices:

- **Query point** ``q``: the frames at the demonstration's first datapoint, flattened as
  ``[vec(A_1), b_1, ..., vec(A_P), b_P]`` (:func:`._dmp_common.query_points`), then (with
  ``features="pca"``, default) centred and whitened on its principal directions (the
  constant entries, e.g. the time block of ``A = blockdiag(1, R)``, drop out), as in
  ``GPRTrajectoryDatabase``. ``features="raw"`` uses ``q`` as it is.
- ``Theta_m = [tau_m, g_m, vec(w_m), y0_m, yd0_m]``: the paper's ``[tau, g, w]`` plus the
  start position and velocity (a rollout needs a start; on a robot it is the current
  state, so :meth:`reproduce` accepts ``y0`` to override the regressed one).
- One GP (one kernel) for all outputs; ``normalize_y=True`` (default) scales each
  output by its std across demonstrations, since ``tau``, positions and weights live
  on very different scales.
- ``time_dim``: one column of ``X`` may be time stamps (PbDlib's data have them); it is
  not modelled by the DMP (a ramp that ends at full speed is outside a discrete DMP's
  range) and is returned as ``t0 + k dt`` (``t0`` the mean start time of the
  demonstrations). ``"auto"`` (default): the first column that grows by exactly ``dt``
  at every sample of every demonstration; ``None``: every column is modelled.
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from ..dmp import DMP
from ._dmp_common import (check_dt, check_time_dim, detect_time_dim, insert_time, query_points, rollout_with,
                          split_demos)
from .gpr import GaussianProcess
from .pgmm import _check_int, _Features

__all__ = ["DMPGPR"]


class DMPGPR(nn.Module):
    """``DMPGPR(n_frames, n_features, n_basis=15, ...)``: Table 2.1.

    Args:
        n_frames: P, frames per situation. n_features: D, columns of ``X``.
        n_basis: N, RBF basis functions of each WLS DMP.
        alpha_z, beta_z, alpha_x: DMP gains (5.1)-(5.2) (defaults of ``tg.DMP``).
        features: "pca" (default) or "raw" (see module docstring).
        ard: one GP length-scale per input feature (2.27); default False (few demonstrations).
        noise_std: initial GP noise std (in standardised output units when
            ``normalize_y``; None: 1e-2 of the signal std). optimize_noise: fit it by
            marginal likelihood too (default True).
        gp_steps: LBFGS iterations of the marginal-likelihood fit.
        time_dim: "auto" (default), None or the index of a time column of ``X`` (not
            modelled, regenerated; see the module docstring).

    After :meth:`fit`: ``database (M, n_theta)``, ``queries (M, q)``, ``gp``, ``dmps`` (the
    per-demonstration DMPs).
    """

    def __init__(self, n_frames: int, n_features: int, n_basis: int = 25, alpha_z: float = 25.0,
                 beta_z: Optional[float] = None, alpha_x: Optional[float] = None, features: str = "pca",
                 ard: bool = False, noise_std: Optional[float] = None, optimize_noise: bool = True,
                 normalize_y: bool = True, gp_steps: int = 100, time_dim="auto",
                 dtype: Optional[torch.dtype] = None, device=None) -> None:
        super().__init__()
        self.n_frames = _check_int(n_frames, "n_frames")
        self.n_features = _check_int(n_features, "n_features")
        self.n_basis = _check_int(n_basis, "n_basis")
        if features not in ("pca", "raw"):
            raise ValueError(f"features: expected 'pca' or 'raw', got {features!r}")
        if noise_std is not None and not (noise_std > 0):
            raise ValueError(f"noise_std: must be positive, got {noise_std!r}")
        self.time_dim_option = check_time_dim(time_dim, n_features)
        self.time_dim = None
        self.features, self.ard, self.noise_std = features, bool(ard), noise_std
        self.optimize_noise, self.normalize_y = bool(optimize_noise), bool(normalize_y)
        self.gp_steps = _check_int(gp_steps, "gp_steps", minimum=0)
        self.dmp_options = dict(alpha_z=alpha_z, beta_z=beta_z, alpha_x=alpha_x)
        self.n_dims = self.n_features
        fk = dict(dtype=dtype or torch.get_default_dtype(), device=device)
        self.dmp = None  # template DMP (basis and gains), built at fit
        self.register_buffer("database", torch.zeros(0, 0, **fk))
        self.register_buffer("queries", torch.zeros(0, 0, **fk))
        self.register_buffer("t0", torch.zeros((), **fk))
        self.gp: Optional[GaussianProcess] = None
        self._feat: Optional[_Features] = None

    # ------------------------------------------------------------------ Theta <-> DMP
    @property
    def n_theta(self) -> int:
        """``1 + D + N D + 2 D``: tau, goal, weights, start, start velocity (D = DMP dims)."""
        D, N = self.n_dims, self.n_basis
        return 1 + D + N * D + 2 * D

    @property
    def dtype(self):
        return self.database.dtype

    def pack(self, tau: Tensor, goal: Tensor, weights: Tensor, y0: Tensor, yd0: Tensor) -> Tensor:
        """(...), (..., D), (..., N, D), (..., D), (..., D) -> Theta (..., n_theta)."""
        return torch.cat([tau.unsqueeze(-1), goal, weights.flatten(-2), y0, yd0], -1)

    def unpack(self, theta: Tensor) -> dict:
        """Theta (..., n_theta) -> dict(tau (...), goal, weights (..., N, D), y0, yd0)."""
        D, N = self.n_dims, self.n_basis
        i = 1 + D + N * D
        return dict(tau=theta[..., 0], goal=theta[..., 1:1 + D], weights=theta[..., 1 + D:i].unflatten(-1, (N, D)),
                    y0=theta[..., i:i + D], yd0=theta[..., i + D:i + 2 * D])

    def _dmp_columns(self, X: Tensor) -> Tensor:
        if self.time_dim is None:
            return X
        keep = [d for d in range(self.n_features) if d != self.time_dim]
        return X[..., keep]

    # ------------------------------------------------------------------ fit
    def fit(self, X: Tensor, frames, lengths: Optional[Sequence[int]] = None, dt: float = None) -> "DMPGPR":
        """Table 2.1, steps 1-2. X (N, D) stacked demonstrations with ``lengths`` (M,),
        frames with batch (N,) or (M,), dt the sampling step. Needs M >= 2."""
        if dt is None:
            raise ValueError("dt: the sampling step is required")
        dt = check_dt(dt)
        if torch.is_tensor(X) and X.is_floating_point() and (X.dtype != self.dtype or X.device != self.database.device):
            self.to(dtype=X.dtype, device=X.device)
        demos, lens = split_demos(X, self.n_features, lengths)
        self.time_dim = detect_time_dim(demos, dt) if self.time_dim_option == "auto" else self.time_dim_option
        self.n_dims = self.n_features - (self.time_dim is not None)
        # template DMP: basis and gains; its weights are replaced at every rollout
        self.dmp = DMP(self.n_dims, self.n_basis, forcing="wls", **self.dmp_options, dtype=X.dtype, device=X.device)
        M = len(demos)
        if M < 2:
            raise ValueError("lengths: DMP-GPR needs at least two demonstrations")
        Q = query_points(frames, self.n_frames, self.n_features, lens, X.dtype)
        dmps, thetas = [], []
        for d in demos:  # one WLS DMP per demonstration (a loop over demonstrations)
            dmp = DMP(self.n_dims, self.n_basis, forcing="wls", **self.dmp_options, dtype=X.dtype,
                      device=X.device).fit(self._dmp_columns(d), dt)
            dmps.append(dmp)
            thetas.append(self.pack(dmp.tau, dmp.goal, dmp.weights.detach(), dmp.y0, dmp.yd0))
        self.dmps = nn.ModuleList(dmps)
        if self.time_dim is not None:
            self.t0 = torch.stack([d[0, self.time_dim] for d in demos]).mean()
        theta = torch.stack(thetas)
        with torch.no_grad():
            self.database, self.queries = theta, Q
            self._feat = _Features(Q.shape[-1], dtype=X.dtype, device=X.device).fit(Q, self.features)
            F = self._feat(Q)
        self._constant_query = F.shape[-1] == 0
        if self._constant_query:  # every demonstration has the same task parameters
            F = torch.zeros(M, 1, dtype=X.dtype, device=X.device)
        self.gp = GaussianProcess(F.shape[-1], ard=self.ard, noise_std=self.noise_std,
                                  normalize_y=self.normalize_y, dtype=X.dtype, device=X.device)
        self.gp.fit(F, theta, steps=self.gp_steps, optimize=self.gp_steps > 0, optimize_noise=self.optimize_noise)
        self.dt_ = dt
        return self

    # ------------------------------------------------------------------ reproduction
    def _features(self, frames) -> Tensor:
        if self.gp is None:
            raise ValueError("frames: the model is not fitted; call fit first")
        Q = query_points(frames, self.n_frames, self.n_features, None, self.dtype)
        if self._constant_query:
            return torch.zeros(*Q.shape[:-1], 1, dtype=Q.dtype, device=Q.device)
        return self._feat(Q)

    def predict_parameters(self, frames, return_var: bool = False):
        """(2.25) [and the diagonal of (2.26)]: frames with batch () or (S,) ->
        dict of DMP parameters (leading dims () or (S,)) [, predictive variance (...) in
        standardised output units]."""
        F = self._features(frames)
        Fq = F.unsqueeze(0) if F.dim() == 1 else F
        theta, var = self.gp.predict(Fq, full_cov=False)
        if F.dim() == 1:
            theta, var = theta.squeeze(0), var.squeeze(0)
        params = self.unpack(theta)
        return (params, var) if return_var else params

    def reproduce(self, frames, n_steps: int, dt: float = None, y0: Optional[Tensor] = None,
                  return_derivatives: bool = False):
        """Table 2.1, step 3: the DMP of the regressed parameters rolled out for ``n_steps``.

        frames with batch () -> (n_steps, D); batch (S,) -> (S, n_steps, D) (one query per
        frame set; for moving frames pass the set at the start). ``y0`` (..., D_dmp)
        overrides the regressed start (e.g. the robot's current position).
        ``return_derivatives``: also velocities and accelerations.
        """
        from .._validation import check_positive_int

        n_steps = check_positive_int(n_steps, "n_steps")
        dt = check_dt(self.dt_ if dt is None and self.gp is not None else dt)
        p = self.predict_parameters(frames)
        if y0 is not None:
            y0 = torch.as_tensor(y0, dtype=self.dtype, device=self.database.device)
            if y0.shape[-1:] != (self.n_dims,) or not bool(torch.isfinite(y0).all()):
                raise ValueError(f"y0: expected a finite tensor (..., {self.n_dims})")
            p["y0"] = y0
        y, yd, ydd = rollout_with(self.dmp, p["weights"], p["y0"], p["yd0"], p["goal"], p["tau"], n_steps, dt)
        y, yd, ydd = (insert_time(v, self.time_dim, self.t0, dt, k) for k, v in enumerate((y, yd, ydd)))
        return (y, yd, ydd) if return_derivatives else y

    def extra_repr(self) -> str:
        return (f"n_frames={self.n_frames}, n_features={self.n_features}, n_basis={self.n_basis}, "
                f"features={self.features!r}, time_dim={self.time_dim}")
