"""Frames inferred from an observed movement: the inverse problem of TP-GMM (beyond the thesis, Ch. 6:
"the reverse problem of identifying task parameters b, A given a demonstration").

Given observed rows ``X (N, D)`` (a demonstration, or a watched execution) and a fitted model,
the pose of frames ``J = which`` (unknown or unobserved) is estimated by maximising the exact
product log-likelihood (3.1)-(3.4) / (4.1)-(4.4) of the rows,

    L(theta) = sum_n log sum_i pi_i N(x_n | mu_{n,i}(theta), Sigma_{n,i}(theta)),

one pose per group of rows (per demonstration when ``lengths`` are given, else one for all
rows). The pose of frame ``j`` is ``A_j = R(phi_j) A0_j`` and ``b_j``:

- ``b_j`` (its coordinates ``b_dims``) in closed form. For fixed ``A`` and responsibilities
  ``gamma_{n,i}``, the product's covariance does not depend on ``b``, and its mean is affine in
  the unknown origins: from (3.2)-(3.3), with ``Lambda_{k,i} = (A_k Z^Sigma_{i,k} A_k^T)^{-1}``,
  ``mu_{n,i} = c_{n,i} + sum_{k in J} Sigma_{n,i} Lambda_{k,i} b_k``. The expected complete-data
  log-likelihood ``Q(b) = -1/2 sum_{n,i} gamma_{n,i} |x_n - mu_{n,i}(b)|^2_{Sigma_{n,i}^{-1}}`` is
  therefore quadratic in ``b``; its gradient is ``sum gamma Lambda_k (x_n - mu_{n,i})`` (as
  ``(Sigma Lambda_k)^T Sigma^{-1} = Lambda_k``) and its maximiser solves the normal equations

      sum_{l in J} [ sum_{n,i} gamma_{n,i} Lambda_{k,i} Sigma_{n,i} Lambda_{l,i} ] delta_l
          = sum_{n,i} gamma_{n,i} Lambda_{k,i} (x_n - mu_{n,i}(b)),      k in J,

  one symmetric system of size ``|J| len(b_dims)`` per group (restricted to ``b_dims``), solved by
  Cholesky; ``b <- b + delta``. The origin is identifiable where that matrix is non-singular: the
  frames in ``J`` constrain the rows (a frame whose local Gaussians are broad everywhere
  carries no information on its origin; a tiny ridge then keeps ``b`` at its start).
- the rotation ``phi`` by Newton steps on the same ``Q`` (with ``b`` and ``gamma`` fixed): exact
  gradient and Hessian by autograd (a few parameters per group: one Hessian-vector product per
  parameter, for all groups at once), the Hessian shifted to be negative definite, steps capped
  at 0.5 rad and halved per group until ``Q`` does not decrease. ``rotation="planar"``: an
  angle about the plane of ``rotation_dims`` (two global coordinates; e.g. the yaw of the
  sweeping task's frames, ``(1, 2)`` of ``[t, x1, x2, x3, alpha]``); ``"3d"``: an axis-angle
  vector ``omega`` on three coordinates, ``R = exp([omega]_x)`` (``torch.linalg.matrix_exp``,
  smooth at 0). ``R`` is applied on the left, ``A_j = R A0_j``: it rotates the frame about its
  origin in global coordinates and keeps everything else of ``A0_j`` (the pass-through time /
  angle rows, scales, other blocks). ``b_angle_dim``: a coordinate of ``b`` that *is* the
  angle (the thesis's ``b = (0, p, alpha)`` with ``A = blockdiag(1, R(alpha), 1)``, 4.2.1): it
  moves with ``phi``.

The alternation E-step / ``b`` / ``phi`` is an expectation-conditional-maximisation (ECM)
algorithm: each conditional step does not decrease ``Q``, hence not the exact likelihood (a
generalised EM; ``history`` is non-decreasing up to rounding). It stops when the exact mean
log-likelihood per row of every group changes by less than ``tol`` between iterations, or
after ``max_iter`` iterations (``converged`` False). Initial pose: ``init`` if given, else the
frame's entry in ``frames`` where it is observed, else the demonstrations' mean frame kept by
the model (:func:`~torch_tpgmm.mixtures.missing_frames.mean_frames`), then the best, on the
exact likelihood, of a grid of candidate poses around it (``start_grid``: origins over +-2
standard deviations of the demonstrations' origins, angles over the circle), since the
likelihood has local maxima (a frame start far from its pose can lock on another part of the
movement).

The likelihood uses the model's mixing weights for the rows' observation pattern
(``model.mixing_log_weights``), so a pattern-gated model is handled too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from ..core import gaussian as G
from ..core.validation import check_data, check_lengths
from .frames import Frames, rotation_2d
from .initialisation import demo_index

__all__ = ["FrameInference", "infer_frames", "frame_log_likelihood", "impute_missing_demonstration_frames",
           "ROTATIONS"]

ROTATIONS = (None, "planar", "3d")
#: largest rotation step (rad) of one Newton iteration
MAX_ROTATION_STEP = 0.5


@dataclass
class FrameInference:
    """The result of :func:`infer_frames` (G groups of rows, J inferred frames).

    Attributes
    ----------
    A : Tensor (G, J, D, Dj)
        The estimated linear parts.
    b : Tensor (G, J, D)
        The estimated origins.
    rotation : Tensor (G, J, r)
        The rotation parameter applied to the start (r = 1 planar, 3 for "3d", 0 without rotation).
    angle : Tensor (G, J) or None
        Planar only: ``atan2(A[d2, d1], A[d1, d1])`` on ``rotation_dims = (d1, d2)``.
    log_likelihood : Tensor (G,)
        Exact mean log-likelihood per row at the estimate.
    history : Tensor (n_iter + 1, G)
        The same, at the start and after each iteration.
    n_iter : int
        Iterations run.
    converged : Tensor (G,) bool
    """

    A: Tensor
    b: Tensor
    rotation: Tensor
    angle: Tensor | None
    log_likelihood: Tensor
    history: Tensor
    n_iter: int
    converged: Tensor


def frame_log_likelihood(model, X: Tensor, frames: Frames, *, lengths: Sequence[int] | None = None) -> Tensor:
    """Exact log-density of each row under its product model, differentiable w.r.t. ``frames.A``,
    ``frames.b`` and the model's parameters.

    ``log p(x_n) = log sum_i pi_i(V_n) N(x_n | mu_{n,i}, Sigma_{n,i})`` with the product (4.1)-(4.3)
    of the frames observed at row ``n`` (``model.product_parameters``) and the mixing weights of its
    observation pattern (``model.mixing_log_weights``; the priors ``pi`` for a plain TP-GMM, where
    this equals ``model.log_prob``).

    Parameters
    ----------
    model : TPGMM
        Fitted (or a subclass).
    X : Tensor (N, D)
    frames : Frames
        Leading dims (), (N,) or (M,) with ``lengths``.
    lengths : sequence of int, optional

    Returns
    -------
    Tensor (N,)

    Raises
    ------
    ValueError
        Naming ``X``, ``frames`` or ``lengths``.
    """
    X = check_data(X, model.n_features, name="X", dtype=model.dtype, device=model.means.device)
    frames = model._check_frames(frames)
    row_index, _, _ = _layout(frames, X.shape[0], lengths)
    return G.logsumexp(_row_log_prob(model, X, frames, row_index), -1)


def _layout(frames: Frames, N: int, lengths) -> tuple[Tensor, Tensor, int]:
    """Rows -> frame entries and entries -> groups: row_index (N,), entry_group (F,), G."""
    fb = frames.batch_shape
    dev = frames.device
    if lengths is not None:
        lengths = check_lengths(lengths, N)
    if len(fb) == 0:
        return torch.zeros(N, dtype=torch.long, device=dev), torch.zeros(1, dtype=torch.long, device=dev), 1
    if len(fb) != 1:
        raise ValueError(f"frames: expected leading shape (), (N,) or (M,), got {tuple(fb)}")
    if fb[0] == N:
        rows = torch.arange(N, device=dev)
        if lengths is None:
            return rows, torch.zeros(N, dtype=torch.long, device=dev), 1
        return rows, demo_index(lengths, dev), len(lengths)
    if lengths is not None and fb[0] == len(lengths):
        return demo_index(lengths, dev), torch.arange(len(lengths), device=dev), len(lengths)
    raise ValueError(f"frames: leading dimension {fb[0]} matches neither N={N} rows nor the demonstrations in lengths")


class _Rows:
    """Rows grouped by the frame entry they belong to, padded: ``X_pad (F, n_max, D)``, so that the
    log-densities of all rows of an entry under its K product Gaussians are two matrix products
    (:func:`~torch_tpgmm.core.gaussian.component_log_prob`) instead of one solve per row."""

    def __init__(self, X: Tensor, row_index: Tensor, n_entries: int):
        N = X.shape[0]
        counts = torch.bincount(row_index, minlength=n_entries)
        self.n_max = max(1, int(counts.max()))
        order = torch.argsort(row_index, stable=True)
        start = torch.cumsum(counts, 0) - counts
        pos = torch.empty(N, dtype=torch.long, device=X.device)
        pos[order] = torch.arange(N, device=X.device) - start[row_index[order]]
        self.flat = row_index * self.n_max + pos  # (N,): where each row sits in the padded layout
        pad = torch.zeros(n_entries * self.n_max, dtype=torch.long, device=X.device)
        pad[self.flat] = torch.arange(N, device=X.device)
        self.valid = torch.zeros(n_entries * self.n_max, dtype=torch.bool, device=X.device)
        self.valid[self.flat] = True
        self.valid = self.valid.view(n_entries, self.n_max)
        self.X_pad = X[pad].view(n_entries, self.n_max, X.shape[1])

    def log_prob(self, model, fr: Frames, reps: int = 1) -> Tensor:
        """``log pi_i(V) + log N(x | mu_i, Sigma_i)`` for the padded rows of every entry of ``fr``
        (``reps`` copies of the entries, e.g. candidate poses): (reps F, n_max, K)."""
        _, mu, cov = model.product_parameters(fr)  # (F', K, D), (F', K, D, D)
        L = G.cholesky(cov, "product covariance")
        Xp = self.X_pad if reps == 1 else self.X_pad.repeat(reps, 1, 1)
        return G.component_log_prob(Xp, mu, L) + model.mixing_log_weights(fr.mask).unsqueeze(-2)

    def rows(self, lp_pad: Tensor) -> Tensor:
        """Padded values (F, n_max, ...) back to rows (N, ...)."""
        return lp_pad.reshape(-1, *lp_pad.shape[2:])[self.flat]


def _row_log_prob(model, X: Tensor, fr: Frames, row_index: Tensor) -> Tensor:
    """``log pi_i(V_n) + log N(x_n | mu_{n,i}, Sigma_{n,i})``: (N, K)."""
    fr_e = fr.expand(1) if not fr.batch_shape else fr
    rows = _Rows(X, row_index, fr_e.batch_shape[0])
    return rows.rows(rows.log_prob(model, fr_e))


def _embed_rotation(R: Tensor, dims: list[int], D: int) -> Tensor:
    """``R (..., r, r)`` placed into the identity (..., D, D) at rows / columns ``dims``."""
    out = torch.eye(D, dtype=R.dtype, device=R.device).expand(*R.shape[:-2], D, D).clone()
    idx = torch.as_tensor(dims, device=R.device)
    out[..., idx[:, None], idx[None, :]] = R
    return out


def _rotation(phi: Tensor, kind: str | None, dims: list[int], D: int) -> Tensor:
    """The rotation of parameter ``phi (..., r)`` embedded in (..., D, D)."""
    if kind is None:
        return torch.eye(D, dtype=phi.dtype, device=phi.device).expand(*phi.shape[:-1], D, D)
    if kind == "planar":
        return _embed_rotation(rotation_2d(phi[..., 0]), dims, D)
    w = phi
    z = torch.zeros_like(w[..., 0])
    skew = torch.stack([torch.stack([z, -w[..., 2], w[..., 1]], -1),
                        torch.stack([w[..., 2], z, -w[..., 0]], -1),
                        torch.stack([-w[..., 1], w[..., 0], z], -1)], -2)
    return _embed_rotation(torch.linalg.matrix_exp(skew), dims, D)


def _dedupe(fr: Frames, entry_group: Tensor, which: list[int]) -> tuple[Frames, Tensor, Tensor]:
    """Merge consecutive entries of one group whose other frames (not ``which``) are equal (e.g.
    static frames given per datapoint): -> frames (F',), entry -> merged entry (F,), merged
    entry -> group (F',)."""
    F = fr.batch_shape[0]
    if F == 1:
        return fr, torch.zeros(1, dtype=torch.long, device=fr.device), entry_group
    keep = [j for j in range(fr.n_frames) if j not in which]
    A, b, m = fr.safe_A()[:, keep], fr.safe_b()[:, keep], fr.mask[:, keep]
    same = ((A[1:] == A[:-1]).flatten(1).all(1) & (b[1:] == b[:-1]).flatten(1).all(1)
            & (m[1:] == m[:-1]).all(1) & (entry_group[1:] == entry_group[:-1]))
    new_id = torch.cat([same.new_zeros(1, dtype=torch.long), torch.cumsum((~same).long(), 0)])
    firsts = torch.cat([torch.zeros(1, dtype=torch.long, device=fr.device), torch.nonzero(~same).flatten() + 1])
    return fr[firsts], new_id, entry_group[firsts]


class _Problem:
    """One inference: rows, (merged) frame entries, groups, the unknown frames and their start.

    The ECM steps work on per-entry sufficient statistics of the responsibilities (rows of one
    entry share their product Gaussians): ``Gamma (F, K)``, the first and second moments of the
    rows about the entry's mean row, so their cost does not grow with the number of rows.
    """

    def __init__(self, model, X, frames, which, row_index, entry_group, n_groups, b_dims, rotation, rotation_dims,
                 b_angle_dim, A0, b0):
        self.model, self.X, self.frames, self.which = model, X, frames, which
        self.row_index, self.entry_group, self.G = row_index, entry_group, n_groups
        self.b_dims, self.rotation, self.rotation_dims, self.b_angle_dim = b_dims, rotation, rotation_dims, b_angle_dim
        self.A0, self.b0 = A0, b0  # (G, J, D, Dj), (G, J, D)
        self.D = model.n_features
        self.F = frames.batch_shape[0]
        self.row_group = entry_group[row_index]  # (N,)
        self.n_rows = torch.bincount(self.row_group, minlength=n_groups).to(X.dtype)  # (G,)
        self.jdx = torch.as_tensor(which, device=X.device)
        self.base_A = frames.safe_A()
        self.base_b = frames.safe_b()
        mask = frames.mask.clone()
        mask[:, self.jdx] = True
        self.mask = mask
        self.rows = _Rows(X, row_index, self.F)
        n_e = torch.bincount(row_index, minlength=self.F).to(X.dtype).clamp_min(1)
        self.x_bar = X.new_zeros(self.F, self.D).index_add(0, row_index, X) / n_e[:, None]  # (F, D)
        self.Xc = X - self.x_bar[row_index]

    def pose(self, phi: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
        """A (G, J, D, Dj) and the effective b (G, J, D) of rotation parameters phi (G, J, r), origins b."""
        A0 = self.A0 if phi.shape[0] == self.G else self.A0.repeat(phi.shape[0] // self.G, 1, 1, 1)
        A = _rotation(phi, self.rotation, self.rotation_dims, self.D) @ A0
        if self.b_angle_dim is not None:
            e = torch.zeros(self.D, dtype=b.dtype, device=b.device)
            e[self.b_angle_dim] = 1.0
            b = b + phi[..., :1] * e
        return A, b

    def frames_at(self, phi: Tensor, b: Tensor, entry_group: Tensor | None = None) -> Frames:
        eg = self.entry_group if entry_group is None else entry_group
        A_g, b_g = self.pose(phi, b)
        reps = eg.shape[0] // self.F
        A = self.base_A.repeat(reps, 1, 1, 1).index_copy(1, self.jdx, A_g[eg])
        bb = self.base_b.repeat(reps, 1, 1).index_copy(1, self.jdx, b_g[eg])
        return Frames(A, bb, self.mask.repeat(reps, 1), validate=False)

    def group_sum(self, per_row: Tensor, index: Tensor | None = None, n: int | None = None) -> Tensor:
        index = self.row_group if index is None else index
        return per_row.new_zeros(self.G if n is None else n, *per_row.shape[1:]).index_add(0, index, per_row)

    def e_step(self, phi, b):
        """Responsibilities (N, K) and the exact mean log-likelihood per row of each group (G,)."""
        lp = self.rows.rows(self.rows.log_prob(self.model, self.frames_at(phi, b)))
        ll = G.logsumexp(lp, -1)
        return (lp - ll.unsqueeze(-1)).exp(), self.group_sum(ll) / self.n_rows

    def statistics(self, gamma: Tensor):
        """Per entry: Gamma (F, K), S1 (F, K, D) = sum gamma (x - x_bar), S2 (F, K, D, D) = sum gamma (x - x_bar)(.)^T."""
        F, ri, xc = self.F, self.row_index, self.Xc
        gam = gamma.new_zeros(F, gamma.shape[1]).index_add(0, ri, gamma)
        s1 = gamma.new_zeros(F, gamma.shape[1], self.D).index_add(0, ri, gamma.unsqueeze(-1) * xc.unsqueeze(1))
        outer = (xc.unsqueeze(-1) * xc.unsqueeze(-2)).reshape(-1, self.D * self.D)
        s2 = (gamma.new_zeros(F, gamma.shape[1], self.D * self.D)
              .index_add(0, ri, gamma.unsqueeze(-1) * outer.unsqueeze(1))).view(F, -1, self.D, self.D)
        return gam, s1, s2

    def q(self, phi, b, stats) -> Tensor:
        """The ECM objective per group (G,): ``sum_{n,i} gamma_{n,i} log N(x_n | mu_{n,i}, Sigma_{n,i})``,
        from the sufficient statistics: ``-1/2 sum_i [Gamma (D log 2 pi + log|Sigma|) + tr(Sigma^{-1} M)]``,
        ``M = S2 - S1 d^T - d S1^T + Gamma d d^T``, ``d = mu - x_bar``."""
        gam, s1, s2 = stats
        _, mu, cov = self.model.product_parameters(self.frames_at(phi, b))
        L = G.cholesky(cov, "product covariance")
        d = mu - self.x_bar.unsqueeze(1)  # (F, K, D)
        M = s2 - s1.unsqueeze(-1) * d.unsqueeze(-2) - d.unsqueeze(-1) * s1.unsqueeze(-2) \
            + gam[..., None, None] * d.unsqueeze(-1) * d.unsqueeze(-2)
        tr = torch.cholesky_solve(M, L).diagonal(dim1=-2, dim2=-1).sum(-1)  # (F, K)
        per_entry = -0.5 * (gam * (self.D * G.LOG_2PI + 2 * G.half_log_det(L)) + tr).sum(-1)
        return self.group_sum(per_entry, self.entry_group)

    def b_step(self, phi, b, stats) -> Tensor:
        """The closed-form origins (module docstring: the normal equations): b (G, J, D)."""
        gam, s1, _ = stats
        fr = self.frames_at(phi, b)
        _, mu, cov = self.model.product_parameters(fr)  # (F, K, D), (F, K, D, D)
        F, K, D = mu.shape
        A_inv = fr.inverse()[:, self.jdx]  # (F, J, Dj, D)
        L_loc = self.model.scale_tril[self.jdx]  # (J, K, Dj, Dj)
        Bm = torch.linalg.solve_triangular(L_loc.unsqueeze(0), A_inv.unsqueeze(2).expand(F, -1, K, -1, -1),
                                           upper=False)  # (F, J, K, Dj, D)
        lam = Bm.transpose(-1, -2) @ Bm  # (F, J, K, D, D): Lambda_{k,i}
        resid = s1 + gam.unsqueeze(-1) * (self.x_bar.unsqueeze(1) - mu)  # sum_n gamma (x_n - mu): (F, K, D)
        g = torch.einsum("fjkab,fkb->fja", lam, resid)  # (F, J, D)
        H = torch.einsum("fk,fjkab,fkbc,flkcd->fjlad", gam, lam, cov, lam)  # (F, J, J, D, D)
        J = len(self.which)
        g = self.group_sum(g, self.entry_group)
        H = self.group_sum(H, self.entry_group)
        sel = torch.as_tensor([j * D + d for j in range(J) for d in self.b_dims], device=b.device)
        Hs = H.permute(0, 1, 3, 2, 4).reshape(self.G, J * D, J * D)[:, sel][:, :, sel]
        gs = g.reshape(self.G, J * D)[:, sel]
        n = Hs.shape[-1]
        ridge = 1e-12 * Hs.diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp_min(torch.finfo(Hs.dtype).tiny)
        Hs = Hs + ridge[:, None, None] * torch.eye(n, dtype=Hs.dtype, device=Hs.device)
        Lh, info = torch.linalg.cholesky_ex(Hs)
        if bool((info != 0).any()):
            delta = torch.linalg.lstsq(Hs, gs.unsqueeze(-1)).solution.squeeze(-1)
        else:
            delta = torch.cholesky_solve(gs.unsqueeze(-1), Lh).squeeze(-1)
        step = b.new_zeros(self.G, J * D)
        step[:, sel] = delta
        return b + step.view(self.G, J, D)

    def rotation_step(self, phi, b, stats) -> Tensor:
        """One safeguarded Newton step on Q in the rotation parameters: phi (G, J, r)."""
        shape = phi.shape
        n = shape[1] * shape[2]
        with torch.enable_grad():
            p = phi.detach().clone().requires_grad_(True)
            q0 = self.q(p, b, stats)
            (grad,) = torch.autograd.grad(q0.sum(), p, create_graph=True)
            grad = grad.reshape(self.G, n)
            cols = [torch.autograd.grad(grad[:, c].sum(), p, retain_graph=c < n - 1)[0].reshape(self.G, n)
                    for c in range(n)]
        g = grad.detach()
        H = -torch.stack(cols, -1).detach()  # (G, n, n): minus the Hessian, PD near a maximum
        H = 0.5 * (H + H.transpose(-1, -2))
        evals, evecs = torch.linalg.eigh(H)
        floor = 1e-8 * evals.abs().amax(-1, keepdim=True).clamp_min(1.0)
        evals = torch.maximum(evals.abs(), floor)  # |eigenvalues|: an ascent direction everywhere
        step = (evecs @ ((evecs.transpose(-1, -2) @ g.unsqueeze(-1)) / evals.unsqueeze(-1))).squeeze(-1)
        norm = step.norm(dim=-1, keepdim=True)
        step = step * (MAX_ROTATION_STEP / norm.clamp_min(MAX_ROTATION_STEP))
        q_old = q0.detach()
        alpha = torch.ones(self.G, 1, dtype=phi.dtype, device=phi.device)
        accepted = torch.zeros(self.G, dtype=torch.bool, device=phi.device)
        for _ in range(30):
            ok = self.q(phi + (alpha * step).view(shape), b, stats) >= q_old
            accepted |= ok
            if bool(accepted.all()):
                break
            alpha = torch.where(accepted[:, None], alpha, alpha * 0.5)
        alpha = torch.where(accepted[:, None], alpha, torch.zeros_like(alpha))
        return phi + (alpha * step).view(shape)

    def grid_start(self, phi, b, spread: Tensor, n_b: int, n_angle: int):
        """The best start per group among a grid of candidate poses, on the exact likelihood.

        Frame by frame: origins ``b + k spread_d`` for ``k`` in ``n_b`` values on [-2, 2] along each
        coordinate of ``b_dims`` whose spread (the demonstrations' standard deviation) is > 0,
        times (planar) ``n_angle`` angles ``2 pi a / n_angle`` (wrapped to (-pi, pi]) added to ``phi``
        (with ``b_angle_dim``, also the ``n_b`` angles on +-2 standard deviations of that coordinate).
        """
        D = self.D
        for k in range(len(self.which)):
            dims = [d for d in self.b_dims if float(spread[k, d]) > 0] if n_b > 1 else []
            ticks = torch.linspace(-2, 2, n_b, dtype=b.dtype, device=b.device) if n_b > 1 else b.new_zeros(1)
            grids = torch.meshgrid(*([ticks] * len(dims)), indexing="ij") if dims else ()
            offs = b.new_zeros(int(ticks.numel()) ** len(dims), D)
            for g_, d in zip(grids, dims):
                offs[:, d] = g_.reshape(-1) * spread[k, d]
            angles = b.new_zeros(1)
            if self.rotation == "planar" and n_angle > 1:  # in (-pi, pi]: an angle coordinate of b is not periodic
                angles = (2 * math.pi / n_angle) * torch.arange(n_angle, dtype=b.dtype, device=b.device)
                angles = torch.atan2(angles.sin(), angles.cos())
                if self.b_angle_dim is not None and n_b > 1 and float(spread[k, self.b_angle_dim]) > 0:
                    # the demonstrations' spread of the angle (it is b's angle coordinate): a finer grid near the start
                    angles = torch.cat([angles, ticks[ticks != 0] * spread[k, self.b_angle_dim]])
            C = offs.shape[0] * angles.shape[0]
            if C == 1:
                continue
            cand_b = offs.repeat(angles.shape[0], 1)  # (C, D)
            cand_a = angles.repeat_interleave(offs.shape[0])  # (C,)
            best_ll = torch.full((self.G,), -math.inf, dtype=b.dtype, device=b.device)
            best_c = torch.zeros(self.G, dtype=torch.long, device=b.device)
            K = self.model.n_components
            chunk = max(1, 2**22 // max(1, self.F * self.rows.n_max * K * D))
            for c0 in range(0, C, chunk):
                c1 = min(C, c0 + chunk)
                nc = c1 - c0
                bb = b.unsqueeze(0).repeat(nc, 1, 1, 1)  # (nc, G, J, D)
                bb[:, :, k] = bb[:, :, k] + cand_b[c0:c1, None, :]
                pp = phi.unsqueeze(0).repeat(nc, 1, 1, 1)
                if self.rotation == "planar":
                    pp[:, :, k, 0] = pp[:, :, k, 0] + cand_a[c0:c1, None]
                eg = torch.cat([self.entry_group + c * self.G for c in range(nc)])
                fr = self.frames_at(pp.reshape(nc * self.G, *phi.shape[1:]), bb.reshape(nc * self.G, *b.shape[1:]), eg)
                ll_pad = G.logsumexp(self.rows.log_prob(self.model, fr, nc), -1)  # (nc F, n_max)
                ll_e = torch.where(self.rows.valid.repeat(nc, 1), ll_pad, torch.zeros_like(ll_pad)).sum(-1)
                ll = self.group_sum(ll_e, eg, nc * self.G).view(nc, self.G)
                top, arg = ll.max(0)
                better = top > best_ll
                best_ll = torch.where(better, top, best_ll)
                best_c = torch.where(better, arg + c0, best_c)
            b = b.clone()
            b[:, k] = b[:, k] + cand_b[best_c]
            if self.rotation == "planar":
                phi = phi.clone()
                phi[:, k, 0] = phi[:, k, 0] + cand_a[best_c]
        return phi, b


def infer_frames(
    model,
    X: Tensor,
    frames: Frames,
    *,
    which: Sequence[int],
    lengths: Sequence[int] | None = None,
    b_dims: Sequence[int] | None = None,
    rotation: str | None = None,
    rotation_dims: Sequence[int] | None = None,
    b_angle_dim: int | None = None,
    init: Frames | None = None,
    start_grid: tuple[int, int] = (5, 8),
    max_iter: int = 100,
    tol: float = 1e-9,
    return_result: bool = False,
):
    """Estimate the pose of frames ``which`` from the observed rows ``X`` (module docstring: ECM on
    the exact product likelihood (3.1)-(3.4) / (4.1)-(4.4); the thesis's Ch. 6 open problem).

    Parameters
    ----------
    model : TPGMM
        Fitted (or a subclass).
    X : Tensor (N, D)
        Observed rows, e.g. ``[t, x]`` of a demonstration or a watched execution.
    frames : Frames
        Fixed ``()``, per row ``(N,)`` or per demonstration ``(M,)`` (with ``lengths``); the
        entries of ``which`` may be unobserved (mask False, any value) or a guess.
    which : sequence of int
        J distinct frame indices to estimate (one static pose per group of rows).
    lengths : sequence of int, optional
        Demonstration lengths: one pose per demonstration (default: one for all rows).
    b_dims : sequence of int, optional
        Coordinates of ``b`` estimated (closed form; default all D); the others keep their start.
    rotation : {None, "planar", "3d"}, default None
        ``A`` kept, an angle, or an axis-angle vector.
    rotation_dims : sequence of int, optional
        The 2 (planar) or 3 global coordinates the rotation acts on.
    b_angle_dim : int, optional
        Planar only: the coordinate of ``b`` that equals the angle (moves with it).
    init : Frames, optional
        Broadcasting with ``frames``, holding the start pose of the ``which`` frames (default:
        observed entries of ``frames``, else the model's mean frames).
    start_grid : (int, int), default (5, 8)
        ``(n_b, n_angle)``: the start of each frame is the best (exact likelihood) of ``n_b``
        origins on +-2 standard deviations of the demonstrations' origins along each varying
        coordinate of ``b_dims`` and (planar) ``n_angle`` angles over the circle; ``(1, 1)`` starts
        at the start pose.
    max_iter : int, default 100
    tol : float, default 1e-9
        Stopping rule on the exact mean log-likelihood per row (module docstring).
    return_result : bool, default False
        Also return a :class:`FrameInference`.

    Returns
    -------
    Frames
        Same leading shape, frames ``which`` set to their estimates and observed everywhere.
    FrameInference
        Only with ``return_result`` (then the pair).

    Raises
    ------
    ValueError
        Naming the bad argument (``which``, ``rotation``, ``rotation_dims``, ``b_dims``, ``X``,
        ``frames``, ...).
    """
    model._check_fitted("infer_frames")
    X = check_data(X, model.n_features, name="X", dtype=model.dtype, device=model.means.device)
    frames = model._check_frames(frames)
    D, P = model.n_features, model.n_frames
    which = [int(j) for j in (which if isinstance(which, Sequence) else [which])]
    if not which or any(j < 0 or j >= P for j in which) or len(set(which)) != len(which):
        raise ValueError(f"which: expected distinct frame indices in range({P}), got {which}")
    if rotation not in ROTATIONS:
        raise ValueError(f"rotation: expected one of {ROTATIONS}, got {rotation!r}")
    rdims: list[int] = []
    if rotation is not None:
        need = 2 if rotation == "planar" else 3
        if rotation_dims is None or len(rotation_dims) != need:
            raise ValueError(f"rotation_dims: rotation={rotation!r} needs {need} coordinates, got {rotation_dims!r}")
        rdims = G.as_index(list(rotation_dims), D, "rotation_dims")
    if b_angle_dim is not None:
        if rotation != "planar":
            raise ValueError("b_angle_dim: only with rotation='planar'")
        b_angle_dim = G.as_index([b_angle_dim], D, "b_angle_dim")[0]
    b_dims = list(range(D)) if b_dims is None else G.as_index(list(b_dims), D, "b_dims")
    if b_angle_dim is not None:
        b_dims = [d for d in b_dims if d != b_angle_dim]
    if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 0:
        raise ValueError(f"max_iter: expected an int >= 0, got {max_iter!r}")
    if not tol >= 0:
        raise ValueError(f"tol: expected >= 0, got {tol!r}")
    if (len(start_grid) != 2 or any(isinstance(v, bool) or int(v) != v or v < 1 for v in start_grid)):
        raise ValueError(f"start_grid: expected two ints >= 1, got {start_grid!r}")
    N = X.shape[0]
    row_index, entry_group, n_groups = _layout(frames, N, lengths)
    fr = frames.expand(1) if not frames.batch_shape else frames
    start = _start_frames(model, fr, which, init)
    first = torch.full((n_groups,), fr.batch_shape[0], dtype=torch.long, device=X.device)
    first = first.scatter_reduce(0, entry_group, torch.arange(len(entry_group), device=X.device), "amin")
    jdx = torch.as_tensor(which, device=X.device)
    A0 = start.A[first][:, jdx]  # (G, J, D, Dj)
    b0 = start.b[first][:, jdx]  # (G, J, D)
    merged, new_id, merged_group = _dedupe(fr, entry_group, which)
    prob = _Problem(model, X, merged, which, new_id[row_index], merged_group, n_groups, b_dims, rotation, rdims,
                    b_angle_dim, A0, b0)
    J, r = len(which), {None: 0, "planar": 1, "3d": 3}[rotation]
    phi = X.new_zeros(n_groups, J, r)
    b = b0.clone()  # with b_angle_dim the effective origin is b + phi e (the start's angle plus the rotation)

    with torch.no_grad():
        spread = (model.reference_b_std.to(X.dtype)[jdx] if getattr(model, "reference_b_std", None) is not None
                  else X.new_zeros(len(which), D))
        phi, b = prob.grid_start(phi, b, spread, int(start_grid[0]), int(start_grid[1]))
        history = []
        converged = torch.zeros(n_groups, dtype=torch.bool, device=X.device)
        n_iter = 0
        gamma, ll = prob.e_step(phi, b)
        history.append(ll)
        for it in range(1, max_iter + 1):
            n_iter = it
            stats = prob.statistics(gamma)
            if b_dims:
                b = prob.b_step(phi, b, stats)
            if rotation is not None:
                phi = prob.rotation_step(phi, b, stats)
            gamma, ll = prob.e_step(phi, b)
            history.append(ll)
            converged = (history[-1] - history[-2]).abs() < tol
            if bool(converged.all()):
                break
        A_g, b_g = prob.pose(phi, b)
        out = _set_pose(frames, fr, jdx, A_g, b_g, entry_group)
    if not return_result:
        return out
    angle = None
    if rotation == "planar":
        d1, d2 = rdims
        angle = torch.atan2(A_g[..., d2, d1], A_g[..., d1, d1])
    result = FrameInference(A_g, b_g, phi, angle, ll, torch.stack(history), n_iter, converged)
    return out, result


def _start_frames(model, fr: Frames, which: list[int], init: Frames | None) -> Frames:
    """Frames whose ``which`` entries hold the start pose (``init``, else observed, else the mean frame)."""
    if init is not None:
        if not isinstance(init, Frames):
            raise ValueError(f"init: expected a torch_tpgmm.Frames, got {type(init).__name__}")
        init = model._check_frames(init, "init")
        ib = init.batch_shape
        if ib and ib != fr.batch_shape:
            raise ValueError(f"init: leading shape {tuple(ib)} does not match frames' {tuple(fr.batch_shape)}")
        init = init.expand(*fr.batch_shape) if not ib else init
        if not bool(init.mask[:, which].all()):
            raise ValueError("init: the frames to infer must be observed (mask True) in init")
        return init
    from .missing_frames import _fill, reference_frames

    if bool(fr.mask[:, which].all()):
        return fr
    ref = reference_frames(model)
    unseen = [j for j in which if not float(ref.count[j]) > 0]
    if unseen:
        raise ValueError(f"init: no start for frame(s) {unseen} (never observed in the demonstrations); pass init=")
    return _fill(fr, which, ref.A[which].to(fr.dtype), ref.b[which].to(fr.dtype))


def _set_pose(frames: Frames, fr: Frames, jdx: Tensor, A_g: Tensor, b_g: Tensor, entry_group: Tensor) -> Frames:
    """``frames`` with the ``jdx`` frames set to the group poses (A_g (G, J, D, Dj), b_g (G, J, D))."""
    A = fr.safe_A().index_copy(1, jdx, A_g[entry_group])
    b = fr.safe_b().index_copy(1, jdx, b_g[entry_group])
    mask = fr.mask.clone()
    mask[:, jdx] = True
    if not frames.batch_shape:
        return Frames(A[0], b[0], mask[0])
    return Frames(A, b, mask)


def impute_missing_demonstration_frames(
    model,
    X: Tensor,
    frames: Frames,
    *,
    lengths: Sequence[int],
    **options,
) -> Frames:
    """Frames unobserved in demonstrations, estimated from each demonstration's movement.

    For every demonstration ``m`` and every frame unobserved in some of its rows, one static pose is
    inferred from the rows of ``m`` (:func:`infer_frames`) under ``model``, fitted on the incomplete
    demonstrations by the thesis's rule (4.4)-(4.6); the estimate fills the unobserved rows.
    Demonstrations missing the same set of frames are inferred together (batched). Fitting,
    imputing and fitting again is the alternation of parameters and missing task parameters (an EM
    over the poses, one round per call).

    Parameters
    ----------
    model : TPGMM
        Fitted.
    X : Tensor (N, D)
    frames : Frames
        Per row (N,) or per demonstration (M,).
    lengths : sequence of int (M,)
    **options
        Passed to :func:`infer_frames` (e.g. ``b_dims``, ``rotation``).

    Returns
    -------
    Frames
        Same shape, every frame observed everywhere.

    Raises
    ------
    ValueError
        Naming ``X``, ``lengths`` or ``frames``.
    """
    X = check_data(X, model.n_features, name="X", dtype=model.dtype, device=model.means.device)
    lengths = check_lengths(lengths, X.shape[0])
    frames = model._check_frames(frames)
    M, N = len(lengths), X.shape[0]
    fb = frames.batch_shape
    if fb not in (torch.Size([N]), torch.Size([M])):
        raise ValueError(f"frames: expected leading shape ({N},) or ({M},), got {tuple(fb)}")
    per_row = fb[0] == N and not (N == M)
    demo = demo_index(lengths, X.device)
    miss = (~frames.mask).to(torch.long)
    miss_demo = (torch.zeros(M, frames.n_frames, dtype=torch.long, device=X.device).index_add(0, demo, miss)
                 if per_row else miss) > 0  # (M, P)
    starts = [0]
    for n in lengths:
        starts.append(starts[-1] + n)
    A, b, mask = frames.A.clone(), frames.b.clone(), frames.mask.clone()
    for pattern in torch.unique(miss_demo, dim=0):
        if not bool(pattern.any()):
            continue
        demos = [m for m in range(M) if bool((miss_demo[m] == pattern).all())]
        which = [int(j) for j in torch.nonzero(pattern).flatten()]
        rows = torch.cat([torch.arange(starts[m], starts[m + 1], device=X.device) for m in demos])
        sub = frames[rows] if per_row else frames[torch.as_tensor(demos, device=X.device)]
        est = infer_frames(model, X[rows], sub, which=which, lengths=[lengths[m] for m in demos], **options)
        idx = rows if per_row else torch.as_tensor(demos, device=X.device)
        keep = mask[idx]  # observed entries stay as they were
        for j in which:
            A[idx, j] = torch.where(keep[:, j, None, None], A[idx, j], est.A[:, j])
            b[idx, j] = torch.where(keep[:, j, None], b[idx, j], est.b[:, j])
        mask[idx] = True
    return Frames(A, b, mask)
