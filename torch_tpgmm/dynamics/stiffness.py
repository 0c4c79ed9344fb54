"""The one map from a precision (a GMR covariance) to a stiffness, and damping from a stiffness (3.14)-(3.15).

A controller is stiff where the demonstrations were consistent (a precise TP-GMR output) and
compliant where they varied. For covariances ``Sigma (..., d, d)``, with ``V``, ``lambda`` the
eigenvectors / eigenvalues of the precision ``Sigma^{-1}``:

    K = V diag(k) V^T,   k = k_min (k_max / k_min)^s,
    s = clamp((log lambda - log lambda_lo) / (log lambda_hi - log lambda_lo), 0, 1)      ("log")

or ``k = k_min + (k_max - k_min) s``, ``s = clamp((lambda - lambda_lo) / (lambda_hi - lambda_lo), 0, 1)``
(``"linear"``). ``(lambda_lo, lambda_hi)`` is the ``precision_range``: the range of precision
eigenvalues met along the demonstrations (:meth:`SpringDamperSystem.calibrate`), or by default the
range over the covariances given (:func:`precision_range_of`). ``K`` is symmetric with eigenvalues
in ``[k_min, k_max]``. Damping: ``D = 2 zeta sqrtm(K)`` (unit mass, damping ratio ``zeta`` in each
eigen-direction).

- :func:`stiffness_from_covariance`: the map (torch, differentiable, batched; used by
  :class:`~torch_tpgmm.dynamics.spring_damper.SpringDamperSystem`, the WAM tasks' impedance
  and the examples);
- :class:`BlockStiffness`: the same map, coefficients precomputed, as a NumPy kernel for a 1 kHz
  control loop (the humanoid's two arms);
- :func:`damping_from_stiffness`: ``D = 2 zeta sqrtm(K)``.
"""
from __future__ import annotations

import math
from typing import Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from ..core.validation import check_positive_float, check_tensor

__all__ = ["MAPPINGS", "precision_eigen", "precision_range_of", "stiffness_from_covariance", "stiffness_from_eigen",
           "damping_from_stiffness", "BlockStiffness"]

MAPPINGS = ("log", "linear")


def precision_eigen(covariance: Tensor) -> tuple[Tensor, Tensor]:
    """Eigenvalues of the precision ``Sigma^{-1}`` and the eigenvectors (``eigh`` of ``Sigma``).

    Parameters
    ----------
    covariance : Tensor (..., d, d)
        Symmetric positive definite covariances.

    Returns
    -------
    precision_eigenvalues : Tensor (..., d)
        ``lambda = 1 / w`` for the eigenvalues ``w`` of ``Sigma``.
    eigenvectors : Tensor (..., d, d)
        Columns ``V``.
    """
    cov = 0.5 * (covariance + covariance.transpose(-1, -2))
    w, V = torch.linalg.eigh(cov)
    tiny = torch.finfo(cov.dtype).tiny
    return 1.0 / w.clamp_min(tiny), V


def precision_range_of(covariance: Tensor) -> tuple[float, float]:
    """The smallest and largest precision eigenvalue over all the covariances.

    The default ``precision_range`` of :func:`stiffness_from_covariance`.

    Parameters
    ----------
    covariance : Tensor (..., d, d)
        Symmetric positive definite covariances.

    Returns
    -------
    (float, float)
        ``(lambda_lo, lambda_hi)``.
    """
    lam, _ = precision_eigen(covariance.detach())
    return float(lam.min()), float(lam.max())


def _check_range(value, name: str = "precision_range") -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if not (0 < lo <= hi) or not math.isfinite(hi):
        raise ValueError(f"{name}: expected 0 < lo <= hi, got {value!r}")
    return lo, hi


