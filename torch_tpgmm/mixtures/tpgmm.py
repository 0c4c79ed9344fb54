"""Task-parameterized GMM with moving and partially observable frames (Ch. 3, Ch. 4).

Parameters: priors ``pi_i`` (``logits (K,)``), local centres ``Z^mu_{i,j}``
(``means (P, K, Dj)``) and local covariances ``Z^Sigma_{i,j}`` (Cholesky-parameterised,
``raw_scale_tril (P, K, Dj, Dj)``).

For datapoint (or time step) ``n`` with frames ``{A_{n,j}, b_{n,j}}`` observed in ``V_n``,
component ``i`` is the product of the linearly transformed local Gaussians
(3.1)-(3.3) / (4.1)-(4.3):

    N(mu_{n,i}, Sigma_{n,i}) ∝ prod_{j in V_n} N(A_{n,j} Z^mu_{i,j} + b_{n,j}, A_{n,j} Z^Sigma_{i,j} A_{n,j}^T).

Products are formed in precision form. With ``M_{n,j,i} = L_{i,j}^{-1} A_{n,j}^{-1}``
(``Z^Sigma = L L^T``) and ``u_{n,j,i} = L_{i,j}^{-1} (Z^mu_{i,j} + A_{n,j}^{-1} b_{n,j})``,
``Lambda_{n,i} = sum_j M^T M`` and ``Lambda mu = sum_j M^T u``. The same algebra gives the
product's log-density from the *local* Mahalanobis distances of the projected data
``z_{n,j} = A_{n,j}^{-1}(x_n - b_{n,j})``:

    (x - mu)^T Lambda (x - mu) = sum_j |L_{i,j}^{-1} (z_{n,j} - Z^mu_{i,j})|^2 - c_{n,i},
    c_{n,i} = sum_j |u_{n,j,i}|^2 - |L_Lambda^{-1} Lambda mu|^2   (>= 0),

so the E-step's per-datapoint work is the same two matrix products as a plain GMM's,
and only the small per-frame-set quantities ``log|Lambda|`` and ``c`` need Cholesky
factorisations. When frames are constant within a demonstration (frames given per
demonstration with ``lengths``) or fixed, those are computed once per demonstration.
When frames are given per datapoint, the E-step instead factors the augmented precision
shifted to each datapoint (:func:`_thesis_log_prob_soa`): its Cholesky factor gives the
product's Mahalanobis distance as a sum of squares, without the cancellation of
``sum_j |.|^2 - c``, in a datapoint-last (structure-of-arrays) layout where every vector
operation runs over N K entries.

TP-GMR (3.8)-(3.9) orders the variables [unused, O, I, 1] already in the projections (one
solve per frame gives ``[A^{-1}[:, order], -A^{-1} b]``), forms every step's augmented
precision from one GEMM per frame and one batched Gram, and reads the input marginal and
the output conditional off one Cholesky factor: column-vectorised over ``K T`` for long
reproductions, batched LAPACK for a few steps such as one control step, with the
frame-independent parts cached while the parameters are unchanged (:mod:`torch_tpgmm.mixtures.tpgmr`,
called by :meth:`TPGMM.regress`). The small-matrix kernels live in :mod:`torch_tpgmm.core.linalg`.

Two E-steps (design.md):
- ``"thesis"`` (3.4)/(4.4): responsibilities from the product density in global
  coordinates; the M-step maximises each frame's weighted likelihood, so with two or
  more frames the exact log-likelihood may dip slightly near convergence.
- ``"tensor"`` (PbDlib's tensor GMM): responsibilities from ``prod_j N(z_{n,j} | Z^mu, Z^Sigma)``;
  exact EM for a block-diagonal mixture on the stacked local data, hence monotone in that
  objective (which ``log_likelihood_history_`` then records).

M-step (3.5)-(3.6) / (4.5)-(4.6): frame ``j`` sums over ``W_j = {n : j in V_n}`` only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..core.linalg import (augmented_product_cholesky, augmented_product_precision, cholesky_unit_corner, chunked,
                           logdet_and_residual, product_features, product_weights, shifted_product_features,
                           thesis_log_prob_soa)
from ..core.validation import (check_batch_shape, check_choice, check_data, check_float, check_lengths, check_parameters,
                               check_parameter_shapes, check_positive_int, check_positive_ints, check_tensor)
from . import frame_inference, initialisation as initialisers, missing_frames, tpgmr, tpgmm_batch
from .base import BaseMixture, scores
from .em import MAX_ITER, N_ITER_NO_CHANGE, run_refinement
from .frames import Frames
from .gmm import GMM, CholeskyMixtureParameters, em_m_step
from .gmr import check_covariance, check_extrapolation
from .tpgmr import FrameFreeCache

__all__ = ["TPGMM", "E_STEPS"]

E_STEPS = ("thesis", "tensor")

#: frames per datapoint: the packed product features (:func:`_linalg.shifted_product_features`)
#: are precomputed (two GEMMs per E-step instead of one GEMM per frame and a Gram) while they
#: hold at most this many entries (128 MiB in float64); above it they are rebuilt each E-step.
POINT_FEATURES_MAX_ENTRIES = 2**24
#: frames per demonstration or fixed: the product features (:func:`_linalg.product_features`)
#: are precomputed while they hold at most this many entries (256 MiB in float64).
GROUP_FEATURES_MAX_ENTRIES = 2**25




@dataclass
class _Observations:
    """Data prepared once per fit: projections and the frame sets they belong to.

    Z (N, P, Dj) local projections (zeros where unobserved); mask (N, P);
    group (N,) long: index of the frame set of each datapoint; A_inv (G, P, Dj, D);
    b_local (G, P, Dj) = A^{-1} b; group_mask (G, P).
    """

    X: Tensor
    Z: Tensor
    mask: Tensor
    group: Tensor
    A_inv: Tensor
    b_local: Tensor
    group_mask: Tensor
    features: Tensor | tuple[Tensor, Tensor] | None = None  # product_features (groups) or _shifted_product_features (per datapoint)
    # filled by fit(): fixed during EM
    mask_f: Tensor | None = None  # (N, P) float
    shift: Tensor | None = None  # (1, P, Dj) per-frame mean of the observed projections
    centred: Tensor | None = None  # (P, N, Dj) centred projections, zero where unobserved
    moments: Tensor | None = None  # (P, N, Dj*Dj) their outer products (float64 only)
    weight_mask: Tensor | None = None  # (P, 1, N) float, None when every frame is observed everywhere
    stats: Tensor | None = None  # [centred, packed centred moments]: (N, P S) unmasked, (P, N, S) masked (float64)
    sym_index: Tensor | None = None  # (Dj*Dj,) packed-moment index of each full (c, d)

    identity_groups: bool = False  # frames given per datapoint: group n is datapoint n
    Bz: Tensor | None = None  # (P, Dj, D+1, N) [A^{-1}, z] per datapoint (identity groups only)
    mask_t: Tensor | None = None  # (P, 1, 1, N) float, None when every frame is observed
    zshift: Tensor | None = None  # (P, Dj) per-frame offset subtracted from the z in Bz

    def gather(self, per_group: Tensor) -> Tensor:
        """Per-frame-set values (G, ...) to per-datapoint values (N, ...)."""
        return per_group if self.identity_groups else per_group[self.group]


def _observations(X: Tensor, frames: Frames, lengths: Sequence[int] | None) -> _Observations:
    """Align frames with the datapoints; project the data once."""
    N = X.shape[0]
    fb = frames.batch_shape
    if len(fb) > 1:
        raise ValueError(f"frames: expected leading shape (), (N,) or (M,), got {tuple(fb)}")
    if len(fb) == 0:
        group = torch.zeros(N, dtype=torch.long, device=X.device)
        fr = frames.expand(1)
    elif fb[0] == N:
        group = torch.arange(N, device=X.device)
        fr = frames
    elif lengths is not None and fb[0] == len(lengths):
        group = initialisers.demo_index(lengths, X.device)
        fr = frames
    else:
        raise ValueError(
            f"frames: leading dimension {fb[0]} matches neither N={N} datapoints nor the "
            f"{len(lengths) if lengths is not None else 'unknown'} demonstrations in lengths"
        )
    A_inv, b_local = fr.inverse_affine()  # (G, P, Dj, D), (G, P, Dj): one solve
    mask = fr.mask[group]  # (N, P)
    Z = (A_inv[group] @ X[:, None, :, None]).squeeze(-1) - b_local[group]
    Z = torch.where(mask[..., None], Z, torch.zeros((), dtype=X.dtype, device=X.device))
    G_, P, Dj, D = A_inv.shape
    identity = bool(len(fb) == 1 and fb[0] == N)
    features = Bz = mask_t = None
    zshift = None
    if identity:  # frames per datapoint: the datapoint-last E-step (no per-group products)
        mf = mask.to(X.dtype)
        # projections centred per frame (less cancellation in z - Z^mu); Z^mu gets the same shift
        zshift = ((Z * mf[..., None]).sum(0) / mask.sum(0).clamp_min(1)[:, None].to(X.dtype))  # (P, Dj)
        Zc = (Z - zshift) * mf[..., None]
        A_m = A_inv if bool(mask.all()) else A_inv * mf[..., None, None]
        Bz = torch.cat([A_m, Zc.unsqueeze(-1)], -1).permute(1, 2, 3, 0).contiguous()  # (P, Dj, D+1, N)
        if not bool(mask.all()):
            mask_t = mf.t().reshape(P, 1, 1, N)
        n = D + 1
        if N * (n * (n + 1) // 2) * P * (Dj * (Dj + 1) // 2 + Dj + 1) <= POINT_FEATURES_MAX_ENTRIES:
            features = shifted_product_features(Bz, mask_t)
    elif G_ * (D + 1) ** 2 * P * (Dj * Dj + Dj + 1) <= GROUP_FEATURES_MAX_ENTRIES:
        features = product_features(A_inv, b_local, fr.mask)
    return _Observations(X, Z, mask, group, A_inv, b_local, fr.mask, features,
                         identity_groups=identity, Bz=Bz, mask_t=mask_t, zshift=zshift)


def _constants(X, frames):
    """The data and frames of a refinement objective are constants: detached, so inputs that
    require grad (e.g. frames from a differentiable pipeline) do not join the graph."""
    X = X.detach() if torch.is_tensor(X) else X
    if isinstance(frames, Frames) and (frames.A.requires_grad or frames.b.requires_grad):
        frames = Frames(frames.A.detach(), frames.b.detach(), frames.mask, validate=False)
    return X, frames


class TPGMM(BaseMixture, CholeskyMixtureParameters, nn.Module):
    """Task-parameterized Gaussian mixture model (3.1)-(3.9), (4.1)-(4.9).

    Validated here; ``get_params`` / ``set_params`` (changing ``n_components``, ``n_frames``,
    ``n_features`` or ``local_features`` un-fits the model). Not fitted until ``fit``,
    ``from_parameters``, ``load_state_dict`` (of a fitted model) or ``load``: methods that need
    parameters raise :class:`~torch_tpgmm.exceptions.NotFittedError` before. ``save(path)`` /
    ``TPGMM.load(path)`` keep the hyperparameters with the weights.

    Parameters
    ----------
    n_components : int
        K.
    n_frames : int
        P, number of candidate frames.
    n_features : int
        D, global dimension of the data.
    local_features : int, optional
        Dj (default D); frames may be ``D x Dj`` with ``Dj <= D``.
    e_step : {"thesis", "tensor"}, default "thesis"
        The thesis's E-step (3.4)/(4.4) or PbDlib's tensor GMM (module docstring).
    init : {"kbins", "kmeans", "random", "none"}, default "kbins"
        Equal time intervals of each demonstration (4.1); k-means on the stacked local
        projections (invariant to the global coordinate system, as EM is); random; warm start.
    max_iter, tol, reg_covar, n_init, n_iter_no_change, keep, random_state, progress
        As :class:`torch_tpgmm.GMM` (``reg_covar`` is added to every local covariance after each
        M-step; ``n_iter_no_change`` matters for the thesis E-step, whose likelihood can fall for a
        while and rise again).
    dtype : torch.dtype, optional
        Of the parameters; ``fit`` moves the module to the data's.
    device : torch.device or str, optional
        Of the parameters; ``fit`` moves the module to the data's.
    batch_shape : tuple, default ()
        ``()`` (one model) or ``(B,)``: B independent TP-GMMs (skills) of the same K, P, D fitted
        in one call (:mod:`torch_tpgmm.mixtures.tpgmm_batch`): ``fit`` then takes X (B, N, D) and
        frames with leading dims (B,), (B, M) or (B, N); the parameters get a leading dim B; each
        skill stops on its own, so skill b equals the fit of its data alone; ``regress``,
        ``product_parameters``, ``log_prob`` / ``score`` run over the skills.

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid (e.g. ``local_features > n_features``).
    """

    _structural_params = ("n_components", "n_frames", "n_features", "local_features", "batch_shape")
    _em_desc = "TP-GMM EM"
    _fitted_attrs = BaseMixture._fitted_attrs + ("reference_A", "reference_b", "reference_b_std", "reference_count")

    def __init__(
        self,
        n_components: int,
        n_frames: int,
        n_features: int,
        local_features: int | None = None,
        e_step: str = "thesis",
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
        device=None,
    ):
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params.update(check_positive_ints(params, ("n_components", "n_frames", "n_features")))
        Dj = params["local_features"]
        params["local_features"] = params["n_features"] if Dj is None else check_positive_int(Dj, "local_features")
        if params["local_features"] > params["n_features"]:
            raise ValueError("local_features: must be <= n_features (frames are D x Dj with Dj <= D)")
        params["e_step"] = check_choice(params["e_step"], "e_step", E_STEPS)
        params["batch_shape"] = check_batch_shape(params["batch_shape"])
        if len(params["batch_shape"]) > 1:
            raise ValueError(f"batch_shape: a TP-GMM takes () or (B,), got {tuple(params['batch_shape'])}")
        return params

    def _build(self, dtype, device) -> None:
        K, P, Dj, b = self.n_components, self.n_frames, self.local_features, self.batch_shape
        kw = dict(dtype=dtype, device=device)
        self.logits = nn.Parameter(torch.zeros(*b, K, **kw))
        self.means = nn.Parameter(torch.zeros(*b, P, K, Dj, **kw))
        self.raw_scale_tril = nn.Parameter(torch.zeros(*b, P, K, Dj, Dj, **kw))
        # the demonstrations' mean frames (set by fit; in the state_dict's extra state), for the "mean" /
        # "broad" missing-frame strategies (mixtures.missing_frames)
        self.reference_A = self.reference_b = self.reference_b_std = self.reference_count = None
        self._tpgmr_cache = FrameFreeCache()  # TP-GMR's frame-independent parts (mixtures.tpgmr)

    @classmethod
    def from_parameters(cls, weights: Tensor, means: Tensor, covariances: Tensor, **hyperparameters) -> "TPGMM":
        """A fitted TP-GMM from its local parameters; the global dimension D is taken equal to Dj.
        With a leading skill dim B on all three (``(B, K)``, ``(B, P, K, Dj)``, ...), a batch of skills
        (``batch_shape=(B,)``).

        Parameters
        ----------
        weights : Tensor (K,)
            Priors, positive.
        means : Tensor (P, K, Dj)
            Local centres ``Z^mu``.
        covariances : Tensor (P, K, Dj, Dj)
            Local covariances ``Z^Sigma``, positive definite.
        **hyperparameters
            Other constructor arguments (``e_step``, ``reg_covar``, ...).

        Returns
        -------
        TPGMM

        Raises
        ------
        ValueError
            Naming the argument on bad shapes, NaN/Inf, non-positive weights or covariances that are
            not positive definite.
        """
        weights, means, covariances = check_parameters(weights, means, covariances)
        if means.dim() not in (3, 4):
            raise ValueError(f"means: expected (P, K, Dj) or (B, P, K, Dj), got {tuple(means.shape)}")
        *b, P, K, Dj = means.shape
        check_parameter_shapes(weights, covariances, (*b, K), (*b, P, K, Dj, Dj))
        if b:
            hyperparameters = {**hyperparameters, "batch_shape": tuple(b)}
        model = cls(K, P, Dj, dtype=means.dtype, device=means.device, **hyperparameters)
        return model.set_parameters(weights.log(), means, G.cholesky(covariances, "covariances"))

    # ------------------------------------------------------------------ data preparation
    def _check_frames(self, frames: Frames, name: str = "frames", dtype: torch.dtype | None = None) -> Frames:
        if not isinstance(frames, Frames):
            raise ValueError(f"{name}: expected a torch_tpgmm.Frames, got {type(frames).__name__}")
        if frames.n_frames != self.n_frames:
            raise ValueError(f"{name}: has {frames.n_frames} frames, the model {self.n_frames}")
        if frames.n_features != self.n_features or frames.local_features != self.local_features:
            raise ValueError(
                f"{name}: A is {frames.n_features} x {frames.local_features}, the model needs "
                f"{self.n_features} x {self.local_features}"
            )
        dtype = self.dtype if dtype is None else dtype
        if frames.dtype != dtype:
            raise ValueError(f"{name}: dtype {frames.dtype} does not match {'the model' if dtype == self.dtype else 'X'}'s "
                             f"{dtype} (X, the frames and the model share one dtype: convert X or the frames)")
        obs = frames.mask
        if not (bool(torch.isfinite(frames.A).all()) and bool(torch.isfinite(frames.b).all())):
            A_ok = torch.isfinite(frames.A).flatten(-2).all(-1)
            b_ok = torch.isfinite(frames.b).all(-1)
            if bool((obs & ~(A_ok & b_ok)).any()):
                raise ValueError(f"{name}: A or b holds NaN/Inf where a frame is observed (mask True)")
        return frames

    def _remember_frames(self, frames: Frames) -> None:
        """Keep the demonstrations' mean frames (:func:`~torch_tpgmm.mixtures.missing_frames.mean_frames`):
        ``reference_A (P, D, Dj)``, ``reference_b``, ``reference_b_std (P, D)``, ``reference_count (P,)``
        (plain tensors, saved in the ``state_dict``'s extra state: not parameters, not buffers)."""
        with torch.no_grad():
            ref = missing_frames.mean_frames(frames)
        self.reference_A, self.reference_b, self.reference_b_std, self.reference_count = (
            t.detach().clone() for t in ref)

    def mixing_log_weights(self, mask: Tensor) -> Tensor:
        """``log pi_i`` of datapoints / steps that observe the frames ``mask``.

        The thesis's model uses the same priors whatever is observed; a pattern-gated model
        (:class:`~torch_tpgmm.mixtures.observation_patterns.PatternTPGMM`) does not.

        Parameters
        ----------
        mask : Tensor (..., P) of bool

        Returns
        -------
        Tensor (..., K)
        """
        return self.log_weights.expand(*mask.shape[:-1], self.n_components)

    def infer_frames(self, X: Tensor, frames: Frames, *, which: Sequence[int], lengths: Sequence[int] | None = None,
                     **options):
        """Frames ``which`` estimated from the observed rows ``X`` by maximising the exact product
        likelihood: :func:`torch_tpgmm.mixtures.frame_inference.infer_frames`.

        Parameters
        ----------
        X : Tensor (N, D)
        frames : Frames
        which : sequence of int
            The frames to estimate.
        lengths : sequence of int, optional
        **options
            Passed to :func:`~torch_tpgmm.mixtures.frame_inference.infer_frames`.

        Returns
        -------
        FrameInference
            As :func:`~torch_tpgmm.mixtures.frame_inference.infer_frames`.
        """
        self._single("infer_frames")
        return frame_inference.infer_frames(self, X, frames, which=which, lengths=lengths, **options)

    # ------------------------------------------------------------------ the product (3.1)-(3.3)
    def _augmented_cholesky(self, A_inv, b_local, mask, W=None, features=None, means=None, scale_tril=None) -> Tensor:
        """Cholesky of the augmented product precision for G frame sets: (G, K, D+1, D+1).

        With precomputed ``features`` (EM: frames fixed during the fit) one GEMM with the
        weights ``W``; otherwise built directly (:func:`augmented_product_precision`).
        """
        D = self.n_features
        if features is not None:
            return augmented_product_cholesky(features, W, D)
        lam = augmented_product_precision(A_inv, b_local, mask, self.means if means is None else means,
                                          self.scale_tril if scale_tril is None else scale_tril)
        return cholesky_unit_corner(lam)

    def product_parameters(self, frames: Frames) -> tuple[Tensor, Tensor, Tensor]:
        """Differentiable product of the transformed local Gaussians (3.1)-(3.3) / (4.1)-(4.3).

        Only observed frames enter each product.

        Parameters
        ----------
        frames : Frames
            Leading dims ``(*T)``.

        Returns
        -------
        weights : Tensor (K,)
        means : Tensor (*T, K, D)
        covariances : Tensor (*T, K, D, D)

        Raises
        ------
        ValueError
            Naming ``frames`` when they do not match the model (P, D, Dj, dtype) or hold NaN/Inf
            where observed.
        """
        self._check_fitted("product")
        frames = self._check_frames(frames)
        if self.batch_shape:
            return tpgmm_batch.product_parameters(self, frames)
        T = frames.batch_shape
        fr = frames.expand(1) if not T else frames
        flat = Frames(fr.A.reshape(-1, *fr.A.shape[-3:]), fr.b.reshape(-1, *fr.b.shape[-2:]),
                      fr.mask.reshape(-1, fr.n_frames), validate=False)
        A_inv, b_local = flat.inverse_affine()
        L_aug = self._augmented_cholesky(A_inv, b_local, flat.mask)
        D = self.n_features
        L = L_aug[..., :D, :D]
        w = -L_aug[..., D, :D]
        mean = torch.linalg.solve_triangular(L.transpose(-1, -2), w.unsqueeze(-1), upper=True).squeeze(-1)
        cov = G.symmetrize(torch.cholesky_inverse(L))
        K, D = self.n_components, self.n_features
        mean = mean.reshape(*T, K, D)
        cov = cov.reshape(*T, K, D, D)
        return self.weights, mean, cov

    def product(self, frames: Frames) -> GMM:
        """The per-time-step GMM of (3.1)-(3.3) / (4.1)-(4.3).

        The returned module holds copies; use :meth:`product_parameters` for gradients.

        Parameters
        ----------
        frames : Frames
            Leading dims ``(*T)``.

        Returns
        -------
        GMM
            With ``batch_shape`` = the frames' leading dims.
        """
        w, mu, cov = self.product_parameters(frames)
        T = mu.shape[:-2]
        with torch.no_grad():
            return GMM.from_parameters(w.detach().expand(*T, -1), mu.detach(), cov.detach())

    # ------------------------------------------------------------------ likelihoods
    def _local_mahalanobis(self, Z: Tensor, means: Tensor, scale_tril: Tensor) -> Tensor:
        """``|L_{i,j}^{-1}(z_{n,j} - Z^mu_{i,j})|^2``: Z (N, P, Dj) -> (N, P, K)."""
        Zt = Z.transpose(0, 1)  # (P, N, Dj)
        P, N, Dj = Zt.shape
        per_point = Z.element_size() * P * means.shape[1] * (2 * Dj + 1)  # the whitened residuals (P, n, K Dj)
        record = torch.is_grad_enabled() and any(t.requires_grad for t in (Z, means, scale_tril))
        maha = chunked(lambda z: G.component_mahalanobis(z, means, scale_tril), N, per_point,
                       (Zt,), record, dim=1, whole=(means, scale_tril))  # (P, N, K), in chunks of datapoints
        return maha.transpose(0, 1)

    def _component_log_prob(self, obs: _Observations, e_step: str, params=None) -> Tensor:
        """``log pi_i + log p(x_n | i)`` under the chosen E-step: (N, K)."""
        return self._component_log_prob_t(obs, e_step, params).t()

    def _component_log_prob_t(self, obs: _Observations, e_step: str, params=None, check: bool = True,
                              centred: bool = False) -> Tensor:
        """As :meth:`_component_log_prob`, transposed: (K, N) (a view for the grouped paths).

        ``centred``: the means in ``params`` are the local centres minus ``obs.shift`` (EM's
        working representation; ``obs.shift`` equals ``obs.zshift`` when both exist).
        """
        log_w, means, L = params if params is not None else (self.log_weights, self.means, self.scale_tril)
        if e_step == "thesis" and obs.Bz is not None:
            mc = means if centred else means - obs.zshift.unsqueeze(1)
            return thesis_log_prob_soa(obs.Bz, obs.mask_t, log_w, mc, L, check, obs.features)
        if centred:
            means = means + obs.shift.transpose(0, 1)
        return self._component_log_prob_nk(obs, e_step, (log_w, means, L)).t()

    def _component_log_prob_nk(self, obs: _Observations, e_step: str, params) -> Tensor:
        log_w, means, L = params
        m = obs.mask_f if obs.mask_f is not None else obs.mask.to(obs.Z.dtype)
        maha = self._local_mahalanobis(obs.Z, means, L)  # (N, P, K)
        if e_step == "tensor":
            Dj = L.shape[-1]
            lp = -0.5 * (maha + Dj * G.LOG_2PI) - G.half_log_det(L).unsqueeze(0)  # (N, P, K)
            return log_w + (lp * m.unsqueeze(-1)).sum(1)
        D = self.n_features
        K = means.shape[1]
        if obs.features is not None:  # frames fixed during EM: one GEMM for every product
            G_ = obs.features.shape[0]
            lam = obs.features.reshape(-1, obs.features.shape[-1]) @ product_weights(means, L)  # (G (D+1)^2, K)
            lam = lam.view(G_, D + 1, D + 1, K)
        else:
            lam = augmented_product_precision(obs.A_inv, obs.b_local, obs.group_mask, means, L).permute(0, 2, 3, 1)
            G_ = lam.shape[0]
        soa = lam.permute(1, 2, 0, 3).reshape(D + 1, D + 1, G_ * K)
        half_logdet_lam, c = (t.view(G_, K) for t in logdet_and_residual(soa))
        quad = (maha * m.unsqueeze(-1)).sum(1) - obs.gather(c)  # (N, K)
        return log_w - 0.5 * (D * G.LOG_2PI + quad) + obs.gather(half_logdet_lam)

    def _prepare(self, X: Tensor, frames: Frames, lengths=None) -> _Observations:
        self._check_fitted("log_prob")
        X = check_data(X, self.n_features, name="X", dtype=self.dtype, device=self.means.device)
        frames = self._check_frames(frames)
        if lengths is not None:
            lengths = check_lengths(lengths, X.shape[0])
        return _observations(X, frames, lengths)

    def log_prob(self, X: Tensor, frames: Frames, *, lengths: Sequence[int] | None = None) -> Tensor:
        """Exact log-density of each datapoint under its product model (3.1)-(3.3). Differentiable.

        Parameters
        ----------
        X : Tensor (N, D)
            Data in global coordinates, of the model's dtype and device.
        frames : Frames
            Leading dims (), (N,) or (M,) (per demonstration, with ``lengths``).
        lengths : sequence of int, optional
            Demonstration lengths (summing to N) when frames are given per demonstration.

        Returns
        -------
        Tensor (N,)

        Raises
        ------
        ValueError
            Naming ``X``, ``frames`` or ``lengths``.
        """
        if self.batch_shape:
            self._check_fitted("log_prob")
            X = check_data(X, self.n_features, self.batch_shape, name="X", dtype=self.dtype, device=self.means.device)
            lengths = None if lengths is None else check_lengths(lengths, X.shape[-2])
            bo = tpgmm_batch.prepare(self, X, self._check_frames(frames), lengths=lengths)
            return G.logsumexp(self._batch_component_log_prob(bo), -2)
        obs = self._prepare(X, frames, lengths)
        return G.logsumexp(self._component_log_prob(obs, "thesis"), -1)

    def _batch_component_log_prob(self, bo) -> Tensor:
        """``log pi_i + log p(x_n | i)`` (3.4) of a batch's skills: bo
        (:class:`~torch_tpgmm.mixtures.tpgmm_batch.BatchedObservations`) -> (B, K, N)."""
        return tpgmm_batch.component_log_prob(self, bo, "thesis", (self.log_weights, self.means, self.scale_tril))

    def forward(self, X: Tensor, frames: Frames, *, lengths: Sequence[int] | None = None) -> Tensor:
        """The module's forward: :meth:`log_prob`.

        Parameters
        ----------
        X : Tensor (N, D)
            Data in global coordinates, of the model's dtype and device.
        frames : Frames
            Leading dims (), (N,) or (M,) (per demonstration, with ``lengths``).
        lengths : sequence of int, optional
            Demonstration lengths (summing to N) when frames are given per demonstration.

        Returns
        -------
        Tensor (N,)
        """
        return self.log_prob(X, frames, lengths=lengths)

    def score(self, X: Tensor, frames: Frames, *, lengths: Sequence[int] | None = None) -> float:
        """Exact mean log-likelihood per datapoint of the product model.

        Parameters
        ----------
        X : Tensor (N, D)
            Data in global coordinates, of the model's dtype and device.
        frames : Frames
            Leading dims (), (N,) or (M,) (per demonstration, with ``lengths``).
        lengths : sequence of int, optional
            Demonstration lengths (summing to N) when frames are given per demonstration.

        Returns
        -------
        float
            Or a detached (B,) tensor for a batch of skills.
        """
        return scores(self.log_prob(X, frames, lengths=lengths).mean(-1))

    @property
    def n_parameters(self) -> int:
        """Free parameters: ``K - 1`` priors and, per frame, ``K`` local means and full
        covariances, ``P K (Dj + Dj (Dj+1)/2)`` (scikit-learn's count per frame)."""
        K, P, Dj = self.n_components, self.n_frames, self.local_features
        return K - 1 + P * K * (Dj + Dj * (Dj + 1) // 2)

    def bic(self, X: Tensor, frames: Frames, *, lengths: Sequence[int] | None = None) -> float:
        """Bayesian information criterion of the product model, ``-2 N score + n_parameters log N``
        (scikit-learn's definition; lower is better).

        Parameters
        ----------
        X : Tensor (N, D)
            Data in global coordinates, of the model's dtype and device.
        frames : Frames
            Leading dims (), (N,) or (M,) (per demonstration, with ``lengths``).
        lengths : sequence of int, optional
            Demonstration lengths (summing to N) when frames are given per demonstration.

        Returns
        -------
        float
        """
        score = self.score(X, frames, lengths=lengths)  # validates X
        return -2 * X.shape[-2] * score + self.n_parameters * math.log(X.shape[-2])

    def aic(self, X: Tensor, frames: Frames, *, lengths: Sequence[int] | None = None) -> float:
        """Akaike information criterion ``-2 N score + 2 n_parameters`` (scikit-learn's definition).

        Parameters
        ----------
        X : Tensor (N, D)
            Data in global coordinates, of the model's dtype and device.
        frames : Frames
            Leading dims (), (N,) or (M,) (per demonstration, with ``lengths``).
        lengths : sequence of int, optional
            Demonstration lengths (summing to N) when frames are given per demonstration.

        Returns
        -------
        float
        """
        score = self.score(X, frames, lengths=lengths)
        return -2 * X.shape[-2] * score + 2 * self.n_parameters

    def predict_proba(self, X: Tensor, frames: Frames, *, lengths: Sequence[int] | None = None) -> Tensor:
        """Responsibilities ``gamma_{n,i}`` of the model's E-step (3.4)/(4.4) (or the tensor one).

        Parameters
        ----------
        X : Tensor (N, D)
            Data in global coordinates, of the model's dtype and device.
        frames : Frames
            Leading dims (), (N,) or (M,) (per demonstration, with ``lengths``).
        lengths : sequence of int, optional
            Demonstration lengths (summing to N) when frames are given per demonstration.

        Returns
        -------
        Tensor (N, K)
        """
        self._single("predict_proba")
        obs = self._prepare(X, frames, lengths)
        return G.softmax(self._component_log_prob(obs, self.e_step), -1)

    # ------------------------------------------------------------------ EM
    def _m_step(self, obs: _Observations, resp: Tensor, reg_covar: float):
        """(3.5)-(3.6) / (4.5)-(4.6): per-frame weighted moments over ``W_j`` only.

        resp (K, N) (component-major); returns log_weights (K,), means (P, K, Dj) *centred*
        (add ``obs.shift`` for the local centres ``Z^mu``), scale_tril (P, K, Dj, Dj).
        Uses the centred projections prepared once by :meth:`fit`. Same arithmetic as
        :func:`torch_tpgmm.mixtures.gmm.em_m_step` (``pi_i = N_i / N``, weighted means, one-pass
        covariances from the second moments while their cancellation bound allows, else
        two passes, ``+ reg_covar I``), with the first and second moments of every frame
        from one matrix product and one synchronisation.
        """
        N = resp.shape[-1]
        eps = torch.finfo(resp.dtype).eps
        masked = obs.weight_mask is not None
        def frame_weights():  # (P, K, N): responsibilities restricted to W_j
            return resp.unsqueeze(0) * obs.weight_mask if masked else resp.unsqueeze(0).expand(self.n_frames, *resp.shape)

        if obs.stats is None:  # float32: two-pass covariances as in em_m_step
            w = frame_weights()
            _, mu, L = em_m_step(obs.centred, w, reg_covar, "full", obs.moments, component_major=True)
            log_w = (resp.sum(-1) + 10 * eps).log() - math.log(N)
            return log_w, mu, L
        P, _, Dj = obs.centred.shape
        K = resp.shape[0]
        if masked:
            w = frame_weights()
            S = torch.bmm(w, obs.stats)  # (P, K, Dj + Dj (Dj+1)/2)
            nk = w.sum(-1) + 10 * eps  # (P, K)
            log_w = (resp.sum(-1) + 10 * eps).log() - math.log(N)
            Sn = S / nk.unsqueeze(-1)  # weighted first and (packed) second moments
        else:  # the same moments, the responsibilities normalised before the product
            nk1 = resp.sum(-1, keepdim=True) + 10 * eps  # (K, 1)
            log_w = nk1.log().squeeze(-1) - math.log(N)
            Sn = ((resp / nk1) @ obs.stats).view(K, P, -1).transpose(0, 1)
        mu = Sn[..., :Dj]  # (P, K, Dj)
        S2 = Sn[..., Dj:].index_select(-1, obs.sym_index).view(P, K, Dj, Dj)
        cov = S2 - mu.unsqueeze(-1) * mu.unsqueeze(-2)  # exactly symmetric
        var = cov.diagonal(dim1=-2, dim2=-1)
        scale = S2.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True)
        ok = (var * (1e-10 / (16 * Dj * eps)) > scale).flatten(-2)  # em_m_step's cancellation bound
        cov.diagonal(dim1=-2, dim2=-1).add_(reg_covar)
        L, info = torch.linalg.cholesky_ex(cov)
        if not bool(torch.cat([ok, info == 0], -1).all()):
            # rare: tight clusters (two passes needed) or a failed factorisation -> the reference path
            _, mu, L = em_m_step(obs.centred, frame_weights(), reg_covar, "full", obs.moments, component_major=True)
        return log_w, mu, L

    def fit(self, X: Tensor, frames: Frames, *, lengths: Sequence[int] | None = None,
            distributed: bool = False) -> "TPGMM":
        """Fit by one EM over all frames (3.4)-(3.6) / (4.4)-(4.6), the template of
        :class:`~torch_tpgmm.mixtures.base.BaseMixture`.

        Frames per demonstration are constant within each demonstration: their products are then
        computed once per demo. Sets ``n_iter_``, ``converged_``, ``log_likelihood_history_``
        ((n_iter_ + 1,): the E-step's objective for the initial parameters and after each iteration:
        the exact product log-likelihood for ``e_step="thesis"``, so ``score`` of the fitted model
        equals the returned iterate's entry; the stacked-local likelihood, which the tensor EM
        increases monotonically, for ``"tensor"``), ``best_log_likelihood_`` and ``lower_bound_``,
        ``reg_covar_``, ``data_range_`` ((2, D): the input range of :meth:`regress`).

        Parameters
        ----------
        X : Tensor (N, D)
            Data in global coordinates, ``N >= n_components``.
        frames : Frames
            Leading dims (), (N,) or (M,) (M = len(lengths)), of X's dtype.
        lengths : sequence of int, optional
            Demonstration lengths (summing to N): for ``init="kbins"`` and frames per demonstration.
        distributed : bool, default False
            Inside an initialised ``torch.distributed`` process group, X and frames are this rank's
            shard (whole demonstrations; rank order is data order) and EM all-reduces the per-frame
            statistics (:mod:`torch_tpgmm.mixtures.statistics`).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X``, ``frames`` or ``lengths`` on bad data (the model is then unchanged), e.g. a
            frame never observed in the demonstrations.
        """
        if self.batch_shape:
            return self._fit_batch(X, frames, lengths, distributed)
        if distributed is not False:
            from .streaming import fit_chunks
            chunk = (X, frames) if lengths is None else (X, frames, lengths)
            return fit_chunks(self, [chunk], distributed=distributed, cache=True)
        X = check_data(X, self.n_features, name="X", min_points=self.n_components)
        frames = self._check_frames(frames, dtype=X.dtype)
        if lengths is not None:
            lengths = check_lengths(lengths, X.shape[0])
        obs = self._em_observations(X, frames, lengths)
        return self._fit_em((obs, lengths, frames), X)

    def _fit_batch(self, X, frames, lengths, distributed) -> "TPGMM":
        """``fit`` of a batch of skills (:mod:`torch_tpgmm.mixtures.tpgmm_batch`): X (B, N, D)."""
        if distributed is not False:
            raise ValueError("distributed: distributed and streaming fits take one model (batch_shape=())")
        X = check_data(X, self.n_features, self.batch_shape, name="X", min_points=self.n_components)
        frames = self._check_frames(frames, dtype=X.dtype)
        if lengths is not None:
            lengths = check_lengths(lengths, X.shape[-2])
        obs = tpgmm_batch.prepare(self, X, frames, lengths=lengths)
        return self._fit_em((obs, lengths, frames), X, steps=tpgmm_batch.BatchedSteps(self))

    def _em_prepare(self, data):
        obs, lengths, frames = data  # obs: _em_observations (centred local data and moments)
        return obs, lengths, obs.shift.transpose(0, 1), frames  # the loop works with local means centred by (P, 1, Dj)

    def _em_initial(self, state, generator):
        obs, lengths = state[0], state[1]
        R = self._initial_responsibilities(obs, lengths, generator)
        return self._m_step(obs, R.t(), self.reg_covar)

    def _em_current(self, state):
        obs, shift = state[0], state[2]
        kw = dict(dtype=obs.X.dtype, device=obs.X.device)
        return self.log_weights.detach().to(**kw), self.means.detach().to(**kw) - shift, self.scale_tril.detach().to(**kw)

    def _em_e_step(self, state, params):  # (3.4) / (4.4), or the tensor E-step
        lp = self._component_log_prob_t(state[0], self.e_step, params, check=False, centred=True)  # (K, N)
        e, tot, top = G.shifted_exp(lp, 0)
        return (tot.log() + top).mean(), (e, tot)

    def _em_m_step(self, state, stats):
        e, tot = stats
        return self._m_step(state[0], e.div_(tot), self.reg_covar)

    def _em_diagnose(self, state, params) -> None:
        obs = state[0]
        if self.e_step == "thesis" and obs.Bz is not None:  # raises if a product precision is not PD
            self._component_log_prob_t(obs, self.e_step, params, centred=True)

    def _em_store(self, state, params) -> None:
        lw, mu, L = params
        self.set_parameters(lw, mu + state[2], L)
        self._remember_frames(state[3])

    def _em_observations(self, X: Tensor, frames: Frames, lengths) -> _Observations:
        """The data of an EM fit prepared once (checked ``X``, ``frames``, ``lengths``): projections,
        centred local data and their moments. Pure (the model is not touched). Raises
        ``ValueError`` when a frame is never observed ((4.5)-(4.6) would have nothing to sum)."""
        N = X.shape[0]
        with torch.no_grad():
            obs = _observations(X, frames, lengths)
            seen = obs.mask.sum(0)  # (P,)
            if bool((seen == 0).any()):
                bad = [j for j in range(self.n_frames) if int(seen[j]) == 0]
                raise ValueError(f"frames: frame(s) {bad} are never observed in the demonstrations")
            mf = obs.mask.to(X.dtype)
            obs.mask_f = mf
            obs.weight_mask = None if bool(obs.mask.all()) else mf.transpose(0, 1).unsqueeze(1)  # (P, 1, N)
            obs.shift = ((obs.Z * mf[..., None]).sum(0) / seen[:, None].to(X.dtype)).unsqueeze(0)  # (1, P, Dj)
            obs.centred = ((obs.Z - obs.shift) * mf[..., None]).transpose(0, 1).contiguous()  # (P, N, Dj)
            if X.dtype == torch.float64:
                obs.moments = (obs.centred.unsqueeze(-1) * obs.centred.unsqueeze(-2)).flatten(-2)
                Dj = self.local_features
                ci, di = torch.triu_indices(Dj, Dj, device=X.device)
                packed = obs.centred[..., ci] * obs.centred[..., di]  # (P, N, Dj (Dj+1)/2)
                stats = torch.cat([obs.centred, packed], -1)  # (P, N, Dj + Dj (Dj+1)/2)
                obs.stats = stats.contiguous() if obs.weight_mask is not None else stats.transpose(0, 1).reshape(N, -1)
                full = torch.zeros(Dj, Dj, dtype=torch.long, device=X.device)
                full[ci, di] = torch.arange(len(ci), device=X.device)
                full[di, ci] = torch.arange(len(ci), device=X.device)
                obs.sym_index = full.flatten()
        return obs

    def _initial_responsibilities(self, obs: _Observations, lengths, generator) -> Tensor:
        data = obs.X
        if self.init == "kmeans":
            # stacked local projections; unobserved entries take the frame's mean
            m = obs.mask[..., None]
            mean = (obs.Z * m).sum(0) / m.sum(0).clamp_min(1)
            Zs = torch.where(m, obs.Z, mean).reshape(obs.X.shape[0], -1)
            data = Zs / Zs.std(0).clamp_min(torch.finfo(Zs.dtype).eps)
        return initialisers.responsibilities(self.init, data, self.n_components, lengths=lengths, random_state=generator)

    def refine(
        self,
        X: Tensor,
        frames: Frames,
        *,
        steps: int = 100,
        lr: float = 1e-2,
        optimizer: str = "adam",
        lengths: Sequence[int] | None = None,
    ) -> "TPGMM":
        """Gradient ascent on the exact mean log-likelihood of the product model.

        Keeps the best parameters seen, so it never ends below where it started (e.g. EM's result
        with the thesis's E-step). Sets ``refine_history_``.

        Parameters
        ----------
        X : Tensor (N, D)
        frames : Frames
            As for :meth:`fit`.
        steps : int, default 100
            Optimiser steps (>= 0).
        lr : float, default 1e-2
            Step size (positive).
        optimizer : {"adam", "lbfgs"}, default "adam"
        lengths : sequence of int, optional
            With frames per demonstration.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X``, ``frames``, ``steps``, ``lr`` or ``optimizer``.
        """
        self._single("refine")
        steps = check_positive_int(steps, "steps", allow_zero=True)
        X, frames = _constants(X, frames)
        with torch.no_grad():
            obs = self._prepare(X, frames, lengths)

        def objective():
            return G.logsumexp(self._component_log_prob(obs, "thesis"), -1).mean()

        run_refinement(self, objective, steps, lr, optimizer, self.progress)
        return self

    # ------------------------------------------------------------------ TP-GMR (mixtures.tpgmr)

    def _check_query(self, x_in: Tensor, frames: Frames) -> Tensor:
        x_in = check_tensor(x_in, "x_in", self.dtype, self.means.device)
        if x_in.dim() < 1:
            raise ValueError("x_in: expected (T, Di)")
        return x_in

    def regress(
        self,
        x_in: Tensor,
        frames: Frames,
        input_dims: Sequence[int],
        output_dims: Sequence[int],
        *,
        covariance: str = "moment_matching",
        return_weights: bool = False,
        missing: str = "observed",
    ):
        """TP-GMR (3.8)-(3.9): ``p(x_O | x_I)`` under the product model of each step.

        Differentiable w.r.t. x_in, A, b and the local parameters. A query outside the input range of
        the training data warns (:class:`~torch_tpgmm.exceptions.ExtrapolationWarning`, once per call).

        Parameters
        ----------
        x_in : Tensor (T, Di)
            Query inputs.
        frames : Frames
            Leading dims (T,) (moving frames) or () (fixed frames: the product is computed once).
        input_dims, output_dims : sequence of int
            Disjoint feature indices (Di and Do of them).
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
            The output covariance estimator: exact moment matching, (4.8) or (2.31).
        return_weights : bool, default False
            Also return the GMR weights.
        missing : {"observed", "mean", "broad", "infer"}, default "observed"
            How unobserved frames enter: the product over the observed frames only (4.1)-(4.3), or
            completed first by :func:`~torch_tpgmm.mixtures.missing_frames.impute_frames`.

        Returns
        -------
        mean : Tensor (T, Do)
        covariance : Tensor (T, Do, Do)
        h : Tensor (T, K)
            Only with ``return_weights``.

        Raises
        ------
        ValueError
            Naming ``x_in``, ``frames``, the dims, ``covariance`` or ``missing``.
        """
        check_choice(missing, "missing", missing_frames.STRATEGIES)
        if missing != "observed":
            self._single(f"regress(missing={missing!r})")
            frames = missing_frames.impute_frames(self, frames, missing, x_in=x_in, input_dims=input_dims,
                                                  output_dims=output_dims)
        if G.records_autograd(self.logits, self.means, self.raw_scale_tril, x_in,
                              getattr(frames, "A", None), getattr(frames, "b", None)):
            return self._regress(x_in, frames, input_dims, output_dims, covariance, return_weights)
        # no autograd wanted: run under inference mode (less dispatch per operation) and
        # hand back normal tensors, which callers may still use in later autograd
        with torch.inference_mode():
            out = self._regress(x_in, frames, input_dims, output_dims, covariance, return_weights)
        return tuple(t.clone() for t in out)

    def _regress(self, x_in, frames, input_dims, output_dims, covariance, return_weights):
        """The checks of :meth:`regress`, then :func:`torch_tpgmm.mixtures.tpgmr.regress`."""
        x_in, frames, i, o = self._regress_arguments(x_in, frames, input_dims, output_dims, covariance)
        if self.batch_shape:  # a batch of skills: mixtures.tpgmm_batch (checks its query shapes)
            return tpgmm_batch.regress(self, x_in, frames, o, i, covariance, return_weights)
        return tpgmr.regress(self, x_in, frames, o, i, covariance, return_weights, self._tpgmr_cache)

    def _regress_arguments(self, x_in, frames, input_dims, output_dims, covariance):
        """The checked arguments of :meth:`regress`: ``(x_in, frames, input index, output index)``;
        warns when x_in extrapolates."""
        check_covariance(covariance)
        self._check_fitted("regress")
        x_in = self._check_query(x_in, frames)
        frames = self._check_frames(frames)
        i, o = G.split_dims(input_dims, output_dims, self.n_features)
        if x_in.shape[-1] != len(i):
            raise ValueError(f"x_in: last dimension {x_in.shape[-1]} != len(input_dims)={len(i)}")
        rng = getattr(self, "data_range_", None)
        if rng is not None and self.batch_shape:  # (B, 2, D): the skills' joint input range
            rng = torch.stack([rng[:, 0].amin(0), rng[:, 1].amax(0)])
        check_extrapolation(x_in, rng, i, f"{type(self).__name__}.regress")
        if self.batch_shape:
            return x_in, frames, i, o
        T = frames.batch_shape
        if not T or tuple(T) == tuple(x_in.shape[:-1]):
            ok = True
        else:
            try:
                ok = torch.broadcast_shapes(T, x_in.shape[:-1]) == torch.Size(x_in.shape[:-1])
            except RuntimeError:
                ok = False
        if not ok:
            raise ValueError(f"x_in: leading shape {tuple(x_in.shape[:-1])} does not match frames' {tuple(T)}")
        return x_in, frames, i, o

    def frame_importance(
        self,
        x_in: Tensor,
        frames: Frames,
        input_dims: Sequence[int],
        output_dims: Sequence[int],
        per_dimension: bool = False,
    ) -> Tensor:
        """Relative importance of each frame per step (4.7)-(4.9).

        ``F_{n,j} = |Sigma_{n,j}^{-1}| / sum_k |Sigma_{n,k}^{-1}|`` with
        ``Sigma_{n,j} = sum_i h_i(x_I) (Sigma^O - Sigma^OI (Sigma^I)^{-1} Sigma^IO)`` of
        ``Sigma_{n,i,j} = A_{n,j} Z^Sigma_{i,j} A_{n,j}^T`` (4.8)-(4.9), ``h_i`` the GMR weights of the
        product model. Computed in log space; unobserved frames get 0.

        Parameters
        ----------
        x_in : Tensor (T, Di)
        frames : Frames
            Leading dims (T,) or ().
        input_dims, output_dims : sequence of int
        per_dimension : bool, default False
            The importance per output direction (thesis Fig. 3.14): (4.7) on the one-dimensional
            marginals, ``F_{n,j,d} = (Sigma_{n,j})_{dd}^{-1} / sum_k (Sigma_{n,k})_{dd}^{-1}``.

        Returns
        -------
        Tensor (T, P) or (T, P, Do)
            Summing to 1 over the frames.

        Raises
        ------
        ValueError
            When the frames are not square (``local_features != n_features``), or naming ``x_in``.
        """
        self._single("frame_importance")
        if self.local_features != self.n_features:
            raise ValueError("frame_importance: needs square frames (local_features == n_features)")
        self._check_fitted("frame_importance")
        x_in = self._check_query(x_in, frames)
        # the same query shapes as regress: x_in (*Q, Di), frames (*T,) broadcasting with *Q
        _, _, h = self.regress(x_in, frames, input_dims, output_dims, return_weights=True)  # (*Q, K)
        return tpgmr.frame_importance(self, h, frames, input_dims, output_dims, per_dimension)

    def precision(
        self,
        x_in: Tensor,
        frames: Frames,
        input_dims: Sequence[int],
        output_dims: Sequence[int],
    ) -> Tensor:
        """The precision measure of Fig. 4.8: ``1 / det(Sigma_hat_n)`` of the TP-GMR output.

        Parameters
        ----------
        x_in : Tensor (T, Di)
        frames : Frames
        input_dims, output_dims : sequence of int
            As :meth:`regress`.

        Returns
        -------
        Tensor (T,)
        """
        _, cov = self.regress(x_in, frames, input_dims, output_dims)
        return torch.exp(-2 * G.half_log_det(G.cholesky(cov, "GMR covariance")))

    def refine_reproduction(
        self,
        X: Tensor,
        frames: Frames,
        input_dims: Sequence[int],
        output_dims: Sequence[int],
        *,
        weight: float = 100.0,
        steps: int = 30,
        lr: float = 1.0,
        optimizer: str = "lbfgs",
        lengths: Sequence[int] | None = None,
    ) -> "TPGMM":
        """Refine for reproduction: gradient ascent on ``score - weight * U``.

        ``U = sum_n |x_{n,O} - mu_O(x_{n,I}, frames_n)|^2 / sum_n |x_{n,O} - mean(x_O)|^2`` is the
        fraction of the outputs' variance that TP-GMR (3.8)-(3.9) of the demonstrations, each from its
        own frames, leaves unexplained; ``score`` is the exact mean log-likelihood of the product model
        (as in :meth:`refine`). EM maximises the likelihood only, which does not make TP-GMR pass close
        to every demonstration when the demonstrations disagree seen from every frame (e.g. PbDlib's
        Data02). Keeps the best parameters seen. Sets ``refine_history_`` and
        ``unexplained_variance_`` (``U`` at the end).

        Parameters
        ----------
        X : Tensor (N, D)
        frames : Frames
            Per datapoint (N,), per demonstration (M,) with ``lengths``, or fixed ().
        input_dims, output_dims : sequence of int
            As for :meth:`regress`.
        weight : float, default 100.0
            Trades the density for the reproduction (>= 0; 0 is :meth:`refine`).
        steps : int, default 30
        lr : float, default 1.0
        optimizer : {"adam", "lbfgs"}, default "lbfgs"
        lengths : sequence of int, optional

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X`` (constant outputs), ``steps``, ``weight``, ``frames`` or the dims.
        """
        self._single("refine_reproduction")
        steps = check_positive_int(steps, "steps", allow_zero=True)
        weight = check_float(weight, "weight", minimum=0.0)
        X, frames = _constants(X, frames)
        with torch.no_grad():
            obs = self._prepare(X, frames, lengths)
        i, o = G.split_dims(input_dims, output_dims, self.n_features)
        fr = self._check_frames(frames)
        if not fr.batch_shape:
            fr = fr.expand(1)
        point_frames = fr[obs.group]  # (N,): frames of each datapoint (one product per step)
        x_in, y = obs.X[:, i], obs.X[:, o]
        total = (y - y.mean(0)).square().sum()
        if not total > 0:
            raise ValueError("X: the output dimensions are constant, nothing to reproduce")

        def unexplained() -> Tensor:
            mu, _ = self.regress(x_in, point_frames, i, o)
            return (mu - y).square().sum() / total

        def objective() -> Tensor:
            value = G.logsumexp(self._component_log_prob(obs, "thesis"), -1).mean()
            return value - weight * unexplained() if weight > 0 else value

        run_refinement(self, objective, steps, lr, optimizer, self.progress)
        with torch.no_grad():
            self.unexplained_variance_ = float(unexplained())
        return self

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        b = f", batch_shape={tuple(self.batch_shape)}" if self.batch_shape else ""
        return f"n_components={self.n_components}, n_frames={self.n_frames}, n_features={self.n_features}{b}"

