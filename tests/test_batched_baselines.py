"""A batch of HMMs, PGMMs or parametric HMMs (``batch_shape``) fitted in one call equals the separate
fits; float32 agrees with float64; bad batched input is refused naming the argument.

**Batches.** ``HMM(K, D, batch_shape=b)``, ``PGMM(K, P, D, batch_shape=b)`` and
``ParametricHMM(K, P, D, batch_shape=b)`` fit independent models in one call of the EM driver, which stops each member on its own and freezes it from then on
(``torch_tpgmm.mixtures.em``), with an int ``random_state`` seeding every member's own generator. So
every member must equal the fit of its data alone: the same ``n_iter_``, ``converged_``, history
and parameters, to 1e-10 (the batched and the single fit run the same arithmetic on differently
shaped tensors). Measured (``max_relative_difference``, recorded as a test property): HMM and
ParametricHMM 0 (bit for bit) in every case; PGMM 3e-12 to 4e-13. The PGMM cases are well conditioned: from a k-means
start on moving frames a component that does not see every demonstration leaves a direction of the
task-parameter features determined by the ridge alone (normal matrix with condition number 5e8),
and there the rounding of a batched matrix product (1e-13) grows to 1e-6 in the history, as any
other rounding of the data would (not a batching error, so not tested at 1e-10).

**float32.** The batch fitted in float32 and in float64 from the same data and k-bins start for a
fixed number of iterations (all within the range where the float64 history rises): relative
difference within ``helpers.float32_tolerance(kappa, 100)`` (``100 eps32 kappa``, kappa the float64
fit's largest covariance condition number and, for PGMM and ParametricHMM, the features' amplification
``helpers.task_parameter_condition``), as ``tests/test_batched_and_float32.py`` for the single
models. Measured ``error / (eps32 kappa)`` is recorded as a test property.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import HMM, PGMM, ParametricHMM
from torch_tpgmm.datasets.synthetic import reaching_task

from helpers import (EPS32, condition_number, fixed_iterations, float32_tolerance, make_demos_txy,
                     parametric_hmm_data, quiet_max_iter, rel_err, rising_prefix, task_parameter_condition)

pytestmark = pytest.mark.usefixtures("single_thread")
F32, F64 = torch.float32, torch.float64
B = 4
HMM_PARAMS = ("init_probs", "transitions", "means", "covariances")


def _hmm_data(B=B, M=3, T=40):
    """X (B, M T, 3) of B members (seeds 0 .. B-1) and the lengths they share."""
    return torch.stack([make_demos_txy(M, T, seed=s)[0] for s in range(B)]), [T] * M


def _pgmm_data(B=B, per_point=True):
    """X (B, N, 3), frames (B, N, 2) (moving) or (B,) (each member's first step), lengths."""
    ds = [reaching_task(n_demos=4, n_steps=30, moving=True, random_state=s) for s in range(B)]
    A, b = torch.stack([d.frames.A for d in ds]), torch.stack([d.frames.b for d in ds])
    fr = tg.Frames(A, b) if per_point else tg.Frames(A[:, 0], b[:, 0])
    return torch.stack([d.X for d in ds]), fr, ds[0].lengths


def _phmm_data(B=3):
    """X (B, 6 x 40, 2), frames (B, N, 1) of ``helpers.parametric_hmm_data`` (seeds 1 .. B), lengths."""
    data = [parametric_hmm_data(F64, M=6, T=40, seed=s) for s in range(1, B + 1)]
    fr = tg.Frames(torch.stack([d[1].A for d in data]), torch.stack([d[1].b for d in data]))
    return torch.stack([d[0] for d in data]), fr, data[0][2]


def _member_frames(fr, i):
    return tg.Frames(fr.A[i], fr.b[i])


def _check_member(batch, single, i, names, worst):
    assert single.n_iter_ == int(batch.n_iter_.reshape(-1)[i])
    assert single.converged_ == bool(batch.converged_.reshape(-1)[i])
    for name in names:
        got = getattr(batch, name)
        got = got.reshape(-1, *got.shape[len(batch.batch_shape):])[i]
        worst = max(worst, rel_err(got, getattr(single, name)))
    H = batch.log_likelihood_history_.reshape(len(batch.log_likelihood_history_), -1)
    n = single.n_iter_ + 1
    torch.testing.assert_close(H[:n, i], single.log_likelihood_history_, atol=1e-10, rtol=0)
    return worst


HMM_CASES = {
    # name: (X builder -> (X (*b, ...), lengths), hyperparameters)
    "kbins-rows": (_hmm_data, dict()),
    "kbins-equal-length-sequences": (lambda: (_hmm_data()[0].reshape(B, 3, 40, 3), None), dict(max_jump=2)),
    "kmeans-seeded-ergodic": (_hmm_data, dict(init="kmeans", random_state=3, topology="ergodic")),
    "random-n_init-2x2": (lambda: (_hmm_data()[0].reshape(2, 2, 120, 3), [40] * 3),
                          dict(init="random", random_state=5, n_init=2)),
}


@pytest.mark.parametrize("case", list(HMM_CASES))
def test_batched_hmm_equals_separate_fits(case, record_property):
    make, options = HMM_CASES[case]
    X, lengths = make()
    bshape = X.shape[:2] if case.endswith("2x2") else X.shape[:1]
    kw = dict(max_iter=40, tol=1e-5, dtype=F64, **options)
    with quiet_max_iter():
        batch = HMM(4, 3, batch_shape=bshape, **kw).fit(X, lengths=lengths)
    assert batch.means.shape == (*bshape, 4, 3) and batch.transitions.shape == (*bshape, 4, 4)
    assert len(set(batch.n_iter_.reshape(-1).tolist())) > 1, "the case should mix members stopping at different iterations"
    flat = X.reshape(-1, *X.shape[len(bshape):])
    record_property("n_iter", batch.n_iter_.reshape(-1).tolist())
    worst = 0.0
    for i in range(flat.shape[0]):
        with quiet_max_iter():
            single = HMM(4, 3, **kw).fit(flat[i], lengths=lengths)
        worst = _check_member(batch, single, i, HMM_PARAMS, worst)
    record_property("max_relative_difference", worst)
    assert worst < 1e-10
    # the batched inference methods equal the members'
    ll = batch.log_likelihood(X, lengths=lengths).reshape(flat.shape[0], -1)
    gamma = batch.predict_proba(X, lengths=lengths).reshape(flat.shape[0], -1, 4)
    score = batch.score(X, lengths=lengths).reshape(-1)
    for i in (0, flat.shape[0] - 1):
        one = HMM.from_parameters(*(getattr(batch, n).reshape(-1, *getattr(batch, n).shape[len(bshape):])[i]
                                    for n in HMM_PARAMS), topology=batch.topology)
        torch.testing.assert_close(ll[i], one.log_likelihood(flat[i], lengths=lengths), atol=1e-10, rtol=0)
        torch.testing.assert_close(gamma[i], one.predict_proba(flat[i], lengths=lengths).reshape(-1, 4),
                                   atol=1e-10, rtol=0)
        assert abs(float(score[i]) - one.score(flat[i], lengths=lengths)) < 1e-10


PGMM_CASES = {
    # name: (data builder, hyperparameters)
    "kbins-moving-frames": (_pgmm_data, dict()),
    "kbins-exact-em": (_pgmm_data, dict(ridge=0.0)),
    "kmeans-seeded-fixed-frames": (lambda: _pgmm_data(per_point=False), dict(init="kmeans", random_state=3)),
    "random-n_init-fixed-frames": (lambda: _pgmm_data(per_point=False), dict(init="random", random_state=2, n_init=2)),
}


@pytest.mark.parametrize("case", list(PGMM_CASES))
def test_batched_pgmm_equals_separate_fits(case, record_property):
    make, options = PGMM_CASES[case]
    X, fr, L = make()
    kw = dict(max_iter=60, tol=1e-7, dtype=F64, **options)
    with quiet_max_iter():
        batch = PGMM(3, 2, 3, batch_shape=(B,), **kw).fit(X, fr, lengths=L)
    assert batch.coefficients.shape[:3] == (B, 3, 3) and batch.n_iter_.shape == (B,)
    assert len(set(batch.n_iter_.tolist())) > 1, "the case should mix members stopping at different iterations"
    centres = batch.centres(fr)
    log_prob = batch.log_prob(X, fr)
    worst = 0.0
    for i in range(B):
        fi = _member_frames(fr, i)
        with quiet_max_iter():
            single = PGMM(3, 2, 3, **kw).fit(X[i], fi, lengths=L)
        worst = _check_member(batch, single, i, ("weights", "covariances"), worst)
        worst = max(worst, rel_err(centres[i], single.centres(fi)),
                    rel_err(batch.raw_coefficients()[i], single.raw_coefficients()),
                    rel_err(log_prob[i], single.log_prob(X[i], fi)))
        assert abs(float(batch.score(X, fr)[i]) - single.score(X[i], fi)) < 1e-10
    record_property("max_relative_difference", worst)
    assert worst < 1e-10


PHMM_CASES = {
    "kbins-left-right": dict(),
    "kmeans-seeded-independent": dict(init="kmeans", random_state=3, transition_model="independent"),
    "random-n_init-ergodic": dict(init="random", random_state=1, n_init=2, topology="ergodic"),
}


@pytest.mark.parametrize("case", list(PHMM_CASES))
def test_batched_parametric_hmm_equals_separate_fits(case, record_property):
    X, fr, L = _phmm_data()
    kw = dict(max_iter=60, tol=1e-7, dtype=F64, **PHMM_CASES[case])
    with quiet_max_iter():
        batch = ParametricHMM(4, 1, 2, batch_shape=(3,), **kw).fit(X, fr, lengths=L)
    assert batch.transitions.shape == (3, 4, 4) and batch.n_iter_.shape == (3,)
    assert len(set(batch.n_iter_.tolist())) > 1, "the case should mix members stopping at different iterations"
    centres, ll = batch.centres(fr), batch.log_likelihood(X, fr, lengths=L)
    worst = 0.0
    for i in range(3):
        fi = _member_frames(fr, i)
        with quiet_max_iter():
            single = ParametricHMM(4, 1, 2, **kw).fit(X[i], fi, lengths=L)
        worst = _check_member(batch, single, i, ("weights", "init_probs", "transitions", "covariances"), worst)
        worst = max(worst, rel_err(centres[i], single.centres(fi)),
                    rel_err(ll[i], single.log_likelihood(X[i], fi, lengths=L)))
    record_property("max_relative_difference", worst)
    assert worst < 1e-10


# ====================================================================== float32 vs float64
def _hmm_fit(dtype, n):
    X, L = _hmm_data()
    m = HMM(4, 3, batch_shape=(B,), dtype=dtype, **fixed_iterations(n)).fit(X.to(dtype), lengths=L)
    return m, {k: getattr(m, k) for k in HMM_PARAMS}, None


def _pgmm_fit(dtype, n):
    X, fr, L = _pgmm_data()
    frd = tg.Frames(fr.A.to(dtype), fr.b.to(dtype))
    m = PGMM(3, 2, 3, batch_shape=(B,), dtype=dtype, **fixed_iterations(n)).fit(X.to(dtype), frd, lengths=L)
    return m, dict(weights=m.weights, covariances=m.covariances, centres=m.centres(frd)), fr


def _phmm_fit(dtype, n):
    X, fr, L = _phmm_data()
    frd = tg.Frames(fr.A.to(dtype), fr.b.to(dtype))
    m = ParametricHMM(4, 1, 2, batch_shape=(3,), ridge=0.0, dtype=dtype, **fixed_iterations(n)).fit(
        X.to(dtype), frd, lengths=L)
    return m, dict(init_probs=m.init_probs, transitions=m.transitions, covariances=m.covariances,
                   centres=m.centres(frd)), fr


@pytest.mark.parametrize("run", [_hmm_fit, _pgmm_fit, _phmm_fit], ids=["hmm", "pgmm", "parametric-hmm"])
def test_batched_float32_fit_agrees_with_float64(run, record_property):
    n_max = 10
    with quiet_max_iter():
        m64, _, _ = run(F64, n_max)
        H = m64.log_likelihood_history_.numpy()
        n = min(rising_prefix(H[:, i], rel=1e-5) for i in range(H.shape[1]))  # steps far above float32's rounding
        assert n >= 3, "the float64 histories should rise for a few iterations"
        m64, fit64, frames = run(F64, n)
        m32, fit32, _ = run(F32, n)
    kappa = condition_number(m64.covariances)
    if frames is not None:
        kappa = max(kappa, max(task_parameter_condition(_member_frames(frames, i)) for i in range(len(frames.A))))
    tol = float32_tolerance(kappa, 1e2)
    record_property("iterations", n)
    record_property("condition_number", f"{kappa:.1e}")
    h32, h64 = m32.log_likelihood_history_.double().numpy(), m64.log_likelihood_history_.numpy()
    assert np.abs(h32 - h64).max() <= tol * np.abs(h64).max()
    worst = 0.0
    for name, v64 in fit64.items():
        assert fit32[name].dtype == F32
        e = rel_err(fit32[name], v64)
        worst = max(worst, e / (EPS32 * kappa))
        assert e <= tol, f"{name}: float32 vs float64 relative error {e:.3g} > {tol:.3g} (kappa {kappa:.3g})"
    record_property("max_err_over_eps32_kappa", f"{worst:.2g}")


# ====================================================================== bad input
def test_batched_hmm_refuses_bad_input():
    X, L = _hmm_data()
    for bad in ("3", (0,), (2.5,)):
        with pytest.raises(ValueError, match="batch_shape"):
            HMM(4, 3, batch_shape=bad)
    m = HMM(4, 3, batch_shape=(B,), dtype=F64, max_iter=2)
    for Xbad in (X[:3], X[0], X[..., :2]):
        with pytest.raises(ValueError, match="^X"):
            m.fit(Xbad, lengths=L)
    with pytest.raises(ValueError, match="lengths"):
        m.fit(X, lengths=[50, 50])
    with pytest.raises(ValueError, match="distributed"):
        m.fit(X, lengths=L, distributed=True)
    with quiet_max_iter():
        m.fit(X, lengths=L)
    for call in (lambda: m.regress(X[0, :40, :1], [0], [1, 2]), lambda: m.sample(2, 10),
                 lambda: m.forward_weights(X[0, :40, :1], [0])):
        with pytest.raises(ValueError, match="batch_shape"):
            call()
    with pytest.raises(ValueError, match="^X"):
        m.score(X[:2], lengths=L)


def test_batched_pgmm_refuses_bad_input():
    X, fr, L = _pgmm_data()
    with pytest.raises(ValueError, match="batch_shape"):
        PGMM(3, 2, 3, batch_shape=[-1])
    m = PGMM(3, 2, 3, batch_shape=(B,), dtype=F64, max_iter=2)
    with pytest.raises(ValueError, match="^X"):
        m.fit(X[:2], fr, lengths=L)
    for bad in (_member_frames(fr, 0), tg.Frames(fr.A[:2], fr.b[:2]), tg.Frames(fr.A[:, :5], fr.b[:, :5])):
        with pytest.raises(ValueError, match="^frames"):
            m.fit(X, bad, lengths=L)
    with pytest.raises(ValueError, match="lengths"):
        m.fit(X, fr, lengths=[7])
    with quiet_max_iter():
        m.fit(X, fr, lengths=L)
    with pytest.raises(ValueError, match="batch_shape"):
        m.regress(X[0, :30, :1], _member_frames(fr, 0)[:30], [0], [1, 2])
    with pytest.raises(ValueError, match="^frames"):
        m.centres(_member_frames(fr, 0))


def test_batched_parametric_hmm_refuses_bad_input():
    X, fr, L = _phmm_data()
    m = ParametricHMM(4, 1, 2, batch_shape=(3,), dtype=F64, max_iter=2)
    with pytest.raises(ValueError, match="^X"):
        m.fit(X[0], fr, lengths=L)
    with pytest.raises(ValueError, match="^frames"):
        m.fit(X, _member_frames(fr, 0), lengths=L)
    with quiet_max_iter():
        m.fit(X, fr, lengths=L)
    with pytest.raises(ValueError, match="batch_shape"):
        m.regress(X[0, :40, :1], _member_frames(fr, 0)[:40], [0], [1])
    with pytest.raises(ValueError, match="batch_shape"):
        m.estimate_task_parameters(X[0], lengths=L)


@pytest.mark.parametrize("cls", ["hmm", "pgmm", "parametric-hmm"])
def test_batched_model_state_round_trip(cls):
    """A batched model's state_dict loads into a fresh model of the same batch_shape (same outputs)."""
    with quiet_max_iter():
        if cls == "hmm":
            X, L = _hmm_data()
            m = HMM(4, 3, batch_shape=(B,), dtype=F64, max_iter=3).fit(X, lengths=L)
            fresh = HMM(4, 3, batch_shape=(B,), dtype=F64)
            out = lambda model: model.log_likelihood(X, lengths=L)  # noqa: E731
        elif cls == "pgmm":
            X, fr, L = _pgmm_data()
            m = PGMM(3, 2, 3, batch_shape=(B,), dtype=F64, max_iter=3).fit(X, fr, lengths=L)
            fresh = PGMM(3, 2, 3, batch_shape=(B,), dtype=F64)
            out = lambda model: model.log_prob(X, fr)  # noqa: E731
        else:
            X, fr, L = _phmm_data()
            m = ParametricHMM(4, 1, 2, batch_shape=(3,), dtype=F64, max_iter=3).fit(X, fr, lengths=L)
            fresh = ParametricHMM(4, 1, 2, batch_shape=(3,), dtype=F64)
            out = lambda model: model.log_likelihood(X, fr, lengths=L)  # noqa: E731
    fresh.load_state_dict(m.state_dict())
    assert torch.equal(out(fresh), out(m))
