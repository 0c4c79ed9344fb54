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

A batch of independent PGMMs (``PGMM(K, P, D, batch_shape=b)``, as :class:`~torch_tpgmm.GMM`'s
``batch_shape``) is fitted in one call on ``X (*b, N, D)`` with frames of leading dims ``(*b,)``
(fixed per member) or ``(*b, N)`` (per datapoint), ``lengths`` shared: each member's feature map is
fitted on its own task parameters (as its fit alone; members with fewer principal directions get
zero features up to the largest count ``r``, which change neither its E- nor its M-step), the E-
and M-steps are one batched computation, and each member stops on its own (the EM driver freezes
it), so member ``i`` equals the fit of ``X[i]``, ``frames[i]`` alone.

This module also holds the frame helpers shared by the frame-based baselines.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..core.validation import (check_batch_shape, check_choice, check_data, check_float, check_lengths,
                               check_positive_ints, check_x_in)
from ..mixtures import initialisation as initialisers
from ..mixtures.base import BaseMixture, scores
from ..mixtures.em import MAX_ITER, N_ITER_NO_CHANGE
from ..mixtures.gmr import check_covariance, check_extrapolation, regress as gmr_regress

__all__ = ["PGMM", "check_frames", "task_parameter_vector"]


# ---------------------------------------------------------------------- frame helpers
def check_frames(frames, n_frames: int, n_features: int, name: str = "frames", require_all: bool = True,
                 n_rows: int | None = None, batch_shape: Sequence[int] = ()):
    """Validate a ``tg.Frames``-like object and return ``(A (..., P, D, Dj), b (..., P, D), mask (..., P))``.

    Every entry of ``A`` and ``b`` must be finite where the frame is observed. With
    ``require_all`` (the baselines have no notion of a missing frame) every frame must be
    observed. With ``n_rows = N`` the frames are those of data ``X (*batch_shape, N, D)``: leading
    dims ``batch_shape`` (the same frames for every row) or ``(*batch_shape, N)`` (one set per row).

    Parameters
    ----------
    frames : Frames
        With tensors ``A (..., P, D, Dj)``, ``b (..., P, D)`` and optionally ``mask (..., P)``.
    n_frames, n_features : int
        P and D.
    name : str, default "frames"
        The argument's name, for the messages.
    require_all : bool, default True
        Every frame must be observed.
    n_rows : int, optional
        N, the rows of the data the frames belong to.
    batch_shape : sequence of int, default ()
        Leading dims of a batch of independent models (with ``n_rows``).

    Returns
    -------
    A : Tensor (..., P, D, Dj)
    b : Tensor (..., P, D)
    mask : Tensor (..., P) of bool

    Raises
    ------
    ValueError
        Naming ``frames`` (or its ``.A``, ``.b``, ``.mask``).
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
    bs = torch.Size(batch_shape)
    if n_rows is not None and A.shape[:-3] not in (bs, bs + torch.Size([n_rows])):
        raise ValueError(f"{name}: batch shape must be {tuple(bs)} or {tuple(bs) + (n_rows,)} for X with {n_rows} "
                         f"rows, got {tuple(A.shape[:-3])}")
    return A, b, mask


def task_parameter_vector(A: Tensor, b: Tensor) -> Tensor:
    """Concatenate ``{A_j, b_j}_{j=1..P}`` into ``Q`` (Table 3.3): A (..., P, D, Dj), b (..., P, D) -> (..., P (D Dj + D))."""
    return torch.cat([A.flatten(-2), b], -1).flatten(-2)


class _Features(nn.Module):
    """Affine map of task-parameter vectors to features: ``f = (Q - center) @ W`` (q -> r); for a
    batch of models ``center (*b, q)`` and ``W (*b, q, r)``, one map per member."""

    def __init__(self, q: int, dtype=None, device=None, batch_shape: Sequence[int] = ()):
        super().__init__()
        fk = dict(dtype=dtype, device=device)
        self.register_buffer("center", torch.zeros(*batch_shape, q, **fk))
        self.register_buffer("W", torch.eye(q, **fk).expand(*batch_shape, q, q).clone())

    @classmethod
    def fit_members(cls, Q: Tensor, mode: str) -> "_Features":
        """One map per member, each fitted on its own vectors as :meth:`fit` (Q (*b, N, q)); the
        members' ``W`` padded with zero columns to the largest ``r``."""
        b, q = Q.shape[:-2], Q.shape[-1]
        maps = [cls(q, dtype=Q.dtype, device=Q.device).fit(Qi, mode) for Qi in Q.reshape(-1, *Q.shape[-2:])]
        r = max(m.W.shape[-1] for m in maps)
        out = cls(q, dtype=Q.dtype, device=Q.device, batch_shape=b)
        out.center = torch.stack([m.center for m in maps]).reshape(*b, q)
        out.W = torch.stack([nn.functional.pad(m.W, (0, r - m.W.shape[-1])) for m in maps]).reshape(*b, q, r)
        return out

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
        if self.center.dim() == 1:
            return (Q - self.center) @ self.W
        b = self.center.shape[:-1]  # Q (*b, ..., q): every member's vectors through its own map
        f = (Q.reshape(*b, -1, Q.shape[-1]) - self.center.unsqueeze(-2)) @ self.W
        return f.reshape(*Q.shape[:-1], self.W.shape[-1])


