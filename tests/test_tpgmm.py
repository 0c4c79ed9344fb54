"""TP-GMM with moving and partially observable frames (issue 3 acceptance).

Measured numbers (float64, single thread; see the report of issue 3) are quoted next to
each assertion; bounds are those numbers with a small margin. Data02: the demonstrations
disagree in the middle of the movement in both frames, so EM's K = 3 model (ours and
PbDlib's, which gives the same numbers) reproduces them at 4-21 %; the issue's 5 % is
reached by the same model after ``refine_reproduction``.
"""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st
from torch.autograd import gradcheck
from torch.func import functional_call

import torch_tpgmm as tg
from torch_tpgmm.datasets.synthetic import reaching_task
from torch_tpgmm.datasets.via_points import via_point_ground_truth, via_point_task
from torch_tpgmm.mixtures.frames import Frames
from torch_tpgmm.mixtures.tpgmm import TPGMM
from helpers import at_max_iter, fit_warns_iff_not_converged, load_data02, load_missing_frames
pytestmark = pytest.mark.usefixtures("single_thread")
F64 = torch.float64
T_IN, X_OUT = [0], [1, 2]


# ---------------------------------------------------------------- helpers
def rel_rms(pred: torch.Tensor, target: torch.Tensor) -> float:
    """RMS of the position error over the movement / diagonal of its bounding box."""
    ext = (target.max(0).values - target.min(0).values).norm()
    return float(((pred - target) ** 2).sum(-1).mean().sqrt() / ext)


def reproduction_errors(tp: TPGMM, X, frames_of_demo, lengths):
    """Relative RMS error of TP-GMR (t -> x) of each demonstration from its own frames."""
    errs, start = [], 0
    for m, T in enumerate(lengths):
        Xm = X[start : start + T]
        start += T
        with torch.no_grad():
            mu, _ = tp.regress(Xm[:, T_IN], frames_of_demo(m), T_IN, X_OUT)
        errs.append(rel_rms(mu, Xm[:, X_OUT]))
    return np.array(errs)


def dips(history: torch.Tensor) -> torch.Tensor:
    h = history.double()
    return (h[:-1] - h[1:]).clamp_min(0)


def assert_monotone(history: torch.Tensor, rel: float = 1e-10):
    d = dips(history)
    allowed = rel * history.double()[:-1].abs().clamp_min(1.0)
    assert bool((d <= allowed).all()), f"log-likelihood decreased by {float(d.max()):.3g}"


def per_demo(task):
    """Per-demonstration frames (M, P) of a task whose frames are constant within each demo."""
    idx = torch.tensor([sum(task.lengths[:m]) for m in range(task.n_demos)])
    fr = task.frames
    return Frames(fr.A[idx], fr.b[idx], fr.mask[idx])


@pytest.fixture(scope="module")
def data02(fixtures_dir):
    X, A, b, lengths, _ = load_data02(fixtures_dir)
    return X, Frames(A, b), lengths


@pytest.fixture(scope="module")
def data02_k3(data02):
    X, fr, lengths = data02
    return TPGMM(3, 2, 3, dtype=F64, max_iter=200).fit(X, fr, lengths=lengths)


@pytest.fixture(scope="module")
def via_task():
    return via_point_task()  # 6 demos x 100, via frame hidden in demos 0 and 1


@pytest.fixture(scope="module")
def via_model(via_task):
    return TPGMM(6, 3, 3, dtype=F64, max_iter=100).fit(via_task.X, per_demo(via_task), lengths=via_task.lengths)


# ---------------------------------------------------------------- reproduction (acceptance 1)
# measured with K = 3, thesis E-step, 35 iterations: [0.2086, 0.0812, 0.0417, 0.0748]
DATA02_K3_BOUNDS = np.array([0.23, 0.095, 0.05, 0.085])


def test_data02_reproduces_each_demo_from_its_own_frames(data02, data02_k3, record_property):
    X, fr, lengths = data02
    errs = reproduction_errors(data02_k3, X, lambda m: fr[m], lengths)
    record_property("data02_k3_rel_rms", errs.round(4).tolist())
    print("Data02 K=3 relative RMS per demo:", errs.round(4))
    assert bool((errs < DATA02_K3_BOUNDS).all()), errs
    assert float(np.median(errs)) < 0.085


# PbDlib's own pipeline (init_tensorGMM_timeBased, EM_tensorGMM, productTPGMM0, GMR as in
# demo_TPGMR01), run on Data02 under GNU Octave 7 on this machine, K = 3: 10 EM iterations and
# relative RMS per demo [0.2084 0.09129 0.05606 0.1089] (same metric as rel_rms). The issue's 5 %
# is therefore out of reach of EM on these data; our tensor E-step gives the same numbers.
PBDLIB_OCTAVE_DATA02_K3 = np.array([0.2084, 0.09129, 0.05606, 0.1089])


def test_data02_tensor_e_step_matches_pbdlib_reference(data02):
    X, fr, lengths = data02
    tp = TPGMM(3, 2, 3, dtype=F64, e_step="tensor", max_iter=100, tol=1e-5).fit(X, fr, lengths=lengths)
    errs = reproduction_errors(tp, X, lambda m: fr[m], lengths)
    np.testing.assert_allclose(errs, PBDLIB_OCTAVE_DATA02_K3, atol=2e-4)


@pytest.fixture(scope="module")
def data02_k3_refined(data02, data02_k3):
    X, fr, lengths = data02
    tp = copy.deepcopy(data02_k3)
    return tp.refine_reproduction(X, fr, T_IN, X_OUT, lengths=lengths, steps=20)


