"""Standard parametric GMM (Wilson and Bobick 1999), thesis 2.2.5, Table 3.3, (3.10).

The centres are linear in the task parameters, the covariances are constant:

    mu_{n,i} = Z~_i [Q_n; 1]                                             (3.10)
    xi_n ~ sum_i pi_i N(mu_{n,i}, Sigma_i)

with ``Q_n`` the task-parameter vector of datapoint ``n`` (the frames ``{A_{n,j}, b_{n,j}}``
concatenated, Table 3.3). EM (the GMM version of the PHMM's Baum-Welch, without
transition and initial-state probabilities, 2.2.5):

- E-step ``gamma_{n,i} ∝ pi_i N(xi_n | Z~_i Omega_n, Sigma_i)`` with ``Omega_n = [Q_n; 1]``;
- M-step ``Z~_i = (sum_n gamma_ni xi_n Omega_n^T)(sum_n gamma_ni Omega_n Omega_n^T + lambda I)^{-1}``,
  ``Sigma_i = sum_n gamma_ni (xi_n - mu_ni)(xi_n - mu_ni)^T / sum_n gamma_ni + reg_covar I``,
  ``pi_i = sum_n gamma_ni / N``.

With ``lambda = 0`` this is exact EM (monotone). Task-parameter vectors are usually highly
redundant (a fixed frame is constant; a rotation has 4 entries and 1 degree of freedom),
and there are only as many distinct ones as demonstrations, so by default ``Q`` is first
reduced to its principal components on the training data (centred, directions with
non-negligible variance kept, scaled to unit variance): ``features="pca"``. The model is
still linear in ``Q``, as (3.10) asks; ``Z~`` in raw coordinates is available as
``raw_coefficients()``.

This module also holds the frame helpers shared by the frame-based baselines.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..core.validation import check_choice, check_data, check_float, check_int, check_lengths, check_x_in
from ..mixtures import initialisation as initialisers
from ..mixtures.base import BaseMixture, scores
from ..mixtures.em import MAX_ITER, N_ITER_NO_CHANGE
from ..mixtures.gmr import check_covariance, check_extrapolation, regress as gmr_regress

__all__ = ["PGMM", "check_frames", "task_parameter_vector"]


# ---------------------------------------------------------------------- frame helpers
def check_frames(frames, n_frames: int, n_features: int, name: str = "frames", require_all: bool = True,
                 n_rows: int | None = None):
    """Validate a ``tg.Frames``-like object and return ``(A (..., P, D, Dj), b (..., P, D), mask (..., P))``.

    Every entry of ``A`` and ``b`` must be finite where the frame is observed. With
    ``require_all`` (the baselines have no notion of a missing frame) every frame must be
    observed. With ``n_rows = N`` the frames are those of data ``X (N, D)``: batch shape ()
    (the same frames for every row) or (N,) (one set per row).
    """
    A = getattr(frames, "A", None)
    b = getattr(frames, "b", None)
    if not torch.is_tensor(A) or not torch.is_tensor(b):
        raise ValueError(f"{name}: expected a tg.Frames (with tensors .A and .b), got {type(frames).__name__}")
    if A.dim() < 3 or A.shape[-3] != n_frames or A.shape[-2] != n_features:
        raise ValueError(f"{name}.A: expected shape (..., {n_frames}, {n_features}, Dj), got {tuple(A.shape)}")
    if b.shape[-2:] != (n_frames, n_features) or b.shape[:-2] != A.shape[:-3]:
        raise ValueError(f"{name}.b: expected shape {tuple(A.shape[:-3]) + (n_frames, n_features)}, got {tuple(b.shape)}")
    mask = getattr(frames, "mask", None)
    if mask is None:
        mask = torch.ones(A.shape[:-2], dtype=torch.bool, device=A.device)
    else:
        mask = torch.as_tensor(mask, device=A.device).to(torch.bool).expand(A.shape[:-2])
    if require_all and not bool(mask.all()):
        raise ValueError(f"{name}.mask: this model needs every frame observed at every step")
    if not bool(torch.isfinite(A[mask]).all()) or not bool(torch.isfinite(b[mask]).all()):
        raise ValueError(f"{name}: A or b contains NaN or Inf where the frame is observed")
    if n_rows is not None and A.shape[:-3] not in (torch.Size([]), torch.Size([n_rows])):
        raise ValueError(f"{name}: batch shape must be () or ({n_rows},) for X with {n_rows} rows, got {tuple(A.shape[:-3])}")
    return A, b, mask


def task_parameter_vector(A: Tensor, b: Tensor) -> Tensor:
    """Concatenate ``{A_j, b_j}_{j=1..P}`` into ``Q`` (Table 3.3): A (..., P, D, Dj), b (..., P, D) -> (..., P (D Dj + D))."""
    return torch.cat([A.flatten(-2), b], -1).flatten(-2)


class _Features(nn.Module):
    """Affine map of task-parameter vectors to features: ``f = (Q - center) @ W`` (q -> r)."""

    def __init__(self, q: int, dtype=None, device=None):
        super().__init__()
        fk = dict(dtype=dtype, device=device)
        self.register_buffer("center", torch.zeros(q, **fk))
        self.register_buffer("W", torch.eye(q, **fk))

    def fit(self, Q: Tensor, mode: str, rtol: float = 1e-6) -> "_Features":
        q = Q.shape[-1]
        if mode == "raw":
            self.center = torch.zeros(q, dtype=Q.dtype, device=Q.device)
            self.W = torch.eye(q, dtype=Q.dtype, device=Q.device)
            return self
        # in float64 whatever the data's dtype: a direction of rounding-noise variance
        # that survived the threshold would be whitened into a huge feature
        Qd = Q.double()
        c = Qd.mean(0)
        _, S, Vh = torch.linalg.svd(Qd - c, full_matrices=False)
        n = Q.shape[0]
        std = S / math.sqrt(max(n, 1))
        rtol = max(rtol, 1e3 * torch.finfo(Q.dtype).eps)
        keep = std > rtol * max(float(std.max()) if std.numel() else 0.0, 1e-300)
        keep &= std > 1e-12
        self.center = c.to(Q.dtype)
        # (q, r): whitened principal directions (contiguous: a loaded copy computes the same bits)
        self.W = (Vh[keep].transpose(0, 1) / std[keep]).to(Q.dtype).contiguous()
        return self

    def forward(self, Q: Tensor) -> Tensor:
        return (Q - self.center) @ self.W


class PGMM(BaseMixture, nn.Module):
    """Standard parametric GMM (Wilson and Bobick 1999; thesis 2.2.5, Table 3.3):
    ``mu_{n,i} = Z~_i [Q_n; 1]`` (3.10), constant ``Sigma_i``.

    Attributes after fit: ``weights (K,)``, ``coefficients (K, D, r + 1)`` (Z~ on the features),
    ``covariances (K, D, D)``, ``log_likelihood_history_``.

    Parameters
    ----------
    n_components : int
        K.
    n_frames : int
        P.
    n_features : int
        D.
    features : {"pca", "raw"}, default "pca"
        The task-parameter vectors reduced to their whitened principal components on the
        training data (module docstring), or as they are.
    ridge : float, default 1e-8
        ``lambda`` of the M-step's least squares (0: exact EM), >= 0.
    init : {"kbins", "kmeans", "random"}, default "kbins"
        Time slices of each demonstration, k-means, random (no warm start).
    max_iter, tol, reg_covar, n_init, n_iter_no_change, keep, random_state, progress
        As :class:`torch_tpgmm.GMM`.
    dtype : torch.dtype, optional
    device : torch.device or str, optional
        Of the parameters; ``fit`` moves the module to the data's.

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    _structural_params = ("n_components", "n_frames", "n_features")
    _free_shape_keys = ("coefficients", "W")  # (K, D, r + 1) and (q, r): r is set by fit
    _warm_start = False  # the feature map of the task parameters is refitted with every fit
    _em_desc = "PGMM EM"

    def __init__(self, n_components: int, n_frames: int, n_features: int, features: str = "pca",
                 ridge: float = 1e-8, init: str = "kbins", max_iter: int = MAX_ITER, tol: float = 1e-6,
                 reg_covar: float = 1e-6, n_init: int = 1, n_iter_no_change: int = N_ITER_NO_CHANGE,
                 keep: str = "best", random_state: int | torch.Generator | None = None, progress: bool = False,
                 dtype: torch.dtype | None = None, device=None) -> None:
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        for k in ("n_components", "n_frames", "n_features"):
            params[k] = check_int(params[k], k)
        params["features"] = check_choice(params["features"], "features", ("pca", "raw"))
        params["ridge"] = check_float(params["ridge"], "ridge", minimum=0.0)
        return params

    def _build(self, dtype, device) -> None:
        fk = dict(dtype=dtype, device=device)
        K, D = self.n_components, self.n_features
        self.register_buffer("log_weights", torch.full((K,), -math.log(K), **fk))
        self.register_buffer("coefficients", torch.zeros(K, D, 1, **fk))
        self.register_buffer("scale_tril", torch.eye(D, **fk).expand(K, D, D).clone())
        self._feat: _Features | None = None

    # ------------------------------------------------------------------ parameters
    @property
    def weights(self) -> Tensor:
        """Priors ``pi_i`` (K,)."""
        return self.log_weights.exp()

    @property
    def covariances(self) -> Tensor:
        """``Sigma_i = L_i L_i^T`` (K, D, D), shared by every task parameter (3.10)."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    @property
    def dtype(self):
        """The dtype of the parameters."""
        return self.scale_tril.dtype

    def _before_load(self, state_dict) -> None:
        if self._feat is None and "_feat.center" in state_dict:  # the feature map is built by fit
            c = state_dict["_feat.center"]
            self._feat = _Features(c.shape[-1], dtype=c.dtype, device=c.device)
        super()._before_load(state_dict)

    def _omega(self, Q: Tensor) -> Tensor:
        """``Omega = [features(Q); 1]``: (..., q) -> (..., r + 1)."""
        f = self._feat(Q)
        return torch.cat([f, f.new_ones(*f.shape[:-1], 1)], -1)  # (works with r = 0 features too)

    def raw_coefficients(self) -> Tensor:
        """``Z~_i`` of (3.10) on the raw vector ``[Q; 1]`` (the feature map folded in).

        Returns
        -------
        Tensor (K, D, q + 1)
        """
        Z = self.coefficients
        Zf, z0 = Z[..., :-1], Z[..., -1:]
        Zq = Zf @ self._feat.W.transpose(0, 1)  # (K, D, q)
        bias = z0 - Zq @ self._feat.center.unsqueeze(-1)
        return torch.cat([Zq, bias], -1)

    def centres(self, frames) -> Tensor:
        """The centres (3.10) ``mu_{n,i} = Z~_i [Q_n; 1]`` for every entry of the frames.

        Parameters
        ----------
        frames : Frames
            Every frame observed; any leading dims (...).

        Returns
        -------
        Tensor (..., K, D)

        Raises
        ------
        ValueError
            Naming ``frames``.
        """
        self._check_fitted("regress")
        A, b, _ = check_frames(frames, self.n_frames, self.n_features)
        om = self._omega(task_parameter_vector(A, b).to(self.dtype))  # (..., r+1)
        return (self.coefficients @ om.unsqueeze(-2).unsqueeze(-1)).squeeze(-1)  # (..., K, D)

    # ------------------------------------------------------------------ EM
    def _log_resp(self, X: Tensor, Om: Tensor, params):
        """E-step: log responsibilities (N, K) and log-likelihoods (N,) of ``params = (log_weights, Z, L)``."""
        log_w, Z, L = params
        mu = torch.einsum("kdr,nr->nkd", Z, Om)  # (N, K, D) (3.10)
        lp = log_w + G.log_prob(X.unsqueeze(-2), mu, L)  # (N, K)
        ll = torch.logsumexp(lp, -1, keepdim=True)
        return lp - ll, ll.squeeze(-1)

    def _m_step(self, X: Tensor, Om: Tensor, R: Tensor, reg_covar: float):
        N, D = X.shape
        r1 = Om.shape[-1]
        eps = 10 * torch.finfo(X.dtype).eps
        nk = R.sum(0) + eps  # (K,)
        # weighted least squares per component: Z_i = (sum g x om^T)(sum g om om^T + lambda I)^-1
        OO = torch.einsum("nk,nr,ns->krs", R, Om, Om)  # (K, r1, r1)
        XO = torch.einsum("nk,nd,nr->kdr", R, X, Om)  # (K, D, r1)
        eye = torch.eye(r1, dtype=X.dtype, device=X.device)
        reg = self.ridge * nk[:, None, None] * eye
        reg[:, -1, -1] = 0.0  # never shrink the offset
        # minimum-norm solution (pseudo-inverse): redundant task parameters (constant or
        # collinear entries) make the normal matrix singular
        rtol = max(1e-10, 1e3 * torch.finfo(X.dtype).eps)  # float32: rounding-level directions are rank-deficient
        Z = XO @ torch.linalg.pinv(OO + reg, hermitian=True, rtol=rtol)  # (K, D, r1)
        mu = torch.einsum("kdr,nr->nkd", Z, Om)
        diff = X.unsqueeze(1) - mu  # (N, K, D)
        cov = torch.einsum("nk,nkd,nke->kde", R, diff, diff) / nk[:, None, None]
        cov = cov + reg_covar * torch.eye(D, dtype=X.dtype, device=X.device)
        L = G.cholesky(cov, "covariances (increase reg_covar)")
        log_w = nk.log() - math.log(N)
        return log_w, Z, L

    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None) -> "PGMM":
        """EM of Wilson and Bobick (Table 3.3, (3.10)) under the EM template of
        :class:`~torch_tpgmm.mixtures.base.BaseMixture`.

        Stopping, ``keep``, ``n_init`` and the recorded attributes (``log_likelihood_history_``,
        ``n_iter_``, ``converged_``, ``best_log_likelihood_``, ``data_range_``) follow the rules of
        :mod:`torch_tpgmm.mixtures.em`.

        Parameters
        ----------
        X : Tensor (N, D)
        frames : Frames
            Every frame observed; leading dims (N,) or ().
        lengths : sequence of int, optional
            Demonstration lengths for ``init="kbins"``.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X``, ``frames`` or ``lengths``.
        """
        X = check_data(X, self.n_features, min_points=self.n_components)
        N = X.shape[0]
        A, b, _ = check_frames(frames, self.n_frames, self.n_features, n_rows=N)
        lengths = check_lengths(lengths, N)
        Q = task_parameter_vector(A, b).to(X.dtype).expand(N, -1)
        with torch.no_grad():
            feat = _Features(Q.shape[-1], dtype=X.dtype, device=X.device).fit(Q, self.features)
            Om = torch.cat([feat(Q), Q.new_ones(N, 1)], -1)
        return self._fit_em((X, Om, lengths, feat), X)

    def _em_initial(self, state, generator):
        X, Om, lengths, _ = state
        R = initialisers.responsibilities(self.init, X, self.n_components, lengths=lengths, random_state=generator)
        return self._m_step(X, Om, R, self.reg_covar)

    def _em_e_step(self, state, params):
        log_R, ll = self._log_resp(state[0], state[1], params)
        return ll.mean(), log_R

    def _em_m_step(self, state, log_R):
        return self._m_step(state[0], state[1], log_R.exp(), self.reg_covar)

    def _em_store(self, state, params) -> None:
        self._feat = state[3]
        self.log_weights, self.coefficients, self.scale_tril = params

    def log_prob(self, X: Tensor, frames) -> Tensor:
        """Log-density of each row under the mixture at its own task parameters (3.10).

        Parameters
        ----------
        X : Tensor (N, D)
        frames : Frames
            Every frame observed; leading dims (N,) or ().

        Returns
        -------
        Tensor (N,)
        """
        X = check_data(X, self.n_features)
        mu = self.centres(frames).expand(X.shape[0], self.n_components, self.n_features)
        return torch.logsumexp(self.log_weights + G.log_prob(X.unsqueeze(-2), mu, self.scale_tril), -1)

    def score(self, X: Tensor, frames) -> float:
        """Mean log-likelihood per datapoint, ``mean_n log p(x_n | Q_n)`` under (3.10).

        Parameters
        ----------
        X : Tensor (N, D)
        frames : Frames
            Every frame observed; leading dims (N,) or ().

        Returns
        -------
        float
        """
        return scores(self.log_prob(X, frames).mean())

    def regress(self, x_in: Tensor, frames, input_dims, output_dims, *, covariance: str = "moment_matching",
                return_weights: bool = False):
        """Table 3.3 reproduction: the centres (3.10), then GMR (3.9).

        A query outside the training range warns (:class:`~torch_tpgmm.exceptions.ExtrapolationWarning`).

        Parameters
        ----------
        x_in : Tensor (T, Di) or (Di,)
        frames : Frames
            Leading dims (T,) or ().
        input_dims, output_dims : sequence of int
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
            The output covariance estimator (:func:`torch_tpgmm.mixtures.gmr.regress`).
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
            Naming ``x_in``, ``frames``, the dims or ``covariance``.
        """
        check_covariance(covariance)  # every argument checked before the extrapolation warning
        mu = self.centres(frames)  # (..., K, D)
        x_in = check_x_in(x_in, len(G.as_index(input_dims, self.n_features, "input_dims")), min_dim=1)
        check_extrapolation(x_in, getattr(self, "data_range_", None),
                            G.split_dims(input_dims, output_dims, self.n_features)[0], "PGMM.regress")
        return gmr_regress(self.weights, mu, self.covariances, x_in.to(self.dtype), input_dims, output_dims,
                           covariance=covariance, return_weights=return_weights)

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        return f"n_components={self.n_components}, n_frames={self.n_frames}, n_features={self.n_features}, features={self.features!r}"
