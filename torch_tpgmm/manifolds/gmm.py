"""Gaussian mixture model on a Riemannian manifold, fitted by EM in tangent spaces.

``p(x) = sum_k pi_k N_M(x | mu_k, Sigma_k)`` with the Riemannian Gaussian of
:mod:`torch_tpgmm.manifolds.gaussian` (Zeestraten et al., RA-L 2017; riepybdlib ``GMM``):
means ``mu_k`` on the manifold (ambient coordinates), covariances in the tangent space at
them (stored as Cholesky factors, like every mixture of the library).

EM, run by the library's one driver (:func:`torch_tpgmm.mixtures.em.fit_em`: history, stopping,
best iterate, ``n_init``, ``ConvergenceWarning``):

- E-step in log space: ``log gamma_nk = log pi_k + log N_M(x_n | mu_k, Sigma_k) - logsumexp_k``,
  the Mahalanobis terms from the tangent vectors ``Log_{mu_k}(x_n)`` whitened by a
  triangular solve with the Cholesky factor;
- M-step: ``N_k = sum_n gamma_nk + 10 eps``, ``pi_k = N_k / N``; ``mu_k`` = the Karcher mean
  of the data weighted by ``gamma_nk / N_k`` (started from the previous ``mu_k``), and
  ``Sigma_k = sum_n (gamma_nk / N_k) Log_{mu_k}(x_n) Log_{mu_k}(x_n)^T + reg_covar I`` in the
  tangent space at the new mean (diagonal only with ``covariance_type="diag"``).

On ``Euclidean(d)`` these are exactly the steps of :class:`torch_tpgmm.GMM` (same ``10 eps``,
same ``reg_covar``, same initialisers), so both give the same fit to rounding. On curved
manifolds the Karcher mean is the maximum-likelihood mean of Zeestraten et al. (the
normalising constant taken as Euclidean), so the likelihood is not guaranteed to be
monotone there.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..mixtures import initialisation as initialisers
from ..mixtures.em import MAX_ITER, N_ITER_NO_CHANGE, check_em_options, fit_em, record_fit
from ..core.persistence import PersistentModel
from ..core.validation import check_float, check_model_dtype, check_parameters, check_positive_int, check_tensor
from ..mixtures.gmm import CholeskyMixtureParameters
from . import gaussian as MG
from .spaces import MEAN_MAX_ITER, Manifold, default_tol, from_spec

__all__ = ["RiemannianGMM", "MixtureHyperparameters", "INITS", "COVARIANCE_TYPES", "E_STEPS"]

INITS = ("kbins", "kmeans", "random")
COVARIANCE_TYPES = ("full", "diag")
#: E-steps of the task-parameterized model (:class:`~torch_tpgmm.manifolds.RiemannianTPGMM`)
E_STEPS = ("thesis", "tensor")


class MixtureHyperparameters:
    """Hyperparameters in the constructor (validated there), ``get_params`` / ``set_params``
    (scikit-learn's estimator API): shared by :class:`RiemannianGMM` and
    :class:`~torch_tpgmm.manifolds.RiemannianTPGMM`. A class lists its structural arguments
    (fixed once built) in ``_structural`` and the others in ``_hyper``."""

    _structural: tuple[str, ...] = ()
    _hyper: tuple[str, ...] = ("init", "max_iter", "tol", "reg_covar", "n_init", "n_iter_no_change", "random_state")

    def _set_hyper(self, init, max_iter, tol, reg_covar, n_init, n_iter_no_change, random_state, **extra):
        max_iter, tol, reg_covar, n_iter_no_change, n_init = check_em_options(max_iter, tol, reg_covar, n_iter_no_change,
                                                                               n_init)
        if init not in INITS:
            raise ValueError(f"init: expected one of {INITS}, got {init!r}")
        if random_state is not None:
            random_state = check_positive_int(random_state, "random_state", allow_zero=True)
        self.init, self.max_iter, self.tol, self.reg_covar = init, max_iter, tol, reg_covar
        self.n_init, self.n_iter_no_change, self.random_state = n_init, n_iter_no_change, random_state
        for k, v in extra.items():
            setattr(self, k, v)

    def get_params(self, deep: bool = True) -> dict:
        """The constructor's arguments (structural and hyperparameters).

        Parameters
        ----------
        deep : bool, default True
            Accepted for scikit-learn compatibility (no nested estimators).

        Returns
        -------
        dict
        """
        out = {k: getattr(self, k) for k in self._structural}
        out.update({k: getattr(self, k) for k in self._hyper})
        return out

    def set_params(self, **params):
        """Set hyperparameters, validated as in the constructor.

        Structural arguments (``n_components``, the manifold, ...) are fixed: build a new model for those.

        Parameters
        ----------
        **params
            Hyperparameters by name.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming the argument: a structural or unknown name, or an invalid value.
        """
        for k in params:
            if k in self._structural:
                raise ValueError(f"{k}: a structural argument of {type(self).__name__}; build a new model to change it")
            if k not in self._hyper:
                raise ValueError(f"{k}: not a parameter of {type(self).__name__} (expected one of {self._hyper})")
        current = {k: getattr(self, k) for k in self._hyper}
        current.update(params)
        self._set_hyper(**self._checked_extra(current))
        return self

    def _checked_extra(self, params: dict) -> dict:
        """Validate the hyperparameters beyond EM's (the Karcher iterations' ``mean_max_iter``,
        ``mean_tol``; ``e_step`` where the class has one); returns them all."""
        params = dict(params)
        params["mean_max_iter"] = check_positive_int(params["mean_max_iter"], "mean_max_iter")
        if params["mean_tol"] is not None:
            params["mean_tol"] = check_float(params["mean_tol"], "mean_tol", minimum=0.0)
        if "e_step" in params and params["e_step"] not in E_STEPS:
            raise ValueError(f"e_step: expected one of {E_STEPS}, got {params['e_step']!r}")
        return params

    @property
    def manifold(self) -> Manifold:
        """The manifold of the data."""
        return self._manifold

    def _generator(self) -> torch.Generator | None:
        return torch.Generator().manual_seed(self.random_state) if self.random_state is not None else None

    def _register_parameters(self, weight_shape, component_shape, dtype, device) -> None:
        """``logits (*weight_shape)``, ``means (*component_shape, n)`` (the identity point) and
        ``raw_scale_tril (*component_shape, d, d)``, as parameters of the module."""
        kw = dict(dtype=check_model_dtype(dtype), device=device)
        M = self._manifold
        self.logits = nn.Parameter(torch.zeros(*weight_shape, **kw))
        self.means = nn.Parameter(M.identity(**kw).expand(*component_shape, M.ambient_dim).clone())
        self.raw_scale_tril = nn.Parameter(torch.zeros(*component_shape, M.dim, M.dim, **kw))

    def _manifold_config(self) -> dict:
        """PersistentModel's configuration with the manifold as plain data (classes set
        ``_config = MixtureHyperparameters._manifold_config``: PersistentModel comes first in the bases)."""
        cfg = PersistentModel._config(self)
        cfg["manifold"] = self._manifold.spec
        return cfg


class RiemannianGMM(PersistentModel, MixtureHyperparameters, CholeskyMixtureParameters, nn.Module):
    """Gaussian mixture on a manifold (module docstring).

    Parameters of the module: ``logits (*b, K)``, ``means (*b, K, n)`` (points),
    ``raw_scale_tril (*b, K, d, d)`` (tangent-space Cholesky factors).

    Parameters
    ----------
    n_components : int
        K.
    manifold : Manifold or list
        ``Euclidean(d)``, ``Sphere3()``, ``Product(...)``, or its ``spec``.
    covariance_type : {"full", "diag"}, default "full"
        Tangent-space covariances.
    init : {"kbins", "kmeans", "random"}, default "kbins"
        Equal time slices of each demonstration (``lengths`` in ``fit``); k-means++ and Lloyd
        (:func:`torch_tpgmm.mixtures.initialisation.kmeans`) on :meth:`Manifold.embed`; random.
    max_iter : int, default 500
        EM iterations at most (the rules of :mod:`torch_tpgmm.mixtures.em`).
    tol : float, default 1e-6
        EM tolerance on the mean log-likelihood per datapoint.
    reg_covar : float, default 1e-6
        Added to every covariance after each M-step.
    n_init : int, default 1
        EM restarts; the best run is kept.
    n_iter_no_change : int, default 20
        Stop when the best log-likelihood has not improved by ``tol`` for this many iterations.
    random_state : int or None, default None
        Seed of the initialiser.
    mean_max_iter : int, default 100
        Karcher iterations inside the M-step and GMR.
    mean_tol : float or None, default None
        Their stopping threshold (default ``64 eps``).
    batch_shape : sequence of int, default ()
        Leading dimensions of independent models (built by ``from_parameters``, e.g. the
        per-step products of a task-parameterized model); ``fit`` needs ``()``.
    dtype : torch.dtype or None, default None
        Of the parameters (torch's default when None).
    device : torch.device or None, default None
        Of the parameters; ``fit`` moves the module to the data's.

    Raises
    ------
    ValueError
        Naming the argument, on an invalid hyperparameter.
    """

    _structural = ("n_components", "manifold", "covariance_type", "batch_shape")
    _hyper = MixtureHyperparameters._hyper + ("mean_max_iter", "mean_tol")
    _config_keys = _structural + _hyper

    def __init__(self, n_components: int, manifold, *, covariance_type: str = "full", init: str = "kbins",
                 max_iter: int = MAX_ITER, tol: float = 1e-6, reg_covar: float = 1e-6, n_init: int = 1,
                 n_iter_no_change: int = N_ITER_NO_CHANGE, random_state: int | None = None,
                 mean_max_iter: int = MEAN_MAX_ITER, mean_tol: float | None = None, batch_shape: Sequence[int] = (),
                 dtype: torch.dtype | None = None, device=None):
        super().__init__()
        self.n_components = check_positive_int(n_components, "n_components")
        self._manifold = from_spec(manifold)
        if covariance_type not in COVARIANCE_TYPES:
            raise ValueError(f"covariance_type: expected one of {COVARIANCE_TYPES}, got {covariance_type!r}")
        self.covariance_type = covariance_type
        self.batch_shape = torch.Size(batch_shape)
        self._set_hyper(**self._checked_extra(dict(
            init=init, max_iter=max_iter, tol=tol, reg_covar=reg_covar, n_init=n_init,
            n_iter_no_change=n_iter_no_change, random_state=random_state, mean_max_iter=mean_max_iter,
            mean_tol=mean_tol)))
        b, K = self.batch_shape, self.n_components
        self._register_parameters((*b, K), (*b, K), dtype, device)

    _config = MixtureHyperparameters._manifold_config

    @classmethod
    def from_parameters(cls, manifold, weights: Tensor, means: Tensor, covariances: Tensor, **hyperparameters
                        ) -> "RiemannianGMM":
        """A model from its parameters.

        Parameters
        ----------
        manifold : Manifold or list
            The manifold, or its spec.
        weights : Tensor (*b, K)
            Mixture weights.
        means : Tensor (*b, K, n)
            Component means (points of ``manifold``).
        covariances : Tensor (*b, K, d, d)
            Tangent-space covariances.
        **hyperparameters
            Constructor arguments.

        Returns
        -------
        RiemannianGMM

        Raises
        ------
        ValueError
            Naming the argument, on bad shapes or values.
        """
        manifold = from_spec(manifold)
        weights, means, covariances = check_parameters(weights, means, covariances)
        if means.dim() < 2:
            raise ValueError(f"means: expected (*b, K, {manifold.ambient_dim}), got {tuple(means.shape)}")
        means = manifold.check_points(means, "means")
        b, K, d = means.shape[:-2], means.shape[-2], manifold.dim
        if weights.shape != (*b, K):
            raise ValueError(f"weights: expected shape {(*b, K)}, got {tuple(weights.shape)}")
        if covariances.shape != (*b, K, d, d):
            raise ValueError(f"covariances: expected shape {(*b, K, d, d)}, got {tuple(covariances.shape)}")
        if bool((weights <= 0).any()):
            raise ValueError("weights: must be positive")
        L = G.cholesky(covariances, "covariances")
        model = cls(K, manifold, batch_shape=b, dtype=means.dtype, device=means.device, **hyperparameters)
        return model.set_parameters(weights.log(), means, L)

    # ------------------------------------------------------------------ densities
    def _check(self, X, name: str = "X") -> Tensor:
        X = self._manifold.check_points(X, name, dtype=self.dtype, device=self.means.device)
        if X.dim() < 2:
            raise ValueError(f"{name}: expected (N, {self._manifold.ambient_dim}), got {tuple(X.shape)}")
        return X

    def component_log_prob(self, X: Tensor) -> Tensor:
        """``log pi_k + log N_M(x_n | mu_k, Sigma_k)``.

        Parameters
        ----------
        X : Tensor (*b, N, n)
            Points of the manifold.

        Returns
        -------
        Tensor (*b, N, K)
        """
        self._check_fitted("log_prob")
        X = self._check(X)
        return self.log_weights.unsqueeze(-2) + MG.component_log_prob(self._manifold, X, self.means, self.scale_tril)

    def log_prob(self, X: Tensor) -> Tensor:
        """Log-density of each row.

        Parameters
        ----------
        X : Tensor (*b, N, n)
            Points of the manifold.

        Returns
        -------
        Tensor (*b, N)
        """
        return G.logsumexp(self.component_log_prob(X), -1)

    def forward(self, X: Tensor) -> Tensor:
        """:meth:`log_prob`: the log-density of each row.

        Parameters
        ----------
        X : Tensor (*b, N, n)
            Points of the manifold.

        Returns
        -------
        Tensor (*b, N)
        """
        return self.log_prob(X)

    def score(self, X: Tensor) -> float:
        """Mean log-likelihood per datapoint (one model).

        Parameters
        ----------
        X : Tensor (N, n)
            Points.

        Returns
        -------
        float
        """
        return float(self.log_prob(X).detach().mean())

    def predict_proba(self, X: Tensor) -> Tensor:
        """Responsibilities ``gamma_nk``.

        Parameters
        ----------
        X : Tensor (*b, N, n)
            Points of the manifold.

        Returns
        -------
        Tensor (*b, N, K)
        """
        return G.softmax(self.component_log_prob(X), -1)

    @property
    def n_parameters(self) -> int:
        """Free parameters of one model: ``K - 1`` priors, ``K d`` mean coordinates (the
        manifold's dimension), ``K d (d+1)/2`` covariance entries (``K d`` when diagonal)."""
        K, d = self.n_components, self._manifold.dim
        cov = d * (d + 1) // 2 if self.covariance_type == "full" else d
        return K - 1 + K * d + K * cov

    def bic(self, X: Tensor) -> float:
        """Bayesian information criterion ``-2 N score + n_parameters log N`` (lower is better).

        Parameters
        ----------
        X : Tensor (N, n)
            Points.

        Returns
        -------
        float
        """
        N = self._check(X).shape[-2]
        return -2 * N * self.score(X) + self.n_parameters * math.log(N)

    # ------------------------------------------------------------------ EM
    def _m_step(self, X: Tensor, RT: Tensor, previous: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """M-step (module docstring): X (N, n), RT (K, N) responsibilities -> log_weights (K,),
        means (K, n), scale_tril (K, d, d)."""
        M, N = self._manifold, X.shape[0]
        eps = torch.finfo(X.dtype).eps
        nk = RT.sum(-1) + 10 * eps
        w = RT / nk.unsqueeze(-1)  # (K, N)
        tol = default_tol(X.dtype) if self.mean_tol is None else self.mean_tol
        means = M._mean(X.unsqueeze(0), w, previous, self.mean_max_iter, tol)  # (K, n)
        U = M.log(X.unsqueeze(0), means.unsqueeze(1))  # (K, N, d)
        if self.covariance_type == "full":
            cov = (U * w.unsqueeze(-1)).transpose(-1, -2) @ U
            cov = cov + self.reg_covar * torch.eye(M.dim, dtype=X.dtype, device=X.device)
            L = G.cholesky(cov, "covariances (increase reg_covar)")
        else:
            var = (U.pow(2) * w.unsqueeze(-1)).sum(-2) + self.reg_covar
            L = torch.diag_embed(var.sqrt())
        return nk.log() - math.log(N), means, L

    def _initial_responsibilities(self, X: Tensor, lengths, generator) -> Tensor:
        # k-means on the manifold's embedding (the coordinates for R^d: the same as GMM's init;
        # vec(q q^T) / sqrt(2) for quaternions: sign-invariant, distances follow the geodesic ones)
        data = self._manifold.embed(X) if self.init == "kmeans" else X
        return initialisers.responsibilities(self.init, data, self.n_components, lengths=lengths, generator=generator)

    def fit(self, X: Tensor, *, lengths: Sequence[int] | None = None) -> "RiemannianGMM":
        """Fit by EM (module docstring).

        Sets ``n_iter_``, ``converged_``, ``log_likelihood_history_`` (``(n_iter_ + 1,)``),
        ``best_log_likelihood_``, ``lower_bound_``.

        Parameters
        ----------
        X : Tensor (N, n)
            Points of the manifold.
        lengths : sequence of int or None, default None
            Demonstration lengths for ``init="kbins"`` (one demonstration when None).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming the argument: points off the manifold, a batched model, fewer points than K, ...
        """
        if self.batch_shape:
            raise ValueError("batch_shape: fit needs a model with batch_shape == (); build one model per data set")
        X = self._manifold.check_points(X, "X")
        if X.dim() != 2:
            raise ValueError(f"X: expected (N, {self._manifold.ambient_dim}), got {tuple(X.shape)}")
        N, K = X.shape[0], self.n_components
        if N < K:
            raise ValueError(f"X: {N} datapoints, need at least n_components={K}")
        lengths = initialisers.check_lengths(lengths, N)
        if X.dtype != self.dtype or X.device != self.means.device:
            self.to(dtype=X.dtype, device=X.device)
        generator = self._generator()
        M = self._manifold

        def initial():
            R = self._initial_responsibilities(X, lengths, generator)
            return self._m_step(X, R.transpose(0, 1).contiguous(), None)

        def e_step(params):
            lw, mu, L = params
            lp = lw + MG.component_log_prob(M, X, mu, L)  # (N, K)
            ll = G.logsumexp(lp, -1, keepdim=True)
            resp = (lp - ll).clamp_min(G._EXP_FLOOR).exp()
            return ll.mean(), (resp.transpose(0, 1).contiguous(), mu)

        def m_step(state):
            RT, mu = state
            return self._m_step(X, RT, mu)

        result = fit_em(initial, e_step, m_step, n_init=self.n_init, desc="Riemannian EM", max_iter=self.max_iter,
                        tol=self.tol, n_iter_no_change=self.n_iter_no_change)
        self.set_parameters(*result.params)
        record_fit(self, result, self.max_iter, self.tol, self.n_iter_no_change)
        self.reg_covar_ = self.reg_covar
        return self

    # ------------------------------------------------------------------ sampling, GMR
    @torch.no_grad()
    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` draws of one model: a component by the priors, then ``Exp_mu(L eps)``.

        Parameters
        ----------
        n : int
            Number of draws.
        generator : torch.Generator or None, default None

        Returns
        -------
        Tensor (n, n_ambient)

        Raises
        ------
        ValueError
            For a batched model, or ``n`` not a positive int.
        """
        self._check_fitted("sample")
        if self.batch_shape:
            raise ValueError("batch_shape: sample draws from one model (batch_shape == ())")
        n = check_positive_int(n, "n")
        comp = torch.multinomial(self.weights.cpu().double(), n, replacement=True, generator=generator).to(
            self.means.device)
        eps = torch.randn(n, self._manifold.dim, 1, generator=generator, dtype=torch.float64).to(
            dtype=self.dtype, device=self.means.device)
        u = (self.scale_tril[comp] @ eps).squeeze(-1)
        return self._manifold.exp(u, self.means[comp])

    def regress(self, x_in: Tensor, input_dims, output_dims, covariance_type: str = "moment",
                return_weights: bool = False):
        """GMR on the manifold (:func:`torch_tpgmm.manifolds.gaussian.gmr`): ``p(x_O | x_I)``.

        With ``batch_shape`` the models broadcast with ``x_in``'s leading dimensions.

        Parameters
        ----------
        x_in : Tensor (T, n_I)
            Points of the input coordinates.
        input_dims : sequence of int
            Ambient indices of the inputs (a quaternion's four together).
        output_dims : sequence of int
            Ambient indices of the outputs.
        covariance_type : {"moment", "weighted", "weighted_squared"}, default "moment"
            The output covariance (see :func:`~torch_tpgmm.manifolds.gaussian.gmr`).
        return_weights : bool, default False
            Also return the GMR weights.

        Returns
        -------
        mean : Tensor (T, n_O)
            Points of the output coordinates.
        covariance : Tensor (T, d_O, d_O)
            In the tangent space at them.
        weights : Tensor (T, K)
            Only with ``return_weights``.
        """
        self._check_fitted("regress")
        x_in = check_tensor(x_in, "x_in", self.dtype, self.means.device)
        if x_in.dim() < 1:
            raise ValueError("x_in: expected (T, n_I)")
        tol = self.mean_tol

        def run():
            return MG.gmr(self._manifold, self.log_weights, self.means, self.covariances, x_in, input_dims,
                          output_dims, covariance_type, return_weights, max_iter=self.mean_max_iter, tol=tol)

        if G.records_autograd(self.logits, self.means, self.raw_scale_tril, x_in):
            return run()
        with torch.inference_mode():
            out = run()
        return tuple(t.clone() for t in out)

    def extra_repr(self) -> str:
        """The structure, for ``repr``.

        Returns
        -------
        str
        """
        b = f", batch_shape={tuple(self.batch_shape)}" if self.batch_shape else ""
        return f"n_components={self.n_components}, manifold={self._manifold!r}{b}"
