"""What the PyBullet harness records: pushes, executions, demonstrations, and reference resampling.

Plain numpy containers (one row per simulation step) shared by :mod:`torch_tpgmm.sim` and the
task layer; no PyBullet here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Sequence, Tuple

import numpy as np

__all__ = ["Push", "Execution", "Demonstration", "resample"]


def resample(y, dt_in: float, n_out: int, dt_out: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A reference sampled every ``dt_in`` as position, velocity, acceleration at ``n_out`` times ``k dt_out``.

    Finite differences on the input grid, then linear interpolation; held constant, with zero
    velocity and acceleration, after the end.

    Parameters
    ----------
    y : array-like (T, ...)
        The reference, ``T >= 2`` samples.
    dt_in : float
        Its sampling step (s).
    n_out : int
        Number of output samples.
    dt_out : float
        Output step (s).

    Returns
    -------
    y, yd, ydd : numpy.ndarray (n_out, ...)

    Raises
    ------
    ValueError
        If ``y`` has fewer than 2 samples.
    """
    y = np.asarray(y, dtype=np.float64)
    T = y.shape[0]
    if T < 2:
        raise ValueError("trajectory: needs at least 2 samples")
    yd = np.gradient(y, dt_in, axis=0)
    ydd = np.gradient(yd, dt_in, axis=0)
    t_in = np.arange(T) * dt_in
    t_out = np.arange(n_out) * dt_out
    u = np.clip(t_out / dt_in, 0, T - 1)
    i0 = np.minimum(np.floor(u).astype(int), T - 2)
    a = (u - i0).reshape((-1,) + (1,) * (y.ndim - 1))
    after = (t_out > t_in[-1] + 1e-12).reshape(a.shape)
    out = []
    for z, zero_after in ((y, False), (yd, True), (ydd, True)):
        v = (1 - a) * z[i0] + a * z[i0 + 1]
        if zero_after:
            v = np.where(after, 0.0, v)
        out.append(v)
    return out[0], out[1], out[2]


@dataclass
class Push:
    """An external force on a link, for ``t_start <= t < t_end``.

    Attributes
    ----------
    link : str
        The link (the force acts at its frame origin).
    force : sequence of 3 floats
        Force (N), world frame.
    t_start : float
        Start (s).
    t_end : float
        End (s).
    """
    link: str
    force: Sequence[float]
    t_start: float
    t_end: float


@dataclass
class Execution:
    """What a tracking run recorded, one row per simulation step.

    Attributes
    ----------
    t : numpy.ndarray (T,)
        Time stamps (s).
    q : numpy.ndarray (T, n)
        Joint angles.
    qd : numpy.ndarray (T, n)
        Joint velocities.
    tau : numpy.ndarray (T, n)
        Commanded torques (N m).
    x : numpy.ndarray (T, E, 3)
        End-link positions.
    R : numpy.ndarray (T, E, 3, 3)
        End-link orientations.
    x_des : numpy.ndarray (T, E, 3)
        The reference.
    q_des : numpy.ndarray (T, n) or None
        The joint reference, for joint-space tracking.
    """
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    x: np.ndarray
    R: np.ndarray
    x_des: np.ndarray
    q_des: np.ndarray | None = None

    @property
    def tracking_error(self) -> np.ndarray:
        """Euclidean task-space error per step and end link (T, E) m."""
        return np.linalg.norm(self.x - self.x_des, axis=-1)

    def tracking_rms(self, t_min: float = 0.0) -> float:
        """RMS of :attr:`tracking_error` over the samples with ``t >= t_min``.

        Parameters
        ----------
        t_min : float, default 0.0
            First time counted (s).

        Returns
        -------
        float
            In metres.
        """
        m = self.t >= t_min
        return float(np.sqrt(np.mean(self.tracking_error[m] ** 2)))

    @property
    def goal_error(self) -> float:
        """Distance between the final position and the reference's end (m, max over end links)."""
        return float(self.tracking_error[-1].max())


@dataclass
class Demonstration:
    """A kinesthetic-like demonstration sampled every ``dt``.

    Attributes
    ----------
    t : numpy.ndarray (T,)
        Time stamps (s).
    q : numpy.ndarray (T, n)
        Joint angles.
    pose : numpy.ndarray (T, E, 4, 4)
        End-link poses.
    A : numpy.ndarray (T, P, 3, 3)
        Frames of the tracked objects (ready for ``tg.Frames(A, b)``).
    b : numpy.ndarray (T, P, 3)
    object_names : list of str
        The objects, in the frames' order.
    """
    t: np.ndarray
    q: np.ndarray
    pose: np.ndarray
    A: np.ndarray
    b: np.ndarray
    object_names: List[str] = field(default_factory=list)

    @property
    def x(self) -> np.ndarray:
        """End-link positions, numpy.ndarray (T, E, 3)."""
        return self.pose[..., :3, 3]
