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
  state, so :meth:`rollout` accepts ``y0`` to override the regressed one).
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

from typing import Sequence

import torch
from torch import Tensor, nn

from ..dmp.model import DMP
from ._dmp_common import GPDMPBase

__all__ = ["DMPGPR"]


class DMPGPR(GPDMPBase):
    """DMP-GPR with a trajectory database (Ude et al. 2010; thesis 2.2.3, Table 2.1, (2.23)-(2.27)).

    After :meth:`fit`: ``database (M, n_theta)``, ``queries (M, q)``, ``gp``, ``dmps`` (the
    per-demonstration DMPs).

    Parameters
    ----------
    n_frames : int
        P, frames per situation.
    n_features : int
        D, columns of ``X``.
    n_basis : int, default 25
        N, RBF basis functions of each WLS DMP.
    alpha_z : float, default 25.0
    beta_z, alpha_x : float, optional
        DMP gains (5.1)-(5.2) (defaults of ``tg.DMP``).
    features : {"pca", "raw"}, default "pca"
        The query point ``q``: PCA-whitened or as it is (module docstring).
    ard : bool, default False
        One GP length-scale per input feature (2.27) (few demonstrations: False).
    noise_std : float, optional
        Initial GP noise std (in standardised output units when ``normalize_y``; None: 1e-2 of
        the signal std).
    optimize_noise : bool, default True
        Fit the noise by marginal likelihood too.
    normalize_y : bool, default True
        Scale each GP output by its std across demonstrations.
    gp_steps : int, default 100
        LBFGS iterations of the marginal-likelihood fit.
    time_dim : "auto", None or int, default "auto"
        A time column of ``X`` (not modelled, regenerated as ``t0 + k dt``): "auto" finds the
        first column that grows by exactly ``dt``; None: every column is modelled.
    dtype : torch.dtype, optional
    device : torch.device or str, optional

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    def __init__(self, n_frames: int, n_features: int, n_basis: int = 25, alpha_z: float = 25.0,
                 beta_z: float | None = None, alpha_x: float | None = None, features: str = "pca",
                 ard: bool = False, noise_std: float | None = None, optimize_noise: bool = True,
                 normalize_y: bool = True, gp_steps: int = 100, time_dim="auto",
                 dtype: torch.dtype | None = None, device=None) -> None:
        super().__init__()
        self._configure(locals())

    def _build(self, dtype, device) -> None:
        super()._build(dtype, device)
        fk = dict(dtype=dtype, device=device)
        self.register_buffer("database", torch.zeros(0, 0, **fk))
        self.register_buffer("queries", torch.zeros(0, 0, **fk))
        self.register_buffer("t0", torch.zeros((), **fk))
        self.dmps = nn.ModuleList()  # the per-demonstration DMPs, built at fit

    # ------------------------------------------------------------------ Theta <-> DMP
    @property
    def n_theta(self) -> int:
        """``1 + D + N D + 2 D``: tau, goal, weights, start, start velocity (D = DMP dims)."""
        D, N = self.n_dims, self.n_basis
        return 1 + D + N * D + 2 * D

    def pack(self, tau: Tensor, goal: Tensor, weights: Tensor, y0: Tensor, yd0: Tensor) -> Tensor:
        """``Theta = [tau, g, vec(w), y0, yd0]`` of the DMP parameters.

        Parameters
        ----------
        tau : Tensor (...)
        goal : Tensor (..., D)
        weights : Tensor (..., N, D)
        y0, yd0 : Tensor (..., D)

        Returns
        -------
        Tensor (..., n_theta)
        """
        return torch.cat([tau.unsqueeze(-1), goal, weights.flatten(-2), y0, yd0], -1)

    def unpack(self, theta: Tensor) -> dict:
        """The DMP parameters of ``Theta`` (inverse of :meth:`pack`).

        Parameters
        ----------
        theta : Tensor (..., n_theta)

        Returns
        -------
        dict
            ``tau (...)``, ``goal (..., D)``, ``weights (..., N, D)``, ``y0``, ``yd0 (..., D)``.
        """
        D, N = self.n_dims, self.n_basis
        i = 1 + D + N * D
        return dict(tau=theta[..., 0], goal=theta[..., 1:1 + D], weights=theta[..., 1 + D:i].unflatten(-1, (N, D)),
                    y0=theta[..., i:i + D], yd0=theta[..., i + D:i + 2 * D])

    # ------------------------------------------------------------------ fit
    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None, dt: float = None) -> "DMPGPR":
        """Table 2.1, steps 1-2: one WLS DMP (5.1)-(5.6) per demonstration, then the GP (2.23)-(2.27)
        from query points to DMP parameters.

        Parameters
        ----------
        X : Tensor (N, D)
            Stacked demonstrations.
        frames : Frames
            Leading dims (N,) or (M,); the query point of a demonstration is taken at its first datapoint.
        lengths : sequence of int (M,)
            Demonstration lengths, M >= 2, each >= 3.
        dt : float
            Sampling step (required, > 0).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``dt``, ``X``, ``lengths`` (fewer than two demonstrations) or ``frames``.
        """
        demos, lens, dt, Q = self._start_fit(X, frames, lengths, dt, "DMP-GPR")
        dmps, thetas = [], []
        for d in demos:  # one WLS DMP per demonstration (a loop over demonstrations)
            dmp = DMP(self.n_dims, self.n_basis, forcing="wls", **self.dmp_options, dtype=d.dtype,
                      device=d.device).fit(self._dmp_columns(d), dt=dt)
            dmps.append(dmp)
            thetas.append(self.pack(dmp.tau, dmp.goal, dmp.forcing_weights.detach(), dmp.y0, dmp.yd0))
        self.dmps = nn.ModuleList(dmps)
        theta = torch.stack(thetas)
        with torch.no_grad():
            self.database = theta
        self._fit_query_gp(Q, theta)
        self.dt_ = dt
        return self

    # ------------------------------------------------------------------ reproduction
    def predict_parameters(self, frames, return_cov: bool = False):
        """The DMP parameters at the frames' query point(s): the GP posterior mean (2.25) [and the
        diagonal of (2.26)].

        Parameters
        ----------
        frames : Frames
            Leading dims () or (S,).
        return_cov : bool, default False
            Also the predictive variance in standardised output units (the diagonal: the GP's
            outputs are independent).

        Returns
        -------
        dict
            As :meth:`unpack`, leading dims () or (S,).
        Tensor
            Only with ``return_cov``: the variance.
        """
        theta, var = self._gp_predict(self._query_features(frames), full_cov=False)
        params = self.unpack(theta)
        return (params, var) if return_cov else params

    def rollout(self, frames, n_steps: int, dt: float = None, y0: Tensor | None = None,
                  return_derivatives: bool = False):
        """Table 2.1, step 3: the DMP of the regressed parameters rolled out (5.1).

        Parameters
        ----------
        frames : Frames
            Leading dims () (one query) or (S,) (one per frame set; for moving frames pass the set at
            the start).
        n_steps : int
            Positive.
        dt : float, optional
            Step (default the demonstrations').
        y0 : Tensor (..., D_dmp), optional
            Overrides the regressed start (e.g. the robot's current position).
        return_derivatives : bool, default False
            Also velocities and accelerations.

        Returns
        -------
        Tensor (n_steps, D) or (S, n_steps, D)
            Positions (the time column put back); with ``return_derivatives`` the tuple
            ``(y, yd, ydd)``.

        Raises
        ------
        NotFittedError
            Before ``fit``.
        ValueError
            Naming ``n_steps``, ``dt`` or ``y0``.
        """
        n_steps, dt = self._reproduce_args(n_steps, dt)
        return self._rollout(self.predict_parameters(frames), y0, n_steps, dt, return_derivatives)

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        return (f"n_frames={self.n_frames}, n_features={self.n_features}, n_basis={self.n_basis}, "
                f"features={self.features!r}, time_dim={self.time_dim!r}")
