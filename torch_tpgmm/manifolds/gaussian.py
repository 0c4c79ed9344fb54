"""Gaussians on Riemannian manifolds: density, sampling, product, conditioning, GMR.

The Riemannian Gaussian of Zeestraten et al. (RA-L 2017; Pennec 2006's approximation of the
maximum-entropy distribution) has a mean ``mu`` on the manifold and a covariance ``Sigma``
in the tangent space at ``mu``:

    N_M(x | mu, Sigma) = (2 pi)^{-d/2} |Sigma|^{-1/2} exp(-1/2 Log_mu(x)^T Sigma^{-1} Log_mu(x)).

Its log-density is evaluated with the Cholesky factor of ``Sigma`` (one whitening solve).
The product and the conditioning have no closed form on a curved manifold; both are the
Gauss-Newton iterations of Zeestraten et al. (2017) (riepybdlib ``Gaussian.__mul__`` and
``Gaussian.condition``), run in the tangent space of the current estimate with the
covariances parallel-transported to it, and stopped when the update's tangent norm is at
most ``tol`` (default ``64 eps``; ``max_iter`` at most, then a ``ConvergenceWarning``):

- **product** ``prod_j N_M(mu_j, Sigma_j)``: with ``Gamma_j`` the transport from ``mu_j`` to
  the estimate ``m`` and ``Lambda_j' = Gamma_j Sigma_j^{-1} Gamma_j^T``,
  ``Lambda = sum_j Lambda_j'``, ``Delta = Lambda^{-1} sum_j Lambda_j' Log_m(mu_j)``,
  ``m <- Exp_m(Delta)``; the result is ``N_M(m, Lambda^{-1})``, ``Lambda`` at the final ``m``.
  In ``R^d`` the first step gives the Euclidean product (3.2)-(3.3) exactly.
- **conditioning** of a joint Gaussian over ``(I, O)`` on ``x_I``: with the gain
  ``G = Sigma_OI Sigma_II^{-1}`` and the Schur complement ``S = Sigma_OO - G Sigma_IO`` at
  ``mu``, and ``Gamma`` the transport of the output factor from ``mu_O`` to the estimate
  ``x_O`` (the input factor stays at ``mu_I``),
  ``Delta = Log_{x_O}(mu_O) + Gamma G Log_{mu_I}(x_I)``, ``x_O <- Exp_{x_O}(Delta)``; the
  conditional is ``N_M(x_O, Gamma S Gamma^T)``. This is riepybdlib's update in precision form,
  ``Log_{x_O}(mu_O) - Lambda_OO'^{-1} Lambda_OI' Log_{mu_I}(x_I)``, written with covariances.
- **GMR** (Zeestraten et al. 2017, GMR on manifolds): weights
  ``h_k = softmax_k(log pi_k + log N(Log_{mu_I,k}(x_I) | 0, Sigma_II,k))``, the conditional of
  every component as above, the estimate ``x_hat`` = the ``h``-weighted Karcher mean of the
  components' conditional means ``m_k``, and the covariance in the tangent space at
  ``x_hat`` from the conditionals transported there (``Gamma_k`` from ``m_k`` to ``x_hat``):
  ``"moment_matching"`` (default) ``sum_k h_k (Gamma_k S_k' Gamma_k^T + d_k d_k^T)`` with
  ``d_k = Log_{x_hat}(m_k)`` (the law of total covariance in that tangent space),
  ``"weighted"`` ``sum_k h_k Gamma_k S_k' Gamma_k^T`` (riepybdlib's ``GMM.gmr``),
  ``"weighted_squared"`` ``sum_k h_k^2 Gamma_k S_k' Gamma_k^T`` (the thesis's (2.31) form).
  On ``R^d`` all of this is GMR (2.29)-(2.31) exactly.

Shapes: ``n`` ambient and ``d`` tangent dimensions, ``K`` components, ``P`` Gaussians in a
product; leading dims broadcast as in :func:`torch_tpgmm.gmr.regress`.
"""
from __future__ import annotations

import warnings

import torch
from torch import Tensor

from ..core import gaussian as G
from ..exceptions import ConvergenceWarning
from ..mixtures.gmr import check_covariance, combine, conditional_mixture
from .spaces import MEAN_MAX_ITER, Manifold, default_tol
from ..core.validation import torch_generator

__all__ = ["log_prob", "component_log_prob", "sample", "product", "gmr"]


def _whitening(scale_tril: Tensor) -> Tensor:
    """``L^{-1}`` (..., d, d) by one triangular solve on the identity (shared by every point)."""
    eye = torch.eye(scale_tril.shape[-1], dtype=scale_tril.dtype, device=scale_tril.device)
    return torch.linalg.solve_triangular(scale_tril, eye.expand_as(scale_tril), upper=False)


