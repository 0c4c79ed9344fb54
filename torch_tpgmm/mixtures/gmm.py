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
from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from . import initialisation as initialisers
from .gmr import conditional_mixture, COVARIANCE_TYPES
from .em import MAX_ITER, N_ITER_NO_CHANGE, check_em_options, fit_em, record_fit, run_refinement
from ..core.persistence import PersistentModel
from ..core.validation import (check_data, check_model_dtype, check_parameters, check_positive_int,
                               check_sample_weight, check_x_in, check_lengths)

__all__ = ["GMM", "CholeskyMixtureParameters", "em_m_step", "em_e_step", "em_e_step_quadratic", "quadratic_features"]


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


def em_e_step_quadratic(features: Tensor, x_sq_max: Tensor, log_weights: Tensor, means: Tensor, scale_tril: Tensor):
    """E-step in component-major layout from :func:`quadratic_features` (the fast path of EM).

    features (*b, D^2+D+1, N), x_sq_max (*b,) = max_n |x_n|^2 -> responsibilities
    (*b, K, N) and mean log-likelihood (*b,), or ``None`` when the rounding bound
    ``eps (|x|^2 + |mu|^2) tr(P)`` of the expanded quadratic form exceeds ``_QUADRATIC_TOL``
    (tight components far from the data's centre): the caller then uses :func:`em_e_step`.
    One GEMM replaces the whitening of every datapoint; reductions run over the leading
    component dimension, which is contiguous.
    """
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
    weights = torch.cat([-0.5 * P.flatten(-2), Pm, const.unsqueeze(-1) - 0.5 * c], -1)  # (*b, K, D^2+D+1)
    lp = weights @ features  # (*b, K, N)
    # logsumexp and responsibilities from one set of exponentials
    m = lp.amax(-2, keepdim=True)  # (*b, 1, N)
    e = lp.sub_(m).clamp_min_(G._EXP_FLOOR).exp_()
    total = e.sum(-2, keepdim=True)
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
    P = torch.cholesky_inverse(scale_tril)
    bound = eps * (x_sq_max.unsqueeze(-1) + means.pow(2).sum(-1)) * P.diagonal(dim1=-2, dim2=-1).sum(-1)
    if not bool((bound < _QUADRATIC_TOL).all()):
        return None
    Pm = (P @ means.unsqueeze(-1)).squeeze(-1)
    c = (Pm * means).sum(-1, keepdim=True)
    const = log_weights - 0.5 * D * G.LOG_2PI - G.half_log_det(scale_tril)
    weights = torch.cat([-0.5 * P.flatten(-2), Pm, const.unsqueeze(-1) - 0.5 * c], -1)  # (*b, K, F)
    nk = S1 = S2 = ll_sum = 0
    for start in range(0, N, chunk):
        sl = slice(start, start + chunk)
        lp = weights @ features[..., sl]  # (*b, K, n)
        m = lp.amax(-2, keepdim=True)
        e = lp.sub_(m).clamp_min_(G._EXP_FLOOR).exp_()
        total = e.sum(-2, keepdim=True)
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
        return self.means.dtype

    @torch.no_grad()
    def set_parameters(self, log_weights: Tensor, means: Tensor, scale_tril: Tensor):
        """Write parameters in place (``log_weights`` need not be normalised); returns self."""
        self.logits.copy_(log_weights)
        self.means.copy_(means)
        self.raw_scale_tril.copy_(G.unconstrained_from_cholesky(scale_tril))
        self._fitted = True
        return self


