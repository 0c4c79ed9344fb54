"""The product (3.1)-(3.3)/(4.1)-(4.3), TP-GMR (3.8)-(3.9), frame importance (4.7)-(4.9) and the
exact product log-likelihood against the NumPy transcriptions of ``reference.tpgmr`` (no pins).

One fitted model (K = 4, P = 2, D = 3), queried with frames that move at every step and a
frame hidden for the first third of the steps, through every code path of the library:
a few steps, many steps, fixed frames (one product for all steps), leading batch
dimensions, and an output that leaves a dimension unused. Tolerance
``helpers.RTOL_REGRESS_F64`` (one product and one conditional from the same parameters, no
iteration: measured agreement in the test properties).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_tpgmm as tg

from helpers import (RTOL_REGRESS_F64, assert_rel_close, fit_tpgmm, make_demos_txy, moving_frames_txy, regress)
from reference import em as ref_em
from reference import tpgmr as ref

pytestmark = pytest.mark.usefixtures("single_thread")
I, O = [0], [1, 2]


@pytest.fixture(scope="module")
def model():
    X, lengths = make_demos_txy(4, 60, vary_amplitude=False)
    fr = moving_frames_txy(X.shape[0], 2, seed=1)
    return fit_tpgmm(X, fr, 4, lengths=lengths, max_iter=200)


def _params(tp):
    return tuple(t.detach().numpy() for t in (tp.weights, tp.means, tp.covariances))


def _frames_np(fr: tg.Frames):
    mask = fr.mask.numpy()
    A = np.where(mask[..., None, None], fr.A.numpy(), np.nan)
    b = np.where(mask[..., None], fr.b.numpy(), np.nan)
    return A, b, mask


def _check(got, want, record_property, name):
    record_property(f"{name}_rel_err", f"{assert_rel_close(got, want, RTOL_REGRESS_F64, name):.2e}")


QUERIES = {
    # name: (number of steps, slice of the 300-step query)
    "few-steps": slice(0, 10),
    "many-steps": slice(0, 300),
}


@pytest.fixture(scope="module")
def query():
    fr = moving_frames_txy(300, 2, seed=7, mask=True)  # frame 1 unseen for the first 100 steps
    t = torch.linspace(0, 1, 300, dtype=torch.float64)[:, None]
    return t, fr


@pytest.mark.parametrize("covariance_type", ["moment", "weighted", "weighted_squared"])
@pytest.mark.parametrize("steps", list(QUERIES))
def test_tpgmr_equals_the_reference(model, query, steps, covariance_type, record_property):
    t, fr = query
    sl = QUERIES[steps]
    pi, Zmu, Zsigma = _params(model)
    A, b, mask = _frames_np(fr[sl])
    mean_ref, cov_ref, h_ref = ref.tpgmr(pi, Zmu, Zsigma, t[sl].numpy(), A, b, mask, I, O, covariance_type)
    with torch.no_grad():
        mean, cov, h = regress(model, t[sl], fr[sl], I, O, covariance_type=covariance_type, return_weights=True)
    _check(h, h_ref, record_property, "weights")
    _check(mean, mean_ref, record_property, "mean")
    _check(cov, cov_ref, record_property, "covariance")


def test_tpgmr_fixed_frames_batched_steps_and_unused_dimension(model, query, record_property):
    """Fixed frames (one product reused at every step), a (4, 5) batch of queries with their
    own frames, and an output that leaves dimension 2 unused (marginalised)."""
    t, fr = query
    pi, Zmu, Zsigma = _params(model)
    fixed = fr[150]  # every frame observed
    A, b, mask = (np.repeat(a[None], 300, 0) for a in _frames_np(fixed))
    mean_ref, cov_ref, _ = ref.tpgmr(pi, Zmu, Zsigma, t.numpy(), A, b, mask, I, O)
    with torch.no_grad():
        mean, cov = regress(model, t, fixed, I, O)
    _check(mean, mean_ref, record_property, "fixed_mean")
    _check(cov, cov_ref, record_property, "fixed_covariance")

    batched = tg.Frames(fr.A[90:110].reshape(4, 5, 2, 3, 3), fr.b[90:110].reshape(4, 5, 2, 3),
                        fr.mask[90:110].reshape(4, 5, 2))  # straddles the step where frame 1 appears
    A, b, mask = _frames_np(fr[90:110])
    mean_ref, cov_ref, _ = ref.tpgmr(pi, Zmu, Zsigma, t[90:110].numpy(), A, b, mask, I, O)
    with torch.no_grad():
        mean, cov = regress(model, t[90:110].reshape(4, 5, 1), batched, I, O)
    assert mean.shape == (4, 5, 2) and cov.shape == (4, 5, 2, 2)
    _check(mean.reshape(20, 2), mean_ref, record_property, "batched_mean")
    _check(cov.reshape(20, 2, 2), cov_ref, record_property, "batched_covariance")

    A, b, mask = _frames_np(fr[:40])
    mean_ref, cov_ref, _ = ref.tpgmr(pi, Zmu, Zsigma, t[:40].numpy(), A, b, mask, I, [1])
    with torch.no_grad():
        mean, cov = regress(model, t[:40], fr[:40], I, [1])
    _check(mean, mean_ref, record_property, "one_output_mean")
    _check(cov, cov_ref, record_property, "one_output_covariance")


def test_frame_importance_equals_the_reference(model, query, record_property):
    """(4.7)-(4.9) with the product model's GMR weights; an unobserved frame gets exactly 0."""
    t, fr = query
    pi, Zmu, Zsigma = _params(model)
    A, b, mask = _frames_np(fr)
    _, _, h_ref = ref.tpgmr(pi, Zmu, Zsigma, t.numpy(), A, b, mask, I, O)
    F_ref = ref.frame_importance(Zsigma, h_ref, A, mask, I, O)
    with torch.no_grad():
        F = model.frame_importance(t, fr, I, O)
    assert bool((F[~fr.mask] == 0).all())
    _check(F, F_ref, record_property, "importance")


def test_product_and_exact_log_likelihood_equal_the_reference(model, query, record_property):
    """The per-step product GMM (3.1)-(3.3)/(4.1)-(4.3), and ``log_prob``: the exact
    log-density of each datapoint under its product model (3.4)'s denominator."""
    t, fr = query
    pi, Zmu, Zsigma = _params(model)
    A, b, mask = _frames_np(fr[:50])
    prods = [ref_em.product(A[n], b[n], mask[n], Zmu, Zsigma) for n in range(50)]
    with torch.no_grad():
        w, mu, cov = model.product_parameters(fr[:50])
    _check(w, pi, record_property, "product_weights")
    _check(mu, np.array([p[0] for p in prods]), record_property, "product_means")
    _check(cov, np.array([p[1] for p in prods]), record_property, "product_covariances")

    X, _ = make_demos_txy(2, 60, seed=3, vary_amplitude=False)
    frx = moving_frames_txy(X.shape[0], 2, seed=1, mask=True)
    A, b, mask = _frames_np(frx)
    Z = ref_em.project(X.numpy(), A, b, mask)
    lp = ref_em.tpgmm_component_log_prob(X.numpy(), A, b, mask, Z, pi, Zmu, Zsigma, "thesis")
    ll_ref = np.array([ref_em.log_sum_exp(row) for row in lp])
    with torch.no_grad():
        ll = model.log_prob(X, frx)
    _check(ll, ll_ref, record_property, "log_prob")
