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
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..mixtures.em import MAX_ITER
from ..core.persistence import PersistentModel
from ..core.validation import check_data, check_int, check_x_in
from .pgmm import check_frames, project
from .hmm import TOPOLOGIES, HMM
from ..mixtures.gmm import GMM
from ..mixtures.gmr import regress as gmr_regress

__all__ = ["MultiStreamGMR"]


class MultiStreamGMR(PersistentModel, nn.Module):
    """``MultiStreamGMR(n_components, n_frames, n_features)``: one GMM per frame (Table 3.2).

    ``n_components`` is an int (the same ``K`` in every frame) or a sequence of ``K_j``.
    ``temporal=True`` gives the multi-streams *HMM* approach of Calinon et al. (2010a)
    (2.28)-(2.35): an HMM per frame (``topology`` "left-right" or "ergodic", Baum-Welch on
    the projected demonstrations) and GMR weighted by each frame's forward variable
    (2.32)-(2.33); ``x_in`` is then a sequence, in order.
    After ``fit``: ``weights (P, K_max)``, ``means (P, K_max, Dj)``, ``covariances
    (P, K_max, Dj, Dj)`` (local parameters; padding components have weight 0) and
    ``gmms`` (the fitted per-frame ``tg.GMM`` modules).
    """

    def _config(self) -> dict:
        return dict(n_components=list(self.components_per_frame), n_frames=self.n_frames, n_features=self.n_features,
                    temporal=self.temporal, topology=self.topology)

    def __init__(self, n_components: int | Sequence[int], n_frames: int, n_features: int,
                 temporal: bool = False, topology: str = "left-right",
                 dtype: torch.dtype | None = None, device=None) -> None:
        super().__init__()
        self.temporal = bool(temporal)

        if topology not in TOPOLOGIES:
            raise ValueError(f"topology: expected one of {TOPOLOGIES}, got {topology!r}")
        self.topology = topology
        self.n_frames = check_int(n_frames, "n_frames")
        self.n_features = check_int(n_features, "n_features")
        if isinstance(n_components, int) and not isinstance(n_components, bool):
            ks = [n_components] * self.n_frames
        else:
            try:
                ks = [int(k) for k in n_components]
            except TypeError:
                raise ValueError(f"n_components: expected an int or a sequence of ints, got {n_components!r}") from None
            if len(ks) != self.n_frames:
                raise ValueError(f"n_components: expected {self.n_frames} values (one per frame), got {len(ks)}")
        for k in ks:
            check_int(k, "n_components")
        self.components_per_frame = ks
        self.n_components = max(ks)
        fk = dict(dtype=dtype or torch.get_default_dtype(), device=device)
        P, K, D = self.n_frames, self.n_components, self.n_features
        self.register_buffer("log_weights", torch.zeros(P, K, **fk))
        self.register_buffer("means", torch.zeros(P, K, D, **fk))
        self.register_buffer("covariances", torch.eye(D, **fk).expand(P, K, D, D).clone())
        self.gmms = nn.ModuleList()
        self._fitted = False

    @property
    def weights(self) -> Tensor:
        """(P, K_max) priors of each frame's GMM (0 for padding)."""
        return self.log_weights.exp()

    @property
    def dtype(self):
        return self.means.dtype

    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None, init: str = "kbins",
            max_iter: int = MAX_ITER, tol: float = 1e-6, reg_covar: float = 1e-6, seed: int | None = None,
            **gmm_options) -> "MultiStreamGMR":
        """Table 3.2, model fitting. X (N, D); frames with batch (N,) or (). Returns ``self``.

        The per-frame GMMs are ``tg.GMM`` fitted by EM with the given options (``init``
        "kbins" uses the demonstration ``lengths``; ``max_iter``, ``tol`` and the other
        ``tg.GMM.fit`` options are forwarded, the defaults are GMM's). When every frame has
        the same ``K`` the P mixtures are fitted as one batched ``tg.GMM``. With
        ``temporal=True`` the per-frame HMMs get the same options (``n_init``,
        ``n_iter_no_change``, ``progress`` included; a GMM-only option is a ``ValueError``).
        """

        # the EM options an HMM shares with a GMM go to the temporal variant's HMMs as well
        shared = ("n_init", "n_iter_no_change", "progress")
        unknown = sorted(k for k in gmm_options if k not in shared)
        if self.temporal and unknown:
            raise ValueError(f"{unknown[0]}: not an option of the temporal (HMM) variant; it takes "
                             f"lengths, init, max_iter, tol, reg_covar, seed and {', '.join(shared)}")
        hmm_options = {k: gmm_options[k] for k in shared if k in gmm_options}
        if torch.is_tensor(X) and X.is_floating_point() and (X.dtype != self.dtype or X.device != self.means.device):
            self.to(dtype=X.dtype, device=X.device)
        X = check_data(X, self.n_features, min_points=self.n_components)
        N = X.shape[0]
        A, b, _ = check_frames(frames, self.n_frames, self.n_features, n_rows=N)
        if A.shape[-1] != A.shape[-2]:
            raise ValueError("frames.A: multi-streams GMR needs square frames (GMR in each frame)")
        A, b = A.to(X.dtype), b.to(X.dtype)
        Z = project(A, b, X).transpose(0, 1)  # (P, N, D)
        opts = dict(init=init, max_iter=max_iter, tol=tol, reg_covar=reg_covar, lengths=lengths, seed=seed, **gmm_options)
        P, K, D = self.n_frames, self.n_components, self.n_features
        self.gmms = nn.ModuleList()
        if self.temporal:

            lw = torch.full((P, K), -float("inf"), dtype=X.dtype, device=X.device)
            mu = torch.zeros(P, K, D, dtype=X.dtype, device=X.device)
            cov = torch.eye(D, dtype=X.dtype, device=X.device).expand(P, K, D, D).clone()
            for j, Kj in enumerate(self.components_per_frame):  # a loop over frames, not datapoints
                hmm = HMM(Kj, D, topology=self.topology, dtype=X.dtype, device=X.device).fit(
                    Z[j], lengths=lengths, init=init, max_iter=max_iter, tol=tol, reg_covar=reg_covar, seed=seed,
                    **hmm_options)
                self.gmms.append(hmm)
                with torch.no_grad():
                    g = hmm.predict_proba(Z[j], lengths=lengths).mean(0)  # state occupancy as priors
                    lw[j, :Kj] = g.clamp_min(1e-300).log()
                    mu[j, :Kj] = hmm.means
                    cov[j, :Kj] = hmm.covariances
            self.log_weights, self.means, self.covariances = lw, mu, cov
        elif len(set(self.components_per_frame)) == 1:
            gmm = GMM(K, D, batch_shape=(P,), dtype=X.dtype, device=X.device).fit(Z, **opts)
            self.gmms.append(gmm)
            with torch.no_grad():
                self.log_weights = gmm.log_weights.detach().clone()
                self.means = gmm.means.detach().clone()
                self.covariances = gmm.covariances.detach().clone()
        else:
            lw = torch.full((P, K), -float("inf"), dtype=X.dtype, device=X.device)
            mu = torch.zeros(P, K, D, dtype=X.dtype, device=X.device)
            cov = torch.eye(D, dtype=X.dtype, device=X.device).expand(P, K, D, D).clone()
            for j, Kj in enumerate(self.components_per_frame):  # a loop over frames, not datapoints
                gmm = GMM(Kj, D, dtype=X.dtype, device=X.device).fit(Z[j], **opts)
                self.gmms.append(gmm)
                with torch.no_grad():
                    lw[j, :Kj] = gmm.log_weights
                    mu[j, :Kj] = gmm.means
                    cov[j, :Kj] = gmm.covariances
            self.log_weights, self.means, self.covariances = lw, mu, cov
        self._fitted = True
        return self

    def score_frames(self, X: Tensor, frames) -> Tensor:
        """Mean log-likelihood of the projected data under each frame's GMM: (P,)."""
        self._check_fitted("score_frames")
        X = check_data(X, self.n_features)
        A, b, _ = check_frames(frames, self.n_frames, self.n_features)
        Z = project(A.to(X.dtype), b.to(X.dtype), X)  # (N, P, D)
        L = torch.linalg.cholesky(self.covariances)
        lp = G.log_prob(Z.unsqueeze(-2), self.means, L) + self.log_weights  # (N, P, K)
        return torch.logsumexp(lp, -1).mean(0)

    def regress(self, x_in: Tensor, frames, input_dims, output_dims, covariance_type: str = "moment",
                return_frames: bool = False):
        """Table 3.2, reproduction. x_in (T, Di) (or (Di,)), frames with batch (T,) or ().

        Returns mean (T, Do), covariance (T, Do, Do) of the product (2.34)-(2.35) of the
        per-frame GMR results mapped back to global coordinates; with ``return_frames``
        also those per-frame Gaussians, means (T, P, Do) and covariances (T, P, Do, Do).
        """
        params = [getattr(self, n, None) for n in ("weights", "means", "covariances")]
        if G.records_autograd(x_in, getattr(frames, "A", None), getattr(frames, "b", None), *params):
            return self._regress(x_in, frames, input_dims, output_dims, covariance_type, return_frames)
        # nothing to differentiate: inference mode as for TP-GMR (a like-for-like timing), normal tensors out
        with torch.inference_mode():
            out = self._regress(x_in, frames, input_dims, output_dims, covariance_type, return_frames)
        return tuple(t.clone() for t in out)

    def _regress(self, x_in, frames, input_dims, output_dims, covariance_type, return_frames):

        self._check_fitted("regress")
        D = self.n_features
        i, o = G.split_dims(input_dims, output_dims, D)
        x_in = check_x_in(x_in, len(i), min_dim=1)
        A, b, _ = check_frames(frames, self.n_frames, self.n_features)
        if A.dim() > 4:
            raise ValueError(f"frames: batch shape must be () or (T,), got {tuple(A.shape[:-3])}")
        if A.dim() == 4 and x_in.dim() >= 2 and A.shape[0] != x_in.shape[-2]:
            raise ValueError(f"frames: batch shape {tuple(A.shape[:-3])} does not match the {x_in.shape[-2]} "
                             "steps of x_in (give one frame set per step, or fixed frames with batch ())")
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
            res = [hmm.regress(zt[:, j], i, o, covariance_type=covariance_type) for j, hmm in enumerate(self.gmms)]
            mu_l = torch.stack([r[0] for r in res], -2)  # (T, P, Do)
            cov_l = torch.stack([r[1] for r in res], -3)
        else:
            # GMR in every frame at once: mixture batch (P,), queries (T, P)
            mu_l, cov_l = gmr_regress(self.weights, self.means, self.covariances, z_in, i, o,
                                      covariance_type=covariance_type)
        # back to global coordinates (linear transformation property), then the product
        mu_g, cov_g = G.linear_transform(mu_l, cov_l, A_oo, b[..., o])
        mean, cov = G.product(mu_g, cov_g)
        if return_frames:
            return mean, cov, mu_g, cov_g
        return mean, cov

    def extra_repr(self) -> str:
        return (f"components_per_frame={self.components_per_frame}, n_frames={self.n_frames}, "
                f"n_features={self.n_features}, temporal={self.temporal}")
