"""Other ways of handling frames that are not observed (beyond the thesis: Ch. 6, "other ways of
handling missing frames").

The thesis's rule (4.1)-(4.3) takes the product over the observed frames only; a frame that is
not seen has no effect (strategy ``"observed"``, the default everywhere). Ch. 6 names three more,
offered here as imputations that complete the frames before the product (:func:`impute_frames`,
or ``TPGMM.regress(..., missing=...)``):

- ``"mean"``: the demonstrations' mean frame ``(A_bar_j, b_bar_j)`` (:func:`mean_frames`), kept by
  ``TPGMM.fit`` as ``reference_A``, ``reference_b``, ``reference_b_std``, ``reference_count`` (in the
  ``state_dict``'s extra state, so it travels with the weights);
- ``"broad"``: a frame ``(s A_bar_j, b_bar_j)`` at the mean position whose ``A`` has eigenvalues
  ``s`` times those of the mean frame, with ``s`` large enough that the frame's contribution to
  every product is below a tolerance (:func:`broad_scale`); as ``s -> inf`` it is the thesis's rule;
- ``"infer"``: the pose that maximises the model's likelihood of observed rows ``X``
  (:func:`torch_tpgmm.mixtures.frame_inference.infer_frames`); without ``X``, the rows of the
  model's own reproduction with the observed frames (one alternation: the pose where the model
  expects the frame, given the others).

Mean rotation. The arithmetic mean of rotations is not a rotation. Each observed ``A`` is split
by its polar decomposition ``A = Q S`` (``Q`` orthogonal / with orthonormal columns, ``S``
symmetric positive definite: ``A = U diag(s) V^T`` gives ``Q = U V^T``, ``S = V diag(s) V^T``);
the mean orthogonal part is the chordal L2 mean ``Q_bar = argmin_{Q orthogonal} sum_m |Q - Q_m|_F^2``,
the orthogonal polar factor of ``sum_m Q_m`` (for square frames with the sign of its last
singular direction chosen so that ``det Q_bar`` has the sign of the majority of ``det Q_m``:
the mean of rotations is a rotation); the mean stretch is the arithmetic mean ``S_bar``;
``A_bar = Q_bar S_bar``. For the thesis's frames ``A = blockdiag(1, R(theta), 1)`` this is
``blockdiag(1, R(theta_bar), 1)`` with ``theta_bar = atan2(mean sin theta, mean cos theta)``, the
circular mean. ``b_bar`` is the arithmetic mean. Means are over the observed entries of the frames
given to ``fit`` (frames per datapoint: weighted by time).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
from torch import Tensor

from ..core import gaussian as G
from .frames import Frames

__all__ = ["STRATEGIES", "ReferenceFrames", "mean_frames", "reference_frames", "broad_scale", "impute_frames"]

STRATEGIES = ("observed", "mean", "broad", "infer")


class ReferenceFrames(NamedTuple):
    """The demonstrations' mean frames (module docstring: polar / chordal mean of ``A``).

    Attributes
    ----------
    A : Tensor (P, D, Dj)
        Mean linear parts (``eye`` for a frame never seen).
    b : Tensor (P, D)
        Mean origins.
    b_std : Tensor (P, D)
        The spread of the origins over the demonstrations.
    count : Tensor (P,)
        Observed entries averaged; 0: never seen.
    """

    A: Tensor
    b: Tensor
    b_std: Tensor
    count: Tensor


class FrameMoments(NamedTuple):
    """What :func:`mean_frames` sums over the observed entries, in a form that merges (chunks of the
    demonstrations, ranks of a distributed fit: :func:`merge_frame_moments`): count (P,), b_mean
    (P, D), b_m2 (P, D) ``= sum m (b - b_mean)^2``, Q_sum (P, D, Dj) ``= sum m Q``, S_sum (P, Dj, Dj)
    ``= sum m S`` (the polar factors ``A = Q S``), det_sum (P,) ``= sum m det Q`` (zeros unless D = Dj)."""

    count: Tensor
    b_mean: Tensor
    b_m2: Tensor
    Q_sum: Tensor
    S_sum: Tensor
    det_sum: Tensor


def frame_moments(frames: Frames) -> FrameMoments:
    """The sums of :func:`mean_frames` over the observed entries of ``frames`` (any leading dims)."""
    P, D, Dj = frames.A.shape[-3:]
    A = frames.safe_A().reshape(-1, P, D, Dj)
    b = frames.safe_b().reshape(-1, P, D)
    m = frames.mask.reshape(-1, P).to(A.dtype)
    count = m.sum(0)  # (P,)
    w = m / count.clamp_min(1)  # (E, P)
    b_mean = (w[..., None] * b).sum(0)
    b_m2 = (m[..., None] * (b - b_mean) ** 2).sum(0)
    U, s, Vh = torch.linalg.svd(A, full_matrices=False)  # A = U diag(s) Vh
    Q = U @ Vh  # orthogonal polar factor (D, Dj)
    S = Vh.transpose(-1, -2) @ (s.unsqueeze(-1) * Vh)  # stretch (Dj, Dj): A = Q S
    det_sum = (m * torch.linalg.det(Q)).sum(0) if D == Dj else torch.zeros_like(count)
    return FrameMoments(count, b_mean, b_m2, (m[..., None, None] * Q).sum(0), (m[..., None, None] * S).sum(0), det_sum)


def merge_frame_moments(a: FrameMoments, b: FrameMoments) -> FrameMoments:
    """The moments of two sets of frames together (the spread of ``b`` by the pairwise update of
    Chan, Golub & LeVeque 1979: no cancellation)."""
    n = a.count + b.count
    nz = n.clamp_min(1)[:, None]
    delta = b.b_mean - a.b_mean
    mean = a.b_mean + delta * (b.count[:, None] / nz)
    m2 = a.b_m2 + b.b_m2 + delta ** 2 * (a.count * b.count)[:, None] / nz
    return FrameMoments(n, mean, m2, a.Q_sum + b.Q_sum, a.S_sum + b.S_sum, a.det_sum + b.det_sum)


def mean_frames_from_moments(mo: FrameMoments) -> ReferenceFrames:
    """:func:`mean_frames` from the (merged) sums :class:`FrameMoments`."""
    P, D, Dj = mo.Q_sum.shape
    c = mo.count.clamp_min(1)
    b_std = (mo.b_m2 / c[:, None]).sqrt()
    U2, _, Vh2 = torch.linalg.svd(mo.Q_sum / c[:, None, None], full_matrices=False)
    if D == Dj:  # a mean of rotations is a rotation (and of reflections a reflection)
        target = torch.sign(mo.det_sum)  # (P,)
        flip = torch.linalg.det(U2 @ Vh2) * target < 0
        U2 = torch.where(flip[:, None, None], torch.cat([U2[..., :-1], -U2[..., -1:]], -1), U2)
    A_mean = (U2 @ Vh2) @ (mo.S_sum / c[:, None, None])
    seen = mo.count > 0
    eye = torch.eye(D, Dj, dtype=A_mean.dtype, device=A_mean.device)
    A_mean = torch.where(seen[:, None, None], A_mean, eye)
    return ReferenceFrames(A_mean, mo.b_mean, b_std, mo.count)


def mean_frames(frames: Frames) -> ReferenceFrames:
    """Mean of each frame over the observed entries of ``frames`` (module docstring: the polar /
    chordal mean of the ``A``, the arithmetic mean of the ``b``).

    Computed as :func:`mean_frames_from_moments` of :func:`frame_moments`, which streaming and
    distributed fits merge chunk by chunk.

    Parameters
    ----------
    frames : Frames
        Any leading dims.

    Returns
    -------
    ReferenceFrames
        A (P, D, Dj), b (P, D), b_std (P, D), count (P,); a frame never observed gets
        ``A = eye``, ``b = 0`` and count 0.
    """
    return mean_frames_from_moments(frame_moments(frames))


def reference_frames(model) -> ReferenceFrames:
    """The mean frames a fitted model kept (``TPGMM.fit``), in the model's dtype and device.

    Parameters
    ----------
    model : TPGMM

    Returns
    -------
    ReferenceFrames

    Raises
    ------
    ValueError
        Naming ``reference`` when the model has none (e.g. built by ``from_parameters``: pass
        ``reference=`` to :func:`impute_frames`).
    """
    if getattr(model, "reference_count", None) is None or not bool((model.reference_count > 0).any()):
        raise ValueError("reference: the model holds no demonstration frames (fit it, or pass reference=...)")
    kw = dict(dtype=model.dtype, device=model.means.device)
    return ReferenceFrames(*(t.to(**kw) for t in (model.reference_A, model.reference_b, model.reference_b_std,
                                                   model.reference_count)))


def _which(frames: Frames, which: Sequence[int] | None) -> list[int]:
    P = frames.n_frames
    if which is None:
        return [j for j in range(P) if not bool(frames.mask[..., j].all())]
    out = [int(j) for j in which]
    if any(j < 0 or j >= P for j in out) or len(set(out)) != len(out):
        raise ValueError(f"which: expected distinct frame indices in range({P}), got {list(which)}")
    return out


def broad_scale(model, frames: Frames, which: Sequence[int], reference: ReferenceFrames | None = None,
                tol: float = 1e-3) -> Tensor:
    """The scale ``s`` of a broad frame ``(s A_bar_j, b_bar_j)`` that changes every product by at most ``tol``.

    Derivation. Frame ``j`` at scale ``s`` adds to component ``i``'s product (4.2)-(4.3) the
    precision ``Lambda_j / s^2`` and the linear term ``Lambda_j (s A_bar Z^mu + b_bar) / s^2`` with
    ``Lambda_j = B^T B``, ``B = L_{ij}^{-1} A_bar^{-1}`` (``Z^Sigma_{ij} = L L^T``). With the product of
    the observed frames ``N(mu_o, Sigma_o = L_o L_o^T)``, ``Lambda = Lambda_o + Lambda_j / s^2`` and
    exactly

        mu - mu_o = Lambda^{-1} B^T u,   u = L_{ij}^{-1} Z^mu_{ij} / s + B (b_bar - mu_o) / s^2.

    Since ``Lambda >= Lambda_o``, ``|L_o^{-1}(mu - mu_o)| <= |B L_o| |u|`` and
    ``Lambda_o <= Lambda <= (1 + |B L_o|^2 / s^2) Lambda_o``. With ``r = |B L_o|_2^2`` (how precise
    frame ``j`` is, at ``s = 1``, relative to the observed product), ``m = |L_{ij}^{-1} Z^mu_{ij}|``
    and ``d = |B (b_bar - mu_o)|``, the product's mean moves by at most
    ``sqrt(r) (m / s + d / s^2)`` of its own standard deviations and its precision by a factor at
    most ``1 + r / s^2``. "Large" therefore means

        s >= max( (sqrt(r) m + sqrt(r m^2 + 4 tol sqrt(r) d)) / (2 tol),  sqrt(r / tol) ),

    the larger root of ``tol s^2 - sqrt(r) m s - sqrt(r) d = 0``, over every component and every
    entry where frame ``j`` is missing. Both bounds vanish as ``s -> inf`` (the mean as ``1/s``, the
    precision as ``1/s^2``), so the limit is the product over the observed frames: the thesis's rule.

    frames with leading dims (*T); which: J frame indices (missing somewhere in ``frames``);
    returns s (J,) (1 for a frame missing nowhere).

    Parameters
    ----------
    model : TPGMM
        Fitted.
    frames : Frames
        Leading dims (*T).
    which : sequence of int
        J frame indices (missing somewhere in ``frames``).
    reference : ReferenceFrames, optional
        Default: the model's (:func:`reference_frames`).
    tol : float, default 1e-3
        The bound on the change of every product (> 0).

    Returns
    -------
    Tensor (J,)
        The scales ``s`` (1 for a frame missing nowhere).

    Raises
    ------
    ValueError
        Naming ``tol`` (not positive) or ``reference`` (the model has none).
    """
    ref = reference_frames(model) if reference is None else reference
    if not tol > 0:
        raise ValueError(f"tol: must be > 0, got {tol}")
    P, D, Dj = frames.A.shape[-3:]
    flat = Frames(frames.A.reshape(-1, P, D, Dj), frames.b.reshape(-1, P, D), frames.mask.reshape(-1, P),
                  validate=False)
    with torch.no_grad():
        _, mu_o, cov_o = model.product_parameters(flat)  # (F, K, D), (F, K, D, D)
        L_o = G.cholesky(cov_o, "product covariance")
        ref_fr = Frames(ref.A, ref.b, validate=False)
        A_inv = ref_fr.inverse()  # (P, Dj, D)
        out = []
        for j in which:
            L_j = model.scale_tril[j]  # (K, Dj, Dj)
            B = torch.linalg.solve_triangular(L_j, A_inv[j].expand(L_j.shape[0], Dj, D), upper=False)  # (K, Dj, D)
            r = torch.linalg.matrix_norm(B @ L_o, ord=2) ** 2  # (F, K)
            m = torch.linalg.solve_triangular(L_j, model.means[j].unsqueeze(-1), upper=False).squeeze(-1).norm(dim=-1)
            d = (B @ (ref.b[j] - mu_o).unsqueeze(-1)).squeeze(-1).norm(dim=-1)  # (F, K)
            sr = r.sqrt()
            root = (sr * m + (r * m * m + 4 * tol * sr * d).sqrt()) / (2 * tol)
            s = torch.maximum(root, (r / tol).sqrt())  # (F, K)
            missing = ~flat.mask[:, j]
            out.append(s[missing].max() if bool(missing.any()) else s.new_ones(()))
    return torch.stack(out) if out else frames.A.new_zeros(0)


def impute_frames(
    model,
    frames: Frames,
    strategy: str = "mean",
    *,
    which: Sequence[int] | None = None,
    reference: ReferenceFrames | None = None,
    scale: float | Tensor | None = None,
    tol: float = 1e-3,
    X: Tensor | None = None,
    lengths: Sequence[int] | None = None,
    x_in: Tensor | None = None,
    input_dims: Sequence[int] | None = None,
    output_dims: Sequence[int] | None = None,
    **infer_options,
) -> Frames:
    """Complete the unobserved entries of ``frames`` by ``strategy`` (module docstring; beyond the
    thesis, Ch. 6).

    Parameters
    ----------
    model : TPGMM
        Fitted (it holds the demonstrations' mean frames).
    frames : Frames
        Leading dims (*T) (fixed ``()``, moving ``(T,)``, per datapoint ``(N,)``).
    strategy : {"observed", "mean", "broad", "infer"}, default "mean"
        ``"observed"`` returns ``frames`` unchanged.
    which : sequence of int, optional
        Frames to complete (default: every frame unobserved somewhere in ``frames``).
    reference : ReferenceFrames, optional
        Mean frames to use instead of the model's.
    scale : float or Tensor (J,), optional
        ``"broad"``: the scale ``s`` (default :func:`broad_scale` with ``tol``), > 0.
    tol : float, default 1e-3
        ``"broad"``: passed to :func:`broad_scale`.
    X : Tensor (N, D), optional
        ``"infer"``: observed rows; without it, the rows ``[x_in, TP-GMR mean]`` of the model's
        reproduction at ``x_in`` with the observed frames.
    lengths : sequence of int, optional
        ``"infer"``: demonstration lengths of ``X``.
    x_in : Tensor (T, Di), optional
    input_dims, output_dims : sequence of int, optional
        ``"infer"`` without ``X``: must cover every dimension.
    **infer_options
        Passed to :func:`~torch_tpgmm.mixtures.frame_inference.infer_frames` (e.g. ``b_dims``,
        ``rotation``); default ``b_dims``: the coordinates of ``b`` that vary over the
        demonstrations (``reference.b_std > 0``).

    Returns
    -------
    Frames
        Same leading dims, the ``which`` frames observed everywhere; the other entries unchanged.

    Raises
    ------
    ValueError
        Naming ``strategy`` (unknown), ``frames``, ``which``, ``reference`` (no mean frames, or a
        frame never observed), ``scale`` or ``X`` / the dims (``"infer"``).
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: expected one of {STRATEGIES}, got {strategy!r}")
    if not isinstance(frames, Frames):
        raise ValueError(f"frames: expected a torch_tpgmm.Frames, got {type(frames).__name__}")
    which = _which(frames, which)
    if strategy == "observed" or not which:
        return frames
    ref = reference_frames(model) if reference is None else reference
    unseen = [j for j in which if not float(ref.count[j]) > 0]
    if unseen:
        raise ValueError(f"reference: frame(s) {unseen} were never observed in the demonstrations")
    if strategy == "infer":
        return _impute_by_inference(model, frames, which, ref, X, lengths, x_in, input_dims, output_dims,
                                    infer_options)
    idx = torch.as_tensor(which, device=frames.device)
    A_new = ref.A[idx].to(frames.dtype)
    if strategy == "broad":
        s = broad_scale(model, frames, which, ref, tol) if scale is None else torch.as_tensor(
            scale, dtype=frames.dtype, device=frames.device).expand(len(which))
        if not bool((s > 0).all()):
            raise ValueError(f"scale: must be > 0, got {s.tolist()}")
        A_new = s[:, None, None] * A_new
    return _fill(frames, which, A_new, ref.b[idx].to(frames.dtype))


def _fill(frames: Frames, which: list[int], A_new: Tensor, b_new: Tensor) -> Frames:
    """``frames`` with frames ``which`` set to ``A_new (..., J, D, Dj)``, ``b_new (..., J, D)``
    (broadcast over the leading dims) where they are unobserved, and marked observed."""
    A, b, mask = frames.A.clone(), frames.b.clone(), frames.mask.clone()
    for k, j in enumerate(which):
        miss = ~mask[..., j]
        A[..., j, :, :] = torch.where(miss[..., None, None], A_new[..., k, :, :], A[..., j, :, :])
        b[..., j, :] = torch.where(miss[..., None], b_new[..., k, :], b[..., j, :])
        mask[..., j] = True
    return Frames(A, b, mask)


def _impute_by_inference(model, frames, which, ref, X, lengths, x_in, input_dims, output_dims, options):
    from .frame_inference import infer_frames

    if X is None:
        if x_in is None or input_dims is None or output_dims is None:
            raise ValueError("X: strategy 'infer' needs observed rows X, or x_in with input_dims and output_dims")
        i, o = G.split_dims(input_dims, output_dims, model.n_features)
        if len(i) + len(o) != model.n_features:
            raise ValueError("input_dims, output_dims: must cover every dimension to build rows from a reproduction")
        mean, _ = model.regress(x_in, frames, i, o)
        X = x_in.new_empty(*mean.shape[:-1], model.n_features)
        X[..., i], X[..., o] = x_in.expand(*mean.shape[:-1], len(i)), mean
        X = X.reshape(-1, model.n_features).detach()
        T = frames.batch_shape
        if T and T[0] != X.shape[0]:
            raise ValueError(f"frames: leading shape {tuple(T)} does not match x_in's {tuple(x_in.shape[:-1])}")
        lengths = None
    options = dict(options)
    if "b_dims" not in options:
        varies = ref.b_std[which] > 0  # (J, D)
        options["b_dims"] = [d for d in range(model.n_features) if bool(varies[:, d].any())] or None
    init = _fill(frames, which, ref.A[which].to(frames.dtype), ref.b[which].to(frames.dtype))
    return infer_frames(model, X, frames, which=which, lengths=lengths, init=options.pop("init", init), **options)