def test_data02_issue_target_5_percent_after_reproduction_refinement(data02, data02_k3, data02_k3_refined,
                                                                     record_property):
    # the same K = 3 TP-GMM after refine_reproduction (weight 100, 20 L-BFGS steps from EM):
    # measured [0.0440, 0.0338, 0.0284, 0.0212], mean log-likelihood 2.624 (EM) -> 2.300.
    X, fr, lengths = data02
    tp = data02_k3_refined
    errs = reproduction_errors(tp, X, lambda m: fr[m], lengths)
    record_property("data02_k3_refined_rel_rms", errs.round(4).tolist())
    assert float(errs.max()) < 0.05, errs
    em_score = data02_k3.score(X, fr, lengths=lengths)
    score = tp.score(X, fr, lengths=lengths)
    assert score > em_score - 0.5, (em_score, score)  # still a density of the demonstrations
    h = tp.refine_history_
    assert h.shape == (21,) and float(h.max()) == pytest.approx(float(h[1:].max()))
    assert float(h.max()) >= float(h[0])
    assert 0 < tp.unexplained_variance_ < 0.01
    for j in range(2):  # local covariances stay positive definite
        assert bool((torch.linalg.eigvalsh(tp.covariances.detach()[j]) > 0).all())


def test_refine_reproduction_weight_zero_is_likelihood_refinement(data02, data02_k3):
    X, fr, lengths = data02
    a = copy.deepcopy(data02_k3).refine_reproduction(X, fr, T_IN, X_OUT, lengths=lengths, weight=0.0, steps=3)
    b = copy.deepcopy(data02_k3).refine(X, fr, lengths=lengths, steps=3, lr=1.0, optimizer="lbfgs")
    torch.testing.assert_close(a.refine_history_, b.refine_history_, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(a.means.detach(), b.means.detach())


def test_refine_reproduction_moving_frames_float32():
    task = reaching_task(n_demos=3, n_steps=40, moving=True, random_state=0)
    X = task.X.float()
    fr = Frames(task.frames.A.float(), task.frames.b.float(), task.frames.mask)
    with at_max_iter():
        tp = TPGMM(3, 2, 3, dtype=torch.float32, max_iter=30).fit(X, fr, lengths=task.lengths)
    tp.refine_reproduction(X, fr, T_IN, X_OUT, steps=5)
    assert math.isfinite(tp.unexplained_variance_)
    assert float(tp.refine_history_[-1]) >= float(tp.refine_history_[0])
    assert tp.means.dtype == torch.float32


def test_refine_reproduction_rejects_bad_arguments(data02, data02_k3):
    X, fr, lengths = data02
    tp = copy.deepcopy(data02_k3)
    with pytest.raises(ValueError, match="weight"):
        tp.refine_reproduction(X, fr, T_IN, X_OUT, lengths=lengths, weight=-1.0)
    with pytest.raises(ValueError, match="weight"):
        tp.refine_reproduction(X, fr, T_IN, X_OUT, lengths=lengths, weight=float("nan"))
    with pytest.raises(ValueError, match="output_dims"):
        tp.refine_reproduction(X, fr, [0, 1], [1, 2], lengths=lengths)
    with pytest.raises(ValueError, match="steps"):
        tp.refine_reproduction(X, fr, T_IN, X_OUT, lengths=lengths, steps=-1)
    Xc = X.clone()
    Xc[:, 1:] = 0.5
    with pytest.raises(ValueError, match="X"):
        tp.refine_reproduction(Xc, fr, T_IN, X_OUT, lengths=lengths)
    torch.testing.assert_close(tp.means, data02_k3.means)  # nothing changed by the refused calls


def test_synthetic_moving_frames_reproduction_below_5_percent(record_property):
    # frames move during every demonstration (per-datapoint frames); K = 8, thesis E-step.
    # measured max over demos: 4.47 % (seed 0); K = 3: 5.99 %, K = 5: 5.29 %.
    task = reaching_task(n_demos=5, n_steps=100, moving=True, random_state=0)
    with at_max_iter():
        tp = TPGMM(8, 2, 3, dtype=F64, max_iter=100).fit(task.X, task.frames, lengths=task.lengths)
    errs = reproduction_errors(tp, task.X, lambda m: task.demo(m)[1], task.lengths)
    record_property("reaching_k8_rel_rms", errs.round(4).tolist())
    assert float(errs.max()) < 0.05, errs


@pytest.mark.parametrize("seed,bound", [(1, 0.065), (3, 0.055)])
def test_synthetic_moving_frames_other_situations(seed, bound):
    # other random situations: measured max 5.91 % (seed 1), 4.96 % (seed 3), 7.45 % (seed 2)
    task = reaching_task(n_demos=5, n_steps=100, moving=True, random_state=seed)
    tp = fit_warns_iff_not_converged(  # seed 1 reaches max_iter, seed 3 converges
        lambda: TPGMM(8, 2, 3, dtype=F64, max_iter=100).fit(task.X, task.frames, lengths=task.lengths))
    errs = reproduction_errors(tp, task.X, lambda m: task.demo(m)[1], task.lengths)
    assert float(errs.max()) < bound and float(errs.mean()) < 0.05, errs


# ---------------------------------------------------------------- EM monotonicity (acceptance 2)
def test_em_monotone_with_one_frame(data02):
    X, fr, lengths = data02
    for j in range(2):
        with at_max_iter():
            tp = TPGMM(4, 1, 3, dtype=F64, max_iter=100, tol=0, n_iter_no_change=101).fit(X, fr.select([j]), lengths=lengths)  # never stop on a rounding-level dip
        assert tp.n_iter_ == 100
        assert_monotone(tp.log_likelihood_history_)
    # moving frame, one frame
    task = reaching_task(n_demos=4, n_steps=60, moving=True)
    with at_max_iter():
        tp = TPGMM(5, 1, 3, dtype=F64, max_iter=60, tol=0).fit(task.X, task.frames.select([1]), lengths=task.lengths)
    assert_monotone(tp.log_likelihood_history_)


def test_em_monotone_with_tensor_e_step(data02, via_task):
    # reg_covar is added after each M-step, so the M-step is not the exact maximiser: with the
    # default 1e-6 the stacked-local likelihood dips by up to 8.6e-8 on Data02 (K = 3, iteration
    # 12); with 1e-9 by 1.2e-13, with 0 by 1.3e-15 (rounding). Monotonicity is checked at 1e-10.
    X, fr, lengths = data02
    tp = TPGMM(3, 2, 3, dtype=F64, e_step="tensor", max_iter=100, tol=0, reg_covar=1e-10).fit(X, fr, lengths=lengths)
    assert_monotone(tp.log_likelihood_history_)
    tp = TPGMM(3, 2, 3, dtype=F64, e_step="tensor", max_iter=100, tol=0).fit(X, fr, lengths=lengths)
    assert float(dips(tp.log_likelihood_history_).max()) < 1e-6  # the default reg_covar's dips
    # with missing frames and moving (per-datapoint) frames
    with at_max_iter():
        tp = TPGMM(4, 3, 3, dtype=F64, e_step="tensor", max_iter=60, tol=0, reg_covar=1e-10).fit(via_task.X, via_task.frames, lengths=via_task.lengths)
    assert_monotone(tp.log_likelihood_history_)
    task = reaching_task(n_demos=4, n_steps=60, moving=True)
    with at_max_iter():
        tp = TPGMM(5, 2, 3, dtype=F64, e_step="tensor", max_iter=60, tol=0, reg_covar=1e-10).fit(task.X, task.frames, lengths=task.lengths)
    assert_monotone(tp.log_likelihood_history_)


def test_thesis_e_step_dips_are_recorded_and_refine_recovers(data02, data02_k3, record_property):
    X, fr, lengths = data02
    tp = data02_k3
    h = tp.log_likelihood_history_
    d = dips(h)
    # measured on Data02, K = 3: see the report (number of dips and largest dip)
    record_property("data02_k3_dips", (int((d > 0).sum()), float(d.max())))
    print(f"Data02 K=3 thesis E-step: {int((d > 0).sum())} dips in {len(h)} iterations, largest {float(d.max()):.3g}")
    assert len(h) == tp.n_iter_ + 1  # the initial parameters, then each iteration
    # the fit hands back its best iterate (the last is lower by more than the keep margin): score
    # equals the history's maximum, not its last entry
    assert float(h.max() - h[-1]) > 1.5e-8 * max(1.0, abs(float(h[-1])))
    assert tp.score(X, fr, lengths=lengths) == pytest.approx(float(h.max()), abs=1e-12, rel=0)
    assert tp.converged_ and float(h[-1]) < float(h.max())
    em_score = tp.score(X, fr, lengths=lengths)
    ref = copy.deepcopy(tp).refine(X, fr, lengths=lengths, steps=40, lr=1e-2)
    final = ref.score(X, fr, lengths=lengths)
    record_property("data02_k3_refine", (em_score, final))
    assert final >= em_score
    assert final > em_score + 1e-3, "refine should improve the thesis EM's product likelihood"
    assert ref.refine_history_.shape == (41,)


def test_refine_with_missing_frames_ends_at_least_at_em(via_task, record_property):
    fr = per_demo(via_task)
    tp = TPGMM(3, 3, 3, dtype=F64, max_iter=100).fit(via_task.X, fr, lengths=via_task.lengths)
    d = dips(tp.log_likelihood_history_)
    record_property("via_k3_dips", (int((d > 0).sum()), float(d.max())))  # measured: 11 dips, max 5.8e-4
    em_score = tp.score(via_task.X, fr, lengths=via_task.lengths)
    tp.refine(via_task.X, fr, lengths=via_task.lengths, steps=40, lr=1e-2)
    final = tp.score(via_task.X, fr, lengths=via_task.lengths)
    record_property("via_k3_refine", (em_score, final))  # measured: 3.759 -> 4.39 (50 Adam steps)
    assert final >= em_score and final > em_score + 1e-3


# ---------------------------------------------------------------- invariance (acceptance 3)
def _small_task():
    task = reaching_task(n_demos=3, n_steps=40, moving=True, random_state=4)
    return task.X, task.frames, task.lengths


_SMALL = _small_task()


def _random_affine(seed, D, cond):
    g = torch.Generator().manual_seed(seed)
    Q1, _ = torch.linalg.qr(torch.randn(D, D, generator=g, dtype=F64))
    Q2, _ = torch.linalg.qr(torch.randn(D, D, generator=g, dtype=F64))
    s = torch.exp(torch.linspace(0, math.log(cond), D, dtype=F64)) * (0.3 + torch.rand((), generator=g, dtype=F64))
    return Q1 @ torch.diag(s) @ Q2, 3 * torch.randn(D, generator=g, dtype=F64)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**20), cond=st.floats(1.0, 20.0), e_step=st.sampled_from(["thesis", "tensor"]))
