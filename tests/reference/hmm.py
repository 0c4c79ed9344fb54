"""Hidden Markov models, transcribed from the thesis in plain NumPy (float64, loops allowed).

Forward-backward (2.3)-(2.7) is written with scaled variables (Rabiner 1989): at every step
alpha is normalised by ``c_t``, ``log P(X) = sum_t log c_t``, and beta uses the same
``c_t``, so ``gamma_{t,i} = alpha^_{t,i} beta^_{t,i}`` and
``xi_{t,i,j} = alpha^_{t-1,i} P_{i->j} p_j(x_t) beta^_{t,j} / c_t`` exactly. This is a
different numerical route from the library's log-space recursions, on purpose.

Conventions that belong to the models' definitions (documented in their modules): a
transition forbidden by the topology stays zero; a state never left keeps its row; the
initial distribution is the mean over sequences of ``gamma_{1,i}``; ``reg`` is added to
every covariance after each M-step; Baum-Welch starts from responsibilities ``R0`` (one
M-step of the output densities) and the chain of :func:`initial_chain`; the history is the
total log-likelihood divided by the number of datapoints, for the initial parameters and
after each iteration.

Shapes: sequences are a list of arrays ``(T_m, D)``; ``K`` states; ``Om`` task-parameter
features ``(T_m, r1)`` per sequence for the parametric HMM.
"""
from __future__ import annotations

import numpy as np

from .em import log_gauss, pgmm_m_step


# ---------------------------------------------------------------------- chain
def allowed_transitions(K, topology, max_jump=1):
    """(K, K) bool: ``"ergodic"`` every transition; ``"left-right"`` (Fig. 2.3) ``i -> j`` for
    ``0 <= j - i <= max_jump``."""
    if topology == "ergodic":
        return np.ones((K, K), dtype=bool)
    d = np.arange(K)[None, :] - np.arange(K)[:, None]
    return (d >= 0) & (d <= max_jump)


def initial_chain(K, N, M, topology, max_jump=1):
    """Where Baum-Welch starts the chain: stay probability ``1 - K / (N / M)`` clipped to
    [0.5, 0.99], the rest spread evenly over the allowed moves (a state without a move is
    absorbing); start in state 0 (left-right) or uniformly (ergodic). -> Pi (K,), P (K, K)."""
    stay = min(max(1.0 - K / (N / M), 0.5), 0.99)
    allowed = allowed_transitions(K, topology, max_jump)
    P = np.zeros((K, K))
    for i in range(K):
        moves = [j for j in range(K) if allowed[i, j] and j != i]
        if moves:
            P[i, i] = stay
            for j in moves:
                P[i, j] = (1.0 - stay) / len(moves)
        else:
            P[i, i] = 1.0
    Pi = np.eye(K)[0] if topology == "left-right" else np.full(K, 1.0 / K)
    return Pi, P


# ---------------------------------------------------------------------- forward-backward
def forward_backward(Pi, P, logB):
    """Scaled forward (2.4) and backward (2.5) recursions for one sequence with emission
    log-densities ``logB[t, i] = log p_i(x_t)`` (T, K). Each step's densities are divided by
    their largest, ``B_t = exp(logB_t - s_t)`` (the common factor ``exp(s_t)`` cancels in
    gamma and xi and is added back to the log-likelihood), so a point far from every state
    does not underflow. Returns gamma (T, K) (2.7), the expected transition counts
    ``C[i, j] = sum_t xi_{t,i,j}`` (K, K) (2.6) and ``log P(X | lambda)`` (2.3)."""
    s = logB.max(1)
    B = np.exp(logB - s[:, None])
    T, K = B.shape
    alpha, c = np.zeros((T, K)), np.zeros(T)
    for t in range(T):
        a = Pi * B[0] if t == 0 else (alpha[t - 1] @ P) * B[t]  # (2.4)
        c[t] = a.sum()
        alpha[t] = a / c[t]
    beta = np.zeros((T, K))
    beta[T - 1] = 1.0
    for t in range(T - 2, -1, -1):
        beta[t] = (P @ (B[t + 1] * beta[t + 1])) / c[t + 1]  # (2.5)
    gamma = alpha * beta
    C = np.zeros((K, K))
    for t in range(1, T):
        C += np.outer(alpha[t - 1], B[t] * beta[t]) * P / c[t]  # (2.6)
    return gamma, C, float(np.log(c).sum() + s.sum())


