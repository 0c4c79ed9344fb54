"""Built-in via-point task with partially observable frames (Ch. 4; no files needed).

In the spirit of the dust-sweeping task (4.2) and of the "missing frames" release's
via-point data: a 2-D movement leaves the fixed robot frame, passes through a via point
along the via frame's x-axis at mid-time, and arrives at a goal frame along its x-axis.
Frames (P = 3): 0 the fixed robot frame (identity, always observed), 1 the via frame,
2 the goal frame, each ``A = blockdiag(1, R)``, ``b = (0, p)`` (3.2.1). Some frames can be
hidden in some demonstrations (their ``A``, ``b`` are then NaN, as for an object that was
not seen) through ``missing``.

Data rows are ``[t, x1, x2]``; frames are given per datapoint with a mask (N, P).
"""
from __future__ import annotations

import torch

from ..mixtures.frames import Frames, rotation_2d
from .synthetic import TaskDemos
from ..core.validation import torch_generator

__all__ = ["via_point_task", "via_point_ground_truth", "sample_via_point_situations"]

#: times at which the movement is anchored in frames 0, 1, 2
ANCHOR_TIMES = (0.0, 0.5, 1.0)


def sample_via_point_situations(n: int, random_state: int | torch.Generator | None = None, spread: float = 1.0,
                                dtype=torch.float64) -> dict:
    """Random via and goal poses of the via-point task.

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
        ``via_pos (n, 2)``, ``via_angle (n,)``, ``goal_pos (n, 2)``, ``goal_angle (n,)``.
    """
    g = torch_generator(random_state)
    r = lambda *shape: torch.rand(*shape, generator=g, dtype=dtype) * 2 - 1  # noqa: E731
    return {
        "via_pos": torch.tensor([0.5, 0.4], dtype=dtype) + 0.15 * spread * r(n, 2),
        "via_angle": 0.5 * spread * r(n),
        "goal_pos": torch.tensor([1.0, 0.0], dtype=dtype) + 0.15 * spread * r(n, 2),
        "goal_angle": -0.6 + 0.5 * spread * r(n),
    }


def via_point_ground_truth(situations: dict, n_steps: int = 100, dtype=torch.float64):
    """Noise-free via-point movements and their (all observed) frames.

    In frame ``k`` the movement is the straight line ``c_k(t) = (0.8 (t - t_k), 0)`` through
    the frame's origin at anchor time ``t_k``; the global movement is the blend
    ``sum_k w_k(t) (R_k c_k(t) + p_k)`` with normalised Gaussian weights around ``t_k``.

    Parameters
    ----------
    situations : dict
        From :func:`sample_via_point_situations`.
    n_steps : int, default 100
        Samples ``T``.
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    X : Tensor (M, T, 3)
        Rows ``[t, x1, x2]``.
    frames : Frames
        Batch ``(M, T)``, P = 3 (start, via, goal).
    """
    M = situations["via_pos"].shape[0]
    t = torch.linspace(0, 1, n_steps, dtype=dtype)
    pos = torch.stack([torch.zeros(M, 2, dtype=dtype), situations["via_pos"], situations["goal_pos"]], 1)  # (M, 3, 2)
    ang = torch.stack([torch.zeros(M, dtype=dtype), situations["via_angle"], situations["goal_angle"]], 1)  # (M, 3)
    tk = torch.tensor(ANCHOR_TIMES, dtype=dtype)
    local = torch.stack([0.8 * (t[:, None] - tk), torch.zeros(n_steps, 3, dtype=dtype)], -1)  # (T, 3, 2)
    R = rotation_2d(ang)  # (M, 3, 2, 2)
    glob = (R[:, None] @ local[None, ..., None]).squeeze(-1) + pos[:, None]  # (M, T, 3, 2)
    w = torch.softmax(-0.5 * ((t[:, None] - tk) / 0.12) ** 2, -1)  # (T, 3)
    x = (w[None, ..., None] * glob).sum(-2)  # (M, T, 2)
    X = torch.cat([t.view(1, -1, 1).expand(M, -1, 1), x], -1)
    frames = Frames.from_poses(pos[:, None].expand(M, n_steps, 3, 2), ang[:, None].expand(M, n_steps, 3))
    return X, frames


def via_point_task(
    n_demos: int = 6,
    n_steps: int = 100,
    missing: dict | None = None,
    noise: float = 0.005,
    random_state: int | torch.Generator | None = 0,
    dtype=torch.float64,
) -> TaskDemos:
    """Demonstrations of the via-point skill with some frames unobserved.

    Parameters
    ----------
    n_demos : int, default 6
        Number of demonstrations ``M``.
    n_steps : int, default 100
        Samples per demonstration (>= 2).
    missing : dict or None, default None
        ``{frame: [demo, ...]}``: frames hidden in whole demonstrations (default ``{1: [0, 1]}``:
        the via frame is not seen in the first two); their ``A``, ``b`` are NaN there. Frame 0
        (the robot) cannot be hidden.
    noise : float, default 0.005
        Standard deviation of white noise on the positions.
    random_state : None, int or torch.Generator, default 0
        The randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    TaskDemos
        ``X (M T, 3)``, frames per datapoint (batch ``(M T,)``, P = 3) with their mask.

    Raises
    ------
    ValueError
        If ``n_demos < 1``, ``n_steps < 2``, or ``missing`` names a frame or demonstration out of
        range (or frame 0).
    """
    if n_demos < 1:
        raise ValueError(f"n_demos: must be >= 1, got {n_demos}")
    if n_steps < 2:
        raise ValueError(f"n_steps: must be >= 2, got {n_steps}")
    missing = {1: [0, 1]} if missing is None else missing
    g = torch_generator(random_state)
    sit = sample_via_point_situations(n_demos, g, dtype=dtype)
    X, frames = via_point_ground_truth(sit, n_steps, dtype)
    X = X.clone()
    X[..., 1:] += noise * torch.randn(X[..., 1:].shape, generator=g, dtype=dtype)
    mask = torch.ones(n_demos, n_steps, 3, dtype=torch.bool)
    for j, demos in missing.items():
        if not 0 <= int(j) < 3:
            raise ValueError(f"missing: frame index {j} out of range(3)")
        if int(j) == 0 and demos:
            raise ValueError("missing: the fixed robot frame (0) is always observed")
        for m in demos:
            if not 0 <= int(m) < n_demos:
                raise ValueError(f"missing: demonstration index {m} out of range({n_demos}) for frame {j}")
            mask[int(m), :, int(j)] = False
    A = torch.where(mask[..., None, None], frames.A, torch.full_like(frames.A, float("nan")))
    b = torch.where(mask[..., None], frames.b, torch.full_like(frames.b, float("nan")))
    N = n_demos * n_steps
    flat = Frames(A.reshape(N, 3, 3, 3), b.reshape(N, 3, 3), mask.reshape(N, 3))
    sit["mask"] = mask[:, 0]  # (M, P) per-demonstration observability
    return TaskDemos(X.reshape(N, 3), flat, [n_steps] * n_demos, sit, 1.0 / (n_steps - 1))