def test_affine_invariance_property(seed, cond, e_step):
    X, fr, lengths = _SMALL
    C, d = _random_affine(seed, 3, cond)
    hp = dict(max_iter=15, tol=0, e_step=e_step)
    with at_max_iter():
        tp = TPGMM(3, 2, 3, dtype=F64, **hp).fit(X, fr, lengths=lengths)
    with at_max_iter():
        tp2 = TPGMM(3, 2, 3, dtype=F64, **hp).fit(X @ C.T + d, fr.transform(C, d), lengths=lengths)
    torch.testing.assert_close(tp2.weights, tp.weights, atol=1e-8, rtol=0)
    torch.testing.assert_close(tp2.means, tp.means, atol=1e-8, rtol=0)
    torch.testing.assert_close(tp2.covariances, tp.covariances, atol=1e-8, rtol=0)
    # the product model (3.1)-(3.3) of new frames is transformed by the same map
    new = reaching_task(n_demos=1, n_steps=40, moving=True, random_state=seed % 97 + 11).frames
    with torch.no_grad():
        _, mu, cov = tp.product_parameters(new)
        _, mu2, cov2 = tp2.product_parameters(new.transform(C, d))
    torch.testing.assert_close(mu2, mu @ C.T + d, atol=1e-7, rtol=1e-8)
    torch.testing.assert_close(cov2, C @ cov @ C.T, atol=1e-7, rtol=1e-8)
    # TP-GMR: a map that keeps time (the input) transforms the reproduced movement
    Cb = torch.block_diag(torch.ones(1, 1, dtype=F64), C[1:, 1:] + 0.5 * torch.eye(2, dtype=F64) * C[1:, 1:].norm())
    db = torch.cat([torch.zeros(1, dtype=F64), d[1:]])
    with at_max_iter():
        tp3 = TPGMM(3, 2, 3, dtype=F64, **hp).fit(X @ Cb.T + db, fr.transform(Cb, db), lengths=lengths)
    t = X[:40, :1]
    with torch.no_grad():
        m1, S1 = tp.regress(t, new, T_IN, X_OUT)
        m3, S3 = tp3.regress(t, new.transform(Cb, db), T_IN, X_OUT)
    C2 = Cb[1:, 1:]
    # 1e-6, not 1e-7: for ill-conditioned fits (e.g. seed=2233, cond=15, tensor E-step:
    # local covariances of condition number ~3.4e3) even a covariance-form product + GMR of
    # the *same* model deviates 4e-7 from the transformed reproduction in float64
    torch.testing.assert_close(m3, m1 @ C2.T + db[1:], atol=1e-6, rtol=1e-8)
    torch.testing.assert_close(S3, C2 @ S1 @ C2.T, atol=1e-6, rtol=1e-8)