def emission_log_densities(X, mu, sigma):
    """``log p_i(x_t) = log N(x_t | mu_i, Sigma_i)``: X (T, D), mu (K, D) or (T, K, D) -> (T, K)."""
    T, K = X.shape[0], sigma.shape[0]
    mu = np.broadcast_to(mu, (T,) + mu.shape[-2:])
    return np.array([[log_gauss(X[t], mu[t, i], sigma[i]) for i in range(K)] for t in range(T)])


def transition_m_step(C, P_old, allowed):
    """(2.8): rows of the expected counts normalised; a state never left keeps its old row;
    forbidden transitions stay zero."""
    P = P_old.copy()
    for i in range(C.shape[0]):
        if C[i].sum() > 0:
            P[i] = C[i] / C[i].sum()
    return np.where(allowed, P, 0.0)


def expected_statistics(Pi, P, seqs, sigma, means):
    """Forward-backward over every sequence: ``means[m]`` the emission means of sequence m,
    (K, D) or (T_m, K, D). -> the posteriors of every sequence, the summed transition counts
    (K, K) and the total log-likelihood."""
    gammas, C, ll = [], np.zeros((P.shape[0],) * 2), 0.0
    for S, mu in zip(seqs, means):
        g, c, l = forward_backward(Pi, P, emission_log_densities(S, mu, sigma))
        gammas.append(g)
        C += c
        ll += l
    return gammas, C, ll


# ---------------------------------------------------------------------- Baum-Welch
def baum_welch(seqs, R0, n_iter, reg, topology="left-right", max_jump=1, entropy=0.0, anneal=1.0):
    """Baum-Welch (2.4)-(2.10) from responsibilities R0 (N, K) of the stacked sequences.

    ``entropy`` ``Z > 0``: the style machine's stage 1, the output densities with the entropy
    prior (2.13) of strength ``Z anneal^k`` at the k-th M-step (the initial M-step is the
    0-th); ``Z = 0`` is (2.9)-(2.10). -> (Pi, P, mu, sigma), history (n_iter + 1,)."""
    X = np.concatenate(seqs)
    N, K = X.shape[0], R0.shape[1]
    allowed = allowed_transitions(K, topology, max_jump)
    mu, sigma = prior_m_step(X, R0, entropy, 0.0, reg)
    Pi, P = initial_chain(K, N, len(seqs), topology, max_jump)
    history = []
    for it in range(n_iter + 1):
        gammas, C, ll = expected_statistics(Pi, P, seqs, sigma, [mu] * len(seqs))
        history.append(ll / N)
        if it == n_iter:
            break
        P = transition_m_step(C, P, allowed)  # (2.8)
        Pi = np.mean([g[0] for g in gammas], 0)
        mu, sigma = prior_m_step(X, np.concatenate(gammas), entropy * anneal ** (it + 1), 0.0, reg)  # (2.9)-(2.10)
    return (Pi, P, mu, sigma), np.array(history)


