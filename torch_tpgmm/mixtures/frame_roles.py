"""More frames at reproduction than were demonstrated (beyond the thesis: Ch. 6, "a higher number of
task parameters present during the reproduction than during the demonstration").

A model learned with one frame of a *role* (a dust area, a via point) meets several instances
of it at reproduction. The thesis's model has one set of local Gaussians per frame, so a second
instance has no parameters. Proposed here: the role's segment of the movement, run once per
instance, in order, on a time axis stretched to hold the copies (a time-warped concatenation
of the model's segment).

Construction (:func:`repeat_role`). Time ``t`` (``time_dim``) passes through every frame
(``A[t, t] = 1``, no other coupling, ``b_t = 0``, as in the thesis's frames 3.2.1 / 4.2.1), so a
component's time mean is the same in every frame, ``tau_i = Z^mu_{i,j}[t]``.

1. The role's components ``C_r`` are those whose most important frame is the role frame ``r``:
   ``argmax_j F_{i,j} = r`` with the thesis's importance (4.7)-(4.9) evaluated per component
   on the demonstrations' mean frames ``A_bar_j`` (``Sigma_{i,j} = A_bar_j Z^Sigma_{i,j} A_bar_j^T``,
   conditioned on time), or given. They must be consecutive in time.
2. Their segment ``[t_a, t_b]``: ``t_a`` halfway between the last component before it and the
   first of the role (by ``tau``), ``t_b`` halfway between the last of the role and the first
   after it (at either end of the movement: the role component's ``tau -+ sqrt(3) sigma_t``, the
   edge of a uniform slice with its time spread); ``Delta = t_b - t_a``.
3. With ``n`` instances, the new model has ``P + n - 1`` frames (the role frame is instance 0,
   instances 1..n-1 are appended) and components: those before the segment unchanged; ``n``
   copies of the role's, copy ``c`` shifted in time by ``c Delta``; those after it shifted by
   ``(n - 1) Delta``. A time shift is ``Z^mu_{i,j}[t] += shift`` in every frame (the local
   covariances are unchanged), which shifts the product (4.1)-(4.3) of every frame set by the
   same amount in time.
4. Copy ``c`` of a role component uses instance ``c``'s frame with the role's local Gaussian;
   components before the segment use instance 0, those after it instance ``n - 1``. For every
   other instance a component gets a *broad* local Gaussian ``(Z^mu, s^2 Z^Sigma)``: its
   contribution to the product's precision and linear term is ``1 / s^2`` of the original one,
   so (as for a broad frame, :func:`~torch_tpgmm.mixtures.missing_frames.broad_scale`) it vanishes
   as ``s -> inf``; ``s = broad`` (default 1e4: a relative contribution of 1e-8).
5. Weights: the copies keep their component's prior; all are renormalised.

The reproduction then runs over ``[0, duration]`` with ``duration = T_end + (n - 1) Delta``
(``T_end``: the demonstrations' end time, from the last component), the frames ordered as
``RepeatedRole.frame_order`` (:func:`role_instance_frames` builds them). Each instance is
visited with the role's local behaviour; the transitions between copies are the model's
transitions out of and into the segment.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from .frames import Frames

__all__ = ["RepeatedRole", "role_components", "repeat_role", "role_instance_frames"]


@dataclass
class RepeatedRole:
    """The result of :func:`repeat_role`.

    Attributes
    ----------
    model : TPGMM
        ``P + n - 1`` frames and ``K'`` components.
    frame_order : list of (int, int)
        For each of its frames, ``(original frame, instance)``.
    source : Tensor (K',) long
        The original component of each component.
    copy : Tensor (K',) long
        The instance each component uses for the role.
    segment : (float, float)
        ``(t_a, t_b)``, the role's time segment.
    shift : float
        ``Delta = t_b - t_a``.
    duration : float
        The end time of the repeated movement.
    """

    model: object
    frame_order: list
    source: Tensor
    copy: Tensor
    segment: tuple
    shift: float
    duration: float


def role_components(model, role_frame: int, time_dim: int = 0) -> Tensor:
    """Indices of the components whose most important frame is ``role_frame``, sorted by time.

    Importance (4.7)-(4.9) per component on the demonstrations' mean frames (module docstring).

    Parameters
    ----------
    model : TPGMM
        Fitted by ``fit`` (its mean frames are needed), square frames.
    role_frame : int
        The frame index.
    time_dim : int, default 0
        The time coordinate.

    Returns
    -------
    Tensor (R,) long

    Raises
    ------
    ValueError
        Naming ``model`` when it has no mean frames.
    """
    if model.reference_count is None or not float(model.reference_count.min()) > 0:
        raise ValueError("model: role_components needs the demonstrations' mean frames (a model fitted by fit)")
    A = model.reference_A.to(model.dtype).unsqueeze(1)  # (P, 1, D, D)
    cov = A @ model.covariances @ A.transpose(-1, -2)  # (P, K, D, D)
    D = model.n_features
    t = time_dim
    out = [d for d in range(D) if d != t]
    s_oo = cov[..., out, :][..., :, out]
    s_ot = cov[..., out, t:t + 1]
    cond = s_oo - s_ot @ s_ot.transpose(-1, -2) / cov[..., t:t + 1, t:t + 1]  # (4.8) per component
    importance = torch.softmax(-torch.logdet(cond), 0)  # (P, K): (4.7)
    comps = torch.nonzero(importance.argmax(0) == role_frame).flatten()
    return comps[torch.argsort(model.means[0, comps, t].detach())]


def repeat_role(
    model,
    role_frame: int,
    n_instances: int = 2,
    *,
    time_dim: int = 0,
    components: Sequence[int] | None = None,
    broad: float = 1e4,
) -> RepeatedRole:
    """A model that runs the role of ``role_frame`` once per instance, in order (module docstring;
    beyond the thesis, Ch. 6).

    Parameters
    ----------
    model : TPGMM
        Fitted, square frames, time as ``time_dim``.
    role_frame : int
        The frame whose role repeats.
    n_instances : int, default 2
        >= 1.
    time_dim : int, default 0
    components : sequence of int, optional
        The role's components (default :func:`role_components`).
    broad : float, default 1e4
        The scale ``s`` (> 1) of the other instances' local Gaussians.

    Returns
    -------
    RepeatedRole

    Raises
    ------
    ValueError
        Naming ``model`` (not square), ``role_frame``, ``n_instances``, ``broad``, or
        ``components`` when the role has none or they are not consecutive in time.
    """
    from .tpgmm import TPGMM

    P, K, D = model.n_frames, model.n_components, model.n_features
    if model.local_features != D:
        raise ValueError("model: repeat_role needs square frames (local_features == n_features)")
    if not 0 <= int(role_frame) < P:
        raise ValueError(f"role_frame: expected a frame index in range({P}), got {role_frame}")
    if isinstance(n_instances, bool) or int(n_instances) != n_instances or n_instances < 1:
        raise ValueError(f"n_instances: expected an int >= 1, got {n_instances!r}")
    if not broad > 1:
        raise ValueError(f"broad: expected > 1, got {broad}")
    r, n, t = int(role_frame), int(n_instances), int(time_dim)
    with torch.no_grad():
        tau = model.means[0, :, t].detach()  # (K,) time means (time passes through every frame)
        order = torch.argsort(tau)
        comps = role_components(model, r, t) if components is None else torch.as_tensor(list(components))
        if comps.numel() == 0:
            raise ValueError(f"components: the role of frame {r} has no component")
        rank = torch.empty(K, dtype=torch.long)
        rank[order] = torch.arange(K)
        ranks = torch.sort(rank[comps]).values
        if not bool((ranks[1:] - ranks[:-1] == 1).all()):
            raise ValueError(f"components: the role's components {comps.tolist()} are not consecutive in time")
        lo, hi = int(ranks[0]), int(ranks[-1])
        sigma = model.covariances[0, :, t, t].detach().sqrt()
        first, last = order[lo], order[hi]
        t_a = float((tau[order[lo - 1]] + tau[first]) / 2) if lo > 0 else float(tau[first] - math.sqrt(3) * sigma[first])
        t_b = float((tau[last] + tau[order[hi + 1]]) / 2) if hi < K - 1 else float(tau[last] + math.sqrt(3) * sigma[last])
        delta = t_b - t_a
        end = float((tau[order[-1]] + math.sqrt(3) * sigma[order[-1]]))
        pre, role, post = order[:lo], order[lo:hi + 1], order[hi + 1:]
        source = torch.cat([pre] + [role] * n + [post])
        copy = torch.cat([torch.zeros(len(pre), dtype=torch.long)]
                         + [torch.full((len(role),), c, dtype=torch.long) for c in range(n)]
                         + [torch.full((len(post),), n - 1, dtype=torch.long)])
        shift = torch.cat([torch.zeros(len(pre))] + [torch.full((len(role),), c * delta) for c in range(n)]
                          + [torch.full((len(post),), (n - 1) * delta)]).to(model.dtype)
        mu = model.means.detach()[:, source].clone()  # (P, K', D)
        mu[..., t] += shift
        cov = model.covariances.detach()[:, source]  # (P, K', D, D)
        frame_order = [(j, 0) for j in range(P)] + [(r, c) for c in range(1, n)]
        means, covs = [], []
        for j, inst in frame_order:
            m_j, c_j = mu[j], cov[j]
            if j == r:
                use = copy == inst  # components that use this instance of the role
                c_j = torch.where(use[:, None, None], c_j, (broad ** 2) * c_j)
            means.append(m_j)
            covs.append(c_j)
        weights = model.weights.detach()[source]
        new = TPGMM.from_parameters(weights / weights.sum(), torch.stack(means), torch.stack(covs))
        if model.reference_count is not None:  # the mean frame of every instance: the role frame's
            idx = [j for j, _ in frame_order]
            new.reference_A, new.reference_b, new.reference_b_std, new.reference_count = (
                model.reference_A[idx].clone(), model.reference_b[idx].clone(), model.reference_b_std[idx].clone(),
                model.reference_count[idx].clone())
    return RepeatedRole(new, frame_order, source, copy, (t_a, t_b), delta, end + (n - 1) * delta)


def role_instance_frames(frames: Frames, role_frame: int, instances: Sequence[Frames], time_dim: int = 0) -> Frames:
    """Frames for a :func:`repeat_role` model: ``frames`` followed by the extra instances, along P.

    Checks that time passes through the extra instances (``A[t] = e_t``, ``A[:, t] = e_t``,
    ``b_t = 0``).

    Parameters
    ----------
    frames : Frames
        P frames, the role frame holding instance 0.
    role_frame : int
    instances : sequence of Frames
        The extra instances, each with one frame (P = 1).
    time_dim : int, default 0

    Returns
    -------
    Frames
        ``P + len(instances)`` frames, in the order of ``RepeatedRole.frame_order``.

    Raises
    ------
    ValueError
        Naming ``role_frame`` or ``instances[k]``.
    """
    if not 0 <= int(role_frame) < frames.n_frames:
        raise ValueError(f"role_frame: expected a frame index in range({frames.n_frames}), got {role_frame}")
    extra = []
    for k, f in enumerate(instances):
        if not isinstance(f, Frames) or f.n_frames != 1:
            raise ValueError(f"instances[{k}]: expected a Frames with one frame")
        A, b = f.safe_A(), f.safe_b()
        e = torch.zeros(A.shape[-1], dtype=A.dtype, device=A.device)
        e[time_dim] = 1
        if not (torch.allclose(A[..., time_dim, :], e) and torch.allclose(A[..., :, time_dim], e)
                and torch.allclose(b[..., time_dim], torch.zeros((), dtype=b.dtype))):
            raise ValueError(f"instances[{k}]: time (dimension {time_dim}) must pass through the frame")
        extra.append(f.expand(*frames.batch_shape) if frames.batch_shape and not f.batch_shape else f)
    return Frames.cat([frames] + extra, dim="frames")