# ---------------------------------------------------------------- missing frames (acceptance 4)
def test_frame_masked_at_every_step_equals_product_over_the_others(via_model, via_task):
    tp = via_model
    t = via_task.X[:100, :1]
    frames = via_point_ground_truth(via_task.situations, 100)[1][3]  # (100, 3) all observed
    keep = [0, 2]
    masked = frames.with_mask(torch.tensor([True, False, True]))
    with torch.no_grad():
        w, mu, cov = tp.product_parameters(masked)
        sub = TPGMM.from_parameters(tp.weights, tp.means[keep], tp.covariances[keep])
        w2, mu2, cov2 = sub.product_parameters(frames.select(keep))
        torch.testing.assert_close(mu, mu2, atol=1e-12, rtol=0)
        torch.testing.assert_close(cov, cov2, atol=1e-12, rtol=0)
        torch.testing.assert_close(w, w2, atol=1e-14, rtol=0)
        # the same Cholesky factors (no round trip through covariances): bit-identical
        exact = TPGMM(6, 2, 3, dtype=F64).set_parameters(tp.log_weights, tp.means[keep], tp.scale_tril[keep])
        _, mu3, cov3 = exact.product_parameters(frames.select(keep))
        assert torch.equal(mu, mu3) and torch.equal(cov, cov3)
        r1 = tp.regress(t, masked, T_IN, X_OUT)
        r2 = exact.regress(t, frames.select(keep), T_IN, X_OUT)
        assert torch.equal(r1[0], r2[0]) and torch.equal(r1[1], r2[1])
        # NaN poses of the unobserved frame are never read
        A, b = frames.A.clone(), frames.b.clone()
        A[:, 1], b[:, 1] = float("nan"), float("nan")
        r3 = tp.regress(t, Frames(A, b, masked.mask), T_IN, X_OUT)
        assert torch.equal(r1[0], r3[0]) and torch.equal(r1[1], r3[1])


def test_missing_frame_gets_parameters_from_the_demos_that_have_it(via_task, via_model):
    tp = via_model
    fr = per_demo(via_task)
    assert not bool(fr.mask[:2, 1].any()) and bool(torch.isnan(fr.A[:2, 1]).all())
    for t in (tp.weights, tp.means, tp.covariances):
        assert bool(torch.isfinite(t).all())
    # M-step (4.5)-(4.6): frame j's parameters are the responsibility-weighted moments over W_j
    one = copy.deepcopy(tp).set_params(init="none", max_iter=1, reg_covar=1e-6).fit(via_task.X, fr, lengths=via_task.lengths)
    gamma = tp.predict_proba(via_task.X, fr, lengths=via_task.lengths).detach()  # (N, K)
    Z = fr.repeat_interleave(via_task.lengths).project(via_task.X)  # (N, P, D), zeros where unobserved
    W = fr.repeat_interleave(via_task.lengths).mask  # (N, P)
    for j in range(3):
        g = gamma[W[:, j]]  # rows of W_j only
        z = Z[W[:, j], j]
        mu = (g.T @ z) / g.sum(0)[:, None]
        dz = z[:, None, :] - mu
        cov = torch.einsum("nk,nki,nkj->kij", g, dz, dz) / g.sum(0)[:, None, None] + 1e-6 * torch.eye(3, dtype=F64)
        torch.testing.assert_close(one.means[j].detach(), mu, atol=1e-9, rtol=1e-9)
        torch.testing.assert_close(one.covariances[j].detach(), cov, atol=1e-9, rtol=1e-7)
    # the learned via frame is useful in the demos where it was hidden: with their true via
    # frame the reproduction passes through the via point (measured 0.8 mm and 3.4 mm at t = 0.5,
    # relative RMS 2.5 % and 2.3 %), against 7.6 % and 7.1 % without it
    truth = via_point_ground_truth(via_task.situations, 100)[1]
    for m in (0, 1):
        Xm = via_task.X[m * 100 : (m + 1) * 100]
        with torch.no_grad():
            mu_with, _ = tp.regress(Xm[:, T_IN], truth[m], T_IN, X_OUT)
            mu_without, _ = tp.regress(Xm[:, T_IN], fr[m], T_IN, X_OUT)
        assert float((mu_with[50] - via_task.situations["via_pos"][m]).norm()) < 0.01
        assert rel_rms(mu_with, Xm[:, X_OUT]) < 0.035 < rel_rms(mu_without, Xm[:, X_OUT])


