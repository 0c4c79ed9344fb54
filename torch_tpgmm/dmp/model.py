"""The DMP module (thesis Ch. 5): discrete (5.1)-(5.3) and periodic (5.4)-(5.5) movement
primitives whose forcing term is learned by WLS (5.6), GMR1 (5.8)-(5.9) or GMR2
(5.10)-(5.11); periodic GMR uses the wrapped GMM/GMR (5.12)-(5.13).

Vector form for ``D`` dimensions (footnote 1 of 5.1): every dimension shares the phase
and the gains ``alpha_z``, ``beta_z`` (critically damped by default, ``beta_z = alpha_z/4``).
A batch of independent DMPs is one module with ``batch_shape``: then every parameter has
leading dims ``*b`` and ``fit`` takes one demonstration per member, ``y (*b, T, D)``.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ..core.estimator import Estimator
from ..core.validation import (check_batch_shape, check_bool, check_choice, check_dtype, check_finite, check_float,
                               check_positive_int)
from ..mixtures.em import EM_PARAMS, MAX_ITER, N_ITER_NO_CHANGE, check_em_params
from ..mixtures.gmm import GMM
from ..mixtures.gmr import conditional_mixture
from . import forcing as F
from .canonical import TWO_PI, discrete_phase, periodic_phase, time_grid
from .integrate import integrate
from ..mixtures.wrapped import WrappedGMM

__all__ = ["DMP", "n_parameters"]

FORCINGS = ("wls", "gmr1", "gmr2")


def n_parameters(forcing: str, n_basis: int, n_dims: int) -> int:
    """Stored parameters of a DMP as counted in 5.4.1.

    WLS ``N(2+D)`` (centres, widths, weights), GMR1 ``N(3+D)-1`` (priors, centres in x and f,
    variances in x), GMR2 ``N(3+2D)-1`` (also the x-f covariances). Output variances are not counted
    (footnote 3).

    Parameters
    ----------
    forcing : {"wls", "gmr1", "gmr2"}
    n_basis : int
        N.
    n_dims : int
        D.

    Returns
    -------
    int

    Raises
    ------
    ValueError
        Naming ``forcing`` when unknown.
    """
    N, D = n_basis, n_dims
    if forcing == "wls":
        return N * (2 + D)
    if forcing == "gmr1":
        return N * (3 + D) - 1
    if forcing == "gmr2":
        return N * (3 + 2 * D) - 1
    raise ValueError(f"forcing: expected one of {FORCINGS}, got {forcing!r}")


def _as_tensor(x, name: str, dtype=None, device=None) -> Tensor:
    if torch.is_tensor(x):
        t = x
    else:
        try:
            # Python numbers straight to the target dtype (1e-300 is 0 in float32)
            t = (torch.as_tensor(x, dtype=dtype, device=device) if isinstance(x, (int, float, list, tuple))
                 else torch.as_tensor(x, device=device))
        except Exception as exc:  # noqa: BLE001
            raise ValueError(f"{name}: expected a tensor or array, got {type(x).__name__}") from exc
    if torch.is_tensor(x) or isinstance(x, np.ndarray) or t.is_floating_point() or t.is_complex():
        check_dtype(t, name)  # float16/bfloat16/complex/int arrays: rejected, never silently refitted
    else:  # Python numbers and lists
        t = t.to(dtype or torch.get_default_dtype())
    if dtype is not None and t.dtype != dtype:
        t = t.to(dtype)
    if device is not None:
        t = t.to(device)
    return check_finite(t, name)


def _positive(x, name: str, dtype, device) -> Tensor:
    t = _as_tensor(x, name, dtype, device)
    if bool((t <= 0).any()):
        raise ValueError(f"{name}: must be > 0, got {t.tolist() if t.numel() < 8 else 'values <= 0'}")
    # accelerations are differences / dt^2 and the rollout divides by tau: below tiny^(1/4)
    # (1e-77 in float64, 3e-10 in float32) they overflow to Inf and the weights to NaN
    small = torch.finfo(t.dtype).tiny ** 0.25
    if bool((t < small).any()):
        raise ValueError(f"{name}: values below {small:.3g} overflow in {t.dtype} (got {float(t.min()):.3g})")
    return t


class DMP(Estimator, nn.Module):
    """Dynamic movement primitive with a learned forcing term (5.1)-(5.13).

    After :meth:`fit`, the buffers ``y0``, ``yd0``, ``goal`` (``*b, D``) and ``tau``, ``dt`` (``*b``)
    hold the demonstration's start, start velocity, goal (anchor of the oscillation when periodic),
    time constant and sampling step (means over several demonstrations); :meth:`rollout` uses them
    unless told otherwise. The WLS forcing weights ``w_i`` of (5.3)/(5.6) are the parameter
    ``forcing_weights`` (``*b, N, D``) (a mixture's ``weights`` are its priors).

    Parameters
    ----------
    n_dims : int
        D, dimension of ``y``.
    n_basis : int
        N, basis functions (WLS) or Gaussian components (GMR1/GMR2).
    forcing : {"wls", "gmr1", "gmr2"}, default "wls"
        WLS (5.6), diagonal GMM (5.8)-(5.9) or full GMM with local linear models (5.10)-(5.11).
    periodic : bool, default False
        Periodic DMP (5.4)-(5.5) with phase ``tau phi' = 1`` (one period lasts ``2 pi tau``), von
        Mises basis for WLS and the wrapped GMM/GMR (5.12)-(5.13) for GMR.
    alpha_z : float, default 25.0
        Gain of the transformation system (5.1), > 0.
    beta_z : float, optional
        Default ``alpha_z / 4`` (critically damped).
    alpha_x : float, optional
        Decay of the canonical system (5.2); default ``alpha_z / 3`` (Ijspeert et al.'s reference
        code). Unused when periodic.
    phase_factor : bool, optional
        Multiply the forcing by ``x`` as in (5.3). Default: True for WLS, False for GMR (the
        thesis's (5.9)); never when periodic (:mod:`torch_tpgmm.dmp.forcing`). The defaults of
        ``beta_z``, ``alpha_x`` and ``phase_factor`` are stored as values (``get_params`` returns them).
    width_factor : float, default 0.55
        WLS widths ``sigma_i = width_factor |c_{i+1} - c_i|`` (discrete) and the matching overlap
        of the von Mises basis (periodic).
    wls_solver : {"local", "global"}, default "local"
        Per-basis WLS (5.6), or one least squares over all bases (as movement_primitives).
    n_offsets : int, default 1
        Lattice half-width ``u`` of the wrapped GMM in the phase (periodic GMR).
    init, max_iter, tol, reg_covar, n_init, n_iter_no_change, keep, random_state, progress
        The EM hyperparameters of the GMR forcing learners, as :class:`torch_tpgmm.GMM`
        (``init="kbins"``: k-bins in time, in phase when periodic; ``reg_covar`` relative to the
        data's per-dimension variance; ``tol`` defaults to 1e-8). Unused by WLS.
    batch_shape : sequence of int, default ()
        Leading dims of independent DMPs.
    dtype : torch.dtype, optional
    device : torch.device or str, optional

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    # what the learned forcing term means: shapes, the basis, the gains of (5.1)-(5.2)
    _structural_params = ("n_dims", "n_basis", "forcing", "periodic", "alpha_z", "beta_z", "alpha_x", "phase_factor",
                          "width_factor", "n_offsets", "batch_shape")
    _param_attributes = {"forcing": "forcing_type"}  # dmp.forcing(s) is the forcing term
    _fitted_attrs = ("em_n_iter_", "em_log_likelihood_")

    def __init__(
        self,
        n_dims: int,
        n_basis: int,
        forcing: str = "wls",
        periodic: bool = False,
        alpha_z: float = 25.0,
        beta_z: float | None = None,
        alpha_x: float | None = None,
        phase_factor: bool | None = None,
        width_factor: float = 0.55,
        wls_solver: str = "local",
        n_offsets: int = 1,
        init: str = "kbins",
        max_iter: int = MAX_ITER,
        tol: float = 1e-8,
        reg_covar: float = 1e-6,
        n_init: int = 1,
        n_iter_no_change: int = N_ITER_NO_CHANGE,
        keep: str = "best",
        random_state: int | torch.Generator | None = None,
        progress: bool = False,
        batch_shape: Sequence[int] = (),
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params["n_dims"] = check_positive_int(params["n_dims"], "n_dims")
        params["n_basis"] = check_positive_int(params["n_basis"], "n_basis")
        params["forcing_type"] = check_choice(params.pop("forcing"), "forcing", FORCINGS)
        params["wls_solver"] = check_choice(params["wls_solver"], "wls_solver", ("local", "global"))
        params["periodic"] = check_bool(params["periodic"], "periodic")
        for name in ("alpha_z", "beta_z", "alpha_x", "width_factor"):
            if params[name] is not None or name in ("alpha_z", "width_factor"):  # these two have no default rule
                params[name] = check_float(params[name], name, minimum=0.0, strict_minimum=True)
        if params["phase_factor"] is not None:
            params["phase_factor"] = check_bool(params["phase_factor"], "phase_factor")
        params["n_offsets"] = check_positive_int(params["n_offsets"], "n_offsets", allow_zero=True)
        params["batch_shape"] = check_batch_shape(params["batch_shape"])
        # the derived defaults, stored as values (so get_params gives the model that was built)
        if params["beta_z"] is None:
            params["beta_z"] = params["alpha_z"] / 4
        if params["alpha_x"] is None:
            params["alpha_x"] = params["alpha_z"] / 3
        if params["periodic"]:
            params["phase_factor"] = False
        elif params["phase_factor"] is None:
            params["phase_factor"] = params["forcing_type"] == "wls"
        params.update(check_em_params({k: params[k] for k in EM_PARAMS}, warm_start=False))
        return params

    def _build(self, dtype, device) -> None:
        kw = dict(dtype=dtype, device=device)
        N, D, b = self.n_basis, self.n_dims, self.batch_shape
        if self.forcing_type == "wls":
            if self.periodic:
                c = F.von_mises_centres(N, **kw)
                overlap = math.exp(-1 / (2 * self.width_factor**2))
                w = F.von_mises_widths(N, overlap, **kw)
            else:
                c = F.rbf_centres(N, self.alpha_x, **kw)
                w = F.rbf_widths(c, self.width_factor)
            self.register_buffer("centres", c)
            self.register_buffer("widths", w)
            self.forcing_weights = nn.Parameter(torch.zeros(*b, N, D, **kw))
            self.gmm = None
        elif self.periodic:
            self.gmm = WrappedGMM(N, 1 + D, periods=[TWO_PI] + [0.0] * D, n_offsets=self.n_offsets, batch_shape=b,
                                  **kw)
        else:
            self.gmm = GMM(N, 1 + D, batch_shape=b, **kw)
        for name in ("y0", "yd0", "goal"):
            self.register_buffer(name, torch.zeros(*b, D, **kw))
        self.register_buffer("tau", torch.ones(b, **kw))
        self.register_buffer("dt", torch.full(b, 0.01, **kw))

    @property
    def fitted_(self) -> bool:
        """True once fitted (or loaded from a fitted DMP)."""
        return self._fitted

    # ------------------------------------------------------------------ properties
    @property
    def n_parameters(self) -> int:
        """Stored parameters as counted in 5.4.1 (per DMP of the batch)."""
        return n_parameters(self.forcing_type, self.n_basis, self.n_dims)

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the buffers and parameters."""
        return self.tau.dtype

    # ------------------------------------------------------------------ data
    def _parse_demos(self, y, dt, yd, ydd) -> tuple[list[Tensor], list[Tensor], list, list]:
        """-> demos (each (*b, T_m, D)), dts (each (*b,)), yds, ydds (None or like the demo)."""
        first = y[0] if isinstance(y, (list, tuple)) and len(y) else y
        dtype = first.dtype if (torch.is_tensor(first) and first.is_floating_point()) else (
            torch.float64 if isinstance(first, np.ndarray) and first.dtype == np.float64 else self.dtype)
        if self.batch_shape:
            if isinstance(y, (list, tuple)):
                raise ValueError("y: a batched DMP takes one tensor (*batch_shape, T, D), not a list")
            demos = [_as_tensor(y, "y", dtype)]
            expect = len(self.batch_shape) + 2
            if demos[0].dim() != expect or demos[0].shape[:-2] != self.batch_shape:
                raise ValueError(f"y: expected shape ({', '.join(map(str, self.batch_shape))}, T, {self.n_dims}), "
                                 f"got {tuple(demos[0].shape)}")
            yds = [None if yd is None else _as_tensor(yd, "yd", dtype)]
            ydds = [None if ydd is None else _as_tensor(ydd, "ydd", dtype)]
            dts = [_positive(dt, "dt", dtype, demos[0].device).expand(self.batch_shape)]
        else:
            if isinstance(y, (list, tuple)):
                raw = list(y)
                if len(raw) == 0:
                    raise ValueError("y: empty list of demonstrations")
            else:
                t = _as_tensor(y, "y", dtype)
                raw = list(t) if t.dim() == 3 else [t]
            demos = []
            for m, d in enumerate(raw):
                d = _as_tensor(d, f"y[{m}]" if len(raw) > 1 else "y", dtype)
                if d.dim() != 2:
                    raise ValueError(f"y: demonstration {m} must be (T, D), got shape {tuple(d.shape)}")
                demos.append(d)
            M = len(demos)

            def per_demo(v, name):
                if v is None:
                    return [None] * M
                if isinstance(v, (list, tuple)):
                    if len(v) != M:
                        raise ValueError(f"{name}: expected {M} entries (one per demonstration), got {len(v)}")
                    return [_as_tensor(a, name, dtype) for a in v]
                v = _as_tensor(v, name, dtype)
                if M == 1:
                    return [v]
                if v.dim() == 3 and v.shape[0] == M:
                    return list(v)
                raise ValueError(f"{name}: with {M} demonstrations give a list or an (M, T, D) tensor")

            yds, ydds = per_demo(yd, "yd"), per_demo(ydd, "ydd")
            dt_t = _positive(dt, "dt", dtype, demos[0].device).reshape(-1)
            if dt_t.numel() not in (1, M):
                raise ValueError(f"dt: expected a number or {M} values (one per demonstration), got {dt_t.numel()}")
            dts = [dt_t[m] if dt_t.numel() == M else dt_t[0] for m in range(M)]
        for m, d in enumerate(demos):
            if d.shape[-1] != self.n_dims:
                raise ValueError(f"y: demonstration {m} has {d.shape[-1]} dimensions, expected n_dims={self.n_dims}")
            if d.shape[-2] < 3:
                raise ValueError(f"y: demonstration {m} has {d.shape[-2]} samples, too short to differentiate (needs >= 3)")
            for name, v in (("yd", yds[m]), ("ydd", ydds[m])):
                if v is not None and v.shape != d.shape:
                    raise ValueError(f"{name}: shape {tuple(v.shape)} differs from y's {tuple(d.shape)}")
        return demos, dts, yds, ydds

    def targets(self, y, dt, yd=None, ydd=None, n_periods: float = 1.0):
        """Phase and target force (5.7) of demonstrations.

        Parameters
        ----------
        y : Tensor or array (T, D), (M, T, D), list of (T_m, D), or (*b, T, D)
            Demonstrations: one, several of one DMP, or (with ``batch_shape``) one per member.
        dt : float, sequence or Tensor
            Sampling step: a number, one per demonstration, or (*b,); positive.
        yd, ydd : Tensor or list, optional
            Velocities / accelerations like ``y`` (default second-order finite differences of ``y``).
        n_periods : float, default 1.0
            Periodic: periods covered by each demo, sampled uniformly so that sample ``T`` would be
            phase ``2 pi n_periods`` (> 0).

        Returns
        -------
        dict
            ``s`` (*b, P) phases (``x`` or ``phi``), ``f`` (*b, P, D) target forces, ``lengths``
            (list), and the per-demo ``y0``, ``yd0``, ``goal``, ``tau``, ``dt`` stacked along a leading
            demo dim.

        Raises
        ------
        ValueError
            Naming ``y``, ``dt``, ``yd``, ``ydd`` or ``n_periods`` (shapes, too short, not positive).
        """
        demos, dts, yds, ydds = self._parse_demos(y, dt, yd, ydd)
        if not (float(n_periods) > 0):
            raise ValueError(f"n_periods: must be > 0, got {n_periods}")
        s_all, f_all, out = [], [], {k: [] for k in ("y0", "yd0", "goal", "tau", "dt")}
        for d, h, v, a in zip(demos, dts, yds, ydds):
            T = d.shape[-2]
            h = h.to(d)
            if v is None or a is None:
                v_, a_ = F.finite_differences(d, h, periodic=self.periodic)
                v = v_ if v is None else v
                a = a_ if a is None else a
            t = time_grid(T, h)  # (*b, T)
            if self.periodic:
                period = T * h / n_periods
                tau = period / TWO_PI
                goal = d.mean(-2)
                s = periodic_phase(t, tau)
            else:
                tau = (T - 1) * h
                goal = d[..., -1, :]
                s = discrete_phase(t, tau, self.alpha_x)
            f = F.target_force(d, v, a, goal, tau, self.alpha_z, self.beta_z)
            s_all.append(s)
            f_all.append(f)
            for k, val in (("y0", d[..., 0, :]), ("yd0", v[..., 0, :]), ("goal", goal), ("tau", tau), ("dt", h)):
                out[k].append(val)
        res = {k: torch.stack(v) for k, v in out.items()}
        res["s"] = torch.cat(s_all, -1)
        res["f"] = torch.cat(f_all, -2)
        res["lengths"] = [s.shape[-1] for s in s_all]
        return res

    # ------------------------------------------------------------------ learning
    def fit(self, y, *, dt, yd=None, ydd=None, n_periods: float = 1.0) -> "DMP":
        """Learn the forcing term from demonstrations.

        Steps: target force (5.7) with ``g`` = last sample (discrete) or the mean (periodic anchor),
        ``tau`` = duration (discrete) or period / 2 pi (periodic); then WLS (5.6) or EM on
        ``(phase, force)`` with the constructor's EM hyperparameters (GMR1 diagonal, GMR2 full; the GMM
        is fitted on standardised data and mapped back exactly). The module changes only once the
        forcing term is learned (a refused or failed fit leaves it as it was); it then follows y's
        dtype and device.

        Parameters
        ----------
        y : Tensor or array (T, D), (M, T, D), list of (T_m, D), or (*b, T, D)
            Demonstrations: one, several of one DMP, or (with ``batch_shape``) one per member.
        dt : float, sequence or Tensor
            Sampling step: a number, one per demonstration, or (*b,); positive.
        yd, ydd : Tensor or list, optional
            Velocities / accelerations like ``y`` (default second-order finite differences of ``y``).
        n_periods : float, default 1.0
            Periodic: periods covered by each demo, sampled uniformly so that sample ``T`` would be
            phase ``2 pi n_periods`` (> 0).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``y``, ``dt``, ``yd``, ``ydd`` or ``n_periods``.
        """
        tg = self.targets(y, dt, yd, ydd, n_periods)
        s, f = tg["s"], tg["f"]
        with torch.no_grad():
            if self.forcing_type == "wls":
                solver = F.fit_wls if self.wls_solver == "local" else F.fit_global_ls
                w = solver(s, f, self.centres.to(s), self.widths.to(s), periodic=self.periodic,
                           phase_factor=self.phase_factor)
            else:
                gmm = self._fit_gmm(s, f, tg["lengths"])
        if s.dtype != self.dtype or s.device != self.tau.device:
            self.to(dtype=s.dtype, device=s.device)
        with torch.no_grad():
            for k in ("y0", "yd0", "goal", "tau", "dt"):
                getattr(self, k).copy_(tg[k].mean(0).expand_as(getattr(self, k)))
            if self.forcing_type == "wls":
                self.forcing_weights.copy_(w)
            else:
                model, log_weights, means, L = gmm
                self.gmm.set_parameters(log_weights, means, L)
                self.em_n_iter_ = model.n_iter_
                self.em_log_likelihood_ = model.lower_bound_
        self._mark_fitted()
        return self

    def _fit_gmm(self, s, f, lengths):
        """EM of the GMR forcing on standardised ``(phase, force)``: -> (the fitted model, and the
        log-weights, means and Cholesky factors mapped back to the data's units)."""
        if self.phase_factor:
            f = f / s.unsqueeze(-1)
        Z = torch.cat([s.unsqueeze(-1), f], -1)  # (*b, P, 1 + D)
        shift = Z.mean(-2, keepdim=True)
        scale = Z.std(-2, keepdim=True)
        scale = torch.where(scale > 1e3 * torch.finfo(Z.dtype).tiny, scale, torch.ones_like(scale))  # constant dims
        if self.periodic:  # the phase keeps its units (the period is 2 pi)
            shift[..., 0] = 0.0
            scale[..., 0] = 1.0
        if self.periodic and self.init == "kbins":
            # k-bins in *phase* (not in time, which would mix several periods): EM does not
            # depend on the order of the data, so sort by phase and slice
            order = Z[..., 0].argsort(-1)
            Z = torch.gather(Z, -2, order.unsqueeze(-1).expand_as(Z))
            lengths = None
        cov_type = "diag" if self.forcing_type == "gmr1" else "full"
        model = type(self.gmm)(
            self.n_basis, 1 + self.n_dims, covariance_type=cov_type, **{k: getattr(self, k) for k in EM_PARAMS},
            batch_shape=self.batch_shape, dtype=Z.dtype, device=Z.device,
            **({"periods": self.gmm.periods, "n_offsets": self.gmm.n_offsets} if self.periodic else {}),
        )
        model.fit((Z - shift) / scale, lengths=lengths if not self.batch_shape else None)
        sc = scale.squeeze(-2)  # (*b, 1 + D)
        means = model.means * sc.unsqueeze(-2) + shift
        L = sc[..., None, :, None] * model.scale_tril
        return model, model.log_weights, means, L

    # ------------------------------------------------------------------ forcing term
    def forcing(self, s: Tensor, amplitude: Tensor | float | None = None) -> Tensor:
        """Forcing term at phase values: WLS (5.3)/(5.4), GMR1 (5.9), GMR2 (5.11) (discrete: GMR,
        periodic: wrapped GMR (5.13)).

        Parameters
        ----------
        s : Tensor (..., T)
            ``x`` of (5.2) or ``phi`` of (5.5); leading dims broadcast with ``batch_shape``.
        amplitude : Tensor (...) or float, optional
            The periodic ``r`` of (5.4), multiplies the forcing.

        Returns
        -------
        Tensor (..., T, D)
        """
        self._check_fitted("forcing")
        s = _as_tensor(s, "s", self.dtype, self.tau.device) if not torch.is_tensor(s) else s
        if s.dim() == 0:
            s = s.reshape(1)
        if self.forcing_type == "wls":
            psi = F.forcing_basis(s, self.centres, self.widths, self.periodic)  # (..., T, N)
            out = psi @ self.forcing_weights
        elif self.periodic:
            out = self.gmm.regress(s.unsqueeze(-1), [0], list(range(1, 1 + self.n_dims)))[0]
        else:
            cm = conditional_mixture(
                None,
                self.gmm.means.unsqueeze(-3),
                self.gmm.covariances.unsqueeze(-4),
                [0],
                list(range(1, 1 + self.n_dims)),
                log_weights=self.gmm.log_weights.unsqueeze(-2),
            )
            out = cm(s.unsqueeze(-1))[0]
        if self.phase_factor:
            out = out * s.unsqueeze(-1)
        if amplitude is not None:
            amp = torch.as_tensor(amplitude, dtype=out.dtype, device=out.device)
            out = out * amp[..., None, None]
        return out

    # ------------------------------------------------------------------ rollout
    def rollout(
        self,
        n_steps: int,
        dt: Tensor | float | None = None,
        y0: Tensor | None = None,
        goal: Tensor | None = None,
        tau: Tensor | float | None = None,
        yd0: Tensor | None = None,
        amplitude: Tensor | float | None = None,
        phase0: Tensor | float = 0.0,
        substeps: int = 1,
        scale_forcing: bool = False,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Open-loop rollout of (5.1)/(5.4).

        All leading dims broadcast with each other and with ``batch_shape``, so one call rolls out
        many DMPs and/or many start/goal/tau settings. Differentiable w.r.t. forcing parameters, y0,
        yd0, goal, tau, amplitude. The phase is closed-form on the grid; the transformation system is
        integrated exactly for a forcing that is piecewise linear between samples (first-order hold;
        :mod:`torch_tpgmm.dmp.integrate`), the forcing evaluated every ``dt / substeps``.

        Generalisation: a common shift of ``y0`` and ``goal`` shifts the movement (the forcing of (5.1)
        is in absolute units); ``tau`` rescales time (``x(t/tau)``).

        Parameters
        ----------
        n_steps : int
            Positive.
        dt : Tensor (...) or float, optional
            Step (default the demonstration's).
        y0, goal, yd0 : Tensor (..., D), optional
            Defaults from :meth:`fit`.
        tau : Tensor (...) or float, optional
            Default from :meth:`fit`; positive.
        amplitude : Tensor (...) or float, optional
            Periodic ``r`` of (5.4).
        phase0 : Tensor (...) or float, default 0.0
            Periodic start phase.
        substeps : int, default 1
            Forcing samples per step.
        scale_forcing : bool, default False
            Discrete only: multiply the forcing per dimension by ``(g - y0) / (g_demo - y0_demo)``
            (Ijspeert et al. 2013's spatial scaling; 1 where the demonstration did not move).

        Returns
        -------
        y, yd, ydd : Tensor (..., n_steps, D)

        Raises
        ------
        ValueError
            Naming ``n_steps``, ``substeps``, ``dt``, ``tau``, ``y0``, ``goal``, ``yd0``,
            ``amplitude`` or ``scale_forcing`` (periodic).
        """
        n_steps = check_positive_int(n_steps, "n_steps")
        substeps = check_positive_int(substeps, "substeps")
        dev, dtype = self.tau.device, self.dtype
        dt = self._shared(self.dt) if dt is None else _positive(dt, "dt", dtype, dev)
        tau = self._shared(self.tau) if tau is None else _positive(tau, "tau", dtype, dev)
        vecs = {}
        for name, v, default in (("y0", y0, self.y0), ("goal", goal, self.goal), ("yd0", yd0, self.yd0)):
            v = default if v is None else _as_tensor(v, name, dtype, dev)
            if v.dim() == 0 or v.shape[-1] != self.n_dims:
                raise ValueError(f"{name}: expected shape (..., {self.n_dims}), got {tuple(v.shape)}")
            vecs[name] = v
        if amplitude is not None:
            amplitude = _as_tensor(amplitude, "amplitude", dtype, dev)
        n_fine = (n_steps - 1) * substeps + 1
        h = dt / substeps
        t = time_grid(n_fine, h)  # (..., n_fine)
        if self.periodic:
            phase0 = _as_tensor(phase0, "phase0", dtype, dev)
            s = periodic_phase(t, tau, phase0)
        else:
            s = discrete_phase(t, tau, self.alpha_x)
        if scale_forcing and self.periodic:
            raise ValueError("scale_forcing: only for discrete DMPs (use amplitude for periodic ones)")
        f = self.forcing(s, amplitude)  # (..., n_fine, D)
        if scale_forcing:
            demo = self.goal - self.y0
            moved = demo.abs() > 1e-12 * (1 + self.goal.abs())
            ratio = (vecs["goal"] - vecs["y0"]) / torch.where(moved, demo, torch.ones_like(demo))
            f = f * torch.where(moved, ratio, torch.ones_like(ratio)).unsqueeze(-2)
        y, yd, ydd = integrate(f, vecs["y0"], vecs["goal"], tau, h, self.alpha_z, self.beta_z, vecs["yd0"])
        if substeps > 1:
            y, yd, ydd = y[..., ::substeps, :], yd[..., ::substeps, :], ydd[..., ::substeps, :]
        return y, yd, ydd

    @staticmethod
    def _shared(buf: Tensor) -> Tensor:
        """A stored (*b,) buffer whose entries are all equal as one 0-dim tensor, so that the
        phase, the basis and the impulse response are computed once for the whole batch."""
        if buf.dim() == 0:
            return buf
        first = buf.reshape(-1)[0]
        return first if bool((buf == first).all()) else buf

    def forward(self, n_steps: int, dt=None, **kwargs):
        """Same as :meth:`rollout` (lets ``torch.func.functional_call`` roll out with other parameters).

        Parameters
        ----------
        n_steps : int
        dt : Tensor (...) or float, optional
        **kwargs
            The other arguments of :meth:`rollout`.

        Returns
        -------
        y, yd, ydd : Tensor (..., n_steps, D)
        """
        return self.rollout(n_steps, dt, **kwargs)

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        b = f", batch_shape={tuple(self.batch_shape)}" if self.batch_shape else ""
        return (f"n_dims={self.n_dims}, n_basis={self.n_basis}, forcing={self.forcing_type!r}, "
                f"periodic={self.periodic}, alpha_z={self.alpha_z}, beta_z={self.beta_z}, "
                f"alpha_x={self.alpha_x}, phase_factor={self.phase_factor}{b}")
