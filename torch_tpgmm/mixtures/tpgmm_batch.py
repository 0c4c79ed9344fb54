"""A batch of independent TP-GMMs (many skills at once): the EM steps and TP-GMR over a leading skill dim.

``TPGMM(K, P, D, batch_shape=(B,))`` holds B independent task-parameterized mixtures (same K, P,
D, Dj; priors ``(B, K)``, local centres ``(B, P, K, Dj)``, local Cholesky factors
``(B, P, K, Dj, Dj)``). ``fit(X (B, N, D), frames, lengths=...)`` fits all of them in one call
of the shared EM driver (:func:`torch_tpgmm.mixtures.em.fit_em` with ``batch_shape=(B,)``): every
E- and M-step is one batched tensor computation over the skills, and each skill stops on its own
(its parameters are frozen once it has converged), so skill ``b`` equals the fit of ``X[b]``,
``frames[b]`` alone.

The math is the single model's (:mod:`torch_tpgmm.mixtures.tpgmm`), with a leading skill dim:

- E-step (3.4)/(4.4) ("thesis"): ``log pi_i + log N(x_n | mu_{n,i}, Sigma_{n,i})`` of the product
  (3.1)-(3.3)/(4.1)-(4.3) from the local Mahalanobis distances and, per frame set and component,
  ``log|Lambda|`` and ``c`` of the augmented product precision (one batched GEMM of the frames'
  :func:`~torch_tpgmm.core.linalg.product_features` with the components'
  :func:`~torch_tpgmm.core.linalg.product_weights`); "tensor": ``sum_j log N(z_{n,j} | Z^mu, Z^Sigma)``.
- M-step (3.5)-(3.6)/(4.5)-(4.6): per frame, the responsibilities' moments over ``W_j`` only.
- TP-GMR (3.8)-(3.9): the product per step and skill, then GMR (2.29)-(2.31) per skill.

Data layout: the skills share N, the demonstrations' ``lengths`` and the frames' layout
(frames with leading dims ``(B,)`` fixed per skill, ``(B, M)`` per demonstration, or ``(B, N)``
per datapoint); their values (data, frames, masks) are each skill's own.

Not batched: the thesis E-step with frames per datapoint runs the single model's per-datapoint
factorisation (:func:`~torch_tpgmm.core.linalg.thesis_log_prob_soa`), which the batch replaces by
the grouped product with one group per datapoint (the same model, other rounding: the batch then
equals separate fits to rounding-level differences, not bit for bit); ``refine``,
``refine_reproduction``, ``infer_frames``, ``frame_importance``, missing-frame strategies other
than ``"observed"``, distributed and streaming fits take one model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..core import gaussian as G
from ..core.linalg import cholesky_unit_corner, logdet_and_residual, product_features, product_weights
from .frames import Frames
from .gmm import em_m_step
from .gmr import conditional_mixture
from . import initialisation as initialisers, missing_frames

__all__ = ["BatchedObservations", "BatchedSteps", "skill_frames", "prepare", "component_log_prob", "m_step",
           "product_parameters", "regress"]


@dataclass
class BatchedObservations:
    """The data of a batched EM fit, prepared once (B skills, N datapoints each, G frame sets).

    Z (B, P, N, Dj) local projections (zero where unobserved); mask_f (B, P, N, 1) float;
    group (N,) long, the frame set of each datapoint (shared by the skills); features
    (B, G (D+1)^2, F) the frames' product features; shift (B, P, 1, Dj) per-frame mean of the
    observed projections (EM works with centred local means); centred (B, P, N, Dj), moments
    (B, P, N, Dj^2) (float64 only); weight_mask (B, P, 1, N) float or None (every frame observed
    everywhere in every skill); float64 only: the first and packed second moments of each skill
    in its single model's layout, ``stats_full (Bu, N, P S)`` for the skills ``full_skills`` (Bu,)
    that observe every frame everywhere and ``stats_masked (Bm, P, N, S)`` for the others
    ``masked_skills`` (``S = Dj + Dj (Dj+1)/2``), so each skill's M-step runs its single fit's
    arithmetic; sym_index (Dj^2,).
    """

    X: Tensor
    Z: Tensor
    mask_f: Tensor
    group: Tensor
    features: Tensor
    shift: Tensor
    centred: Tensor
    moments: Tensor | None
    weight_mask: Tensor | None
    stats_full: Tensor | None
    stats_masked: Tensor | None
    full_skills: Tensor
    masked_skills: Tensor
    sym_index: Tensor | None
    frames: list
    lengths: list | None


def skill_frames(frames: Frames, B: int, N: int, *, lengths) -> list:
    """The frames of each skill: ``frames`` with leading dims (B,), (B, M) or (B, N) -> B ``Frames``
    of leading dims (), (M,) or (N,). Raises ``ValueError`` naming ``frames`` otherwise."""
    fb = tuple(frames.batch_shape)
    if not fb or fb[0] != B or len(fb) > 2:
        raise ValueError(f"frames: a batch of {B} TP-GMMs takes frames with leading dims ({B},), ({B}, M) "
                         f"or ({B}, N), got {fb}")
    if len(fb) == 2 and fb[1] != N and (lengths is None or fb[1] != len(lengths)):
        raise ValueError(f"frames: second leading dim {fb[1]} matches neither N={N} nor the "
                         f"{len(lengths) if lengths is not None else 'unknown'} demonstrations in lengths")
    return [frames[b] for b in range(B)]


def prepare(model, X: Tensor, frames: Frames, *, lengths) -> BatchedObservations:
    """Project every skill's data once (the single model's preparation per skill, at the start of
    the fit only) and stack it: X (B, N, D) -> :class:`BatchedObservations`. Raises ``ValueError``
    as the single model's fit does (a frame never observed in a skill names the skill)."""
    B, N = X.shape[0], X.shape[1]
    per_skill = skill_frames(frames, B, N, lengths=lengths)
    obs = []
    for b in range(B):
        try:
            obs.append(model._em_observations(X[b], per_skill[b], lengths))
        except ValueError as e:
            raise ValueError(f"{e} (skill {b})") from None
    st = lambda name: torch.stack([getattr(o, name) for o in obs])  # noqa: E731
    Z = st("Z").transpose(1, 2).contiguous()  # (B, P, N, Dj)
    mask_f = st("mask_f").transpose(1, 2).unsqueeze(-1)  # (B, P, N, 1)
    features = torch.stack([product_features(o.A_inv, o.b_local, o.group_mask) for o in obs])
    features = features.reshape(B, -1, features.shape[-1])  # (B, G (D+1)^2, F)
    masked = any(o.weight_mask is not None for o in obs)
    weight_mask = torch.stack([o.weight_mask if o.weight_mask is not None else o.mask_f.t().unsqueeze(1)
                               for o in obs]) if masked else None
    is_masked = [o.weight_mask is not None for o in obs]
    full = [b for b in range(B) if not is_masked[b]]
    part = [b for b in range(B) if is_masked[b]]
    stats_full = stats_masked = None
    if obs[0].stats is not None:
        stats_full = torch.stack([obs[b].stats for b in full]) if full else None  # (Bu, N, P S)
        stats_masked = torch.stack([obs[b].stats for b in part]) if part else None  # (Bm, P, N, S)
    return BatchedObservations(
        X=X, Z=Z, mask_f=mask_f, group=obs[0].group, features=features, shift=st("shift").transpose(1, 2),
        centred=st("centred"), moments=st("moments") if obs[0].moments is not None else None,
        weight_mask=weight_mask, stats_full=stats_full, stats_masked=stats_masked,
        full_skills=torch.tensor(full, dtype=torch.long, device=X.device),
        masked_skills=torch.tensor(part, dtype=torch.long, device=X.device), sym_index=obs[0].sym_index, frames=per_skill, lengths=lengths)


