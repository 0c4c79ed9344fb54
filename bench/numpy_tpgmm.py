"""A NumPy reference implementation of TP-GMM EM (3.4)-(3.7), with masks (4.4)-(4.6).

The peer implementation for ``bench/bench_tpgmm.py``: written straight from the thesis's
equations, vectorised over datapoints with ``einsum`` and batched ``numpy.linalg`` calls
(no Python loop over datapoints; the loops are over EM iterations only). It forms the
product (3.2)-(3.3) per datapoint and component in covariance form, as the equations
read: ``Sigma_{n,i} = (sum_j (A Z^Sigma A^T)^{-1})^{-1}``.

    python bench/numpy_tpgmm.py [--tiny]   # self-check against torch_tpgmm on a small task

Shapes: X (N, D); A (N, P, D, D); b (N, P, D); mask (N, P) bool or None;
priors (K,), Z_mu (P, K, D), Z_sigma (P, K, D, D); responsibilities (N, K).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

LOG_2PI = np.log(2 * np.pi)


def project(X, A, b):
    """Local data ``z_{n,j} = A_{n,j}^{-1} (x_n - b_{n,j})`` (used by (3.5)-(3.6)): (N, P, D)."""
    return np.linalg.solve(A, (X[:, None, :] - b)[..., None])[..., 0]


def product(A, b, Z_mu, Z_sigma, mask=None):
    """(3.1)-(3.3) / (4.1)-(4.3) per datapoint: means (N, K, D), covariances (N, K, D, D)."""
    S = np.einsum("npab,pkbc,npdc->npkad", A, Z_sigma, A)  # A Z^Sigma A^T (N, P, K, D, D)
    prec = np.linalg.inv(S)
    if mask is not None:
        prec = prec * mask[:, :, None, None, None]
    m = np.einsum("npab,pkb->npka", A, Z_mu) + b[:, :, None, :]  # A Z^mu + b (N, P, K, D)
    cov = np.linalg.inv(prec.sum(1))  # (3.2)
    mean = np.einsum("nkab,nkb->nka", cov, np.einsum("npkab,npkb->nka", prec, m))  # (3.3)
    return mean, cov


def log_gauss(X, mean, cov):
    """log N(x_n | mu_{n,k}, Sigma_{n,k}): (N, K)."""
    d = X[:, None, :] - mean
    _, logdet = np.linalg.slogdet(cov)
    maha = np.einsum("nka,nka->nk", d, np.linalg.solve(cov, d[..., None])[..., 0])
    return -0.5 * (X.shape[1] * LOG_2PI + logdet + maha)


def e_step(X, A, b, priors, Z_mu, Z_sigma, mask=None):
    """(3.4)/(4.4): responsibilities (N, K) and the mean log-likelihood."""
    mean, cov = product(A, b, Z_mu, Z_sigma, mask)
    lp = np.log(priors) + log_gauss(X, mean, cov)
    mx = lp.max(1, keepdims=True)
    ll = mx[:, 0] + np.log(np.exp(lp - mx).sum(1))
    return np.exp(lp - ll[:, None]), float(ll.mean())


def m_step(Z, gamma, reg_covar=1e-6, mask=None):
    """(3.5)-(3.7) / (4.5)-(4.6) from local data Z (N, P, D) and gamma (N, K)."""
    N, P, D = Z.shape
    priors = gamma.sum(0) / N
    w = np.broadcast_to(gamma[:, None, :], (N, P, gamma.shape[1]))
    if mask is not None:
        w = w * mask[:, :, None]  # frame j sums over W_j only
    wsum = w.sum(0)  # (P, K)
    Z_mu = np.einsum("npk,npa->pka", w, Z) / wsum[..., None]
    dz = Z[:, :, None, :] - Z_mu[None]  # A^{-1}(x - mu~) = z - Z^mu  (N, P, K, D)
    Z_sigma = np.einsum("npk,npka,npkb->pkab", w, dz, dz) / wsum[..., None, None] + reg_covar * np.eye(D)
    return priors, Z_mu, Z_sigma


def fit(X, A, b, resp0, n_iter, reg_covar=1e-6, mask=None):
    """EM from initial responsibilities resp0 (N, K): returns (priors, Z_mu, Z_sigma), history."""
    Z = project(X, A, b)
    if mask is not None:
        Z = np.where(mask[..., None], Z, 0.0)
    params = m_step(Z, resp0, reg_covar, mask)
    history = []
    for _ in range(n_iter):
        gamma, ll = e_step(X, A, b, *params, mask=mask)
        history.append(ll)
        params = m_step(Z, gamma, reg_covar, mask)
    return params, history


def _self_check(tiny: bool) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import torch

    from torch_tpgmm.mixtures import initialisation as initialisers
    from torch_tpgmm.datasets.synthetic import reaching_task
    from torch_tpgmm.mixtures.tpgmm import TPGMM

    task = reaching_task(n_demos=3 if tiny else 5, n_steps=50 if tiny else 200, moving=True)
    X, fr, L = task.X, task.frames, task.lengths
    K, n_iter = 4, 10
    R = initialisers.kbins(X.shape[0], K, lengths=L, dtype=torch.float64).numpy()
    (pi, mu, sig), _ = fit(X.numpy(), fr.A.numpy(), fr.b.numpy(), R, n_iter)
    tp = TPGMM(K, 2, 3, dtype=torch.float64).fit(X, fr, lengths=L, max_iter=n_iter, tol=0)
    err = max(np.abs(pi - tp.weights.detach().numpy()).max(), np.abs(mu - tp.means.detach().numpy()).max(),
              np.abs(sig - tp.covariances.detach().numpy()).max())
    print(f"numpy (3.4)-(3.7) vs torch_tpgmm after {n_iter} EM iterations: max |diff| = {err:.2e}")
    if err > 1e-8:
        raise SystemExit("mismatch")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true")
    _self_check(ap.parse_args().tiny)