class PGMM(BaseMixture, nn.Module):
    """Standard parametric GMM (Wilson and Bobick 1999; thesis 2.2.5, Table 3.3):
    ``mu_{n,i} = Z~_i [Q_n; 1]`` (3.10), constant ``Sigma_i``.

    Attributes after fit: ``weights (*b, K)``, ``coefficients (*b, K, D, r + 1)`` (Z~ on the features),
    ``covariances (*b, K, D, D)``, ``log_likelihood_history_`` (``b`` the ``batch_shape``, empty for one model).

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
        As :class:`torch_tpgmm.GMM`. With a ``batch_shape`` an int ``random_state`` seeds every
        member's own generator (each member starts as its fit alone would).
    batch_shape : sequence of int, default ()
        Leading dims of independent PGMMs (the module docstring): ``fit`` then takes
        ``X (*batch_shape, N, D)`` and frames of leading dims ``batch_shape`` or ``(*batch_shape, N)``;
        each member stops on its own, so a batched fit equals separate fits. ``centres``,
        ``log_prob``, ``score`` and ``raw_coefficients`` serve a batch too; ``regress`` takes one model.
    dtype : torch.dtype, optional
    device : torch.device or str, optional
        Of the parameters; ``fit`` moves the module to the data's.

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    _structural_params = ("n_components", "n_frames", "n_features", "batch_shape")
    _free_shape_keys = ("coefficients", "W")  # (*b, K, D, r + 1) and (*b, q, r): r is set by fit
    _warm_start = False  # the feature map of the task parameters is refitted with every fit
    _em_desc = "PGMM EM"

    def __init__(self, n_components: int, n_frames: int, n_features: int, features: str = "pca",
                 ridge: float = 1e-8, init: str = "kbins", max_iter: int = MAX_ITER, tol: float = 1e-6,
                 reg_covar: float = 1e-6, n_init: int = 1, n_iter_no_change: int = N_ITER_NO_CHANGE,
                 keep: str = "best", random_state: int | torch.Generator | None = None, progress: bool = False,
                 batch_shape: Sequence[int] = (), dtype: torch.dtype | None = None, device=None) -> None:
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params.update(check_positive_ints(params, ("n_components", "n_frames", "n_features")))
        params["features"] = check_choice(params["features"], "features", ("pca", "raw"))
        params["ridge"] = check_float(params["ridge"], "ridge", minimum=0.0)
        params["batch_shape"] = check_batch_shape(params["batch_shape"])
        return params

    def _build(self, dtype, device) -> None:
        fk = dict(dtype=dtype, device=device)
        K, D, b = self.n_components, self.n_features, self.batch_shape
        self.register_buffer("log_weights", torch.full((*b, K), -math.log(K), **fk))
        self.register_buffer("coefficients", torch.zeros(*b, K, D, 1, **fk))
        self.register_buffer("scale_tril", torch.eye(D, **fk).expand(*b, K, D, D).clone())
        self._feat: _Features | None = None

    # ------------------------------------------------------------------ parameters
    @property
    def weights(self) -> Tensor:
        """Priors ``pi_i`` (*b, K)."""
        return self.log_weights.exp()

    @property
    def covariances(self) -> Tensor:
        """``Sigma_i = L_i L_i^T`` (*b, K, D, D), shared by every task parameter (3.10)."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    @property
    def dtype(self):
        """The dtype of the parameters."""
        return self.scale_tril.dtype

    def _before_load(self, state_dict) -> None:
        if self._feat is None and "_feat.center" in state_dict:  # the feature map is built by fit
            c = state_dict["_feat.center"]
            self._feat = _Features(c.shape[-1], dtype=c.dtype, device=c.device, batch_shape=c.shape[:-1])
        super()._before_load(state_dict)

    def _omega(self, Q: Tensor) -> Tensor:
        """``Omega = [features(Q); 1]``: (..., q) -> (..., r + 1)."""
        f = self._feat(Q)
        return torch.cat([f, f.new_ones(*f.shape[:-1], 1)], -1)  # (works with r = 0 features too)

    def raw_coefficients(self) -> Tensor:
        """``Z~_i`` of (3.10) on the raw vector ``[Q; 1]`` (the feature map folded in).

        Returns
        -------
        Tensor (*b, K, D, q + 1)
        """
        Z = self.coefficients
        Zf, z0 = Z[..., :-1], Z[..., -1:]
        Wt, c = self._feat.W.transpose(-1, -2), self._feat.center.unsqueeze(-1)  # (*b, r, q), (*b, q, 1)
        if self.batch_shape:  # over the components
            Wt, c = Wt.unsqueeze(-3), c.unsqueeze(-3)
        Zq = Zf @ Wt  # (*b, K, D, q)
        bias = z0 - Zq @ c
        return torch.cat([Zq, bias], -1)

    def centres(self, frames) -> Tensor:
        """The centres (3.10) ``mu_{n,i} = Z~_i [Q_n; 1]`` for every entry of the frames.

        Parameters
        ----------
        frames : Frames
            Every frame observed; any leading dims (...), which begin with ``batch_shape`` for a
            batch of PGMMs.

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
        bs = self.batch_shape
        if A.shape[:len(bs)] != bs:
            raise ValueError(f"frames: a batch of PGMMs (batch_shape={tuple(bs)}) takes frames whose leading dims "
                             f"begin with it, got {tuple(A.shape[:-3])}")
        om = self._omega(task_parameter_vector(A, b).to(self.dtype))  # (..., r+1)
        Z = self.coefficients
        if bs:  # (*b, 1.., K, D, r+1) over the frames' own leading dims
            Z = Z.reshape(*bs, *[1] * (om.dim() - 1 - len(bs)), *Z.shape[-3:])
        return (Z @ om.unsqueeze(-2).unsqueeze(-1)).squeeze(-1)  # (..., K, D)

    # ------------------------------------------------------------------ EM
    def _log_resp(self, X: Tensor, Om: Tensor, params):
        """E-step of every member at once: log responsibilities (*b, N, K) and log-likelihoods (*b, N)
        of ``params = (log_weights (*b, K), Z (*b, K, D, r1), L (*b, K, D, D))``; X (*b, N, D),
        Om (*b, N, r1)."""
        log_w, Z, L = params
        mu = torch.einsum("...kdr,...nr->...nkd", Z, Om)  # (*b, N, K, D) (3.10)
        lp = log_w.unsqueeze(-2) + G.log_prob(X.unsqueeze(-2), mu, L.unsqueeze(-4))  # (*b, N, K)
        ll = torch.logsumexp(lp, -1, keepdim=True)
        return lp - ll, ll.squeeze(-1)

    def _m_step(self, X: Tensor, Om: Tensor, R: Tensor, reg_covar: float):
        """M-step (module docstring) of every member at once: X (*b, N, D), Om (*b, N, r1),
        R (*b, N, K) -> log_weights (*b, K), Z (*b, K, D, r1), scale_tril (*b, K, D, D)."""
        N, D = X.shape[-2:]
        r1 = Om.shape[-1]
        eps = 10 * torch.finfo(X.dtype).eps
        nk = R.sum(-2) + eps  # (*b, K)
        # weighted least squares per component: Z_i = (sum g x om^T)(sum g om om^T + lambda I)^-1
        OO = torch.einsum("...nk,...nr,...ns->...krs", R, Om, Om)  # (*b, K, r1, r1)
        XO = torch.einsum("...nk,...nd,...nr->...kdr", R, X, Om)  # (*b, K, D, r1)
        eye = torch.eye(r1, dtype=X.dtype, device=X.device)
        reg = self.ridge * nk[..., None, None] * eye
        reg[..., -1, -1] = 0.0  # never shrink the offset
        # minimum-norm solution (pseudo-inverse): redundant task parameters (constant or
        # collinear entries) make the normal matrix singular
        rtol = max(1e-10, 1e3 * torch.finfo(X.dtype).eps)  # float32: rounding-level directions are rank-deficient
        Z = XO @ torch.linalg.pinv(OO + reg, hermitian=True, rtol=rtol)  # (*b, K, D, r1)
        mu = torch.einsum("...kdr,...nr->...nkd", Z, Om)
        diff = X.unsqueeze(-2) - mu  # (*b, N, K, D)
        cov = torch.einsum("...nk,...nkd,...nke->...kde", R, diff, diff) / nk[..., None, None]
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
        X : Tensor (*b, N, D)
            ``b`` the model's ``batch_shape`` (empty for one model).
        frames : Frames
            Every frame observed; leading dims ``(*b, N)`` or ``b``.
        lengths : sequence of int, optional
            Demonstration lengths for ``init="kbins"`` (shared by the members of a batch).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X``, ``frames`` or ``lengths``.
        """
        bs = self.batch_shape
        X, lengths, feat, Om = self._checked_fit_inputs(X, frames, lengths)
        generators = initialisers.member_generators(self.random_state, bs.numel()) if bs else None
        return self._fit_em((X, Om, lengths, feat, generators), X)

    def _checked_fit_inputs(self, X: Tensor, frames, lengths) -> tuple[Tensor, list, _Features, Tensor]:
        """``fit``'s X (*b, N, D), frames and lengths checked -> X, lengths, feature map, ``Omega`` (*b, N, r + 1)."""
        bs = self.batch_shape
        X = check_data(X, self.n_features, bs, min_points=self.n_components)
        N = X.shape[-2]
        A, b, _ = check_frames(frames, self.n_frames, self.n_features, n_rows=N, batch_shape=bs)
        lengths = check_lengths(lengths, N)
        feat, Om = self._task_features(task_parameter_vector(A, b).to(X.dtype), N)
        return X, lengths, feat, Om

    def _task_features(self, Q: Tensor, N: int) -> tuple[_Features, Tensor]:
        """The feature map fitted on the training vectors ``Q`` ((*b, N, q) or (*b, q), the task
        parameters of every row or of every member) and ``Omega = [features(Q); 1]`` (*b, N, r + 1)
        of every row; one map per member of a batch, each fitted as the member's fit alone."""
        bs = self.batch_shape
        with torch.no_grad():
            if bs:
                Q = (Q if Q.dim() == len(bs) + 2 else Q.unsqueeze(-2)).expand(*bs, N, -1)
                feat = _Features.fit_members(Q, self.features)
            else:
                Q = Q.expand(N, -1)
                feat = _Features(Q.shape[-1], dtype=Q.dtype, device=Q.device).fit(Q, self.features)
            Om = torch.cat([feat(Q), Q.new_ones(*bs, N, 1)], -1)
        return feat, Om

    def _em_initial(self, state, generator):
        X, Om, lengths, _, generators = state
        if self.batch_shape:  # each member as its fit alone (its own generator for an int random_state)
            R = initialisers.member_responsibilities(self.init, X, self.n_components, lengths=lengths,
                                                     generators=generators, random_state=generator)
        else:
            R = initialisers.responsibilities(self.init, X, self.n_components, lengths=lengths,
                                              random_state=generator)
        return self._m_step(X, Om, R, self.reg_covar)

    def _em_e_step(self, state, params):
        log_R, ll = self._log_resp(state[0], state[1], params)
        return ll.mean(-1), log_R

    def _em_m_step(self, state, log_R):
        return self._m_step(state[0], state[1], log_R.exp(), self.reg_covar)

    def _em_store(self, state, params) -> None:
        self._feat = state[3]
        self.log_weights, self.coefficients, self.scale_tril = params

    def log_prob(self, X: Tensor, frames) -> Tensor:
        """Log-density of each row under the mixture at its own task parameters (3.10).

        Parameters
        ----------
        X : Tensor (*b, N, D)
            ``b`` the model's ``batch_shape``.
        frames : Frames
            Every frame observed; leading dims ``(*b, N)`` or ``b``.

        Returns
        -------
        Tensor (*b, N)

        Raises
        ------
        ValueError
            Naming ``X`` or ``frames``.
        """
        bs = self.batch_shape
        X = check_data(X, self.n_features, bs)
        N = X.shape[-2]
        check_frames(frames, self.n_frames, self.n_features, n_rows=N, batch_shape=bs)
        mu = self.centres(frames)
        if bs and mu.dim() == len(bs) + 2:  # fixed frames per member
            mu = mu.unsqueeze(-3)
        mu = mu.expand(*bs, N, self.n_components, self.n_features)
        L = self.scale_tril.unsqueeze(-4) if bs else self.scale_tril
        lw = self.log_weights.unsqueeze(-2) if bs else self.log_weights
        return torch.logsumexp(lw + G.log_prob(X.unsqueeze(-2), mu, L), -1)

    def score(self, X: Tensor, frames) -> float:
        """Mean log-likelihood per datapoint, ``mean_n log p(x_n | Q_n)`` under (3.10).

        Parameters
        ----------
        X : Tensor (*b, N, D)
            ``b`` the model's ``batch_shape``.
        frames : Frames
            Every frame observed; leading dims ``(*b, N)`` or ``b``.

        Returns
        -------
        float or Tensor (*b,)
            A detached tensor for a batch of PGMMs.

        Raises
        ------
        ValueError
            Naming ``X`` or ``frames``.
        """
        return scores(self.log_prob(X, frames).mean(-1))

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
            Naming ``x_in``, ``frames``, the dims, ``covariance`` or ``batch_shape`` (a batch of PGMMs).
        """
        self._single("regress")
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
        b = f", batch_shape={tuple(self.batch_shape)}" if self.batch_shape else ""
        return (f"n_components={self.n_components}, n_frames={self.n_frames}, n_features={self.n_features}, "
                f"features={self.features!r}{b}")
