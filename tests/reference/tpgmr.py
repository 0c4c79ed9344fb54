"""GMR, TP-GMR and frame importance, transcribed from the thesis in plain NumPy (float64).

For one query step: the product GMM (3.8) from :func:`reference.em.product`, then GMR (3.9)
written as (2.29)-(2.31): weights ``h_i ∝ pi_i N(x^I | mu_i^I, Sigma_i^I)``, per component the
Gaussian conditional ``mu_i^O + Sigma_i^OI (Sigma_i^I)^{-1} (x^I - mu_i^I)`` and
``Sigma_i^O - Sigma_i^OI (Sigma_i^I)^{-1} Sigma_i^IO``, combined as

- ``"moment"``: the mixture's exact mean and covariance (law of total covariance),
  ``sum_i h_i (Sigma_i^{O|I} + m_i m_i^T) - m m^T``;
- ``"weighted"``: ``sum_i h_i Sigma_i^{O|I}`` (the form of (4.8));
- ``"weighted_squared"``: ``sum_i h_i^2 Sigma_i^{O|I}`` (2.31).

Frame importance (4.7)-(4.9): ``Sigma_{n,i,j} = A_j Z^Sigma_ij A_j^T``,
``Sigma_{n,j} = sum_i h_i (Sigma^O - Sigma^OI (Sigma^I)^{-1} Sigma^IO)_{n,i,j}``,
``F_{n,j} = |Sigma_{n,j}^{-1}| / sum_{k in V_n} |Sigma_{n,k}^{-1}|``, zero for an unobserved frame.
"""
from __future__ import annotations

import numpy as np

from .em import log_gauss, log_sum_exp, product


def gmr(pi, mu, sigma, x_in, i_dims, o_dims, covariance_type="moment"):
    """GMR of one query: pi (K,), mu (K, D), sigma (K, D, D), x_in (Di,) ->
    mean (Do,), covariance (Do, Do), weights h (K,)."""
    K = len(pi)
    I, O = list(i_dims), list(o_dims)
    logh = np.array([np.log(pi[k]) + log_gauss(x_in, mu[k][I], sigma[k][np.ix_(I, I)]) for k in range(K)])
    h = np.exp(logh - log_sum_exp(logh))
    means, covs = [], []
    for k in range(K):
        SI, SOI, SO = sigma[k][np.ix_(I, I)], sigma[k][np.ix_(O, I)], sigma[k][np.ix_(O, O)]
        means.append(mu[k][O] + SOI @ np.linalg.solve(SI, x_in - mu[k][I]))  # (2.30)
        covs.append(SO - SOI @ np.linalg.solve(SI, SOI.T))
    means, covs = np.array(means), np.array(covs)
    mean = (h[:, None] * means).sum(0)
    if covariance_type == "moment":
        cov = sum(h[k] * (covs[k] + np.outer(means[k], means[k])) for k in range(K)) - np.outer(mean, mean)
    elif covariance_type == "weighted":
        cov = sum(h[k] * covs[k] for k in range(K))
    elif covariance_type == "weighted_squared":
        cov = sum(h[k] ** 2 * covs[k] for k in range(K))  # (2.31)
    else:
        raise ValueError(covariance_type)
    return mean, cov, h


def tpgmr(pi, Zmu, Zsigma, x_in, A, b, mask, i_dims, o_dims, covariance_type="moment"):
    """TP-GMR (3.8)-(3.9) / Table 4.1 for T query steps: x_in (T, Di), frames per step
    A (T, P, D, D), b (T, P, D), mask (T, P) bool -> mean (T, Do), cov (T, Do, Do), h (T, K)."""
    out = []
    for t in range(x_in.shape[0]):
        mu, sigma = product(A[t], b[t], mask[t], Zmu, Zsigma)  # (3.2)-(3.3) / (4.2)-(4.3)
        out.append(gmr(pi, mu, sigma, x_in[t], i_dims, o_dims, covariance_type))
    mean, cov, h = zip(*out)
    return np.array(mean), np.array(cov), np.array(h)


def frame_importance(Zsigma, h, A, mask, i_dims, o_dims):
    """(4.7)-(4.9) for T steps: Zsigma (P, K, D, D), GMR weights h (T, K) of the product model,
    A (T, P, D, D), mask (T, P) -> F (T, P), rows summing to one over the observed frames."""
    T, P = mask.shape
    K = Zsigma.shape[1]
    I, O = list(i_dims), list(o_dims)
    F = np.zeros((T, P))
    for t in range(T):
        log_det_prec = np.full(P, -np.inf)
        for j in range(P):
            if not mask[t, j]:
                continue
            S = 0.0
            for i in range(K):
                Snij = A[t, j] @ Zsigma[j, i] @ A[t, j].T  # (4.9)
                SI, SOI, SO = Snij[np.ix_(I, I)], Snij[np.ix_(O, I)], Snij[np.ix_(O, O)]
                S = S + h[t, i] * (SO - SOI @ np.linalg.solve(SI, SOI.T))  # (4.8)
            log_det_prec[j] = -np.linalg.slogdet(S)[1]
        F[t] = np.exp(log_det_prec - log_sum_exp(log_det_prec[mask[t]]))  # (4.7)
    return F
