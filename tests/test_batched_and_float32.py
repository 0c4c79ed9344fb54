"""Batched fits equal separate fits; float32 agrees with float64 for every mixture's fit and regress.

**Batches.** A mixture with ``batch_shape`` fits independent models in one call; each member
stops on its own and is frozen from then on (``torch_tpgmm.mixtures.em``), so every member
must equal the fit of its data alone: same ``n_iter_``, ``converged_``, history and
parameters (to 1e-10: the batched and the single fit run the same arithmetic on differently
shaped tensors, measured <= 1e-13), from the k-bins start and from seeded k-means++ and random
starts with restarts (an int ``random_state`` seeds every member's own generator; measured
largest absolute difference of the parameters 0 for full covariances and WrappedGMM, 1.8e-15 for
diagonal ones). The mixtures with a batch dimension are ``GMM`` (full and
diagonal covariances), ``WrappedGMM`` and ``TPGMM`` (a batch of skills, tested in
``tests/test_tpgmm_batch.py``), ``HMM``, ``PGMM`` and ``ParametricHMM`` (tested in
``tests/test_batched_baselines.py``); ``RiemannianGMM`` refuses to fit a batch (tested), and
``StyleHMM`` has no batch dimension.

**float32.** Each mixture is fitted in both precisions from the same data and the same
k-bins start for a fixed number of iterations (within the range where the float64 history
rises by far more than float32's rounding, so both return their last iterate), and the
float64 model's regression is compared with that of the same model cast to float32.
Tolerance ``helpers.float32_tolerance``: ``factor * eps32 * kappa``, float32's eps (1.2e-7)
times the problem's condition number ``kappa`` (the largest of the float64 fit's
covariances' and, for the models linear in whitened task-parameter features, the
features' amplification of a rounding of the frames, ``helpers.task_parameter_condition``),
with ``factor`` 100 for a fit (``FIT_FACTOR``) and 30 for a regression
(``REGRESS_FACTOR``). Measured ``max error / (eps32 kappa)`` (recorded as test properties):
fits 0.002-0.42 (HMM the largest), regressions 0.003-2.3 (PGMM 2.3, TP-GMM 1.4-1.8, others
<= 0.1).
"""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.datasets.synthetic import reaching_task

from helpers import (EPS32, blobs, condition_number, fit_gmm, fit_hmm, fit_phmm, fit_pgmm,
                     fit_riemannian_gmm, fit_style, fit_tpgmm, fit_wrapped, fixed_iterations, float32_tolerance,
                     history, make_demos_txy, parametric_hmm_data, quiet_max_iter, regress, rel_err,
                     rising_prefix, small_reaching_task, task_parameter_condition,
                     two_frame_demos, via_task_per_demo)

pytestmark = pytest.mark.usefixtures("single_thread")
F32, F64 = torch.float32, torch.float64
FIT_FACTOR = 1e2  # EM: up to 15 iterations, each adding a few eps32 kappa (see helpers.float32_tolerance)
REGRESS_FACTOR = 30.0  # one product / conditional from the same (rounded) parameters


# ====================================================================== batched == separate
def _phase_data(n, seed):
    g = torch.Generator().manual_seed(seed)
    phase = torch.rand(n, generator=g, dtype=F64) * 2 * torch.pi
    y = torch.sin(phase + seed) + 0.05 * torch.randn(n, generator=g, dtype=F64)
    return torch.stack([phase, y], -1)


BATCHED = {
    # name: (batched data (B, N, D) builder, fit of one member or a batch)
    "gmm-full": (lambda: torch.stack([blobs(120, D=2, K=3, seed=s) for s in range(6)]),
                 lambda X, **kw: fit_gmm(X, 3, covariance_type="full", **kw)),
    "gmm-diag": (lambda: torch.stack([blobs(120, D=3, K=3, seed=s) for s in range(6)]),
                 lambda X, **kw: fit_gmm(X, 3, covariance_type="diag", **kw)),
    "gmm-2x3": (lambda: torch.stack([blobs(90, D=2, K=2, seed=10 + s) for s in range(6)]).reshape(2, 3, 90, 2),
                lambda X, **kw: fit_gmm(X, 2, **kw)),
    "wrapped": (lambda: torch.stack([_phase_data(150, s) for s in range(4)]),
                lambda X, **kw: fit_wrapped(X, 3, [2 * np.pi, 0.0], **kw)),
}


