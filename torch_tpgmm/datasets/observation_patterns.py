"""A task whose behaviour depends on which frames are seen (no files needed).

In the spirit of Ch. 6's dust-sweeping wish ("when both of the dust areas ... are missing, it
would be desirable for the system not to do anything and stay put"): a 2-D movement with a fixed
robot frame (0, at the start) and two object frames A (1) and B (2), each ``A = blockdiag(1, R)``,
``b = (0, p)`` (3.2.1). The demonstrated behaviour depends on the objects present:

- ``"both"``: leave the start along x, pass through A along A's x-axis at ``t = 0.5``, arrive at
  B along B's x-axis at ``t = 1``;
- ``"only_a"``: leave the start, arrive at A along A's x-axis at ``t = 1`` (B absent);
- ``"only_b"``: leave the start, arrive at B at ``t = 1`` (A absent);
- ``"none"``: stay put at the start (neither object present).

An absent object's frame is unobserved (mask False, NaN pose). In frame k the movement is the
line ``c_k(t) = (0.8 (t - t_k), 0)`` through the frame's origin at its anchor time ``t_k``; the
global movement blends the anchored lines with normalised Gaussian weights (width 0.12) around
the anchor times, as :mod:`.via_points` does. Rows ``[t, x1, x2]``; frames per datapoint.
"""
from __future__ import annotations

import torch

from ..mixtures.frames import Frames, rotation_2d
from .synthetic import TaskDemos
from .via_points import sample_via_point_situations
from ..core.validation import torch_generator

__all__ = ["BEHAVIOURS", "observation_pattern_task", "observation_pattern_ground_truth",
           "sample_observation_pattern_situations"]

#: behaviour -> ((frame, anchor time), ...); an empty tuple stays at the start
BEHAVIOURS = {
    "both": ((0, 0.0), (1, 0.5), (2, 1.0)),
    "only_a": ((0, 0.0), (1, 1.0)),
    "only_b": ((0, 0.0), (2, 1.0)),
    "none": (),
}
#: frames observed in each behaviour
OBSERVED = {"both": (True, True, True), "only_a": (True, True, False), "only_b": (True, False, True),
            "none": (True, False, False)}
WIDTH = 0.12


def sample_observation_pattern_situations(n: int, random_state: int | torch.Generator | None = None, spread: float = 1.0,
                                          dtype=torch.float64) -> dict:
    """Random object poses, drawn as the via-point task's via (A) and goal (B) poses.

    Parameters
    ----------
    n : int
        Number of situations.
    random_state : None, int or torch.Generator, default None
        The randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).
    spread : float, default 1.0
        Scale of the ranges; ``spread > 1`` extrapolates.
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    dict
        ``a_pos (n, 2)``, ``a_angle (n,)``, ``b_pos (n, 2)``, ``b_angle (n,)``.
    """
    s = sample_via_point_situations(n, random_state, spread, dtype)
    return {"a_pos": s["via_pos"], "a_angle": s["via_angle"], "b_pos": s["goal_pos"], "b_angle": s["goal_angle"]}