# ---------------------------------------------------------------------- parametric HMM (2.36)
def parametric_baum_welch(seqs, Oms, R0, n_iter, reg, ridge=0.0, topology="left-right", max_jump=1,
                          independent=False):
    """Extended Baum-Welch of the parametric HMM (2.36), ``mu_{t,i} = Z~_i Om_t``, constant
    ``Sigma_i``: forward-backward on the parametric emission densities, then the PGMM's
    weighted least squares (:func:`reference.em.pgmm_m_step`) with the state posteriors as
    weights, and (2.8). ``independent``: every transition row and the initial distribution
    equal the state priors ``pi_i = sum gamma / N`` (the transition-free PGMM, 2.2.5).
    -> (Pi, P, Zt, sigma), history (n_iter + 1,)."""
    X, Om = np.concatenate(seqs), np.concatenate(Oms)
    N, K = X.shape[0], R0.shape[1]
    allowed = allowed_transitions(K, topology, max_jump)
    pi, Zt, sigma = pgmm_m_step(X, Om, R0, reg, ridge)
    if independent:
        Pi, P = pi.copy(), np.tile(pi, (K, 1))
    else:
        Pi, P = initial_chain(K, N, len(seqs), topology, max_jump)
    history = []
    for it in range(n_iter + 1):
        means = [np.einsum("kdr,tr->tkd", Zt, O) for O in Oms]  # (2.36): mu_{t,i} = Z~_i Om_t
        gammas, C, ll = expected_statistics(Pi, P, seqs, sigma, means)
        history.append(ll / N)
        if it == n_iter:
            break
        pi, Zt, sigma = pgmm_m_step(X, Om, np.concatenate(gammas), reg, ridge)
        if independent:
            Pi, P = pi.copy(), np.tile(pi, (K, 1))
        else:
            P = transition_m_step(C, P, allowed)
            Pi = np.mean([g[0] for g in gammas], 0)
    return (Pi, P, Zt, sigma), np.array(history)


# ---------------------------------------------------------------------- style machine (2.11)-(2.13)
def prior_m_step(X, gamma, Z, Zc, reg, ref_mu=None, ref_sigma=None):
    """Output densities with the entropy prior ``Z`` and the cross-entropy prior ``Z'`` towards
    the reference Gaussians, (2.12)-(2.13) weighted by the posteriors (n_i = sum_t gamma_ti):
    ``mu_i = (sum_t g x_t + Z' mu*_i) / (n_i + Z')``,
    ``Sigma_i = (sum_t g (x_t - mu_i)(x_t - mu_i)^T + Z' ((mu*_i - mu_i)(mu*_i - mu_i)^T + Sigma*_i)) / (n_i + Z + Z') + reg I``.
    X (N, D), gamma (N, K) -> mu (K, D), sigma (K, D, D)."""
    N, D = X.shape
    K = gamma.shape[1]
    mu, sigma = np.zeros((K, D)), np.zeros((K, D, D))
    for i in range(K):
        g = gamma[:, i]
        n_i = g.sum()
        sx = (g[:, None] * X).sum(0)
        mu[i] = (sx + Zc * ref_mu[i]) / (n_i + Zc) if Zc > 0 else sx / n_i
        dx = X - mu[i]
        S = (g[:, None, None] * dx[:, :, None] * dx[:, None, :]).sum(0)
        if Zc > 0:
            dm = ref_mu[i] - mu[i]
            S = S + Zc * (np.outer(dm, dm) + ref_sigma[i])
        sigma[i] = S / (n_i + Z + Zc) + reg * np.eye(D)
    return mu, sigma


def style_specific(seqs, styles, Pi, P, gen_mu, gen_sigma, n_iter, reg, Z, Zc, anneal):
    """Stage 2: per style s, the output densities re-estimated ``n_iter`` times from the
    generic model with its transitions fixed, with both priors (2.12)-(2.13) annealed
    (``Z anneal^k``, ``Z' anneal^k`` at the k-th re-estimation, k from 0), the reference
    being the generic Gaussians. -> mu (S, K, D), sigma (S, K, D, D)."""
    n_styles = max(styles) + 1
    mu = np.repeat(gen_mu[None], n_styles, 0)
    sigma = np.repeat(gen_sigma[None], n_styles, 0)
    for k in range(n_iter):
        new_mu, new_sigma = mu.copy(), sigma.copy()
        a = anneal ** k
        for s in range(n_styles):
            own = [m for m, st in enumerate(styles) if st == s]
            Xs = np.concatenate([seqs[m] for m in own])
            Gs = np.concatenate([forward_backward(Pi, P, emission_log_densities(seqs[m], mu[s], sigma[s]))[0]
                                 for m in own])
            new_mu[s], new_sigma[s] = prior_m_step(Xs, Gs, Z * a, Zc * a, reg, gen_mu, gen_sigma)
        mu, sigma = new_mu, new_sigma
    return mu, sigma
