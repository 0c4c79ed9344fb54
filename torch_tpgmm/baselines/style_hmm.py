"""Style machine (stylistic HMM, Brand and Hertzmann 2000), thesis 2.2.1, (2.11)-(2.13).

An HMM whose output densities depend on a style variable ``v`` (d-dimensional):

    b_i(x_t) = N(x_t | mu_i + U_i v, Sigma_i + W_i v)                                 (2.11)

with ``U_i v = sum_k v_k U_{i,k}`` (D) and ``W_i v = sum_k v_k W_{i,k}`` (D x D, symmetric).
Training as Brand and Hertzmann:

1. a *generic* HMM on all sequences, Baum-Welch with the entropy prior of strength ``Z``;
2. one *style-specific* model per style (by default every demonstration is a style), with
   the generic model's transitions, its output densities re-estimated with the entropy
   prior ``Z`` and the cross-entropy prior ``Z'`` towards the generic model (which keeps
   the states of all style models in correspondence). The M-step with both priors is
   (2.12)-(2.13), weighted by the state posteriors ``gamma_{t,i}``::

       mu_i    = (sum_t gamma_ti x_t + Z' mu_i^*) / (n_i + Z')                          (2.12)
       Sigma_i = (sum_t gamma_ti (x_t - mu_i)(x_t - mu_i)^T
                  + Z' ((mu_i^* - mu_i)(mu_i^* - mu_i)^T + Sigma_i^*)) / (n_i + Z + Z')   (2.13)

   with ``n_i = sum_t gamma_ti`` and ``(mu^*, Sigma^*)`` the reference (generic) Gaussian.
   The reference term is read as ``(mu^* - mu_i)(mu^* - mu_i)^T + Sigma^*`` (the plain-text
   thesis loses the hats and prints ``mu^* mu^*T + Sigma^*``): the expected scatter about the
   new mean of ``Z'`` pseudo-points drawn from the reference, ``E[(x - mu_i)(x - mu_i)^T]`` for
   ``x ~ N(mu^*, Sigma^*)``, which is what makes (2.12)-(2.13) one consistent estimate.
   With priors the stage-1 likelihood history need not be monotone (MAP, not ML).
   ``Z`` and ``Z'`` are annealed: at iteration ``k`` they are ``Z anneal^k`` and ``Z' anneal^k``.
   ``reg_covar I`` is added to every covariance after each M-step;
3. post-training PCA of the style-specific parameters ``theta_s = [vec mu_{s,i}, vec Sigma_{s,i}]_i``:
   the centre gives ``{mu_i, Sigma_i}``, the ``d`` dominant eigenvectors ``{U_i, W_i}``, and the
   coordinates the style ``v_s`` of each training style. ``d`` is ``n_style_dims``, or the
   smallest number of directions that explain ``style_variance`` of the variance (the model
   finds its style dimension itself, 2.2.1).

A new sequence's style is estimated by maximum likelihood (:meth:`StyleHMM.estimate_style`,
L-BFGS on ``v``); synthesis for a given ``v`` is the library's HMM-GMR
(:meth:`HMM.regress <torch_tpgmm.baselines.HMM.regress>`, (2.29)-(2.33)) on the HMM of
that style.

Task parameters. The style machine has no task parameters of its own: its styles are
found by the model. To sit behind the baselines interface (``fit(X, frames)``,
``regress(x_in, frames, ...)``) it adds an *adaptation*: a linear map, fitted by least
squares over the training styles, from the task-parameter features of each style (the
frames as :class:`~torch_tpgmm.baselines.PGMM` takes them, averaged over the style's
datapoints) to its learned style ``v_s``; in a new situation the style is that map of
the new frames (averaged over the reproduction steps). This is not part of Brand and
Hertzmann's model, and it interpolates the styles only as well as a linear map of few
demonstrations can.

Positive definiteness. ``Sigma_i + W_i v`` need not be positive definite for a ``v`` far
from the training styles. Every covariance the model uses is therefore clipped: its
eigenvalues are floored at ``min_eig_ratio * lambda_min(Sigma_i)`` (the smallest
eigenvalue of the style-free covariance), which leaves any covariance that is already
above that floor exactly unchanged.

A batch of independent style machines (``StyleHMM(K, P, D, batch_shape=b)``, the convention of
:class:`~torch_tpgmm.baselines.HMM`) is fitted in one call on ``X (*b, N, D)`` with frames of
leading dims ``(*b, N)`` or ``b`` and ``lengths`` and ``styles`` shared by the members: stage 1 runs
the EM driver on the batch (each member stops on its own), stages 2-3 and the adaptation every member
at once. Each member finds its own style dimension d; the batch holds the largest and a member's
directions beyond its own d are zero (as are its styles' coordinates and style-map rows there), so
member ``i`` is the fit of its data alone. Reproduction and style estimation take one model.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..mixtures import initialisation as initialisers
from .hmm import HMM, TOPOLOGIES, _HMMParameterViews, _forward, _pad_sequences
from .parametric_hmm import _ResizingStateDict, e_step, floored, transition_m_step
from ..mixtures.base import BaseMixture
from ..mixtures.em import MAX_ITER, N_ITER_NO_CHANGE
from ..core.validation import (as_tensor, check_batch_shape, check_choice, check_data, check_float, check_int as _check_int,
                               check_positive_ints)
from ..mixtures.gmr import check_covariance, check_extrapolation
from .pgmm import _Features, check_frames, task_parameter_vector

__all__ = ["StyleHMM", "prior_m_step"]


def prior_m_step(X: Tensor, R: Tensor, entropy: float, cross_entropy: float, reg_covar: float,
                 ref_means: Tensor | None = None, ref_covariances: Tensor | None = None):
    """Output-density M-step with entropy and cross-entropy priors, (2.12)-(2.13).

    X (N, D), R (*b, N, K) posteriors, ``entropy = Z >= 0``, ``cross_entropy = Z' >= 0``,
    ref_means (*b, K, D), ref_covariances (*b, K, D, D) (the reference Gaussians, needed
    when ``Z' > 0``) -> means (*b, K, D), covariances (*b, K, D, D) (``+ reg_covar I``).
    With ``Z = Z' = 0`` this is the Baum-Welch M-step (2.9)-(2.10).
    """
    D = X.shape[-1]
    eps = 10 * torch.finfo(X.dtype).eps
    n = R.sum(-2) + eps  # (*b, K)
    RT = R.transpose(-1, -2)  # (*b, K, N)
    sx = RT @ X  # (*b, K, D)
    Zc = float(cross_entropy)
    if Zc > 0:
        mu = (sx + Zc * ref_means) / (n + Zc).unsqueeze(-1)
    else:
        mu = sx / n.unsqueeze(-1)
    diff = X.unsqueeze(-3) - mu.unsqueeze(-2)  # (*b, K, N, D)
    S = (diff * RT.unsqueeze(-1)).transpose(-1, -2) @ diff  # (*b, K, D, D)
    if Zc > 0:
        dm = (ref_means - mu).unsqueeze(-1)
        S = S + Zc * (dm @ dm.transpose(-1, -2) + ref_covariances)
    cov = G.symmetrize(S / (n + float(entropy) + Zc)[..., None, None])
    return mu, cov + reg_covar * torch.eye(D, dtype=X.dtype, device=X.device)


class StyleHMM(_ResizingStateDict, _HMMParameterViews, BaseMixture, nn.Module):
    """Style machine (Brand and Hertzmann 2000; thesis 2.2.1): output densities
    ``N(mu_i + U_i v, Sigma_i + W_i v)`` (2.11), trained with the priors of (2.12)-(2.13).

    Attributes after fit: ``means (*b, K, D)``, ``covariances (*b, K, D, D)`` (the style-free centre
    ``{mu_i, Sigma_i}``), ``U (*b, K, D, d)``, ``W (*b, K, D, D, d)``, ``styles_ (*b, S, d)`` (the learned
    style of every training style), ``init_probs (*b, K)``, ``transitions (*b, K, K)``,
    ``generic_means (*b, K, D)``, ``generic_covariances (*b, K, D, D)`` (stage 1),
    ``style_map (*b, d, r + 1)`` (task-parameter features -> style), ``style_means_ (*b, S, K, D)``,
    ``style_covariances_ (*b, S, K, D, D)`` (stage 2), ``log_likelihood_history_`` (stage 1),
    ``n_iter_``, ``converged_``, ``best_log_likelihood_`` (``b`` the ``batch_shape``, empty for one model).

    Parameters
    ----------
    n_components : int
        K, the number of states.
    n_frames : int
        P.
    n_features : int
        D.
    n_style_dims : int, optional
        d; default: the smallest number of directions that explain ``style_variance``.
    topology : {"left-right", "ergodic"}, default "left-right"
    max_jump : int, default 1
    entropy_prior : float, default 1.0
        ``Z >= 0`` of (2.13).
    cross_entropy_prior : float, default 10.0
        ``Z' >= 0`` of (2.12)-(2.13), towards the generic model.
    anneal : float, default 0.8
        In [0, 1]: at iteration ``k`` the priors are ``Z anneal^k`` and ``Z' anneal^k``.
    style_variance : float, default 0.99
        In (0, 1]: the variance the style directions explain (when ``n_style_dims`` is None).
    min_eig_ratio : float, default 0.05
        In (0, 1]: every covariance's eigenvalues are floored at ``min_eig_ratio *
        lambda_min(Sigma_i)`` (module docstring).
    features : {"pca", "raw"}, default "pca"
        Task-parameter features of the adaptation, as :class:`~torch_tpgmm.baselines.PGMM`.
    ridge : float, default 1e-8
        Ridge of the adaptation's least squares.
    style_iter : int, default 30
        Iterations of the style-specific re-estimation (stage 2).
    init, max_iter, tol, reg_covar, n_init, n_iter_no_change, keep, random_state, progress
        The EM hyperparameters of the generic Baum-Welch of stage 1, as :class:`torch_tpgmm.GMM`. With a
        ``batch_shape`` an int ``random_state`` seeds every member's own generator.
    batch_shape : sequence of int, default ()
        Leading dims of independent style machines (the module docstring): ``fit`` then takes
        ``X (*batch_shape, N, D)`` and frames of leading dims ``batch_shape`` or ``(*batch_shape, N)``;
        each member stops on its own, so a batched fit equals separate fits. ``regress``,
        ``style_of``, ``hmm``, ``style_parameters``, ``log_likelihood`` and ``estimate_style`` take
        one model (``batch_shape=()``).
    dtype : torch.dtype, optional
    device : torch.device or str, optional

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    # saving / loading (PersistentModel): the constructor's arguments, the fitted plain
    # attributes and the state_dict; the sizes of U, W, the styles and the style map are set by fit
    _structural_params = ("n_components", "n_frames", "n_features", "topology", "max_jump", "batch_shape")
    _free_shape_keys = ("U", "W", "styles_", "style_map", "center")
    _warm_start = False  # stage 1 starts from the initialiser, stages 2-3 from stage 1
    _em_desc = "style machine (generic)"

    @property
    def _fitted(self) -> bool:  # fitted once the task-parameter feature map exists (the end of fit)
        return self._feat is not None

    @_fitted.setter
    def _fitted(self, value) -> None:
        pass

    def _before_load(self, state_dict) -> None:
        if self._feat is None and "_feat.center" in state_dict:  # the feature map is built by fit
            c = state_dict["_feat.center"]
            self._feat = _Features(c.shape[-1], dtype=c.dtype, device=c.device, batch_shape=c.shape[:-1])
        super()._before_load(state_dict)

    def __init__(self, n_components: int, n_frames: int, n_features: int, n_style_dims: int | None = None,
                 topology: str = "left-right", max_jump: int = 1, entropy_prior: float = 1.0,
                 cross_entropy_prior: float = 10.0, anneal: float = 0.8, style_variance: float = 0.99,
                 min_eig_ratio: float = 0.05, features: str = "pca", ridge: float = 1e-8, style_iter: int = 30,
                 init: str = "kbins", max_iter: int = MAX_ITER, tol: float = 1e-6, reg_covar: float = 1e-6,
                 n_init: int = 1, n_iter_no_change: int = N_ITER_NO_CHANGE, keep: str = "best",
                 random_state: int | torch.Generator | None = None, progress: bool = False,
                 batch_shape: Sequence[int] = (), dtype: torch.dtype | None = None, device=None) -> None:
        super().__init__()
        self._feat: _Features | None = None
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params.update(check_positive_ints(params, ("n_components", "n_frames", "n_features", "max_jump")))
        if params["n_style_dims"] is not None:
            params["n_style_dims"] = _check_int(params["n_style_dims"], "n_style_dims", minimum=0)
        params["topology"] = check_choice(params["topology"], "topology", TOPOLOGIES)
        for k in ("entropy_prior", "cross_entropy_prior", "ridge"):
            params[k] = check_float(params[k], k, minimum=0.0)
        params["anneal"] = check_float(params["anneal"], "anneal", minimum=0.0, maximum=1.0)
        params["style_variance"] = check_float(params["style_variance"], "style_variance", minimum=0.0, maximum=1.0,
                                               strict_minimum=True)
        params["min_eig_ratio"] = check_float(params["min_eig_ratio"], "min_eig_ratio", minimum=0.0, maximum=1.0,
                                              strict_minimum=True)
        params["features"] = check_choice(params["features"], "features", ("pca", "raw"))
        params["style_iter"] = _check_int(params["style_iter"], "style_iter", minimum=0)
        params["batch_shape"] = check_batch_shape(params["batch_shape"])
        return params

    def _build(self, dtype, device) -> None:
        K, D, bs = self.n_components, self.n_features, self.batch_shape
        fk = dict(dtype=dtype, device=device)
        shape = self._shape_hmm(dtype, device)
        self.register_buffer("log_init", shape.log_init.expand(*bs, K).clone())
        self.register_buffer("log_transitions", shape.log_transitions.expand(*bs, K, K).clone())
        self.register_buffer("means", torch.zeros(*bs, K, D, **fk))
        self.register_buffer("scale_tril", torch.eye(D, **fk).expand(*bs, K, D, D).clone())
        self.register_buffer("U", torch.zeros(*bs, K, D, 0, **fk))
        self.register_buffer("W", torch.zeros(*bs, K, D, D, 0, **fk))
        self.register_buffer("styles_", torch.zeros(*bs, 0, 0, **fk))
        self.register_buffer("style_map", torch.zeros(*bs, 0, 1, **fk))
        self.register_buffer("generic_means", torch.zeros(*bs, K, D, **fk))
        self.register_buffer("generic_scale_tril", torch.eye(D, **fk).expand(*bs, K, D, D).clone())
        self._feat = None

    def _shape_hmm(self, dtype, device) -> HMM:
        return HMM(self.n_components, self.n_features, self.topology, self.max_jump, dtype=dtype, device=device)

    # ------------------------------------------------------------------ parameters
    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the parameters."""
        return self.means.dtype

    @property
    def n_style_dims_(self) -> int:
        """d, the dimension of the style variable after fit."""
        return self.U.shape[-1]

    @property
    def generic_covariances(self) -> Tensor:
        """The generic model's covariances (K, D, D) (stage 1)."""
        return self.generic_scale_tril @ self.generic_scale_tril.transpose(-1, -2)

    def _check_style(self, v, batch: int | None = None) -> Tensor:
        d = self.n_style_dims_
        if not torch.is_tensor(v) or not v.is_floating_point():
            raise ValueError("style: expected a floating-point tensor")
        if not bool(torch.isfinite(v).all()):
            raise ValueError("style: contains NaN or Inf")
        ok = v.shape == (d,) or (v.dim() == 2 and v.shape[-1] == d and (batch is None or v.shape[0] in (1, batch)))
        if not ok:
            want = f"({d},)" + ("" if batch is None else f" or ({batch}, {d})")
            raise ValueError(f"style: expected shape {want}, got {tuple(v.shape)}")
        return v.to(self.dtype)

    def style_parameters(self, v: Tensor):
        """The output densities (2.11) at style ``v``.

        The covariances are clipped to stay positive definite (module docstring): every eigenvalue at
        least ``min_eig_ratio * lambda_min(Sigma_i)``.

        Parameters
        ----------
        v : Tensor (..., d)

        Returns
        -------
        means : Tensor (..., K, D)
        covariances : Tensor (..., K, D, D)

        Raises
        ------
        ValueError
            Naming ``batch_shape`` (a batch of models).
        """
        self._single("style_parameters")
        mu = self.means + torch.einsum("kde,...e->...kd", self.U, v)
        base = self.covariances
        S = G.symmetrize(base + torch.einsum("kdfe,...e->...kdf", self.W, v))
        floor = self.min_eig_ratio * torch.linalg.eigvalsh(base.detach())[..., 0]  # (K,)
        low = torch.linalg.eigvalsh(S.detach())[..., 0] < floor  # (..., K)
        if bool(low.any()):
            # only the covariances below the floor go through eigh (its backward is not finite
            # at repeated eigenvalues, which the others may have)
            e, V = torch.linalg.eigh(S[low])
            floor_low = floor.expand(low.shape)[low]  # (n_low,)
            clipped = (V * torch.maximum(e, floor_low[:, None]).unsqueeze(-2)) @ V.transpose(-1, -2)
            S = S.index_put((low,), G.symmetrize(clipped))
        return mu, S

    # ------------------------------------------------------------------ likelihood
    def _emission_styles(self, Xp: Tensor, means: Tensor, covariances: Tensor) -> Tensor:
        """Xp (M, T, D), means (M, K, D), covariances (M, K, D, D) -> log b (M, T, K)."""
        L = G.cholesky(covariances, "covariances (of the style)")
        return G.component_log_prob(Xp, means, L)

    def log_likelihood(self, X: Tensor, *, lengths: Sequence[int] | None = None,
                       style: Tensor | None = None) -> Tensor:
        """``log P(X_m | lambda(v_m))`` (2.3)-(2.4) of every sequence under (2.11).

        Differentiable w.r.t. X, ``style`` and the parameters.

        Parameters
        ----------
        X : Tensor (N, D) or (M, T, D)
            Of the model's dtype.
        lengths : sequence of int, optional
        style : Tensor (d,) or (M, d), optional
            Default ``v = 0`` (the style-free model).

        Returns
        -------
        Tensor (M,)

        Raises
        ------
        ValueError
            Naming ``X`` (not floating point, dtype) or ``style`` (shape, NaN/Inf) (or ``batch_shape``: a batch of models).
        """
        if not torch.is_tensor(X) or not X.is_floating_point():
            raise ValueError("X: expected a floating-point tensor")
        if X.dtype != self.dtype:
            raise ValueError(f"X: dtype {X.dtype} differs from the model's {self.dtype}")
        self._single("log_likelihood")
        Xp, mask, lens = _pad_sequences(X, lengths, self.n_features)
        M = len(lens)
        v = X.new_zeros(self.n_style_dims_) if style is None else self._check_style(style, M)
        mu, S = self.style_parameters(v.expand(M, -1) if v.dim() == 1 else v.expand(M, -1))
        return self._sequence_log_likelihood(Xp, mask, mu, S)

    def _sequence_log_likelihood(self, Xp: Tensor, mask: Tensor, means: Tensor, covariances: Tensor) -> Tensor:
        """(2.3)-(2.4) with per-sequence output densities means (M, K, D), covariances (M, K, D, D) -> (M,)."""
        log_b = self._emission_styles(Xp, means, covariances)
        la = _forward(floored(self.log_init), floored(self.log_transitions), log_b, mask)
        return torch.logsumexp(la[:, -1], -1)

    def estimate_style(self, X: Tensor, *, lengths: Sequence[int] | None = None, steps: int = 100,
                       n_starts: int = 8) -> Tensor:
        """Maximum-likelihood style of every sequence, ``argmax_v log P(X_m | lambda(v))``.

        The likelihood in ``v`` is not concave, so L-BFGS (strong-Wolfe line search) runs from
        ``n_starts`` starting points per sequence, all in one batched problem: ``v = 0`` and the
        training styles most likely for that sequence. The best end point of each sequence is returned.

        Parameters
        ----------
        X : Tensor (N, D) or (M, T, D)
        lengths : sequence of int, optional
        steps : int, default 100
            L-BFGS iterations.
        n_starts : int, default 8
            Starting points per sequence.

        Returns
        -------
        Tensor (M, d)

        Raises
        ------
        ValueError
            Naming ``X`` (dtype), ``lengths``, ``steps`` or ``n_starts`` (or ``batch_shape``: a batch of models).
        """
        self._single("estimate_style")
        _check_int(steps, "steps")
        _check_int(n_starts, "n_starts")
        Xp, mask, lens = _pad_sequences(X, lengths, self.n_features)
        if X.dtype != self.dtype:
            raise ValueError(f"X: dtype {X.dtype} differs from the model's {self.dtype}")
        M, d = len(lens), self.n_style_dims_
        if d == 0:
            return Xp.new_zeros(M, 0)

        def ll_of(v, Xr, maskr):  # v (B, d) for B = C M sequences (candidate-major)
            mu, S = self.style_parameters(v)
            return self._sequence_log_likelihood(Xr, maskr, mu, S)

        with torch.no_grad():
            cand = torch.cat([self.styles_.new_zeros(1, d), self.styles_])  # (C, d)
            C = cand.shape[0]
            ll = ll_of(cand.repeat_interleave(M, 0), Xp.repeat(C, 1, 1), mask.repeat(C, 1)).view(C, M)
            n = min(n_starts, C)
            top = ll.topk(n, dim=0).indices  # (n, M)
        v0 = cand[top].reshape(n * M, d)  # start-major
        Xr, maskr = Xp.repeat(n, 1, 1), mask.repeat(n, 1)
        v = v0.clone().requires_grad_()
        scale = float(sum(lens))
        # the line search may try far-away styles: keep them in a box 10x the training styles
        bound = 10 * self.styles_.abs().amax(0).clamp_min(1e-12)
        opt = torch.optim.LBFGS([v], lr=1.0, max_iter=steps, tolerance_grad=1e-12, tolerance_change=1e-14,
                                line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            loss = -ll_of(torch.maximum(torch.minimum(v, bound), -bound), Xr, maskr).sum() / scale
            loss.backward()
            return loss

        with torch.enable_grad():
            opt.step(closure)
        with torch.no_grad():
            v = torch.maximum(torch.minimum(v.detach(), bound), -bound)
            final = ll_of(v, Xr, maskr).view(n, M)
            best = final.argmax(0)
            return v.view(n, M, d)[best, torch.arange(M, device=v.device)]

    # ------------------------------------------------------------------ training
    def _generic_e_step(self, Xp, mask, log_init, log_trans, means, covs):
        """E-step of the generic model (2.4)-(2.7): Xp (*b, M, T, D), means (*b, K, D), covs (*b, K, D, D)
        -> gamma (*b, M, T, K), log_C (*b, K, K), log_gamma0 (*b, M, K), ll (*b, M)."""
        L = G.cholesky(covs, "covariances (increase reg_covar)")
        if self.batch_shape:  # the members' states broadcast over their sequences
            means, L = means.unsqueeze(-3), L.unsqueeze(-4)
        return e_step(log_init, log_trans, G.component_log_prob(Xp, means, L), mask)

    def _style_specific(self, Xp, mask, Xflat, seq_style, n_styles, iters, reg_covar):
        """Stage 2: per-style output densities with the priors (2.12)-(2.13), generic transitions.

        Xp (*b, M, T, D), Xflat (*b, N, D) -> means (*b, S, K, D), covariances (*b, S, K, D, D); every
        member of a batch at once (``style_iter`` iterations each, no stopping rule)."""
        gm, gS = self.generic_means, self.generic_covariances
        bs = self.batch_shape
        means = gm.unsqueeze(-3).expand(*bs, n_styles, -1, -1).clone()
        covs = gS.unsqueeze(-4).expand(*bs, n_styles, -1, -1, -1).clone()
        onehot = torch.nn.functional.one_hot(seq_style, n_styles).to(Xflat.dtype)  # (M, S)
        point_onehot = onehot.unsqueeze(1).expand(-1, mask.shape[1], -1)[mask]  # (N, S)
        if bs:  # the styles broadcast against the members' data and generic Gaussians
            Xs, gms, gSs = Xflat.unsqueeze(-3), gm.unsqueeze(-3), gS.unsqueeze(-4)
        else:
            Xs, gms, gSs = Xflat, gm, gS
        for k in range(iters):
            log_b = self._emission_styles(Xp, means[..., seq_style, :, :], covs[..., seq_style, :, :, :])
            gamma, _, _, _ = e_step(self.log_init, self.log_transitions, log_b, mask)
            R = point_onehot.t().unsqueeze(-1) * gamma[..., mask, :].unsqueeze(-3)  # (*b, S, N, K)
            a = self.anneal ** k
            means, covs = prior_m_step(Xs, R, self.entropy_prior * a, self.cross_entropy_prior * a, reg_covar,
                                       gms, gSs)
        return means, covs

    def _style_dims(self, var: Tensor) -> int:
        """d of one model from the squared singular values ``var`` (r,) of its styles (stage 3)."""
        tiny = var > 1e-20 * max(float(var.max()) if var.numel() else 0.0, 1e-300)
        rank = int(tiny.sum())
        if self.n_style_dims is not None:
            return min(self.n_style_dims, rank)
        if rank == 0:
            return 0
        frac = torch.cumsum(var[:rank], 0) / var[:rank].sum()
        return int((frac < self.style_variance - 1e-12).sum()) + 1

    def _pca(self, means: Tensor, covs: Tensor):
        """Stage 3: PCA of ``theta_s = [vec mu_s, vec Sigma_s]``: means (*b, S, K, D), covs (*b, S, K, D, D)
        -> centre means (*b, K, D) and covariances (*b, K, D, D), U (*b, K, D, d), W (*b, K, D, D, d),
        v (*b, S, d).

        In a batch every member has its own d; the batch holds the largest, a member's directions beyond
        its own d are zero (so are its styles' coordinates there: the same model)."""
        bs = means.shape[:-3]
        S_, K, D = means.shape[-3:]
        theta = torch.cat([means.reshape(*bs, S_, -1), covs.reshape(*bs, S_, -1)], -1)  # (*b, S, K D + K D D)
        centre = theta.mean(-2)
        _, sv, Vh = torch.linalg.svd(theta - centre.unsqueeze(-2), full_matrices=False)
        var = sv.square()
        if bs:
            dims = torch.tensor([self._style_dims(vi) for vi in var.reshape(-1, var.shape[-1])],
                                device=theta.device).reshape(bs)
            d = int(dims.max()) if dims.numel() else 0
            keep = torch.arange(d, device=theta.device) < dims.unsqueeze(-1)  # (*b, d)
            B = Vh[..., :d, :] * keep.unsqueeze(-1)  # (*b, d, p)
        else:
            d = self._style_dims(var)
            B = Vh[:d]  # (d, p)
        v = (theta - centre.unsqueeze(-2)) @ B.transpose(-1, -2)  # (*b, S, d)
        KD = K * D
        nb = len(bs)
        U = B[..., :KD].reshape(*bs, d, K, D).movedim(nb, -1)
        W = B[..., KD:].reshape(*bs, d, K, D, D)
        W = (0.5 * (W + W.transpose(-1, -2))).movedim(nb, -1)
        return (centre[..., :KD].reshape(*bs, K, D), centre[..., KD:].reshape(*bs, K, D, D), U.contiguous(),
                W.contiguous(), v)

    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None,
            styles: Sequence[int] | None = None) -> "StyleHMM":
        """Train the style machine (stages 1-3 of the module docstring, (2.11)-(2.13)) and the
        task-parameter map.

        Stage 1, the generic Baum-Welch, runs the EM template
        (:class:`~torch_tpgmm.mixtures.base.BaseMixture`: stopping, ``keep``,
        ``log_likelihood_history_``); stages 2-3 and the adaptation follow from its result.

        Parameters
        ----------
        X : Tensor (*b, N, D)
            ``b`` the model's ``batch_shape`` (empty for one model).
        frames : Frames
            Every frame observed; leading dims ``(*b, N)`` or ``b``.
        lengths : sequence of int, optional
            M sequence lengths (shared by the members of a batch).
        styles : sequence of int, optional
            One integer label per sequence (sequences with the same label share a style; default:
            every sequence is its own style; shared by the members of a batch).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X`` (also: leading dims other than ``batch_shape``), ``frames``, ``lengths`` or ``styles``.
        """
        bs = self.batch_shape
        X = check_data(X, self.n_features, bs, min_points=self.n_components)
        N = X.shape[-2]
        A, b, _ = check_frames(frames, self.n_frames, self.n_features, n_rows=N, batch_shape=bs)
        Xp, mask, lens = _pad_sequences(X, lengths, self.n_features, bs)
        M = len(lens)
        if styles is None:
            seq_style = torch.arange(M, device=X.device)
        else:
            try:
                labels = [int(s) for s in styles]
            except (TypeError, ValueError):
                raise ValueError(f"styles: expected one integer label per sequence, got {styles!r}") from None
            if len(labels) != M:
                raise ValueError(f"styles: expected {M} labels (one per sequence), got {len(labels)}")
            _, seq_style = torch.unique(torch.tensor(labels, device=X.device), return_inverse=True)
        Q = task_parameter_vector(A, b).to(X.dtype)
        if bs and Q.dim() == len(bs) + 1:  # fixed frames per member
            Q = Q.unsqueeze(-2)
        Q = Q.expand(*bs, N, -1)
        shape = self._shape_hmm(X.dtype, X.device)
        generators = initialisers.member_generators(self.random_state, bs.numel()) if bs else None
        return self._fit_em((X, Xp, mask, lens, seq_style, Q, shape, generators), X)

    # ---- stage 1: generic model, Baum-Welch with the entropy prior (annealed: the k-th
    # M-step uses Z anneal^k, so the parameters carry k, the number of M-steps so far)
    def _em_initial(self, state, generator):
        X, Xp, mask, lens, _, _, shape, generators = state
        bs, K = self.batch_shape, self.n_components
        # each member of a batch as its fit alone (its own generator for an int random_state)
        R = initialisers.member_responsibilities(self.init, X, K, lengths=lens, generators=generators,
                                                 random_state=generator)
        means, covs = prior_m_step(X, R, self.entropy_prior, 0.0, self.reg_covar)
        log_init, log_trans = shape._initial_chain(X.shape[-2], len(lens), dict(dtype=X.dtype, device=X.device))
        return (log_init.expand(*bs, K), log_trans.expand(*bs, K, K), means, covs,
                torch.zeros(bs, dtype=torch.long, device=X.device))

    def _em_e_step(self, state, params):  # (2.4)-(2.7), every member of a batch at once
        X, Xp, mask = state[0], state[1], state[2]
        log_init, log_trans, means, covs, k = params
        gamma, log_C, log_g0, ll = self._generic_e_step(Xp, mask, log_init, log_trans, means, covs)
        return ll.sum(-1) / X.shape[-2], (gamma, log_C, log_g0, log_trans, k)

    def _em_m_step(self, state, stats):
        X, mask, lens, shape = state[0], state[2], state[3], state[6]
        gamma, log_C, log_g0, log_trans, k = stats
        new_trans = transition_m_step(log_C, log_trans, shape._allowed(X.device))
        log_init = torch.logsumexp(log_g0, -2) - math.log(len(lens))
        # the members still running have all taken the same number of M-steps, the largest k; the
        # stopped ones (smaller k) are frozen by the EM driver, so their M-step is discarded
        n_steps = int(k.max()) if k.dim() else int(k)
        means, covs = prior_m_step(X, gamma[..., mask, :], self.entropy_prior * self.anneal ** (n_steps + 1), 0.0,
                                   self.reg_covar)
        return log_init, new_trans, means, covs, k + 1

    def _em_store(self, state, params) -> None:
        """Stage 1's result, then stages 2-3 and the adaptation (module docstring)."""
        X, Xp, mask, lens, seq_style, Q, _, _ = state
        bs = self.batch_shape
        fk = dict(dtype=X.dtype, device=X.device)
        n_styles = int(seq_style.max()) + 1
        log_init, log_transitions, means, covs, _ = params
        self.log_init, self.log_transitions = log_init, log_transitions
        self.generic_means = means
        self.generic_scale_tril = G.cholesky(covs, "covariances (increase reg_covar)")
        # ---- stage 2: style-specific models; stage 3: PCA
        s_means, s_covs = self._style_specific(Xp, mask, X, seq_style, n_styles, self.style_iter, self.reg_covar)
        mu0, S0, U, W, v = self._pca(s_means, s_covs)
        self.means, self.scale_tril = mu0, G.cholesky(S0, "covariances (style-free centre)")
        self.U, self.W, self.styles_ = U, W, v
        self.style_means_, self.style_covariances_ = s_means, s_covs
        # ---- adaptation: task-parameter features -> style (least squares over the styles)
        # (a batch: one feature map per member, zero columns up to the largest r, as PGMM's)
        feat = _Features.fit_members(Q, self.features) if bs else _Features(Q.shape[-1], **fk).fit(Q, self.features)
        f = feat(Q)  # (*b, N, r)
        point_style = seq_style.unsqueeze(1).expand(-1, mask.shape[1])[mask]  # (N,)
        counts = torch.bincount(point_style, minlength=n_styles).to(X.dtype)
        fs = torch.zeros(*bs, n_styles, f.shape[-1], **fk).index_add_(-2, point_style, f) / counts[:, None]
        Om = torch.cat([fs, fs.new_ones(*bs, n_styles, 1)], -1)  # (*b, S, r + 1)
        reg = self.ridge * n_styles * torch.eye(Om.shape[-1], **fk)
        reg[-1, -1] = 0.0
        OmT = Om.transpose(-1, -2)
        self.style_map = (torch.linalg.pinv(OmT @ Om + reg, hermitian=True) @ OmT @ v).transpose(-1, -2)  # (*b, d, r + 1)
        self._feat = feat

    # ------------------------------------------------------------------ reproduction
    def style_of(self, frames) -> Tensor:
        """The style of a situation by the task-parameter adaptation (module docstring).

        Parameters
        ----------
        frames : Frames
            Leading dims (T,) or () (features averaged over the steps).

        Returns
        -------
        Tensor (d,)

        Raises
        ------
        ValueError
            Naming ``frames`` (not fitted, shape) (or ``batch_shape``: a batch of models).
        """
        if self._feat is None:
            raise ValueError("frames: the model is not fitted; call fit first")
        self._single("style_of")
        A, b, _ = check_frames(frames, self.n_frames, self.n_features)
        f = self._feat(task_parameter_vector(A, b).to(self.dtype))
        f = f.flatten(0, -2).mean(0) if f.dim() > 1 else f  # the mean over the steps
        return self.style_map @ torch.cat([f, f.new_ones(1)])

    def hmm(self, style: Tensor) -> HMM:
        """The library's HMM with the output densities (2.11) of one style (covariances clipped).

        Parameters
        ----------
        style : Tensor (d,)

        Returns
        -------
        HMM

        Raises
        ------
        ValueError
            Naming ``style`` or ``batch_shape`` (a batch of models).
        """
        self._single("hmm")
        v = self._check_style(style)
        mu, S = self.style_parameters(v)
        P0, P = self.init_probs, self.transitions
        # renormalised: exp of the stored logs sums to one only to rounding (float32)
        return HMM.from_parameters(P0 / P0.sum(), P / P.sum(-1, keepdim=True), mu, S, topology=self.topology)

    def regress(self, x_in: Tensor, frames, input_dims, output_dims, *, style: Tensor | None = None,
                covariance: str = "moment_matching", return_weights: bool = False):
        """Synthesis by HMM-GMR (2.29)-(2.33) at the style of the frames (or the given style).

        A query outside the training range warns (:class:`~torch_tpgmm.exceptions.ExtrapolationWarning`).

        Parameters
        ----------
        x_in : Tensor (T, Di)
            Inputs in order, e.g. time.
        frames : Frames
            Leading dims (T,) or ().
        input_dims, output_dims : sequence of int
        style : Tensor (d,), optional
            Overrides the style of the frames.
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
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
            Naming ``x_in``, ``frames``, ``style``, the dims or ``covariance`` (or ``batch_shape``: a batch of models).
        """
        self._single("regress")
        check_covariance(covariance)  # every argument checked before the extrapolation warning
        x_in = as_tensor(x_in, "x_in")
        if x_in.is_floating_point() and x_in.dim() >= 1:
            check_extrapolation(x_in, getattr(self, "data_range_", None),
                                G.split_dims(input_dims, output_dims, self.n_features)[0], "StyleHMM.regress")
        v = self.style_of(frames) if style is None else style
        return self.hmm(v).regress(x_in.to(self.dtype), input_dims, output_dims, covariance=covariance,
                                   return_weights=return_weights)

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        return (f"n_components={self.n_components}, n_frames={self.n_frames}, n_features={self.n_features}, "
                f"n_style_dims={self.n_style_dims}, topology={self.topology!r}")
