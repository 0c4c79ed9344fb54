"""Behaviour that depends on which frames are observed, learned from the demonstrations (beyond the
thesis: Ch. 6, "the model could be modified ... to consider different kinds of behaviour when
different frames are missing ... derived from the demonstrations").

The thesis's TP-GMM (4.1)-(4.6) drops an unobserved frame from the product and keeps the same
priors ``pi_i``: with no dust area seen, the broom performs the average movement (Fig. 4.9). Here
the mixing weights are *gated by the observation pattern* ``s_n = V_n`` (the set of frames
observed at datapoint / step ``n``, the row of the mask):

    p(x_n | s_n) = sum_i pi_{i|s_n} N(x_n | mu_{n,i}, Sigma_{n,i}),                       (P1)

with the product (4.1)-(4.3) over ``V_n`` as before. Equivalently every component carries the
pattern it was learned under: with ``p(i) = pi_i`` and ``p(s | i) = rho_{i,s}`` (a categorical
"pattern" variable per component), Bayes gives ``pi_{i|s} = pi_i rho_{i,s} / sum_k pi_k rho_{k,s}``,
so at reproduction the components are re-weighted by the probability of the observed pattern;
``pattern_given_component`` returns ``rho``. The pattern is observed, not generated, so (P1) is
fitted as a conditional model.

EM (the one driver, :mod:`torch_tpgmm.mixtures.em`). E-step, the responsibilities include the
pattern:

    gamma_{n,i} = pi_{i|s_n} N(x_n | mu_{n,i}, Sigma_{n,i}) / sum_k pi_{k|s_n} N(x_n | mu_{n,k}, Sigma_{n,k})  (P2)

(the thesis's (4.4), or the tensor E-step, with ``pi_i`` replaced by ``pi_{i|s_n}``). M-step:
the local parameters by (4.5)-(4.6) unchanged, and for every demonstrated pattern ``s`` with
``N_s`` datapoints and ``n_{i,s} = sum_{n: s_n = s} gamma_{n,i}``

    pi_{i|s} = (n_{i,s} + alpha pi_bar_i) / (N_s + alpha),   pi_bar_i = sum_n gamma_{n,i} / N,    (P3)

the posterior mean under a Dirichlet prior with ``alpha`` pseudo-datapoints (``pattern_prior``)
distributed as the pooled weights ``pi_bar`` (a Laplace-type smoothing: a component never used
under ``s`` keeps the small non-zero weight ``alpha pi_bar_i / (N_s + alpha)``). Without a gate
(``alpha -> inf``) this is the thesis's model; with ``alpha = 0`` it is the maximum-likelihood
gate ``n_{i,s} / N_s``. The prior is centred on the current pooled weights (empirical Bayes), so
the recorded log-likelihood is that of (P1) without a prior term and, as for the thesis's E-step,
need not be exactly monotone.

Patterns never demonstrated (rule, ``unseen``):

- ``"superset"`` (default): the gate of the smallest demonstrated pattern(s) containing the
  observed frames (several of the same size: averaged with weights ``N_s``), then the product
  over the observed frames as in the thesis: a frame that is not seen is treated as occluded in
  the most similar demonstrated situation that explains what is seen. With no demonstrated
  superset: the pooled weights.
- ``"pooled"``: the pooled weights ``pi_bar``, i.e. exactly the thesis's rule.

Initialisation ``"kbins"`` gives each demonstrated pattern its own components
(``components_per_pattern``, default proportional to its datapoints, at least one each) and
k-bins (equal time slices, 4.1) within the pattern's demonstrations: EM cannot split a component
that starts as a blend of two behaviours.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch
from torch import Tensor

from torch import nn

from ..core import gaussian as G
from ..core.validation import check_choice, check_data, check_float, check_lengths
from . import initialisation as initialisers, tpgmm_batch, tpgmr
from .em import MAX_ITER, N_ITER_NO_CHANGE
from .frames import Frames
from .tpgmm import TPGMM

__all__ = ["PatternTPGMM", "UNSEEN_RULES", "pattern_kbins"]

UNSEEN_RULES = ("superset", "pooled")


class _GatedView:
    """The model read through its parameter views with other mixing weights (for
    :func:`torch_tpgmm.mixtures.tpgmr.regress`, which reads ``model.log_weights``)."""

    def __init__(self, model, log_weights: Tensor):
        self._model = model
        self.log_weights = log_weights

    def __getattr__(self, name):
        return getattr(self._model, name)


def pattern_kbins(pattern: Tensor, allocation: Sequence[int], *, lengths: Sequence[int] | None = None) -> Tensor:
    """k-bins within each observation pattern: one-hot responsibilities.

    The rows of pattern ``s`` are cut into runs (rows of one demonstration with the same pattern,
    in order); pattern ``s`` gets the columns ``sum(allocation[:s]) ...`` and
    :func:`~torch_tpgmm.mixtures.initialisation.kbins` over its runs.

    Parameters
    ----------
    pattern : Tensor (N,) long
        The pattern index of each row, in ``range(S)``.
    allocation : sequence of int (S,)
        Components per pattern, summing to K.
    lengths : sequence of int, optional
        Demonstration lengths (default one demonstration).

    Returns
    -------
    Tensor (N, K)

    Raises
    ------
    ValueError
        Naming ``lengths`` when they do not sum to N or a run is shorter than its components.
    """
    N = pattern.shape[0]
    lengths = check_lengths(lengths, N)
    demo = initialisers.demo_index(lengths, pattern.device)
    K = int(sum(allocation))
    R = torch.zeros(N, K, dtype=torch.get_default_dtype(), device=pattern.device)
    change = torch.ones(N, dtype=torch.bool, device=pattern.device)
    change[1:] = (pattern[1:] != pattern[:-1]) | (demo[1:] != demo[:-1])
    run = torch.cumsum(change.long(), 0) - 1  # (N,) run index
    start = 0
    for s, k in enumerate(allocation):
        rows = torch.nonzero(pattern == s).flatten()
        if k == 0 or rows.numel() == 0:
            start += k
            continue
        runs = torch.unique_consecutive(run[rows], return_counts=True)[1].tolist()
        R[rows, start:start + k] = initialisers.kbins(rows.numel(), k, lengths=runs, dtype=R.dtype,
                                                      device=R.device)
        start += k
    return R


class PatternTPGMM(TPGMM):
    """TP-GMM whose mixing weights depend on the observation pattern (module docstring, (P1)-(P3);
    beyond the thesis, Ch. 6).

    After ``fit``: buffers ``patterns (S, P)`` bool (the demonstrated patterns),
    ``pattern_log_weights (S, K)`` (``log pi_{i|s}``) and ``pattern_counts (S,)`` (``N_s``), in the
    ``state_dict``; ``logits`` hold the pooled weights ``pi_bar``. ``log_prob``, ``score``,
    ``regress`` (TP-GMR with the gated weights of each step's pattern), ``frame_importance``,
    ``product``, ``infer_frames`` use the gate; ``refine`` keeps it fixed.

    Parameters
    ----------
    n_components, n_frames, n_features, local_features
        As :class:`TPGMM`.
    pattern_prior : float, default 1.0
        ``alpha >= 0`` of (P3), in pseudo-datapoints.
    unseen : {"superset", "pooled"}, default "superset"
        Rule for patterns never demonstrated.
    components_per_pattern : mapping of tuple to int, optional
        For ``init="kbins"``, the components each demonstrated pattern starts with, keyed by the
        tuple of its observed frame indices (e.g. ``{(0, 1, 2): 4, (0, 1): 3, (0,): 1}``), summing
        to K; default proportional to the patterns' datapoints, at least one each (checked against
        the data by ``fit``).
    e_step, init, max_iter, tol, reg_covar, n_init, n_iter_no_change, keep, random_state, progress, dtype, device
        As :class:`TPGMM` (``init``: ``"kbins"``, ``"kmeans"`` or ``"random"``; no warm start).
    batch_shape : sequence of int, default ()
        ``()`` (one model) or ``(B,)``: B independent PatternTPGMMs fitted in one call whose
        demonstrations show the same set of observation patterns (the same ``S``; which datapoints
        show which pattern, and ``N_s``, may differ): ``fit`` takes X (B, N, D) and frames with
        leading dims (B,), (B, M) or (B, N) as a batch of :class:`TPGMM`; ``patterns (S, P)`` is
        shared, ``pattern_log_weights (B, S, K)``, ``pattern_counts (B, S)`` and the parameters get
        the leading B; each member stops on its own (member b equals the fit of its data alone; an
        int ``random_state`` seeds each member's own generator). ``log_prob`` / ``score`` (X
        (B, N, D), frames as for ``fit``: (B, N) / (B,)), ``mixing_log_weights`` (mask (B, ..., P))
        and ``pattern_given_component`` serve the batch; ``regress``, ``product_parameters``,
        ``product``, ``frame_importance``, ``infer_frames``, ``predict_proba``, ``refine`` refuse
        it (``ValueError`` naming ``batch_shape``).

    Raises
    ------
    ValueError
        Naming ``pattern_prior``, ``unseen``, ``components_per_pattern``, ``batch_shape`` (not
        ``()`` or ``(B,)``) or a TP-GMM hyperparameter.
    """

    _free_shape_keys = ("patterns", "pattern_log_weights", "pattern_counts")
    _structural_params = ("n_components", "n_frames", "n_features", "local_features", "batch_shape")
    _warm_start = False
    _em_desc = "pattern TP-GMM EM"

    def __init__(self, n_components: int, n_frames: int, n_features: int, local_features: int | None = None,
                 pattern_prior: float = 1.0, unseen: str = "superset",
                 components_per_pattern: Mapping[tuple, int] | None = None, e_step: str = "thesis",
                 init: str = "kbins", max_iter: int = MAX_ITER, tol: float = 1e-6, reg_covar: float = 1e-6,
                 n_init: int = 1, n_iter_no_change: int = N_ITER_NO_CHANGE, keep: str = "best", random_state=None,
                 progress: bool = False, batch_shape: Sequence[int] = (), dtype: torch.dtype | None = None,
                 device=None):
        nn.Module.__init__(self)  # the parent TPGMM.__init__ would configure with its own arguments
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)  # batch_shape () or (B,)
        params["pattern_prior"] = check_float(params["pattern_prior"], "pattern_prior", minimum=0.0)
        params["unseen"] = check_choice(params["unseen"], "unseen", UNSEEN_RULES)
        given = params["components_per_pattern"]
        if given is not None:
            try:
                given = {tuple(int(j) for j in k): int(v) for k, v in dict(given).items()}
            except (TypeError, ValueError):
                raise ValueError("components_per_pattern: expected a mapping (observed frame indices) -> "
                                 f"components, got {params['components_per_pattern']!r}") from None
            params["components_per_pattern"] = given
        return params

    def _build(self, dtype, device) -> None:
        super()._build(dtype, device)
        kw = dict(dtype=dtype, device=device)
        self.register_buffer("patterns", torch.zeros(0, self.n_frames, dtype=torch.bool, device=device))
        b = self.batch_shape
        self.register_buffer("pattern_log_weights", torch.zeros(*b, 0, self.n_components, **kw))
        self.register_buffer("pattern_counts", torch.zeros(*b, 0, **kw))

    # ------------------------------------------------------------------ the gate
    def _gate(self, counts: Tensor, log_w: Tensor, n_s: Tensor) -> Tensor:
        """(P3): counts (*b, K, S) ``n_{i,s}``, pooled log weights (*b, K), N_s (*b, S) -> log pi_{i|s}
        (*b, S, K)."""
        a = self.pattern_prior
        num = counts.transpose(-1, -2) + a * log_w.exp().unsqueeze(-2)  # (*b, S, K)
        return (num.clamp_min(torch.finfo(num.dtype).tiny).log() - (n_s + a).log().unsqueeze(-1))

    def mixing_log_weights(self, mask: Tensor) -> Tensor:
        """``log pi_{i|s}`` of the pattern of each row of ``mask`` (seen patterns: the gate (P3);
        unseen: the ``unseen`` rule of the module docstring).

        Parameters
        ----------
        mask : Tensor (*b, ..., P) of bool
            With the model's leading ``batch_shape`` ``*b`` (member b's rows read member b's gate).

        Returns
        -------
        Tensor (*b, ..., K)

        Raises
        ------
        ValueError
            Naming ``mask`` when a batch's mask does not lead with ``batch_shape``.
        """
        self._check_fitted("mixing_log_weights")
        P, K, b = self.n_frames, self.n_components, tuple(self.batch_shape)
        mask = torch.as_tensor(mask, dtype=torch.bool, device=self.means.device)
        if b and (mask.dim() < len(b) + 1 or tuple(mask.shape[:len(b)]) != b):
            raise ValueError(f"mask: a batch of {b} models takes (*{b}, ..., P), got {tuple(mask.shape)}")
        flat = mask.reshape(*b, -1, P)  # (*b, E, P)
        pooled = self.log_weights.unsqueeze(-2).expand(*b, flat.shape[-2], K)
        if self.patterns.shape[0] == 0:
            return pooled.reshape(*mask.shape[:-1], K)
        pats = self.patterns  # (S, P): shared by a batch's members
        exact = (flat.unsqueeze(-2) == pats).all(-1)  # (*b, E, S)
        gate = self.pattern_log_weights  # (*b, S, K)
        if self.unseen == "superset":
            sup = (~flat.unsqueeze(-2) | pats).all(-1)  # observed subset of s: (*b, E, S)
            size = pats.sum(-1).to(self.dtype)  # (S,)
            big = torch.full_like(size, math.inf)
            smallest = torch.where(sup, size, big).amin(-1, keepdim=True)  # (*b, E, 1)
            pick = exact | (~exact.any(-1, keepdim=True) & sup & (torch.where(sup, size, big) == smallest))
        else:
            pick = exact
        logc = torch.where(pick, self.pattern_counts.log().unsqueeze(-2), torch.full_like(pick, -math.inf, dtype=self.dtype))
        mixed = G.logsumexp(logc.unsqueeze(-1) + gate.unsqueeze(-3), -2) - G.logsumexp(logc, -1).unsqueeze(-1)
        out = torch.where(pick.any(-1, keepdim=True), mixed, pooled)
        return out.reshape(*mask.shape[:-1], K)

    def pattern_given_component(self) -> Tensor:
        """``rho_{i,s} = p(s | i) = pi_{i|s} N_s / sum_t pi_{i|t} N_t`` over the demonstrated patterns.

        Returns
        -------
        Tensor (*b, K, S)
        """
        self._check_fitted("pattern_given_component")
        joint = self.pattern_log_weights + self.pattern_counts.log().unsqueeze(-1)  # (*b, S, K): log N_s pi_{i|s}
        return torch.softmax(joint, -2).transpose(-1, -2)

    @property
    def n_parameters(self) -> int:
        """TP-GMM's count with the ``K - 1`` priors replaced by ``S (K - 1)`` gated priors."""
        S = max(1, self.patterns.shape[0])
        return super().n_parameters + (S - 1) * (self.n_components - 1)

    # ------------------------------------------------------------------ likelihoods and products
    def _batch_component_log_prob(self, bo) -> Tensor:
        """(P1) of a batch's members: the product densities of :func:`~torch_tpgmm.mixtures.tpgmm_batch.component_log_prob`
        with each datapoint's gated weights: bo (B skills, N datapoints) -> (B, K, N)."""
        zeros = self.logits.new_zeros(self.logits.shape)
        lp = tpgmm_batch.component_log_prob(self, bo, "thesis", (zeros, self.means, self.scale_tril))
        return lp + self.mixing_log_weights(bo.mask_f[..., 0].transpose(1, 2) > 0).transpose(-1, -2)

    def _component_log_prob(self, obs, e_step: str, params=None) -> Tensor:
        if params is not None:
            return super()._component_log_prob(obs, e_step, params)
        zeros = self.logits.new_zeros(self.n_components)
        lp = super()._component_log_prob(obs, e_step, (zeros, self.means, self.scale_tril))
        return lp + self.mixing_log_weights(obs.mask)

    def product_parameters(self, frames: Frames) -> tuple[Tensor, Tensor, Tensor]:
        """As :meth:`TPGMM.product_parameters` (3.1)-(3.3), with the gated weights of each entry.

        Parameters
        ----------
        frames : Frames
            Leading dims (*T).

        Returns
        -------
        weights : Tensor (*T, K)
        means : Tensor (*T, K, D)
        covariances : Tensor (*T, K, D, D)
        """
        self._single("product_parameters")
        _, mean, cov = super().product_parameters(frames)
        return self.mixing_log_weights(frames.mask).exp(), mean, cov

    def _regress(self, x_in, frames, input_dims, output_dims, covariance, return_weights):
        """TP-GMR (3.8)-(3.9) with the gated weights: the steps are grouped by pattern, each group
        regressed with its weights (:func:`torch_tpgmm.mixtures.tpgmr.regress`). One model only."""
        self._single("regress")
        x_in, frames, i, o = self._regress_arguments(x_in, frames, input_dims, output_dims, covariance)
        T = frames.batch_shape
        if len(T) == 0 or x_in.dim() != 2 or T[0] != x_in.shape[0]:
            if len(T) > 0 and not bool((frames.mask == frames.mask.reshape(-1, frames.n_frames)[0]).all()):
                raise ValueError("frames: with several observation patterns, give frames (T,) and x_in (T, Di)")
            lw = self.mixing_log_weights(frames.mask.reshape(-1, frames.n_frames)[0])
            return tpgmr.regress(_GatedView(self, lw), x_in, frames, o, i, covariance, return_weights, None)
        pats, inverse = torch.unique(frames.mask, dim=0, return_inverse=True)
        lws = self.mixing_log_weights(pats)  # (U, K)
        outs, order = [], []
        for u in range(pats.shape[0]):
            idx = torch.nonzero(inverse == u).flatten()
            outs.append(tpgmr.regress(_GatedView(self, lws[u]), x_in[idx], frames[idx], o, i, covariance,
                                      return_weights, None))
            order.append(idx)
        back = torch.argsort(torch.cat(order))
        return tuple(torch.cat([out[k] for out in outs])[back] for k in range(len(outs[0])))

    # ------------------------------------------------------------------ EM
    def fit(self, X: Tensor, frames: Frames, *, lengths: Sequence[int] | None = None) -> "PatternTPGMM":
        """EM of (P1)-(P3) (module docstring) under the template of :class:`TPGMM` (records as
        :meth:`TPGMM.fit`). ``"kbins"`` starts each demonstrated pattern with its
        ``components_per_pattern``; ``"kmeans"`` / ``"random"``: as TP-GMM (shared).

        Parameters
        ----------
        X : Tensor (N, D)
        frames : Frames
            Leading dims (), (N,) or (M,) with ``lengths``.
        lengths : sequence of int, optional

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``X``, ``frames``, ``lengths``, ``components_per_pattern`` (not matching the
            demonstrated patterns) or ``n_components`` (fewer than the patterns, with k-bins).
        """
        if self.batch_shape:
            return self._fit_batch(X, frames, lengths, False)
        X = check_data(X, self.n_features, name="X", min_points=self.n_components)
        frames = self._check_frames(frames, dtype=X.dtype)
        if lengths is not None:
            lengths = check_lengths(lengths, X.shape[0])
        obs = self._em_observations(X, frames, lengths)
        pats, pattern = torch.unique(obs.mask, dim=0, return_inverse=True)  # (S, P), (N,)
        allocation = self._allocation(pats, pattern, self.components_per_pattern) if self.init == "kbins" else None
        return self._fit_em((obs, lengths, frames, pats, pattern, allocation), X)

    def _fit_batch(self, X, frames, lengths, distributed) -> "PatternTPGMM":
        """``fit`` of a batch (``batch_shape=(B,)``): X (B, N, D), frames with leading dims (B,),
        (B, M) or (B, N) (:func:`~torch_tpgmm.mixtures.tpgmm_batch.prepare`); the members must show
        the same set of observation patterns (else ``ValueError`` naming ``frames``)."""
        X = check_data(X, self.n_features, self.batch_shape, name="X", min_points=self.n_components)
        frames = self._check_frames(frames, dtype=X.dtype)
        if lengths is not None:
            lengths = check_lengths(lengths, X.shape[-2])
        bo = tpgmm_batch.prepare(self, X, frames, lengths=lengths)
        mask = bo.mask_f[..., 0].transpose(1, 2) > 0  # (B, N, P)
        pats, pattern = torch.unique(mask.reshape(-1, self.n_frames), dim=0, return_inverse=True)
        pattern = pattern.view(mask.shape[:2])  # (B, N) index into the union of the members' patterns
        S = pats.shape[0]
        shown = torch.nn.functional.one_hot(pattern, S).sum(1) > 0  # (B, S)
        if not bool(shown.all()):
            keys = [tuple(int(j) for j in torch.nonzero(p).flatten()) for p in pats]
            sets = [[keys[s] for s in range(S) if bool(shown[b, s])] for b in range(X.shape[0])]
            raise ValueError("frames: the members of a PatternTPGMM batch must show the same set of observation "
                             f"patterns (observed frame indices), got {sets}; fit those members separately")
        allocation = None
        if self.init == "kbins":  # per member: the default allocation follows each member's N_s
            allocation = [self._allocation(pats, pattern[b], self.components_per_pattern) for b in range(X.shape[0])]
        return self._fit_em((bo, lengths, frames, pats, pattern, allocation), X, steps=_PatternBatchedSteps(self))

    def _em_prepare(self, data):
        obs, lengths, frames, pats, pattern, allocation = data
        X = obs.X
        onehot = torch.nn.functional.one_hot(pattern, pats.shape[0]).to(X.dtype)  # (N, S)
        return dict(obs=obs, lengths=lengths, frames=frames, pats=pats, pattern=pattern, allocation=allocation,
                    shift=obs.shift.transpose(0, 1), onehot=onehot, n_s=onehot.sum(0),
                    zeros=X.new_zeros(self.n_components))

    def _em_initial(self, st, generator):
        if self.init == "kbins":
            R = pattern_kbins(st["pattern"], st["allocation"], lengths=st["lengths"]).to(st["obs"].X.dtype)
        else:
            R = self._initial_responsibilities(st["obs"], st["lengths"], generator)
        log_w, mu, L = self._m_step(st["obs"], R.t(), self.reg_covar)
        return self._gate(R.t() @ st["onehot"], log_w, st["n_s"]), mu, L

    def _em_e_step(self, st, params):  # (P2)
        gate, mu, L = params
        lp = self._component_log_prob_t(st["obs"], self.e_step, (st["zeros"], mu, L), check=False, centred=True)
        lp = lp + gate.t()[:, st["pattern"]]  # (K, N)
        e, tot, top = G.shifted_exp(lp, 0)
        return (tot.log() + top).mean(), (e, tot)

    def _em_m_step(self, st, stats):  # (4.5)-(4.6) and (P3)
        e, tot = stats
        resp = e.div_(tot)
        log_w, mu, L = self._m_step(st["obs"], resp, self.reg_covar)
        return self._gate(resp @ st["onehot"], log_w, st["n_s"]), mu, L

    def _em_diagnose(self, st, params) -> None:
        if self.e_step == "thesis" and st["obs"].Bz is not None:
            self._component_log_prob_t(st["obs"], self.e_step, (st["zeros"], params[1], params[2]), centred=True)

    def _em_store(self, st, params) -> None:
        gate, mu, L = params
        n_s, N = st["n_s"], st["obs"].X.shape[0]
        pooled = G.logsumexp(gate + n_s.log().unsqueeze(-1), 0) - math.log(N)  # log sum_s N_s pi_{i|s} / N
        self.set_parameters(pooled, mu + st["shift"], L)
        for name, value in (("patterns", st["pats"]), ("pattern_log_weights", gate), ("pattern_counts", n_s)):
            self._resize(name, value)
            getattr(self, name).copy_(value)
        self._remember_frames(st["frames"])

    def _allocation(self, pats: Tensor, pattern: Tensor, given) -> list[int]:
        """Components per demonstrated pattern (the constructor's ``components_per_pattern``, checked
        against the demonstrated patterns)."""
        S, K = pats.shape[0], self.n_components
        keys = [tuple(int(j) for j in torch.nonzero(p).flatten()) for p in pats]
        if given is not None:
            unknown = [k for k in given if k not in keys]
            if unknown or sorted(given) != sorted(keys) or sum(given.values()) != K or min(given.values()) < 1:
                raise ValueError(f"components_per_pattern: expected >= 1 component for each demonstrated pattern "
                                 f"{keys}, summing to n_components={K}; got {given}")
            return [given[k] for k in keys]
        if K < S:
            raise ValueError(f"n_components: {K} components for {S} demonstrated observation patterns; "
                             "need at least one per pattern (or init='kmeans')")
        n = torch.bincount(pattern, minlength=S).double()
        share = n / n.sum() * (K - S)  # one each, the rest by largest remainder
        base = share.floor().long()
        rest = K - S - int(base.sum())
        order = torch.argsort(share - base, descending=True)
        base[order[:rest]] += 1
        return (base + 1).tolist()