def test_missing_frames_fixture(fixtures_dir):
    X, fr, lengths, data = load_missing_frames(fixtures_dir)
    Z = fr.repeat_interleave(lengths).project(X)
    assert float((Z.permute(2, 1, 0) - data).abs().max()) < 1e-12
    mask = torch.ones(5, 4, dtype=torch.bool)
    mask[0, 2] = mask[1, 2] = mask[3, 3] = False  # hide a via frame in 2 demos, another in 1
    A, b = fr.A.clone(), fr.b.clone()
    A[~mask], b[~mask] = float("nan"), float("nan")
    masked = Frames(A, b, mask)
    full = TPGMM(4, 4, 3, dtype=F64, max_iter=200).fit(X, fr, lengths=lengths)
    part = TPGMM(4, 4, 3, dtype=F64, max_iter=200).fit(X, masked, lengths=lengths)
    for t in (part.weights, part.means, part.covariances):
        assert bool(torch.isfinite(t).all())
    # local centres of the hidden frames, in global units (A = diag(1, .01, .01)): close to the
    # model learned with every frame seen (measured max 0.048 for frame 2, component at t = 0.75)
    for j in (2, 3):
        diff = ((part.means[j] - full.means[j]).detach() * torch.tensor([1.0, 0.01, 0.01], dtype=F64)).norm(dim=-1)
        assert float(diff.max()) < 0.08, (j, diff)
    errs = reproduction_errors(part, X, lambda m: masked[m], lengths)  # measured 5.2 - 12.4 %
    assert float(errs.max()) < 0.14, errs


def test_no_observed_frame_or_frame_never_observed_raise(via_task):
    fr = per_demo(via_task)
    mask = fr.mask.clone()
    mask[2] = False
    with pytest.raises(ValueError, match="no observed frame"):
        Frames(fr.A, fr.b, mask)
    mask = fr.mask.clone()
    mask[:, 2] = False
    never = Frames(fr.A, fr.b, mask)
    with pytest.raises(ValueError, match=r"frame\(s\) \[2\] are never observed"):
        TPGMM(3, 3, 3, dtype=F64).fit(via_task.X, never, lengths=via_task.lengths)


# ---------------------------------------------------------------- Fig. 4.9 (acceptance 5)
def test_only_robot_frame_gives_the_average_movement(via_model, via_task, record_property):
    # measured relative RMS to the demos' mean: 0.80 % (K = 6)
    t = via_task.X[:100, :1]
    robot_only = via_point_ground_truth(via_task.situations, 100)[1][0].with_mask(torch.tensor([True, False, False]))
    with torch.no_grad():
        mu, _ = via_model.regress(t, robot_only, T_IN, X_OUT)
    mean = via_task.X.reshape(6, 100, 3).mean(0)[:, X_OUT]
    err = rel_rms(mu, mean)
    record_property("via_robot_only_vs_mean", err)
    assert err < 0.015, err
    # and it is far from any single demonstration's movement
    each = [rel_rms(mu, via_task.X[m * 100 : (m + 1) * 100, X_OUT]) for m in range(6)]
    assert min(each) > 2 * err


def test_only_robot_frame_fixture(fixtures_dir):
    X, fr, lengths, _ = load_missing_frames(fixtures_dir)
    tp = TPGMM(4, 4, 3, dtype=F64, max_iter=200).fit(X, fr, lengths=lengths)
    with torch.no_grad():
        mu, _ = tp.regress(X[:100, :1], fr[0].with_mask(torch.tensor([True, False, False, False])), T_IN, X_OUT)
    err = rel_rms(mu, X.reshape(5, 100, 3).mean(0)[:, X_OUT])  # measured 1.82 %
    assert err < 0.025, err


# ---------------------------------------------------------------- gradcheck (acceptance 6)
class _Wrap(torch.nn.Module):
    def __init__(self, tp):
        super().__init__()
        self.tp = tp

    def forward(self, A, b, mask, t, what):
        fr = Frames(A, b, mask, validate=False)
        if what == "product":
            w, mu, cov = self.tp.product_parameters(fr)
            return w, mu, cov
        mu, cov = self.tp.regress(t, fr, T_IN, X_OUT)
        return mu, cov


