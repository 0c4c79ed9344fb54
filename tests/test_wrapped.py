"""Wrapped GMM / wrapped GMR (thesis 5.3.2, (5.12)-(5.13))."""
from __future__ import annotations

import math

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.mixtures.wrapped import WrappedGMM, lattice
from helpers import at_max_iter
DT64 = torch.float64
TWO_PI = 2 * math.pi


pytestmark = pytest.mark.usefixtures("single_thread")


def straddling_data(n=300, seed=0):
    """Cluster A centred on phi = 0 (half of it just below 2 pi), cluster B at phi = pi."""
    g = torch.Generator().manual_seed(seed)
    a = torch.remainder(0.3 * torch.randn(n, generator=g, dtype=DT64), TWO_PI)
    b = math.pi + 0.3 * torch.randn(n, generator=g, dtype=DT64)
    fa = 1.0 + 0.2 * torch.randn(n, generator=g, dtype=DT64)
    fb = -1.0 + 0.2 * torch.randn(n, generator=g, dtype=DT64)
    X = torch.stack([torch.cat([a, b]), torch.cat([fa, fb])], -1)
    is_a = torch.arange(2 * n) < n
    return X, is_a


def test_lattice_5_12():
    v = lattice(torch.tensor([TWO_PI, 0.0, 0.0], dtype=DT64), [1, 0, 0])
    assert v.shape == (3, 3)
    assert sorted(v[:, 0].tolist()) == pytest.approx([-TWO_PI, 0.0, TWO_PI])
    assert bool((v[:, 1:] == 0).all())
    v2 = lattice(torch.tensor([1.0, 2.0], dtype=DT64), [2, 1])
    assert v2.shape == (15, 2)  # (1 + 2*2) * (1 + 2*1)
    assert bool((v2[0] == 0).all())
    w = WrappedGMM(2, 3, periods=[TWO_PI, 0.0, 0.0], n_offsets=[1, 5, 5])
    assert w.n_offsets == [1, 0, 0] and w.n_lattice == 3


def test_wrapped_em_keeps_straddling_cluster_whole():
    X, is_a = straddling_data()
    w = WrappedGMM(2, 2, periods=[TWO_PI, 0.0], n_offsets=1).fit(X, init="kmeans", seed=0)
    labels = w.predict_proba(X).argmax(-1)
    la = labels[is_a]
    assert bool((la == la[0]).all())  # one component holds all of cluster A
    k = int(la[0])
    circ = math.atan2(math.sin(float(w.means[k, 0])), math.cos(float(w.means[k, 0])))
    assert abs(circ) < 0.05 and abs(float(w.covariances[k, 0, 0]) ** 0.5 - 0.3) < 0.05
    h = w.log_likelihood_history_
    assert bool((h[1:] - h[:-1] >= -1e-10).all())  # exact EM: monotone
    # a plain GMM on the same data and start splits cluster A across the boundary
    p = tg.GMM(2, 2).fit(X, init="kmeans", seed=0)
    lp = p.predict_proba(X).argmax(-1)[is_a]
    left = X[is_a, 0] < math.pi
    split = len(set(lp[left].tolist()) | set(lp[~left].tolist())) > 1 or float(p.covariances[lp[0], 0, 0]) ** 0.5 > 0.6
    assert split
    assert float(w.score(X)) > float(p.score(X))


def test_wrapped_em_monotone_and_wraps_means():
    X, _ = straddling_data(200, seed=3)
    for cov in ("full", "diag"):
        w = WrappedGMM(3, 2, periods=[TWO_PI, 0.0]).fit(X, init="kbins", covariance_type=cov, max_iter=60)
        h = w.log_likelihood_history_
        assert bool((h[1:] - h[:-1] >= -1e-10).all())
        assert bool(((w.means[:, 0] >= 0) & (w.means[:, 0] < TWO_PI)).all())
        if cov == "diag":
            off = w.covariances - torch.diag_embed(w.covariances.diagonal(dim1=-2, dim2=-1))
            assert float(off.abs().max()) < 1e-12


