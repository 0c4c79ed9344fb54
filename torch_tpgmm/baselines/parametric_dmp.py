"""Parametric DMP (Matsubara et al. 2011, 2012; thesis 2.2.2, (2.14)-(2.22)).

The forcing term is a multifactor function ``f(x, s) = sum_j s_j b_j(x; w_j) = s^T b(x; W)``
(2.20) of the DMP phase ``x`` and a style vector ``s``. Learning, the four steps of 2.2.2:

1. **Alignment.** A nominal demonstration ``n`` is chosen (``nominal``; default the one of
   median length) and every demonstration is time-scaled by ``T_n / T_m`` to its
   ``C = C_n`` samples (linear interpolation over its own duration,
   :func:`._dmp_common.time_scale`). All demonstrations then share the phase grid
   ``x_c = exp(-alpha_x c / (C - 1))``.
2. **Target forces** ``f^m_target (C, D)`` of each aligned demonstration (5.7) / (2.19),
   with its own goal ``g_m`` (last sample) and time constant ``tau_m`` (its duration).
3. **Style basis by SVD (2.21).** ``F_all = [f^1; ...; f^M] (M, C D)`` (each
   demonstration's forces flattened over time and dimensions) ``= U Sigma V^T ~ S F_basis``
   with ``S = U[:, :J] (M, J)`` (the style parameters of the demonstrations) and
   ``F_basis = (Sigma V^T)[:J] (J, C D)``. ``J`` is the smallest number with
   ``sum_{j<=J} delta_j / sum_m delta_m >= energy`` (the thesis's 0.9 criterion), unless
   ``n_styles`` fixes it. ``F_all`` is *not* centred (as in (2.21)): the first basis
   carries the common shape.
4. **Basis functions (2.22).** Each basis target ``f^j_basis (C, D)`` is fitted as a
   function of the phase by the DMP's WLS (5.6) on its normalised RBF basis (with the
   phase factor of (5.3)), ``b_j(x; w_j) = x sum_i Psi_i(x) w_{j,i} / sum_i Psi_i(x)``,
   ``W (J, N, D)``. (Matsubara et al. used GPR for this step; WLS keeps the forcing in the
   form ``tg.DMP`` rolls out, and ``f(x, s)`` is then the WLS forcing with weights
   ``sum_j s_j w_j``.)

Task parameters -> style: a Gaussian process (SE kernel (2.27), marginal-likelihood
hyper-parameters, :class:`~torch_tpgmm.baselines.gpr.GaussianProcess`) maps the query
point ``q`` of each demonstration (frames at its first datapoint, flattened, then
PCA-whitened with ``features="pca"``; :mod:`._dmp_common`) to ``[s_m, g_m, y0_m, yd0_m, tau_m]``:
the style and the DMP's own meta-parameters (goal, start, start velocity, duration),
which Matsubara et al. take as given. One kernel for all outputs, each output
standardised (``normalize_y``).

Reproduction: ``s*`` (and goal, start, duration) from the GP's posterior mean at the new
query, forcing ``f(x, s*)``, then the DMP (5.1) rolled out by ``tg.DMP`` (batched,
loop-free). ``time_dim`` handles a time-stamp column as in :class:`~.dmp_gpr.DMPGPR`.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from ..exceptions import NotFittedError
from ..dmp import forcing as Fo
from ._dmp_common import GPDMPBase, time_scale
from ..core.validation import check_float, check_int

__all__ = ["ParametricDMP", "style_dimension"]


def style_dimension(singular_values: Tensor, energy: float = 0.9) -> int:
    """Smallest ``J`` with ``sum_{j<=J} delta_j / sum_m delta_m >= energy`` (2.21); (M,) -> int >= 1."""
    total = singular_values.sum()
    if not bool(total > 0):
        return 1
    ratio = singular_values.cumsum(0) / total
    return int(min(int((ratio < energy - 1e-12).sum()) + 1, singular_values.numel()))


class ParametricDMP(GPDMPBase):
    """Parametric DMP (Matsubara et al. 2011; thesis 2.2.2, (2.20)-(2.22)): a style basis by SVD
    and a GP from task parameters to style.

    After :meth:`fit`: ``n_styles_`` (J), ``singular_values_ (M,)``, ``styles (M, J)`` (S),
    ``basis_targets (J, C, D)`` (F_basis), ``basis_weights (J, N, D)`` (W), ``gp``.

    Parameters
    ----------
    n_frames : int
        P.
    n_features : int
        D, columns of ``X``.
    n_basis : int, default 25
        N, RBF basis functions of the DMP.
    energy : float, default 0.9
        Singular-value criterion for ``J`` (2.21), in (0, 1] (1.0 keeps every non-zero style direction).
    n_styles : int, optional
        Fix ``J`` instead (clipped to M).
    nominal : "median" or int, default "median"
        Index of the nominal demonstration for the alignment, or the one of median length.
    alpha_z : float, default 25.0
    beta_z, alpha_x : float, optional
        DMP gains.
    features : {"pca", "raw"}, default "pca"
        The query point ``q``: PCA-whitened or as it is (module docstring).
    ard : bool, default False
        One GP length-scale per input feature (2.27) (few demonstrations: False).
    noise_std : float, optional
        Initial GP noise std (in standardised output units when ``normalize_y``; None: 1e-2 of
        the signal std).
    optimize_noise : bool, default True
        Fit the noise by marginal likelihood too.
    normalize_y : bool, default True
        Scale each GP output by its std across demonstrations.
    gp_steps : int, default 100
        LBFGS iterations of the marginal-likelihood fit.
    time_dim : "auto", None or int, default "auto"
        A time column of ``X`` (not modelled, regenerated as ``t0 + k dt``): "auto" finds the
        first column that grows by exactly ``dt``; None: every column is modelled.
    dtype : torch.dtype, optional
    device : torch.device or str, optional

    Raises
    ------
    ValueError
        Naming the hyperparameter that is invalid.
    """

    _fitted_attrs = GPDMPBase._fitted_attrs + ("n_styles_", "nominal_")
    _free_shape_keys = GPDMPBase._free_shape_keys + ("styles", "basis_targets", "basis_weights", "singular_values_")

    def __init__(self, n_frames: int, n_features: int, n_basis: int = 25, energy: float = 0.9,
                 n_styles: int | None = None, nominal="median", alpha_z: float = 25.0,
                 beta_z: float | None = None, alpha_x: float | None = None, features: str = "pca",
                 ard: bool = False, noise_std: float | None = None, optimize_noise: bool = True,
                 normalize_y: bool = True, gp_steps: int = 100, time_dim="auto",
                 dtype: torch.dtype | None = None, device=None) -> None:
        super().__init__()
        self._configure(locals())

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params["energy"] = check_float(params["energy"], "energy", minimum=0.0, maximum=1.0, strict_minimum=True)
        if params["n_styles"] is not None:
            params["n_styles"] = check_int(params["n_styles"], "n_styles")
        nominal = params["nominal"]
        if nominal != "median" and (isinstance(nominal, bool) or not isinstance(nominal, int)):
            raise ValueError(f"nominal: expected 'median' or a demonstration index, got {nominal!r}")
        return params

    def _build(self, dtype, device) -> None:
        super()._build(dtype, device)
        fk = dict(dtype=dtype, device=device)
        for name in ("styles", "basis_targets", "basis_weights", "singular_values_", "queries"):
            self.register_buffer(name, torch.zeros(0, **fk))
        self.register_buffer("t0", torch.zeros((), **fk))

    # ------------------------------------------------------------------ fit
    def fit(self, X: Tensor, frames, *, lengths: Sequence[int] | None = None, dt: float = None) -> "ParametricDMP":
        """Steps 1-4 of 2.2.2 (alignment, target forces (5.7), style basis (2.21), basis functions
        (2.22)) and the GP from task parameters to style.

        Parameters
        ----------
        X : Tensor (N, D)
            Stacked demonstrations.
        frames : Frames
            Leading dims (N,) or (M,); the query point of a demonstration is taken at its first datapoint.
        lengths : sequence of int (M,)
            Demonstration lengths, M >= 2, each >= 3.
        dt : float
            Sampling step (required, > 0).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``dt``, ``X``, ``lengths``, ``frames`` or ``nominal`` (out of range).
        """
        demos, lens, dt, Q = self._start_fit(X, frames, lengths, dt, "the parametric DMP")
        M, D, dmp = len(demos), self.n_dims, self.dmp
        # 1. alignment to the nominal demonstration's C samples
        if self.nominal == "median":
            nominal = sorted(range(M), key=lambda m: lens[m])[(M - 1) // 2]
        else:
            if not -M <= self.nominal < M:
                raise ValueError(f"nominal: index {self.nominal} out of range for {M} demonstrations")
            nominal = self.nominal % M
        C = lens[nominal]
        aligned = [time_scale(self._dmp_columns(d), C) for d in demos]
        dts = torch.tensor([dt * (T - 1) / (C - 1) for T in lens], dtype=self.dtype, device=self.t0.device)
        # 2. target forces (5.7) per demonstration, own goal and tau
        tg = dmp.targets(aligned, dts)
        f = tg["f"].reshape(M, C, D)
        phase = tg["s"][:C]  # identical for every aligned demonstration
        # 3. SVD style basis (2.21)
        F_all = f.reshape(M, C * D)
        U, Sv, Vh = torch.linalg.svd(F_all, full_matrices=False)
        J = style_dimension(Sv, self.energy) if self.n_styles is None else min(self.n_styles, Sv.numel())
        S = U[:, :J]  # (M, J)
        F_basis = (Sv[:J, None] * Vh[:J]).reshape(J, C, D)
        # 4. each basis target as a function of the phase (2.22), by the DMP's WLS (5.6)
        W = Fo.fit_wls(phase.expand(J, C), F_basis, dmp.centres, dmp.widths, periodic=False,
                       phase_factor=dmp.phase_factor)  # (J, N, D)
        self.n_styles_, self.nominal_ = J, nominal
        self.singular_values_, self.styles, self.basis_targets, self.basis_weights = Sv, S, F_basis, W
        # GP: task parameters -> [style, goal, start, start velocity, tau]
        meta = torch.cat([S, tg["goal"], tg["y0"], tg["yd0"], tg["tau"].unsqueeze(-1)], -1)
        self._fit_query_gp(Q, meta)
        self.dt_ = dt
        return self

    # ------------------------------------------------------------------ reproduction
    def predict_parameters(self, frames) -> dict:
        """GP posterior mean at the frames' query point(s).

        Parameters
        ----------
        frames : Frames
            Leading dims () or (S,).

        Returns
        -------
        dict
            ``style (..., J)``, ``goal``, ``y0``, ``yd0 (..., D)``, ``tau (...)``, ``weights (..., N, D)
            = sum_j s_j w_j``; leading dims () or (S,).
        """
        out = self._gp_predict(self._query_features(frames), return_cov=False)
        J, D = self.n_styles_, self.n_dims
        s = out[..., :J]
        return dict(style=s, goal=out[..., J:J + D], y0=out[..., J + D:J + 2 * D], yd0=out[..., J + 2 * D:J + 3 * D],
                    tau=out[..., -1], weights=torch.einsum("...j,jnd->...nd", s, self.basis_weights))

    def forcing(self, phase: Tensor, style: Tensor) -> Tensor:
        """The multifactor forcing ``f(x, s) = s^T b(x; W)`` (2.20).

        Parameters
        ----------
        phase : Tensor (..., T)
            Phase values ``x``.
        style : Tensor (..., J)

        Returns
        -------
        Tensor (..., T, D)

        Raises
        ------
        NotFittedError
            Before ``fit``.
        ValueError
            Naming ``phase`` or ``style`` (not finite floating point, wrong J).
        """
        if self.gp is None:
            raise NotFittedError("style: the model is not fitted; call fit first")
        for name, v in (("phase", phase), ("style", style)):
            if not torch.is_tensor(v) or not v.is_floating_point() or not bool(torch.isfinite(v).all()):
                raise ValueError(f"{name}: expected a finite floating-point tensor")
        if style.shape[-1:] != (self.n_styles_,):
            raise ValueError(f"style: expected (..., {self.n_styles_}), got {tuple(style.shape)}")
        w = torch.einsum("...j,jnd->...nd", style, self.basis_weights)
        psi = Fo.forcing_basis(phase, self.dmp.centres, self.dmp.widths, False)
        return (psi @ w) * phase.unsqueeze(-1)

    def rollout(self, frames, n_steps: int, dt: float = None, y0: Tensor | None = None,
                  style: Tensor | None = None, return_derivatives: bool = False):
        """The DMP with the forcing ``f(x, s*)`` rolled out (5.1).

        Parameters
        ----------
        frames : Frames
            Leading dims () (one query) or (S,) (one per frame set; for moving frames pass the set at
            the start).
        n_steps : int
            Positive.
        dt : float, optional
            Step (default the demonstrations').
        y0 : Tensor (..., D_dmp), optional
            Overrides the regressed start.
        style : Tensor (..., J), optional
            Overrides ``s*`` (e.g. a demonstration's ``styles[m]``).
        return_derivatives : bool, default False
            Also velocities and accelerations.

        Returns
        -------
        Tensor (n_steps, D) or (S, n_steps, D)
            With ``return_derivatives`` the tuple ``(y, yd, ydd)``.

        Raises
        ------
        ValueError
            Naming ``n_steps``, ``dt``, ``y0`` or ``style``.
        """
        n_steps, dt = self._reproduce_args(n_steps, dt)
        p = self.predict_parameters(frames)
        if style is not None:
            style = torch.as_tensor(style, dtype=self.dtype, device=self.t0.device)
            if style.shape[-1:] != (self.n_styles_,) or not bool(torch.isfinite(style).all()):
                raise ValueError(f"style: expected a finite tensor (..., {self.n_styles_})")
            p["weights"] = torch.einsum("...j,jnd->...nd", style, self.basis_weights)
        return self._rollout(p, y0, n_steps, dt, return_derivatives)

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        return (f"n_frames={self.n_frames}, n_features={self.n_features}, n_basis={self.n_basis}, "
                f"energy={self.energy}, n_styles={self.n_styles}, time_dim={self.time_dim!r}")