@pytest.mark.parametrize("what", ["product", "regress"])
def test_gradcheck_product_and_tpgmr(what):
    g = torch.Generator().manual_seed(0)
    K, P, D, T = 2, 3, 3, 3
    tp = TPGMM(K, P, D, dtype=F64)
    with torch.no_grad():
        tp.logits.copy_(torch.randn(K, generator=g, dtype=F64))
        tp.means.copy_(torch.randn(P, K, D, generator=g, dtype=F64))
        tp.raw_scale_tril.copy_(0.3 * torch.randn(P, K, D, D, generator=g, dtype=F64))
    tp._mark_fitted()  # parameters written by hand
    A = (torch.randn(T, P, D, D, generator=g, dtype=F64) * 0.3 + torch.eye(D, dtype=F64)).requires_grad_()
    b = torch.randn(T, P, D, generator=g, dtype=F64).requires_grad_()
    mask = torch.ones(T, P, dtype=torch.bool)
    mask[1, 2] = False
    t = torch.rand(T, 1, generator=g, dtype=F64)
    wrap = _Wrap(tp)
    names = ["tp.logits", "tp.means", "tp.raw_scale_tril"]
    params0 = [dict(tp.named_parameters())[n[3:]].detach().clone().requires_grad_() for n in names]

    def f(A, b, logits, means, raw):
        return functional_call(wrap, dict(zip(names, (logits, means, raw))), (A, b, mask, t, what))

    assert gradcheck(f, (A, b, *params0), eps=1e-6, atol=1e-6, rtol=1e-5)


# ---------------------------------------------------------------- importance, precision, reproduction API
def test_frame_importance_rows_sum_to_one_and_masked_frames_get_zero(via_model, via_task):
    frames = via_point_ground_truth(via_task.situations, 100)[1][2]
    t = via_task.X[:100, :1]
    mask = torch.ones(100, 3, dtype=torch.bool)
    mask[30:60, 1] = False  # the via frame hidden for a while
    F = via_model.frame_importance(t, frames.with_mask(mask), T_IN, X_OUT).detach()
    assert F.shape == (100, 3)
    torch.testing.assert_close(F.sum(-1), torch.ones(100, dtype=F64), atol=1e-12, rtol=0)
    assert float(F[30:60, 1].abs().max()) == 0.0
    assert bool((F >= 0).all())
    Fa = via_model.frame_importance(t, frames, T_IN, X_OUT)
    # Fig. 4.4's pattern: the robot frame leads at the start, the via frame mid-way, the goal at the end
    assert int(Fa[0].argmax()) == 0 and int(Fa[50].argmax()) == 1 and int(Fa[-1].argmax()) == 2
    # fixed frames (no time dimension) broadcast over the query
    Ff = via_model.frame_importance(t, frames[0], T_IN, X_OUT)
    torch.testing.assert_close(Ff, via_model.frame_importance(t, frames[0].expand(100), T_IN, X_OUT))


def test_precision_measure(via_model, via_task):
    frames = via_point_ground_truth(via_task.situations, 100)[1][2]
    t = via_task.X[:100, :1]
    p = via_model.precision(t, frames, T_IN, X_OUT).detach()
    _, cov = via_model.regress(t, frames, T_IN, X_OUT)
    cov = cov.detach()
    assert p.shape == (100,)
    torch.testing.assert_close(p, 1 / torch.linalg.det(cov), rtol=1e-9, atol=0)
    # Fig. 4.8: precision peaks where the movement passes the via point; hiding the via frame lowers it there
    assert float(p[45:55].max()) > 3 * float(p[20:30].min())
    p_hidden = via_model.precision(t, frames.with_mask(torch.tensor([True, False, True])), T_IN, X_OUT).detach()
    assert float(p_hidden[45:55].mean()) < 0.5 * float(p[45:55].mean())


def test_fixed_frames_product_once_and_time_invariant_input(via_model, via_task):
    frames = via_point_ground_truth(via_task.situations, 100)[1][2]
    t = via_task.X[:100, :1]
    with torch.no_grad():
        once = via_model.regress(t, frames[0], T_IN, X_OUT)
        each = via_model.regress(t, frames, T_IN, X_OUT)
        torch.testing.assert_close(once[0], each[0], atol=1e-12, rtol=0)
        gmm = via_model.product(frames)
        assert isinstance(gmm, tg.GMM) and gmm.means.shape == (100, 6, 3)
        # any input/output split (3.3.1.2): position -> time
        tt, _ = via_model.regress(each[0][:, :], frames, X_OUT, T_IN)
    assert tt.shape == (100, 1)
    assert float((tt[10:-10] - t[10:-10]).abs().max()) < 0.1
    for ct in ("moment_matching", "weighted", "weighted_squared"):
        mu, cov = via_model.regress(t, frames, T_IN, X_OUT, covariance=ct)
        assert cov.shape == (100, 2, 2) and bool(torch.isfinite(cov).all())


def test_float32(via_task):
    X = via_task.X.float()
    fr = per_demo(via_task).to(torch.float32)
    with at_max_iter():
        tp32 = TPGMM(4, 3, 3, dtype=torch.float32, max_iter=30).fit(X, fr, lengths=via_task.lengths)
    with at_max_iter():
        tp64 = TPGMM(4, 3, 3, dtype=F64, max_iter=30).fit(via_task.X, per_demo(via_task), lengths=via_task.lengths)
    assert tp32.means.dtype == torch.float32
    frames = via_point_ground_truth(via_task.situations, 100)[1][3]
    mu32, cov32 = tp32.regress(X[:100, :1], frames.to(torch.float32), T_IN, X_OUT)
    mu64, _ = tp64.regress(via_task.X[:100, :1], frames, T_IN, X_OUT)
    assert mu32.dtype == cov32.dtype == torch.float32
    assert float((mu32.double() - mu64).abs().max().detach()) < 1e-3
    F = tp32.frame_importance(X[:100, :1], frames.to(torch.float32), T_IN, X_OUT)
    assert F.dtype == torch.float32
    tp32.refine(X, fr, lengths=via_task.lengths, steps=3)
    assert bool(torch.isfinite(tp32.means).all())


