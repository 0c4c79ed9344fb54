"""GPR with a trajectory-models database (thesis 3.2, Table 3.4, (3.11)-(3.13)).

Model fitting: one GMM per demonstration ``m``, ``theta_m = {pi_{i,m}, mu_{i,m}, Sigma_{i,m}}``,
all initialised by equal time slices (k-bins), so that component ``i`` of every
demonstration covers the same phase of the movement ("corresponding components"); the
query point ``q_m`` is the task-parameter vector of the demonstration (its frames,
constant along it, concatenated). A Gaussian process with a squared-exponential kernel
maps ``q`` to ``theta`` (3.11). Its hyper-parameters either maximise the marginal likelihood
(``hyperparameters="marginal_likelihood"``, the default) or are chosen, as the thesis did, "for
the specific extrapolation requirements of the experiment" (p. 33):
``hyperparameters="leave_one_out"`` scores every (length-scale, noise) pair of a grid by
leave-one-situation-out over the demonstrations (the GP fitted on the others predicts the
left-out situation's GMM; GMR from it reproduces that demonstration, inputs ``loo_input_dims``;
criterion: the RMS error of the outputs, averaged over the folds) and keeps the argmin
(``loo_criterion_`` holds the grid's scores, ``loo_selected_`` the pair).

Reproduction: the GP's posterior mean at the new query ``Q_d`` gives the GMM (3.12)
(its covariance (3.13) is available from ``predict_parameters``), and GMR on that GMM
retrieves the output at every step.

Parameterisation of ``theta`` (so that any regressed value is a valid GMM): centred
log-priors (``softmax`` maps back), means, and the log-Cholesky factor of each covariance
(strictly-lower entries and log-diagonal, ``gaussian.unconstrained_from_cholesky``), so a
predicted covariance is always symmetric positive definite.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..core.estimator import Estimator
from ..mixtures.base import data_range
from ..mixtures.em import MAX_ITER, N_ITER_NO_CHANGE, check_em_params
from ._query_gp import QueryGPMixin, check_query_gp_params, query_points
from .gpr import GaussianProcess
from ..core.validation import as_tensor, check_data, check_lengths, check_positive_ints
from ..mixtures.gmm import GMM
from ..mixtures.gmr import check_covariance, check_extrapolation, regress as gmr_regress

#: the EM hyperparameters of the per-demonstration GMMs (always initialised by k-bins)
GMM_PARAMS = ("max_iter", "tol", "reg_covar", "n_iter_no_change", "keep", "progress")

__all__ = ["GPRTrajectoryDatabase"]


class GPRTrajectoryDatabase(QueryGPMixin, Estimator, nn.Module):
    """GPR with a trajectory-models database (thesis 3.2, Table 3.4, (3.11)-(3.13)).

    After ``fit``: ``database`` (M, n_theta) GMM parameters of the demonstrations, ``queries``
    (M, q), ``gp`` (the fitted ``GaussianProcess``), ``gmms`` (the per-demo GMMs).

    Parameters
    ----------
    n_components : int
        K of every per-demonstration GMM.
    n_frames : int
        P.
    n_features : int
        D.
    features : {"pca", "raw"}, default "pca"
        GP inputs: the whitened principal components of the training query points, or the
        concatenated frames as they are.
    ard : bool, default False
        One length-scale per input.
    noise_std : float, optional
        Initial GP noise (None: from the data).
    optimize_noise : bool, default True
    normalize_y : bool, default True
        Standardise each GMM parameter before the GP (priors, positions and log-variances live on
        different scales).
    gp_steps : int, default 100
        LBFGS iterations for the marginal likelihood.
    hyperparameters : {"marginal_likelihood", "leave_one_out"}, default "marginal_likelihood"
        Module docstring.
    loo_input_dims : sequence of int, default (0,)
        The GMR inputs of the leave-one-out criterion.
    loo_lengthscales : sequence of float, optional
        Default 17 log-spaced values from 0.1 to 1000 times the GP inputs' mean spread.
    loo_noise_ratios : sequence of float, default (1e-3, 1e-2, 0.1, 0.3, 1.0)
        The noise std over the signal std.
    max_iter, tol, reg_covar, n_iter_no_change, keep, progress
        The EM hyperparameters of the per-demonstration GMMs (always initialised by k-bins), as
        :class:`torch_tpgmm.GMM`.
    dtype : torch.dtype, optional
    device : torch.device or str, optional

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    _structural_params = ("n_components", "n_frames", "n_features")
    _free_shape_keys = ("database", "queries", "W")
    _fitted_attrs = ("data_range_",)

    def __init__(self, n_components: int, n_frames: int, n_features: int, features: str = "pca",
                 ard: bool = False, noise_std: float | None = None, optimize_noise: bool = True,
                 normalize_y: bool = True, gp_steps: int = 100, hyperparameters: str = "marginal_likelihood",
                 loo_input_dims: Sequence[int] = (0,), loo_lengthscales: Sequence[float] | None = None,
                 loo_noise_ratios: Sequence[float] = (1e-3, 1e-2, 0.1, 0.3, 1.0), max_iter: int = MAX_ITER,
                 tol: float = 1e-6, reg_covar: float = 1e-6, n_iter_no_change: int = N_ITER_NO_CHANGE,
                 keep: str = "best", progress: bool = False, dtype: torch.dtype | None = None, device=None) -> None:
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params.update(check_positive_ints(params, ("n_components", "n_frames", "n_features")))
        params.update(check_query_gp_params(params))
        params.update(check_em_params({k: params[k] for k in GMM_PARAMS}))
        if params["hyperparameters"] not in ("marginal_likelihood", "leave_one_out"):
            raise ValueError("hyperparameters: expected 'marginal_likelihood' or 'leave_one_out', "
                             f"got {params['hyperparameters']!r}")
        D = params["n_features"]
        try:
            dims = [int(d) for d in params["loo_input_dims"]]
        except (TypeError, ValueError):
            dims = []
        if not dims or len(set(dims)) != len(dims) or not all(0 <= d < D for d in dims) or len(dims) >= D:
            raise ValueError(f"loo_input_dims: expected distinct dimensions in [0, {D}) leaving an "
                             f"output, got {params['loo_input_dims']!r}")
        params["loo_input_dims"] = tuple(dims)
        for name in ("loo_lengthscales", "loo_noise_ratios"):
            v = params[name]
            if v is not None:
                v = tuple(float(x) for x in v)
                if not v or not all(x > 0 and x == x and x != float("inf") for x in v):
                    raise ValueError(f"{name}: expected a non-empty sequence of positive finite numbers, got {v!r}")
            params[name] = v
        return params

    def _build(self, dtype, device) -> None:
        fk = dict(dtype=dtype, device=device)
        self._reset_query_gp()
        self.loo_criterion_: Tensor | None = None
        self.loo_selected_: tuple | None = None
        self.register_buffer("database", torch.zeros(0, self.n_theta, **fk))
        self.register_buffer("queries", torch.zeros(0, 0, **fk))
        self.gmms = nn.ModuleList()

    @property
    def n_theta(self) -> int:
        """Length of a GMM's parameter vector: ``K (1 + D + D (D + 1) / 2)``."""
        K, D = self.n_components, self.n_features
        return K * (1 + D + D * (D + 1) // 2)

    @property
    def dtype(self):
        """The dtype of the database."""
        return self.database.dtype

    # ------------------------------------------------------------------ theta <-> GMM
    def _tril_index(self, device=None):
        D = self.n_features
        return torch.tril_indices(D, D, device=device)

    def pack(self, log_weights: Tensor, means: Tensor, scale_tril: Tensor) -> Tensor:
        """A GMM as the parameter vector ``theta`` (centred log-priors, means, log-Cholesky entries).

        Parameters
        ----------
        log_weights : Tensor (..., K)
        means : Tensor (..., K, D)
        scale_tril : Tensor (..., K, D, D)

        Returns
        -------
        Tensor (..., n_theta)
        """
        lw = log_weights - log_weights.mean(-1, keepdim=True)
        raw = G.unconstrained_from_cholesky(scale_tril)
        r, c = self._tril_index(raw.device)
        return torch.cat([lw, means.flatten(-2), raw[..., r, c].flatten(-2)], -1)

    def unpack(self, theta: Tensor):
        """The GMM of a parameter vector (inverse of :meth:`pack`; any value gives a valid GMM).

        Parameters
        ----------
        theta : Tensor (..., n_theta)

        Returns
        -------
        weights : Tensor (..., K)
        means : Tensor (..., K, D)
        covariances : Tensor (..., K, D, D)
            Symmetric positive definite.
        """
        K, D = self.n_components, self.n_features
        lw = theta[..., :K]
        mu = theta[..., K:K + K * D].unflatten(-1, (K, D))
        tri = theta[..., K + K * D:].unflatten(-1, (K, D * (D + 1) // 2))
        raw = theta.new_zeros(*theta.shape[:-1], K, D, D)
        r, c = self._tril_index(theta.device)
        raw[..., r, c] = tri
        L = G.cholesky_from_unconstrained(raw)
        return torch.softmax(lw, -1), mu, L @ L.transpose(-1, -2)

    # ------------------------------------------------------------------ fit
    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None) -> "GPRTrajectoryDatabase":
        """Table 3.4, model fitting: one k-bins GMM per demonstration, then the GP (3.11) from query
        points to GMM parameters.

        Parameters
        ----------
        X : Tensor (N, D)
        frames : Frames
            Leading dims (N,) (the frames at each demonstration's first datapoint are its query
            point) or (M,) (one frame set per demonstration).
        lengths : sequence of int (M,)
            Demonstration lengths: M >= 2 (>= 3 for leave-one-out), each >= K.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X``, ``lengths``, ``frames`` or ``features`` (a leave-one-out criterion that
            cannot choose).
        """
        X = check_data(X, self.n_features)
        N, K, D = X.shape[0], self.n_components, self.n_features
        lens = check_lengths(lengths, N)
        M = len(lens)
        if M < 2:
            raise ValueError("lengths: GPR over a database needs at least two demonstrations")
        if min(lens) < K:
            raise ValueError(f"lengths: every demonstration needs at least n_components={K} points, got {min(lens)}")
        Q = query_points(frames, self.n_frames, self.n_features, lens, X.dtype)  # (M, q)
        opts = dict(init="kbins", **{k: getattr(self, k) for k in GMM_PARAMS}, dtype=X.dtype, device=X.device)
        if len(set(lens)) == 1:
            gmm = GMM(K, D, batch_shape=(M,), **opts).fit(X.reshape(M, lens[0], D))
            lw, mu, L = gmm.log_weights, gmm.means, gmm.scale_tril
            gmms = [gmm]
        else:
            gmms = [GMM(K, D, **opts).fit(Xm) for Xm in torch.split(X, lens)]  # a loop over demonstrations
            lw = torch.stack([g.log_weights for g in gmms])
            mu = torch.stack([g.means for g in gmms])
            L = torch.stack([g.scale_tril for g in gmms])
        if X.dtype != self.dtype or X.device != self.database.device:  # the GMMs are fitted: the model follows X
            self.to(dtype=X.dtype, device=X.device)
        self.gmms = nn.ModuleList(gmms)
        with torch.no_grad():
            theta = self.pack(lw.detach(), mu.detach(), L.detach())
            self.database = theta
        if self.hyperparameters == "marginal_likelihood":
            self._fit_query_gp(Q, theta)
        else:
            self._fit_leave_one_out(Q, theta, list(torch.split(X, lens)))
        self.data_range_ = data_range(X)
        return self

    def _fit_leave_one_out(self, Q: Tensor, theta: Tensor, demos: list) -> None:
        """Hyper-parameters by leave-one-situation-out (module docstring): Q (M, q), theta
        (M, n_theta), demos the M demonstrations (T_m, D). Sets ``loo_criterion_``
        (n_lengthscales, n_noise_ratios), ``loo_selected_`` (lengthscale, noise ratio) and the GP
        on all M with the selected pair (noise = ratio x the GP's signal std)."""

        M = Q.shape[0]
        if M < 3:
            raise ValueError("lengths: leave-one-out hyper-parameters need at least 3 demonstrations")
        self._fit_query_gp(Q, theta, optimize=False)            # features of all M queries, GP at its initial values
        if self._constant_query:
            raise ValueError("frames: every demonstration has the same task parameters; leave-one-out cannot "
                             "choose hyper-parameters (use hyperparameters='marginal_likelihood')")
        F = self._feat(Q).detach()
        ins = list(self.loo_input_dims)
        outs = [d for d in range(self.n_features) if d not in ins]
        scale = float(F.std(0, correction=0).mean())
        scale = scale if scale > 0 else 1.0
        lss = self.loo_lengthscales or tuple(scale * 10 ** (k / 4 - 1) for k in range(17))   # 0.1 .. 1000 x the spread
        rhos = self.loo_noise_ratios
        crit = torch.zeros(len(lss), len(rhos), dtype=theta.dtype)
        for a, ls in enumerate(lss):
            for c, rho in enumerate(rhos):
                err = []
                for m in range(M):
                    keep = [k for k in range(M) if k != m]
                    try:
                        gp = GaussianProcess(F.shape[-1], ard=self.ard, normalize_y=self.normalize_y, dtype=theta.dtype,
                                             device=theta.device).fit(F[keep], theta[keep], optimize=False)
                        gp.set_hyperparameters(lengthscale=ls,
                                               noise_std=gp.min_noise_std + rho * float(gp.signal_std.detach()))
                        with torch.no_grad():
                            w, mu, cov = self.unpack(gp.predict(F[m:m + 1], return_cov=False)[0])
                            Xm = demos[m]
                            mean, _ = gmr_regress(w, mu, cov, Xm[:, ins], ins, outs)
                        err.append(float((mean - Xm[:, outs]).pow(2).sum(-1).mean().sqrt()))
                    except ValueError:          # an ill-conditioned kernel matrix: this pair is not scored
                        err.append(float("nan"))
                crit[a, c] = sum(err) / M
        if not bool(torch.isfinite(crit).any()):
            raise ValueError("X: the leave-one-out criterion is not finite for any hyper-parameter pair")
        fin = crit[torch.isfinite(crit)]
        if float(fin.max() - fin.min()) <= 1e-9 * float(fin.abs().max()):
            raise ValueError("features: the leave-one-out criterion does not depend on the hyper-parameters (each "
                             "left-out query is equidistant from the others: PCA-whitened features of M = rank + 1 "
                             "demonstrations form a regular simplex); use features='raw'")
        k = int(torch.nan_to_num(crit, nan=float("inf")).argmin())
        a, c = divmod(k, len(rhos))
        self.loo_criterion_, self.loo_selected_ = crit, (float(lss[a]), float(rhos[c]))
        self.loo_grid_ = (tuple(lss), tuple(rhos))
        self.gp.set_hyperparameters(lengthscale=lss[a],
                                    noise_std=self.gp.min_noise_std + rhos[c] * float(self.gp.signal_std.detach()))

    # ------------------------------------------------------------------ prediction
    def predict_parameters(self, frames, return_cov: bool = False):
        """The GMM parameters for new task parameters (3.12) [and their variance (3.13)].

        Parameters
        ----------
        frames : Frames
            Any leading dims (...), one query per frame set.
        return_cov : bool, default False
            Also the GP's posterior variance at each query, in units of the standardised outputs
            (``gp.output_std ** 2`` scales it per parameter).

        Returns
        -------
        theta : Tensor (..., n_theta)
        var : Tensor (...)
            Only with ``return_cov``.

        Raises
        ------
        NotFittedError
            Before ``fit``.
        """
        self._check_gp_fitted()
        F = self._gp_features(query_points(frames, self.n_frames, self.n_features, None, self.dtype, any_batch=True))
        with torch.no_grad():
            theta, var = self._gp_predict(F, full_cov=False)
        return (theta, var) if return_cov else theta

    def predict_gmm(self, frames):
        """The GMM for new task parameters (3.12), unpacked.

        Parameters
        ----------
        frames : Frames
            Any leading dims (...).

        Returns
        -------
        weights : Tensor (..., K)
        means : Tensor (..., K, D)
        covariances : Tensor (..., K, D, D)
        """
        return self.unpack(self.predict_parameters(frames))

    def regress(self, x_in: Tensor, frames, input_dims, output_dims, *, covariance: str = "moment_matching",
                return_weights: bool = False):
        """Table 3.4, reproduction: GMR (3.9) on the GMM predicted by (3.12).

        A query outside the training range warns (:class:`~torch_tpgmm.exceptions.ExtrapolationWarning`).

        Parameters
        ----------
        x_in : Tensor (T, Di)
        frames : Frames
            Leading dims () (one query point) or (T,) (a GMM per step).
        input_dims, output_dims : sequence of int
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
            The output covariance estimator.
        return_weights : bool, default False

        Returns
        -------
        mean : Tensor (T, Do)
        covariance : Tensor (T, Do, Do)
        h : Tensor (T, K)
            Only with ``return_weights``.

        Raises
        ------
        ValueError
            Naming ``x_in``, ``covariance`` or the dims.
        """
        check_covariance(covariance)  # every argument checked before the extrapolation warning
        x_in = as_tensor(x_in, "x_in")
        if x_in.is_floating_point() and x_in.dim() >= 1:
            check_extrapolation(x_in, getattr(self, "data_range_", None),
                                G.split_dims(input_dims, output_dims, self.n_features)[0],
                                "GPRTrajectoryDatabase.regress")
        w, mu, cov = self.predict_gmm(frames)
        return gmr_regress(w, mu, cov, x_in.to(self.dtype), input_dims, output_dims,
                           covariance=covariance, return_weights=return_weights)

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        return (f"n_components={self.n_components}, n_frames={self.n_frames}, n_features={self.n_features}, "
                f"features={self.features!r}, ard={self.ard}")
