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
from ..mixtures.em import MAX_ITER, N_ITER_NO_CHANGE, check_em_options, fit_em, record_fit
from ..core.persistence import PersistentModel
from ..core.validation import as_tensor, check_data, check_int, check_lengths
from ..mixtures import initialisation as initialisers
from ..mixtures.gmr import regress as gmr_regress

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


def project(A: Tensor, b: Tensor, X: Tensor) -> Tensor:
    """Local coordinates ``A^{-1} (x - b)`` (a solve, or least squares for non-square ``A``).

    A (..., P, D, Dj), b (..., P, D), X (..., D) -> (..., P, Dj).
    """
    diff = (X.unsqueeze(-2) - b).unsqueeze(-1)
    if A.shape[-1] == A.shape[-2]:
        z, info = torch.linalg.solve_ex(A, diff)
        if bool((info != 0).any()) or not bool(torch.isfinite(z).all()):
            raise ValueError("frames.A: a frame is singular (cannot project into it)")
        return z.squeeze(-1)
    return torch.linalg.lstsq(A, diff).solution.squeeze(-1)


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


class PGMM(PersistentModel, nn.Module):
    """Standard PGMM, Table 3.3: ``mu_{n,i} = Z~_i [Q_n; 1]`` (3.10), constant ``Sigma_i``.

    ``PGMM(n_components, n_frames, n_features, features="pca"|"raw", ridge=1e-8)``.
    ``fit(X (N, D), frames (batch (N,) or ()), *, lengths=None)``;
    ``regress(x_in (T, Di), frames (batch (T,) or ()), input_dims, output_dims)``.

    Attributes after fit: ``weights (K,)``, ``coefficients (K, D, r + 1)`` (Z~ on the
    features), ``covariances (K, D, D)``, ``log_likelihood_history_``.
    """

    _config_keys = ("n_components", "n_frames", "n_features", "features", "ridge")
    _free_shape_keys = ("coefficients", "W")  # (K, D, r + 1) and (q, r): r is set by fit

    def __init__(self, n_components: int, n_frames: int, n_features: int, features: str = "pca",
                 ridge: float = 1e-8, dtype: torch.dtype | None = None, device=None) -> None:
        super().__init__()
        self.n_components = check_int(n_components, "n_components")
        self.n_frames = check_int(n_frames, "n_frames")
        self.n_features = check_int(n_features, "n_features")
        if features not in ("pca", "raw"):
            raise ValueError(f"features: expected 'pca' or 'raw', got {features!r}")
        if not (ridge >= 0):
            raise ValueError(f"ridge: must be >= 0, got {ridge!r}")
        self.features, self.ridge = features, float(ridge)
        fk = dict(dtype=dtype or torch.get_default_dtype(), device=device)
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
        """``Z~_i`` of (3.10) on the raw vector ``[Q; 1]``: (K, D, q + 1)."""
        Z = self.coefficients
        Zf, z0 = Z[..., :-1], Z[..., -1:]
        Zq = Zf @ self._feat.W.transpose(0, 1)  # (K, D, q)
        bias = z0 - Zq @ self._feat.center.unsqueeze(-1)
        return torch.cat([Zq, bias], -1)

    def centres(self, frames) -> Tensor:
        """(3.10) for every step: frames with batch (...) -> means (..., K, D)."""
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

    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None, init: str = "kbins",
            max_iter: int = MAX_ITER, tol: float = 1e-6, reg_covar: float = 1e-6, seed: int | None = None,
            n_init: int = 1, n_iter_no_change: int = N_ITER_NO_CHANGE, progress: bool = False) -> "PGMM":
        """EM of Wilson and Bobick (Table 3.3). X (N, D); frames with batch (N,) (or () if constant).

        init: ``"kbins"`` (time slices of each demonstration), ``"kmeans"``, ``"random"``.
        Returns ``self``. Stopping, best iterate, ``n_init`` and the recorded attributes
        (``log_likelihood_history_``: mean log-likelihood per datapoint of the initial
        parameters and after each iteration, ``n_iter_``, ``converged_``,
        ``best_log_likelihood_``) follow the rules of :mod:`torch_tpgmm.mixtures.em`.
        """

        max_iter, tol, reg_covar, n_iter_no_change, n_init = check_em_options(
            max_iter, tol, reg_covar, n_iter_no_change, n_init)
        if init not in initialisers.INITS:
            raise ValueError(f"init: expected one of {initialisers.INITS}, got {init!r}")
        X = check_data(X, self.n_features, min_points=self.n_components)
        N, K = X.shape[0], self.n_components
        A, b, _ = check_frames(frames, self.n_frames, self.n_features, n_rows=N)
        lengths = check_lengths(lengths, N)
        if X.dtype != self.dtype or X.device != self.scale_tril.device:
            self.to(dtype=X.dtype, device=X.device)
        Q = task_parameter_vector(A, b).to(X.dtype).expand(N, -1)
        with torch.no_grad():
            self._feat = _Features(Q.shape[-1], dtype=X.dtype, device=X.device).fit(Q, self.features)
            Om = self._omega(Q)
        gen = torch.Generator().manual_seed(seed) if seed is not None else None

        def initial():
            return self._m_step(X, Om, initialisers.responsibilities(init, X, K, lengths=lengths, generator=gen), reg_covar)

        def e_step(params):
            log_R, ll = self._log_resp(X, Om, params)
            return ll.mean(), log_R

        def m_step(log_R):
            return self._m_step(X, Om, log_R.exp(), reg_covar)

        result = fit_em(initial, e_step, m_step, n_init=n_init, progress=progress, desc="PGMM EM",
                        max_iter=max_iter, tol=tol, n_iter_no_change=n_iter_no_change)
        self.log_weights, self.coefficients, self.scale_tril = result.params
        record_fit(self, result, max_iter, tol, n_iter_no_change)
        self._mark_fitted()
        return self

    def log_prob(self, X: Tensor, frames) -> Tensor:
        """Log-density of each row under the mixture at its own task parameters: (N,)."""
        X = check_data(X, self.n_features)
        mu = self.centres(frames).expand(X.shape[0], self.n_components, self.n_features)
        return torch.logsumexp(self.log_weights + G.log_prob(X.unsqueeze(-2), mu, self.scale_tril), -1)

    def score(self, X: Tensor, frames) -> Tensor:
        """Mean log-likelihood per datapoint, ``mean_n log p(x_n | Q_n)`` under (3.10): scalar tensor."""
        return self.log_prob(X, frames).mean()

    def regress(self, x_in: Tensor, frames, input_dims, output_dims, covariance_type: str = "moment",
                return_weights: bool = False):
        """Table 3.3 reproduction: (3.10) then GMR (3.9).

        x_in (T, Di) (or (Di,)), frames with batch (T,) or () -> mean (T, Do), cov (T, Do, Do).
        """

        mu = self.centres(frames)  # (..., K, D)
        x_in = as_tensor(x_in, "x_in")
        return gmr_regress(self.weights, mu, self.covariances, x_in.to(self.dtype), input_dims, output_dims,
                           covariance_type=covariance_type, return_weights=return_weights)

    def extra_repr(self) -> str:
        return f"n_components={self.n_components}, n_frames={self.n_frames}, n_features={self.n_features}, features={self.features!r}"
