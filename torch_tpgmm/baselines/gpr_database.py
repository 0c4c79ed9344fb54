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
from ..mixtures.em import MAX_ITER
from ..core.persistence import PersistentModel
from ._query_gp import QueryGPMixin, query_points
from .gpr import GaussianProcess
from ..core.validation import as_tensor, check_data, check_int, check_lengths
from ..mixtures.gmm import GMM
from ..mixtures.gmr import regress as gmr_regress

__all__ = ["GPRTrajectoryDatabase"]


class GPRTrajectoryDatabase(QueryGPMixin, PersistentModel, nn.Module):
    """``GPRTrajectoryDatabase(n_components, n_frames, n_features, features="pca", ard=False, ...)``.

    Options: ``features`` ("pca": GP inputs are the whitened principal components of the
    training query points; "raw": the concatenated frames as they are), ``ard`` (one
    length-scale per input), ``noise_std`` (initial GP noise; ``None`` = from the data),
    ``optimize_noise``, ``normalize_y`` (standardise each GMM parameter before the GP,
    default True: priors, positions and log-variances live on different scales),
    ``gp_steps`` (LBFGS iterations for the marginal likelihood), ``hyperparameters``
    ("marginal_likelihood" or "leave_one_out", module docstring) with ``loo_input_dims``
    (the GMR inputs of the criterion, default time ``(0,)``), ``loo_lengthscales`` (default 13
    values from 0.1 to 100 times the GP inputs' mean spread, log-spaced) and ``loo_noise_ratios``
    (the noise std over the signal std).

    After ``fit``: ``database`` (M, n_theta) GMM parameters of the demonstrations,
    ``queries`` (M, q), ``gp`` (the fitted ``GaussianProcess``), ``gmms`` (the per-demo GMM).
    """

    _config_keys = ("n_components", "n_frames", "n_features", "features", "ard", "noise_std", "optimize_noise",
                    "normalize_y", "gp_steps", "hyperparameters", "loo_input_dims", "loo_lengthscales",
                    "loo_noise_ratios")
    _free_shape_keys = ("database", "queries", "W")

    @property
    def _fitted(self) -> bool:  # fitted once the GP over the database exists
        return self.gp is not None

    @_fitted.setter
    def _fitted(self, value) -> None:
        pass

    def __init__(self, n_components: int, n_frames: int, n_features: int, features: str = "pca",
                 ard: bool = False, noise_std: float | None = None, optimize_noise: bool = True,
                 normalize_y: bool = True, gp_steps: int = 100, hyperparameters: str = "marginal_likelihood",
                 loo_input_dims: Sequence[int] = (0,), loo_lengthscales: Sequence[float] | None = None,
                 loo_noise_ratios: Sequence[float] = (1e-3, 1e-2, 0.1, 0.3, 1.0),
                 dtype: torch.dtype | None = None, device=None) -> None:
        super().__init__()
        self.n_components = check_int(n_components, "n_components")
        self.n_frames = check_int(n_frames, "n_frames")
        self.n_features = check_int(n_features, "n_features")
        if hyperparameters not in ("marginal_likelihood", "leave_one_out"):
            raise ValueError(f"hyperparameters: expected 'marginal_likelihood' or 'leave_one_out', got {hyperparameters!r}")
        self.hyperparameters = hyperparameters
        dims = [int(d) for d in loo_input_dims]
        if not dims or len(set(dims)) != len(dims) or not all(0 <= d < self.n_features for d in dims) \
                or len(dims) >= self.n_features:
            raise ValueError(f"loo_input_dims: expected distinct dimensions in [0, {self.n_features}) leaving an "
                             f"output, got {loo_input_dims!r}")
        self.loo_input_dims = tuple(dims)
        grids = {}
        for name, v in (("loo_lengthscales", loo_lengthscales), ("loo_noise_ratios", loo_noise_ratios)):
            if v is not None:
                v = tuple(float(x) for x in v)
                if not v or not all(x > 0 and x == x and x != float("inf") for x in v):
                    raise ValueError(f"{name}: expected a non-empty sequence of positive finite numbers, got {v!r}")
            grids[name] = v
        self.loo_lengthscales, self.loo_noise_ratios = grids["loo_lengthscales"], grids["loo_noise_ratios"]
        self.loo_criterion_: Tensor | None = None
        self.loo_selected_: tuple | None = None
        self._init_query_gp(features, ard, noise_std, optimize_noise, normalize_y, gp_steps)
        fk = dict(dtype=dtype or torch.get_default_dtype(), device=device)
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
        return self.database.dtype

    # ------------------------------------------------------------------ theta <-> GMM
    def _tril_index(self, device=None):
        D = self.n_features
        return torch.tril_indices(D, D, device=device)

    def pack(self, log_weights: Tensor, means: Tensor, scale_tril: Tensor) -> Tensor:
        """GMM -> theta: (..., K), (..., K, D), (..., K, D, D) -> (..., n_theta)."""
        lw = log_weights - log_weights.mean(-1, keepdim=True)
        raw = G.unconstrained_from_cholesky(scale_tril)
        r, c = self._tril_index(raw.device)
        return torch.cat([lw, means.flatten(-2), raw[..., r, c].flatten(-2)], -1)

    def unpack(self, theta: Tensor):
        """theta (..., n_theta) -> weights (..., K), means (..., K, D), covariances (..., K, D, D) (SPD)."""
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
    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None, max_iter: int = MAX_ITER,
            tol: float = 1e-6, reg_covar: float = 1e-6, **gmm_options) -> "GPRTrajectoryDatabase":
        """Table 3.4, model fitting. X (N, D) with demo ``lengths``; frames with batch (N,)
        (the frames at each demonstration's first datapoint are its query point) or (M,)
        (one frame set per demonstration). Needs at least two demonstrations."""

        if torch.is_tensor(X) and X.is_floating_point() and (X.dtype != self.dtype or X.device != self.database.device):
            self.to(dtype=X.dtype, device=X.device)
        X = check_data(X, self.n_features)
        N, K, D = X.shape[0], self.n_components, self.n_features
        lens = check_lengths(lengths, N)
        M = len(lens)
        if M < 2:
            raise ValueError("lengths: GPR over a database needs at least two demonstrations")
        if min(lens) < K:
            raise ValueError(f"lengths: every demonstration needs at least n_components={K} points, got {min(lens)}")
        Q = query_points(frames, self.n_frames, self.n_features, lens, X.dtype)  # (M, q)
        opts = dict(init="kbins", max_iter=max_iter, tol=tol, reg_covar=reg_covar, **gmm_options)
        if len(set(lens)) == 1:
            gmm = GMM(K, D, batch_shape=(M,), dtype=X.dtype, device=X.device).fit(X.reshape(M, lens[0], D), **opts)
            lw, mu, L = gmm.log_weights, gmm.means, gmm.scale_tril
            self.gmms = nn.ModuleList([gmm])
        else:
            parts = []
            for Xm in torch.split(X, lens):  # a loop over demonstrations
                parts.append(GMM(K, D, dtype=X.dtype, device=X.device).fit(Xm, **opts))
            self.gmms = nn.ModuleList(parts)
            lw = torch.stack([g.log_weights for g in parts])
            mu = torch.stack([g.means for g in parts])
            L = torch.stack([g.scale_tril for g in parts])
        with torch.no_grad():
            theta = self.pack(lw.detach(), mu.detach(), L.detach())
            self.database = theta
        if self.hyperparameters == "marginal_likelihood":
            self._fit_query_gp(Q, theta)
        else:
            self._fit_leave_one_out(Q, theta, list(torch.split(X, lens)))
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
        """(3.12) [and (3.13)]: frames with batch (...) -> theta (..., n_theta) [, cov (...)]
        (the GP's posterior variance at each query, in units of the standardised outputs;
        ``gp.output_std ** 2`` scales it per parameter)."""
        self._check_gp_fitted()
        F = self._gp_features(query_points(frames, self.n_frames, self.n_features, None, self.dtype, any_batch=True))
        with torch.no_grad():
            theta, var = self._gp_predict(F, full_cov=False)
        return (theta, var) if return_cov else theta

    def predict_gmm(self, frames):
        """The GMM for new task parameters: weights (..., K), means (..., K, D), covariances (..., K, D, D)."""
        return self.unpack(self.predict_parameters(frames))

    def regress(self, x_in: Tensor, frames, input_dims, output_dims, covariance_type: str = "moment",
                return_weights: bool = False):
        """Table 3.4, reproduction: GMR (3.9) on the GMM predicted by (3.12).

        x_in (T, Di), frames with batch () (one query point) or (T,) (a GMM per step)
        -> mean (T, Do), covariance (T, Do, Do).
        """

        x_in = as_tensor(x_in, "x_in")
        w, mu, cov = self.predict_gmm(frames)
        return gmr_regress(w, mu, cov, x_in.to(self.dtype), input_dims, output_dims,
                           covariance_type=covariance_type, return_weights=return_weights)

    def extra_repr(self) -> str:
        return (f"n_components={self.n_components}, n_frames={self.n_frames}, n_features={self.n_features}, "
                f"features={self.features!r}, ard={self.ard}")
