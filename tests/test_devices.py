"""Every model, regression and rollout runs where its data are (issue 24, item 4).

Parametrised over ``helpers.DEVICES``: the CPU; the CPU with ``meta`` as the default device (any
tensor created in a hot path without ``device=`` lands on ``meta`` and fails at its first use with
the data: what would break on CUDA); CUDA when ``torch.cuda.is_available()`` (skipped on machines
without a GPU, as the ones this project runs on). Each test builds the data on the device, fits
(models are constructed with ``device=``), scores, regresses or rolls out, and checks that every
output is finite and on the data's device; on the CPU the fits are compared with the same fit of
the CPU data built outside the device context (equal: the device context changes nothing else).
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from helpers import DEVICES, blobs, make_demos_txy, on_device, skill_batch, two_frame_demos

pytestmark = [pytest.mark.usefixtures("single_thread"), pytest.mark.parametrize("name", DEVICES)]
F64 = torch.float64


def _on(dev, *tensors):
    for t in tensors:
        assert t.device.type == dev.type, (t.device, dev)
        if t.is_floating_point():
            assert bool(torch.isfinite(t).all())


def _frames(fr, dev):
    return tg.Frames(fr.A.to(dev), fr.b.to(dev), fr.mask.to(dev))


def _quiet():
    w = warnings.catch_warnings()
    w.__enter__()
    warnings.simplefilter("ignore", tg.ConvergenceWarning)
    return w


@pytest.mark.filterwarnings("ignore::torch_tpgmm.exceptions.ConvergenceWarning")   # 20 iterations on purpose
def test_gmm_fit_score_regress_sample(name):
    X0 = blobs(300, D=3, K=3)
    ref = tg.GMM(3, 3, max_iter=20, dtype=F64).fit(X0)
    with on_device(name) as dev, warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        X = X0.to(dev)
        m = tg.GMM(3, 3, max_iter=20, dtype=F64, device=dev).fit(X)
        s = m.score(X)
        mean, cov = m.regress(X[:7, :1], [0], [1, 2])
        smp = m.sample(5, random_state=0)
        _on(dev, m.means, mean, cov, smp)
        diag = tg.GMM(3, 3, covariance_type="diag", init="kmeans", random_state=0, max_iter=10, dtype=F64,
                      device=dev).fit(X)
        _on(dev, diag.means)
        batched = tg.GMM(2, 3, batch_shape=(2,), max_iter=10, dtype=F64, device=dev).fit(torch.stack([X, X + 1]))
        _on(dev, batched.means)
    torch.testing.assert_close(m.means.cpu(), ref.means, atol=1e-12, rtol=0)
    assert abs(s - ref.score(X0)) < 1e-12


def test_wrapped_gmm(name):
    g = torch.Generator().manual_seed(0)
    ph = torch.rand(200, generator=g, dtype=F64) * 2 * np.pi
    X0 = torch.stack([ph, torch.sin(ph) + 0.05 * torch.randn(200, generator=g, dtype=F64)], -1)
    with on_device(name) as dev, warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        m = tg.WrappedGMM(3, 2, [2 * np.pi, 0.0], max_iter=20, dtype=F64, device=dev).fit(X0.to(dev))
        mean, cov = m.regress(X0[:5, :1].to(dev), [0], [1])
        _on(dev, m.means, mean, cov, torch.tensor(m.score(X0.to(dev)), device=dev))


def test_tpgmm_fit_score_tpgmr_and_rollout(name):
    from torch_tpgmm.dynamics import SpringDamperSystem

    X0, fr0, L, t0 = two_frame_demos()
    with on_device(name) as dev, warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        X, fr = X0.to(dev), _frames(fr0, dev)
        for e_step in ("thesis", "tensor"):
            m = tg.TPGMM(3, 2, 3, e_step=e_step, max_iter=15, dtype=F64, device=dev).fit(X, fr, lengths=L)
            _on(dev, m.means, m.log_likelihood_history_)
        score = m.score(X, fr, lengths=L)
        q = fr[: L[0]]
        mean, cov = m.regress(t0.to(dev)[:, None], q, [0], [1, 2])
        imp = m.frame_importance(t0.to(dev)[:, None], q, [0], [1, 2])
        roll = SpringDamperSystem(m, kP=100.0).rollout(L[0], 0.01, q)
        _on(dev, mean, cov, imp, roll.x, roll.stiffness)
        assert np.isfinite(score)


def test_tpgmm_batch_of_skills(name):
    from torch_tpgmm.dynamics import SpringDamperSystem

    X0, fr0, L = skill_batch(3)
    with on_device(name) as dev, warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        X, fr = X0.to(dev), _frames(fr0, dev)
        m = tg.TPGMM(3, 2, 3, batch_shape=(3,), max_iter=15, dtype=F64, device=dev).fit(X, fr, lengths=L)
        t = torch.linspace(0, 1, L[0], dtype=F64, device=dev)[:, None]
        mean, cov = m.regress(t, fr[:, 0], [0], [1, 2])
        roll = SpringDamperSystem(m, kP=100.0, precision_range=(1.0, 1e3)).rollout(L[0], 0.01, fr[:, 0])
        _on(dev, m.means, m.n_iter_, mean, cov, roll.x, m.score(X, fr, lengths=L))


def test_hmm_and_pgmm(name):
    from torch_tpgmm.baselines import HMM, PGMM

    X0, L = make_demos_txy(3, 60)
    Xt, fr0, Lt, t0 = two_frame_demos()
    with on_device(name) as dev, warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        h = HMM(4, 3, max_iter=10, dtype=F64, device=dev).fit(X0.to(dev), lengths=L)
        mean, cov = h.regress(X0[:60, :1].to(dev), [0], [1, 2])
        Xs, S = h.sample(2, 10, random_state=0)
        _on(dev, h.means, mean, cov, Xs, S)
        fr = _frames(fr0, dev)
        p = PGMM(3, 2, 3, max_iter=10, dtype=F64, device=dev).fit(Xt.to(dev), fr, lengths=Lt)
        pm, pc = p.regress(t0.to(dev)[:, None], fr[: Lt[0]], [0], [1, 2])
        _on(dev, pm, pc)


def test_dmp_fit_and_rollout(name):
    t = torch.linspace(0, 1, 100, dtype=F64)
    y0 = torch.stack([torch.sin(3 * t), t ** 2], -1)
    with on_device(name) as dev, warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        for forcing in ("wls", "gmr1"):
            d = tg.DMP(2, 8, forcing=forcing, dtype=F64, device=dev).fit(y0.to(dev), dt=0.01)
            y, yd, ydd = d.rollout(100)
            _on(dev, y, yd, ydd)


def test_lqt(name):
    from torch_tpgmm.control import lqt

    T, d = 30, 2
    g = torch.Generator().manual_seed(0)
    mu0 = torch.randn(T, 2 * d, generator=g, dtype=F64)
    with on_device(name) as dev:
        mu = mu0.to(dev)
        Q = torch.eye(2 * d, dtype=F64, device=dev).expand(T, 2 * d, 2 * d) * 100
        x0 = torch.zeros(2 * d, dtype=F64, device=dev)
        for method in ("riccati", "batch"):
            x, u = lqt(mu, Q, x0, dt=0.05, r=1e-2, method=method)
            _on(dev, x, u)


def test_manifold_gmm(name):
    from torch_tpgmm.manifolds import RiemannianGMM, Sphere3

    S3 = Sphere3()
    g = torch.Generator().manual_seed(0)
    q0 = torch.tensor([1.0, 0, 0, 0], dtype=F64)
    X0 = S3.exp(0.3 * torch.randn(150, 3, generator=g, dtype=F64), q0)
    with on_device(name) as dev, warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        m = RiemannianGMM(2, S3, init="kmeans", random_state=0, max_iter=10, dtype=F64, device=dev).fit(X0.to(dev))
        smp = m.sample(4, random_state=0)
        _on(dev, m.means, smp, torch.tensor(m.score(X0.to(dev)), device=dev))