class _PatternBatchedSteps(tpgmm_batch.BatchedSteps):
    """The EM steps (P2)-(P3) of a batch of PatternTPGMMs (``batch_shape == (B,)``) on the batched
    TP-GMM pieces of :mod:`torch_tpgmm.mixtures.tpgmm_batch`; ``data = (BatchedObservations,
    lengths, frames, patterns (S, P), pattern (B, N), allocation)``. Parameters
    ``(gate (B, S, K), centred local means (B, P, K, Dj), scale_tril (B, P, K, Dj, Dj))``."""

    def _em_prepare(self, data):
        bo, lengths, frames, pats, pattern, allocation = data
        m = self.model
        onehot = torch.nn.functional.one_hot(pattern, pats.shape[0]).to(bo.X.dtype)  # (B, N, S)
        B, N = pattern.shape
        return dict(bo=bo, gens=initialisers.member_generators(m.random_state, B), lengths=lengths, pats=pats,
                    pattern_k=pattern.unsqueeze(1).expand(B, m.n_components, N), pattern=pattern,
                    allocation=allocation, onehot=onehot, n_s=onehot.sum(1), zeros=bo.X.new_zeros(B, m.n_components))

    def _em_initial(self, st, generator):
        bo, gens, m = st["bo"], st["gens"], self.model
        R = []
        for b in range(bo.X.shape[0]):  # the initialiser per member (once per run)
            if m.init == "kbins":
                R.append(pattern_kbins(st["pattern"][b], st["allocation"][b], lengths=st["lengths"]).to(bo.X.dtype))
            else:
                R.append(m._initial_responsibilities(tpgmm_batch._SkillView(bo, b), st["lengths"],
                                                     gens[b] if gens else generator))
        resp = torch.stack(R).transpose(-1, -2)  # (B, K, N)
        log_w, mu, L = tpgmm_batch.m_step(m, bo, resp, m.reg_covar)
        return m._gate(resp @ st["onehot"], log_w, st["n_s"]), mu, L

    def _em_e_step(self, st, params):  # (P2) of every member
        gate, mu, L = params
        bo = st["bo"]
        lp = tpgmm_batch.component_log_prob(self.model, bo, self.model.e_step, (st["zeros"], mu + bo.shift, L))
        lp = lp + torch.gather(gate.transpose(-1, -2), -1, st["pattern_k"])  # (B, K, N)
        top = lp.amax(-2, keepdim=True)
        e = (lp - top).clamp_min_(G._EXP_FLOOR).exp_()
        tot = e.sum(-2, keepdim=True)
        return (tot.log() + top).mean((-2, -1)), (e, tot)

    def _em_m_step(self, st, stats):  # (4.5)-(4.6) and (P3) of every member
        e, tot = stats
        resp = e.div_(tot)
        log_w, mu, L = tpgmm_batch.m_step(self.model, st["bo"], resp, self.model.reg_covar)
        return self.model._gate(resp @ st["onehot"], log_w, st["n_s"]), mu, L

    def _em_store(self, st, params) -> None:
        gate, mu, L = params
        m, n_s, N = self.model, st["n_s"], st["bo"].X.shape[-2]
        pooled = G.logsumexp(gate + n_s.log().unsqueeze(-1), -2) - math.log(N)  # (B, K)
        super()._em_store((st["bo"],), (pooled, mu, L))
        for name, value in (("patterns", st["pats"]), ("pattern_log_weights", gate), ("pattern_counts", n_s)):
            m._resize(name, value)
            getattr(m, name).copy_(value)
