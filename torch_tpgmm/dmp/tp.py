"""TP-GMM on the DMP phase (thesis 3.4, item 7 of the DMP issue).

Section 3.4 notes that the decay term of the DMP canonical system ``tau s' = -alpha s``
(5.2) "can directly be used without further change in the proposed approach by learning
the joint distribution P(s, y) from demonstrations and estimating P(y|s) using GMR in the
reproductions". :class:`PhaseTPGMM` does exactly that with :class:`torch_tpgmm.TPGMM`:

- each demonstration ``y_m (T_m, D)`` is indexed by its own phase
  ``s_t = exp(-alpha_x t / tau_m)``, ``tau_m`` its duration, so demonstrations of different
  durations are aligned by phase rather than by clock time;
- the data ``xi = [s, y] (N, 1 + D)`` are encoded in P candidate frames
  ``A = blockdiag(1, A_y)``, ``b = (0, b_y)`` (the phase passes through every frame,
  as time does in 3.2.1);
- reproduction for new frames evaluates the phase on the new time grid in closed form
  and returns TP-GMR's ``P(y | s)`` (3.8)-(3.9): mean (T, D) and covariance (T, D, D).

Shapes: ``P`` frames, ``D`` dimension of ``y``, ``M`` demonstrations.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..core.validation import check_positive_int
from .canonical import discrete_phase, time_grid
from ..mixtures.frames import Frames, block_diag_frames
from ..mixtures.tpgmm import TPGMM

__all__ = ["PhaseTPGMM", "phase_frames"]


def phase_frames(A: Tensor, b: Tensor, mask: Tensor | None = None):
    """Frames on ``[s, y]`` from frames on ``y``: A (..., P, D, D), b (..., P, D) ->
    ``Frames(blockdiag(1, A), (0, b), mask)`` with ``1 + D`` dimensions."""

    A = torch.as_tensor(A)
    b = torch.as_tensor(b, dtype=A.dtype, device=A.device)
    batch = torch.broadcast_shapes(A.shape[:-2], b.shape[:-1])
    one = torch.ones(*batch, 1, 1, dtype=A.dtype, device=A.device)
    A_aug = block_diag_frames([one, A.expand(*batch, *A.shape[-2:])])
    b_aug = torch.cat([torch.zeros(*batch, 1, dtype=A.dtype, device=A.device), b.expand(*batch, b.shape[-1])], -1)
    return Frames(A_aug, b_aug, mask)


class PhaseTPGMM(nn.Module):
    """TP-GMM of ``P(s, y)`` with the DMP phase ``s`` (5.2) as input, TP-GMR for ``P(y | s)``.

    Args:
        n_components: K.
        n_frames: P.
        n_dims: D (dimension of ``y``).
        alpha_x: decay of the canonical system (5.2) (default ``25 / 3``, as :class:`DMP`).
    """

    def __init__(self, n_components: int, n_frames: int, n_dims: int, alpha_x: float = 25.0 / 3,
                 dtype: torch.dtype | None = None, device=None):
        super().__init__()

        self.n_dims = check_positive_int(n_dims, "n_dims")
        if not (float(alpha_x) > 0):
            raise ValueError(f"alpha_x: must be > 0, got {alpha_x}")
        self.alpha_x = float(alpha_x)
        self.tp = TPGMM(n_components, n_frames, 1 + self.n_dims, dtype=dtype, device=device)
        self.register_buffer("tau", torch.ones((), dtype=dtype or torch.get_default_dtype(), device=device))

    def phase_data(self, demos: Sequence[Tensor], dt) -> tuple[Tensor, list[int], Tensor]:
        """``[s, y]`` rows of all demonstrations (N, 1 + D), their lengths and durations (M,)."""
        if isinstance(demos, Tensor):
            demos = list(demos) if demos.dim() == 3 else [demos]
        if len(demos) == 0:
            raise ValueError("demos: empty")
        dts = torch.as_tensor(dt, dtype=demos[0].dtype).reshape(-1)
        if dts.numel() not in (1, len(demos)):
            raise ValueError(f"dt: expected one value or one per demonstration ({len(demos)}), got {dts.numel()}")
        if not bool(torch.isfinite(dts).all()) or bool((dts <= 0).any()):
            raise ValueError("dt: must be finite and > 0")
        rows, lengths, taus = [], [], []
        for m, y in enumerate(demos):
            if y.dim() != 2 or y.shape[-1] != self.n_dims:
                raise ValueError(f"demos: demonstration {m} must be (T, {self.n_dims}), got {tuple(y.shape)}")
            if y.shape[0] < 2:
                raise ValueError(f"demos: demonstration {m} has fewer than 2 samples")
            if not bool(torch.isfinite(y).all()):
                raise ValueError(f"demos: demonstration {m} contains NaN or Inf")
            h = dts[m if dts.numel() > 1 else 0].to(y)
            tau = (y.shape[0] - 1) * h
            s = discrete_phase(time_grid(y.shape[0], h), tau, self.alpha_x)
            rows.append(torch.cat([s.unsqueeze(-1), y], -1))
            lengths.append(y.shape[0])
            taus.append(tau)
        return torch.cat(rows), lengths, torch.stack(taus)

    def fit(self, demos: Sequence[Tensor], dt, A: Tensor, b: Tensor, mask: Tensor | None = None, **fit_kwargs):
        """Fit on demonstrations ``demos`` (list of (T_m, D)) with per-demonstration frames on
        ``y``: A (M, P, D, D), b (M, P, D), mask (M, P). ``fit_kwargs`` go to ``TPGMM.fit``
        (``init``, ``max_iter``, ``e_step``, ...). Returns ``self``."""
        X, lengths, taus = self.phase_data(demos, dt)
        frames = phase_frames(A, b, mask)
        if frames.batch_shape != (len(lengths),):
            raise ValueError(f"A: expected frames per demonstration, leading dim {len(lengths)}, "
                             f"got batch shape {tuple(frames.batch_shape)}")
        self.tp.fit(X, frames, lengths=lengths, **fit_kwargs)
        with torch.no_grad():
            self.tau.copy_(taus.mean())
        return self

    def phase(self, n_steps: int, dt, tau=None) -> Tensor:
        """Phase on the reproduction grid (T,), (5.2) in closed form."""
        tau = self.tau if tau is None else torch.as_tensor(tau, dtype=self.tau.dtype)
        return discrete_phase(time_grid(n_steps, torch.as_tensor(dt, dtype=self.tau.dtype)), tau, self.alpha_x)

    def reproduce(self, A: Tensor, b: Tensor, n_steps: int, dt, tau=None, mask: Tensor | None = None,
                  covariance_type: str = "moment") -> tuple[Tensor, Tensor]:
        """TP-GMR ``P(y | s)`` for new frames A (P, D, D), b (P, D) (or moving: (T, P, ...)):
        mean (T, D), covariance (T, D, D). ``tau`` (default the mean demonstration duration)
        sets the reproduction's duration through the phase."""
        n_steps = check_positive_int(n_steps, "n_steps")
        s = self.phase(n_steps, dt, tau)
        frames = phase_frames(A, b, mask)
        return self.tp.regress(s.unsqueeze(-1), frames, [0], list(range(1, 1 + self.n_dims)),
                               covariance_type=covariance_type)
