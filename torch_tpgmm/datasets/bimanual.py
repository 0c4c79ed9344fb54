"""A synthetic clapping-like bimanual task (in the spirit of the thesis's Fig. 3.10, 3.3.1).

Two hands in a 2-D plane (lateral, height) clap ``n_claps`` times: their separation
``d(t) = d_open - (d_open - d_closed) sin^4(pi n_claps t / T)`` closes and opens (a pause
with the hands open between claps), starting and ending at rest with zero acceleration,
while both rise a little, ``h(t) = rise sin^4(pi t / T)``,
around a clapping centre ``c_m`` that differs between demonstrations:

    x_L(t) = c_m + (-d(t)/2, h(t)),   x_R(t) = c_m + (d(t)/2, h(t)).

Candidate frames of each hand (P = 3, the thesis's box / upper torso / other hand):

1. a **box** that moves along its own random S-shaped path and turns, *independently
   of the hands* (irrelevant by construction);
2. the **torso**, fixed at the origin (the clapping centre varies by ``centre_std``
   around ``centre_mean``: moderately relevant);
3. the **other hand** (3.16)-(3.19): ``A = blockdiag(1, I)``, ``b = (0, x_other)``; the
   hand-to-hand relation ``x_R - x_L = (d(t), 0)`` is the same in every demonstration up
   to ``noise`` (relevant).

Frames are of the thesis's form ``A = blockdiag(1, R)``, ``b = (0, p)`` (time passes through).
Everything is generated without loops over time; one generator seed fixes all of it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..mixtures.frames import Frames, rotation_2d
from ..core.validation import torch_generator

__all__ = ["BimanualDemos", "clapping_task", "FRAME_NAMES"]

#: the candidate frames of each hand, in order
FRAME_NAMES = ("box", "torso", "other hand")


@dataclass
class BimanualDemos:
    """Demonstrations of the clapping-like task.

    Attributes
    ----------
    t : Tensor (T,)
        Time stamps (s).
    x_left : Tensor (M, T, 2)
        Left-hand positions (lateral, height).
    x_right : Tensor (M, T, 2)
        Right-hand positions.
    box_position : Tensor (M, T, 2)
        The box's position (moves independently of the hands).
    box_angle : Tensor (M, T)
        The box's orientation (rad).
    centre : Tensor (M, 2)
        Clapping centre of each demonstration.
    dt : float
        Time step (s).
    separation : Tensor (T,)
        The demonstrated hand distance profile ``d(t)`` (noise-free).
    """

    t: Tensor
    x_left: Tensor
    x_right: Tensor
    box_position: Tensor
    box_angle: Tensor
    centre: Tensor
    dt: float
    separation: Tensor

    @property
    def n_demos(self) -> int:
        """Number of demonstrations ``M``."""
        return self.x_left.shape[0]

    @property
    def n_steps(self) -> int:
        """Samples per demonstration ``T``."""
        return self.t.shape[0]

    @property
    def lengths(self) -> list:
        """Demonstration lengths, ``[T] * M``."""
        return [self.n_steps] * self.n_demos

    def fixed_frames(self) -> Frames:
        """Box and torso frames per datapoint, of dimension D = 3 (``[t, x1, x2]``).

        Returns
        -------
        Frames
            Batch ``(M, T)``, P = 2 frames (box, torso).
        """
        M, T = self.x_left.shape[:2]
        torso = torch.zeros_like(self.box_position)
        pos = torch.stack([self.box_position, torso], -2)  # (M, T, 2, 2)
        ang = torch.stack([self.box_angle, torch.zeros_like(self.box_angle)], -1)  # (M, T, 2)
        return Frames.from_poses(pos, rotation_2d(ang))

    def hand_frames(self, hand: str) -> Frames:
        """All three candidate frames of ``hand`` per datapoint: box, torso, the other hand.

        Parameters
        ----------
        hand : {"left", "right"}
            The hand whose frames are built (the other hand's position places the third frame).

        Returns
        -------
        Frames
            Batch ``(M, T)``, P = 3 frames.

        Raises
        ------
        ValueError
            If ``hand`` is not "left" or "right".
        """
        if hand not in ("left", "right"):
            raise ValueError(f"hand: expected 'left' or 'right', got {hand!r}")
        other = self.x_right if hand == "left" else self.x_left
        fixed = self.fixed_frames()
        oth = Frames.from_poses(other.unsqueeze(-2))  # (M, T, 1): A = blockdiag(1, I), b = (0, x_other)
        return Frames.cat([fixed, oth], dim="frames")

    def data(self, hand: str) -> Tensor:
        """Rows ``[t, x1, x2]`` of one hand, stacked over demonstrations.

        Parameters
        ----------
        hand : {"left", "right"}
            The hand.

        Returns
        -------
        Tensor (M T, 3)
        """
        x = self.x_left if hand == "left" else self.x_right
        M, T = x.shape[:2]
        return torch.cat([self.t.expand(M, T).unsqueeze(-1), x], -1).reshape(M * T, 3)


def _smooth(s: Tensor) -> Tensor:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def clapping_task(
    n_demos: int = 5,
    n_steps: int = 200,
    dt: float = 0.01,
    n_claps: int = 2,
    d_open: float = 0.4,
    d_closed: float = 0.06,
    rise: float = 0.08,
    centre_mean=(0.0, 0.3),
    centre_std: float = 0.04,
    box_range: float = 0.6,
    noise: float = 0.002,
    random_state: int | torch.Generator | None = 0,
    dtype=torch.float64,
) -> BimanualDemos:
    """Generate the clapping-like demonstrations (module docstring).

    Parameters
    ----------
    n_demos : int, default 5
        Number of demonstrations ``M``.
    n_steps : int, default 200
        Samples per demonstration ``T`` (>= 3).
    dt : float, default 0.01
        Time step (s).
    n_claps : int, default 2
        Claps per demonstration.
    d_open : float, default 0.4
        Hand separation when open.
    d_closed : float, default 0.06
        Hand separation at a clap.
    rise : float, default 0.08
        Height both hands rise by, ``h(t) = rise sin^4(pi t / T)``.
    centre_mean : (float, float), default (0.0, 0.3)
        Mean clapping centre.
    centre_std : float, default 0.04
        Standard deviation of the clapping centre between demonstrations.
    box_range : float, default 0.6
        Half-width of the square the box's path starts and ends in.
    noise : float, default 0.002
        Standard deviation of a smooth per-demonstration perturbation of each hand (a few
        low-frequency sines, zero at both ends: every demonstration starts and ends at rest).
    random_state : None, int or torch.Generator, default 0
        The randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    BimanualDemos

    Raises
    ------
    ValueError
        If ``n_demos < 1``, ``n_steps < 3`` or ``n_claps < 1``.
    """
    if n_demos < 1 or n_steps < 3 or n_claps < 1:
        raise ValueError("n_demos: need n_demos >= 1, n_steps >= 3, n_claps >= 1")
    g = torch_generator(random_state)
    kw = dict(dtype=dtype)
    T, M = n_steps, n_demos
    t = dt * torch.arange(T, **kw)
    u = t / t[-1]  # (T,) in [0, 1]
    sep = d_open - (d_open - d_closed) * torch.sin(math.pi * n_claps * u) ** 4
    h = rise * torch.sin(math.pi * u) ** 4
    centre = torch.tensor(centre_mean, **kw) + centre_std * torch.randn(M, 2, generator=g, **kw)
    base_l = torch.stack([-sep / 2, h], -1)  # (T, 2)
    base_r = torch.stack([sep / 2, h], -1)

    def wiggle():  # smooth, zero (with its first three derivatives) at the ends
        k = torch.arange(1, 4, **kw)
        a = noise * torch.randn(M, 3, 2, generator=g, **kw) / k[:, None]
        return torch.einsum("mkd,kt->mtd", a, torch.sin(math.pi * k[:, None] * u) ** 4)

    x_left = centre[:, None] + base_l + wiggle()
    x_right = centre[:, None] + base_r + wiggle()
    # the box: its own S-shaped path from a random start to a random end, turning
    start = (torch.rand(M, 2, generator=g, **kw) - 0.5) * 2 * box_range
    end = (torch.rand(M, 2, generator=g, **kw) - 0.5) * 2 * box_range
    s = _smooth(u)
    perp = torch.stack([-(end - start)[:, 1], (end - start)[:, 0]], -1)
    box = start[:, None] + (end - start)[:, None] * s[:, None] + 0.3 * perp[:, None] * torch.sin(2 * math.pi * u)[:, None]
    angle0 = (torch.rand(M, generator=g, **kw) - 0.5) * 2 * math.pi
    turn = (torch.rand(M, generator=g, **kw) - 0.5) * math.pi
    box_angle = angle0[:, None] + turn[:, None] * s
    return BimanualDemos(t=t, x_left=x_left, x_right=x_right, box_position=box, box_angle=box_angle,
                         centre=centre, dt=dt, separation=sep)