def test_bad_input_errors(via_model, via_task):
    X, fr, L = via_task.X, per_demo(via_task), via_task.lengths
    tp = TPGMM(3, 3, 3, dtype=F64)
    with pytest.raises(ValueError, match="n_components"):
        TPGMM(0, 2, 3)
    with pytest.raises(ValueError, match="local_features"):
        TPGMM(2, 2, 3, local_features=4)
    with pytest.raises(ValueError, match="e_step"):
        tp.set_params(e_step="exact").fit(X, fr, lengths=L)
    with pytest.raises(ValueError, match="init"):
        tp.set_params(init="magic").fit(X, fr, lengths=L)
    with pytest.raises(ValueError, match="frames"):
        tp.fit(X, fr.select([0, 1]), lengths=L)  # 2 frames for a 3-frame model
    with pytest.raises(ValueError, match="frames"):
        tp.fit(X, fr, lengths=None)  # per-demo frames without lengths
    with pytest.raises(ValueError, match="frames"):
        tp.fit(X, fr.to(torch.float32), lengths=L)
    with pytest.raises(ValueError, match="frames"):
        tp.fit(X, (fr.A, fr.b), lengths=L)
    with pytest.raises(ValueError, match="X"):
        tp.fit(X[:, :2], fr, lengths=L)
    Xn = X.clone()
    Xn[3, 1] = float("nan")
    with pytest.raises(ValueError, match="X"):
        tp.fit(Xn, fr, lengths=L)
    with pytest.raises(ValueError, match="X"):
        TPGMM(5, 3, 3, dtype=F64).fit(X[:4], fr[0])
    with pytest.raises(ValueError, match="lengths"):
        tp.fit(X, fr, lengths=[100] * 5)
    with pytest.raises(ValueError, match="reg_covar"):
        tp.set_params(reg_covar=-1).fit(X, fr, lengths=L)
    frames = via_point_ground_truth(via_task.situations, 100)[1][3]
    t = X[:100, :1]
    with pytest.raises(ValueError, match="covariance"):
        via_model.regress(t, frames, T_IN, X_OUT, covariance="full")
    with pytest.raises(ValueError, match="x_in"):
        via_model.regress(X[:100, :2], frames, T_IN, X_OUT)
    with pytest.raises(ValueError, match="weights"):
        TPGMM.from_parameters(-via_model.weights, via_model.means, via_model.covariances)
    with pytest.raises(ValueError, match="covariances"):
        TPGMM.from_parameters(via_model.weights, via_model.means, via_model.covariances[:, :2])


def test_regress_x_in_frames_length_mismatch_is_value_error(via_model, via_task):
    frames = via_point_ground_truth(via_task.situations, 100)[1][3]
    with pytest.raises(ValueError, match="x_in"):
        via_model.regress(via_task.X[:50, :1], frames, T_IN, X_OUT)


