"""NumPy transcription of the EM of the thesis's code releases, the reference of tests/test_keep_rule.py
(the releases' data: the loaders of tests/helpers.py).

Written from the thesis's equations and the releases' documented procedure, not from the
library's code (no torch here):

- start (the releases' ``init_tensorGMM_timeBased``, :func:`time_based_start`; pbdlib-python's
  k-bins, :func:`kbins_start`): the time axis (row 0 of the data) split
  into K equal intervals ``[t_i, t_{i+1})`` over all demonstrations (the last time stamp falls in
  no interval, as in the release); per interval the priors (its share of the datapoints), per frame
  the mean and the unbiased covariance (``cov``, N - 1) of the local data, plus ``reg I``;
- E-step, the thesis's (3.4) / (4.4): each datapoint under the product (3.1)-(3.3) / (4.1)-(4.3)
  of the observed frames' Gaussians ``N(A Z^mu + b, A Z^Sigma A^T)``, in covariance form, as the
  equations read; or the tensor E-step of PbDlib (``prod_j N(z_j | Z^mu_j, Z^Sigma_j)`` of the local
  data, pbdlib-python's ``GMM.em`` on the stacked local data with a block-diagonal mask);
- M-step (3.5)-(3.6) / (4.5)-(4.6): per frame the weighted moments of the local data over the
  datapoints that observe it, ``+ reg I`` after each M-step;
- stopping as the releases: at least ``min_steps`` iterations, then stop when the mean
  log-likelihood increased by less than ``max_diff`` (or after ``max_steps``).

Shapes: X (N, D); A (N, P, D, D); b (N, P, D); mask (N, P) bool or None; priors (K,),
Z_mu (P, K, D), Z_sigma (P, K, D, D).
"""
from __future__ import annotations

import numpy as np

LOG_2PI = np.log(2 * np.pi)


def local_data(X, A, b):
    """``z_{n,j} = A_{n,j}^{-1} (x_n - b_{n,j})``: (N, P, D)."""
    return np.linalg.solve(A, (X[:, None, :] - b)[..., None])[..., 0]


def time_based_start(X, Z, K, reg, mask=None):
    """The releases' start (module docstring): priors (K,), Z_mu (P, K, D), Z_sigma (P, K, D, D)."""
    t = X[:, 0]
    edges = np.linspace(t.min(), t.max(), K + 1)
    N, P, D = Z.shape
    priors, mu, sigma = np.zeros(K), np.zeros((P, K, D)), np.zeros((P, K, D, D))
    for i in range(K):
        sel = (t >= edges[i]) & (t < edges[i + 1])
        priors[i] = sel.sum()
        for j in range(P):
            s = sel if mask is None else sel & mask[:, j]
            z = Z[s, j]
            mu[j, i] = z.mean(0)
            sigma[j, i] = np.cov(z.T) + reg * np.eye(D)
    return priors / priors.sum(), mu, sigma


def kbins_start(Z, lengths, K, reg, mask=None):
    """pbdlib-python's k-bins start (``init_hmm_kbins``) on local data Z (N, P, D): every
    demonstration cut into K equal slices, slice i of all demonstrations gives component i (its
    share of the datapoints as prior, per frame the mean and the unbiased covariance + ``reg I``)."""
    N, P, D = Z.shape
    comp = np.concatenate([np.floor(K * np.arange(T) / T).astype(int) for T in lengths])
    priors, mu, sigma = np.zeros(K), np.zeros((P, K, D)), np.zeros((P, K, D, D))
    for i in range(K):
        sel = comp == i
        priors[i] = sel.sum()
        for j in range(P):
            s = sel if mask is None else sel & mask[:, j]
            mu[j, i] = Z[s, j].mean(0)
            sigma[j, i] = np.cov(Z[s, j].T) + reg * np.eye(D)
    return priors / priors.sum(), mu, sigma


def _log_gauss(x, mean, cov):
    d = x - mean
    _, logdet = np.linalg.slogdet(cov)
    maha = np.einsum("...a,...a->...", d, np.linalg.solve(cov, d[..., None])[..., 0])
    return -0.5 * (x.shape[-1] * LOG_2PI + logdet + maha)


def log_lik_thesis(X, A, b, priors, mu, sigma, mask=None):
    """(3.4)/(4.4): ``log pi_i + log N(x_n | mu_{n,i}, Sigma_{n,i})`` of the product: (N, K)."""
    S = np.einsum("npab,pkbc,npdc->npkad", A, sigma, A)  # A Z^Sigma A^T (N, P, K, D, D)
    prec = np.linalg.inv(S)
    if mask is not None:
        prec = prec * mask[:, :, None, None, None]
    m = np.einsum("npab,pkb->npka", A, mu) + b[:, :, None, :]
    cov = np.linalg.inv(prec.sum(1))  # (3.2)
    mean = np.einsum("nkab,nkb->nka", cov, np.einsum("npkab,npkb->nka", prec, m))  # (3.3)
    return np.log(priors) + _log_gauss(X[:, None, :], mean, cov)


def log_lik_tensor(Z, priors, mu, sigma, mask=None):
    """PbDlib's tensor E-step: ``log pi_i + sum_j log N(z_{n,j} | Z^mu_{i,j}, Z^Sigma_{i,j})``: (N, K)."""
    lp = _log_gauss(Z[:, :, None, :], mu[None], sigma[None])  # (N, P, K)
    if mask is not None:
        lp = lp * mask[:, :, None]
    return np.log(priors) + lp.sum(1)


def m_step(Z, gamma, reg, mask=None):
    """(3.5)-(3.6) / (4.5)-(4.6), ``+ reg I``: priors, Z_mu, Z_sigma."""
    N, P, D = Z.shape
    w = np.broadcast_to(gamma[:, None, :], (N, P, gamma.shape[1]))
    if mask is not None:
        w = w * mask[:, :, None]
    ws = w.sum(0)
    mu = np.einsum("npk,npa->pka", w, Z) / ws[..., None]
    dz = Z[:, :, None, :] - mu[None]
    sigma = np.einsum("npk,npka,npkb->pkab", w, dz, dz) / ws[..., None, None] + reg * np.eye(D)
    return gamma.sum(0) / N, mu, sigma


def em(X, A, b, start, n_iter, reg, e_step="thesis", mask=None, stop=None):
    """EM from the parameters ``start`` for ``n_iter`` iterations (or by the releases' rule with
    ``stop=(min_steps, max_diff)``): -> the parameters after the last M-step, and the mean
    log-likelihood of the parameters each E-step saw (the start's first)."""
    Z = local_data(X, A, b)
    if mask is not None:
        Z = np.where(mask[..., None], Z, 0.0)
    params, history = start, []
    for it in range(n_iter):
        lp = log_lik_thesis(X, A, b, *params, mask=mask) if e_step == "thesis" else log_lik_tensor(Z, *params, mask)
        top = lp.max(1, keepdims=True)
        ll = top[:, 0] + np.log(np.exp(lp - top).sum(1))
        history.append(float(ll.mean()))
        if stop is not None and it > stop[0] and history[-1] - history[-2] < stop[1]:
            break
        params = m_step(Z, np.exp(lp - ll[:, None]), reg, mask)
    return params, history
