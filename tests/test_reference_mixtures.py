"""EM of the mixtures against independent references, to tolerances (no pins).

- GMM: scikit-learn's ``GaussianMixture`` (the outside peer) started from the same initial
  parameters, and the NumPy transcription ``reference.em.gmm_em`` for the whole history;
- TP-GMM with the thesis's E-step (3.4)/(4.4) and the tensor E-step, moving frames,
  missing frames (per datapoint and per demonstration), frames per datapoint / per
  demonstration / fixed: ``reference.em.tpgmm_em``;
- wrapped GMM (5.12): ``reference.em.wrapped_em``;
- standard PGMM (3.10): ``reference.em.pgmm_em``.

Every comparison runs a fixed number of iterations from the same start (k-bins, written
independently in ``reference.em.kbins``), compares the whole ``log_likelihood_history_``
and the parameters after the last iteration, and checks first that the history rises at
every step (so the iterate a fit returns is its last whatever the best/last rule).
Tolerances: ``helpers.RTOL_EM_F64`` / ``ATOL_LL_F64`` (justified there); the measured
agreement of each case is recorded as a test property (``-rA`` / junit) and quoted in the
comments.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.datasets.synthetic import reaching_task

from helpers import (ATOL_LL_F64, RTOL_EM_F64, assert_rel_close, assert_rising, at_max_iter, fit_gmm,
                     fit_pgmm, fit_tpgmm, fit_wrapped, fixed_iterations, history, load_letter, make_demos_txy,
                     rising_prefix, small_reaching_task, via_task_per_demo)
from reference import em as ref

pytestmark = pytest.mark.usefixtures("single_thread")
REG = 1e-6


def _check_history(h, h_ref, record_property, name="history", rising=True):
    assert h.shape == h_ref.shape, (h.shape, h_ref.shape)
    if rising:
        assert_rising(h_ref, f"reference {name}")
    err = float(np.abs(h - h_ref).max())
    record_property(f"{name}_abs_err", f"{err:.2e}")
    assert err <= ATOL_LL_F64, f"{name}: differs from the reference by {err:.3g}"


def _check(got, want, record_property, name):
    e = assert_rel_close(got, want, RTOL_EM_F64, name)
    record_property(f"{name}_rel_err", f"{e:.2e}")


# ====================================================================== GMM
def _sklearn_history(X, w0, m0, c0, n_iter, covariance_type="full"):
    """scikit-learn's EM from (w0, m0, c0), one iteration per ``fit`` (``warm_start``; the first
    call starts from the given parameters): the mean log-likelihood of the start (scored by the
    NumPy transcription: scikit-learn has no public way to score its initial parameters) and
    after each iteration, and the final model."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    prec = np.linalg.inv(c0) if covariance_type == "full" else 1.0 / np.diagonal(c0, axis1=-2, axis2=-1)
    sk = GaussianMixture(len(w0), covariance_type=covariance_type, reg_covar=REG, max_iter=1, tol=0.0,
                         weights_init=w0, means_init=m0, precisions_init=prec, warm_start=True,
                         random_state=0)
    out = [ref.gmm_e_step(X, w0, m0, c0)[1]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for _ in range(n_iter):
            sk.fit(X)
            out.append(sk.score(X))
    return np.array(out), sk


@pytest.mark.parametrize("data", ["synthetic", "letter-S"])
@pytest.mark.parametrize("covariance_type", ["full", "diag"])
def test_gmm_em_equals_sklearn_and_the_reference(data, covariance_type, fixtures_dir, record_property):
    """k-bins start (the M-step of ``reference.em.kbins``'s responsibilities), 15 iterations:
    history and parameters equal scikit-learn's EM from those parameters (measured <= 4e-14
    history, <= 3e-13 relative parameters), and for full covariances the NumPy transcription."""
    pytest.importorskip("sklearn")
    if data == "synthetic":
        X, lengths = make_demos_txy(3, 50)
    else:
        X, lengths = load_letter(fixtures_dir, "S", n_demos=4)  # PbDlib's handwritten S, 4 x 200
    K, n = 4, 15
    R0 = ref.kbins(lengths, K)
    w0, m0, c0 = ref.gmm_m_step(X.numpy(), R0, REG)
    if covariance_type == "diag":
        c0 = np.array([np.diag(np.diag(c)) for c in c0])
    with at_max_iter():
        gmm = fit_gmm(X, K, lengths=lengths, init="kbins", reg_covar=REG, covariance_type=covariance_type,
                      **fixed_iterations(n))
    h = history(gmm)
    h_sk, sk = _sklearn_history(X.numpy(), w0, m0, c0, n, covariance_type)
    _check_history(h, h_sk, record_property)
    _check(gmm.weights, sk.weights_, record_property, "weights")
    _check(gmm.means, sk.means_, record_property, "means")
    cov_sk = sk.covariances_ if covariance_type == "full" else np.stack([np.diag(v) for v in sk.covariances_])
    _check(gmm.covariances, cov_sk, record_property, "covariances")
    if covariance_type == "full" and data == "synthetic":  # the loop transcription is slow: the small set
        (pi, mu, sigma), h_ref = ref.gmm_em(X.numpy(), R0, n, REG)
        _check_history(h, h_ref, record_property, "history_numpy")
        _check(gmm.covariances, sigma, record_property, "covariances_numpy")


# ====================================================================== TP-GMM
def _per_datapoint(frames: tg.Frames, lengths, N):
    """Frames of every datapoint (N, P), from frames per datapoint, per demonstration or fixed."""
    if tuple(frames.batch_shape) == (N,):
        return frames
    if tuple(frames.batch_shape) == ():
        return frames.expand(N)
    return frames.repeat_interleave(lengths)


def _reference_fit(X, frames, lengths, K, n, e_step):
    fr = _per_datapoint(frames, lengths, X.shape[0])
    mask = fr.mask.numpy()
    A = np.where(mask[..., None, None], fr.A.numpy(), np.nan)  # the reference never reads them either
    b = np.where(mask[..., None], fr.b.numpy(), np.nan)
    return ref.tpgmm_em(X.numpy(), A, b, mask, ref.kbins(lengths, K), n, REG, e_step)


TPGMM_CASES = {
    # name: (data, K); measured max relative error of the parameters / abs error of the history
    "moving": (lambda: small_reaching_task(False), 3),  # thesis 1.6e-13 / 1.0e-13, tensor 1.3e-13 / 8.7e-14
    "moving-masked": (lambda: small_reaching_task(True), 3),  # <= 2.8e-13 / 1.9e-13
    "per-demo-missing": (lambda: via_task_per_demo(), 4),  # <= 1.2e-14 / 2.8e-13
    "fixed": (lambda: via_task_per_demo(fixed=True), 4),  # <= 1.2e-14 / 9.1e-13 (thesis: compared at 3)
}


@pytest.mark.parametrize("e_step", ["thesis", "tensor"])
@pytest.mark.parametrize("case", list(TPGMM_CASES))
def test_tpgmm_em_equals_the_reference(case, e_step, record_property):
    """(3.4)-(3.7) / (4.4)-(4.6) with the thesis's E-step or the tensor E-step, 10 iterations
    from k-bins: history, priors, local centres and covariances equal the loop transcription."""
    make_data, K = TPGMM_CASES[case]
    X, frames, lengths = make_data()
    n = 10
    kw = dict(lengths=lengths, e_step=e_step, init="kbins", reg_covar=REG)
    (pi, mu, sigma), h_ref = _reference_fit(X, frames, lengths, K, n, e_step)
    with at_max_iter():
        tp = fit_tpgmm(X, frames, K, **kw, **fixed_iterations(n))
    # the whole history, dips included (the thesis E-step's likelihood may fall: "fixed" does
    # after 3 iterations, as the thesis notes for its M-step (3.5)-(3.6))
    _check_history(history(tp), h_ref, record_property, rising=e_step == "tensor")  # exact EM: monotone
    n_par = rising_prefix(h_ref)
    if n_par < n:  # the parameters where the best and the last iterate coincide
        record_property("parameters_compared_at", n_par)
        (pi, mu, sigma), _ = _reference_fit(X, frames, lengths, K, n_par, e_step)
        with at_max_iter():
            tp = fit_tpgmm(X, frames, K, **kw, **fixed_iterations(n_par))
    _check(tp.weights, pi, record_property, "weights")
    _check(tp.means, mu, record_property, "means")
    _check(tp.covariances, sigma, record_property, "covariances")


def test_tpgmm_frame_layouts_agree_with_the_reference(record_property):
    """The same demonstrations with frames per demonstration (grouped products) and repeated
    per datapoint (the per-datapoint path) give the reference's fit both times."""
    X, frames, lengths = via_task_per_demo()
    n, K = 8, 4
    (pi, mu, sigma), h_ref = _reference_fit(X, frames, lengths, K, n, "thesis")
    for layout, fr in (("per-demo", frames), ("per-datapoint", frames.repeat_interleave(lengths))):
        with at_max_iter():
            tp = fit_tpgmm(X, fr, K, lengths=lengths, init="kbins", reg_covar=REG, **fixed_iterations(n))
        _check_history(history(tp), h_ref, record_property, f"{layout}_history")
        _check(tp.covariances, sigma, record_property, f"{layout}_covariances")
        _check(tp.means, mu, record_property, f"{layout}_means")


# ====================================================================== wrapped GMM
def _phase_data(n=150, seed=1):
    """A periodic signal y = sin(phase) with its phase in [0, 2 pi) and a cluster straddling 0."""
    g = torch.Generator().manual_seed(seed)
    phase = torch.cat([torch.rand(n, generator=g, dtype=torch.float64) * 2 * torch.pi,
                       (0.3 * torch.randn(n // 3, generator=g, dtype=torch.float64)) % (2 * torch.pi)])
    y = torch.sin(phase) + 0.05 * torch.randn(phase.shape[0], generator=g, dtype=torch.float64)
    return torch.stack([phase, y], -1)


def test_wrapped_gmm_em_equals_the_reference(record_property):
    """(5.12) EM on the lattice, responsibilities normalised over (m, i), means wrapped after
    each M-step: 12 iterations from k-bins in data order equal the transcription."""
    X = _phase_data()
    K, n, periods = 3, 12, [2 * np.pi, 0.0]
    (pi, mu, sigma), h_ref = ref.wrapped_em(X.numpy(), periods, [1, 0], ref.kbins([X.shape[0]], K), n, REG)
    with at_max_iter():
        w = fit_wrapped(X, K, periods, n_offsets=1, init="kbins", reg_covar=REG, **fixed_iterations(n))
    _check_history(history(w), h_ref, record_property)
    _check(w.weights, pi, record_property, "weights")
    _check(w.means, mu, record_property, "means")
    _check(w.covariances, sigma, record_property, "covariances")


# ====================================================================== standard PGMM
@pytest.mark.parametrize("ridge", [0.0, 1e-8])
def test_pgmm_em_equals_the_reference(ridge, record_property):
    """(3.10) with PCA task-parameter features: 12 iterations from k-bins. The features'
    basis is arbitrary (signs of principal directions), so the comparison is on what does
    not depend on it: the centres ``Z~_i Omega_n`` of every datapoint, the covariances,
    priors and history."""
    d = reaching_task(n_demos=4, n_steps=40, moving=True)
    X, fr, L = d.X, d.frames, d.lengths
    K, n = 4, 12
    Q = torch.cat([fr.A.flatten(-2), fr.b], -1).flatten(-2).numpy()  # {A_j, b_j} concatenated (Table 3.3)
    Om = ref.task_parameter_features(Q)
    (pi, Zt, sigma), h_ref = ref.pgmm_em(X.numpy(), Om, ref.kbins(L, K), n, REG, ridge)
    with at_max_iter():
        m = fit_pgmm(X, fr, K, lengths=L, init="kbins", reg_covar=REG, ridge=ridge, **fixed_iterations(n))
    _check_history(history(m), h_ref, record_property)
    _check(m.weights, pi, record_property, "weights")
    _check(m.covariances, sigma, record_property, "covariances")
    _check(m.centres(fr), np.einsum("kdr,nr->nkd", Zt, Om), record_property, "centres")
