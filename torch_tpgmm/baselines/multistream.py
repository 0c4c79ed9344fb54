"""Multi-streams GMR (thesis 2.2.4, Table 3.2; Calinon et al. 2007).

Model fitting: for every candidate frame ``j`` a separate GMM (``K_j`` components) on the
demonstrations projected into that frame, ``{A_{n,j}^{-1} (xi_n - b_{n,j})}_n``.
Reproduction, at every step ``n``: GMR in each frame (2.29)-(2.31) at the input seen from
that frame, projection of the resulting Gaussian back with ``A_{n,j}, b_{n,j}``, and the
product of the ``P`` projected Gaussians (2.34)-(2.35).

GMR in a frame needs the input expressed in that frame, so ``A`` must not mix the input
and output coordinates (block-diagonal with respect to ``input_dims``/``output_dims``,
as for the thesis's time-driven frames ``A = blockdiag(1, R)``); this is checked.

All frames are handled at once: the per-frame mixtures are stacked into tensors
``(P, K_max, ...)`` (a frame with fewer components gets zero-weight padding components),
so reproduction is one batched GMR over ``(T, P)`` and one batched product.

A batch of independent models (``MultiStreamGMR(K, P, D, batch_shape=b)``, the convention of
:class:`torch_tpgmm.GMM`) is fitted in one call on ``X (*b, N, D)`` with frames of leading dims
``(*b, N)`` or ``b`` and ``lengths`` shared: with one ``K`` for every frame the ``b x P`` mixtures
are one ``tg.GMM`` of ``batch_shape=(*b, P)``, otherwise (``K_j`` per frame, or the HMMs of
``temporal``) one model of ``batch_shape=b`` per frame; each mixture stops on its own and, for an
int ``random_state``, draws its own start, so member ``i`` equals the fit of its data alone.
``regress`` serves a batch (the GMR of every member and frame at once, the frames of leading dims
``b`` or ``(*b, T)``, the query shared); ``score_frames`` and the temporal variant's ``regress``
take one model.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..core.estimator import Estimator
from ..core.validation import (ArgumentTypeError, check_batch_shape, check_bool, check_choice, check_data, check_int,
                               check_x_in)
from ..mixtures.base import data_range
from ..mixtures.frames import Frames
from ..mixtures.em import EM_PARAMS, MAX_ITER, N_ITER_NO_CHANGE, check_em_params
from ..mixtures.gmm import COVARIANCE_TYPES, GMM
from ..mixtures.gmr import check_covariance, check_extrapolation, regress as gmr_regress
from .pgmm import check_frames
from .hmm import TOPOLOGIES, HMM

__all__ = ["MultiStreamGMR"]


class MultiStreamGMR(Estimator, nn.Module):
    """Multi-streams GMR: one GMM per frame, GMR in each frame, product of the results (thesis
    2.2.4, Table 3.2, (2.34)-(2.35); Calinon et al. 2007).

    After ``fit``: ``weights (*b, P, K_max)``, ``means (*b, P, K_max, Dj)``, ``covariances
    (*b, P, K_max, Dj, Dj)`` (local parameters; padding components have weight 0), ``gmms`` (the
    fitted per-frame ``tg.GMM`` modules), ``data_range_`` (``b`` the ``batch_shape``, empty for one
    model).

    Parameters
    ----------
    n_components : int or sequence of int
        The same ``K`` in every frame, or ``K_j`` per frame (P values).
    n_frames : int
        P.
    n_features : int
        D.
    temporal : bool, default False
        The multi-streams *HMM* approach of Calinon et al. (2010a) (2.28)-(2.35): an HMM per
        frame (Baum-Welch on the projected demonstrations) and GMR weighted by each frame's
        forward variable (2.32)-(2.33); ``x_in`` is then a sequence, in order.
    topology : {"left-right", "ergodic"}, default "left-right"
        Of the HMMs (``temporal``).
    covariance_type : {"full", "diag"}, default "full"
        Of the per-frame GMMs (full only with ``temporal``).
    init, max_iter, tol, reg_covar, n_init, n_iter_no_change, keep, random_state, progress
        The EM hyperparameters of the per-frame GMMs (or HMMs), as :class:`torch_tpgmm.GMM`
        (``init="kbins"`` uses the demonstration ``lengths`` given to ``fit``; no warm start). With a
        ``batch_shape`` an int ``random_state`` seeds every member's own generators.
    batch_shape : sequence of int, default ()
        Leading dims of independent models (the module docstring): ``fit`` then takes
        ``X (*batch_shape, N, D)`` and frames of leading dims ``batch_shape`` or ``(*batch_shape, N)``;
        a batched fit equals separate fits. ``regress`` serves a batch (frames of leading dims ``b`` or
        ``(*b, T)``); ``score_frames`` and ``regress`` with ``temporal`` take one model.
    dtype : torch.dtype, optional
    device : torch.device or str, optional

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    _structural_params = ("n_components", "n_frames", "n_features", "temporal", "topology", "batch_shape")
    _fitted_attrs = ("data_range_",)

    def __init__(self, n_components: int | Sequence[int], n_frames: int, n_features: int,
                 temporal: bool = False, topology: str = "left-right", covariance_type: str = "full",
                 init: str = "kbins", max_iter: int = MAX_ITER, tol: float = 1e-6, reg_covar: float = 1e-6,
                 n_init: int = 1, n_iter_no_change: int = N_ITER_NO_CHANGE, keep: str = "best",
                 random_state: int | torch.Generator | None = None, progress: bool = False,
                 batch_shape: Sequence[int] = (), dtype: torch.dtype | None = None, device=None) -> None:
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params["temporal"] = check_bool(params["temporal"], "temporal")
        params["topology"] = check_choice(params["topology"], "topology", TOPOLOGIES)
        params["covariance_type"] = check_choice(params["covariance_type"], "covariance_type", COVARIANCE_TYPES)
        if params["temporal"] and params["covariance_type"] != "full":
            raise ValueError("covariance_type: the temporal (HMM) variant has full covariances only")
        P = params["n_frames"] = check_int(params["n_frames"], "n_frames")
        params["n_features"] = check_int(params["n_features"], "n_features")
        K = params["n_components"]
        if isinstance(K, (str, bytes)) or not (isinstance(K, int) or hasattr(K, "__iter__")):
            raise ArgumentTypeError(f"n_components: expected an int or a sequence of ints, got {K!r}")
        if hasattr(K, "__iter__"):
            ks = tuple(check_int(k, "n_components") for k in K)
            if len(ks) != P:
                raise ValueError(f"n_components: expected {P} values (one per frame), got {len(ks)}")
            params["n_components"] = ks
        else:
            params["n_components"] = check_int(K, "n_components")
        params.update(check_em_params({k: params[k] for k in EM_PARAMS}, warm_start=False))
        params["batch_shape"] = check_batch_shape(params["batch_shape"])
        return params

    def _build(self, dtype, device) -> None:
        fk = dict(dtype=dtype, device=device)
        P, K, D, bs = self.n_frames, max(self.components_per_frame), self.n_features, self.batch_shape
        self.register_buffer("log_weights", torch.zeros(*bs, P, K, **fk))
        self.register_buffer("means", torch.zeros(*bs, P, K, D, **fk))
        self.register_buffer("covariances", torch.eye(D, **fk).expand(*bs, P, K, D, D).clone())
        self.gmms = nn.ModuleList()
        self._fitted = False

    @property
    def components_per_frame(self) -> list:
        """``K_j`` of every frame (P,)."""
        K = self.n_components
        return list(K) if isinstance(K, tuple) else [K] * self.n_frames

    @property
    def weights(self) -> Tensor:
        """(*b, P, K_max) priors of each frame's GMM (0 for padding)."""
        return self.log_weights.exp()

    @property
    def dtype(self):
        """The dtype of the parameters."""
        return self.means.dtype

    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None) -> "MultiStreamGMR":
        """Table 3.2, model fitting: EM of one GMM (or HMM) per frame on the demonstrations projected
        into it, ``A_{n,j}^{-1} (xi_n - b_{n,j})``.

        When every frame has the same ``K`` the P mixtures are fitted as one batched ``tg.GMM``. The
        model changes only once every fit succeeded.

        Parameters
        ----------
        X : Tensor (*b, N, D)
            ``b`` the model's ``batch_shape`` (empty for one model).
        frames : Frames
            Square, leading dims ``(*b, N)`` or ``b``.
        lengths : sequence of int, optional
            Demonstration lengths (for ``init="kbins"`` and the HMMs; shared by the members of a batch).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X`` (also: leading dims other than ``batch_shape``), ``frames`` (not square, shape)
            or ``lengths``.
        """
        bs = self.batch_shape
        X = check_data(X, self.n_features, bs, min_points=max(self.components_per_frame))
        N = X.shape[-2]
        A, b, _ = check_frames(frames, self.n_frames, self.n_features, n_rows=N, batch_shape=bs)
        if A.shape[-1] != A.shape[-2]:
            raise ValueError("frames.A: multi-streams GMR needs square frames (GMR in each frame)")
        A, b = A.to(X.dtype), b.to(X.dtype)
        if bs and A.dim() == len(bs) + 3:  # fixed frames per member: the same for all its rows
            A, b = A.unsqueeze(-4), b.unsqueeze(-3)
        Z = Frames(A, b).project(X).transpose(-3, -2)  # (*b, P, N, D), ValueError naming A for a singular frame
        opts = {k: getattr(self, k) for k in EM_PARAMS}
        fk = dict(dtype=X.dtype, device=X.device)
        P, K, D = self.n_frames, max(self.components_per_frame), self.n_features
        gmms = []
        if not self.temporal and len(set(self.components_per_frame)) == 1:
            gmm = GMM(K, D, covariance_type=self.covariance_type, batch_shape=(*bs, P), **opts, **fk).fit(
                Z, lengths=lengths)
            gmms.append(gmm)
            with torch.no_grad():
                lw = gmm.log_weights.detach().clone()
                mu = gmm.means.detach().clone()
                cov = gmm.covariances.detach().clone()
        else:  # one model per frame (a batch of b), padded to K components (a loop over frames, not datapoints)
            lw = torch.full((*bs, P, K), -float("inf"), **fk)
            mu = torch.zeros(*bs, P, K, D, **fk)
            cov = torch.eye(D, **fk).expand(*bs, P, K, D, D).clone()
            for j, Kj in enumerate(self.components_per_frame):
                Zj = Z[..., j, :, :]
                if self.temporal:
                    model = HMM(Kj, D, topology=self.topology, batch_shape=bs, **opts, **fk).fit(Zj, lengths=lengths)
                else:
                    model = GMM(Kj, D, covariance_type=self.covariance_type, batch_shape=bs, **opts, **fk).fit(
                        Zj, lengths=lengths)
                gmms.append(model)
                with torch.no_grad():
                    if self.temporal:  # state occupancy as priors
                        occupancy = model.predict_proba(Zj, lengths=lengths).mean(-2)
                        lw[..., j, :Kj] = occupancy.clamp_min(1e-300).log()
                    else:
                        lw[..., j, :Kj] = model.log_weights
                    mu[..., j, :Kj, :] = model.means
                    cov[..., j, :Kj, :, :] = model.covariances
        if X.dtype != self.dtype or X.device != self.means.device:
            self.to(**fk)
        self.gmms = nn.ModuleList(gmms)
        self.log_weights, self.means, self.covariances = lw, mu, cov
        self.data_range_ = data_range(X)
        self._fitted = True
        return self

    def score_frames(self, X: Tensor, frames) -> Tensor:
        """Mean log-likelihood of the projected data under each frame's GMM.

        Parameters
        ----------
        X : Tensor (N, D)
        frames : Frames
            Leading dims (N,) or ().

        Returns
        -------
        Tensor (P,)

        Raises
        ------
        ValueError
            Naming ``X``, ``frames`` or ``batch_shape`` (a batch of models).
        """
        self._check_fitted("score_frames")
        self._single("score_frames")
        X = check_data(X, self.n_features)
        A, b, _ = check_frames(frames, self.n_frames, self.n_features)
        Z = Frames(A.to(X.dtype), b.to(X.dtype)).project(X)  # (N, P, D)
        L = torch.linalg.cholesky(self.covariances)
        lp = G.log_prob(Z.unsqueeze(-2), self.means, L) + self.log_weights  # (N, P, K)
        return torch.logsumexp(lp, -1).mean(0)

    def regress(self, x_in: Tensor, frames, input_dims, output_dims, *, covariance: str = "moment_matching",
                return_frames: bool = False):
        """Table 3.2, reproduction: GMR (2.29)-(2.31) in each frame, the results mapped back to global
        coordinates and multiplied (2.34)-(2.35).

        A query outside the training range warns (:class:`~torch_tpgmm.exceptions.ExtrapolationWarning`).

        Parameters
        ----------
        x_in : Tensor (T, Di) or (Di,)
            Shared by the members of a batch.
        frames : Frames
            Leading dims ``(*b, T)`` or ``b`` (``b`` the model's ``batch_shape``); ``A`` must not mix
            input and output dims.
        input_dims, output_dims : sequence of int
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
            The output covariance estimator of the per-frame GMRs.
        return_frames : bool, default False
            Also return the per-frame Gaussians in global coordinates.

        Returns
        -------
        mean : Tensor (*b, T, Do)
        covariance : Tensor (*b, T, Do, Do)
        frame_means : Tensor (*b, T, P, Do)
            Only with ``return_frames``.
        frame_covariances : Tensor (*b, T, P, Do, Do)
            Only with ``return_frames``.

        Raises
        ------
        ValueError
            Naming ``x_in``, ``frames`` (mixing dims, singular on the inputs, steps not matching),
            the dims, ``covariance`` or ``batch_shape`` (``temporal`` on a batch of models).
        """
        params = [getattr(self, n, None) for n in ("weights", "means", "covariances")]
        if G.records_autograd(x_in, getattr(frames, "A", None), getattr(frames, "b", None), *params):
            return self._regress(x_in, frames, input_dims, output_dims, covariance, return_frames)
        # nothing to differentiate: inference mode as for TP-GMR (a like-for-like timing), normal tensors out
        with torch.inference_mode():
            out = self._regress(x_in, frames, input_dims, output_dims, covariance, return_frames)
        return tuple(t.clone() for t in out)

    def _regress(self, x_in, frames, input_dims, output_dims, covariance, return_frames):

        self._check_fitted("regress")
        check_covariance(covariance)
        D = self.n_features
        i, o = G.split_dims(input_dims, output_dims, D)
        x_in = check_x_in(x_in, len(i), min_dim=1)
        check_extrapolation(x_in, getattr(self, "data_range_", None), i, "MultiStreamGMR.regress")
        A, b, _ = check_frames(frames, self.n_frames, self.n_features)
        bs, nb = self.batch_shape, len(self.batch_shape)
        if bs:
            if self.temporal:
                self._single("the temporal (HMM) regress")
            if A.shape[:nb] != bs or A.dim() > nb + 4:
                raise ValueError(f"frames: batch shape must be {tuple(bs)} or {tuple(bs) + ('T',)} for a batch of "
                                 f"models, got {tuple(A.shape[:-3])}")
        if A.dim() > nb + 4:
            raise ValueError(f"frames: batch shape must be () or (T,), got {tuple(A.shape[:-3])}")
        if A.dim() == nb + 4 and x_in.dim() >= 2 and A.shape[nb] != x_in.shape[-2]:
            raise ValueError(f"frames: batch shape {tuple(A.shape[:-3])} does not match the {x_in.shape[-2]} "
                             "steps of x_in (give one frame set per step, or fixed frames with batch ())")
        if bs and A.dim() == nb + 3 and x_in.dim() >= 2:  # fixed frames per member, shared by the steps
            A, b = A.unsqueeze(-4), b.unsqueeze(-3)
        x = x_in.to(self.dtype)
        A, b = A.to(self.dtype), b.to(self.dtype)
        A_ii = A[..., i, :][..., :, i]
        A_oo = A[..., o, :][..., :, o]
        off = torch.cat([A[..., o, :][..., :, i].flatten(-2), A[..., i, :][..., :, o].flatten(-2)], -1)
        scale = A.abs().amax((-1, -2), keepdim=False).unsqueeze(-1)
        if bool((off.abs() > 1e-9 * scale.clamp_min(1.0)).any()):
            raise ValueError("frames.A: must not mix input_dims and output_dims (block-diagonal) for multi-streams GMR")
        # the input seen from each frame: A_II^{-1} (x_I - b_I)  -> (T, P, Di)
        z_in, info = torch.linalg.solve_ex(A_ii, (x.unsqueeze(-2) - b[..., i]).unsqueeze(-1))
        if bool((info != 0).any()) or not bool(torch.isfinite(z_in).all()):
            raise ValueError("frames.A: a frame is singular on input_dims (cannot project the input into it)")
        z_in = z_in.squeeze(-1)
        if self.temporal:
            # (2.29)-(2.33) in each frame, weights from that frame's forward variable
            zt = z_in.expand(x.shape[0], self.n_frames, len(i)) if z_in.dim() == 3 else None
            if zt is None:
                raise ValueError("x_in: the temporal (HMM) variant needs a sequence x_in (T, Di)")
            res = [hmm.regress(zt[:, j], i, o, covariance=covariance) for j, hmm in enumerate(self.gmms)]
            mu_l = torch.stack([r[0] for r in res], -2)  # (T, P, Do)
            cov_l = torch.stack([r[1] for r in res], -3)
        else:
            # GMR in every frame at once: mixture batch (P,), queries (T, P)
            w, mu, cov = self.weights, self.means, self.covariances
            if bs and z_in.dim() == nb + 3:  # queries (*b, T, P): the members' mixtures broadcast over T
                w, mu, cov = w.unsqueeze(nb), mu.unsqueeze(nb), cov.unsqueeze(nb)
            mu_l, cov_l = gmr_regress(w, mu, cov, z_in, i, o, covariance=covariance)
        # back to global coordinates (linear transformation property), then the product
        mu_g, cov_g = G.linear_transform(mu_l, cov_l, A_oo, b[..., o])
        mean, cov = G.product(mu_g, cov_g)
        if return_frames:
            return mean, cov, mu_g, cov_g
        return mean, cov

    def _single(self, what: str) -> None:
        """Refuse ``what`` on a batch of models: a ``ValueError`` naming ``batch_shape``."""
        if self.batch_shape:
            raise ValueError(f"batch_shape: {what} takes one model (batch_shape=()), this MultiStreamGMR has "
                             f"batch_shape={tuple(self.batch_shape)}")

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        return (f"components_per_frame={self.components_per_frame}, n_frames={self.n_frames}, "
                f"n_features={self.n_features}, temporal={self.temporal}")
