"""Gaussian process regression with a squared-exponential kernel (thesis (2.23)-(2.27), (3.11)-(3.13)).

``GaussianProcess`` maps query points (task parameters) ``Q (M, q)`` to vector outputs
``Y (M, O)``. All outputs share one kernel (one set of hyper-parameters), so the Cholesky
factor of ``K(Q, Q) + sigma_n^2 I`` is computed once for all outputs, as in (3.12) where
the whole output matrix ``Theta`` is regressed at once.

Hyper-parameters (signal std ``sigma_f``, length-scales ``l_i``, noise std ``sigma_n``)
are stored as unconstrained tensors (log of the positive quantity) and fitted by
maximising the log marginal likelihood (Rasmussen and Williams 2006, (2.30)) with torch
autograd, as the thesis's GPR baselines do ("maximizing marginal likelihood", 2.2.3).

Shapes: ``M`` training points, ``q`` query dimension, ``O`` outputs, ``M*`` test points,
``...`` leading dimensions of the test points.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ..core.persistence import PersistentModel
from ..core.validation import as_tensor, check_finite
from ..exceptions import NotFittedError

__all__ = ["GaussianProcess", "se_kernel"]

_LOG_2PI = math.log(2.0 * math.pi)


def se_kernel(Q1: Tensor, Q2: Tensor, lengthscale: Tensor, signal_std: Tensor) -> Tensor:
    """Squared-exponential covariance (2.27).

    ``k(q, q') = sigma_f^2 exp(-1/2 sum_i (q_i - q'_i)^2 / l_i^2)``.

    Q1 (..., N1, q), Q2 (..., N2, q), lengthscale (q,) or (), signal_std () -> (..., N1, N2).
    Computed from scaled differences (not the ``|a|^2 + |b|^2 - 2ab`` expansion) so that the
    diagonal is exactly ``sigma_f^2`` and gradients are exact.
    """
    diff = (Q1.unsqueeze(-2) - Q2.unsqueeze(-3)) / lengthscale
    return signal_std ** 2 * torch.exp(-0.5 * (diff * diff).sum(-1))


class GaussianProcess(PersistentModel, nn.Module):
    """GP regression ``y = g(q) + eps``, ``g ~ GP(m, k_SE)``, ``eps ~ N(0, sigma_n^2)`` (2.23)-(2.27).

    After ``fit``: ``train_inputs (M, q)``, ``train_targets (M, O)`` (as given), ``y_mean (O,)``,
    ``output_std (O,)`` (ones unless ``normalize_y``), ``log_marginal_likelihood_history_``.

    Parameters
    ----------
    n_inputs : int
        Query dimension ``q`` (positive).
    ard : bool, default True
        One length-scale per input dimension as in (2.27), or a single shared one (fewer
        hyper-parameters when there are few training points).
    lengthscale, signal_std, noise_std : float, optional
        Initial hyper-parameters (positive, finite); ``None``: from the data at ``fit``
        (length-scale: std of each input dimension, or 1 for a constant one; signal std: std of
        the centred outputs; noise: 1e-2 of the signal std).
    normalize_y : bool, default False
        False (as in the thesis): outputs are centred only ("after centring", 3.2). True: each
        output column is also divided by its std, so outputs on very different scales share the
        kernel fairly.
    min_noise_std : float, default 1e-6
        Lower bound added to the noise std (keeps ``K + sigma^2 I`` well conditioned); the noise
        is ``min_noise_std + exp(raw)``.
    dtype : torch.dtype, optional
    device : torch.device or str, optional

    Raises
    ------
    ValueError
        Naming ``n_inputs``, ``lengthscale``, ``signal_std``, ``noise_std`` or ``min_noise_std``.
    """

    @property
    def _fitted(self) -> bool:  # the training set is the fitted state (a buffer)
        return self.train_inputs is not None

    @_fitted.setter
    def _fitted(self, value) -> None:
        pass

    def _config(self) -> dict:
        return dict(n_inputs=self.n_inputs, ard=self.ard, **self._init, normalize_y=self.normalize_y,
                    min_noise_std=self.min_noise_std)

    def __init__(
        self,
        n_inputs: int,
        ard: bool = True,
        lengthscale: float | None = None,
        signal_std: float | None = None,
        noise_std: float | None = None,
        normalize_y: bool = False,
        min_noise_std: float = 1e-6,
        dtype: torch.dtype | None = None,
        device=None,
    ) -> None:
        super().__init__()
        if not isinstance(n_inputs, int) or n_inputs < 1:
            raise ValueError(f"n_inputs: expected a positive int, got {n_inputs!r}")
        for name, v in (("lengthscale", lengthscale), ("signal_std", signal_std), ("noise_std", noise_std)):
            if v is not None and not (float(v) > 0 and math.isfinite(float(v))):
                raise ValueError(f"{name}: must be a positive finite number, got {v!r}")
        if not (min_noise_std >= 0):
            raise ValueError(f"min_noise_std: must be >= 0, got {min_noise_std!r}")
        dtype = dtype or torch.get_default_dtype()
        self.n_inputs = n_inputs
        self.ard = bool(ard)
        self.normalize_y = bool(normalize_y)
        self.min_noise_std = float(min_noise_std)
        self._init = dict(lengthscale=lengthscale, signal_std=signal_std, noise_std=noise_std)
        n_ls = n_inputs if ard else 1
        fk = dict(dtype=dtype, device=device)
        self.raw_lengthscale = nn.Parameter(torch.zeros(n_ls, **fk))
        self.raw_signal_std = nn.Parameter(torch.zeros((), **fk))
        self.raw_noise_std = nn.Parameter(torch.full((), math.log(1e-2), **fk))
        self.register_buffer("train_inputs", None)
        self.register_buffer("train_targets", None)
        self.register_buffer("y_mean", None)
        self.register_buffer("output_std", None)
        self.register_buffer("_L", None)
        self.register_buffer("_alpha", None)
        self.log_marginal_likelihood_history_: list[float] = []

    # ------------------------------------------------------------------ hyper-parameters
    @property
    def lengthscale(self) -> Tensor:
        """(q,) if ``ard`` else (1,)."""
        return self.raw_lengthscale.exp()

    @property
    def signal_std(self) -> Tensor:
        """Signal std ``sigma_f`` (), positive."""
        return self.raw_signal_std.exp()

    @property
    def noise_std(self) -> Tensor:
        """Noise std ``sigma_n = min_noise_std + exp(raw)`` ()."""
        return self.min_noise_std + self.raw_noise_std.exp()

    def kernel(self, Q1: Tensor, Q2: Tensor) -> Tensor:
        """The SE kernel ``K(Q1, Q2)`` (2.27) with the process's hyper-parameters.

        Parameters
        ----------
        Q1 : Tensor (..., N1, q)
        Q2 : Tensor (..., N2, q)

        Returns
        -------
        Tensor (..., N1, N2)
        """
        return se_kernel(Q1, Q2, self.lengthscale, self.signal_std)

    # ------------------------------------------------------------------ checks
    def _check_Q(self, Q: Tensor, name: str) -> Tensor:
        Q = check_finite(as_tensor(Q, name), name)
        if Q.dim() == 1 and self.n_inputs == 1:
            Q = Q.unsqueeze(-1)
        if Q.dim() < 2 or Q.shape[-1] != self.n_inputs:
            raise ValueError(f"{name}: expected shape (..., M, {self.n_inputs}), got {tuple(Q.shape)}")
        return Q

    def _prepare(self, Q: Tensor, Y: Tensor) -> tuple[Tensor, Tensor, bool]:
        Q = self._check_Q(Q, "Q")
        if Q.dim() != 2:
            raise ValueError(f"Q: expected shape (M, {self.n_inputs}), got {tuple(Q.shape)}")
        Y = check_finite(as_tensor(Y, "Y"), "Y")
        squeeze = Y.dim() == 1
        if squeeze:
            Y = Y.unsqueeze(-1)
        if Y.dim() != 2 or Y.shape[0] != Q.shape[0]:
            raise ValueError(f"Y: expected shape ({Q.shape[0]},) or ({Q.shape[0]}, O), one row per row of Q "
                             f"{tuple(Q.shape)}, got {tuple(Y.shape)}")
        if Q.shape[0] < 1:
            raise ValueError("Q: needs at least one training point")
        p = self.raw_signal_std
        return Q.to(dtype=p.dtype, device=p.device), Y.to(dtype=p.dtype, device=p.device), squeeze

    # ------------------------------------------------------------------ likelihood
    def _standardise(self, Y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        mean = Y.mean(0)
        Yc = Y - mean
        if self.normalize_y and Y.shape[0] > 1:
            std = Yc.std(0, correction=0)
            std = torch.where(std > 0, std, torch.ones_like(std))
        else:
            std = torch.ones_like(mean)
        return Yc / std, mean, std

    def _gram_cholesky(self, Q: Tensor) -> Tensor:
        M = Q.shape[-2]
        eye = torch.eye(M, dtype=Q.dtype, device=Q.device)
        K = self.kernel(Q, Q) + self.noise_std ** 2 * eye
        L, info = torch.linalg.cholesky_ex(K)
        if bool((info != 0).any()):
            raise ValueError("Q: K(Q, Q) + sigma_n^2 I is not positive definite (duplicate queries with ~0 noise?)")
        return L

    def log_marginal_likelihood(self, Q: Tensor | None = None, Y: Tensor | None = None) -> Tensor:
        """Log marginal likelihood of the (centred) outputs, summed over output columns.

        ``log p(Y|Q) = sum_o [-1/2 y_o^T (K + sigma_n^2 I)^{-1} y_o - 1/2 log|K + sigma_n^2 I| - M/2 log 2 pi]``
        (Rasmussen and Williams (2.30); the prior of (2.24)/(3.11)), minus ``M sum_o log s_o`` when
        outputs are scaled (``normalize_y``). Differentiable in the hyper-parameters and in ``Q``, ``Y``.

        Parameters
        ----------
        Q : Tensor (M, q), optional
            Default: the training inputs.
        Y : Tensor (M,) or (M, O), optional
            Default: the training targets.

        Returns
        -------
        Tensor ()

        Raises
        ------
        ValueError
            Naming ``Q`` (no training data, bad shape, Gram matrix not positive definite) or ``Y``.
        """
        if Q is None or Y is None:
            if self.train_inputs is None:
                raise ValueError("Q: no training data; call fit(Q, Y) or pass Q and Y")
            Q = self.train_inputs if Q is None else Q
            Y = self.train_targets if Y is None else Y
        Q, Y, _ = self._prepare(Q, Y)
        Ys, _, std = self._standardise(Y)
        L = self._gram_cholesky(Q)
        alpha = torch.cholesky_solve(Ys, L)
        M, O = Ys.shape
        return (
            -0.5 * (Ys * alpha).sum()
            - O * L.diagonal().log().sum()
            - 0.5 * M * O * _LOG_2PI
            - M * std.log().sum()
        )

    # ------------------------------------------------------------------ fit / predict
    def _init_hyperparameters(self, Q: Tensor, Y: Tensor) -> None:
        with torch.no_grad():
            ls, sf, sn = self._init["lengthscale"], self._init["signal_std"], self._init["noise_std"]
            if ls is None:
                s = Q.std(0, correction=0) if Q.shape[0] > 1 else torch.ones(Q.shape[1], dtype=Q.dtype)
                s = torch.where(s > 1e-12, s, torch.ones_like(s))
                init = s if self.ard else s.mean().reshape(1)
                self.raw_lengthscale.copy_(init.log())
            else:
                self.raw_lengthscale.fill_(math.log(ls))
            Ys, _, _ = self._standardise(Y)
            y_std = float(Ys.std(correction=0)) if Ys.numel() > 1 else 1.0
            y_std = y_std if y_std > 1e-12 else 1.0
            sf = y_std if sf is None else sf
            self.raw_signal_std.fill_(math.log(sf))
            sn = 1e-2 * sf if sn is None else sn
            self.raw_noise_std.fill_(math.log(max(sn - self.min_noise_std, 1e-12)))

    def fit(
        self,
        Q: Tensor,
        Y: Tensor,
        optimize: bool = True,
        steps: int = 100,
        lr: float = 0.1,
        optimizer: str = "lbfgs",
        init_hyperparameters: bool = True,
        optimize_noise: bool = True,
    ) -> "GaussianProcess":
        """Store the training set and (optionally) maximise the marginal likelihood.

        Pre-computes ``[K(Q, Q) + sigma^2 I]^{-1} Y`` for (3.12). The best hyper-parameters seen are
        kept. The module follows Q's dtype and device.

        Parameters
        ----------
        Q : Tensor (M, q)
            Query points.
        Y : Tensor (M,) or (M, O)
            Outputs.
        optimize : bool, default True
            False keeps the hyper-parameters (given at construction or set by hand).
        steps : int, default 100
            LBFGS iterations or Adam steps (>= 0).
        lr : float, default 0.1
            Adam's step size.
        optimizer : {"lbfgs", "adam"}, default "lbfgs"
            LBFGS with a strong-Wolfe line search, or Adam.
        init_hyperparameters : bool, default True
            Initialise the hyper-parameters from the data (or the constructor's values).
        optimize_noise : bool, default True
            False keeps ``sigma_n`` fixed (e.g. a small noise to interpolate the training points).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``optimizer``, ``steps``, ``Q`` or ``Y``.
        """
        if optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"optimizer: expected 'lbfgs' or 'adam', got {optimizer!r}")
        if not isinstance(steps, int) or steps < 0:
            raise ValueError(f"steps: expected a non-negative int, got {steps!r}")
        if torch.is_tensor(Q) and Q.is_floating_point() and (
            Q.dtype != self.raw_signal_std.dtype or Q.device != self.raw_signal_std.device
        ):
            self.to(dtype=Q.dtype, device=Q.device)  # dtype/device follow the inputs
        Q, Y, _ = self._prepare(Q, Y)
        self.train_inputs = Q.detach().clone()
        self.train_targets = Y.detach().clone()
        if init_hyperparameters:
            self._init_hyperparameters(Q, Y)
        self.log_marginal_likelihood_history_ = []
        if optimize and steps > 0:
            params = [self.raw_lengthscale, self.raw_signal_std]
            if optimize_noise:
                params.append(self.raw_noise_std)
            scale = 1.0 / (Y.numel())
            # keep log-hyper-parameters in a sane box so that the LBFGS line search
            # cannot send them to +-inf with very few training points
            lo, hi = math.log(1e-4), math.log(1e4)
            best = [p.detach().clone() for p in params]
            best_val = [float("inf")]

            def nll() -> Tensor:
                try:
                    v = -self.log_marginal_likelihood(Q, Y) * scale
                except ValueError:
                    return torch.tensor(float("inf"), dtype=Q.dtype, device=Q.device, requires_grad=True)
                return v

            if optimizer == "lbfgs":
                opt = torch.optim.LBFGS(params, lr=1.0, max_iter=steps, line_search_fn="strong_wolfe",
                                        tolerance_grad=1e-9, tolerance_change=1e-12)

                def closure():
                    opt.zero_grad()
                    v = nll()
                    if torch.isfinite(v):
                        v.backward()
                        if float(v.detach()) < best_val[0]:
                            best_val[0] = float(v.detach())
                            for b, p in zip(best, params):
                                b.copy_(p.detach())
                        self.log_marginal_likelihood_history_.append(-float(v.detach()) / scale)
                    return v

                try:
                    opt.step(closure)
                except (RuntimeError, ValueError):
                    pass
            else:
                opt = torch.optim.Adam(params, lr=lr)
                for _ in range(steps):
                    opt.zero_grad()
                    v = nll()
                    if not torch.isfinite(v):
                        break
                    if float(v.detach()) < best_val[0]:
                        best_val[0] = float(v.detach())
                        for b, p in zip(best, params):
                            b.copy_(p.detach())
                    self.log_marginal_likelihood_history_.append(-float(v.detach()) / scale)
                    v.backward()
                    opt.step()
                    with torch.no_grad():
                        for p in params:
                            p.clamp_(lo, hi)
            with torch.no_grad():  # keep the best point seen (LBFGS may end on a worse trial)
                v_end = nll()
                if not torch.isfinite(v_end) or float(v_end) > best_val[0]:
                    for b, p in zip(best, params):
                        p.copy_(b)
                for p in params:
                    p.clamp_(lo, hi)
        self._precompute()
        return self

    def set_hyperparameters(self, lengthscale=None, signal_std=None, noise_std=None) -> "GaussianProcess":
        """Set hyper-parameters by hand on a fitted process (None: keep) and recompute the factor of
        ``K(Q, Q) + sigma^2 I`` for (3.12).

        Parameters
        ----------
        lengthscale : float or sequence of float (q,), optional
            Positive.
        signal_std : float, optional
            Positive.
        noise_std : float, optional
            Above ``min_noise_std``.

        Returns
        -------
        self

        Raises
        ------
        NotFittedError
            Before ``fit``.
        ValueError
            Naming the hyper-parameter that is not positive finite (or of the wrong length).
        """
        if self.train_inputs is None:
            raise NotFittedError("lengthscale: the process is not fitted; call fit(Q, Y) first")
        with torch.no_grad():
            if lengthscale is not None:
                ls = torch.as_tensor(lengthscale, dtype=self.raw_lengthscale.dtype).reshape(-1)
                if not bool((ls > 0).all() and torch.isfinite(ls).all()) or ls.numel() not in (1, self.raw_lengthscale.numel()):
                    raise ValueError(f"lengthscale: expected positive finite value(s), one or {self.raw_lengthscale.numel()}, "
                                     f"got {lengthscale!r}")
                self.raw_lengthscale.copy_(ls.log().expand_as(self.raw_lengthscale))
            if signal_std is not None:
                if not (float(signal_std) > 0 and math.isfinite(float(signal_std))):
                    raise ValueError(f"signal_std: must be a positive finite number, got {signal_std!r}")
                self.raw_signal_std.fill_(math.log(float(signal_std)))
            if noise_std is not None:
                if not (float(noise_std) > self.min_noise_std and math.isfinite(float(noise_std))):
                    raise ValueError(f"noise_std: must be finite and above min_noise_std={self.min_noise_std}, "
                                     f"got {noise_std!r}")
                self.raw_noise_std.fill_(math.log(float(noise_std) - self.min_noise_std))
        self._precompute()
        return self

    def _precompute(self) -> None:
        with torch.no_grad():
            Ys, mean, std = self._standardise(self.train_targets)
            L = self._gram_cholesky(self.train_inputs)
            self.y_mean, self.output_std = mean, std
            self._L = L
            self._alpha = torch.cholesky_solve(Ys, L)

    def predict(self, Q_star: Tensor, return_cov: bool = True, full_cov: bool = True,
                include_noise: bool = False):
        """Posterior of the outputs at new query points (3.12)-(3.13) / (2.25)-(2.26).

        mean ``= y_mean + s * K(Q*, Q)[K(Q, Q) + sigma^2 I]^{-1} Y_c``, cov
        ``= K(Q*, Q*) - K(Q*, Q)[K(Q, Q) + sigma^2 I]^{-1} K(Q, Q*)``. ``cov`` is shared by all outputs
        (one kernel); with ``normalize_y`` output ``o`` has covariance ``output_std[o]**2 * cov``.
        Differentiable in ``Q_star`` and the hyper-parameters.

        Parameters
        ----------
        Q_star : Tensor (..., M*, q) or (q,)
            Test points (one point for (q,)).
        return_cov : bool, default True
        full_cov : bool, default True
            The full covariance, or its diagonal.
        include_noise : bool, default False
            Add ``sigma_n^2`` (the predictive covariance of noisy outputs).

        Returns
        -------
        mean : Tensor (..., M*, O)
        cov : Tensor (..., M*, M*) or (..., M*)
            Only with ``return_cov`` (the diagonal without ``full_cov``).

        Raises
        ------
        NotFittedError
            Before ``fit``.
        ValueError
            Naming ``Q_star`` (bad shape, NaN/Inf).
        """
        if self.train_inputs is None:
            raise NotFittedError("Q_star: the process is not fitted; call fit(Q, Y) first")
        single = torch.is_tensor(Q_star) and Q_star.dim() == 1 and self.n_inputs > 1
        if single:
            Q_star = Q_star.unsqueeze(0)
        Q_star = self._check_Q(Q_star, "Q_star").to(dtype=self.train_inputs.dtype, device=self.train_inputs.device)
        Q = self.train_inputs
        if torch.is_grad_enabled() and (Q_star.requires_grad or self.raw_signal_std.requires_grad):
            Ys, _, _ = self._standardise(self.train_targets)
            L = self._gram_cholesky(Q)
            alpha = torch.cholesky_solve(Ys, L)
        else:
            L, alpha = self._L, self._alpha
        Ks = self.kernel(Q_star, Q)  # (..., M*, M)
        mean = self.y_mean + self.output_std * (Ks @ alpha)
        if single:
            mean = mean.squeeze(-2)
        if not return_cov:
            return mean
        # v = L^{-1} K(Q, Q*)  (..., M, M*)
        Lb = L.expand(*Ks.shape[:-2], *L.shape)
        v = torch.linalg.solve_triangular(Lb, Ks.transpose(-1, -2), upper=False)
        if full_cov:
            cov = self.kernel(Q_star, Q_star) - v.transpose(-1, -2) @ v
            cov = 0.5 * (cov + cov.transpose(-1, -2))
            if include_noise:
                cov = cov + self.noise_std ** 2 * torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
            if single:
                cov = cov.squeeze(-1).squeeze(-1)
        else:
            cov = (self.signal_std ** 2 - (v * v).sum(-2)).clamp_min(0.0)
            if include_noise:
                cov = cov + self.noise_std ** 2
            if single:
                cov = cov.squeeze(-1)
        return mean, cov

    def forward(self, Q_star: Tensor) -> Tensor:
        """Posterior mean at ``Q_star`` (:meth:`predict` without the covariance).

        Parameters
        ----------
        Q_star : Tensor (..., M*, q)

        Returns
        -------
        Tensor (..., M*, O)
        """
        return self.predict(Q_star, return_cov=False)

    def extra_repr(self) -> str:
        """Returns
        -------
        str
        """
        return f"n_inputs={self.n_inputs}, ard={self.ard}, normalize_y={self.normalize_y}"