def stiffness_from_covariance(covariance, k_min: float, k_max: float,
                              precision_range: Tuple[float, float] | None = None, mapping: str = "log") -> Tensor:
    """Stiffness from covariances (module docstring): high where the precision is high.

    Parameters
    ----------
    covariance : Tensor or numpy.ndarray (..., d, d)
        Symmetric positive definite (an array is converted without a copy); the result's dtype
        and device follow it.
    k_min : float
        Smallest stiffness eigenvalue, ``0 < k_min <= k_max`` (1/s^2 for a unit mass).
    k_max : float
        Largest stiffness eigenvalue.
    precision_range : (float, float) or None, default None
        ``(lambda_lo, lambda_hi)`` with ``0 < lo <= hi``; None: the range over ``covariance``
        itself (:func:`precision_range_of`).
    mapping : {"log", "linear"}, default "log"
        Log-linear or linear map of the precision eigenvalues to ``[k_min, k_max]``.

    Returns
    -------
    Tensor (..., d, d)
        ``K``, eigenvalues in ``[k_min, k_max]``. Differentiable w.r.t. ``covariance``.

    Raises
    ------
    ValueError
        A non-finite or non-square ``covariance``, one that is not positive definite, bad bounds,
        range or mapping.
    """
    if mapping not in MAPPINGS:
        raise ValueError(f"mapping: expected one of {MAPPINGS}, got {mapping!r}")
    covariance = check_tensor(covariance, "covariance")
    if covariance.dim() < 2 or covariance.shape[-1] != covariance.shape[-2]:
        raise ValueError(f"covariance: expected (..., d, d), got {tuple(covariance.shape)}")
    k_min, k_max = check_positive_float(k_min, "k_min"), check_positive_float(k_max, "k_max")
    if k_min > k_max:
        raise ValueError(f"k_min: {k_min:g} > k_max={k_max:g}")
    if precision_range is not None:
        precision_range = _check_range(precision_range)
    lam, V = precision_eigen(covariance)
    if bool((lam >= 1.0 / torch.finfo(lam.dtype).tiny).any()):  # eigh's w <= 0 was clamped
        raise ValueError("covariance: not positive definite")
    return stiffness_from_eigen(lam, V, k_min, k_max, precision_range, mapping)


def stiffness_from_eigen(lam: Tensor, V: Tensor, k_min: float, k_max: float,
                         precision_range: Tuple[float, float] | None, mapping: str) -> Tensor:
    """The map of :func:`stiffness_from_covariance` from the precision's eigen-decomposition
    (:func:`precision_eigen`: ``lam (..., d)``, ``V (..., d, d)``), without the checks: for
    callers whose arguments are valid by construction (a fitted :class:`SpringDamperSystem` at
    every step of a rollout)."""
    if precision_range is None:
        with torch.no_grad():
            lo, hi = float(lam.min()), float(lam.max())
    else:
        lo, hi = precision_range
    if hi == lo:
        s = torch.ones_like(lam)
    elif mapping == "log":
        s = (lam.log() - math.log(lo)) / (math.log(hi) - math.log(lo))
    else:
        s = (lam - lo) / (hi - lo)
    s = s.clamp(0.0, 1.0)
    k = k_min * (k_max / k_min) ** s if mapping == "log" else k_min + (k_max - k_min) * s
    return (V * k.unsqueeze(-2)) @ V.transpose(-1, -2)


def damping_from_stiffness(K, zeta: float = 1.0) -> np.ndarray:
    """Damping ``D = 2 zeta sqrtm(K)`` (unit-mass spring-damper, ratio ``zeta`` per eigen-direction).

    Parameters
    ----------
    K : array-like or CPU Tensor (..., d, d)
        Symmetric stiffness.
    zeta : float, default 1.0
        Damping ratio (1: critically damped).

    Returns
    -------
    numpy.ndarray (..., d, d)
        ``D``, float64.
    """
    K = np.asarray(K, dtype=np.float64)
    w, V = np.linalg.eigh(0.5 * (K + np.swapaxes(K, -1, -2)))
    return 2.0 * zeta * (V * np.sqrt(np.clip(w, 0, None))[..., None, :]) @ np.swapaxes(V, -1, -2)