def component_log_prob(model, bo: BatchedObservations, e_step: str, params) -> Tensor:
    """``log pi_i + log p(x_n | i)`` of every skill under the E-step ``e_step`` ((3.4)/(4.4) or
    the tensor one): params = (log_w (B, K), means (B, P, K, Dj), L (B, P, K, Dj, Dj)) with the
    *local* centres -> (B, K, N)."""
    log_w, means, L = params
    maha = G.component_mahalanobis(bo.Z, means, L)  # (B, P, N, K)
    if e_step == "tensor":
        Dj = L.shape[-1]
        lp = -0.5 * (maha + Dj * G.LOG_2PI) - G.half_log_det(L).unsqueeze(-2)  # (B, P, N, K)
        return (log_w.unsqueeze(-2) + (lp * bo.mask_f).sum(1)).transpose(-1, -2)
    B, D, K = bo.X.shape[0], model.n_features, means.shape[-2]
    lam = bo.features @ product_weights(means, L)  # (B, G (D+1)^2, K): every product of every skill
    G_ = lam.shape[1] // (D + 1) ** 2
    soa = lam.view(B, G_, D + 1, D + 1, K).permute(2, 3, 0, 1, 4).reshape(D + 1, D + 1, B * G_ * K)
    half_logdet_lam, c = (t.view(B, G_, K) for t in logdet_and_residual(soa))
    quad = (maha * bo.mask_f).sum(1) - c[:, bo.group]  # (B, N, K)
    lp = log_w.unsqueeze(-2) - 0.5 * (D * G.LOG_2PI + quad) + half_logdet_lam[:, bo.group]
    return lp.transpose(-1, -2)