def _check_batched_equals_separate(case, kw, mixed_stops):
    make_data, fit = BATCHED[case]
    Xb = make_data()
    bshape = Xb.shape[:-2]
    with quiet_max_iter():
        batched = fit(Xb, batch_shape=bshape, **kw)
    n_iter = batched.n_iter_.reshape(-1)
    assert batched.means.shape[:len(bshape)] == bshape
    if mixed_stops:
        assert len(set(n_iter.tolist())) > 1, "the case should mix members stopping at different iterations"
    flat = Xb.reshape(-1, *Xb.shape[-2:])
    H = batched.log_likelihood_history_.reshape(len(batched.log_likelihood_history_), -1)
    for i in range(flat.shape[0]):
        with quiet_max_iter():
            single = fit(flat[i], **kw)
        assert single.n_iter_ == int(n_iter[i]) and single.converged_ == bool(batched.converged_.reshape(-1)[i])
        for name in ("weights", "means", "covariances"):
            got = getattr(batched, name).reshape(-1, *getattr(single, name).shape)[i]
            torch.testing.assert_close(got, getattr(single, name), atol=1e-10, rtol=1e-10, msg=f"{case} {name} {i}")
        n = single.n_iter_ + 1
        torch.testing.assert_close(H[:n, i], single.log_likelihood_history_, atol=1e-10, rtol=0)


@pytest.mark.parametrize("case", list(BATCHED))
def test_batched_fit_equals_separate_fits(case):
    """Members converge at different iterations (tol 1e-7, max_iter 80); each equals its own fit."""
    _check_batched_equals_separate(case, dict(init="kbins", max_iter=80, tol=1e-7), mixed_stops=True)


@pytest.mark.parametrize("init, n_init", [("kmeans", 1), ("random", 2)])
@pytest.mark.parametrize("case", list(BATCHED))
def test_batched_random_starts_equal_separate_fits(case, init, n_init):
    """An int ``random_state`` seeds every member's own generator: with k-means++ or random
    responsibilities (and restarts) each member starts, and so ends, as the fit of its data alone
    with that ``random_state`` (fewer iterations: the start is what is tested)."""
    _check_batched_equals_separate(case, dict(init=init, n_init=n_init, random_state=3, max_iter=15, tol=1e-7),
                                   mixed_stops=False)


def test_riemannian_gmm_refuses_a_batched_fit():
    from torch_tpgmm.manifolds import Euclidean, RiemannianGMM

    with pytest.raises(ValueError, match="batch_shape"):
        RiemannianGMM(2, Euclidean(2), batch_shape=(3,), dtype=F64).fit(blobs(60))


# ====================================================================== float32 vs float64
def _frames_as(fr, dtype):
    return tg.Frames(fr.A.to(dtype), fr.b.to(dtype), fr.mask)


def _params(m, *names):
    return {k: getattr(m, k) for k in names}


def _gmm(dtype, n):
    X, L = make_demos_txy(3, 60)
    m = fit_gmm(X.to(dtype), 4, lengths=L, init="kbins", **fixed_iterations(n))

    def query(m, dtype):
        return dict(zip(("mean", "cov"), regress(m, torch.linspace(0, 1, 50, dtype=dtype)[:, None], [0], [1, 2])))
    return m, _params(m, "weights", "means", "covariances"), query, None


def _wrapped(dtype, n):
    X = _phase_data(200, 1).to(dtype)
    m = fit_wrapped(X, 3, [2 * np.pi, 0.0], init="kbins", **fixed_iterations(n))

    def query(m, dtype):
        return dict(zip(("mean", "cov"), regress(m, torch.linspace(0, 2 * np.pi, 40, dtype=dtype)[:, None], [0], [1])))
    return m, _params(m, "weights", "means", "covariances"), query, None


