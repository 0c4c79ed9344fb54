"""Hidden Markov model with Gaussian outputs, in log space (thesis 2.2.1 and 2.2.4).

- Model (2.1): ``lambda = {Pi_k, A_T, mu_k, Sigma_k}``, K states, D features.
- Likelihood (2.2)-(2.3) by the forward recursion (2.4); backward recursion (2.5);
  expected counts (2.6) and state posteriors (2.7); M-step (2.8)-(2.10) (Baum-Welch).
- Reproduction (2.28)-(2.33): GMR over the input/output split of each state's Gaussian,
  with weights ``h_t`` given by the forward variable of the *input* marginals, as in the
  multi-streams HMM approach of Calinon et al. (2010a).

Everything is in log space (``logsumexp``); a covariance is kept as its Cholesky factor.
The forward and backward recursions loop over time (they must), each step a batched
tensor operation over sequences and states; emission densities, posteriors and the
M-step are computed for all datapoints at once.

Topologies: ``"left-right"`` (Fig. 2.3: state i may stay or move to i+1 .. i+max_jump,
starts in state 0) and ``"ergodic"`` (all transitions allowed). Transitions that are zero
at initialisation stay zero under Baum-Welch (their expected counts are exactly zero), so
the topology is preserved.

Shapes: sequences are given as rows ``X (N, D)`` with ``lengths`` (M demonstrations,
``sum(lengths) = N``), as everywhere in the library, or as a batch ``X (M, T, D)`` of
equal-length sequences.

A batch of independent HMMs (``HMM(K, D, batch_shape=b)``, as :class:`~torch_tpgmm.GMM`'s
``batch_shape``) holds ``init_probs (*b, K)``, ``transitions (*b, K, K)``, ``means (*b, K, D)`` and
``covariances (*b, K, D, D)`` and is fitted in one call on ``X (*b, N, D)`` with ``lengths`` shared
by the members (or ``X (*b, M, T, D)``): the recursions run over time once for every member and
sequence at a time, the M-step is one batched computation, and each member stops on its own (the
EM driver freezes it), so member ``i`` equals the fit of ``X[i]`` alone.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

from ..core import gaussian as G
from ..core.validation import (as_generator, check_batch_shape, check_choice, check_int, check_random_state,
                               check_sequences, check_tensor, check_x_in)
from ..mixtures import initialisation as initialisers
from ..mixtures.base import BaseMixture, scores
from ..mixtures.em import MAX_ITER, N_ITER_NO_CHANGE
from ..mixtures.gmm import em_m_step
from ..mixtures.gmr import check_covariance, check_extrapolation, conditional_mixture

__all__ = ["HMM", "e_step", "transition_m_step", "floored", "over_sequences"]

TOPOLOGIES = ("left-right", "ergodic")


def _pad_sequences(X: Tensor, lengths: Sequence[int] | None, n_features: int, batch_shape: Sequence[int] = ()):
    """X (*b, N, D) + lengths, or X (*b, M, T, D) -> padded (*b, M, T, D), mask (M, T) bool (shared by
    the members of a batch ``b``), lengths list.

    The checks are :func:`torch_tpgmm.core.validation.check_sequences`'s (on every member's shape)."""
    b = torch.Size(batch_shape)
    if b:
        X = check_tensor(X, "X")
        if X.shape[:len(b)] != b:
            raise ValueError(f"X: a batch of HMMs (batch_shape={tuple(b)}) takes (*batch_shape, N, {n_features}) "
                             f"or (*batch_shape, M, T, {n_features}), got {tuple(X.shape)}")
        member = X.reshape(-1, *X.shape[len(b):])[0] if X.dim() > len(b) else X
        try:
            _, lens = check_sequences(member, n_features, lengths=lengths)
        except ValueError as e:
            raise ValueError(f"{e} (each member of the batch_shape={tuple(b)} batch)") from None
    else:
        X, lens = check_sequences(X, n_features, lengths=lengths)
    if X.dim() == len(b) + 3:
        return X, torch.ones(X.shape[-3:-1], dtype=torch.bool, device=X.device), lens
    M, T = len(lens), max(lens)
    L = torch.as_tensor(lens, device=X.device)
    mask = torch.arange(T, device=X.device) < L.unsqueeze(-1)  # (M, T)
    padded = X.new_zeros(*b, M, T, X.shape[-1])
    padded[..., mask, :] = X  # row-major order of mask matches concatenation order
    return padded, mask, lens


def _forward(log_init: Tensor, log_trans: Tensor, log_b: Tensor, mask: Tensor | None = None,
             floor: float | None = None) -> Tensor:
    """Forward variable in log space (2.4); normalised per step with ``floor`` (2.32)-(2.33).

    log_init (K,), log_trans (K, K) [from, to], log_b (..., T, K) emission log-densities,
    mask (..., T) or None -> log_alpha (..., T, K); for padded steps alpha is carried over,
    so ``logsumexp(log_alpha[..., -1, :])`` is the log-likelihood (2.3) of every sequence.
    ``floor``: each step's alpha is normalised (``h_t``, log of rows summing to one) and
    floored at ``floor`` (keeps gradients finite where whole columns would be ``-inf``).
    Loops over T (tight, batched over ``...``).
    """
    def step(la: Tensor) -> Tensor:
        return la if floor is None else (la - torch.logsumexp(la, -1, keepdim=True)).clamp_min(floor)

    T = log_b.shape[-2]
    out = [step(log_init + log_b[..., 0, :])]
    for t in range(1, T):
        a = step(torch.logsumexp(out[-1].unsqueeze(-1) + log_trans, dim=-2) + log_b[..., t, :])
        out.append(a if mask is None else torch.where(mask[..., t, None], a, out[-1]))
    return torch.stack(out, -2)


def _backward(log_trans: Tensor, log_b: Tensor, mask: Tensor) -> Tensor:
    """Backward variable in log space (2.5): log_trans (K, K) or (*b, 1, K, K), log_b (*b, M, T, K),
    mask (M, T) -> log_beta (*b, M, T, K), 0 at and after each end."""
    T = log_b.shape[-2]
    zero = log_b.new_zeros(log_b.shape[:-2] + log_b.shape[-1:])
    out = [zero]
    for t in range(T - 2, -1, -1):
        b = torch.logsumexp(log_trans + (log_b[..., t + 1, :] + out[-1]).unsqueeze(-2), dim=-1)
        out.append(torch.where(mask[:, t + 1, None], b, zero))
    return torch.stack(out[::-1], -2)


def e_step(log_init: Tensor, log_trans: Tensor, log_b: Tensor, mask: Tensor):
    """Forward-backward E-step (2.4)-(2.7) with any emission log-densities (the one of every HMM
    in the library: :class:`HMM`, the parametric HMM, the style machine, the distributed statistics).

    With leading dims ``*b`` (a batch of independent HMMs, :class:`HMM`'s ``batch_shape``) every
    input and output carries them; the recursions run once over time for all members and
    sequences.

    Parameters
    ----------
    log_init : Tensor (*b, K)
        ``log Pi``.
    log_trans : Tensor (*b, K, K)
        ``log A`` [from, to].
    log_b : Tensor (*b, M, T, K)
        Emission log-densities.
    mask : Tensor (M, T) of bool
        False on padding (shared by the members).

    Returns
    -------
    gamma : Tensor (*b, M, T, K)
        State posteriors (2.7), zero on padding.
    log_C : Tensor (*b, K, K)
        Log expected transition counts (2.6) (``-inf`` when every sequence has one step).
    log_gamma0 : Tensor (*b, M, K)
        Log posterior of the first state.
    ll : Tensor (*b, M)
        Log-likelihood (2.3) of every sequence.
    """
    li, lt = log_init.unsqueeze(-2), log_trans.unsqueeze(-3)  # (*b, 1, K), (*b, 1, K, K): over the sequences
    la = _forward(li, lt, log_b, mask)
    lb = _backward(lt, log_b, mask)
    ll = torch.logsumexp(la[..., -1, :], -1)  # (*b, M)
    log_gamma = la + lb - ll[..., None, None]
    gamma = log_gamma.exp() * mask.unsqueeze(-1)
    log_xi = (la[..., :-1, :, None] + lt.unsqueeze(-3) + (log_b[..., 1:, :] + lb[..., 1:, :]).unsqueeze(-2)
              - ll[..., None, None, None])
    log_xi = torch.where(mask[:, 1:, None, None], log_xi, log_xi.new_tensor(-math.inf))
    log_C = torch.logsumexp(log_xi.flatten(-4, -3), -3)  # (*b, K, K); -inf when every sequence has one step
    return gamma, log_C, log_gamma[..., 0, :], ll


def transition_m_step(log_C: Tensor, old_log_trans: Tensor, allowed: Tensor) -> Tensor:
    """The transitions' M-step (2.8): rows of the expected counts normalised; a state never left keeps
    its old row; forbidden transitions stay ``-inf`` (the topology).

    Parameters
    ----------
    log_C : Tensor (*b, K, K)
        Log expected transition counts.
    old_log_trans : Tensor (*b, K, K)
    allowed : Tensor (K, K) of bool

    Returns
    -------
    Tensor (*b, K, K)
    """
    row = torch.logsumexp(log_C, -1, keepdim=True)
    new = torch.where(torch.isfinite(row), log_C - row, old_log_trans)
    return torch.where(allowed, new, new.new_tensor(-math.inf))


def over_sequences(log_init: Tensor, log_trans: Tensor, batched: bool) -> tuple[Tensor, Tensor]:
    """``log Pi`` and ``log A`` in the layout the forward recursion broadcasts over the sequences.

    Parameters
    ----------
    log_init : Tensor (K,) or (*b, K)
    log_trans : Tensor (K, K) or (*b, K, K)
    batched : bool
        Whether the leading dims ``*b`` are a batch of independent models (whose sequences are
        ``(*b, M, T, ...)``).

    Returns
    -------
    log_init : Tensor (K,) or (*b, 1, K)
    log_trans : Tensor (K, K) or (*b, 1, K, K)
    """
    if batched:
        return log_init.unsqueeze(-2), log_trans.unsqueeze(-3)
    return log_init, log_trans


def floored(log_p: Tensor) -> Tensor:
    """Forbidden transitions / initial states (``-inf``) as a very negative finite value: the same
    likelihood (exp underflows to 0) and a finite gradient where a whole column is ``-inf``
    (``logsumexp``'s backward is NaN there), as :meth:`HMM.forward_weights` does.

    Parameters
    ----------
    log_p : Tensor (...)

    Returns
    -------
    Tensor (...)
    """
    return log_p.clamp_min(torch.finfo(log_p.dtype).min / 8)


class _HMMParameterViews:
    """Views ``init_probs``, ``transitions``, ``covariances`` of the ``log_init``, ``log_transitions``, ``scale_tril`` of every HMM."""

    @property
    def init_probs(self) -> Tensor:
        """Initial state probabilities ``Pi`` (*b, K) (2.1)."""
        return self.log_init.exp()

    @property
    def transitions(self) -> Tensor:
        """(*b, K, K), ``transitions[..., i, j] = P_{i -> j}`` (2.1)."""
        return self.log_transitions.exp()

    @property
    def covariances(self) -> Tensor:
        """Output covariances ``Sigma_k = L_k L_k^T`` (*b, K, D, D) (2.1)."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)


class HMM(_HMMParameterViews, BaseMixture, nn.Module):
    """Gaussian HMM ``lambda = {Pi, A_T, mu_k, Sigma_k}`` (2.1), trained by Baum-Welch (2.4)-(2.10).

    Attributes (tensors): ``init_probs (K,)``, ``transitions (K, K)`` (row = from state, rows sum
    to one), ``means (K, D)``, ``covariances (K, D, D)``, ``scale_tril (K, D, D)``; their logs
    ``log_init``, ``log_transitions`` are the stored buffers. After ``fit``:
    ``log_likelihood_history_`` ((n_iter_ + 1,) tensor, mean log-likelihood per datapoint of the
    initial parameters and after each iteration), ``n_iter_``, ``converged_``,
    ``best_log_likelihood_``.

    Parameters
    ----------
    n_states : int
        K.
    n_features : int
        D.
    topology : {"left-right", "ergodic"}, default "left-right"
        Fig. 2.3 (starts in state 0), or all transitions allowed.
    max_jump : int, default 1
        Left-right: the largest forward jump ``j - i`` allowed (1 = Fig. 2.3).
    init : {"kbins", "kmeans", "random", "none"}, default "kbins"
        Equal time slices of each sequence (state i <- slice i), k-means++ and Lloyd on all
        points, random, or warm start. Transitions start at stay probability ``1 - K / T_mean``
        (bounded to [0.5, 0.99]) within the topology.
    max_iter, tol, reg_covar, n_init, n_iter_no_change, keep, random_state, progress
        The EM hyperparameters of :class:`torch_tpgmm.GMM` (``reg_covar * I`` is added to every
        covariance after each M-step (2.10)). With a ``batch_shape`` an int ``random_state`` seeds
        every member's own generator (each member starts as its fit alone would).
    batch_shape : sequence of int, default ()
        Leading dims of independent HMMs (the module docstring): ``fit`` then takes
        ``X (*batch_shape, N, D)`` with ``lengths`` shared by the members, or
        ``X (*batch_shape, M, T, D)``; each member stops on its own, so a batched fit equals
        separate fits. ``log_likelihood``, ``score`` and ``predict_proba`` take batched data too;
        ``regress``, ``forward_weights``, ``sample`` and distributed or streaming fits take one model.
    dtype : torch.dtype, optional
    device : torch.device or str, optional
        Of the parameters; ``fit`` moves the module to the data's.

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    _structural_params = ("n_states", "n_features", "topology", "max_jump", "batch_shape")
    _em_desc = "Baum-Welch"

    def __init__(
        self,
        n_states: int,
        n_features: int,
        topology: str = "left-right",
        max_jump: int = 1,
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
    ) -> None:
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params["n_states"] = check_int(params["n_states"], "n_states")
        params["n_features"] = check_int(params["n_features"], "n_features")
        params["topology"] = check_choice(params["topology"], "topology", TOPOLOGIES)
        params["max_jump"] = check_int(params["max_jump"], "max_jump")
        params["batch_shape"] = check_batch_shape(params["batch_shape"])
        return params

    def _build(self, dtype, device) -> None:
        K, D, b = self.n_states, self.n_features, self.batch_shape
        fk = dict(dtype=dtype, device=device)
        log_init = self._left_right_init(fk) if self.topology == "left-right" else torch.full((K,), -math.log(K), **fk)
        self.register_buffer("log_init", log_init.expand(*b, K).clone())
        self.register_buffer("log_transitions", self._initial_log_transitions(self.topology, 0.5, fk).expand(*b, K, K).clone())
        self.register_buffer("means", torch.zeros(*b, K, D, **fk))
        self.register_buffer("scale_tril", torch.eye(D, **fk).expand(*b, K, D, D).clone())

    def _chain(self) -> tuple[Tensor, Tensor]:
        """``log Pi``, ``log A`` broadcastable over the sequences (:func:`over_sequences`)."""
        return over_sequences(self.log_init, self.log_transitions, bool(self.batch_shape))

    # ------------------------------------------------------------------ parameters
    def _left_right_init(self, fk) -> Tensor:
        v = torch.full((self.n_states,), -math.inf, **fk)
        v[0] = 0.0
        return v

    def _allowed(self, device=None) -> Tensor:
        K = self.n_states
        if self.topology == "ergodic":
            return torch.ones(K, K, dtype=torch.bool, device=device)
        i = torch.arange(K, device=device)
        d = i.unsqueeze(0) - i.unsqueeze(1)  # to - from
        allowed = (d >= 0) & (d <= self.max_jump)
        return allowed

    def _initial_log_transitions(self, topology: str, stay: float, fk) -> Tensor:
        """log of a transition matrix with ``stay`` on the diagonal, the rest spread over the
        allowed transitions (a state with no way out is absorbing): (K, K)."""
        K = self.n_states
        allowed = self._allowed(fk.get("device"))
        eye = torch.eye(K, dtype=torch.bool, device=fk.get("device"))
        other = allowed & ~eye
        n_other = other.sum(-1, keepdim=True)
        P = torch.zeros(K, K, **fk)
        P = torch.where(other, (1.0 - stay) / n_other.clamp_min(1).to(P.dtype), P)
        diag = torch.where(n_other.squeeze(-1) > 0, torch.full((K,), stay, **fk), torch.ones(K, **fk))
        P = P + torch.diag_embed(diag)
        return P.log()

    def _initial_chain(self, N: int, M: int, fk) -> tuple[Tensor, Tensor]:
        """Where Baum-Welch starts the chain for ``N`` datapoints in ``M`` sequences: ``log Pi``
        (K,) (state 0 for left-right, uniform for ergodic) and ``log A`` (K, K) with stay
        probability ``1 - K / T_mean`` (bounded to [0.5, 0.99]) within the topology."""
        K = self.n_states
        stay = min(max(1.0 - K / (N / M), 0.5), 0.99)
        log_T = self._initial_log_transitions(self.topology, stay, fk)
        log_pi = self._left_right_init(fk) if self.topology == "left-right" else torch.full((K,), -math.log(K), **fk)
        return log_pi, log_T

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the parameters."""
        return self.means.dtype

    @classmethod
    def from_parameters(cls, init_probs: Tensor, transitions: Tensor, means: Tensor, covariances: Tensor,
                        topology: str = "ergodic", **hyperparameters) -> "HMM":
        """A fitted HMM from its parameters (2.1).

        Parameters
        ----------
        init_probs : Tensor (K,)
            Non-negative, summing to one.
        transitions : Tensor (K, K)
            Non-negative, rows summing to one.
        means : Tensor (K, D)
        covariances : Tensor (K, D, D)
            Positive definite.
        topology : {"left-right", "ergodic"}, default "ergodic"
        **hyperparameters
            Other constructor arguments.

        Returns
        -------
        HMM

        Raises
        ------
        ValueError
            Naming the argument with a bad shape or values.
        """
        if means.dim() != 2:
            raise ValueError(f"means: expected (K, D), got {tuple(means.shape)}")
        K, D = means.shape
        if init_probs.shape != (K,):
            raise ValueError(f"init_probs: expected ({K},), got {tuple(init_probs.shape)}")
        if transitions.shape != (K, K):
            raise ValueError(f"transitions: expected ({K}, {K}), got {tuple(transitions.shape)}")
        if covariances.shape != (K, D, D):
            raise ValueError(f"covariances: expected ({K}, {D}, {D}), got {tuple(covariances.shape)}")
        for name, p in (("init_probs", init_probs), ("transitions", transitions)):
            if bool((p < 0).any()) or not bool(torch.isfinite(p).all()):
                raise ValueError(f"{name}: must be finite and non-negative")
        if not torch.allclose(transitions.sum(-1), torch.ones_like(transitions[:, 0]), atol=1e-6):
            raise ValueError("transitions: rows must sum to one")
        if abs(float(init_probs.sum()) - 1) > 1e-6:
            raise ValueError("init_probs: must sum to one")
        model = cls(K, D, topology=topology, dtype=means.dtype, device=means.device, **hyperparameters)
        model.log_init.copy_(init_probs.log())
        model.log_transitions.copy_(transitions.log())
        model.means.copy_(means)
        model.scale_tril.copy_(G.cholesky(covariances, "covariances"))
        return model._mark_fitted()

    # ------------------------------------------------------------------ inference
    def _emission(self, Xp: Tensor, means: Tensor | None = None, scale_tril: Tensor | None = None) -> Tensor:
        """Output log-densities ``log p_i(x_t)``: Xp (*b, M, T, D) -> (*b, M, T, K); ``means`` (*b, K, D)
        and ``scale_tril`` (*b, K, D, D) default to the model's."""
        if means is None:
            self._check_fitted("log_likelihood")
            means, scale_tril = self.means, self.scale_tril
        if self.batch_shape:  # the members' components broadcast over their sequences
            means, scale_tril = means.unsqueeze(-3), scale_tril.unsqueeze(-4)
        return G.component_log_prob(Xp, means, scale_tril)

    def _posteriors(self, Xp: Tensor, mask: Tensor):
        log_b = self._emission(Xp)
        log_init, log_trans = self._chain()
        la = _forward(log_init, log_trans, log_b, mask)
        lb = _backward(log_trans, log_b, mask)
        ll = torch.logsumexp(la[..., -1, :], -1)  # (*b, M) (2.3)
        return log_b, la, lb, ll

    def log_likelihood(self, X: Tensor, *, lengths: Sequence[int] | None = None) -> Tensor:
        """``log P(X_m | lambda)`` of every sequence by the forward recursion (2.2)-(2.4).

        Parameters
        ----------
        X : Tensor (*b, N, D) or (*b, M, T, D)
            Rows of the M sequences (with ``lengths``), or a batch of equal-length sequences, of the
            model's dtype; ``b`` is the model's ``batch_shape``.
        lengths : sequence of int, optional
            Sequence lengths summing to N (one sequence if None).

        Returns
        -------
        Tensor (*b, M)

        Raises
        ------
        ValueError
            Naming ``X`` or ``lengths``.
        """
        Xp, mask, _ = _pad_sequences(self._cast(X), lengths, self.n_features, self.batch_shape)
        log_b = self._emission(Xp)
        log_init, log_trans = self._chain()
        return torch.logsumexp(_forward(log_init, log_trans, log_b, mask)[..., -1, :], -1)

    def score(self, X: Tensor, *, lengths: Sequence[int] | None = None) -> float:
        """Mean log-likelihood per datapoint.

        Parameters
        ----------
        X : Tensor (*b, N, D) or (*b, M, T, D)
            Rows of the M sequences (with ``lengths``), or a batch of equal-length sequences, of the
            model's dtype; ``b`` is the model's ``batch_shape``.
        lengths : sequence of int, optional
            Sequence lengths summing to N (one sequence if None).

        Returns
        -------
        float or Tensor (*b,)
            A detached tensor for a batch of HMMs.

        Raises
        ------
        ValueError
            Naming ``X`` or ``lengths``.
        """
        Xp, mask, lens = _pad_sequences(self._cast(X), lengths, self.n_features, self.batch_shape)
        return scores(self.log_likelihood(X, lengths=lengths).sum(-1) / sum(lens))

    def predict_proba(self, X: Tensor, *, lengths: Sequence[int] | None = None) -> Tensor:
        """State posteriors ``gamma_{t,i}`` (2.7) of every datapoint (forward-backward (2.4)-(2.5)).

        Parameters
        ----------
        X : Tensor (*b, N, D) or (*b, M, T, D)
            Rows of the M sequences (with ``lengths``), or a batch of equal-length sequences, of the
            model's dtype; ``b`` is the model's ``batch_shape``.
        lengths : sequence of int, optional
            Sequence lengths summing to N (one sequence if None).

        Returns
        -------
        Tensor (*b, N, K) or (*b, M, T, K)
            (*b, M, T, K) for equal-length sequences X.

        Raises
        ------
        ValueError
            Naming ``X`` or ``lengths``.
        """
        Xp, mask, _ = _pad_sequences(self._cast(X), lengths, self.n_features, self.batch_shape)
        _, la, lb, ll = self._posteriors(Xp, mask)
        gamma = (la + lb - ll[..., None, None]).exp()
        return gamma if X.dim() == len(self.batch_shape) + 3 else gamma[..., mask, :]

    def _cast(self, X: Tensor) -> Tensor:
        if torch.is_tensor(X) and X.is_floating_point() and X.dtype != self.dtype:
            raise ValueError(f"X: dtype {X.dtype} differs from the model's {self.dtype}")
        return X

    # ------------------------------------------------------------------ Baum-Welch
    def fit(self, X: Tensor, *, lengths: Sequence[int] | None = None, distributed: bool = False) -> "HMM":
        """Baum-Welch (2.4)-(2.10) under the EM template (:class:`~torch_tpgmm.mixtures.base.BaseMixture`).

        Stopping, ``keep``, ``n_init`` and the recorded attributes (``log_likelihood_history_``,
        ``n_iter_``, ``converged_``, ``best_log_likelihood_``, ``data_range_``) follow the rules of
        :mod:`torch_tpgmm.mixtures.em`.

        Parameters
        ----------
        X : Tensor (*b, N, D) or (*b, M, T, D)
            Rows of the M sequences (with ``lengths``), or a batch of equal-length sequences, of the
            model's dtype; ``b`` is the model's ``batch_shape`` (the members share ``lengths``).
        lengths : sequence of int, optional
            Sequence lengths summing to N (one sequence if None).
        distributed : bool, default False
            X holds this rank's sequences (rank order is data order) and the statistics are
            all-reduced (:mod:`torch_tpgmm.baselines.hmm_statistics`); one model only.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X`` (fewer datapoints than states, bad shape or leading dims other than
            ``batch_shape``), ``lengths`` or ``distributed`` (with a batch of HMMs).
        """
        if distributed is not False:
            if self.batch_shape:
                raise ValueError("distributed: distributed and streaming fits take one HMM (batch_shape=())")
            from ..mixtures.streaming import fit_chunks
            return fit_chunks(self, [(X, lengths)], distributed=distributed, cache=True)
        Xp, mask, lens = _pad_sequences(X, lengths, self.n_features, self.batch_shape)
        K = self.n_states
        if int(mask.sum()) < K:
            raise ValueError(f"X: {int(mask.sum())} datapoints are fewer than n_states={K}")
        Xflat = Xp[..., mask, :]  # (*b, N, D)
        return self._fit_em((Xp, mask, lens, Xflat), Xflat)

    def _em_prepare(self, data):
        Xp, mask, lens, Xflat = data
        neg_inf = torch.tensor(-math.inf, dtype=Xp.dtype, device=Xp.device)
        generators = initialisers.member_generators(self.random_state, self.batch_shape.numel()) \
            if self.batch_shape else None
        return Xp, mask, lens, Xflat, self._allowed(Xp.device), neg_inf, generators

    def _em_initial(self, state, generator):
        Xp, mask, lens, Xflat, _, _, generators = state
        b, K = self.batch_shape, self.n_states
        # each member as its fit alone (its own generator for an int random_state)
        R = initialisers.member_responsibilities(self.init, Xflat, K, lengths=lens, generators=generators,
                                                 random_state=generator)
        _, mu, L = em_m_step(Xflat, R, self.reg_covar)
        log_pi, log_T = self._initial_chain(Xflat.shape[-2], len(lens), dict(dtype=Xp.dtype, device=Xp.device))
        return log_pi.expand(*b, K), log_T.expand(*b, K, K), mu, L

    def _em_current(self, state):
        kw = dict(dtype=state[0].dtype, device=state[0].device)
        return tuple(t.to(**kw).clone() for t in (self.log_init, self.log_transitions, self.means, self.scale_tril))

    def _em_e_step(self, state, params):  # (2.4)-(2.7), every member of a batch at once
        Xp, mask = state[0], state[1]
        log_pi, log_T, mu, L = params
        gamma, log_C, _, ll = e_step(log_pi, log_T, self._emission(Xp, mu, L), mask)
        return ll.sum(-1) / state[3].shape[-2], (log_T, gamma, log_C)

    def _em_m_step(self, state, stats):
        Xp, mask, lens, Xflat, allowed, neg_inf, _ = state
        log_T, gamma, log_C = stats
        new_T = transition_m_step(log_C, log_T, allowed)  # (2.8)
        log_pi = (gamma[..., 0, :].sum(-2) / len(lens)).log()
        # (2.9)-(2.10) via the shared weighted M-step
        _, mu, L = em_m_step(Xflat, gamma[..., mask, :], self.reg_covar)
        return log_pi, new_T, mu, L

    def _em_store(self, state, params) -> None:
        for buf, v in zip((self.log_init, self.log_transitions, self.means, self.scale_tril), params):
            buf.copy_(v)

    def _em_statistics_steps(self, source, reducer, cache):
        """Baum-Welch from summed statistics (distributed and streaming fits)."""
        self._single("a distributed or streaming fit")
        from .hmm_statistics import HMMStatistics
        return HMMStatistics(self, source, reducer, cache)

    # ------------------------------------------------------------------ sampling
    def sample(self, n_sequences: int, length: int, *, random_state: int | torch.Generator | None = None):
        """Draw sequences from the chain and its Gaussian outputs.

        Parameters
        ----------
        n_sequences : int
        length : int
        random_state : None, int or torch.Generator, default None
            The randomness (:func:`~torch_tpgmm.core.validation.check_random_state`).

        Returns
        -------
        X : Tensor (n_sequences, length, D)
        states : Tensor (n_sequences, length) long

        Raises
        ------
        ValueError
            Naming ``n_sequences``, ``length``, ``random_state`` or ``batch_shape`` (a batch of HMMs).
        """
        self._check_fitted("sample")
        self._single("sample")
        check_int(n_sequences, "n_sequences")
        check_int(length, "length")
        generator = as_generator(check_random_state(random_state))
        # drawn on the CPU (the generator's device), as GMM.sample: the same random_state gives the
        # same samples on every device
        P0, P = self.init_probs.detach().cpu(), self.transitions.detach().cpu()
        s = torch.multinomial(P0.expand(n_sequences, -1), 1, generator=generator).squeeze(-1)
        states = [s]
        for _ in range(length - 1):
            s = torch.multinomial(P[s], 1, generator=generator).squeeze(-1)
            states.append(s)
        S = torch.stack(states, 1).to(self.means.device)
        z = torch.randn(n_sequences, length, self.n_features, 1, dtype=self.dtype, device="cpu",
                        generator=generator).to(self.means.device)
        X = self.means[S] + (self.scale_tril[S] @ z).squeeze(-1)
        return X, S

    # ------------------------------------------------------------------ reproduction
    def forward_weights(self, x_in: Tensor, input_dims: Sequence[int]) -> Tensor:
        """Normalised forward variable of the input marginals (2.32)-(2.33).

        ``h_1 ∝ Pi_i N(x_1 | mu_i^I, Sigma_i^I)``, ``h_t ∝ (sum_j h_{t-1,j} a_{ji}) N(x_t | mu_i^I, Sigma_i^I)``.
        Loops over T (tight, batched over ``...``).

        Parameters
        ----------
        x_in : Tensor (..., T, Di)
            A sequence of inputs, in order.
        input_dims : sequence of int

        Returns
        -------
        Tensor (..., T, K)
            Rows sum to one.

        Raises
        ------
        ValueError
            Naming ``x_in``, ``input_dims`` or ``batch_shape`` (a batch of HMMs).
        """
        self._check_fitted("regress")
        self._single("forward_weights")
        D = self.n_features
        i = G.as_index(input_dims, D, "input_dims")
        x_in = check_x_in(x_in, len(i)).to(self.dtype)
        S_ii = self.covariances[:, i][:, :, i]
        L_ii = G.cholesky(S_ii, "covariances[input_dims, input_dims]")
        log_b = G.component_log_prob(x_in, self.means[:, i], L_ii)  # (..., T, K)
        # forbidden transitions / initial states are -inf; a very negative finite value
        # instead gives exactly the same weights (exp underflows to 0) and keeps the
        # gradient finite where a whole column is -inf (logsumexp's backward is NaN there)
        neg = torch.finfo(log_b.dtype).min / 8
        return _forward(self.log_init.clamp_min(neg), self.log_transitions.clamp_min(neg), log_b, floor=neg).exp()

    def regress(
        self,
        x_in: Tensor,
        input_dims: Sequence[int],
        output_dims: Sequence[int],
        *,
        covariance: str = "moment_matching",
        return_weights: bool = False,
    ):
        """GMR weighted by the forward variable (2.29)-(2.33).

        Per state the Gaussian conditional (2.30); ``mean = sum_i h_i mu_i^{O|I}``. A query outside
        the training range warns (:class:`~torch_tpgmm.exceptions.ExtrapolationWarning`).

        Parameters
        ----------
        x_in : Tensor (..., T, Di)
            A sequence of inputs, in order.
        input_dims, output_dims : sequence of int
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
            Law of total covariance (the library default), ``sum h_i Sigma_i^{O|I}`` or
            ``sum h_i^2 Sigma_i^{O|I}`` (2.31).
        return_weights : bool, default False

        Returns
        -------
        mean : Tensor (..., T, Do)
        covariance : Tensor (..., T, Do, Do)
        h : Tensor (..., T, K)
            Only with ``return_weights``.

        Raises
        ------
        ValueError
            Naming ``x_in``, the dims, ``covariance`` or ``batch_shape`` (a batch of HMMs).
        """
        check_covariance(covariance)
        self._check_fitted("regress")
        self._single("regress")
        i, _ = G.split_dims(input_dims, output_dims, self.n_features)  # both checked before any warning
        x_in = check_x_in(x_in, len(i)).to(self.dtype)
        check_extrapolation(x_in, getattr(self, "data_range_", None), i, "HMM.regress")
        h = self.forward_weights(x_in, input_dims)
        cm = conditional_mixture(self.init_probs, self.means, self.covariances, input_dims, output_dims)
        mean, cov = cm.summarise(h, x_in, covariance)
        if return_weights:
            return mean, cov, h
        return mean, cov

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        b = f", batch_shape={tuple(self.batch_shape)}" if self.batch_shape else ""
        return f"n_states={self.n_states}, n_features={self.n_features}, topology={self.topology!r}{b}"