def m_step(model, bo: BatchedObservations, resp: Tensor, reg_covar: float):
    """(3.5)-(3.6)/(4.5)-(4.6) per skill: resp (B, K, N) -> log_weights (B, K), *centred* local
    means (B, P, K, Dj) (add ``bo.shift``), scale_tril (B, P, K, Dj, Dj). The single model's
    arithmetic (:meth:`TPGMM._m_step`): one-pass moments while the cancellation bound allows and
    the factorisation succeeds, per skill, else the two-pass :func:`~torch_tpgmm.mixtures.gmm.em_m_step`."""
    N = resp.shape[-1]
    eps = torch.finfo(resp.dtype).eps
    P = model.n_frames

    def frame_weights():  # (B, P, K, N): responsibilities restricted to W_j
        r = resp.unsqueeze(1)
        return r * bo.weight_mask if bo.weight_mask is not None else r.expand(-1, P, -1, -1)

    log_w = (resp.sum(-1) + 10 * eps).log() - math.log(N)  # (B, K)
    if bo.stats_full is None and bo.stats_masked is None:  # float32: two-pass covariances
        _, mu, L = em_m_step(bo.centred, frame_weights(), reg_covar, "full", bo.moments, component_major=True)
        return log_w, mu, L
    B, K, Dj = resp.shape[0], resp.shape[1], bo.centred.shape[-1]
    S_ = Dj + Dj * (Dj + 1) // 2
    Sn = resp.new_empty(B, P, K, S_)
    if bo.stats_masked is not None:  # skills with unseen frames: moments over W_j
        im = bo.masked_skills
        w = resp[im].unsqueeze(1) * bo.weight_mask[im]  # (Bm, P, K, N)
        nk = w.sum(-1) + 10 * eps  # (Bm, P, K)
        Sn[im] = (w @ bo.stats_masked) / nk.unsqueeze(-1)
    if bo.stats_full is not None:  # the others: responsibilities normalised before the product
        iu = bo.full_skills
        r = resp[iu]
        nk1 = r.sum(-1, keepdim=True) + 10 * eps  # (Bu, K, 1)
        Sn[iu] = ((r / nk1) @ bo.stats_full).view(len(iu), K, P, -1).transpose(1, 2)
    mu = Sn[..., :Dj]
    S2 = Sn[..., Dj:].index_select(-1, bo.sym_index).view(B, P, K, Dj, Dj)
    cov = S2 - mu.unsqueeze(-1) * mu.unsqueeze(-2)
    var = cov.diagonal(dim1=-2, dim2=-1)
    scale = S2.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True)
    ok = (var * (1e-10 / (16 * Dj * eps)) > scale).flatten(1)  # (B, P K Dj): em_m_step's bound
    cov.diagonal(dim1=-2, dim2=-1).add_(reg_covar)
    L, info = torch.linalg.cholesky_ex(cov)
    good = torch.cat([ok, info.flatten(1) == 0], -1).all(-1)  # (B,)
    if not bool(good.all()):  # rare: those skills take the two-pass reference path
        _, mu2, L2 = em_m_step(bo.centred, frame_weights(), reg_covar, "full", bo.moments, component_major=True)
        g = good.view(B, 1, 1, 1)
        mu, L = torch.where(g, mu, mu2), torch.where(g.unsqueeze(-1), L, L2)
    return log_w, mu, L


