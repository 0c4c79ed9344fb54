"""Parametric HMM (Wilson and Bobick 1999; Krüger et al. 2010), thesis 2.2.5, (2.36).

An HMM whose output means are linear in the task parameters, with transition and
initial-state probabilities in the likelihood:

    b_i^phi(x) = N(x | mu_i^phi, Sigma_i),   mu_i^phi = mu_bar_i + W_i phi = Z~_i [phi; 1]   (2.36)

with ``phi`` the task-parameter vector of a datapoint, taken from the frames exactly as
:class:`~torch_tpgmm.baselines.PGMM` takes it (``Q = {A_j, b_j}`` concatenated, Table 3.3,
reduced to its principal components by default). The standard PGMM is the special case
without transitions (``transition_model="independent"`` here: every row of the transition matrix
and the initial distribution equal the state priors, so the states of consecutive steps
are independent and the likelihood is the mixture's).

Extended Baum-Welch: the forward-backward recursions (2.4)-(2.7) of
:mod:`~torch_tpgmm.baselines.hmm` on the parametric emission densities; the M-step for
``[mu_bar_i, W_i]`` is the PGMM's closed-form weighted least squares with the state
posteriors ``gamma_{t,i}`` as weights, ``Sigma_i`` their weighted residual covariance, and the
transitions the normalised expected counts (2.8).

The reverse problem (estimating ``phi`` from an observed movement, which the thesis notes
PGMM/PHMM solve more directly than TP-GMM, 3.4) is maximum likelihood by EM:
:meth:`ParametricHMM.estimate_task_parameters`; its M-step is a linear solve.

A batch of independent parametric HMMs (``batch_shape``, the convention of
:class:`~torch_tpgmm.baselines.HMM` and :class:`~torch_tpgmm.baselines.PGMM`) is fitted in one
call: ``X (*b, N, D)``, frames of leading dims ``(*b, N)`` or ``b``, ``lengths`` shared; one
feature map per member, the recursions over time once for all members and sequences, the M-step
batched, each member stopped on its own, so member ``i`` equals the fit of its data alone.

Shared with :mod:`~torch_tpgmm.baselines.style_hmm`: :func:`forward_gmr` (HMM-GMR (2.29)-(2.33) with
emission means that may vary per step); the E-step and the transitions' M-step are
:mod:`~torch_tpgmm.baselines.hmm`'s :func:`~torch_tpgmm.baselines.hmm.e_step` and
:func:`~torch_tpgmm.baselines.hmm.transition_m_step`.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from ..core import gaussian as G
from .hmm import HMM, TOPOLOGIES, _HMMParameterViews, _forward, _pad_sequences, e_step, floored, over_sequences, transition_m_step
from torch import nn

from ..mixtures.base import scores
from ..mixtures.em import MAX_ITER, N_ITER_NO_CHANGE
from ..core.validation import as_tensor, check_choice, check_data, check_int as _check_int, check_x_in
from .pgmm import PGMM, _Features, check_frames, task_parameter_vector
from ..mixtures.gmr import check_covariance, check_extrapolation, combine, conditional_mixture
from ..mixtures import initialisation as initialisers

__all__ = ["ParametricHMM", "forward_gmr"]

TRANSITION_MODELS = ("hmm", "independent")


# ---------------------------------------------------------------------- shared HMM steps
def forward_gmr(log_init: Tensor, log_trans: Tensor, means: Tensor, covariances: Tensor, x_in: Tensor,
                input_dims, output_dims, covariance: str = "moment_matching", return_weights: bool = False):
    """HMM-GMR (2.29)-(2.33) whose emission means may change at every step.

    log_init (K,), log_trans (K, K), means (K, D) or (T, K, D), covariances (K, D, D) or
    (T, K, D, D), x_in (T, Di) (one sequence of inputs, in order) -> mean (T, Do),
    covariance (T, Do, Do) [, h (T, K)]. The weights ``h_t`` are the normalised forward
    variable of the input marginals (2.32)-(2.33), computed by the library's forward
    recursion (:func:`~torch_tpgmm.baselines.hmm._forward`); per state the Gaussian
    conditional (2.30) and :func:`torch_tpgmm.mixtures.gmr.combine`. Forbidden transitions are
    floored at a very negative finite value (same weights, finite gradients), as
    :meth:`HMM.forward_weights` does.
    """

    check_covariance(covariance)
    i = G.as_index(input_dims, means.shape[-1], "input_dims")
    x_in = check_x_in(x_in, len(i))
    if x_in.dim() != 2:
        raise ValueError(f"x_in: expected shape (T, {len(i)}), got {tuple(x_in.shape)}")
    x = x_in.to(means.dtype)
    cm = conditional_mixture(None, means, covariances, input_dims, output_dims, log_weights=log_init)
    log_b = G.log_prob(x.unsqueeze(-2), cm.mean_in, cm.scale_tril_in)  # (T, K)
    mask = torch.ones(1, x.shape[0], dtype=torch.bool, device=x.device)
    la = _forward(floored(log_init), floored(log_trans), log_b.unsqueeze(0), mask)[0]
    h = G.softmax(la, -1)  # (T, K): (2.33) normalised
    diff = (x.unsqueeze(-2) - cm.mean_in).unsqueeze(-1)  # (T, K, Di, 1)
    mu_k = cm.mean_out + (cm.gain @ diff).squeeze(-1)  # (T, K, Do)
    mean, cov = combine(h, mu_k, cm.covariance, covariance)
    return (mean, cov, h) if return_weights else (mean, cov)


class _ResizingStateDict:
    """``load_state_dict`` into an unfitted model: buffers whose size depends on the data
    (task-parameter features, coefficients) take the stored shapes first."""

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "_feat.W"
        if key in state_dict:
            W = state_dict[key]  # (*b, q, r)
            feat = _Features(W.shape[-2], dtype=W.dtype, device=W.device, batch_shape=W.shape[:-2])
            feat.W = torch.empty_like(W)
            self._feat = feat
        for name, buf in list(self._buffers.items()):
            v = state_dict.get(prefix + name)
            if buf is not None and torch.is_tensor(v) and v.shape != buf.shape:
                self._buffers[name] = torch.empty(v.shape, dtype=buf.dtype, device=buf.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def _sequences(X: Tensor, lengths, n_features: int, Om: Tensor, batch_shape=()):
    """Pad rows and their ``Omega`` the same way: X (*b, N, D), Om (*b, N, r1) -> Xp (*b, M, T, D),
    Omp (*b, M, T, r1), mask (M, T), lengths."""
    Xp, mask, lens = _pad_sequences(X, lengths, n_features, batch_shape)
    Omp = Om.new_zeros(*Xp.shape[:-1], Om.shape[-1])
    Omp[..., mask, :] = Om
    return Xp, Omp, mask, lens


class ParametricHMM(_ResizingStateDict, _HMMParameterViews, PGMM):
    """Parametric HMM (Wilson and Bobick 1999; thesis 2.2.5): ``mu_i = mu_bar_i + W_i phi`` (2.36),
    constant ``Sigma_i``, transitions.

    Attributes after fit: ``coefficients (*b, K, D, r + 1)`` (``[W_i, mu_bar_i]`` on the task-parameter
    features), ``covariances (*b, K, D, D)``, ``init_probs (*b, K)``, ``transitions (*b, K, K)``,
    ``weights (*b, K)`` (state occupancies), ``log_likelihood_history_`` (never decreases with
    ``ridge=0``), ``n_iter_``, ``converged_``, ``best_log_likelihood_`` (``b`` the ``batch_shape``,
    empty for one model).

    Parameters
    ----------
    n_components : int
        K, the number of states.
    n_frames : int
        P.
    n_features : int
        D.
    topology : {"left-right", "ergodic"}, default "left-right"
        As :class:`~torch_tpgmm.baselines.HMM` (ignored with ``transition_model="independent"``).
    max_jump : int, default 1
        Left-right: the largest forward jump.
    transition_model : {"hmm", "independent"}, default "hmm"
        ``"independent"`` ties every transition row and the initial distribution to the state
        priors: the transition-free special case, identical to :class:`~torch_tpgmm.baselines.PGMM`.
    features : {"pca", "raw"}, default "pca"
        As :class:`~torch_tpgmm.baselines.PGMM`.
    ridge : float, default 1e-8
        As :class:`~torch_tpgmm.baselines.PGMM`.
    init, max_iter, tol, reg_covar, n_init, n_iter_no_change, keep, random_state, progress
        As :class:`torch_tpgmm.GMM` (``init`` in ``"kbins"``, ``"kmeans"``, ``"random"``). With a
        ``batch_shape`` an int ``random_state`` seeds every member's own generator.
    batch_shape : sequence of int, default ()
        Leading dims of independent models (the module docstring): ``fit`` then takes
        ``X (*batch_shape, N, D)`` and frames of leading dims ``batch_shape`` or ``(*batch_shape, N)``;
        each member stops on its own, so a batched fit equals separate fits. ``log_likelihood``,
        ``score`` and ``centres`` serve a batch too; ``regress`` and ``estimate_task_parameters``
        take one model.
    dtype : torch.dtype, optional
    device : torch.device or str, optional

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    _structural_params = PGMM._structural_params + ("topology", "max_jump", "transition_model")
    _free_shape_keys = PGMM._free_shape_keys + ("demo_features_",)  # (*b, M, r): set by fit
    _em_desc = "extended Baum-Welch"

    def __init__(self, n_components: int, n_frames: int, n_features: int, topology: str = "left-right",
                 max_jump: int = 1, transition_model: str = "hmm", features: str = "pca", ridge: float = 1e-8,
                 init: str = "kbins", max_iter: int = MAX_ITER, tol: float = 1e-6, reg_covar: float = 1e-6,
                 n_init: int = 1, n_iter_no_change: int = N_ITER_NO_CHANGE, keep: str = "best",
                 random_state: int | torch.Generator | None = None, progress: bool = False,
                 batch_shape: Sequence[int] = (), dtype: torch.dtype | None = None, device=None) -> None:
        nn.Module.__init__(self)  # the parent PGMM.__init__ would configure with its own arguments
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params["topology"] = check_choice(params["topology"], "topology", TOPOLOGIES)
        params["transition_model"] = check_choice(params["transition_model"], "transition_model", TRANSITION_MODELS)
        params["max_jump"] = _check_int(params["max_jump"], "max_jump")
        return params

    def _build(self, dtype, device) -> None:
        super()._build(dtype, device)
        shape, b, K = self._shape_hmm(dtype, device), self.batch_shape, self.n_components
        self.register_buffer("log_init", shape.log_init.expand(*b, K).clone())
        self.register_buffer("log_transitions", shape.log_transitions.expand(*b, K, K).clone())
        self.register_buffer("demo_features_", torch.zeros(*b, 0, 0, dtype=dtype, device=device))

    def _shape_hmm(self, dtype, device) -> HMM:
        """An HMM of the same topology: its initial transitions and allowed-transition mask."""
        return HMM(self.n_components, self.n_features, self.topology, self.max_jump, dtype=dtype, device=device)

    # ------------------------------------------------------------------ inputs
    def _omega_of(self, frames, N: int) -> Tensor:
        """``Omega = [phi; 1]`` of every datapoint: -> (*b, N, r + 1)."""
        if self._feat is None:
            raise ValueError("frames: the model is not fitted; call fit first")
        bs = self.batch_shape
        A, b, _ = check_frames(frames, self.n_frames, self.n_features, n_rows=N, batch_shape=bs)
        Om = self._omega(task_parameter_vector(A, b).to(self.dtype))
        if bs and Om.dim() == len(bs) + 1:  # fixed frames per member
            Om = Om.unsqueeze(-2)
        return Om.expand(*bs, N, -1)

    def _emission(self, Xp: Tensor, Omp: Tensor, coefficients: Tensor | None = None,
                  scale_tril: Tensor | None = None) -> Tensor:
        """``log N(x_t | Z~_i Omega_t, Sigma_i)`` (2.36): Xp (*b, M, T, D), Omp (*b, M, T, r1) -> (*b, M, T, K).

        ``coefficients (*b, K, D, r1)`` and ``scale_tril (*b, K, D, D)`` default to the model's."""
        Z = self.coefficients if coefficients is None else coefficients
        L = self.scale_tril if scale_tril is None else scale_tril
        if self.batch_shape:  # the members' states broadcast over their sequences and steps
            return G.log_prob(Xp.unsqueeze(-2), torch.einsum("...kdr,...mtr->...mtkd", Z, Omp),
                              L.unsqueeze(-4).unsqueeze(-4))
        mu = torch.einsum("kdr,mtr->mtkd", Z, Omp)
        return G.log_prob(Xp.unsqueeze(-2), mu, L)

    # ------------------------------------------------------------------ extended Baum-Welch
    def _tied(self, log_w: Tensor):
        """``transition_model="independent"``: every row and the initial distribution = the priors."""
        K = self.n_components
        return log_w.clone(), log_w.unsqueeze(-2).expand(*log_w.shape[:-1], K, K).clone()

    def _m_step_all(self, Xflat, Omflat, gamma_flat, log_C, log_g0, old_log_trans, reg_covar, allowed):
        """Closed-form M-step: ``[W_i, mu_bar_i]`` by weighted least squares, ``Sigma_i`` (PGMM's
        M-step with the HMM posteriors), transitions (2.8), initial probabilities.

        -> ``(log_weights (*b, K), coefficients (*b, K, D, r1), scale_tril (*b, K, D, D), log_init (*b, K),
        log_transitions (*b, K, K))``, the parameters of the EM driver."""
        log_w, Z, L = self._m_step(Xflat, Omflat, gamma_flat, reg_covar)
        if self.transition_model == "independent":
            log_init, log_trans = self._tied(log_w)
        else:
            log_trans = transition_m_step(log_C, old_log_trans, allowed)
            log_init = torch.logsumexp(log_g0, -2) - math.log(log_g0.shape[-2])
        return log_w, Z, L, log_init, log_trans

    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None) -> "ParametricHMM":
        """Extended Baum-Welch (2.4)-(2.8) on the parametric emissions (2.36).

        ``init``: initial responsibilities for one PGMM M-step; transitions then start at stay
        probability ``1 - K / T_mean`` (in [0.5, 0.99]) within the topology, as :meth:`HMM.fit`. The
        loop is the EM template's (:class:`~torch_tpgmm.mixtures.base.BaseMixture`): stopping,
        ``keep``, ``n_init`` and the recorded attributes.

        Parameters
        ----------
        X : Tensor (*b, N, D)
            ``b`` the model's ``batch_shape`` (empty for one model).
        frames : Frames
            Every frame observed; leading dims ``(*b, N)`` or ``b``.
        lengths : sequence of int, optional
            Sequence lengths summing to N (one sequence if None; shared by the members of a batch).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X``, ``frames`` or ``lengths``.
        """
        bs = self.batch_shape
        X, lens, feat, Om = self._checked_fit_inputs(X, frames, lengths)
        with torch.no_grad():
            Xp, Omp, mask, lens = _sequences(X, lens, self.n_features, Om, bs)
            # mean task-parameter features of every demonstration (starts for the reverse problem)
            demo_features = (Omp[..., :-1].sum(-2) / mask.sum(1, keepdim=True)).clone()
        shape = self._shape_hmm(X.dtype, X.device)
        generators = initialisers.member_generators(self.random_state, bs.numel()) if bs else None
        return self._fit_em((X, Om, lens, feat, Xp, Omp, mask, demo_features, shape, generators), X)

    def _em_initial(self, state, generator):
        X, Om, lens, _, _, _, _, _, shape, generators = state
        N, K, bs = X.shape[-2], self.n_components, self.batch_shape
        if bs:  # each member as its fit alone (its own generator for an int random_state)
            R = initialisers.member_responsibilities(self.init, X, K, lengths=lens, generators=generators,
                                                     random_state=generator)
        else:
            R = initialisers.responsibilities(self.init, X, K, lengths=lens, random_state=generator)
        log_w, Z, L = self._m_step(X, Om, R, self.reg_covar)
        if self.transition_model == "independent":
            log_init, log_trans = self._tied(log_w)
        else:
            log_init, log_trans = shape._initial_chain(N, len(lens), dict(dtype=X.dtype, device=X.device))
            log_init, log_trans = log_init.expand(*bs, K), log_trans.expand(*bs, K, K)
        return log_w, Z, L, log_init, log_trans

    def _em_e_step(self, state, params):  # (2.4)-(2.7) on (2.36), every member of a batch at once
        _, Z, L, log_init, log_trans = params
        Xp, Omp, mask = state[4], state[5], state[6]
        gamma, log_C, log_g0, ll = e_step(log_init, log_trans, self._emission(Xp, Omp, Z, L), mask)
        return ll.sum(-1) / state[0].shape[-2], (gamma, log_C, log_g0, log_trans)

    def _em_m_step(self, state, stats):
        X, Om, mask, shape = state[0], state[1], state[6], state[8]
        gamma, log_C, log_g0, log_trans = stats
        return self._m_step_all(X, Om, gamma[..., mask, :], log_C, log_g0, log_trans, self.reg_covar,
                                shape._allowed(X.device))

    def _em_store(self, state, params) -> None:
        self._feat = state[3]
        self.demo_features_ = state[7]
        self.log_weights, self.coefficients, self.scale_tril, self.log_init, self.log_transitions = params

    # ------------------------------------------------------------------ likelihood
    def log_likelihood(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None) -> Tensor:
        """``log P(X_m | lambda, phi)`` of every sequence (2.3)-(2.4) under (2.36).

        Differentiable w.r.t. X, the frames and the parameters.

        Parameters
        ----------
        X : Tensor (*b, N, D)
            ``b`` the model's ``batch_shape``.
        frames : Frames
            Every frame observed; leading dims ``(*b, N)`` or ``b``.
        lengths : sequence of int, optional
            Sequence lengths summing to N (one sequence if None).

        Returns
        -------
        Tensor (*b, M)

        Raises
        ------
        ValueError
            Naming ``X`` (dtype, shape), ``frames`` (not fitted, shape) or ``lengths``.
        """
        bs = self.batch_shape
        X = check_data(X, self.n_features, bs)
        if X.dtype != self.dtype:
            raise ValueError(f"X: dtype {X.dtype} differs from the model's {self.dtype}")
        Xp, Omp, mask, _ = _sequences(X, lengths, self.n_features, self._omega_of(frames, X.shape[-2]), bs)
        log_init, log_trans = over_sequences(floored(self.log_init), floored(self.log_transitions), bool(bs))
        la = _forward(log_init, log_trans, self._emission(Xp, Omp), mask)
        return torch.logsumexp(la[..., -1, :], -1)

    def score(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None) -> float:
        """Mean log-likelihood per datapoint.

        Parameters
        ----------
        X : Tensor (*b, N, D)
            ``b`` the model's ``batch_shape``.
        frames : Frames
            Every frame observed; leading dims ``(*b, N)`` or ``b``.
        lengths : sequence of int, optional
            Sequence lengths summing to N (one sequence if None).

        Returns
        -------
        float or Tensor (*b,)
            A detached tensor for a batch of models.

        Raises
        ------
        ValueError
            As :meth:`log_likelihood`.
        """
        return scores(self.log_likelihood(X, frames, lengths=lengths).sum(-1) / X.shape[-2])

    def log_prob(self, X: Tensor, frames) -> Tensor:
        """Not defined datapoint by datapoint for an HMM: use :meth:`log_likelihood`.

        Parameters
        ----------
        X : Tensor (N, D)
        frames : Frames

        Raises
        ------
        NotImplementedError
            Always.
        """
        raise NotImplementedError("ParametricHMM.log_prob: the likelihood is per sequence; use log_likelihood")

    # ------------------------------------------------------------------ the reverse problem
    def estimate_task_parameters(self, X: Tensor, *, lengths: Sequence[int] | None = None, max_iter: int = 100,
                                 tol: float = 1e-10):
        """Maximum-likelihood task parameters of observed movements (EM over ``phi`` of (2.36); thesis 3.4).

        E-step: forward-backward under the current ``phi``; M-step: with ``Z~_i = [W_i, c_i]`` and
        ``n_i = sum_t gamma_ti``, the normal equations
        ``(sum_i n_i W_i^T Sigma_i^-1 W_i) phi = sum_i W_i^T Sigma_i^-1 (sum_t gamma_ti x_t - n_i c_i)``.
        EM only climbs to a local maximum, so each sequence starts at the most likely of ``phi = 0``
        and the training demonstrations' task parameters.

        Parameters
        ----------
        X : Tensor (N, D)
            M observed sequences, each with its own constant ``phi``.
        lengths : sequence of int, optional
        max_iter : int, default 100
            >= 1.
        tol : float, default 1e-10
            Relative change of the total log-likelihood that stops EM.

        Returns
        -------
        phi : Tensor (M, r)
            Task-parameter features.
        Q : Tensor (M, q)
            The raw task-parameter vector ``[vec(A_j), b_j]_j`` nearest to ``phi`` in the fitted
            feature space.

        Raises
        ------
        ValueError
            Naming ``X`` (not fitted, bad data), ``lengths``, ``max_iter`` or ``batch_shape`` (a batch of models).
        """
        if self._feat is None:
            raise ValueError("X: the model is not fitted; call fit first")
        self._single("estimate_task_parameters")
        X = check_data(X, self.n_features)
        _check_int(max_iter, "max_iter", minimum=1)
        Xp, mask, lens = _pad_sequences(X.to(self.dtype), lengths, self.n_features)
        M = len(lens)
        Wf, c = self.coefficients[..., :-1], self.coefficients[..., -1]  # (K, D, r), (K, D)
        r = Wf.shape[-1]
        with torch.no_grad():
            L = self.scale_tril
            PW = torch.cholesky_solve(Wf, L)  # Sigma^-1 W (K, D, r)
            WPW = Wf.transpose(-1, -2) @ PW  # (K, r, r)
            cand = torch.cat([Xp.new_zeros(1, r), self.demo_features_.to(Xp.dtype)])  # (C, r)
            C, T = cand.shape[0], Xp.shape[1]
            Omc = torch.cat([cand, cand.new_ones(C, 1)], -1).repeat_interleave(M, 0)[:, None, :].expand(C * M, T, r + 1)
            ll0 = torch.logsumexp(_forward(self.log_init, self.log_transitions,
                                           self._emission(Xp.repeat(C, 1, 1), Omc), mask.repeat(C, 1))[:, -1], -1)
            phi = cand[ll0.view(C, M).argmax(0)]  # (M, r)
            prev = -math.inf
            for _ in range(max_iter):
                Omp = torch.cat([phi, phi.new_ones(M, 1)], -1)[:, None, :].expand(M, Xp.shape[1], r + 1)
                gamma, _, _, ll = e_step(self.log_init, self.log_transitions, self._emission(Xp, Omp), mask)
                n = gamma.sum(1)  # (M, K)
                sx = torch.einsum("mtk,mtd->mkd", gamma, Xp)  # (M, K, D)
                lhs = torch.einsum("mk,krs->mrs", n, WPW)
                rhs = torch.einsum("kdr,mkd->mr", PW, sx - n.unsqueeze(-1) * c)
                if r:
                    phi = torch.linalg.lstsq(lhs, rhs.unsqueeze(-1)).solution.squeeze(-1)
                total = float(ll.sum())
                if abs(total - prev) < tol * max(1.0, abs(total)):
                    break
                prev = total
            Q = self._feat.center + phi @ torch.linalg.pinv(self._feat.W)
        return phi, Q

    # ------------------------------------------------------------------ reproduction
    def regress(self, x_in: Tensor, frames, input_dims, output_dims, *, covariance: str = "moment_matching",
                return_weights: bool = False):
        """HMM-GMR (2.29)-(2.33) with the means (2.36) of the task parameters of every step
        (:func:`forward_gmr`).

        A query outside the training range warns (:class:`~torch_tpgmm.exceptions.ExtrapolationWarning`).

        Parameters
        ----------
        x_in : Tensor (T, Di)
            The inputs in order, e.g. time.
        frames : Frames
            Leading dims (T,) or ().
        input_dims, output_dims : sequence of int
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
            Naming ``x_in``, ``frames`` (steps not matching), the dims, ``covariance`` or ``batch_shape``
            (a batch of models).
        """
        self._single("regress")
        check_covariance(covariance)  # every argument checked before the extrapolation warning
        x_in = as_tensor(x_in, "x_in")
        if torch.is_tensor(x_in) and x_in.is_floating_point() and x_in.dim() >= 1:
            check_extrapolation(x_in, getattr(self, "data_range_", None),
                                G.split_dims(input_dims, output_dims, self.n_features)[0], "ParametricHMM.regress")
        mu = self.centres(frames)  # (K, D) or (T, K, D)
        if mu.dim() == 3 and x_in.dim() == 2 and mu.shape[0] != x_in.shape[0]:
            raise ValueError(f"frames: batch shape {mu.shape[0]} != the {x_in.shape[0]} steps of x_in")
        return forward_gmr(self.log_init, self.log_transitions, mu, self.covariances, x_in, input_dims, output_dims,
                           covariance=covariance, return_weights=return_weights)

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        return (f"n_components={self.n_components}, n_frames={self.n_frames}, n_features={self.n_features}, "
                f"topology={self.topology!r}, transition_model={self.transition_model!r}, features={self.features!r}"
                + (f", batch_shape={tuple(self.batch_shape)}" if self.batch_shape else ""))
