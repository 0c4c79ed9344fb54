"""Gaussian mixture regression (2.29)-(2.31): torch_tpgmm.mixtures.gmr and GMM.regress."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck
from torch.func import functional_call

from torch_tpgmm.core import gaussian as G
from torch_tpgmm.mixtures.gmm import GMM
from torch_tpgmm.mixtures.gmr import conditional_mixture, regress
from helpers import at_max_iter, make_demos_txy
pytestmark = pytest.mark.usefixtures("single_thread")


def random_mixture(K=5, D=4, seed=0, spread=2.0):
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.2, 1.0, K)
    w /= w.sum()
    mu = spread * rng.standard_normal((K, D))
    A = rng.standard_normal((K, D, D))
    cov = A @ A.transpose(0, 2, 1) / D + 0.2 * np.eye(D)
    return w, mu, cov


def t(*a):
    return tuple(torch.from_numpy(np.asarray(x)) for x in a)


def complement(i, D):
    return [d for d in range(D) if d not in i]


def numpy_gmr(w, mu, cov, X, inputs, outputs):
    """Independent reference: GMR (2.29)-(2.31) written out per query and component in numpy,
    with explicit inverses and determinants (test only), moment-matched covariance."""
    i, o = np.array(inputs), np.array(outputs)
    means, covs = [], []
    for x in np.atleast_2d(X):
        dens, m_k, c_k = [], [], []
        for k in range(len(w)):
            S_ii = cov[k][np.ix_(i, i)]
            d = x - mu[k, i]
            inv = np.linalg.inv(S_ii)
            dens.append(w[k] * np.exp(-0.5 * d @ inv @ d) / np.sqrt(np.linalg.det(2 * np.pi * S_ii)))
            gain = cov[k][np.ix_(o, i)] @ inv
            m_k.append(mu[k, o] + gain @ d)
            c_k.append(cov[k][np.ix_(o, o)] - gain @ cov[k][np.ix_(i, o)])
        h = np.array(dens) / np.sum(dens)
        m = np.einsum("k,kd->d", h, np.array(m_k))
        c = np.einsum("k,kij->ij", h, np.array(c_k) + np.einsum("ki,kj->kij", m_k, m_k)) - np.outer(m, m)
        means.append(m)
        covs.append(c)
    return np.array(means), np.array(covs)


# ---------------------------------------------------------------- against the gmr package
@pytest.mark.parametrize("K,D,inputs", [(5, 4, [0]), (3, 3, [1]), (6, 5, [0, 3]), (10, 3, [0]), (4, 4, [3, 1])])
def test_mean_equals_gmr_predict(K, D, inputs):
    gmr = pytest.importorskip("gmr")
    w, mu, cov = random_mixture(K, D, seed=K + D)
    rng = np.random.default_rng(1)
    X = 1.5 * rng.standard_normal((200, len(inputs)))
    ref = gmr.GMM(n_components=K, priors=w, means=mu, covariances=cov).predict(np.array(inputs), X)
    outputs = complement(inputs, D)
    mean, cov_out = regress(*t(w, mu, cov), torch.from_numpy(X), inputs, outputs)
    assert mean.shape == (200, D - len(inputs)) and cov_out.shape == (200, D - len(inputs), D - len(inputs))
    np.testing.assert_allclose(mean.numpy(), ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("K,D,inputs", [(5, 4, [0]), (6, 5, [0, 3]), (10, 3, [0])])
def test_conditional_mixture_and_covariance_equal_gmr_condition(K, D, inputs):
    """gmr's ``predict`` gives only the mean; its ``condition(indices, x)`` returns the conditional
    mixture (weights h_i, conditional means and covariances) and ``.to_mvn()`` collapses it by
    moment matching (law of total covariance), which is our default ``covariance``."""
    gmr = pytest.importorskip("gmr")
    w, mu, cov = random_mixture(K, D, seed=3 * K + D)
    model = gmr.GMM(n_components=K, priors=w, means=mu, covariances=cov)
    rng = np.random.default_rng(2)
    X = 1.5 * rng.standard_normal((15, len(inputs)))
    outputs = complement(inputs, D)
    mean, covar, h = regress(*t(w, mu, cov), torch.from_numpy(X), inputs, outputs, return_weights=True)
    mean_w, cov_w = regress(*t(w, mu, cov), torch.from_numpy(X), inputs, outputs, covariance="weighted")
    mean_w2, cov_w2 = regress(*t(w, mu, cov), torch.from_numpy(X), inputs, outputs, covariance="weighted_squared")
    cm = conditional_mixture(*t(w, mu, cov), inputs, outputs)
    for q in range(len(X)):
        cond = model.condition(np.array(inputs), X[q])
        np.testing.assert_allclose(h[q].numpy(), cond.priors, rtol=1e-9, atol=1e-12)
        mvn = cond.to_mvn()
        np.testing.assert_allclose(mean[q].numpy(), mvn.mean, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(covar[q].numpy(), mvn.covariance, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(cm.covariance.numpy(), cond.covariances, rtol=1e-9, atol=1e-10)
        # the thesis's alternative covariances from the same conditional mixture
        np.testing.assert_allclose(
            cov_w[q].numpy(), np.einsum("k,kij->ij", cond.priors, cond.covariances), rtol=1e-9, atol=1e-10
        )
        np.testing.assert_allclose(
            cov_w2[q].numpy(), np.einsum("k,kij->ij", cond.priors ** 2, cond.covariances), rtol=1e-9, atol=1e-10
        )
    torch.testing.assert_close(mean_w, mean)
    torch.testing.assert_close(mean_w2, mean)


def test_gmm_regress_equals_gmr_on_fitted_model():
    gmr = pytest.importorskip("gmr")
    X, lengths = make_demos_txy()
    with at_max_iter():
        gmm = GMM(8, 3, dtype=torch.float64, max_iter=50).fit(X, lengths=lengths)
    w, mu, cov = (p.detach().numpy() for p in (gmm.weights, gmm.means, gmm.covariances))
    tq = torch.linspace(0, 1, 100, dtype=torch.float64)[:, None]
    with torch.no_grad():
        mean, covar = gmm.regress(tq, [0], [1, 2])
        mean_f, cov_f = regress(gmm.weights, gmm.means, gmm.covariances, tq, [0], [1, 2])
    ref_model = gmr.GMM(n_components=8, priors=w, means=mu, covariances=cov)
    ref = ref_model.predict(np.array([0]), tq.numpy())
    np.testing.assert_allclose(mean.numpy(), ref, rtol=1e-9, atol=1e-9)
    # the covariance against gmr's conditional mixture collapsed by moment matching
    ref_cov = np.stack([ref_model.condition(np.array([0]), q).to_mvn().covariance for q in tq.numpy()])
    np.testing.assert_allclose(covar.numpy(), ref_cov, rtol=1e-9, atol=1e-12)
    # the method and the function agree (they share the kernel: this is only a wiring check)
    torch.testing.assert_close(mean, mean_f, atol=1e-12, rtol=0)
    torch.testing.assert_close(covar, cov_f, atol=1e-12, rtol=0)
    # reproduction follows the demonstrations
    assert (mean - X.reshape(5, 200, 3)[:, ::2, 1:].mean(0)).abs().max() < 0.2


# ---------------------------------------------------------------- K = 1 is the Gaussian conditional
@pytest.mark.parametrize("inputs,outputs", [([0], [1, 2, 3]), ([2, 0], [1, 3]), ([3], [1])])
def test_single_component_is_closed_form_conditional(inputs, outputs):
    w, mu, cov = random_mixture(1, 4, seed=7)
    rng = np.random.default_rng(3)
    X = rng.standard_normal((30, len(inputs)))
    mean, covar = regress(*t(w, mu, cov), torch.from_numpy(X), inputs, outputs)
    m_ref, c_ref = G.condition(torch.from_numpy(mu[0]), torch.from_numpy(cov[0]), torch.from_numpy(X), inputs, outputs)
    torch.testing.assert_close(mean, m_ref, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(covar, c_ref.expand_as(covar), atol=1e-12, rtol=1e-12)
    # and the textbook formula with an explicit inverse (test only)
    S = cov[0]
    Kg = S[np.ix_(outputs, inputs)] @ np.linalg.inv(S[np.ix_(inputs, inputs)])
    np.testing.assert_allclose(mean.numpy(), mu[0, outputs] + (X - mu[0, inputs]) @ Kg.T, atol=1e-12)
    np.testing.assert_allclose(
        covar[0].numpy(), S[np.ix_(outputs, outputs)] - Kg @ S[np.ix_(inputs, outputs)], atol=1e-12
    )


# ---------------------------------------------------------------- batching and broadcasting
def test_batched_models_and_queries_broadcast():
    B, K, D, T = 4, 3, 3, 7
    mix = [random_mixture(K, D, seed=s) for s in range(B)]
    w, mu, cov = (torch.from_numpy(np.stack(z)) for z in zip(*mix))
    x = torch.linspace(-2, 2, T, dtype=torch.float64)[:, None]
    # one query set shared by every model: *B = (B, 1) against *Q = (T,)
    mean, covar = regress(w[:, None], mu[:, None], cov[:, None], x, [0], [1, 2])
    assert mean.shape == (B, T, 2) and covar.shape == (B, T, 2, 2)
    # a time-varying model (TP-GMM style): *B = (T,), x_in (T, 1)
    wt, mut, covt = w[:1].expand(T, K), mu[:1].expand(T, K, D), cov[:1].expand(T, K, D, D)
    mean_t, cov_t = regress(wt, mut, covt, x, [0], [1, 2])
    # every batch member against the independent numpy reference
    for b in range(B):
        m_ref, c_ref = numpy_gmr(*mix[b], x.numpy(), [0], [1, 2])
        np.testing.assert_allclose(mean[b].numpy(), m_ref, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(covar[b].numpy(), c_ref, rtol=1e-10, atol=1e-12)
    m_ref, c_ref = numpy_gmr(*mix[0], x.numpy(), [0], [1, 2])
    np.testing.assert_allclose(mean_t.numpy(), m_ref, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(cov_t.numpy(), c_ref, rtol=1e-10, atol=1e-12)


def test_output_order_and_subset():
    w, mu, cov = t(*random_mixture(4, 4, seed=9))
    x = torch.randn(10, 1, dtype=torch.float64)
    m_all, c_all = regress(w, mu, cov, x, [0], [1, 2, 3])
    m_rev, c_rev = regress(w, mu, cov, x, [0], [3, 1])
    m_ref, c_ref = numpy_gmr(*(a.numpy() for a in (w, mu, cov)), x.numpy(), [0], [3, 1])
    np.testing.assert_allclose(m_rev.numpy(), m_ref, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(c_rev.numpy(), c_ref, rtol=1e-10, atol=1e-12)
    # the mean of a subset equals the subset of the joint conditional's mean
    torch.testing.assert_close(m_rev, m_all[:, [2, 0]], atol=1e-12, rtol=0)
    torch.testing.assert_close(c_rev, c_all[:, [2, 0]][:, :, [2, 0]], atol=1e-12, rtol=0)


@pytest.mark.parametrize("ctype", ["moment_matching", "weighted", "weighted_squared"])
def test_float32_and_psd(ctype):
    w, mu, cov = (a.float() for a in t(*random_mixture(5, 3, seed=11)))
    x = torch.linspace(-3, 3, 50)[:, None]
    mean, covar = regress(w, mu, cov, x, [0], [1, 2], covariance=ctype)
    assert mean.dtype == torch.float32 and covar.dtype == torch.float32
    m64, c64 = regress(w.double(), mu.double(), cov.double(), x.double(), [0], [1, 2], covariance=ctype)
    torch.testing.assert_close(mean.double(), m64, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(covar.double(), c64, atol=1e-4, rtol=1e-4)
    assert (torch.linalg.eigvalsh(c64) > 0).all()


def test_far_query_is_finite():
    """Far from every component the weights come from log space: no 0/0."""
    w, mu, cov = t(*random_mixture(4, 3, seed=12))
    x = torch.tensor([[1e3], [-1e4]], dtype=torch.float64)
    mean, covar, h = regress(w, mu, cov, x, [0], [1, 2], return_weights=True)
    assert torch.isfinite(mean).all() and torch.isfinite(covar).all() and torch.isfinite(h).all()
    torch.testing.assert_close(h.sum(-1), torch.ones(2, dtype=torch.float64))


# ---------------------------------------------------------------- errors
def test_bad_input():
    w, mu, cov = t(*random_mixture(3, 3, seed=13))
    x = torch.zeros(4, 1, dtype=torch.float64)
    with pytest.raises(ValueError, match="covariance"):
        regress(w, mu, cov, x, [0], [1, 2], covariance="bogus")
    with pytest.raises(ValueError, match="x_in"):
        regress(w, mu, cov, torch.zeros(4, 2, dtype=torch.float64), [0], [1, 2])
    with pytest.raises(ValueError, match="x_in"):
        regress(w, mu, cov, torch.full((4, 1), float("inf"), dtype=torch.float64), [0], [1, 2])
    # numpy arrays are accepted everywhere (converted without a copy): the same result
    m_np, c_np = regress(w, mu, cov, np.zeros((4, 1)), [0], [1, 2])
    m_t, c_t = regress(w, mu, cov, x, [0], [1, 2])
    assert torch.equal(m_np, m_t) and torch.equal(c_np, c_t)
    with pytest.raises(TypeError, match="x_in"):
        regress(w, mu, cov, [[0.0]] * 4, [0], [1, 2])
    with pytest.raises(ValueError, match="overlap"):
        regress(w, mu, cov, x, [0], [0, 1])
    with pytest.raises(ValueError, match="output_dims"):
        regress(w, mu, cov, x, [0], [5])
    with pytest.raises(ValueError, match="covariances"):
        regress(w, mu, cov[..., :2, :2], x, [0], [1, 2])
    with pytest.raises(ValueError, match="covariances"):
        regress(w, mu, -cov, x, [0], [1, 2])


# ---------------------------------------------------------------- gradcheck (float64)
def _spd(A):
    return A @ A.transpose(-1, -2) + 0.3 * torch.eye(A.shape[-1], dtype=A.dtype)


@pytest.mark.parametrize("ctype", ["moment_matching", "weighted", "weighted_squared"])
@pytest.mark.parametrize("inputs,outputs", [([0], [1, 2]), ([2, 0], [1])])
def test_gradcheck_regress_inputs_and_parameters(ctype, inputs, outputs):
    g = torch.Generator().manual_seed(14)
    K, D = 3, 3
    logits = torch.randn(K, generator=g, dtype=torch.float64, requires_grad=True)
    mu = torch.randn(K, D, generator=g, dtype=torch.float64, requires_grad=True)
    A = (0.6 * torch.randn(K, D, D, generator=g, dtype=torch.float64)).requires_grad_()
    x = torch.randn(4, len(inputs), generator=g, dtype=torch.float64, requires_grad=True)

    def f(logits, mu, A, x):
        return regress(torch.softmax(logits, -1), mu, _spd(A), x, inputs, outputs, covariance=ctype)

    assert gradcheck(f, (logits, mu, A, x))


def test_gradcheck_gmm_regress_wrt_raw_module_parameters():
    X, lengths = make_demos_txy(n_demos=2, n_steps=40)
    with at_max_iter():
        gmm = GMM(3, 3, dtype=torch.float64, max_iter=5).fit(X, lengths=lengths)
    names = [n for n, _ in gmm.named_parameters()]
    vals = [p.detach().clone().requires_grad_() for _, p in gmm.named_parameters()]

    class Regress(torch.nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, x):
            return self.model.regress(x, [0], [1, 2])

    wrapper = Regress(gmm)
    x = torch.linspace(0.1, 0.9, 4, dtype=torch.float64)[:, None].requires_grad_()

    def f(x, *v):
        return functional_call(wrapper, {f"model.{n}": p for n, p in zip(names, v)}, (x,), strict=True)

    assert gradcheck(f, (x, *vals))


def test_regress_without_autograd_returns_normal_tensors():
    # with nothing to differentiate, GMR runs under inference mode internally; its results
    # must still be usable in later autograd (e.g. as targets)
    from torch_tpgmm.mixtures.gmr import regress

    g = torch.Generator().manual_seed(3)
    K, D = 4, 3
    w = torch.softmax(torch.randn(K, generator=g, dtype=torch.float64), 0)
    mu = torch.randn(K, D, generator=g, dtype=torch.float64)
    A = torch.randn(K, D, D, generator=g, dtype=torch.float64)
    cov = A @ A.mT + 0.1 * torch.eye(D, dtype=torch.float64)
    x = torch.linspace(-1, 1, 7, dtype=torch.float64)[:, None]
    mean0, cov0 = regress(w, mu, cov, x, [0], [1, 2])
    assert not mean0.is_inference() and not cov0.is_inference()
    mu_g = mu.clone().requires_grad_(True)
    mean, _ = regress(w, mu_g, cov, x, [0], [1, 2])
    ((mean - mean0) ** 2 + mean).sum().backward()
    assert mu_g.grad is not None and bool(torch.isfinite(mu_g.grad).all())
    torch.testing.assert_close(mean.detach(), mean0)


# ---------------------------------------------------------------- the memo of the conditioning terms
@pytest.mark.parametrize("inputs", [[0], [0, 2]])
def test_regress_follows_parameters_changed_in_place(inputs):
    """regress without autograd reuses the conditioning terms of an unchanged mixture: every way of
    changing the parameters in place (an in-place op, ``.data``, a NumPy view) must be seen."""
    w, mu, cov = t(*random_mixture(4, 4, seed=21))
    outputs = complement(inputs, 4)
    x = torch.linspace(-2, 2, 9, dtype=torch.float64)[:, None].expand(9, len(inputs)).contiguous()

    def check():
        mean, covar = regress(w, mu, cov, x, inputs, outputs)
        ref_m, ref_c = numpy_gmr(w.numpy(), mu.numpy(), cov.numpy(), x.numpy(), inputs, outputs)
        np.testing.assert_allclose(mean.numpy(), ref_m, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(covar.numpy(), ref_c, rtol=1e-9, atol=1e-10)

    check()
    check()  # the same mixture again
    mu.add_(0.5)
    check()
    cov.data[1] *= 1.7
    check()
    w.numpy()[:] = np.array([0.1, 0.2, 0.3, 0.4])
    check()
    mu.numpy()[2, inputs[0]] += 1.0
    check()
    cov[0, inputs[0], inputs[0]] = float("nan")
    with pytest.raises(ValueError, match="covariances"):
        regress(w, mu, cov, x, inputs, outputs)


def test_regress_memo_keeps_mixtures_and_dims_apart():
    """Two mixtures queried in turn and one mixture with other dims: each result is its own."""
    a, b = t(*random_mixture(3, 3, seed=22)), t(*random_mixture(3, 3, seed=23))
    x = torch.linspace(-1, 1, 5, dtype=torch.float64)[:, None]
    for _ in range(2):
        for m in (a, b):
            for i, o in (([0], [1, 2]), ([1], [2, 0]), ([2], [1])):
                mean, covar = regress(*m, x, i, o)
                ref_m, ref_c = numpy_gmr(*(p.numpy() for p in m), x.numpy(), i, o)
                np.testing.assert_allclose(mean.numpy(), ref_m, rtol=1e-9, atol=1e-10)
                np.testing.assert_allclose(covar.numpy(), ref_c, rtol=1e-9, atol=1e-10)
    # two mixtures of the same shapes queried in turn are both kept (no rebuild on every call)
    from torch_tpgmm.mixtures import gmr as gmr_module

    gmr_module._MEMO.clear()
    for m in (a, b, a, b):
        regress(*m, x, [0], [1, 2])
    assert len(gmr_module._MEMO) == 2
    # the kept terms are not views of the caller's tensors: change them, then query equal values
    old = tuple(p.clone() for p in a)
    regress(*a, x, [0], [1, 2])
    a[1].add_(3.0)
    mean, _ = regress(*old, x, [0], [1, 2])
    np.testing.assert_allclose(mean.numpy(), numpy_gmr(*(p.numpy() for p in old), x.numpy(), [0], [1, 2])[0],
                               rtol=1e-9, atol=1e-10)
    # float32 copies of the same values are another mixture (their own dtype out)
    mean32, _ = regress(*(p.float() for p in a), x.float(), [0], [1, 2])
    assert mean32.dtype == torch.float32