class BatchedSteps:
    """The EM steps of :class:`~torch_tpgmm.mixtures.base.BaseMixture`'s template for a batch of
    TP-GMMs (``model.batch_shape == (B,)``); ``data = (BatchedObservations, lengths, frames)``."""

    def __init__(self, model):
        self.model = model

    def _em_prepare(self, data):
        bo = data[0]
        m = self.model
        # an int random_state: each skill draws from its own generator seeded with it (as B separate fits)
        return bo, initialisers.member_generators(m.random_state, bo.X.shape[0])

    def _em_initial(self, state, generator):
        bo, gens = state
        m = self.model
        R = []
        for b in range(bo.X.shape[0]):  # the initialiser per skill (once per run; k-bins is the same for all)
            o = _SkillView(bo, b)
            R.append(m._initial_responsibilities(o, bo.lengths, gens[b] if gens else generator))
        return m_step(m, bo, torch.stack(R).transpose(-1, -2), m.reg_covar)

    def _em_current(self, state):
        bo = state[0]
        m = self.model
        kw = dict(dtype=bo.X.dtype, device=bo.X.device)
        return m.log_weights.detach().to(**kw), m.means.detach().to(**kw) - bo.shift, m.scale_tril.detach().to(**kw)

    def _em_e_step(self, state, params):
        bo = state[0]
        lw, mu, L = params
        lp = component_log_prob(self.model, bo, self.model.e_step, (lw, mu + bo.shift, L))  # (B, K, N)
        e, tot, top = G.shifted_exp(lp, -2)
        return (tot.log() + top).mean((-2, -1)), (e, tot)

    def _em_m_step(self, state, stats):
        e, tot = stats
        return m_step(self.model, state[0], e.div_(tot), self.model.reg_covar)

    def _em_diagnose(self, state, params) -> None:
        return None

    def _em_store(self, state, params) -> None:
        bo = state[0]
        lw, mu, L = params
        m = self.model
        m.set_parameters(lw, mu + bo.shift, L)
        with torch.no_grad():
            refs = [missing_frames.mean_frames(f) for f in bo.frames]
        m.reference_A, m.reference_b, m.reference_b_std, m.reference_count = (
            torch.stack([r[i] for r in refs]).detach().clone() for i in range(4))


class _SkillView:
    """What :meth:`TPGMM._initial_responsibilities` reads of one skill's observations (X, Z (N, P, Dj), mask (N, P))."""

    def __init__(self, bo: BatchedObservations, b: int):
        self.X = bo.X[b]
        self.Z = bo.Z[b].transpose(0, 1)
        self.mask = bo.mask_f[b, ..., 0].t() > 0