class GMM(PersistentModel, CholeskyMixtureParameters, nn.Module):
    """Gaussian mixture model ``p(x) = sum_i pi_i N(x | mu_i, Sigma_i)``.

    Args:
        n_components: K.
        n_features: D.
        batch_shape: leading dims of independent models (e.g. ``(64,)``): data for ``fit``
            then has shape ``(*batch_shape, N, D)``.
        dtype, device: of the parameters (default: torch defaults). ``fit`` moves the
            module to the data's dtype and device.

    Built by the constructor the model is not fitted: methods that need parameters raise
    :class:`~torch_tpgmm.exceptions.NotFittedError` until ``fit``, ``from_parameters``,
    ``load_state_dict`` (of a fitted model) or ``load``. ``save(path)`` / ``GMM.load(path)``
    keep the hyperparameters with the weights (:mod:`torch_tpgmm.core.persistence`).
    """

    _config_keys = ("n_components", "n_features", "batch_shape")

    def __init__(
        self,
        n_components: int,
        n_features: int,
        batch_shape: Sequence[int] = (),
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        self.n_components = check_positive_int(n_components, "n_components")
        self.n_features = check_positive_int(n_features, "n_features")
        self.batch_shape = torch.Size(batch_shape)
        kw = dict(dtype=check_model_dtype(dtype), device=device)
        K, D, b = self.n_components, self.n_features, self.batch_shape
        self.logits = nn.Parameter(torch.zeros(*b, K, **kw))
        self.means = nn.Parameter(torch.zeros(*b, K, D, **kw))
        self.raw_scale_tril = nn.Parameter(torch.zeros(*b, K, D, D, **kw))

    @classmethod
    def from_parameters(cls, weights: Tensor, means: Tensor, covariances: Tensor) -> "GMM":
        """Build a GMM from ``weights (*b, K)``, ``means (*b, K, D)``, ``covariances (*b, K, D, D)``."""
        weights, means, covariances = check_parameters(weights, means, covariances)
        if means.dim() < 2:
            raise ValueError(f"means: expected (*b, K, D), got {tuple(means.shape)}")
        K, D = means.shape[-2:]
        b = means.shape[:-2]
        if weights.shape != (*b, K):
            raise ValueError(f"weights: expected shape {(*b, K)}, got {tuple(weights.shape)}")
        if covariances.shape != (*b, K, D, D):
            raise ValueError(f"covariances: expected shape {(*b, K, D, D)}, got {tuple(covariances.shape)}")
        for name, t in (("weights", weights), ("means", means), ("covariances", covariances)):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name}: contains NaN or Inf")
        if bool((weights <= 0).any()):
            raise ValueError("weights: must be positive")
        L = G.cholesky(covariances, "covariances")
        model = cls(K, D, batch_shape=b, dtype=means.dtype, device=means.device)
        return model.set_parameters(weights.log(), means, L)

    # ------------------------------------------------------------------ densities
    def _check(self, X: Tensor, name: str = "X") -> Tensor:
        return check_data(X, self.n_features, self.batch_shape, name=name, dtype=self.dtype, device=self.means.device)

    def component_log_prob(self, X: Tensor) -> Tensor:
        """``log pi_i + log N(x_n | mu_i, Sigma_i)``: X (*b, N, D) -> (*b, N, K)."""
        self._check_fitted("log_prob")
        return self.log_weights.unsqueeze(-2) + G.component_log_prob(X, self.means, self.scale_tril)

    def log_prob(self, X: Tensor) -> Tensor:
        """Log-density of each row: X (*b, N, D) -> (*b, N)."""
        X = self._check(X)
        return G.logsumexp(self.component_log_prob(X), -1)

    def score(self, X: Tensor) -> Tensor:
        """Mean log-likelihood per datapoint: (*b,) tensor (a 0-dim tensor for one model)."""
        return self.log_prob(X).mean(-1)

    @property
    def n_parameters(self) -> int:
        """Free parameters of one model, as scikit-learn's ``GaussianMixture._n_parameters``
        (full covariances): ``K D (D+1)/2 + K D + K - 1``."""
        K, D = self.n_components, self.n_features
        return K * D * (D + 1) // 2 + K * D + K - 1

    def bic(self, X: Tensor) -> Tensor:
        """Bayesian information criterion ``-2 N score(X) + n_parameters log N`` (lower is
        better; scikit-learn's ``GaussianMixture.bic``): X (*b, N, D) -> (*b,)."""
        score = self.score(X)  # validates X
        return -2 * X.shape[-2] * score + self.n_parameters * math.log(X.shape[-2])

    def aic(self, X: Tensor) -> Tensor:
        """Akaike information criterion ``-2 N score(X) + 2 n_parameters`` (scikit-learn's
        ``GaussianMixture.aic``): X (*b, N, D) -> (*b,)."""
        score = self.score(X)
        return -2 * X.shape[-2] * score + 2 * self.n_parameters

    def predict_proba(self, X: Tensor) -> Tensor:
        """Responsibilities ``gamma_ni``: X (*b, N, D) -> (*b, N, K)."""
        X = self._check(X)
        return G.softmax(self.component_log_prob(X), -1)

    # ------------------------------------------------------------------ EM
    def _initial_responsibilities(self, X, init, lengths, generator):
        R = initialisers.responsibilities(init, X, self.n_components, lengths=lengths, generator=generator)
        return R.expand(*self.batch_shape, *R.shape) if init == "kbins" else R

    def fit(
        self,
        X: Tensor,
        *,
        init: str = "kbins",
        max_iter: int = MAX_ITER,
        tol: float = 1e-6,
        reg_covar: float = 1e-6,
        lengths: Sequence[int] | None = None,
        covariance_type: str = "full",
        seed: int | None = None,
        progress: bool = False,
        n_init: int = 1,
        n_iter_no_change: int = N_ITER_NO_CHANGE,
    ) -> "GMM":
        """Fit by EM. X (*b, N, D); returns ``self``.

        init: ``"kbins"`` (equal time slices of each demonstration given by ``lengths``;
        one demonstration if None), ``"kmeans"`` (k-means++ and Lloyd), ``"random"``, or
        ``"none"`` (warm start from the current parameters). ``n_init`` restarts from
        successive draws of the initialiser keep the best run (scikit-learn's semantics).
        Stops (``converged_``) when the mean log-likelihood changes by less than ``tol``, or
        has not improved on its best by ``tol`` for ``n_iter_no_change`` consecutive
        iterations, else at ``max_iter`` with a
        :class:`~torch_tpgmm.exceptions.ConvergenceWarning`; the parameters of the highest
        log-likelihood evaluated are kept (the rules of :mod:`torch_tpgmm.mixtures.em`).
        With a batch of models each stops on its own (its parameters are frozen once
        converged), so a batched fit equals separate fits.

        Sets ``n_iter_`` (int, or (*b,) tensor when batched), ``converged_``,
        ``log_likelihood_history_`` ((n_iter + 1, *b) tensor: mean log-likelihood per
        datapoint of the initial parameters and after each iteration),
        ``best_log_likelihood_`` and ``lower_bound_`` (the returned parameters' value).
        """
        # every check before the model changes (dtype/device follow X): a refused fit leaves it as it was
        X = check_data(X, self.n_features, self.batch_shape, name="X", min_points=self.n_components)
        max_iter, tol, reg_covar, n_iter_no_change, n_init = check_em_options(
            max_iter, tol, reg_covar, n_iter_no_change, n_init)
        if init not in ("kbins", "kmeans", "random", "none"):
            raise ValueError(f"init: expected 'kbins', 'kmeans', 'random' or 'none', got {init!r}")
        N, K = X.shape[-2], self.n_components
        lengths = check_lengths(lengths, N)
        if X.dtype != self.dtype or X.device != self.means.device:
            self.to(dtype=X.dtype, device=X.device)
        generator = torch.Generator().manual_seed(seed) if seed is not None else None
        self.reg_covar_ = float(reg_covar)
        with torch.no_grad():
            # EM is translation-equivariant: run it on centred data (smaller rounding in the
            # whitening products and the moment form of the covariances), shift back at the end.
            shift = X.mean(-2, keepdim=True)  # (*b, 1, D)
            Xc = X - shift
            moments = features = x_sq_max = None
            if X.dtype == torch.float64 and covariance_type == "full":
                moments = (Xc.unsqueeze(-1) * Xc.unsqueeze(-2)).flatten(-2)  # (*b, N, D*D)
                if self.n_features <= 8:  # E-step by one GEMM on [x x^T, x, 1]
                    features = quadratic_features(Xc)
                    x_sq_max = Xc.pow(2).sum(-1).amax(-1)
        streamed = features is not None and N > EM_CHUNK

        def initial():
            if init == "none":
                return self.log_weights.detach(), self.means.detach() - shift, self.scale_tril.detach()
            R = self._initial_responsibilities(X, init, lengths, generator)
            return em_m_step(Xc, R, reg_covar, covariance_type, moments)

        def e_step(params):
            lw, mu, L = params
            if streamed:
                step = em_iteration_streamed(Xc, features, moments, x_sq_max, lw, mu, L, reg_covar)
                if step is not None:
                    return step[0], step  # the M-step's statistics came with the E-step
            fast = em_e_step_quadratic(features, x_sq_max, lw, mu, L) if features is not None else None
            if fast is not None:
                resp, ll = fast  # (*b, K, N)
            else:
                resp, ll = em_e_step(Xc, lw, mu, L, centre=False)
                resp = resp.transpose(-1, -2).contiguous()
            return ll, resp

        def m_step(state):
            if isinstance(state, tuple):
                return state[1]
            return em_m_step(Xc, state, reg_covar, covariance_type, moments, component_major=True)

        result = fit_em(initial, e_step, m_step, n_init=n_init, batch_shape=self.batch_shape, progress=progress,
                        desc="EM", max_iter=max_iter, tol=tol, n_iter_no_change=n_iter_no_change)
        lw, mu, L = result.params
        self.set_parameters(lw, mu + shift, L)
        record_fit(self, result, max_iter, tol, n_iter_no_change)
        return self

    # ------------------------------------------------------------------ gradient refinement
    def refine(
        self,
        X: Tensor,
        steps: int = 100,
        lr: float = 1e-2,
        optimizer: str = "adam",
        sample_weight: Tensor | None = None,
        progress: bool = False,
    ) -> "GMM":
        """Gradient ascent on the (optionally weighted) mean log-likelihood.

        X (*b, N, D); sample_weight (*b, N) or None. Optimises ``logits``, ``means`` and
        the unconstrained Cholesky tensor with Adam or L-BFGS, so every covariance stays
        positive definite. The best parameters seen are kept, so the log-likelihood never
        ends below where it started. Sets ``refine_history_`` (objective per step).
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

        run_refinement(self, objective, steps, lr, optimizer, progress)
        return self

    # ------------------------------------------------------------------ sampling / export
    @torch.no_grad()
    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``n`` samples: (*b, n, D)."""
        self._check_fitted("sample")
        n = check_positive_int(n, "n")
        comp = torch.multinomial(
            self.weights.reshape(-1, self.n_components).cpu().double(), n, replacement=True, generator=generator
        ).to(self.means.device).reshape(*self.batch_shape, n)
        mu = torch.gather(self.means, -2, comp.unsqueeze(-1).expand(*comp.shape, self.n_features))
        L = self.scale_tril
        Lsel = torch.gather(L, -3, comp[..., None, None].expand(*comp.shape, self.n_features, self.n_features))
        eps = torch.randn(*comp.shape, self.n_features, 1, generator=generator, dtype=torch.float64).to(
            dtype=self.dtype, device=self.means.device
        )
        return mu + (Lsel @ eps).squeeze(-1)

    def as_distribution(self) -> torch.distributions.MixtureSameFamily:
        """An equivalent ``torch.distributions.MixtureSameFamily`` (differentiable)."""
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
        covariance_type: str = "moment",
        return_weights: bool = False,
    ):
        """GMR (2.29)-(2.31): ``p(x_O | x_I)``.

        x_in (T, Di) or (*b, T, Di) -> mean (*b, T, Do), covariance (*b, T, Do, Do)
        (and the weights h (*b, T, K) with ``return_weights``).
        """
        self._check_fitted("regress")
        if not G.records_autograd(self.logits, self.means, self.raw_scale_tril, x_in):
            with torch.inference_mode():  # nothing to differentiate: less dispatch, normal tensors out
                out = self._regress(x_in, input_dims, output_dims, covariance_type, return_weights)
            return tuple(t.clone() for t in out)
        return self._regress(x_in, input_dims, output_dims, covariance_type, return_weights)

    def _regress(self, x_in, input_dims, output_dims, covariance_type, return_weights):
        if covariance_type not in COVARIANCE_TYPES:
            raise ValueError(f"covariance_type: expected one of {COVARIANCE_TYPES}, got {covariance_type!r}")
        x_in = check_x_in(x_in, len(G.as_index(input_dims, self.n_features, "input_dims")), dtype=self.dtype,
                          device=self.means.device)
        if self.batch_shape:  # a query dim between the models' batch dims and K
            cm = conditional_mixture(None, self.means.unsqueeze(-3), self.covariances.unsqueeze(-4),
                                     input_dims, output_dims, log_weights=self.log_weights.unsqueeze(-2))
        else:
            cm = conditional_mixture(None, self.means, self.covariances, input_dims, output_dims,
                                     log_weights=self.log_weights)
        return cm(x_in, covariance_type=covariance_type, return_weights=return_weights)

    def extra_repr(self) -> str:
        b = f", batch_shape={tuple(self.batch_shape)}" if self.batch_shape else ""
        return f"n_components={self.n_components}, n_features={self.n_features}{b}"