def test_no_periodic_dimension_is_plain_gmm():
    X, _ = straddling_data(150)
    with at_max_iter():
        w = WrappedGMM(3, 2, periods=[0.0, 0.0]).fit(X, init="kbins", max_iter=30, tol=0)
    with at_max_iter():
        p = tg.GMM(3, 2).fit(X, init="kbins", max_iter=30, tol=0)
    torch.testing.assert_close(w.means, p.means, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(w.covariances, p.covariances, atol=1e-9, rtol=1e-9)
    q = torch.linspace(-1, 7, 50, dtype=DT64)[:, None]
    torch.testing.assert_close(w.regress(q, [0], [1])[0], p.regress(q, [0], [1])[0], atol=1e-9, rtol=1e-9)


def test_wrapped_density_normalised_on_the_circle():
    X, _ = straddling_data(200)
    w = WrappedGMM(2, 2, periods=[TWO_PI, 0.0], n_offsets=2).fit(X, init="kmeans", seed=1)
    phi = torch.linspace(0, TWO_PI, 401, dtype=DT64)[:-1]
    f = torch.linspace(-4, 4, 401, dtype=DT64)
    P, Fv = torch.meshgrid(phi, f, indexing="ij")
    dens = w.log_prob(torch.stack([P.reshape(-1), Fv.reshape(-1)], -1)).exp()
    mass = float(dens.sum()) * (TWO_PI / 400) * (8 / 400)
    assert abs(mass - 1.0) < 1e-3


def test_wgmr_continuous_and_periodic():
    X, _ = straddling_data(300)
    w = WrappedGMM(2, 2, periods=[TWO_PI, 0.0]).fit(X, init="kmeans", seed=0)
    eps = 1e-8
    q = torch.tensor([[eps], [TWO_PI - eps], [0.4], [0.4 + 3 * TWO_PI], [0.4 - TWO_PI]], dtype=DT64)
    mean, cov = w.regress(q, [0], [1])
    assert abs(float(mean[0, 0] - mean[1, 0])) < 1e-6
    torch.testing.assert_close(mean[2], mean[3])
    torch.testing.assert_close(mean[2], mean[4])
    assert bool((cov > 0).all())
    assert abs(float(mean[0, 0]) - 1.0) < 0.1  # cluster A's force at the boundary
    plain = tg.GMM.from_parameters(w.weights, w.means, w.covariances)
    pm = plain.regress(q[:2], [0], [1])[0]
    assert abs(float(pm[0, 0] - pm[1, 0])) > 1e-3  # plain GMR is not continuous there


def test_wgmr_batched_and_gradcheck():
    X, _ = straddling_data(100)
    w = WrappedGMM(2, 2, periods=[TWO_PI, 0.0]).fit(X, init="kmeans", seed=0)
    q = torch.rand(7, 1, dtype=DT64) * TWO_PI
    m1 = w.regress(q, [0], [1])[0]
    wb = WrappedGMM(2, 2, periods=[TWO_PI, 0.0], batch_shape=(3,), dtype=DT64)
    wb.set_parameters(w.log_weights.expand(3, 2), w.means.expand(3, 2, 2), w.scale_tril.expand(3, 2, 2, 2))
    mb = wb.regress(q.expand(3, 7, 1), [0], [1])[0]
    for i in range(3):
        torch.testing.assert_close(mb[i], m1)
    def fn(means, raw, x):
        return _wgmr(w, means, raw, x)

    args = (w.means.detach().clone().requires_grad_(), w.raw_scale_tril.detach().clone().requires_grad_(),
            q.clone().requires_grad_())
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-6, rtol=1e-4)


def _wgmr(w, means, raw, x):
    from torch.func import functional_call

    class _R(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, x):
            return self.m.regress(x, [0], [1])

    out = functional_call(_R(w), {"m.means": means, "m.raw_scale_tril": raw}, (x,))
    return out[0], out[1]


def test_batched_wrapped_em():
    X, _ = straddling_data(120)
    Xb = torch.stack([X, X.flip(0)])
    with at_max_iter():
        wb = WrappedGMM(2, 2, periods=[TWO_PI, 0.0], batch_shape=(2,)).fit(Xb, init="kbins", max_iter=40)
    assert wb.means.shape == (2, 2, 2)
    assert bool(torch.isfinite(wb.score(Xb)).all())


def test_bad_input():
    with pytest.raises(ValueError, match="periods"):
        WrappedGMM(2, 2, periods=[TWO_PI])
    with pytest.raises(ValueError, match="periods"):
        WrappedGMM(2, 2, periods=[-1.0, 0.0])
    with pytest.raises(ValueError, match="n_offsets"):
        WrappedGMM(2, 2, periods=[TWO_PI, 0.0], n_offsets=[1])
    w = WrappedGMM(2, 2, periods=[TWO_PI, 0.0])
    X, _ = straddling_data(20)
    bad = X.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="X"):
        w.fit(bad)
    with pytest.raises(ValueError, match="X"):
        w.fit(X[:, :1])
    w.fit(X, init="kmeans", seed=0)
    with pytest.raises(ValueError, match="x_in"):
        w.regress(torch.tensor([[float("nan")]], dtype=DT64), [0], [1])
