"""EM of the mixtures, transcribed from the thesis in plain NumPy (float64, loops allowed).

Conventions shared with the library's definitions (they are part of the model, not of an
implementation): data are rows ``X (N, D)``; a frame maps local to global coordinates,
``x = A z + b``; ``reg`` (``reg_covar``) is added to the diagonal of every covariance after
each M-step; EM starts from initial responsibilities ``R0 (N, K)`` turned into parameters
by one M-step, and the history holds the mean log-likelihood per datapoint of those
initial parameters and then after each iteration (``n_iter + 1`` values).

Shapes: ``N`` datapoints, ``K`` components, ``D`` features, ``P`` frames, ``M`` lattice
points (wrapped GMM), ``r1`` task-parameter features plus one (PGMM).
"""
from __future__ import annotations

import numpy as np

LOG_2PI = np.log(2.0 * np.pi)


# ---------------------------------------------------------------------- building blocks
def log_gauss(x, mu, sigma):
    """``log N(x | mu, Sigma)`` for one point: x (D,), mu (D,), sigma (D, D) -> float."""
    d = x - mu
    sign, logdet = np.linalg.slogdet(sigma)
    assert sign > 0, "covariance not positive definite"
    return -0.5 * (len(x) * LOG_2PI + logdet + d @ np.linalg.solve(sigma, d))


def log_sum_exp(a):
    """``log sum_k exp(a_k)`` of a 1-D array, shifted by its maximum."""
    m = np.max(a)
    return m + np.log(np.sum(np.exp(a - m)))