# ---------------------------------------------------------------- frame layouts and the plain GMM
def test_frame_layouts_give_the_same_model(via_task):
    """Frames per demonstration (M,) with lengths (products once per demo), per datapoint (N,),
    and fixed () give the same EM."""
    fr_m = per_demo(via_task)
    kw = dict(lengths=via_task.lengths)
    with at_max_iter():
        a = TPGMM(4, 3, 3, dtype=F64, max_iter=20, tol=0).fit(via_task.X, fr_m, **kw)
    with at_max_iter():
        b = TPGMM(4, 3, 3, dtype=F64, max_iter=20, tol=0).fit(via_task.X, fr_m.repeat_interleave(via_task.lengths), **kw)
    for x, y in ((a.weights, b.weights), (a.means, b.means), (a.covariances, b.covariances)):
        torch.testing.assert_close(x, y, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(a.log_likelihood_history_, b.log_likelihood_history_, atol=1e-10, rtol=0)
    one = Frames(fr_m.A[2], fr_m.b[2])  # one fixed set of frames for every datapoint
    with at_max_iter():
        c = TPGMM(4, 3, 3, dtype=F64, max_iter=20, tol=0).fit(via_task.X, one, **kw)
    with at_max_iter():
        d = TPGMM(4, 3, 3, dtype=F64, max_iter=20, tol=0).fit(via_task.X, one.expand(via_task.X.shape[0]), **kw)
    torch.testing.assert_close(c.means, d.means, atol=1e-10, rtol=1e-10)


def test_one_identity_frame_is_a_plain_gmm(via_task):
    X, L = via_task.X, via_task.lengths
    with at_max_iter():
        tp = TPGMM(5, 1, 3, dtype=F64, max_iter=30, tol=0).fit(X, Frames.identity(3, dtype=F64), lengths=L)
    with at_max_iter():
        gmm = tg.GMM(5, 3, dtype=F64, init="kbins", max_iter=30, tol=0).fit(X, lengths=L)
    torch.testing.assert_close(tp.weights, gmm.weights, atol=1e-9, rtol=0)
    torch.testing.assert_close(tp.means[0], gmm.means, atol=1e-9, rtol=0)
    torch.testing.assert_close(tp.covariances[0], gmm.covariances, atol=1e-9, rtol=1e-9)
    t = X[:100, :1]
    with torch.no_grad():
        m1, c1 = tp.regress(t, Frames.identity(3, dtype=F64), T_IN, X_OUT)
        m2, c2 = gmm.regress(t, T_IN, X_OUT)
    torch.testing.assert_close(m1, m2, atol=1e-9, rtol=0)
    torch.testing.assert_close(c1, c2, atol=1e-9, rtol=1e-7)


# ---------------------------------------------------------------- literal (3.8)-(3.9), (4.7)-(4.9)
def test_tpgmr_and_importance_equal_the_literal_formulas(via_model, via_task):
    """TP-GMR equals plain GMR on the product GMM (3.8)-(3.9); frame importance equals
    (4.7)-(4.9) computed literally from ``A Z^Sigma A^T`` and the GMR weights."""
    tp = via_model
    frames = via_point_ground_truth(via_task.situations, 100)[1][4][::7]  # 15 steps, moving frames
    mask = torch.ones(15, 3, dtype=torch.bool)
    mask[3:6, 1] = False
    frames = frames.with_mask(mask)
    t = via_task.X[:100:7, :1]
    i, o = T_IN, X_OUT
    with torch.no_grad():
        mu, cov, h = tp.regress(t, frames, i, o, return_weights=True)
        w, m_n, S_n = tp.product_parameters(frames)  # (15, K, D), (15, K, D, D)
        # plain GMR, written out: h_i ∝ pi_i N(t | mu^I, S^I); mu_i = mu^O + S^OI (S^I)^-1 (t - mu^I)
        SI, SOI, SO = S_n[..., i, :][..., :, i], S_n[..., o, :][..., :, i], S_n[..., o, :][..., :, o]
        dt = (t[:, None, :] - m_n[..., i]).unsqueeze(-1)  # (15, K, Di, 1)
        logh = w.log() + torch.distributions.MultivariateNormal(m_n[..., i], SI).log_prob(t[:, None, :])
        h_ref = torch.softmax(logh, -1)
        mu_k = m_n[..., o] + (SOI @ torch.linalg.solve(SI, dt)).squeeze(-1)
        cov_k = SO - SOI @ torch.linalg.solve(SI, SOI.transpose(-1, -2))
        mu_ref = (h_ref[..., None] * mu_k).sum(1)
        dev = mu_k - mu_ref[:, None]
        cov_ref = (h_ref[..., None, None] * (cov_k + dev[..., :, None] * dev[..., None, :])).sum(1)
        torch.testing.assert_close(h, h_ref, atol=1e-10, rtol=0)
        torch.testing.assert_close(mu, mu_ref, atol=1e-10, rtol=0)
        torch.testing.assert_close(cov, cov_ref, atol=1e-12, rtol=1e-8)
        # (4.9) Sigma_{n,i,j} = A Z^Sigma A^T; (4.8) Sigma_{n,j} = sum_i h_i (S^O - S^OI (S^I)^-1 S^IO); (4.7)
        A = frames.safe_A()  # (15, P, D, D)
        Snij = A[:, :, None] @ tp.covariances[None] @ A[:, :, None].transpose(-1, -2)  # (15, P, K, D, D)
        cI, cOI, cO = Snij[..., i, :][..., :, i], Snij[..., o, :][..., :, i], Snij[..., o, :][..., :, o]
        cond = cO - cOI @ torch.linalg.solve(cI, cOI.transpose(-1, -2))
        Snj = (h_ref[:, None, :, None, None] * cond).sum(2)  # (15, P, Do, Do)
        prec_det = 1 / torch.linalg.det(Snj) * mask
        F_ref = prec_det / prec_det.sum(-1, keepdim=True)
        F = tp.frame_importance(t, frames, i, o)
        torch.testing.assert_close(F, F_ref, atol=1e-10, rtol=1e-8)


def test_fit_leaves_no_inference_tensors(data02):
    # EM's loop runs under torch.inference_mode(); nothing it returns may be an inference
    # tensor, or autograd on the fitted model (refine, fine-tuning) would fail.
    X, fr, lengths = data02
    with at_max_iter():
        tp = TPGMM(3, 2, 3, dtype=F64, max_iter=5).fit(X, fr, lengths=lengths)
    tensors = [tp.lower_bound_, tp.log_likelihood_history_, *tp.parameters(), *tp.buffers()]
    assert not any(t.is_inference() for t in tensors)
    loss = -tp(X, fr, lengths=lengths).mean()  # forward = log_prob (score is a detached float)
    loss.backward()
    assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in tp.parameters())


def test_regress_without_grad_returns_normal_tensors_and_keeps_autograd_through_frames(via_task, via_model):
    # regress under no_grad runs in inference mode internally; its outputs and the cached
    # frame-free parts must stay usable by autograd (frozen model, gradient w.r.t. frames)
    tp = copy.deepcopy(via_model).requires_grad_(False)
    X0, fr0 = via_task.demo(2)
    t = X0[:, :1]
    with torch.no_grad():
        mean0, cov0 = tp.regress(t, fr0, [0], [1, 2])
    assert not mean0.is_inference() and not cov0.is_inference()
    b = fr0.b.clone().requires_grad_(True)
    mean, _ = tp.regress(t, Frames(fr0.A, b, fr0.mask), [0], [1, 2])
    ((mean - mean0) ** 2).sum().add(mean.sum()).backward()  # the no-grad result used as a target
    assert b.grad is not None and bool(torch.isfinite(b.grad).all()) and float(b.grad.abs().sum()) > 0
    torch.testing.assert_close(mean.detach(), mean0)


def test_refine_reproduction_with_missing_frames(via_task, via_model):
    # frames per datapoint, the via frame unobserved (NaN poses) in two demonstrations
    assert bool(torch.isnan(via_task.frames.A).any())
    tp = copy.deepcopy(via_model)
    before = reproduction_errors(tp, via_task.X, lambda m: via_task.demo(m)[1], via_task.lengths)
    tp.refine_reproduction(via_task.X, via_task.frames, T_IN, X_OUT, lengths=via_task.lengths, steps=5)
    after = reproduction_errors(tp, via_task.X, lambda m: via_task.demo(m)[1], via_task.lengths)
    assert math.isfinite(tp.unexplained_variance_) and float(tp.refine_history_[-1]) > float(tp.refine_history_[0])
    assert float(after.mean()) < float(before.mean())
