"""Statistical dynamical systems: virtual spring-damper systems driven by TP-GMR (thesis 3.3, (3.14)-(3.19)).

The end effector is a unit virtual mass pulled by a spring towards a moving attractor
``y_hat`` and damped (3.15):

    x'' = K^P (y_hat - x) - kV x'                                              (3.15)

**Learning.** Each demonstration ``x, x', x''`` is turned into the attractor path that
would have produced it with a diagonal stiffness ``kP`` and damping ``kV``
(:func:`attractor_path`):

    y = x'' / kP + x' kV / kP + x

and a TP-GMM is fitted on ``[t, y]`` (time-driven) or ``[o, y]`` (time-invariant: the input
is, e.g., an object's position) with the task's candidate frames (3.3, Fig. 3.8).

**Reproduction.** At each step TP-GMR gives ``N(y_hat, Sigma_hat)`` of the attractor given
the input; the stiffness comes from the GMR covariance by the bounded mapping of
:func:`~torch_tpgmm.dynamics.stiffness.stiffness_from_covariance`:

    K^P = V diag(k) V^T,   k = kP_min (kP_max / kP_min)^s,
    s = clamp((log lambda - log lambda_lo) / (log lambda_hi - log lambda_lo), 0, 1)

with ``V``, ``lambda`` the eigenvectors / eigenvalues of the precision ``Sigma_hat^{-1}`` and
``[lambda_lo, lambda_hi]`` the range of precision eigenvalues met along the
demonstrations (``mapping="log"``, default: log-linear;
with the default bounds ``kP / 2``, ``2 kP`` the middle of the range gets ``kP``).
``mapping="linear"``: ``k = kP_min + (kP_max - kP_min) s``, ``s = clamp((lambda - lambda_lo) /
(lambda_hi - lambda_lo), 0, 1)``. Consistent
demonstrations give stiff springs, variable ones soft springs; ``K^P`` is always
symmetric with eigenvalues in ``[kP_min, kP_max]``. ``stiffness="constant"`` uses ``kP I``,
the exact inverse of the attractor transform. Where ``K^P != kP`` the reproduction departs
from the demonstrations (the attractor was computed for ``kP``), as in the thesis; on the
clapping task of :mod:`torch_tpgmm.datasets.bimanual` the hand-distance error is ~0.013 with the
default mapping and ~0.003 with ``"constant"`` (amplitude 0.34).

**Integration (stated).** Semi-implicit (symplectic) Euler with the attractor and the
stiffness held over each step (``substeps`` sub-steps of ``dt / substeps``):
``x'' = K (y_hat - x) - kV x' + u``, ``x' <- x' + h x''``, ``x <- x + h x'``. Stable for
``h sqrt(kP_max) < ~1.5`` and ``h kV < 2`` (checked). The loop over time is inherent (closed
loop: the state feeds back); each step is a few batched tensor ops over any number of
rollouts. For a single hand the attractor does not depend on the state, so TP-GMR for
all steps and rollouts is one batched call before the loop.

**Perturbations.** ``perturbation (..., T, d)``: an extra acceleration (a force on the unit
mass) at each step, e.g. :func:`push` (a constant push during a time window).

**Bimanual coupling (3.16)-(3.19)** lives in :mod:`torch_tpgmm.dynamics.bimanual` (:class:`~torch_tpgmm.dynamics.bimanual.BimanualSystem`): two hands, each with its own
spring-damper system and TP-GMM whose last candidate frame is the *other hand*,
``A = blockdiag(I_in, R_other)``, ``b = (0, x_other)`` (3.17)/(3.19), built at every step from
the other hand's current state; both hands are integrated jointly, so pushing one hand
moves the other where the demonstrations coupled them.

Shapes: ``d`` output (position) dimensions, ``Di`` input dimensions, ``D = Di + d``; ``T``
steps; ``...`` leading dims of independent rollouts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor, nn

from ..core.persistence import PersistentModel
from ..mixtures.frames import Frames
from ..mixtures.tpgmm import TPGMM
from ..core.validation import check_positive_float, check_positive_int, check_tensor, check_lengths
from ..dmp.forcing import finite_differences
from .stiffness import MAPPINGS, _check_range, precision_eigen, precision_range_of, stiffness_from_eigen

__all__ = [
    "attractor_path",
    "demonstration_attractors",
    "push",
    "Rollout",
    "SpringDamperSystem",
]

# ----------------------------------------------------------------------------- pieces
def _gain(v, name: str, like: Tensor) -> Tensor:
    g = torch.as_tensor(v, dtype=like.dtype, device=like.device)
    if not bool(torch.isfinite(g).all()) or bool((g <= 0).any()):
        raise ValueError(f"{name}: must be positive and finite, got {v!r}")
    return g


def attractor_path(x: Tensor, xd: Tensor, xdd: Tensor, kP, kV) -> Tensor:
    """Virtual attractor of each datapoint (3.15): ``y = xdd / kP + xd kV / kP + x``. Differentiable.

    Parameters
    ----------
    x : Tensor (..., d)
        Positions.
    xd : Tensor (..., d)
        Velocities.
    xdd : Tensor (..., d)
        Accelerations.
    kP : float or Tensor (d,)
        Stiffness gain(s), > 0.
    kV : float or Tensor (d,)
        Damping gain(s), > 0.

    Returns
    -------
    Tensor (..., d)
        The attractor ``y``.

    Raises
    ------
    ValueError
        If the shapes differ or a gain is not positive.
    """
    x = check_tensor(x, "x")
    xd = check_tensor(xd, "xd", x.dtype)
    xdd = check_tensor(xdd, "xdd", x.dtype)
    if xd.shape != x.shape or xdd.shape != x.shape:
        raise ValueError(f"xd, xdd: shapes {tuple(xd.shape)}, {tuple(xdd.shape)} must equal x's {tuple(x.shape)}")
    kP = _gain(kP, "kP", x)
    kV = _gain(kV, "kV", x)
    return xdd / kP + xd * (kV / kP) + x


def demonstration_attractors(x: Tensor, *, lengths: Sequence[int], dt: float, kP, kV) -> tuple[Tensor, Tensor, Tensor]:
    """Attractor paths (3.15) of stacked demonstrations.

    Velocities and accelerations by second-order finite differences within each demonstration.

    Parameters
    ----------
    x : Tensor (N, d)
        Positions of all demonstrations, stacked.
    lengths : sequence of int
        Samples per demonstration (each >= 3).
    dt : float
        Sampling step (s).
    kP : float or Tensor (d,)
        Stiffness gain(s).
    kV : float or Tensor (d,)
        Damping gain(s).

    Returns
    -------
    y : Tensor (N, d)
        Attractors.
    xd : Tensor (N, d)
        Velocities.
    xdd : Tensor (N, d)
        Accelerations.

    Raises
    ------
    ValueError
        Naming the argument, on bad shapes, lengths or gains.
    """

    x = check_tensor(x, "x")
    if x.dim() != 2:
        raise ValueError(f"x: expected (N, d), got {tuple(x.shape)}")
    lens = check_lengths(lengths, x.shape[0])
    if min(lens) < 3:
        raise ValueError(f"lengths: every demonstration needs >= 3 samples to differentiate, got {min(lens)}")
    dt = check_positive_float(dt, "dt")
    vel, acc = [], []
    for xm in torch.split(x, lens):  # a loop over demonstrations (not over time)
        v, a = finite_differences(xm, torch.tensor(dt, dtype=x.dtype))
        vel.append(v)
        acc.append(a)
    xd, xdd = torch.cat(vel), torch.cat(acc)
    return attractor_path(x, xd, xdd, kP, kV), xd, xdd


def push(n_steps: int, dt: float, start: float, duration: float, acceleration, dtype=None, device=None) -> Tensor:
    """A push: a constant extra acceleration during ``[start, start + duration)``, zero elsewhere.

    Parameters
    ----------
    n_steps : int
        Number of steps ``T``.
    dt : float
        Time step (s).
    start : float
        Start of the push (s).
    duration : float
        Its duration (s), > 0.
    acceleration : array-like (d,) or (..., d)
        The extra acceleration (m/s^2), one per rollout when batched.
    dtype : torch.dtype or None, default None
    device : torch.device or None, default None

    Returns
    -------
    Tensor (..., T, d)

    Raises
    ------
    ValueError
        Naming the argument, on non-positive sizes or a non-finite acceleration.
    """
    n_steps = check_positive_int(n_steps, "n_steps")
    dt = check_positive_float(dt, "dt")
    duration = check_positive_float(duration, "duration")
    a = torch.as_tensor(acceleration, dtype=dtype or torch.get_default_dtype(), device=device)
    if a.dim() == 0 or not bool(torch.isfinite(a).all()):
        raise ValueError(f"acceleration: expected a finite (..., d) tensor, got {acceleration!r}")
    t = dt * torch.arange(n_steps, dtype=a.dtype, device=a.device)
    on = ((t >= start - 1e-9 * dt) & (t < start + duration - 1e-9 * dt)).to(a.dtype)
    return on[:, None] * a.unsqueeze(-2)


@dataclass
class Rollout:
    """State trajectory of a reproduction, at ``t_n = n dt``.

    Attributes
    ----------
    x : Tensor (..., T, d)
        Position.
    xd : Tensor (..., T, d)
        Velocity.
    xdd : Tensor (..., T, d)
        Acceleration.
    attractor : Tensor (..., T, d)
        The attractor ``y_hat`` (TP-GMR mean).
    covariance : Tensor (..., T, d, d)
        The TP-GMR covariance.
    stiffness : Tensor (..., T, d, d)
        The stiffness ``K^P``.
    t : Tensor (T,)
        Time stamps (s).
    """

    x: Tensor
    xd: Tensor
    xdd: Tensor
    attractor: Tensor
    covariance: Tensor
    stiffness: Tensor
    t: Tensor


# ----------------------------------------------------------------------------- one arm
class SpringDamperSystem(PersistentModel, nn.Module):
    """A virtual spring-damper system (3.15) driven by a TP-GMM on ``[input, y]``.

    ``x'' = K^P (y_hat - x) - kV x'``, with the attractor ``y_hat`` and the stiffness ``K^P`` (from
    the precision) given by TP-GMR at every step.

    Parameters
    ----------
    model : TPGMM
        A fitted TP-GMM on rows ``[input (Di), y (d)]``, inputs first.
    n_inputs : int, default 1
        ``Di`` (1 for time-driven; e.g. 2 or 3 for an object's position).
    kP : float, default 100.0
        The gain used to turn demonstrations into attractors (3.15) (1/s^2).
    kV : float or None, default None
        The damping gain (1/s); default ``2 sqrt(kP)`` (critically damped with ``K = kP``).
    kP_min : float or None, default None
        Smallest stiffness of the reproduction (default ``kP / 2``).
    kP_max : float or None, default None
        Largest stiffness of the reproduction (default ``2 kP``).
    stiffness : {"precision", "constant"}, default "precision"
        ``K^P`` from the precision (:func:`stiffness_from_covariance`) or ``kP I``.
    mapping : {"log", "linear"}, default "log"
        Normalisation of the precision.
    precision_range : (float, float) or None, default None
        ``(lambda_lo, lambda_hi)``; None: set by :meth:`calibrate` (done by
        :meth:`from_demonstrations`), else taken per rollout from its own covariances.

    Raises
    ------
    ValueError
        Naming the argument: ``model`` not a TP-GMM, ``n_inputs`` leaving no output, gains not
        positive, ``kP_min > kP_max``, an unknown ``stiffness`` or ``mapping``.
    """

    # saving / loading (PersistentModel): the TP-GMM's and the gains' configuration, the
    # calibrated precision range (set by calibrate, so an attribute of the fit) and the TP-GMM
    _fitted_attrs = ("precision_range",)

    @property
    def _fitted(self) -> bool:  # fitted when its TP-GMM is
        return self.model.is_fitted

    @_fitted.setter
    def _fitted(self, value) -> None:
        pass

    def _config(self) -> dict:
        return dict(model=self.model._config(), n_inputs=self.n_inputs, kP=self.kP, kV=self.kV, kP_min=self.kP_min,
                    kP_max=self.kP_max, stiffness=self.stiffness_mode, mapping=self.mapping)

    @classmethod
    def _from_config(cls, config: dict, dtype):
        config = dict(config)
        return cls(TPGMM._from_config(config.pop("model"), dtype), **config)

    def set_extra_state(self, state) -> None:
        """Restore the extra state of a ``state_dict`` (hyperparameters and the precision range).

        Parameters
        ----------
        state : dict
            The ``_extra_state`` entry.

        Raises
        ------
        ValueError
            If ``state`` does not belong to a matching model.
        """
        super().set_extra_state(state)
        if self.precision_range is not None:
            self.precision_range = _check_range(self.precision_range, "state_dict: precision_range")

    def __init__(self, model: TPGMM, n_inputs: int = 1, kP: float = 100.0, kV: float | None = None,
                 kP_min: float | None = None, kP_max: float | None = None, stiffness: str = "precision",
                 mapping: str = "log", precision_range=None):
        super().__init__()
        if not isinstance(model, TPGMM):
            raise ValueError(f"model: expected a torch_tpgmm.TPGMM, got {type(model).__name__}")
        self.model = model
        self.n_inputs = check_positive_int(n_inputs, "n_inputs")
        if self.n_inputs >= model.n_features:
            raise ValueError(f"n_inputs: {n_inputs} leaves no output dimension in a model of D={model.n_features}")
        self.kP = check_positive_float(kP, "kP")
        self.kV = check_positive_float(kV, "kV") if kV is not None else 2.0 * math.sqrt(self.kP)
        self.kP_min = check_positive_float(kP_min, "kP_min") if kP_min is not None else 0.5 * self.kP
        self.kP_max = check_positive_float(kP_max, "kP_max") if kP_max is not None else 2.0 * self.kP
        if self.kP_min > self.kP_max:
            raise ValueError(f"kP_min: {self.kP_min} > kP_max={self.kP_max}")
        if stiffness not in ("precision", "constant"):
            raise ValueError(f"stiffness: expected 'precision' or 'constant', got {stiffness!r}")
        if mapping not in MAPPINGS:
            raise ValueError(f"mapping: expected one of {MAPPINGS}, got {mapping!r}")
        self.stiffness_mode, self.mapping = stiffness, mapping
        self.precision_range = None
        if precision_range is not None:
            self.precision_range = _check_range(precision_range)

    # ------------------------------------------------------------------ dims
    @property
    def input_dims(self) -> list:
        """The TP-GMM's input dimensions, ``[0, ..., Di - 1]``."""
        return list(range(self.n_inputs))

    @property
    def output_dims(self) -> list:
        """The TP-GMM's output dimensions, ``[Di, ..., D - 1]``."""
        return list(range(self.n_inputs, self.model.n_features))

    @property
    def n_outputs(self) -> int:
        """``d``, the number of output (position) dimensions."""
        return self.model.n_features - self.n_inputs

    @property
    def dtype(self):
        """The TP-GMM's dtype."""
        return self.model.dtype

    # ------------------------------------------------------------------ learning
    @classmethod
    def from_demonstrations(cls, inputs: Tensor, x: Tensor, frames: Frames, *, lengths: Sequence[int], dt: float,
                            n_components: int, kP: float = 100.0, kV: float | None = None,
                            model_options: dict | None = None, **options) -> "SpringDamperSystem":
        """Fit the TP-GMM on ``[inputs, y]``, ``y`` the attractor path (3.15) of ``x``.

        Calibrates the precision range on the demonstrations.

        Parameters
        ----------
        inputs : Tensor (N, Di) or (N,)
            Driving inputs (time stamps, or an object's position).
        x : Tensor (N, d)
            Demonstrated positions.
        frames : Frames
            Frames of dimension ``D = Di + d`` with batch ``(N,)`` (or ``(M,)``, one set per
            demonstration).
        lengths : sequence of int
            Samples per demonstration (each >= 3).
        dt : float
            Sampling step (s).
        n_components : int
            K of the TP-GMM.
        kP : float, default 100.0
            Gain of (3.15).
        kV : float or None, default None
            Damping gain (default ``2 sqrt(kP)``).
        model_options : dict or None, default None
            Hyperparameters of the :class:`~torch_tpgmm.TPGMM` (its constructor's: ``e_step``,
            ``init`` (default ``"kbins"``), ``max_iter``, ``reg_covar``, ...).
        **options
            Passed on to the constructor.

        Returns
        -------
        SpringDamperSystem

        Raises
        ------
        ValueError
            Naming the argument, on bad shapes or values.
        """
        inputs = check_tensor(inputs, "inputs")
        if inputs.dim() == 1:
            inputs = inputs.unsqueeze(-1)
        x = check_tensor(x, "x", inputs.dtype)
        if inputs.dim() != 2 or x.dim() != 2 or inputs.shape[0] != x.shape[0]:
            raise ValueError(f"inputs, x: expected (N, Di) and (N, d) with the same N, got "
                             f"{tuple(inputs.shape)} and {tuple(x.shape)}")
        kV_ = kV if kV is not None else 2.0 * math.sqrt(check_positive_float(kP, "kP"))
        y, _, _ = demonstration_attractors(x, lengths=lengths, dt=dt, kP=kP, kV=kV_)
        Di, d = inputs.shape[1], x.shape[1]
        if not isinstance(frames, Frames):
            raise ValueError(f"frames: expected a torch_tpgmm.Frames, got {type(frames).__name__}")
        if model_options is not None and not isinstance(model_options, dict):
            raise ValueError(f"model_options: expected a dict of TPGMM hyperparameters, got {type(model_options).__name__}")
        model = TPGMM(n_components, frames.n_frames, Di + d, **{"init": "kbins", **(model_options or {})},
                      dtype=x.dtype, device=x.device)
        model.fit(torch.cat([inputs, y], -1), frames, lengths=list(lengths))
        system = cls(model, n_inputs=Di, kP=kP, kV=kV_, **options)
        if system.precision_range is None:
            system.calibrate(inputs, frames if frames.batch_shape == (x.shape[0],) else frames.repeat_interleave(lengths))
        return system

    @torch.no_grad()
    def calibrate(self, inputs: Tensor, frames: Frames) -> tuple:
        """Set ``precision_range`` from the TP-GMR covariances at given inputs and frames.

        Parameters
        ----------
        inputs : Tensor (N, Di)
            Inputs, e.g. the demonstrations'.
        frames : Frames
            Batch ``(N,)`` or ``()``.

        Returns
        -------
        (float, float)
            The new ``precision_range``: smallest and largest precision eigenvalue.
        """
        _, cov = self.model.regress(self._inputs(inputs), frames, self.input_dims, self.output_dims)
        self.precision_range = precision_range_of(cov)
        return self.precision_range

    # ------------------------------------------------------------------ reproduction pieces
    def _inputs(self, inputs: Tensor) -> Tensor:
        inputs = check_tensor(inputs, "inputs", self.dtype)
        if inputs.dim() >= 1 and inputs.shape[-1] != self.n_inputs and self.n_inputs == 1:
            inputs = inputs.unsqueeze(-1)
        if inputs.dim() < 1 or inputs.shape[-1] != self.n_inputs:
            raise ValueError(f"inputs: expected (..., T, {self.n_inputs}), got {tuple(inputs.shape)}")
        return inputs

    def _step_inputs(self, n_steps: int, dt: float, inputs: Tensor | None) -> tuple[Tensor, Tensor]:
        """Time stamps ``t = n dt`` (T,) and the checked driving inputs (..., T, Di) (default
        ``t[:, None]``, for a time-driven model)."""
        t = dt * torch.arange(n_steps, dtype=self.dtype, device=self.model.means.device)
        if inputs is None:
            if self.n_inputs != 1:
                raise ValueError("inputs: required for a model whose input is not time")
            inputs = t[:, None]
        inputs = self._inputs(inputs)
        if inputs.shape[-2] != n_steps:
            raise ValueError(f"inputs: expected {n_steps} steps along dim -2, got {inputs.shape[-2]}")
        return t, inputs

    def attractor(self, inputs: Tensor, frames: Frames) -> tuple[Tensor, Tensor]:
        """TP-GMR of the attractor (3.8)-(3.9).

        Parameters
        ----------
        inputs : Tensor (..., T, Di)
            Driving inputs.
        frames : Frames
            Batch ``(..., T)`` or ``()``. A TP-GMM with ``batch_shape=(B,)`` (a batch of skills)
            takes inputs (T, Di) or (B, T, Di) and frames (), (T,), (B,) or (B, T), and returns
            ``(B, T, d)`` / ``(B, T, d, d)``: one batched TP-GMR for every skill and step.

        Returns
        -------
        attractor : Tensor (..., T, d)
            ``y_hat``.
        covariance : Tensor (..., T, d, d)
            ``Sigma_hat``.

        Raises
        ------
        ValueError
            If ``frames`` is not a ``Frames`` or its batch does not broadcast with ``inputs``.
        """
        inputs = self._inputs(inputs)
        if not isinstance(frames, Frames):
            raise ValueError(f"frames: expected a torch_tpgmm.Frames, got {type(frames).__name__}")
        fb = frames.batch_shape
        if fb and not self.model.batch_shape:  # x_in must carry every leading dim of the frames
            # (a batch of skills broadcasts its queries itself: mixtures.tpgmm_batch.regress)
            try:
                B = torch.broadcast_shapes(fb, inputs.shape[:-1])
            except RuntimeError:
                raise ValueError(f"inputs: leading shape {tuple(inputs.shape[:-1])} does not broadcast with the "
                                 f"frames' {tuple(fb)}") from None
            inputs = inputs.expand(*B, inputs.shape[-1])
        return self.model.regress(inputs, frames, self.input_dims, self.output_dims)

    def stiffness(self, covariance: Tensor) -> Tensor:
        """The stiffness ``K^P`` from GMR covariances (the constructor's mapping).

        Parameters
        ----------
        covariance : Tensor (..., d, d)
            GMR covariances.

        Returns
        -------
        Tensor (..., d, d)
            Symmetric, eigenvalues in ``[kP_min, kP_max]`` (``kP I`` with ``stiffness="constant"``).
        """
        if self.stiffness_mode == "constant":
            eye = torch.eye(covariance.shape[-1], dtype=covariance.dtype, device=covariance.device)
            return (self.kP * eye).expand(covariance.shape)
        # the gains, range and mapping were checked by the constructor; precision_range None: per
        # rollout, the range of its own covariances
        lam, V = precision_eigen(covariance)
        return stiffness_from_eigen(lam, V, self.kP_min, self.kP_max, self.precision_range, self.mapping)

    def _check_dt(self, dt, substeps: int) -> float:
        dt = check_positive_float(dt, "dt")
        h = dt / substeps
        kmax = self.kP if self.stiffness_mode == "constant" else self.kP_max
        if h * math.sqrt(kmax) > 1.5 or h * self.kV > 2.0:
            raise ValueError(f"dt: step {h:g} s is too long for kP_max={kmax:g}, kV={self.kV:g} "
                             f"(needs dt/substeps * sqrt(kP_max) <= 1.5 and dt/substeps * kV <= 2); use substeps")
        return dt

    def acceleration(self, x: Tensor, xd: Tensor, attractor: Tensor, stiffness: Tensor,
                     perturbation: Tensor | None = None) -> Tensor:
        """Acceleration (3.15): ``x'' = K^P (y_hat - x) - kV x' (+ u)``.

        Parameters
        ----------
        x : Tensor (..., d)
            Position.
        xd : Tensor (..., d)
            Velocity.
        attractor : Tensor (..., d)
            ``y_hat``.
        stiffness : Tensor (..., d, d)
            ``K^P``.
        perturbation : Tensor (..., d) or None, default None
            Extra acceleration ``u``.

        Returns
        -------
        Tensor (..., d)
        """
        a = (stiffness @ (attractor - x).unsqueeze(-1)).squeeze(-1) - self.kV * xd
        return a if perturbation is None else a + perturbation

    def integrate(self, attractor: Tensor, stiffness: Tensor, dt: float, x0: Tensor | None = None,
                  xd0: Tensor | None = None, perturbation: Tensor | None = None,
                  substeps: int = 1) -> tuple[Tensor, Tensor, Tensor]:
        """The closed loop of (3.15) for given attractors and stiffnesses (semi-implicit Euler).

        All leading dimensions broadcast (many rollouts at once).

        Parameters
        ----------
        attractor : Tensor (..., T, d)
            Attractor per step.
        stiffness : Tensor (..., T, d, d)
            Stiffness per step.
        dt : float
            Time step (s).
        x0 : Tensor (..., d) or None, default None
            Start position (default: the attractor at step 0).
        xd0 : Tensor (..., d) or None, default None
            Start velocity (default: at rest).
        perturbation : Tensor (..., T, d) or None, default None
            Extra acceleration per step.
        substeps : int, default 1
            Integration substeps per step.

        Returns
        -------
        x, xd, xdd : Tensor (..., T, d)
            Position, velocity, acceleration.

        Raises
        ------
        ValueError
            Naming the argument, on bad shapes, dtypes or values.
        """
        substeps = check_positive_int(substeps, "substeps")
        dt = self._check_dt(dt, substeps)
        y_hat = check_tensor(attractor, "attractor", self.dtype)
        K = check_tensor(stiffness, "stiffness", self.dtype)
        d = self.n_outputs
        if y_hat.dim() < 2 or y_hat.shape[-1] != d:
            raise ValueError(f"attractor: expected (..., T, {d}), got {tuple(y_hat.shape)}")
        n_steps = y_hat.shape[-2]
        if K.dim() < 3 or K.shape[-3:] != (n_steps, d, d):
            raise ValueError(f"stiffness: expected (..., {n_steps}, {d}, {d}), got {tuple(K.shape)}")
        x = y_hat[..., 0, :] if x0 is None else check_tensor(x0, "x0", self.dtype)
        xd = torch.zeros_like(x) if xd0 is None else check_tensor(xd0, "xd0", self.dtype)
        for name, v in (("x0", x), ("xd0", xd)):
            if v.dim() < 1 or v.shape[-1] != d:
                raise ValueError(f"{name}: expected (..., {d}), got {tuple(v.shape)}")
        u = None
        if perturbation is not None:
            u = check_tensor(perturbation, "perturbation", self.dtype)
            if u.dim() < 2 or u.shape[-2:] != (n_steps, d):
                raise ValueError(f"perturbation: expected (..., {n_steps}, {d}), got {tuple(u.shape)}")
        h = dt / substeps
        xs, xds, xdds = [], [], []
        for n in range(n_steps):  # closed loop: the state feeds back
            yn, Kn = y_hat[..., n, :], K[..., n, :, :]
            un = None if u is None else u[..., n, :]
            a = self.acceleration(x, xd, yn, Kn, un)
            xs.append(x)
            xds.append(xd)
            xdds.append(a)
            for s in range(substeps):
                if s:
                    a = self.acceleration(x, xd, yn, Kn, un)
                xd = xd + h * a
                x = x + h * xd
        X, XD, XDD = (torch.stack(torch.broadcast_tensors(*v), -2) for v in (xs, xds, xdds))
        return X, XD, XDD

    def rollout(self, n_steps: int, dt: float, frames: Frames, inputs: Tensor | None = None,
                x0: Tensor | None = None, xd0: Tensor | None = None, perturbation: Tensor | None = None,
                substeps: int = 1) -> Rollout:
        """Reproduce by integrating (3.15) for ``n_steps`` steps of ``dt``.

        One batched TP-GMR for every step, then the closed loop. Leading dimensions of ``x0``,
        ``inputs``, ``frames`` and ``perturbation`` broadcast: one call runs many rollouts.
        Differentiable w.r.t. ``x0``, ``xd0``, the perturbation, the frames and the model.

        Parameters
        ----------
        n_steps : int
            Number of steps ``T``.
        dt : float
            Time step (s).
        frames : Frames
            Batch ``(T,)`` (moving), ``()`` (fixed) or ``(..., T)`` (one set per rollout).
        inputs : Tensor (..., T, Di) or None, default None
            Driving input per step (default: time ``n dt``, for a time-driven model).
        x0 : Tensor (..., d) or None, default None
            Start position (default: the attractor at step 0).
        xd0 : Tensor (..., d) or None, default None
            Start velocity (default: at rest).
        perturbation : Tensor (..., T, d) or None, default None
            Extra acceleration per step (e.g. :func:`push`).
        substeps : int, default 1
            Integration substeps per step.

        Returns
        -------
        Rollout

        Raises
        ------
        ValueError
            Naming the argument, on bad shapes or values.
        """
        n_steps = check_positive_int(n_steps, "n_steps")
        substeps = check_positive_int(substeps, "substeps")
        dt = self._check_dt(dt, substeps)
        t, inputs = self._step_inputs(n_steps, dt, inputs)
        y_hat, cov = self.attractor(inputs, frames)  # one batched TP-GMR for every step
        K = self.stiffness(cov)
        X, XD, XDD = self.integrate(y_hat, K, dt, x0, xd0, perturbation, substeps)
        return Rollout(x=X, xd=XD, xdd=XDD, attractor=y_hat, covariance=cov, stiffness=K, t=t)

    def extra_repr(self) -> str:
        """The hyperparameters, for ``repr``.

        Returns
        -------
        str
        """
        return (f"n_inputs={self.n_inputs}, kP={self.kP}, kV={self.kV}, kP_range=({self.kP_min}, {self.kP_max}), "
                f"stiffness={self.stiffness_mode!r}, mapping={self.mapping!r}, precision_range={self.precision_range}")
