"""Baum-Welch of the HMM baselines against the NumPy transcriptions of ``reference.hmm`` (no pins).

The reference's forward-backward uses scaled probabilities (Rabiner's ``c_t``), the
library's log-space recursions: two numerical routes to (2.3)-(2.10). Each case runs a
fixed number of iterations from k-bins, checks that the reference history rises at every
step where the model is exact EM (so the returned iterate is the last whatever the
best/last rule), and compares the whole history and the parameters to
``helpers.RTOL_EM_F64`` / ``ATOL_LL_F64``. Measured agreement per case: test properties.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers import (ATOL_LL_F64, RTOL_EM_F64, assert_rel_close, assert_rising, at_max_iter, fit_hmm, fit_phmm,
                     fit_style, fixed_iterations, history, make_demos_txy, parametric_hmm_data, two_frame_demos)
from reference import em as ref_em
from reference import hmm as ref

pytestmark = pytest.mark.usefixtures("single_thread")
REG = 1e-6


def _split(X, lengths):
    return list(np.split(X.numpy(), np.cumsum(lengths)[:-1]))


def _check_history(h, h_ref, record_property, rising=True):
    assert h.shape == h_ref.shape, (h.shape, h_ref.shape)
    if rising:
        assert_rising(h_ref, "reference history")
    err = float(np.abs(h - h_ref).max())
    record_property("history_abs_err", f"{err:.2e}")
    assert err <= ATOL_LL_F64, f"history differs from the reference by {err:.3g}"


def _check(got, want, record_property, name, rtol=RTOL_EM_F64):
    record_property(f"{name}_rel_err", f"{assert_rel_close(got, want, rtol, name):.2e}")


# ====================================================================== HMM
@pytest.mark.parametrize("topology,max_jump", [("left-right", 1), ("left-right", 2), ("ergodic", 1)])
def test_baum_welch_equals_the_reference(topology, max_jump, record_property):
    """(2.4)-(2.10), 10 iterations: history, initial and transition probabilities (forbidden
    ones stay exactly zero), means and covariances equal the scaled-probability transcription
    (measured <= 2e-12 relative)."""
    X, lengths = make_demos_txy(3, 50)
    K, n = 4, 10
    (Pi, P, mu, sigma), h_ref = ref.baum_welch(_split(X, lengths), ref_em.kbins(lengths, K), n, REG, topology,
                                               max_jump)
    with at_max_iter():
        m = fit_hmm(X, K, lengths=lengths, topology=topology, max_jump=max_jump, init="kbins", reg_covar=REG,
                    **fixed_iterations(n))
    _check_history(history(m), h_ref, record_property)
    forbidden = ~ref.allowed_transitions(K, topology, max_jump)
    assert bool((m.transitions.numpy()[forbidden] == 0).all())
    _check(m.init_probs, Pi, record_property, "init_probs")
    _check(m.transitions, P, record_property, "transitions")
    _check(m.means, mu, record_property, "means")
    _check(m.covariances, sigma, record_property, "covariances")


# ====================================================================== parametric HMM (2.36)
def _omega(frames):
    Q = torch.cat([frames.A.flatten(-2), frames.b], -1).flatten(-2).numpy()  # {A_j, b_j} (Table 3.3)
    return ref_em.task_parameter_features(Q)


@pytest.mark.parametrize("topology,transitions", [("left-right", "hmm"), ("ergodic", "hmm"),
                                                  ("left-right", "independent")])
def test_parametric_hmm_equals_the_reference(topology, transitions, record_property):
    """Extended Baum-Welch, ``mu_{t,i} = Z~_i Omega_t`` (2.36), ridge 0 (exact EM), 6
    iterations. The features' basis is arbitrary, so the centres ``Z~_i Omega_t`` of every
    step are compared, with the covariances, the chain and the history. ``"independent"``:
    the transition-free PGMM special case (rows of the transitions = the priors).

    Six sequences: every state's posterior mass then spreads over enough distinct task
    parameters that the weighted normal matrices ``sum_t gamma_ti Omega_t Omega_t^T`` stay
    well conditioned (<= 60 over the iterations; with four sequences and the ergodic
    topology one reaches 7e8, and both sides' centres on the sequences that state barely
    visits then agree only to eps * 7e8, the conditioning of the problem, not a defect)."""
    X, frames, lengths = parametric_hmm_data(M=6, T=40)
    K, n = 4, 6  # converged to rounding after 7 (the history would stop rising)
    Om = _omega(frames)
    (Pi, P, Zt, sigma), h_ref = ref.parametric_baum_welch(
        _split(X, lengths), list(np.split(Om, np.cumsum(lengths)[:-1])), ref_em.kbins(lengths, K), n, REG,
        ridge=0.0, topology=topology, independent=transitions == "independent")
    with at_max_iter():
        m = fit_phmm(X, frames, K, lengths=lengths, topology=topology, transitions=transitions, ridge=0.0,
                     init="kbins", reg_covar=REG, **fixed_iterations(n))
    _check_history(history(m), h_ref, record_property)
    _check(m.init_probs, Pi, record_property, "init_probs")
    _check(m.transitions, P, record_property, "transitions")
    _check(m.covariances, sigma, record_property, "covariances")
    _check(m.centres(frames), np.einsum("kdr,nr->nkd", Zt, Om), record_property, "centres")


# ====================================================================== style machine (2.11)-(2.13)
def test_style_machine_stages_equal_the_reference(record_property):
    """Stage 1 (generic Baum-Welch with the annealed entropy prior), stage 2 (style-specific
    output densities with both priors (2.12)-(2.13)) and stage 3 (PCA of the style
    parameters) against the transcription. With priors the stage-1 history is MAP, not ML,
    and need not rise; its parameters are compared where it does (the returned iterate is
    then the last). Stage 3's principal directions have arbitrary signs: the centre and
    each style's reconstruction ``mu_i + U_i v_s`` are compared."""
    X, frames, lengths, _ = two_frame_demos(M=4, T=30)
    K, n, n_style = 3, 8, 3
    Z, Zc, anneal = 1.0, 10.0, 0.8
    seqs = _split(X, lengths)
    R0 = ref_em.kbins(lengths, K)
    (Pi, P, gmu, gsig), h_ref = ref.baum_welch(seqs, R0, n, REG, entropy=Z, anneal=anneal)
    hyper = dict(lengths=lengths, init="kbins", reg_covar=REG, entropy_prior=Z, cross_entropy_prior=Zc,
                 anneal=anneal, style_iter=n_style, n_style_dims=2)
    with at_max_iter():
        m = fit_style(X, frames, K, **hyper, **fixed_iterations(n))
    _check_history(history(m), h_ref, record_property, rising=False)
    assert_rising(h_ref, "stage-1 history (this case rises: the returned iterate is the last)")
    _check(m.init_probs, Pi, record_property, "init_probs")
    _check(m.transitions, P, record_property, "transitions")
    _check(m.generic_means, gmu, record_property, "generic_means")
    _check(m.generic_covariances, gsig, record_property, "generic_covariances")
    smu, ssig = ref.style_specific(seqs, list(range(len(seqs))), Pi, P, gmu, gsig, n_style, REG, Z, Zc, anneal)
    _check(m.style_means_, smu, record_property, "style_means")
    _check(m.style_covariances_, ssig, record_property, "style_covariances")
    # stage 3: PCA of theta_s = [vec mu_s, vec Sigma_s], centre and rank-d reconstructions
    theta = np.concatenate([smu.reshape(len(seqs), -1), ssig.reshape(len(seqs), -1)], 1)
    centre = theta.mean(0)
    _, _, Vt = np.linalg.svd(theta - centre, full_matrices=False)
    B = Vt[:2]
    recon = centre + (theta - centre) @ B.T @ B
    KD = K * X.shape[1]
    _check(m.means, centre[:KD].reshape(K, -1), record_property, "centre_means")
    _check(m.covariances, centre[KD:].reshape(K, X.shape[1], X.shape[1]), record_property, "centre_covariances")
    v = m.styles_.detach()  # (S, d)
    got = m.means.detach()[None] + torch.einsum("kdj,sj->skd", m.U.detach(), v)
    _check(got, recon[:, :KD].reshape(len(seqs), K, -1), record_property, "style_reconstructions")