def log_prob(manifold: Manifold, x: Tensor, mean: Tensor, scale_tril: Tensor) -> Tensor:
    """``log N_M(x | mean, L L^T)`` (tangent-space Gaussian at ``mean``).

    Parameters
    ----------
    manifold : Manifold
        The manifold.
    x : Tensor (..., n)
        Points.
    mean : Tensor (..., n)
        Mean (a point).
    scale_tril : Tensor (..., d, d)
        Cholesky factor of the covariance.

    Returns
    -------
    Tensor (...)
    """
    u = manifold.log(x, mean)
    d = u.shape[-1]
    return -0.5 * (d * G.LOG_2PI + G.mahalanobis(u, scale_tril)) - G.half_log_det(scale_tril)


def component_log_prob(manifold: Manifold, X: Tensor, means: Tensor, scale_tril: Tensor) -> Tensor:
    """``log N_M(x_n | mu_k, Sigma_k)`` of every row and component.

    The tangent vectors ``Log_{mu_k}(x_n)`` are whitened by ``L_k^{-1}`` (one triangular solve per
    component, then one batched product over the points).

    Parameters
    ----------
    manifold : Manifold
        The manifold.
    X : Tensor (..., N, n)
        Points.
    means : Tensor (..., K, n)
        Component means (points).
    scale_tril : Tensor (..., K, d, d)
        Cholesky factors of the tangent-space covariances.

    Returns
    -------
    Tensor (..., N, K)
    """
    U = manifold.log(X.unsqueeze(-2), means.unsqueeze(-3))  # (..., N, K, d)
    W = _whitening(scale_tril)  # (..., K, d, d)
    Y = (W.unsqueeze(-4) @ U.unsqueeze(-1)).squeeze(-1)
    d = U.shape[-1]
    return -0.5 * (d * G.LOG_2PI + Y.pow(2).sum(-1)) - G.half_log_det(scale_tril).unsqueeze(-2)


def sample(manifold: Manifold, mean: Tensor, covariance: Tensor, n: int,
           random_state: int | torch.Generator | None = None) -> Tensor:
    """``n`` draws ``Exp_mean(L eps)``, ``eps ~ N(0, I)`` (Zeestraten et al. 2017; riepybdlib ``Gaussian.sample``).

    Parameters
    ----------
    manifold : Manifold
        The manifold.
    mean : Tensor (..., n_amb)
        Mean (a point).
    covariance : Tensor (..., d, d)
        Tangent-space covariance.
    n : int
        Number of draws.
    random_state : None, int or torch.Generator, default None
        The randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).

    Returns
    -------
    Tensor (..., n, n_amb)

    Raises
    ------
    ValueError
        If the covariance is not positive definite.
    """
    L = G.cholesky(covariance, "covariance")
    eps = torch.randn(*L.shape[:-2], n, L.shape[-1], 1, generator=torch_generator(random_state), device="cpu",
                      dtype=torch.float64)
    u = (L.unsqueeze(-3) @ eps.to(dtype=L.dtype, device=L.device)).squeeze(-1)
    return manifold.exp(u, mean.unsqueeze(-2))


def _converged(step: Tensor, tol: float) -> bool:
    return step.numel() == 0 or float(step.detach().norm(dim=-1).max()) <= tol


def _warn(what: str, tol: float, max_iter: int) -> None:
    warnings.warn(f"{what}: the iteration did not reach tol={tol:g} in max_iter={max_iter} iterations",
                  ConvergenceWarning, stacklevel=3)


def product(manifold: Manifold, means: Tensor, covariances: Tensor, mask: Tensor | None = None, *,
            init: Tensor | None = None, max_iter: int = MEAN_MAX_ITER, tol: float | None = None
            ) -> tuple[Tensor, Tensor]:
    """Product of Gaussians on the manifold (module docstring).

    Entries where ``mask`` is False are never read (they may be NaN).

    Parameters
    ----------
    manifold : Manifold
        The manifold.
    means : Tensor (..., P, n)
        The factors' means.
    covariances : Tensor (..., P, d, d)
        Their tangent-space covariances.
    mask : Tensor (..., P) of bool, or None, default None
        Observed factors.
    init : Tensor (..., n) or None, default None
        Start of the iteration (default the first observed mean).
    max_iter : int, default 100
        Iterations at most.
    tol : float or None, default None
        Stopping threshold (default ``64 eps``).

    Returns
    -------
    mean : Tensor (..., n)
    covariance : Tensor (..., d, d)

    Raises
    ------
    ValueError
        If a covariance is not positive definite or a product has no observed Gaussian.
    """
    d = manifold.dim
    eye = torch.eye(d, dtype=means.dtype, device=means.device)
    if mask is not None:
        if bool((~mask).all(-1).any()):
            raise ValueError("mask: every product needs at least one observed Gaussian")
        first = mask.long().argmax(-1, keepdim=True)  # (...,1): the first observed Gaussian
        start = torch.gather(means, -2, first.unsqueeze(-1).expand(*first.shape, means.shape[-1])).squeeze(-2)
        means = torch.where(mask.unsqueeze(-1), means, start.unsqueeze(-2))
        covariances = torch.where(mask[..., None, None], covariances, eye)
    else:
        start = means[..., 0, :]
    L = G.cholesky(covariances, "covariances")
    prec = torch.cholesky_inverse(L)  # (..., P, d, d)
    if mask is not None:
        prec = prec * mask.to(prec.dtype)[..., None, None]
    tol = default_tol(means.dtype) if tol is None else float(tol)
    m = start if init is None else init.expand_as(start)
    for it in range(max_iter):
        T = manifold.transport_matrix(means, m.unsqueeze(-2))  # (..., P, d, d) from mu_j to m
        lam_j = T @ prec @ T.transpose(-1, -2)
        lam = G.symmetrize(lam_j.sum(-3))
        eta = (lam_j @ manifold.log(means, m.unsqueeze(-2)).unsqueeze(-1)).sum(-3)  # (..., d, 1)
        L_lam = G.cholesky(lam, "product precision")
        delta = torch.cholesky_solve(eta, L_lam).squeeze(-1)
        if _converged(delta, tol):
            break
        m = manifold.exp(delta, m)
    else:
        _warn("manifolds.product", tol, max_iter)
    return m, G.symmetrize(torch.cholesky_inverse(L_lam))


