"""Gaussian mixture model on a Riemannian manifold, fitted by EM in tangent spaces.

``p(x) = sum_k pi_k N_M(x | mu_k, Sigma_k)`` with the Riemannian Gaussian of
:mod:`torch_tpgmm.manifolds.gaussian` (Zeestraten et al., RA-L 2017; riepybdlib ``GMM``):
means ``mu_k`` on the manifold (ambient coordinates), covariances in the tangent space at
them (stored as Cholesky factors, like every mixture of the library).

EM, run by the library's one fit template (:class:`torch_tpgmm.mixtures.base.BaseMixture` and
its driver :func:`torch_tpgmm.mixtures.em.fit_em`: history, stopping, ``keep``, ``n_init``,
``ConvergenceWarning``):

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
from ..core.persistence import _plain
from ..core.validation import (as_generator, check_batch_shape, check_choice, check_float, check_parameters,
                               check_parameter_shapes, check_positive_int, check_random_state, check_tensor)
from ..mixtures import initialisation as initialisers
from ..mixtures.base import BaseMixture, scores
from ..mixtures.em import MAX_ITER, N_ITER_NO_CHANGE
from ..mixtures.gmm import COVARIANCE_TYPES, CholeskyMixtureParameters
from ..mixtures.gmr import check_covariance
from ..mixtures.tpgmm import E_STEPS
from . import gaussian as MG
from .spaces import MEAN_MAX_ITER, Manifold, default_tol, from_spec

__all__ = ["RiemannianGMM", "ManifoldMixture"]


class ManifoldMixture(BaseMixture):
    """What :class:`RiemannianGMM` and :class:`~torch_tpgmm.manifolds.RiemannianTPGMM` share
    beyond the EM template: the manifold (a constructor argument, kept as its object; saved as
    its ``spec``), the Karcher iterations' ``mean_max_iter`` / ``mean_tol``, the parameter
    registration."""

    _param_attributes = {"manifold": "_manifold"}

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params["_manifold"] = from_spec(params.pop("manifold"))
        params["n_components"] = check_positive_int(params["n_components"], "n_components")
        params["mean_max_iter"] = check_positive_int(params["mean_max_iter"], "mean_max_iter")
        if params["mean_tol"] is not None:
            params["mean_tol"] = check_float(params["mean_tol"], "mean_tol", minimum=0.0)
        if "e_step" in params:
            params["e_step"] = check_choice(params["e_step"], "e_step", E_STEPS)
        return params

    @property
    def manifold(self) -> Manifold:
        """The manifold of the data."""
        return self._manifold

    def _register_parameters(self, weight_shape, component_shape, dtype, device) -> None:
        """``logits (*weight_shape)``, ``means (*component_shape, n)`` (the identity point) and
        ``raw_scale_tril (*component_shape, d, d)``, as parameters of the module."""
        kw = dict(dtype=dtype, device=device)
        M = self._manifold
        self.logits = nn.Parameter(torch.zeros(*weight_shape, **kw))
        self.means = nn.Parameter(M.identity(**kw).expand(*component_shape, M.ambient_dim).clone())
        self.raw_scale_tril = nn.Parameter(torch.zeros(*component_shape, M.dim, M.dim, **kw))

    def _config(self) -> dict:
        """The hyperparameters as plain data, the manifold as its ``spec``."""
        cfg = super()._config()
        cfg["manifold"] = _plain(self._manifold.spec)
        return cfg


class RiemannianGMM(ManifoldMixture, CholeskyMixtureParameters, nn.Module):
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
    init : {"kbins", "kmeans", "random", "none"}, default "kbins"
        Equal time slices of each demonstration (``lengths`` in ``fit``); k-means++ and Lloyd
        (:func:`torch_tpgmm.mixtures.initialisation.kmeans`) on :meth:`Manifold.embed` (the
        coordinates of ``R^d``, ``vec(q q^T) / sqrt(2)`` of a quaternion); random; ``"none"``:
        warm start from the current parameters.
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
    keep : {"best", "last"}, default "best"
        Which EM iterate the fit returns (the rule of :mod:`torch_tpgmm.mixtures.em`).
    random_state : None, int or torch.Generator, default None
        The initialiser's randomness. With a ``batch_shape`` an int seeds every member's own
        generator (:func:`~torch_tpgmm.mixtures.initialisation.member_generators`), so member ``b``
        starts as the fit of ``X[b]`` alone would.
    progress : bool, default False
        Show a progress bar.
    mean_max_iter : int, default 100
        Karcher iterations inside the M-step and GMR.
    mean_tol : float or None, default None
        Their stopping threshold (default ``64 eps``).
    batch_shape : sequence of int, default ()
        Leading dimensions ``b`` of independent models (also built by ``from_parameters``, e.g.
        the per-step products of a task-parameterized model). ``fit`` takes ``X (*b, N, n)`` and
        fits every member in one call: the E-step, the Karcher means and the covariances are
        batched over the members, each member stops on its own (EM and the Karcher iterations;
        frozen once converged), so a batched fit equals separate fits. ``sample`` takes one model.
    dtype : torch.dtype or None, default None
        Of the parameters (torch's default when None).
    device : torch.device or None, default None
        Of the parameters; ``fit`` moves the module to the data's.

    Raises
    ------
    ValueError
        Naming the argument, on an invalid hyperparameter.
    """

    _structural_params = ("n_components", "manifold", "batch_shape")
    _em_desc = "Riemannian EM"

    def __init__(self, n_components: int, manifold, *, covariance_type: str = "full", init: str = "kbins",
                 max_iter: int = MAX_ITER, tol: float = 1e-6, reg_covar: float = 1e-6, n_init: int = 1,
                 n_iter_no_change: int = N_ITER_NO_CHANGE, keep: str = "best", random_state=None,
                 progress: bool = False, mean_max_iter: int = MEAN_MAX_ITER, mean_tol: float | None = None,
                 batch_shape: Sequence[int] = (), dtype: torch.dtype | None = None, device=None):
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params["covariance_type"] = check_choice(params["covariance_type"], "covariance_type", COVARIANCE_TYPES)
        params["batch_shape"] = check_batch_shape(params["batch_shape"])
        return params

    def _build(self, dtype, device) -> None:
        b, K = self.batch_shape, self.n_components
        self._register_parameters((*b, K), (*b, K), dtype, device)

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
        check_parameter_shapes(weights, covariances, (*b, K), (*b, K, d, d))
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

    def score(self, X: Tensor):
        """Mean log-likelihood per datapoint.

        Parameters
        ----------
        X : Tensor (*b, N, n)
            Points.

        Returns
        -------
        float or Tensor (*b,)
            A Python float for one model, a detached tensor for a batch of models.
        """
        return scores(self.log_prob(X).mean(-1))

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

    def bic(self, X: Tensor):
        """Bayesian information criterion ``-2 N score + n_parameters log N`` (lower is better).

        Parameters
        ----------
        X : Tensor (*b, N, n)
            Points.

        Returns
        -------
        float
            (a detached tensor (*b,) for a batch of models)
        """
        N = self._check(X).shape[-2]
        return -2 * N * self.score(X) + self.n_parameters * math.log(N)

    # ------------------------------------------------------------------ EM
    def _m_step(self, X: Tensor, RT: Tensor, previous: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """M-step (module docstring) of every member at once.

        ``N_k = sum_n gamma_nk + 10 eps``, ``log pi_k = log N_k - log N``; ``mu_k`` the Karcher
        mean of ``X`` weighted by ``gamma_nk / N_k`` (Zeestraten et al. 2017), each member's
        iteration stopping on its own; ``Sigma_k = sum_n (gamma_nk / N_k) u_nk u_nk^T + reg_covar I``
        with ``u_nk = Log_{mu_k}(x_n)`` (its diagonal for ``"diag"``).

        Parameters
        ----------
        X : Tensor (*b, N, n)
            Points.
        RT : Tensor (*b, K, N)
            Responsibilities, transposed.
        previous : Tensor (*b, K, n) or None
            Start of the Karcher iterations (the previous means), or None.

        Returns
        -------
        log_weights : Tensor (*b, K)
        means : Tensor (*b, K, n)
        scale_tril : Tensor (*b, K, d, d)
        """
        M, N, members = self._manifold, X.shape[-2], X.dim() - 2
        eps = torch.finfo(X.dtype).eps
        nk = RT.sum(-1) + 10 * eps
        w = RT / nk.unsqueeze(-1)  # (*b, K, N)
        tol = default_tol(X.dtype) if self.mean_tol is None else self.mean_tol
        if members:
            means = M._mean(X.unsqueeze(-3), w, previous, self.mean_max_iter, tol, members)  # (*b, K, n)
            U = M.log(X.unsqueeze(-3), means.unsqueeze(-2))  # (*b, K, N, d)
        else:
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

    def _initial_responsibilities(self, X: Tensor, lengths, generator, generators=None) -> Tensor:
        # k-means on the manifold's embedding (the coordinates for R^d: the same as GMM's init;
        # vec(q q^T) / sqrt(2) for quaternions: sign-invariant, distances follow the geodesic ones);
        # each member of a batch as its fit alone would (its own generator for an int random_state)
        data = self._manifold.embed(X) if self.init == "kmeans" else X
        return initialisers.member_responsibilities(self.init, data, self.n_components, lengths=lengths,
                                                    generators=generators, random_state=generator)

    def fit(self, X: Tensor, *, lengths: Sequence[int] | None = None) -> "RiemannianGMM":
        """Fit by EM (module docstring).

        Sets ``n_iter_``, ``converged_``, ``log_likelihood_history_`` (``(n_iter_ + 1,)``),
        ``best_log_likelihood_``, ``lower_bound_`` (the rules of :mod:`torch_tpgmm.mixtures.em`).

        With ``batch_shape = b`` every member ``X[b]`` gets its own model, fitted in the same call
        (batched E- and M-steps; each member stops on its own and is frozen once converged), equal
        to the fit of ``X[b]`` alone (same ``init``, an int ``random_state`` or ``kbins``). Then
        ``n_iter_`` and ``converged_`` are ``(*b,)`` tensors and the history ``(n_iter + 1, *b)``.

        Parameters
        ----------
        X : Tensor (*b, N, n)
            Points of the manifold; ``b`` is the model's ``batch_shape``.
        lengths : sequence of int or None, default None
            Demonstration lengths for ``init="kbins"`` (one demonstration when None; shared by
            the members of a batch).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming the argument: points off the manifold, ``X``'s leading dimensions not the
            model's ``batch_shape``, fewer points than K, ...
        """
        X = self._manifold.check_points(X, "X")
        b, n = tuple(self.batch_shape), self._manifold.ambient_dim
        if X.dim() != len(b) + 2 or tuple(X.shape[:-2]) != b:
            raise ValueError(f"X: expected shape ({', '.join(map(str, b)) + ', ' if b else ''}N, {n}) for "
                             f"batch_shape={b}, got {tuple(X.shape)}")
        N, K = X.shape[-2], self.n_components
        if N < K:
            raise ValueError(f"X: {N} datapoints, need at least n_components={K}")
        lengths = initialisers.check_lengths(lengths, N)
        return self._fit_em((X, lengths), X)

    def _em_prepare(self, data):
        X, lengths = data
        generators = initialisers.member_generators(self.random_state, self.batch_shape.numel()) \
            if self.batch_shape else None
        return X, lengths, generators

    def _em_initial(self, state, generator):
        X, lengths, generators = state
        R = self._initial_responsibilities(X, lengths, generator, generators)
        return self._m_step(X, R.transpose(-2, -1).contiguous(), None)

    def _em_current(self, state):
        kw = dict(dtype=state[0].dtype, device=state[0].device)
        return self.log_weights.detach().to(**kw), self.means.detach().to(**kw), self.scale_tril.detach().to(**kw)

    def _em_e_step(self, state, params):
        X = state[0]
        lw, mu, L = params
        if X.dim() > 2:  # a batch: log-densities in the tangent spaces at each member's means
            lp = lw.unsqueeze(-2) + MG.component_log_prob(self._manifold, X, mu, L)  # (*b, N, K)
            ll = G.logsumexp(lp, -1, keepdim=True)
            resp = (lp - ll).clamp_min(G._EXP_FLOOR).exp()
            return ll.squeeze(-1).mean(-1), (resp.transpose(-2, -1).contiguous(), mu)
        lp = lw + MG.component_log_prob(self._manifold, X, mu, L)  # (N, K)
        ll = G.logsumexp(lp, -1, keepdim=True)
        resp = (lp - ll).clamp_min(G._EXP_FLOOR).exp()
        return ll.mean(), (resp.transpose(0, 1).contiguous(), mu)

    def _em_m_step(self, state, stats):
        RT, mu = stats
        return self._m_step(state[0], RT, mu)

    def _em_store(self, state, params) -> None:
        self.set_parameters(*params)

    # ------------------------------------------------------------------ sampling, GMR
    @torch.no_grad()
    def sample(self, n: int, *, random_state=None) -> Tensor:
        """``n`` draws of one model: a component by the priors, then ``Exp_mu(L eps)``.

        Parameters
        ----------
        n : int
            Number of draws.
        random_state : None, int or torch.Generator, default None
            The randomness of the draws.

        Returns
        -------
        Tensor (n, n_ambient)

        Raises
        ------
        ValueError
            For a batched model, or ``n`` not a positive int.
        """
        self._check_fitted("sample")
        generator = as_generator(check_random_state(random_state))
        if self.batch_shape:
            raise ValueError("batch_shape: sample draws from one model (batch_shape == ())")
        n = check_positive_int(n, "n")
        comp = torch.multinomial(self.weights.cpu().double(), n, replacement=True, generator=generator).to(
            self.means.device)
        eps = torch.randn(n, self._manifold.dim, 1, generator=generator, dtype=torch.float64, device="cpu").to(
            dtype=self.dtype, device=self.means.device)
        u = (self.scale_tril[comp] @ eps).squeeze(-1)
        return self._manifold.exp(u, self.means[comp])

    def regress(self, x_in: Tensor, input_dims, output_dims, *, covariance: str = "moment_matching",
                return_weights: bool = False):
        """GMR on the manifold (:func:`torch_tpgmm.manifolds.gaussian.gmr`): ``p(x_O | x_I)``.

        With ``batch_shape`` the models broadcast with ``x_in``'s leading dimensions. No
        extrapolation warning: ranges of ambient coordinates say little on a curved manifold.

        Parameters
        ----------
        x_in : Tensor (T, n_I)
            Points of the input coordinates.
        input_dims : sequence of int
            Ambient indices of the inputs (a quaternion's four together).
        output_dims : sequence of int
            Ambient indices of the outputs.
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
            The output covariance estimator (see :func:`~torch_tpgmm.manifolds.gaussian.gmr`).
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
        check_covariance(covariance)
        x_in = check_tensor(x_in, "x_in", self.dtype, self.means.device)
        if x_in.dim() < 1:
            raise ValueError("x_in: expected (T, n_I)")
        tol = self.mean_tol

        def run():
            return MG.gmr(self._manifold, self.log_weights, self.means, self.covariances, x_in, input_dims,
                          output_dims, covariance, return_weights, max_iter=self.mean_max_iter, tol=tol)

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
