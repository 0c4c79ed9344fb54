"""Gaussian mixture model as an ``nn.Module``: EM, gradient refinement, GMR, sampling.

Parameters (optionally with leading ``batch_shape`` for independent models fitted in one
call):

- ``logits (*b, K)`` -> ``weights = softmax(logits)`` (the priors ``pi_i``),
- ``means (*b, K, D)``,
- ``raw_scale_tril (*b, K, D, D)`` unconstrained -> lower Cholesky factor with positive
  diagonal (``gaussian.cholesky_from_unconstrained``), ``covariances = L L^T``.

EM (2.8)-(2.10 without transitions; Dempster et al.) writes the Cholesky factor
directly; ``refine`` optimises the unconstrained tensors by gradient ascent on the
log-likelihood. ``reg_covar`` is added to the diagonal of every covariance after each
M-step (as in scikit-learn), so duplicated points cannot make a covariance singular.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..core.validation import (as_generator, check_batch_shape, check_choice, check_data, check_parameters,
                               check_parameter_shapes, check_positive_int, check_random_state, check_sample_weight,
                               check_x_in, check_lengths)
from . import initialisation as initialisers
from .base import BaseMixture, scores
from .em import MAX_ITER, N_ITER_NO_CHANGE, run_refinement
from .gmr import check_covariance, check_extrapolation, conditional_mixture

__all__ = ["GMM", "CholeskyMixtureParameters", "COVARIANCE_TYPES", "em_m_step", "em_e_step", "em_e_step_quadratic",
           "quadratic_features"]

#: the covariance structures EM fits (``covariance_type``)
COVARIANCE_TYPES = ("full", "diag")


class _EMData(NamedTuple):
    """What GMM's EM steps need, prepared once per fit: X (*b, N, D), the demonstrations' lengths,
    the data's mean ``shift (*b, 1, D)`` and the centred data ``Xc``; in float64 with full
    covariances the centred second moments (*b, N, D*D) and, for D <= 8, the quadratic features
    of the one-GEMM E-step (:func:`quadratic_features`) with ``x_sq_max (*b,)``; ``streamed``: row
    chunks for N > :data:`EM_CHUNK`; ``generators``: every member's own generator for an int
    ``random_state`` and a batch (:func:`~torch_tpgmm.mixtures.initialisation.member_generators`)."""

    X: Tensor
    lengths: list
    shift: Tensor
    Xc: Tensor
    moments: Tensor | None
    features: Tensor | None
    x_sq_max: Tensor | None
    streamed: bool
    generators: list | None


def em_m_step(
    X: Tensor,
    resp: Tensor,
    reg_covar: float,
    covariance_type: str = "full",
    second_moments: Tensor | None = None,
    component_major: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    """GMM M-step from responsibilities.

    X (*b, N, D), resp (*b, N, K) (or (*b, K, N) with ``component_major``)
    -> log_weights (*b, K), means (*b, K, D),
    scale_tril (*b, K, D, D), with
    ``pi_i = N_i / N``, ``mu_i = sum_n r_ni x_n / N_i``,
    ``Sigma_i = sum_n r_ni (x_n - mu_i)(x_n - mu_i)^T / N_i + reg_covar I``.
    ``N_i`` gets ``10 eps`` added, as in scikit-learn, so an empty component stays finite.

    ``second_moments`` (*b, N, D*D), the flattened ``x_n x_n^T`` of *centred* data, lets
    the full covariances come from one matrix product as ``E_i[x x^T] - mu_i mu_i^T``;
    callers pass it in float64 only, and the result is kept only when the cancellation
    bound ``eps |E_i[x x^T]| / var_i`` is below 1e-10 — otherwise (tight clusters far from
    the data's mean) the covariances are recomputed in two passes on residuals, as
    float32 always does.
    """
    N, D = X.shape[-2], X.shape[-1]
    eps = torch.finfo(X.dtype).eps
    RT = resp if component_major else resp.transpose(-1, -2).contiguous()  # (*b, K, N)
    nk = RT.sum(-1) + 10 * eps  # (*b, K)
    means = (RT @ X) / nk.unsqueeze(-1)
    eye = torch.eye(D, dtype=X.dtype, device=X.device)
    cov = None
    if covariance_type == "full" and second_moments is not None:
        S2 = (RT @ second_moments).unflatten(-1, (D, D)) / nk[..., None, None]
        cov = S2 - means.unsqueeze(-1) * means.unsqueeze(-2)
        # the subtraction loses about eps * |E[x x^T]| / var of relative accuracy: keep the
        # one-pass result only while that bound is far below 1e-10, per model (else two passes)
        var = cov.diagonal(dim1=-2, dim2=-1)
        scale = S2.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True)
        ok = (var * (1e-10 / (16 * D * eps)) > scale).flatten(-2).all(-1)  # (*b,)
        if not bool(ok.all()):
            two_pass = _two_pass_covariances(X, means, RT, nk)
            cov = torch.where(ok[..., None, None, None], cov, two_pass)
    elif covariance_type == "full":
        cov = _two_pass_covariances(X, means, RT, nk)
    elif covariance_type == "diag":
        diff_t = X.transpose(-1, -2).unsqueeze(-3) - means.unsqueeze(-1)  # (*b, K, D, N)
        var = (diff_t.pow(2) * RT.unsqueeze(-2)).sum(-1) / nk.unsqueeze(-1) + reg_covar
        L = torch.diag_embed(var.sqrt())
    else:
        raise ValueError(f"covariance_type: expected 'full' or 'diag', got {covariance_type!r}")
    if cov is not None:
        L = G.cholesky(cov + reg_covar * eye, "covariances (increase reg_covar)")
    log_weights = nk.log() - torch.log(torch.as_tensor(float(N), dtype=X.dtype, device=X.device))
    return log_weights, means, L


def _two_pass_covariances(X: Tensor, means: Tensor, RT: Tensor, nk: Tensor) -> Tensor:
    """``sum_n r_ni (x_n - mu_i)(x_n - mu_i)^T / N_i`` on residuals: (*b, K, D, D)."""
    diff_t = X.transpose(-1, -2).unsqueeze(-3) - means.unsqueeze(-1)  # (*b, K, D, N)
    return ((diff_t * RT.unsqueeze(-2)) @ diff_t.transpose(-1, -2)) / nk[..., None, None]


def em_e_step(X: Tensor, log_weights: Tensor, means: Tensor, scale_tril: Tensor, centre: bool = True):
    """GMM E-step in log space: responsibilities (*b, N, K) and mean log-likelihood (*b,).

    ``gamma_ni = pi_i N(x_n | mu_i, Sigma_i) / sum_k pi_k N(x_n | mu_k, Sigma_k)`` via
    ``logsumexp``.
    """
    lp = G.component_log_prob(X, means, scale_tril, centre=centre)
    lp = lp + log_weights.unsqueeze(-2)
    ll = G.logsumexp(lp, -1, keepdim=True)
    resp = (lp - ll).clamp_min_(G._EXP_FLOOR).exp_()
    return resp, ll.squeeze(-1).mean(-1)


def quadratic_features(Xc: Tensor) -> Tensor:
    """Per-datapoint features ``[vec(x x^T); x; 1]`` of centred data, transposed: (*b, D^2+D+1, N).

    With them every squared Mahalanobis distance of every component is one matrix product
    (``x^T P x - 2 x^T P mu + mu^T P mu``, ``P = Sigma^{-1}``), see :func:`em_e_step_quadratic`.
    """
    ones = torch.ones(*Xc.shape[:-1], 1, dtype=Xc.dtype, device=Xc.device)
    outer = (Xc.unsqueeze(-1) * Xc.unsqueeze(-2)).flatten(-2)
    return torch.cat([outer, Xc, ones], -1).transpose(-1, -2).contiguous()


#: largest accepted rounding bound (in squared Mahalanobis units) of the quadratic-form E-step
_QUADRATIC_TOL = 1e-8


def _quadratic_weights(x_sq_max: Tensor, log_weights: Tensor, means: Tensor, scale_tril: Tensor):
    """GEMM weights (*b, K, D^2+D+1) of the log-densities against :func:`quadratic_features` (``None`` past ``_QUADRATIC_TOL``)."""
    D = means.shape[-1]
    eps = torch.finfo(means.dtype).eps
    P = torch.cholesky_inverse(scale_tril)  # (*b, K, D, D)
    bound = eps * (x_sq_max.unsqueeze(-1) + means.pow(2).sum(-1)) * P.diagonal(dim1=-2, dim2=-1).sum(-1)
    if not bool((bound < _QUADRATIC_TOL).all()):
        return None
    Pm = (P @ means.unsqueeze(-1)).squeeze(-1)  # (*b, K, D)
    c = (Pm * means).sum(-1, keepdim=True)
    const = log_weights - 0.5 * D * G.LOG_2PI - G.half_log_det(scale_tril)  # (*b, K)
    # log pi_i + log N(x_n | i) = const_i - maha_ni / 2, all in one GEMM (the constant
    # rides on the feature row of ones)
    return torch.cat([-0.5 * P.flatten(-2), Pm, const.unsqueeze(-1) - 0.5 * c], -1)


def em_e_step_quadratic(features: Tensor, x_sq_max: Tensor, log_weights: Tensor, means: Tensor, scale_tril: Tensor):
    """E-step in component-major layout from :func:`quadratic_features` (the fast path of EM).

    features (*b, D^2+D+1, N), x_sq_max (*b,) = max_n |x_n|^2 -> responsibilities
    (*b, K, N) and mean log-likelihood (*b,), or ``None`` when the rounding bound
    ``eps (|x|^2 + |mu|^2) tr(P)`` of the expanded quadratic form exceeds ``_QUADRATIC_TOL``
    (tight components far from the data's centre): the caller then uses :func:`em_e_step`.
    One GEMM replaces the whitening of every datapoint; reductions run over the leading
    component dimension, which is contiguous.
    """
    weights = _quadratic_weights(x_sq_max, log_weights, means, scale_tril)
    if weights is None:
        return None
    lp = weights @ features  # (*b, K, N)
    # logsumexp and responsibilities from one set of exponentials
    e, total, m = G.shifted_exp(lp, -2, inplace=True)  # total, m (*b, 1, N)
    ll = (total.log() + m).squeeze(-2)  # (*b, N)
    return e.div_(total), ll.mean(-1)


#: rows per chunk of the streamed EM iteration: the temporaries stay small (no fresh
#: 100 MB allocations, and their page faults, at every iteration for N ~ 1e6)
EM_CHUNK = 65536


def em_iteration_streamed(
    Xc: Tensor, features: Tensor, moments: Tensor, x_sq_max: Tensor,
    log_weights: Tensor, means: Tensor, scale_tril: Tensor, reg_covar: float, chunk: int = EM_CHUNK,
):
    """One EM iteration over row chunks: the E-step of the current parameters and the
    sufficient statistics of the M-step accumulated chunk by chunk (float64, full).

    Xc (*b, N, D) centred data, features (*b, D^2+D+1, N) from :func:`quadratic_features`,
    moments (*b, N, D^2). Returns ``(mean log-likelihood (*b,), (log_weights, means,
    scale_tril))`` — the same numbers as :func:`em_e_step_quadratic` followed by
    :func:`em_m_step` — or ``None`` when either rounding guard fails (the caller then runs
    the unstreamed steps).
    """
    N, D = Xc.shape[-2], Xc.shape[-1]
    eps = torch.finfo(Xc.dtype).eps
    weights = _quadratic_weights(x_sq_max, log_weights, means, scale_tril)  # (*b, K, F)
    if weights is None:
        return None
    nk = S1 = S2 = ll_sum = 0
    for start in range(0, N, chunk):
        sl = slice(start, start + chunk)
        lp = weights @ features[..., sl]  # (*b, K, n)
        e, total, m = G.shifted_exp(lp, -2, inplace=True)
        ll_sum = ll_sum + (total.log() + m).sum((-2, -1))
        R = e.div_(total)
        nk = nk + R.sum(-1)
        S1 = S1 + R @ Xc[..., sl, :]
        S2 = S2 + R @ moments[..., sl, :]
    nk = nk + 10 * eps
    mu = S1 / nk.unsqueeze(-1)
    S2 = S2.unflatten(-1, (D, D)) / nk[..., None, None]
    cov = S2 - mu.unsqueeze(-1) * mu.unsqueeze(-2)
    var = cov.diagonal(dim1=-2, dim2=-1)
    scale = S2.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True)
    if not bool((var * (1e-10 / (16 * D * eps)) > scale).all()):
        return None
    eye = torch.eye(D, dtype=Xc.dtype, device=Xc.device)
    L = G.cholesky(cov + reg_covar * eye, "covariances (increase reg_covar)")
    return ll_sum / N, (nk.log() - math.log(N), mu, L)


class CholeskyMixtureParameters:
    """Parameter views shared by every mixture module (GMM, TP-GMM, wrapped GMM).

    The module registers ``logits (..., K)``, ``means (..., K, D)`` and
    ``raw_scale_tril (..., K, D, D)`` as parameters; these properties map them to priors
    and Cholesky-parameterised covariances (positive diagonal by ``exp``, like
    ``torch.distributions.transform_to(constraints.lower_cholesky)``).
    """

    @property
    def log_weights(self) -> Tensor:
        """(..., K) ``log pi``."""
        return torch.log_softmax(self.logits, -1)

    @property
    def weights(self) -> Tensor:
        """(..., K) priors ``pi``."""
        return torch.softmax(self.logits, -1)

    @property
    def scale_tril(self) -> Tensor:
        """(..., K, D, D) lower Cholesky factors of the covariances."""
        return G.cholesky_from_unconstrained(self.raw_scale_tril)

    @property
    def covariances(self) -> Tensor:
        """(..., K, D, D)."""
        L = self.scale_tril
        return L @ L.transpose(-1, -2)

    @property
    def dtype(self) -> torch.dtype:
        """The parameters' dtype (that of ``means``)."""
        return self.means.dtype

    @torch.no_grad()
    def set_parameters(self, log_weights: Tensor, means: Tensor, scale_tril: Tensor):
        """Write parameters in place and mark the model fitted.

        Parameters
        ----------
        log_weights : Tensor (..., K)
            Log-priors; need not be normalised (they are stored as logits).
        means : Tensor (..., K, D)
            Component means.
        scale_tril : Tensor (..., K, D, D)
            Lower Cholesky factors of the covariances, positive diagonal (stored unconstrained,
            :func:`~torch_tpgmm.core.gaussian.unconstrained_from_cholesky`).

        Returns
        -------
        self
        """
        self.logits.copy_(log_weights)
        self.means.copy_(means)
        self.raw_scale_tril.copy_(G.unconstrained_from_cholesky(scale_tril))
        self._fitted = True
        return self


class GMM(BaseMixture, CholeskyMixtureParameters, nn.Module):
    """Gaussian mixture model ``p(x) = sum_i pi_i N(x | mu_i, Sigma_i)``, fitted by EM (2.8)-(2.10).

    Every argument is validated here (``ValueError`` naming it); ``get_params`` / ``set_params``
    as in scikit-learn (:mod:`torch_tpgmm.core.estimator`: changing ``n_components``,
    ``n_features`` or ``batch_shape`` un-fits the model). Built by the constructor the model is
    not fitted: methods that need parameters raise
    :class:`~torch_tpgmm.exceptions.NotFittedError` until ``fit``, ``from_parameters``,
    ``load_state_dict`` (of a fitted model) or ``load``. ``save(path)`` / ``GMM.load(path)``
    keep the hyperparameters with the weights (:mod:`torch_tpgmm.core.persistence`).

    Parameters
    ----------
    n_components : int
        K, the number of components (positive).
    n_features : int
        D, the data's dimension (positive).
    covariance_type : {"full", "diag"}, default "full"
        The structure EM fits (the parameters are stored as full Cholesky factors either way).
    init : {"kbins", "kmeans", "random", "none"}, default "kbins"
        ``"kbins"``: equal time slices of each demonstration given by ``lengths`` in ``fit`` (one
        demonstration if None); ``"kmeans"``: k-means++ and Lloyd; ``"random"``: random
        responsibilities; ``"none"``: warm start from the current, fitted parameters.
    max_iter : int, default :data:`~torch_tpgmm.mixtures.em.MAX_ITER`
        EM iterations at most; at the limit a :class:`~torch_tpgmm.exceptions.ConvergenceWarning`.
    tol : float, default 1e-6
        EM stops when the mean log-likelihood per datapoint changes by less than ``tol``.
    reg_covar : float, default 1e-6
        Added to the diagonal of every covariance after each M-step.
    n_init : int, default 1
        Restarts from successive draws of the initialiser; the best run is kept.
    n_iter_no_change : int, default :data:`~torch_tpgmm.mixtures.em.N_ITER_NO_CHANGE`
        EM also stops when the log-likelihood has not improved on its best by ``tol`` for this
        many consecutive iterations.
    keep : {"best", "last"}, default "best"
        Which iterate ``fit`` returns (the rule of :mod:`torch_tpgmm.mixtures.em`).
    random_state : None, int or torch.Generator, default None
        The initialiser's randomness (:func:`~torch_tpgmm.core.validation.check_random_state`).
        With a ``batch_shape`` an int seeds every member's own generator
        (:func:`~torch_tpgmm.mixtures.initialisation.member_generators`); a generator (or None,
        torch's global one) is drawn from by the members in turn.
    progress : bool, default False
        A tqdm progress bar during EM.
    batch_shape : sequence of int, default ()
        Leading dims of independent models (e.g. ``(64,)``): data for ``fit`` then has shape
        ``(*batch_shape, N, D)``; each member starts as its fit alone would (every ``init``,
        restarts included, with an int ``random_state``) and stops on its own (its parameters
        are frozen once converged), so a batched fit equals separate fits.
    dtype : torch.dtype, optional
        Of the parameters (default: torch's default); ``fit`` moves the module to the data's dtype.
    device : torch.device or str, optional
        Of the parameters; ``fit`` moves the module to the data's device.

    Raises
    ------
    ValueError
        Naming the hyperparameter that is out of range or of the wrong type.
    """

    _structural_params = ("n_components", "n_features", "batch_shape")

    def __init__(
        self,
        n_components: int,
        n_features: int,
        covariance_type: str = "full",
        init: str = "kbins",
        max_iter: int = MAX_ITER,
        tol: float = 1e-6,
        reg_covar: float = 1e-6,
        n_init: int = 1,
        n_iter_no_change: int = N_ITER_NO_CHANGE,
        keep: str = "best",
        random_state: int | torch.Generator | None = None,
        progress: bool = False,
        batch_shape: Sequence[int] = (),
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params["n_components"] = check_positive_int(params["n_components"], "n_components")
        params["n_features"] = check_positive_int(params["n_features"], "n_features")
        params["covariance_type"] = check_choice(params["covariance_type"], "covariance_type", COVARIANCE_TYPES)
        params["batch_shape"] = check_batch_shape(params["batch_shape"])
        return params

    def _build(self, dtype, device) -> None:
        kw = dict(dtype=dtype, device=device)
        K, D, b = self.n_components, self.n_features, self.batch_shape
        self.logits = nn.Parameter(torch.zeros(*b, K, **kw))
        self.means = nn.Parameter(torch.zeros(*b, K, D, **kw))
        self.raw_scale_tril = nn.Parameter(torch.zeros(*b, K, D, D, **kw))

    @classmethod
    def from_parameters(cls, weights: Tensor, means: Tensor, covariances: Tensor, **hyperparameters) -> "GMM":
        """A fitted GMM from its parameters.

        Parameters
        ----------
        weights : Tensor (*b, K)
            Priors, positive.
        means : Tensor (*b, K, D)
            Component means.
        covariances : Tensor (*b, K, D, D)
            Symmetric positive definite covariances.
        **hyperparameters
            Other constructor arguments (``init``, ``reg_covar``, ...) for later fits.

        Returns
        -------
        GMM
            With ``batch_shape = b`` and the dtype and device of ``means``.

        Raises
        ------
        ValueError
            Naming the argument on bad shapes, NaN/Inf, non-positive weights or covariances that are
            not positive definite.
        """
        weights, means, covariances = check_parameters(weights, means, covariances)
        if means.dim() < 2:
            raise ValueError(f"means: expected (*b, K, D), got {tuple(means.shape)}")
        K, D = means.shape[-2:]
        b = means.shape[:-2]
        check_parameter_shapes(weights, covariances, (*b, K), (*b, K, D, D))
        L = G.cholesky(covariances, "covariances")
        model = cls(K, D, batch_shape=b, dtype=means.dtype, device=means.device, **hyperparameters)
        return model.set_parameters(weights.log(), means, L)

    # ------------------------------------------------------------------ densities
    def _check(self, X: Tensor, name: str = "X") -> Tensor:
        return check_data(X, self.n_features, self.batch_shape, name=name, dtype=self.dtype, device=self.means.device)

    def component_log_prob(self, X: Tensor) -> Tensor:
        """Joint log-density of each datapoint and component, ``log pi_i + log N(x_n | mu_i, Sigma_i)``.

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Data.

        Returns
        -------
        Tensor (*b, N, K)

        Raises
        ------
        NotFittedError
            Before the model is fitted.
        """
        self._check_fitted("log_prob")
        return self.log_weights.unsqueeze(-2) + G.component_log_prob(X, self.means, self.scale_tril)

    def log_prob(self, X: Tensor) -> Tensor:
        """Log-density of each row, ``log sum_i pi_i N(x_n | mu_i, Sigma_i)``. Differentiable.

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Data, of the model's dtype and device.

        Returns
        -------
        Tensor (*b, N)

        Raises
        ------
        ValueError
            Naming ``X`` on a bad shape, dtype, device or NaN/Inf.
        """
        X = self._check(X)
        return G.logsumexp(self.component_log_prob(X), -1)

    def forward(self, X: Tensor) -> Tensor:
        """The module's forward: :meth:`log_prob`.

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Data.

        Returns
        -------
        Tensor (*b, N)
            The log-density of each row.
        """
        return self.log_prob(X)

    def score(self, X: Tensor):
        """Mean log-likelihood per datapoint.

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Data.

        Returns
        -------
        float or Tensor (*b,)
            A float for one model, a detached tensor for a batch of models
            (:func:`~torch_tpgmm.mixtures.base.scores`).
        """
        return scores(self.log_prob(X).mean(-1))

    @property
    def n_parameters(self) -> int:
        """Free parameters of one model, as scikit-learn's ``GaussianMixture._n_parameters``:
        ``K D (D+1)/2 + K D + K - 1`` (full covariances), ``2 K D + K - 1`` (diagonal)."""
        K, D = self.n_components, self.n_features
        cov = D * (D + 1) // 2 if self.covariance_type == "full" else D
        return K * cov + K * D + K - 1

    def bic(self, X: Tensor):
        """Bayesian information criterion ``-2 N score(X) + n_parameters log N`` (lower is better;
        scikit-learn's ``GaussianMixture.bic``).

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Data.

        Returns
        -------
        float or Tensor (*b,)
            A float for one model, a detached tensor for a batch.
        """
        score = self.score(X)  # validates X
        return -2 * X.shape[-2] * score + self.n_parameters * math.log(X.shape[-2])

    def aic(self, X: Tensor):
        """Akaike information criterion ``-2 N score(X) + 2 n_parameters`` (scikit-learn's
        ``GaussianMixture.aic``).

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Data.

        Returns
        -------
        float or Tensor (*b,)
            A float for one model, a detached tensor for a batch.
        """
        score = self.score(X)
        return -2 * X.shape[-2] * score + 2 * self.n_parameters

    def predict_proba(self, X: Tensor) -> Tensor:
        """Responsibilities ``gamma_ni`` (the E-step, (2.8) without transitions).

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Data.

        Returns
        -------
        Tensor (*b, N, K)
            Each row sums to one.
        """
        X = self._check(X)
        return G.softmax(self.component_log_prob(X), -1)

    # ------------------------------------------------------------------ EM
    def fit(self, X: Tensor, *, lengths: Sequence[int] | None = None, distributed: bool = False) -> "GMM":
        """Fit by EM (2.8)-(2.10) with the constructor's hyperparameters (the template of
        :class:`~torch_tpgmm.mixtures.base.BaseMixture`).

        Sets ``n_iter_`` (int, or (*b,) tensor when batched), ``converged_``,
        ``log_likelihood_history_`` ((n_iter + 1, *b) tensor: mean log-likelihood per datapoint of
        the initial parameters and after each iteration), ``best_log_likelihood_`` and
        ``lower_bound_`` (the returned parameters' value), ``reg_covar_`` and ``data_range_``
        ((*b, 2, D), the input range of :meth:`regress`).

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Data, ``N >= n_components``; ``b`` is the model's ``batch_shape``.
        lengths : sequence of int, optional
            The demonstrations' lengths (summing to N), for ``init="kbins"``; one demonstration if None.
        distributed : bool, default False
            Inside an initialised ``torch.distributed`` process group, X is this rank's shard (whole
            demonstrations; rank order is data order) and EM all-reduces the sufficient statistics
            (:mod:`torch_tpgmm.mixtures.distributed`): every rank gets the fit on all the shards.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X`` or ``lengths`` on bad data (the model is then unchanged).
        """
        if distributed is not False:
            from .streaming import fit_chunks
            return fit_chunks(self, [(X, lengths)], distributed=distributed, cache=True)
        X = check_data(X, self.n_features, self.batch_shape, name="X", min_points=self.n_components)
        lengths = check_lengths(lengths, X.shape[-2])
        return self._fit_em((X, lengths), X)

    def _em_prepare(self, data) -> _EMData:
        # EM is translation-equivariant: run it on centred data (smaller rounding in the
        # whitening products and the moment form of the covariances), shift back at the end.
        X, lengths = data
        shift = X.mean(-2, keepdim=True)  # (*b, 1, D)
        Xc = X - shift
        moments = features = x_sq_max = None
        if X.dtype == torch.float64 and self.covariance_type == "full":
            moments = (Xc.unsqueeze(-1) * Xc.unsqueeze(-2)).flatten(-2)  # (*b, N, D*D)
            if self.n_features <= 8:  # E-step by one GEMM on [x x^T, x, 1]
                features = quadratic_features(Xc)
                x_sq_max = Xc.pow(2).sum(-1).amax(-1)
        streamed = features is not None and X.shape[-2] > EM_CHUNK
        generators = initialisers.member_generators(self.random_state, self.batch_shape.numel()) \
            if self.batch_shape else None
        return _EMData(X, lengths, shift, Xc, moments, features, x_sq_max, streamed, generators)

    def _em_initial(self, d: _EMData, generator):
        # each member of a batch starts as its fit alone would (its own generator for an int random_state)
        R = initialisers.member_responsibilities(self.init, d.X, self.n_components, lengths=d.lengths,
                                                 generators=d.generators, random_state=generator)
        return em_m_step(d.Xc, R, self.reg_covar, self.covariance_type, d.moments)

    def _em_current(self, d: _EMData):
        kw = dict(dtype=d.X.dtype, device=d.X.device)
        return (self.log_weights.detach().to(**kw), self.means.detach().to(**kw) - d.shift,
                self.scale_tril.detach().to(**kw))

    def _em_e_step(self, d: _EMData, params):
        lw, mu, L = params
        if d.streamed:
            step = em_iteration_streamed(d.Xc, d.features, d.moments, d.x_sq_max, lw, mu, L, self.reg_covar)
            if step is not None:
                return step[0], step  # the M-step's statistics came with the E-step
        fast = em_e_step_quadratic(d.features, d.x_sq_max, lw, mu, L) if d.features is not None else None
        if fast is not None:
            resp, ll = fast  # (*b, K, N)
        else:
            resp, ll = em_e_step(d.Xc, lw, mu, L, centre=False)
            resp = resp.transpose(-1, -2).contiguous()
        return ll, resp

    def _em_m_step(self, d: _EMData, state):
        if isinstance(state, tuple):
            return state[1]
        return em_m_step(d.Xc, state, self.reg_covar, self.covariance_type, d.moments, component_major=True)

    def _em_store(self, d: _EMData, params) -> None:
        lw, mu, L = params
        self.set_parameters(lw, mu + d.shift, L)

    # ------------------------------------------------------------------ gradient refinement
    def refine(
        self,
        X: Tensor,
        *,
        steps: int = 100,
        lr: float = 1e-2,
        optimizer: str = "adam",
        sample_weight: Tensor | None = None,
    ) -> "GMM":
        """Gradient ascent on the (optionally weighted) mean log-likelihood.

        Optimises ``logits``, ``means`` and the unconstrained Cholesky tensor, so every covariance
        stays positive definite. The best parameters seen are kept, so the log-likelihood never ends
        below where it started. Sets ``refine_history_`` (objective per step).

        Parameters
        ----------
        X : Tensor (*b, N, D)
            Data (constants of the objective).
        steps : int, default 100
            Optimiser steps (>= 0).
        lr : float, default 1e-2
            Learning rate.
        optimizer : {"adam", "lbfgs"}, default "adam"
            The optimiser (:func:`~torch_tpgmm.mixtures.em.run_refinement`).
        sample_weight : Tensor (*b, N), optional
            Non-negative weights of the datapoints (normalised per model).

        Returns
        -------
        self

        Raises
        ------
        NotFittedError
            Before the model is fitted.
        ValueError
            Naming ``X``, ``steps``, ``lr``, ``optimizer`` or ``sample_weight`` when invalid.
        """
        self._check_fitted("refine")
        X = self._check(X).detach()  # the data are constants of the objective
        steps = check_positive_int(steps, "steps", allow_zero=True)
        if sample_weight is not None:
            sample_weight = check_sample_weight(sample_weight, X.shape[:-1], X).detach()
            w = sample_weight / sample_weight.sum(-1, keepdim=True)
        else:
            w = None

        def objective():
            lp = G.logsumexp(self.component_log_prob(X), -1)
            per_model = (lp * w).sum(-1) if w is not None else lp.mean(-1)
            return per_model.sum()

        run_refinement(self, objective, steps, lr, optimizer, self.progress)
        return self

    # ------------------------------------------------------------------ sampling / export
    @torch.no_grad()
    def sample(self, n: int, *, random_state: int | torch.Generator | None = None) -> Tensor:
        """Draw samples from the mixture.

        Parameters
        ----------
        n : int
            Samples per model (positive).
        random_state : None, int or torch.Generator, default None
            The randomness (:func:`~torch_tpgmm.core.validation.check_random_state`).

        Returns
        -------
        Tensor (*b, n, D)

        Raises
        ------
        ValueError
            Naming ``n`` or ``random_state`` when invalid.
        """
        self._check_fitted("sample")
        n = check_positive_int(n, "n")
        generator = as_generator(check_random_state(random_state))
        comp = torch.multinomial(
            self.weights.reshape(-1, self.n_components).cpu().double(), n, replacement=True, generator=generator
        ).to(self.means.device).reshape(*self.batch_shape, n)
        mu = torch.gather(self.means, -2, comp.unsqueeze(-1).expand(*comp.shape, self.n_features))
        L = self.scale_tril
        Lsel = torch.gather(L, -3, comp[..., None, None].expand(*comp.shape, self.n_features, self.n_features))
        eps = torch.randn(*comp.shape, self.n_features, 1, generator=generator, dtype=torch.float64, device="cpu").to(
            dtype=self.dtype, device=self.means.device
        )
        return mu + (Lsel @ eps).squeeze(-1)

    def as_distribution(self) -> torch.distributions.MixtureSameFamily:
        """An equivalent ``torch.distributions.MixtureSameFamily`` (differentiable).

        Returns
        -------
        torch.distributions.MixtureSameFamily
            Batch shape ``b``, event shape ``(D,)``.
        """
        self._check_fitted("as_distribution")
        D = torch.distributions
        return D.MixtureSameFamily(
            D.Categorical(logits=self.log_weights),
            D.MultivariateNormal(self.means, scale_tril=self.scale_tril),
        )

    # ------------------------------------------------------------------ GMR
    def regress(
        self,
        x_in: Tensor,
        input_dims: Sequence[int],
        output_dims: Sequence[int],
        *,
        covariance: str = "moment_matching",
        return_weights: bool = False,
    ):
        """GMR (2.29)-(2.31): the conditional ``p(x_O | x_I)`` at each query.

        A query outside the training range warns (:class:`~torch_tpgmm.exceptions.ExtrapolationWarning`,
        once per call).

        Parameters
        ----------
        x_in : Tensor (T, Di) or (*b, T, Di)
            Query inputs.
        input_dims : sequence of int
            The Di input features.
        output_dims : sequence of int
            The Do output features (disjoint from ``input_dims``).
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
            The output covariance estimator: exact moment matching, ``sum_i h_i Sigma_i`` (4.8) or
            ``sum_i h_i^2 Sigma_i`` (2.31) (:mod:`torch_tpgmm.mixtures.gmr`).
        return_weights : bool, default False
            Also return the activation weights ``h``.

        Returns
        -------
        mean : Tensor (*b, T, Do)
        covariance : Tensor (*b, T, Do, Do)
        h : Tensor (*b, T, K)
            Only with ``return_weights``.

        Raises
        ------
        ValueError
            Naming ``x_in``, ``input_dims``, ``output_dims`` or ``covariance`` when invalid.
        """
        self._check_fitted("regress")
        check_covariance(covariance)
        x_in = check_x_in(x_in, len(G.as_index(input_dims, self.n_features, "input_dims")), dtype=self.dtype,
                          device=self.means.device)
        check_extrapolation(x_in, getattr(self, "data_range_", None),
                            G.split_dims(input_dims, output_dims, self.n_features)[0], "GMM.regress")
        if not G.records_autograd(self.logits, self.means, self.raw_scale_tril, x_in):
            with torch.inference_mode():  # nothing to differentiate: less dispatch, normal tensors out
                out = self._regress(x_in, input_dims, output_dims, covariance, return_weights)
            return tuple(t.clone() for t in out)
        return self._regress(x_in, input_dims, output_dims, covariance, return_weights)

    def _regress(self, x_in, input_dims, output_dims, covariance, return_weights):
        if self.batch_shape:  # a query dim between the models' batch dims and K
            cm = conditional_mixture(None, self.means.unsqueeze(-3), self.covariances.unsqueeze(-4),
                                     input_dims, output_dims, log_weights=self.log_weights.unsqueeze(-2))
        else:
            cm = conditional_mixture(None, self.means, self.covariances, input_dims, output_dims,
                                     log_weights=self.log_weights)
        return cm(x_in, covariance=covariance, return_weights=return_weights)

    def extra_repr(self) -> str:
        """Returns
        -------
        str
            ``n_components``, ``n_features`` and a non-empty ``batch_shape``.
        """
        b = f", batch_shape={tuple(self.batch_shape)}" if self.batch_shape else ""
        return f"n_components={self.n_components}, n_features={self.n_features}{b}"