# ---------------------------------------------------------------------- TP-GMR of a batch of skills
def _flat_frames(frames: Frames, B: int) -> tuple[Frames, tuple]:
    """Query frames (), (T,), (B,) or (B, T) -> frames (B, G) flattened to (B G,) and the step shape
    ``(G,)`` (G = 1 for fixed frames)."""
    fb = tuple(frames.batch_shape)
    if fb == ():
        fr = frames.expand(B, 1)
    elif len(fb) == 1 and fb[0] == B:
        fr = Frames(frames.A.unsqueeze(1), frames.b.unsqueeze(1), frames.mask.unsqueeze(1), validate=False)
    elif len(fb) == 1:
        fr = frames.expand(B, fb[0])
    elif len(fb) == 2 and fb[0] in (1, B):
        fr = frames.expand(B, fb[1])
    else:
        raise ValueError(f"frames: a batch of {B} TP-GMMs takes query frames with leading dims (), (T,), "
                         f"({B},) or ({B}, T), got {fb}")
    G_ = fr.batch_shape[1]
    flat = Frames(fr.A.reshape(B * G_, *fr.A.shape[-3:]), fr.b.reshape(B * G_, *fr.b.shape[-2:]),
                  fr.mask.reshape(B * G_, fr.n_frames), validate=False)
    return flat, G_


def product_parameters(model, frames: Frames) -> tuple[Tensor, Tensor, Tensor]:
    """The product (3.1)-(3.3)/(4.1)-(4.3) of every skill at every query step, differentiable:
    frames (), (T,), (B,) or (B, T) -> weights (B, K), means (B, G, K, D), covariances (B, G, K, D, D)
    (G = T for moving frames, 1 for fixed frames). One batched GEMM of the frames' product
    features with the skills' component weights, then one batched Cholesky."""
    B = model.batch_shape[0]
    D = model.n_features
    flat, G_ = _flat_frames(frames, B)
    A_inv, b_local = flat.inverse_affine()
    F = product_features(A_inv, b_local, flat.mask)  # (B G, (D+1)^2, Fd)
    lam = F.reshape(B, G_ * (D + 1) ** 2, F.shape[-1]) @ product_weights(model.means, model.scale_tril)
    K = lam.shape[-1]
    lam = lam.view(B, G_, D + 1, D + 1, K).permute(0, 1, 4, 2, 3)
    L_aug = cholesky_unit_corner(lam)
    L = L_aug[..., :D, :D]
    w = -L_aug[..., D, :D]
    mean = torch.linalg.solve_triangular(L.transpose(-1, -2), w.unsqueeze(-1), upper=True).squeeze(-1)
    cov = G.symmetrize(torch.cholesky_inverse(L))
    return model.weights, mean, cov


def regress(model, x_in: Tensor, frames: Frames, output_index, input_index, covariance: str, return_weights: bool):
    """TP-GMR (3.8)-(3.9) of every skill: x_in (B, T, Di) (or (T, Di), shared), frames (), (T,), (B,)
    or (B, T) -> mean (B, T, Do), covariance (B, T, Do, Do) (and weights (B, T, K)): the product of
    each skill at each step, then GMR (2.29)-(2.31) of that step's mixture
    (:func:`~torch_tpgmm.mixtures.gmr.conditional_mixture`)."""
    B = model.batch_shape[0]
    if x_in.dim() == 2:
        x_in = x_in.expand(B, *x_in.shape)
    if x_in.dim() != 3 or x_in.shape[0] != B:
        raise ValueError(f"x_in: a batch of {B} TP-GMMs takes (B, T, Di) or (T, Di), got {tuple(x_in.shape)}")
    _, mean, cov = product_parameters(model, frames)  # (B, G, K, D)
    G_, T = mean.shape[1], x_in.shape[1]
    if G_ not in (1, T):
        raise ValueError(f"x_in: {T} steps, the frames {G_}")
    cm = conditional_mixture(None, mean, cov, input_index, output_index, log_weights=model.log_weights.unsqueeze(-2))
    return cm(x_in, covariance=covariance, return_weights=return_weights)