def observation_pattern_ground_truth(situations: dict, behaviour: str, n_steps: int = 100, dtype=torch.float64):
    """Noise-free movements of one behaviour and their frames.

    Parameters
    ----------
    situations : dict
        From :func:`sample_observation_pattern_situations` (first dimension ``M``).
    behaviour : {"both", "only_a", "only_b", "none"}
        Which objects are present (module docstring).
    n_steps : int, default 100
        Samples ``T``.
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    X : Tensor (M, T, 3)
        Rows ``[t, x1, x2]``.
    frames : Frames
        Batch ``(M, T)``, P = 3 (robot, A, B); an absent object's frame has mask False and a NaN pose.

    Raises
    ------
    ValueError
        If ``behaviour`` is unknown.
    """
    if behaviour not in BEHAVIOURS:
        raise ValueError(f"behaviour: expected one of {tuple(BEHAVIOURS)}, got {behaviour!r}")
    M = situations["a_pos"].shape[0]
    t = torch.linspace(0, 1, n_steps, dtype=dtype)
    pos = torch.stack([torch.zeros(M, 2, dtype=dtype), situations["a_pos"], situations["b_pos"]], 1)  # (M, 3, 2)
    ang = torch.stack([torch.zeros(M, dtype=dtype), situations["a_angle"], situations["b_angle"]], 1)
    anchors = BEHAVIOURS[behaviour]
    if anchors:
        k = torch.tensor([a[0] for a in anchors])
        tk = torch.tensor([a[1] for a in anchors], dtype=dtype)
        local = torch.stack([0.8 * (t[:, None] - tk), torch.zeros(n_steps, len(anchors), dtype=dtype)], -1)
        R = rotation_2d(ang[:, k])  # (M, A, 2, 2)
        glob = (R[:, None] @ local[None, ..., None]).squeeze(-1) + pos[:, None, k]  # (M, T, A, 2)
        w = torch.softmax(-0.5 * ((t[:, None] - tk) / WIDTH) ** 2, -1)  # (T, A)
        x = (w[None, ..., None] * glob).sum(-2)
    else:
        x = torch.zeros(M, n_steps, 2, dtype=dtype)
    X = torch.cat([t.view(1, -1, 1).expand(M, -1, 1), x], -1)
    mask = torch.tensor(OBSERVED[behaviour]).expand(M, n_steps, 3)
    fr = Frames.from_poses(pos[:, None].expand(M, n_steps, 3, 2), ang[:, None].expand(M, n_steps, 3))
    A = torch.where(mask[..., None, None], fr.A, torch.full_like(fr.A, float("nan")))
    b = torch.where(mask[..., None], fr.b, torch.full_like(fr.b, float("nan")))
    return X, Frames(A, b, mask)


def observation_pattern_task(
    n_per_behaviour: int = 4,
    behaviours: tuple = ("both", "only_a", "none"),
    n_steps: int = 100,
    noise: float = 0.005,
    random_state: int | torch.Generator | None = 0,
    dtype=torch.float64,
) -> TaskDemos:
    """Demonstrations of every behaviour in ``behaviours``, ``n_per_behaviour`` each, in that order.

    Parameters
    ----------
    n_per_behaviour : int, default 4
        Demonstrations per behaviour.
    behaviours : tuple of str, default ("both", "only_a", "none")
        Behaviours demonstrated (keys of ``BEHAVIOURS``).
    n_steps : int, default 100
        Samples per demonstration (>= 2).
    noise : float, default 0.005
        Standard deviation of white noise on the positions.
    random_state : None, int or torch.Generator, default 0
        The randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    TaskDemos
        ``X (M T, 3)``, frames per datapoint (batch ``(M T,)``, P = 3) with their mask, lengths, and
        situations with ``behaviour`` (the ``M`` names) and ``mask (M, 3)``.

    Raises
    ------
    ValueError
        If ``n_per_behaviour < 1``, ``n_steps < 2`` or a behaviour is unknown.
    """
    if n_per_behaviour < 1 or n_steps < 2:
        raise ValueError(f"n_per_behaviour, n_steps: must be >= 1 and >= 2, got {n_per_behaviour}, {n_steps}")
    g = torch_generator(random_state)
    Xs, frs, names = [], [], []
    sits = {k: [] for k in ("a_pos", "a_angle", "b_pos", "b_angle")}
    for name in behaviours:
        sit = sample_observation_pattern_situations(n_per_behaviour, g, dtype=dtype)
        X, fr = observation_pattern_ground_truth(sit, name, n_steps, dtype)
        X = X.clone()
        X[..., 1:] += noise * torch.randn(X[..., 1:].shape, generator=g, dtype=dtype)
        Xs.append(X.reshape(-1, 3))
        frs.append(Frames(fr.A.reshape(-1, 3, 3, 3), fr.b.reshape(-1, 3, 3), fr.mask.reshape(-1, 3), validate=False))
        names += [name] * n_per_behaviour
        for k in sits:
            sits[k].append(sit[k])
    M = len(names)
    situations = {k: torch.cat(v) for k, v in sits.items()}
    situations["behaviour"] = names
    situations["mask"] = torch.tensor([OBSERVED[n] for n in names])
    frames = Frames.cat(frs)
    return TaskDemos(torch.cat(Xs), Frames(frames.A, frames.b, frames.mask), [n_steps] * M, situations,
                     1.0 / (n_steps - 1))
