"""Built-in task-parameterized demonstrations (no files needed).

``reaching_task``: a 2-D reaching skill in the spirit of Fig. 3.1 — leave a start frame
along its x-axis, arrive at a target frame along *its* x-axis (an approach angle). Each
demonstration has its own start and target poses; with ``moving=True`` the target
frame translates and turns *during* the demonstration, so frames are given per
datapoint. The generating process is known, so reproductions in new situations can be
scored against the ground truth (``reaching_ground_truth``).

Data rows are ``[t, x1, x2]``; frames are ``A = blockdiag(1, R)``, ``b = (0, p)`` (3.2.1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..mixtures.frames import Frames, rotation_2d
from ..core.validation import torch_generator

__all__ = ["TaskDemos", "reaching_task", "reaching_ground_truth", "sample_reaching_situations"]


@dataclass
class TaskDemos:
    """Demonstrations of a task-parameterized skill.

    Attributes
    ----------
    X : Tensor (N, D)
        Stacked datapoints of all demonstrations.
    frames : Frames
        Batch ``(N,)``: the frames of every datapoint.
    lengths : list of int
        Demonstration lengths (``M`` entries summing to ``N``).
    situations : dict
        The per-demonstration poses that generated them (tensors with first dimension ``M``).
    dt : float
        Time step.
    """

    X: Tensor
    frames: Frames
    lengths: list
    situations: dict
    dt: float

    def demo(self, m: int) -> tuple[Tensor, Frames]:
        """Datapoints and frames of demonstration ``m``.

        Parameters
        ----------
        m : int
            Index of the demonstration.

        Returns
        -------
        X : Tensor (T_m, D)
        frames : Frames
            Batch ``(T_m,)``.
        """
        start = sum(self.lengths[:m])
        sl = slice(start, start + self.lengths[m])
        return self.X[sl], self.frames[sl]

    @property
    def n_demos(self) -> int:
        """Number of demonstrations ``M``."""
        return len(self.lengths)


def _smoothstep(s: Tensor) -> Tensor:
    return s * s * (3 - 2 * s)


def _poses_over_time(sit: dict, t: Tensor, moving: bool):
    """Start/target positions (M, T, 2) and angles (M, T) of each situation along time t (T,)."""
    M = sit["start_pos"].shape[0]
    T = t.shape[0]
    s = (t / t[-1]).view(1, T)
    p1 = sit["start_pos"][:, None, :].expand(M, T, 2)
    a1 = sit["start_angle"][:, None].expand(M, T)
    if moving:
        p2 = sit["target_pos"][:, None, :] + s[..., None] * sit["target_vel"][:, None, :]
        a2 = sit["target_angle"][:, None] + s * sit["target_turn"][:, None]
    else:
        p2 = sit["target_pos"][:, None, :].expand(M, T, 2)
        a2 = sit["target_angle"][:, None].expand(M, T)
    return p1, a1, p2, a2


def reaching_ground_truth(situations: dict, n_steps: int = 200, moving: bool = True, dtype=torch.float64):
    """The noise-free reaching movement for each situation.

    In the start frame the movement leaves along +x; in the target frame it arrives along +x
    from behind; a smooth blend hands over between them.

    Parameters
    ----------
    situations : dict
        From :func:`sample_reaching_situations` (tensors with first dimension ``M``).
    n_steps : int, default 200
        Samples ``T``.
    moving : bool, default True
        Frames move during the movement (else they stay at their initial poses).
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    X : Tensor (M, T, 3)
        Rows ``[t, x1, x2]``.
    frames : Frames
        Batch ``(M, T)``, P = 2 (start, target).
    """
    t = torch.linspace(0, 1, n_steps, dtype=dtype)
    p1, a1, p2, a2 = _poses_over_time(situations, t, moving)
    s = t.view(1, -1, 1)
    c1 = torch.stack([0.6 * t, 0.15 * torch.sin(math.pi * t)], -1).view(1, -1, 2)  # local, start frame
    c2 = torch.stack([-0.6 * (1 - t), 0.1 * torch.sin(math.pi * (1 - t)) * (1 - t)], -1).view(1, -1, 2)
    R1, R2 = rotation_2d(a1), rotation_2d(a2)
    x1 = (R1 @ c1.unsqueeze(-1)).squeeze(-1) + p1
    x2 = (R2 @ c2.unsqueeze(-1)).squeeze(-1) + p2
    w = _smoothstep(s)
    x = (1 - w) * x1 + w * x2
    M = x.shape[0]
    X = torch.cat([t.view(1, -1, 1).expand(M, -1, 1), x], -1)
    frames = Frames.from_poses(torch.stack([p1, p2], -2), torch.stack([a1, a2], -1))
    return X, frames


def sample_reaching_situations(n: int, random_state: int | torch.Generator | None = None, spread: float = 1.0, dtype=torch.float64) -> dict:
    """Random start and target poses of the reaching task.

    Parameters
    ----------
    n : int
        Number of situations.
    random_state : None, int or torch.Generator, default None
        The randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).
    spread : float, default 1.0
        Scale of the ranges; ``spread > 1`` samples beyond the demonstrated range (extrapolation).
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    dict
        ``start_pos (n, 2)``, ``start_angle (n,)``, ``target_pos (n, 2)``, ``target_angle (n,)``,
        ``target_vel (n, 2)``, ``target_turn (n,)`` (how the target moves and turns during the
        movement).
    """
    g = torch_generator(random_state)
    r = lambda *shape: torch.rand(*shape, generator=g, dtype=dtype) * 2 - 1  # noqa: E731
    return {
        "start_pos": 0.1 * spread * r(n, 2),
        "start_angle": 0.4 * spread * r(n),
        "target_pos": torch.tensor([1.0, 0.3], dtype=dtype) + 0.35 * spread * r(n, 2),
        "target_angle": 0.8 * spread * r(n),
        "target_vel": 0.15 * spread * r(n, 2),
        "target_turn": 0.4 * spread * r(n),
    }


def reaching_task(
    n_demos: int = 5,
    n_steps: int = 200,
    moving: bool = True,
    noise: float = 0.005,
    random_state: int | torch.Generator | None = 0,
    dtype=torch.float64,
) -> TaskDemos:
    """Demonstrations of the reaching skill in ``n_demos`` random situations.

    Parameters
    ----------
    n_demos : int, default 5
        Number of demonstrations ``M``.
    n_steps : int, default 200
        Samples per demonstration ``T`` (>= 2).
    moving : bool, default True
        Frames move during each demonstration.
    noise : float, default 0.005
        Size of the smooth demonstration-specific deviations (plus a fifth of it as white noise).
    random_state : None, int or torch.Generator, default 0
        The randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    TaskDemos
        ``X (M T, 3)`` rows ``[t, x1, x2]``, frames per datapoint (batch ``(M T,)``, P = 2),
        lengths, the situations and ``dt``.

    Raises
    ------
    ValueError
        If ``n_demos < 1`` or ``n_steps < 2``.
    """
    if n_demos < 1:
        raise ValueError(f"n_demos: must be >= 1, got {n_demos}")
    if n_steps < 2:
        raise ValueError(f"n_steps: must be >= 2, got {n_steps}")
    g = torch_generator(random_state)
    sit = sample_reaching_situations(n_demos, g, dtype=dtype)
    X, frames = reaching_ground_truth(sit, n_steps, moving, dtype)
    X = X.clone()
    # smooth, demonstration-specific deviations (human variability), not white noise only
    t = X[..., 0]
    phase = torch.rand(n_demos, 1, generator=g, dtype=dtype) * 2 * math.pi
    X[..., 1:] += noise * torch.stack([torch.sin(2 * math.pi * t + phase), torch.cos(2 * math.pi * t + phase)], -1)
    X[..., 1:] += 0.2 * noise * torch.randn(X[..., 1:].shape, generator=g, dtype=dtype)
    N = n_demos * n_steps
    flat = Frames(frames.A.reshape(N, 2, 3, 3), frames.b.reshape(N, 2, 3))
    return TaskDemos(X.reshape(N, 3), flat, [n_steps] * n_demos, sit, 1.0 / (n_steps - 1))
