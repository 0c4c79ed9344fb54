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

A batch of B independent phase TP-GMMs (``PhaseTPGMM(K, P, D, batch_shape=(B,))``, on
:class:`~torch_tpgmm.TPGMM`'s batch of skills, :mod:`torch_tpgmm.mixtures.tpgmm_batch`) is fitted
in one call on demonstrations ``(B, T_m, D)`` whose lengths and sampling steps the members share
(so they share the phase of every datapoint and the mean duration ``tau``), with frames
``A (B, M, P, D, D)``, ``b (B, M, P, D)``; each member stops on its own, so member ``i`` equals the
fit of its demonstrations alone; :meth:`PhaseTPGMM.reproduce` then returns every member's
``P(y | s)``.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..core.estimator import Estimator
from ..core.validation import check_float, check_positive_int
from ..mixtures.em import EM_PARAMS, MAX_ITER, N_ITER_NO_CHANGE
from .canonical import discrete_phase, time_grid
from ..mixtures.frames import Frames, block_diag_frames
from ..mixtures.tpgmm import TPGMM

__all__ = ["PhaseTPGMM", "phase_frames"]


def phase_frames(A: Tensor, b: Tensor, mask: Tensor | None = None):
    """Frames on ``[s, y]`` from frames on ``y``: ``Frames(blockdiag(1, A), (0, b), mask)``
    (the phase passes through every frame, as time does in 3.2.1).

    Parameters
    ----------
    A : Tensor (..., P, D, D)
    b : Tensor (..., P, D)
    mask : Tensor (..., P) of bool, optional

    Returns
    -------
    Frames
        ``A (..., P, 1 + D, 1 + D)``, ``b (..., P, 1 + D)``.

    Raises
    ------
    ValueError
        As :class:`~torch_tpgmm.Frames` (naming ``A``, ``b`` or ``mask``).
    """

    A = torch.as_tensor(A)
    b = torch.as_tensor(b, dtype=A.dtype, device=A.device)
    batch = torch.broadcast_shapes(A.shape[:-2], b.shape[:-1])
    one = torch.ones(*batch, 1, 1, dtype=A.dtype, device=A.device)
    A_aug = block_diag_frames([one, A.expand(*batch, *A.shape[-2:])])
    b_aug = torch.cat([torch.zeros(*batch, 1, dtype=A.dtype, device=A.device), b.expand(*batch, b.shape[-1])], -1)
    return Frames(A_aug, b_aug, mask)


class PhaseTPGMM(Estimator, nn.Module):
    """TP-GMM of ``P(s, y)`` with the DMP phase ``s`` (5.2) as input, TP-GMR (3.8)-(3.9) for
    ``P(y | s)`` (thesis 3.4).

    Parameters
    ----------
    n_components : int
        K.
    n_frames : int
        P.
    n_dims : int
        D (dimension of ``y``).
    alpha_x : float, default 25 / 3
        Decay of the canonical system (5.2), as :class:`DMP`; > 0.
    e_step, init, max_iter, tol, reg_covar, n_init, n_iter_no_change, keep, random_state, progress
        The hyperparameters of the TP-GMM (:class:`torch_tpgmm.TPGMM`).
    batch_shape : tuple, default ()
        ``()`` (one model) or ``(B,)``: B independent models fitted in one call (the module
        docstring), as :class:`~torch_tpgmm.TPGMM`'s ``batch_shape``.
    dtype : torch.dtype, optional
    device : torch.device or str, optional

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    _structural_params = ("n_components", "n_frames", "n_dims", "batch_shape")

    def __init__(self, n_components: int, n_frames: int, n_dims: int, alpha_x: float = 25.0 / 3,
                 e_step: str = "thesis", init: str = "kbins", max_iter: int = MAX_ITER, tol: float = 1e-6,
                 reg_covar: float = 1e-6, n_init: int = 1, n_iter_no_change: int = N_ITER_NO_CHANGE,
                 keep: str = "best", random_state=None, progress: bool = False,
                 batch_shape: Sequence[int] = (), dtype: torch.dtype | None = None, device=None):
        super().__init__()
        self._configure(locals())

    def _tpgmm_params(self) -> dict:
        return {k: getattr(self, k) for k in ("e_step",) + EM_PARAMS}

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params["n_dims"] = check_positive_int(params["n_dims"], "n_dims")
        params["alpha_x"] = check_float(params["alpha_x"], "alpha_x", minimum=0.0, strict_minimum=True)
        # the TP-GMM's own checks (one place): n_components, n_frames and its hyperparameters
        tp = TPGMM._check_params(dict(
            n_components=params["n_components"], n_frames=params["n_frames"], n_features=1 + params["n_dims"],
            local_features=None, batch_shape=params["batch_shape"], **{k: params[k] for k in ("e_step",) + EM_PARAMS}))
        params.update({k: tp[k] for k in ("n_components", "n_frames", "e_step", "batch_shape") + EM_PARAMS})
        return params

    def _build(self, dtype, device) -> None:
        self.tp = TPGMM(self.n_components, self.n_frames, 1 + self.n_dims, **self._tpgmm_params(),
                        batch_shape=self.batch_shape, dtype=dtype, device=device)
        self.register_buffer("tau", torch.ones((), dtype=dtype, device=device))

    def set_params(self, **params) -> "PhaseTPGMM":
        """As :meth:`~torch_tpgmm.core.estimator.Estimator.set_params`; the TP-GMM's hyperparameters follow.

        Parameters
        ----------
        **params
            Constructor arguments.

        Returns
        -------
        self
        """
        super().set_params(**params)
        self.tp.set_params(**self._tpgmm_params())
        return self

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the parameters."""
        return self.tau.dtype

    @property
    def _fitted(self) -> bool:  # fitted when its TP-GMM is
        return self.tp.is_fitted

    @_fitted.setter
    def _fitted(self, value) -> None:
        pass

    def phase_data(self, demos: Sequence[Tensor], dt) -> tuple[Tensor, list[int], Tensor]:
        """``[s, y]`` rows of all demonstrations, each indexed by its own phase (5.2) over its duration.

        Parameters
        ----------
        demos : sequence of Tensor (*b, T_m, D), or Tensor (*b, M, T, D) or (*b, T, D)
            At least 2 samples each, finite; ``b`` the model's ``batch_shape`` (the members share
            the lengths).
        dt : float or sequence of float
            Sampling step: one value or one per demonstration, > 0 (shared by the members).

        Returns
        -------
        X : Tensor (*b, N, 1 + D)
        lengths : list of int
        taus : Tensor (M,)
            The durations (shared by the members).

        Raises
        ------
        ValueError
            Naming ``demos`` or ``dt``.
        """
        nb = len(self.batch_shape)
        if isinstance(demos, Tensor):
            demos = list(demos.unbind(nb)) if demos.dim() == nb + 3 else [demos]
        if len(demos) == 0:
            raise ValueError("demos: empty")
        dts = torch.as_tensor(dt, dtype=demos[0].dtype).reshape(-1)
        if dts.numel() not in (1, len(demos)):
            raise ValueError(f"dt: expected one value or one per demonstration ({len(demos)}), got {dts.numel()}")
        if not bool(torch.isfinite(dts).all()) or bool((dts <= 0).any()):
            raise ValueError("dt: must be finite and > 0")
        rows, lengths, taus = [], [], []
        for m, y in enumerate(demos):
            if not torch.is_tensor(y) or y.dim() != nb + 2 or y.shape[:nb] != self.batch_shape \
                    or y.shape[-1] != self.n_dims:
                want = "(" + "".join(f"{n}, " for n in self.batch_shape) + f"T, {self.n_dims})"
                got = tuple(y.shape) if torch.is_tensor(y) else type(y).__name__
                raise ValueError(f"demos: demonstration {m} must be {want}, got {got}")
            if y.shape[-2] < 2:
                raise ValueError(f"demos: demonstration {m} has fewer than 2 samples")
            if not bool(torch.isfinite(y).all()):
                raise ValueError(f"demos: demonstration {m} contains NaN or Inf")
            h = dts[m if dts.numel() > 1 else 0].to(y)
            T = y.shape[-2]
            tau = (T - 1) * h
            s = discrete_phase(time_grid(T, h), tau, self.alpha_x)
            rows.append(torch.cat([s.unsqueeze(-1).expand(*y.shape[:-1], 1), y], -1))
            lengths.append(T)
            taus.append(tau)
        return torch.cat(rows, -2), lengths, torch.stack(taus)

    def fit(self, demos: Sequence[Tensor], A: Tensor, b: Tensor, mask: Tensor | None = None, *, dt) -> "PhaseTPGMM":
        """Fit the TP-GMM on the phase-indexed demonstrations with per-demonstration frames on ``y``.

        Parameters
        ----------
        demos : sequence of Tensor (*b, T_m, D)
            ``b`` the model's ``batch_shape`` (empty for one model; the members share the lengths).
        A : Tensor (*b, M, P, D, D)
        b : Tensor (*b, M, P, D)
        mask : Tensor (*b, M, P) of bool, optional
        dt : float or sequence of float
            Sampling step(s), shared by the members.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``demos``, ``dt``, ``A`` (not one set of frames per demonstration) or as
            :meth:`TPGMM.fit`.
        """
        X, lengths, taus = self.phase_data(demos, dt)
        frames = phase_frames(A, b, mask)
        if frames.batch_shape != (*self.batch_shape, len(lengths)):
            raise ValueError(f"A: expected frames per demonstration, leading dims {(*self.batch_shape, len(lengths))}, "
                             f"got batch shape {tuple(frames.batch_shape)}")
        self.tp.fit(X, frames, lengths=lengths)
        with torch.no_grad():
            self.tau.copy_(taus.mean())
        return self

    def phase(self, n_steps: int, dt, tau=None) -> Tensor:
        """Phase on the reproduction grid, (5.2) in closed form.

        Parameters
        ----------
        n_steps : int
        dt : float or Tensor ()
        tau : float or Tensor (), optional
            Default the mean demonstration duration.

        Returns
        -------
        Tensor (n_steps,)
        """
        tau = self.tau if tau is None else torch.as_tensor(tau, dtype=self.tau.dtype)
        return discrete_phase(time_grid(n_steps, torch.as_tensor(dt, dtype=self.tau.dtype)), tau, self.alpha_x)

    def reproduce(self, A: Tensor, b: Tensor, n_steps: int, dt, tau=None, mask: Tensor | None = None, *,
                  covariance: str = "moment_matching") -> tuple[Tensor, Tensor]:
        """TP-GMR ``P(y | s)`` (3.8)-(3.9) for new frames.

        Parameters
        ----------
        A : Tensor (*b, P, D, D) or (*b, T, P, D, D)
            Fixed or moving frames on ``y``; ``b`` the model's ``batch_shape``.
        b : Tensor (*b, P, D) or (*b, T, P, D)
        n_steps : int
            T, positive.
        dt : float
            Time step.
        tau : float, optional
            Sets the reproduction's duration through the phase (default the mean demonstration duration).
        mask : Tensor (*b, P) or (*b, T, P) of bool, optional
        covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"

        Returns
        -------
        mean : Tensor (*b, T, D)
        covariance : Tensor (*b, T, D, D)

        Raises
        ------
        ValueError
            Naming ``n_steps`` or as :meth:`TPGMM.regress`.
        """
        n_steps = check_positive_int(n_steps, "n_steps")
        s = self.phase(n_steps, dt, tau)
        frames = phase_frames(A, b, mask)
        return self.tp.regress(s.unsqueeze(-1), frames, [0], list(range(1, 1 + self.n_dims)),
                               covariance=covariance)