def gmr(manifold: Manifold, log_weights: Tensor, means: Tensor, covariances: Tensor, x_in: Tensor,
        input_dims, output_dims, covariance: str = "moment_matching", return_weights: bool = False, *,
        max_iter: int = MEAN_MAX_ITER, tol: float | None = None):
    """GMR on the manifold (module docstring): ``p(x_O | x_I)`` as a point and a covariance.

    Differentiable; ``*S`` is ``*B`` broadcast with ``*Q``.

    Parameters
    ----------
    manifold : Manifold
        The manifold.
    log_weights : Tensor (*B, K)
        Log mixture weights.
    means : Tensor (*B, K, n)
        Component means (points).
    covariances : Tensor (*B, K, d, d)
        Tangent-space covariances.
    x_in : Tensor (*Q, n_I)
        Points of the input sub-manifold.
    input_dims : sequence of int
        Ambient indices of the inputs (:meth:`Manifold.submanifold`).
    output_dims : sequence of int
        Ambient indices of the outputs.
    covariance : {"moment_matching", "weighted", "weighted_squared"}, default "moment_matching"
        The output covariance estimator: exact moment matching, ``sum_i h_i Sigma_i`` (4.8) or
        ``sum_i h_i^2 Sigma_i`` (2.31).
    return_weights : bool, default False
        Also return the GMR weights.
    max_iter : int, default 100
        Iterations of the output mean.
    tol : float or None, default None
        Stopping threshold (default ``64 eps``).

    Returns
    -------
    mean : Tensor (*S, n_O)
        Points of the output sub-manifold.
    covariance : Tensor (*S, d_O, d_O)
        In the tangent space at them.
    weights : Tensor (*S, K)
        Only with ``return_weights``.

    Raises
    ------
    ValueError
        If ``covariance`` is unknown or the dimensions do not split the manifold.
    """
    check_covariance(covariance)
    i, o = G.split_dims(input_dims, output_dims, manifold.ambient_dim)
    man_i, ti = manifold.submanifold(i)
    man_o, to = manifold.submanifold(o)
    x_in = man_i.check_points(x_in, "x_in", dtype=means.dtype, device=means.device)
    tol = default_tol(means.dtype) if tol is None else float(tol)
    mu_i, mu_o = means[..., i], means[..., o]
    # the query-independent parts (L_II, G, S) of the tangent covariances: GMR's own precomputation
    cm = conditional_mixture(None, torch.zeros_like(covariances[..., 0]), covariances, ti, to, log_weights=log_weights)
    L_ii, gain, S = cm.scale_tril_in, cm.gain, cm.covariance
    u_in = man_i.log(x_in.unsqueeze(-2), mu_i)  # (*S, K, di)
    W = _whitening(L_ii)
    r = (W @ u_in.unsqueeze(-1)).squeeze(-1).pow(2).sum(-1)  # (*S, K)
    h = G.softmax(log_weights - G.half_log_det(L_ii) - 0.5 * r, -1)  # (2 pi)^{di/2} cancels
    v = (gain @ u_in.unsqueeze(-1)).squeeze(-1)  # G Log_{mu_I}(x_I): (*S, K, do)
    xo = mu_o.expand(*v.shape[:-1], mu_o.shape[-1])
    for it in range(max_iter):
        T = man_o.transport_matrix(mu_o, xo)  # (*S, K, do, do) from mu_O to the estimate
        delta = man_o.log(mu_o, xo) + (T @ v.unsqueeze(-1)).squeeze(-1)
        if _converged(delta, tol):
            break
        xo = man_o.exp(delta, xo)
    else:
        _warn("manifolds.gmr (conditioning)", tol, max_iter)
    S_k = T @ S @ T.transpose(-1, -2)  # conditional covariances at the conditional means
    mean = man_o._mean(xo, h, None, max_iter, tol)  # h-weighted Karcher mean, (*S, n_O)
    T2 = man_o.transport_matrix(xo, mean.unsqueeze(-2))  # from m_k to x_hat
    dev = man_o.log(xo, mean.unsqueeze(-2))  # d_k = Log_{x_hat}(m_k)
    _, cov = combine(h, dev, T2 @ S_k @ T2.transpose(-1, -2), covariance)
    if return_weights:
        return mean, cov, h
    return mean, cov