def kbins(lengths, K):
    """Equal time intervals of every demonstration (4.1): point ``t`` of a demonstration of
    ``T_m`` points goes to slice ``floor(K t / T_m)``. -> R0 (N, K), one-hot."""
    rows = []
    for T in lengths:
        for t in range(T):
            r = np.zeros(K)
            r[(K * t) // T] = 1.0
            rows.append(r)
    return np.array(rows)


def weighted_gaussian(X, w, reg):
    """Weighted mean and covariance ``sum_n w_n x_n / sum w``, ``sum_n w_n (x_n - mu)(x_n - mu)^T / sum w + reg I``
    ((2.9)-(2.10) for one state): X (N, D), w (N,) -> mu (D,), sigma (D, D)."""
    s = w.sum()
    mu = (w[:, None] * X).sum(0) / s
    dx = X - mu
    sigma = (w[:, None, None] * dx[:, :, None] * dx[:, None, :]).sum(0) / s
    return mu, sigma + reg * np.eye(X.shape[1])


def iterate(params, e_step, m_step, n_iter):
    """EM from ``params``: ``e_step(*params) -> (state, mean log-likelihood)``, then
    ``m_step(state) -> params``, ``n_iter`` times. -> final params, history (n_iter + 1,): the
    log-likelihood of the initial parameters and after each iteration."""
    history = []
    for it in range(n_iter + 1):
        state, ll = e_step(*params)
        history.append(ll)
        if it < n_iter:
            params = m_step(state)
    return params, np.array(history)


# ---------------------------------------------------------------------- GMM
def gmm_e_step(X, pi, mu, sigma):
    """``gamma_{n,i} = pi_i N(x_n | mu_i, Sigma_i) / sum_k pi_k N(x_n | mu_k, Sigma_k)``:
    -> gamma (N, K), mean log-likelihood."""
    N, K = X.shape[0], len(pi)
    lp = np.array([[np.log(pi[i]) + log_gauss(X[n], mu[i], sigma[i]) for i in range(K)] for n in range(N)])
    ll = np.array([log_sum_exp(lp[n]) for n in range(N)])
    return np.exp(lp - ll[:, None]), float(ll.mean())


def gmm_m_step(X, gamma, reg):
    """``pi_i = sum_n gamma_ni / N`` and (2.9)-(2.10) per component: -> pi (K,), mu (K, D), sigma (K, D, D)."""
    K = gamma.shape[1]
    pi = gamma.sum(0) / X.shape[0]
    mu, sigma = zip(*(weighted_gaussian(X, gamma[:, i], reg) for i in range(K)))
    return pi, np.array(mu), np.array(sigma)


def gmm_em(X, R0, n_iter, reg):
    """GMM EM from responsibilities R0: -> (pi, mu, sigma), history (n_iter + 1,)."""
    return iterate(gmm_m_step(X, R0, reg), lambda *p: gmm_e_step(X, *p), lambda g: gmm_m_step(X, g, reg), n_iter)


# ---------------------------------------------------------------------- TP-GMM
def project(X, A, b, mask):
    """Local data ``z_{n,j} = A_{n,j}^{-1} (x_n - b_{n,j})`` (used by (3.5)/(4.5)); zero where
    frame j is not observed. X (N, D), A (N, P, D, D), b (N, P, D), mask (N, P) -> (N, P, D)."""
    N, P, D = b.shape
    Z = np.zeros((N, P, D))
    for n in range(N):
        for j in range(P):
            if mask[n, j]:
                Z[n, j] = np.linalg.solve(A[n, j], X[n] - b[n, j])
    return Z


def product(A, b, observed, Zmu, Zsigma):
    """Product of the linearly transformed local Gaussians over the observed frames of one
    datapoint, (3.1)-(3.3) / (4.1)-(4.3):
    ``Sigma_i = (sum_{j in V} (A_j Z^Sigma_ij A_j^T)^{-1})^{-1}``,
    ``mu_i = Sigma_i sum_{j in V} (A_j Z^Sigma_ij A_j^T)^{-1} (A_j Z^mu_ij + b_j)``.

    A (P, D, D), b (P, D), observed (P,) bool, Zmu (P, K, D), Zsigma (P, K, D, D)
    -> mu (K, D), sigma (K, D, D)."""
    P, K, D = Zmu.shape
    mu, sigma = np.zeros((K, D)), np.zeros((K, D, D))
    for i in range(K):
        prec, h = np.zeros((D, D)), np.zeros(D)
        for j in range(P):
            if not observed[j]:
                continue
            S = A[j] @ Zsigma[j, i] @ A[j].T  # (4.9)
            Sinv = np.linalg.inv(S)
            prec += Sinv
            h += Sinv @ (A[j] @ Zmu[j, i] + b[j])
        sigma[i] = np.linalg.inv(prec)  # (3.2)
        mu[i] = sigma[i] @ h  # (3.3)
    return mu, sigma


def tpgmm_component_log_prob(X, A, b, mask, Z, pi, Zmu, Zsigma, e_step):
    """``log pi_i + log p(x_n | i)`` (N, K) under the chosen E-step:

    - ``"thesis"``: ``log N(x_n | mu_{n,i}, Sigma_{n,i})`` of the product (3.4) / (4.4);
    - ``"tensor"``: ``sum_{j in V_n} log N(z_{n,j} | Z^mu_ij, Z^Sigma_ij)``, the per-frame
      densities of the local projections (PbDlib's tensor GMM).
    """
    N, P, D = Z.shape
    K = len(pi)
    lp = np.zeros((N, K))
    for n in range(N):
        if e_step == "thesis":
            mu, sigma = product(A[n], b[n], mask[n], Zmu, Zsigma)
            for i in range(K):
                lp[n, i] = np.log(pi[i]) + log_gauss(X[n], mu[i], sigma[i])
        elif e_step == "tensor":
            for i in range(K):
                local = [log_gauss(Z[n, j], Zmu[j, i], Zsigma[j, i]) for j in range(P) if mask[n, j]]
                lp[n, i] = np.log(pi[i]) + sum(local)
        else:
            raise ValueError(e_step)
    return lp


def tpgmm_m_step(X, A, b, mask, gamma, reg):
    """(3.5)-(3.7) / (4.5)-(4.6): ``pi_i = sum_n gamma_ni / N``; for frame j, sums over
    ``W_j = {n : j in V_n}`` only:
    ``Z^mu_ij = sum_{W_j} gamma_ni A_nj^{-1} (x_n - b_nj) / sum_{W_j} gamma_ni``,
    ``Z^Sigma_ij = sum_{W_j} gamma_ni A_nj^{-1} (x_n - mu~_nij)(x_n - mu~_nij)^T A_nj^{-T} / sum_{W_j} gamma_ni + reg I``
    with ``mu~_nij = A_nj Z^mu_ij + b_nj`` (3.7).
    -> pi (K,), Zmu (P, K, D), Zsigma (P, K, D, D)."""
    N, P, D = b.shape
    K = gamma.shape[1]
    pi = gamma.sum(0) / N
    Zmu, Zsigma = np.zeros((P, K, D)), np.zeros((P, K, D, D))
    for j in range(P):
        W = [n for n in range(N) if mask[n, j]]
        for i in range(K):
            g = gamma[W, i]
            Zmu[j, i] = sum(gamma[n, i] * np.linalg.solve(A[n, j], X[n] - b[n, j]) for n in W) / g.sum()
            S = np.zeros((D, D))
            for n in W:
                u = np.linalg.solve(A[n, j], X[n] - (A[n, j] @ Zmu[j, i] + b[n, j]))  # A^{-1} (x - mu~)
                S += gamma[n, i] * np.outer(u, u)
            Zsigma[j, i] = S / g.sum() + reg * np.eye(D)
    return pi, Zmu, Zsigma


def tpgmm_em(X, A, b, mask, R0, n_iter, reg, e_step="thesis"):
    """TP-GMM EM from responsibilities R0 (N, K): frames per datapoint A (N, P, D, D),
    b (N, P, D), mask (N, P) bool (entries of A, b where the mask is false are never read).
    -> (pi, Zmu, Zsigma), history (n_iter + 1,) of the E-step's mean log-likelihood."""
    Z = project(X, A, b, mask)

    def expectation(*params):
        lp = tpgmm_component_log_prob(X, A, b, mask, Z, *params, e_step)
        ll = np.array([log_sum_exp(row) for row in lp])
        return np.exp(lp - ll[:, None]), float(ll.mean())

    return iterate(tpgmm_m_step(X, A, b, mask, R0, reg), expectation,
                   lambda gamma: tpgmm_m_step(X, A, b, mask, gamma, reg), n_iter)


# ---------------------------------------------------------------------- wrapped GMM
def lattice(periods, n_offsets):
    """Offsets ``v_m`` of (5.12): every combination of ``k_j r_j`` with ``k_j in [-u_j, u_j]``
    (``u_j = 0`` where ``r_j = 0``): -> (M, D)."""
    axes = [range(-u, u + 1) if r > 0 else range(0, 1) for r, u in zip(periods, n_offsets)]
    grid = np.array(np.meshgrid(*[list(a) for a in axes], indexing="ij")).reshape(len(periods), -1).T
    return grid * np.asarray(periods, dtype=float)


def wrap(X, periods):
    """Periodic coordinates (``r_j > 0``) of X (N, D) into ``[0, r_j)``."""
    X = np.array(X, dtype=float)
    for j, r in enumerate(periods):
        if r > 0:
            X[:, j] = np.mod(X[:, j], r)
    return X


def wrapped_e_step(X, V, pi, mu, sigma):
    """E-step of (5.12), normalised jointly over lattice points and components:
    ``gamma_{n,m,i} = pi_i N(x_n - v_m | mu_i, Sigma_i) / sum_k sum_m' pi_k N(x_n - v_m' | mu_k, Sigma_k)``.
    -> gamma (N, M, K), mean log-likelihood."""
    N, M, K = X.shape[0], V.shape[0], len(pi)
    lp = np.zeros((N, M, K))
    for n in range(N):
        for m in range(M):
            for i in range(K):
                lp[n, m, i] = np.log(pi[i]) + log_gauss(X[n] - V[m], mu[i], sigma[i])
    ll = np.array([log_sum_exp(lp[n].ravel()) for n in range(N)])
    return np.exp(lp - ll[:, None, None]), float(ll.mean())


def wrapped_m_step(X, V, gamma, reg, periods):
    """M-step of 5.3.2: ``pi_i = sum_{n,m} gamma / N``, ``mu_i = sum gamma (x_n - v_m) / sum gamma``,
    ``Sigma_i = sum gamma (x_n - mu_i - v_m)(.)^T / sum gamma + reg I``; then the periodic
    coordinates of ``mu_i`` wrapped into ``[0, r_j)`` (the covariance is taken about the
    unwrapped mean)."""
    N, M, K = gamma.shape
    D = X.shape[1]
    pi, mu, sigma = np.zeros(K), np.zeros((K, D)), np.zeros((K, D, D))
    for i in range(K):
        s = gamma[:, :, i].sum()
        pi[i] = s / N
        mu[i] = sum(gamma[n, m, i] * (X[n] - V[m]) for n in range(N) for m in range(M)) / s
        S = np.zeros((D, D))
        for n in range(N):
            for m in range(M):
                u = X[n] - mu[i] - V[m]
                S += gamma[n, m, i] * np.outer(u, u)
        sigma[i] = S / s + reg * np.eye(D)
    return pi, wrap(mu, periods), sigma


def wrapped_em(X, periods, n_offsets, R0, n_iter, reg):
    """Wrapped-GMM EM: data wrapped on input, the initial parameters from an ordinary
    M-step of the wrapped data with R0 (N, K). -> (pi, mu, sigma), history (n_iter + 1,)."""
    X = wrap(X, periods)
    V = lattice(periods, n_offsets)
    pi, mu, sigma = gmm_m_step(X, R0, reg)
    return iterate((pi, wrap(mu, periods), sigma), lambda *p: wrapped_e_step(X, V, *p),
                   lambda gamma: wrapped_m_step(X, V, gamma, reg, periods), n_iter)


# ---------------------------------------------------------------------- standard PGMM
def task_parameter_features(Q, rtol=1e-6):
    """Principal components of the task-parameter vectors Q (N, q) (Table 3.3), scaled to unit
    variance: the directions whose standard deviation exceeds ``rtol`` times the largest
    (and 1e-12). -> Omega (N, r + 1) = ``[features; 1]``."""
    c = Q.mean(0)
    _, S, Vt = np.linalg.svd(Q - c, full_matrices=False)
    std = S / np.sqrt(Q.shape[0])
    keep = (std > rtol * std.max()) & (std > 1e-12)
    F = (Q - c) @ Vt[keep].T / std[keep]
    return np.hstack([F, np.ones((Q.shape[0], 1))])


def pgmm_m_step(X, Om, gamma, reg, ridge=0.0):
    """M-step of the standard PGMM (3.10): per component, weighted least squares
    ``Z~_i = (sum_n g x_n Om_n^T)(sum_n g Om_n Om_n^T + ridge n_i I')^{-1}`` (``I'``: identity
    without the offset's entry), ``Sigma_i`` the weighted residual covariance ``+ reg I``,
    ``pi_i = n_i / N``. -> pi (K,), Zt (K, D, r1), sigma (K, D, D).

    The inverse is the pseudo-inverse with singular values below 1e-10 of the largest
    dropped (the model's definition: a component whose posterior mass sits on fewer
    distinct task parameters than features has a singular normal matrix, and the
    minimum-norm solution is the one taken)."""
    N, D = X.shape
    K, r1 = gamma.shape[1], Om.shape[1]
    pi, Zt, sigma = np.zeros(K), np.zeros((K, D, r1)), np.zeros((K, D, D))
    for i in range(K):
        g = gamma[:, i]
        n_i = g.sum()
        OO = (g[:, None, None] * Om[:, :, None] * Om[:, None, :]).sum(0)
        XO = (g[:, None, None] * X[:, :, None] * Om[:, None, :]).sum(0)
        shrink = ridge * n_i * np.eye(r1)
        shrink[-1, -1] = 0.0
        Zt[i] = XO @ np.linalg.pinv(OO + shrink, rcond=1e-10, hermitian=True)
        res = X - Om @ Zt[i].T
        sigma[i] = (g[:, None, None] * res[:, :, None] * res[:, None, :]).sum(0) / n_i + reg * np.eye(D)
        pi[i] = n_i / N
    return pi, Zt, sigma


def pgmm_e_step(X, Om, pi, Zt, sigma):
    """``gamma_ni ∝ pi_i N(x_n | Z~_i Om_n, Sigma_i)`` (3.10): -> gamma (N, K), mean log-likelihood."""
    N, K = X.shape[0], len(pi)
    lp = np.array([[np.log(pi[i]) + log_gauss(X[n], Zt[i] @ Om[n], sigma[i]) for i in range(K)] for n in range(N)])
    ll = np.array([log_sum_exp(row) for row in lp])
    return np.exp(lp - ll[:, None]), float(ll.mean())


def pgmm_em(X, Om, R0, n_iter, reg, ridge=0.0):
    """PGMM EM from R0 (N, K) on the features Om (N, r1): -> (pi, Zt, sigma), history (n_iter + 1,)."""
    return iterate(pgmm_m_step(X, Om, R0, reg, ridge), lambda *p: pgmm_e_step(X, Om, *p),
                   lambda gamma: pgmm_m_step(X, Om, gamma, reg, ridge), n_iter)