def _tpgmm(data, e_step):
    def run(dtype, n):
        X, fr, L = data()
        m = fit_tpgmm(X.to(dtype), _frames_as(fr, dtype), 3, lengths=L, e_step=e_step, init="kbins",
                      **fixed_iterations(n))
        q = fr[:40] if tuple(fr.batch_shape) == (X.shape[0],) else fr.repeat_interleave(L)[:40]

        def query(m, dtype):
            t, qd = X[:40, :1].to(dtype), _frames_as(q, dtype)
            mean, cov = regress(m, t, qd, [0], [1, 2])
            return dict(mean=mean, cov=cov, importance=m.frame_importance(t, qd, [0], [1, 2]))
        return m, _params(m, "weights", "means", "covariances"), query, None
    return run


def _hmm(dtype, n):
    X, L = make_demos_txy(3, 50)
    m = fit_hmm(X.to(dtype), 4, lengths=L, init="kbins", **fixed_iterations(n))

    def query(m, dtype):
        return dict(zip(("mean", "cov"), regress(m, X[:50, :1].to(dtype), [0], [1, 2])))
    return m, _params(m, "init_probs", "transitions", "means", "covariances"), query, None


def _pgmm(dtype, n):
    d = reaching_task(n_demos=4, n_steps=40, moving=True)
    m = fit_pgmm(d.X.to(dtype), _frames_as(d.frames, dtype), 4, lengths=d.lengths, init="kbins",
                 **fixed_iterations(n))
    out = dict(_params(m, "weights", "covariances"), centres=m.centres(_frames_as(d.frames, dtype)))

    def query(m, dtype):
        return dict(zip(("mean", "cov"), regress(m, d.X[:40, :1].to(dtype), _frames_as(d.frames[:40], dtype),
                                                  [0], [1, 2])))
    return m, out, query, d.frames


def _phmm(dtype, n):
    X, fr, L = parametric_hmm_data(dtype, M=6, T=40)
    m = fit_phmm(X, fr, 4, lengths=L, ridge=0.0, init="kbins", **fixed_iterations(n))
    out = dict(_params(m, "init_probs", "transitions", "covariances"), centres=m.centres(fr))

    def query(m, dtype):
        one = tg.Frames(fr.A[:40].to(dtype), fr.b[:40].to(dtype))
        return dict(zip(("mean", "cov"), regress(m, X[:40, :1].to(dtype), one, [0], [1])))
    return m, out, query, fr


def _style(dtype, n):
    X, fr, L, t = two_frame_demos(F64, M=4, T=30)  # drawn in float64 (the generator's draws depend on the dtype)
    Xd, frd = X.to(dtype), tg.Frames(fr.A.to(dtype), fr.b.to(dtype))
    m = fit_style(Xd, frd, 3, lengths=L, init="kbins", style_iter=3, n_style_dims=2, **fixed_iterations(n))
    out = _params(m, "init_probs", "transitions", "generic_means", "generic_covariances", "means", "covariances")

    def query(m, dtype):
        one = tg.Frames(fr.A[:30].to(dtype), fr.b[:30].to(dtype))
        return dict(zip(("mean", "cov"), regress(m, t[:, None].to(dtype), one, [0], [1, 2])))
    return m, out, query, fr


def _w_positive(q):
    """Quaternions (..., 4) with w >= 0 (q and -q are the same orientation)."""
    return q * torch.where(q[..., :1] < 0, -1.0, 1.0).to(q.dtype)