class BlockStiffness:
    """The map of :func:`stiffness_from_covariance` as a NumPy kernel for a 1 kHz control loop.

    ``mapping="log"`` with a fixed precision range, for one step of H hands at once, as
    block-diagonal ``(H d, H d)`` matrices (the impedance then works on the stacked ``(H d,)``
    vectors with 2-D products). The same formula with its coefficients precomputed, for speed
    only; ``tests/test_humanoid.py`` checks it equals :func:`stiffness_from_covariance` to 1e-12
    (relative). The precision has the eigenvectors of ``cov`` and eigenvalues ``1 / w``;
    ``s = clip((log(1/w) - log lo) / (log hi - log lo), 0, 1)``, ``k = k_min (k_max / k_min)^s``;
    ``K = V diag(k) V^T``, and a power of it ``K^p = V diag(k^p) V^T`` (``p = 1/2``: ``sqrtm(K)``).

    Parameters
    ----------
    k_min : array-like (H,)
        Smallest stiffness per hand (``k_min = k_max``: a constant stiffness).
    k_max : array-like (H,)
        Largest stiffness per hand.
    lo : array-like (H,)
        Lower end of each hand's precision range.
    hi : array-like (H,)
        Upper end, ``lo < hi``.
    d : int, default 3
        Dimension of each hand.
    powers : sequence of float, default (1.0, 0.5)
        The exponents ``p`` of the matrices returned (``K``, ``sqrtm(K)``).

    Raises
    ------
    ValueError
        If the bounds are not ``(H,)`` each or not ordered.
    """

    def __init__(self, k_min, k_max, lo, hi, d: int = 3, powers: Sequence[float] = (1.0, 0.5)):
        from scipy.linalg import lapack  # LAPACK dsyev straight (scipy's import is not free: only here)

        self._syev = lapack.dsyev
        k_min, k_max, lo, hi = (np.asarray(v, dtype=np.float64) for v in (k_min, k_max, lo, hi))
        if k_min.ndim != 1 or not (k_min.shape == k_max.shape == lo.shape == hi.shape):
            raise ValueError("k_min, k_max, lo, hi: expected (H,) each")
        if not (np.all(k_min > 0) and np.all(k_max >= k_min) and np.all(lo > 0) and np.all(hi > lo)):
            raise ValueError("k_min, k_max, lo, hi: expected 0 < k_min <= k_max and 0 < lo < hi")
        pw = np.asarray(powers, dtype=np.float64)
        if pw.ndim != 1 or not len(pw) or not np.all(np.isfinite(pw)):
            raise ValueError(f"powers: expected a non-empty sequence of finite exponents, got {powers}")
        self.n_hands, self.d, self.powers = len(k_min), d, tuple(pw.tolist())
        rep = lambda v: np.repeat(v, d)  # noqa: E731
        # s = log(w) a + b (clipped), log k^p = p log k_min + p s log(k_max / k_min)
        self._a, self._b = rep(-1.0 / (np.log(hi) - np.log(lo))), rep(-np.log(lo) / (np.log(hi) - np.log(lo)))
        self._log_ratio = rep(np.log(k_max / k_min)) * pw[:, None]                      # (P, H d)
        self._k_min = rep(k_min)[None, :] ** pw[:, None]                                 # (P, H d)
        self._V = np.zeros((self.n_hands * d, self.n_hands * d))
        self._s = np.empty(self.n_hands * d)                                       # log w, then s
        self._kp = np.empty((len(pw), self.n_hands * d))
        self._blocks = [(slice(h * d, (h + 1) * d), h) for h in range(self.n_hands)]

    def spectrum(self, cov: np.ndarray, out_V: np.ndarray | None = None, out_k: np.ndarray | None = None):
        """Eigenvectors and stiffness eigenvalues' powers of one step of every hand.

        Both outputs are buffers of this object (or ``out_V`` and ``out_k``), overwritten by the
        next call: copy them to keep them.

        Parameters
        ----------
        cov : numpy.ndarray (H, d, d)
            One covariance per hand.
        out_V : numpy.ndarray (H d, H d) or None, default None
            Buffer for ``V``; its off-diagonal blocks must be zero and are not written.
        out_k : numpy.ndarray (len(powers), H d) or None, default None
            Buffer for the powers.

        Returns
        -------
        V : numpy.ndarray (H d, H d)
            Block-diagonal eigenvectors (columns).
        k_powers : numpy.ndarray (len(powers), H d)
            ``k^p``, one row per power.

        Raises
        ------
        ValueError
            If a covariance is not positive definite.
        """
        V, s, syev, log = (self._V if out_V is None else out_V), self._s, self._syev, np.log
        for sl, h in self._blocks:
            wh, Vh, info = syev(cov[h])
            if info != 0 or not wh[0] > 0:
                raise ValueError(f"covariance: hand {h} not positive definite (eigenvalues {wh})")
            V[sl, sl] = Vh
            log(wh, out=s[sl])                                                          # log w
        s *= self._a
        s += self._b
        np.maximum(s, 0.0, out=s)
        np.minimum(s, 1.0, out=s)
        kp = np.multiply(self._log_ratio, s, out=self._kp if out_k is None else out_k)
        np.exp(kp, out=kp)
        kp *= self._k_min
        return V, kp

    def __call__(self, cov: np.ndarray):
        """One block-diagonal matrix ``K^p`` per power.

        Parameters
        ----------
        cov : numpy.ndarray (H, d, d)
            One covariance per hand.

        Returns
        -------
        tuple of numpy.ndarray (H d, H d)
            ``V diag(k^p) V^T`` for each power (default ``K``, ``sqrtm(K)``).

        Raises
        ------
        ValueError
            If a covariance is not positive definite.
        """
        V, kp = self.spectrum(cov)
        return tuple((V * kp[:, None, :]) @ V.T)