def _riemannian(dtype, n):
    from torch_tpgmm.manifolds import Euclidean, Product, Sphere3

    g = torch.Generator().manual_seed(0)
    S3 = Sphere3()
    q0 = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64)
    u = torch.tensor([0.5, -0.3, 0.8], dtype=F64)
    t = torch.linspace(0, 1, 150, dtype=F64)
    q = S3.exp(t[:, None] * u + 0.02 * torch.randn(150, 3, generator=g, dtype=F64), q0)
    X = torch.cat([t[:, None], q], -1).to(dtype)
    m = fit_riemannian_gmm(X, 3, Product(Euclidean(1), S3), init="kbins", **fixed_iterations(n))
    means = torch.cat([m.means[..., :1], _w_positive(m.means[..., 1:])], -1)

    def query(m, dtype):
        mean, cov = regress(m, torch.linspace(0.05, 0.95, 20, dtype=dtype)[:, None], [0], [1, 2, 3, 4])
        return dict(mean=_w_positive(mean), cov=cov)
    return m, dict(weights=m.weights, means=means, covariances=m.covariances), query, None


FLOAT32 = {
    # name: (run(dtype, n_iter) -> (model, fitted parameters, query(model, dtype) -> outputs, the frames of the
    # task-parameter features or None), iterations)
    "gmm": (_gmm, 15),
    "wrapped": (_wrapped, 10),
    "tpgmm-thesis": (_tpgmm(small_reaching_task, "thesis"), 10),
    "tpgmm-tensor": (_tpgmm(small_reaching_task, "tensor"), 10),
    "tpgmm-missing-frames": (_tpgmm(via_task_per_demo, "thesis"), 10),
    "tpgmm-missing-frames-tensor": (_tpgmm(via_task_per_demo, "tensor"), 10),
    "hmm": (_hmm, 10),
    "pgmm": (_pgmm, 10),
    "parametric-hmm": (_phmm, 6),
    "style-hmm": (_style, 8),
    "riemannian-gmm": (_riemannian, 10),
}


def _compare(out32, out64, tol, kappa, record_property, what):
    worst = 0.0
    for name, v64 in out64.items():
        v32 = out32[name]
        assert v32.dtype == F32, f"{what} {name}: {v32.dtype}"
        e = rel_err(v32, v64)
        worst = max(worst, e / (EPS32 * kappa))
        record_property(f"{what}_{name}_rel_err", f"{e:.1e}")
        assert e <= tol, f"{what} {name}: float32 vs float64 relative error {e:.3g} > {tol:.3g} (kappa {kappa:.3g})"
    record_property(f"{what}_max_err_over_eps32_kappa", f"{worst:.2g}")


@pytest.mark.parametrize("case", list(FLOAT32))
def test_float32_fit_and_regress_agree_with_float64(case, record_property):
    """The fit in float32 against float64 from the same data and start (``FIT_FACTOR`` eps32
    kappa), and the regression of the float64 model against the same model cast to float32
    (``REGRESS_FACTOR`` eps32 kappa: one conditional, no iteration)."""
    run, n_max = FLOAT32[case]
    with quiet_max_iter():
        m64, fit64, query, frames = run(F64, n_max)
    n = rising_prefix(history(m64), rel=1e-5)  # steps far above float32's rounding of the likelihood
    assert n >= 3, f"{case}: the float64 history should rise for a few iterations"
    with quiet_max_iter():
        if n < n_max:
            m64, fit64, query, frames = run(F64, n)
        m32, fit32, _, _ = run(F32, n)
    kappa = max(condition_number(getattr(m64, k)) for k in ("covariances", "generic_covariances") if hasattr(m64, k))
    if frames is not None:  # the models whose means are linear in whitened task-parameter features
        kappa = max(kappa, task_parameter_condition(frames))
    record_property("iterations", n)
    record_property("condition_number", f"{kappa:.1e}")
    tol_fit, tol_regress = float32_tolerance(kappa, FIT_FACTOR), float32_tolerance(kappa, REGRESS_FACTOR)
    h32, h64 = history(m32), history(m64)
    assert np.abs(h32 - h64).max() <= tol_fit * np.abs(h64).max()
    _compare(fit32, fit64, tol_fit, kappa, record_property, "fit")
    with torch.no_grad():
        out64 = query(m64, F64)
        out32 = query(copy.deepcopy(m64).to(F32), F32)
    _compare(out32, out64, tol_regress, kappa, record_property, "regress")
