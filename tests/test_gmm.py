"""GMM as an nn.Module: EM (monotone, equal to scikit-learn), refine, batching, I/O, errors."""
from __future__ import annotations

import io
import warnings

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck
from torch.func import functional_call

import torch_tpgmm as tg
from torch_tpgmm.mixtures.gmm import GMM, em_m_step
from helpers import at_max_iter, blobs, load_lasa, load_letter, load_mat_demos, make_demos_txy
pytestmark = pytest.mark.usefixtures("single_thread")


def duplicated_points(dtype=torch.float64):
    """Many exact copies of a few points plus a little spread data: singular clusters."""
    g = torch.Generator().manual_seed(3)
    base = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, -1.0], [3.0, -1.0, 0.5]], dtype=torch.float64)
    rest = torch.randn(30, 3, generator=g, dtype=torch.float64)
    return torch.cat([base.repeat_interleave(40, 0), rest]).to(dtype)


def assert_monotone(history: torch.Tensor, rel: float):
    """ll[i+1] >= ll[i] - rel * max(|ll[i]|, 1): relative to the magnitude of the log-likelihood."""
    h = history.double()
    drop = h[:-1] - h[1:]
    allowed = rel * h[:-1].abs().clamp_min(1.0)
    worst = (drop - allowed).max().item() if len(h) > 1 else -1.0
    assert worst <= 0, f"log-likelihood decreased by {drop.max().item():.3g} (allowed {rel} relative)"


# ---------------------------------------------------------------- datasets for monotonicity
def _synthetic():
    X, lengths = make_demos_txy()
    return X, lengths, 6


def _blobs():
    return blobs(400, D=2, K=4), None, 4


def _dups():
    return duplicated_points(), None, 5


def _letters(fixtures_dir, letter):
    X, lengths = load_letter(fixtures_dir, letter)
    return X, lengths, 6


def _lasa(shape):
    X, lengths = load_lasa(shape, step=5)
    return X, lengths, 6


# real fixtures: (file, struct field, K): [t, x1, x2] demos; 7-D [t, pos, vel, acc]; one 6-D trajectory
MAT_DATASETS = {
    "pbdlib-Data02": ("pbdlib-matlab/Data02.mat", "Data0", 5),
    "tpgmm-Data2": ("tpgmm-v1.1/Data2.mat", "Data0", 5),
    "dmpgmr-Data": ("dmp-gmr-v1.0/Data.mat", "Data", 4),
}
DATASETS = ["synthetic", "blobs", "duplicates", "letter-S", "letter-C", "letter-G", "lasa-Angle", "lasa-Sshape",
            *MAT_DATASETS]


def get_dataset(name, request):
    if name == "synthetic":
        return _synthetic()
    if name == "blobs":
        return _blobs()
    if name == "duplicates":
        return _dups()
    if name.startswith("letter-"):
        return _letters(request.getfixturevalue("fixtures_dir"), name.split("-")[1])
    if name.startswith("lasa-"):
        return _lasa(name.split("-")[1])
    if name in MAT_DATASETS:
        relpath, field, K = MAT_DATASETS[name]
        X, lengths = load_mat_demos(request.getfixturevalue("fixtures_dir"), relpath, field)
        return X, lengths, K
    raise KeyError(name)


# reg_covar for the float64 monotonicity test. EM with ``Sigma + reg_covar I`` after each M-step is
# not exact EM for the likelihood (nor for any fixed penalised objective): where a component's
# smallest variance is near reg_covar the log-likelihood can drop by O(reg_covar) per iteration
# (scikit-learn drops identically: see test_em_decrease_from_reg_covar_matches_sklearn). The 7-D
# [t, x, dx, ddx] data has such a component (condition number 1e7), so it is checked at 1e-10.
# Data02 from the k-means++ start of core-kernels reaches one too (drop 1.6e-8 at iteration 43 with
# reg_covar=1e-6, 6e-11 at 1e-9, 7e-12 at 0: the reg_covar effect, not a bug), so it is checked at 1e-10 too.
REG_COVAR_F64 = {"tpgmm-Data2": 1e-10, "pbdlib-Data02": 1e-10}


@pytest.mark.parametrize("name", DATASETS)
@pytest.mark.parametrize("init", ["kbins", "kmeans", "random"])
def test_em_log_likelihood_never_decreases_float64(name, init, request):
    X, lengths, K = get_dataset(name, request)
    with at_max_iter():
        gmm = GMM(K, X.shape[-1], dtype=torch.float64).fit(
            X, init=init, lengths=lengths if init == "kbins" else None, max_iter=150, tol=0.0, seed=0,
            reg_covar=REG_COVAR_F64.get(name, 1e-6), n_iter_no_change=151,  # never stop: all 150 iterations
        )
    h = gmm.log_likelihood_history_
    assert h.dtype == torch.float64 and len(h) == gmm.n_iter_ + 1 == 151  # the initial parameters, then each iteration
    assert torch.isfinite(h).all()
    assert_monotone(h, 1e-9)


def test_em_decrease_from_reg_covar_matches_sklearn(fixtures_dir):
    """The only decreases seen: caused by reg_covar, shrinking with it, and scikit-learn's EM
    from the same start makes exactly the same ones."""
    X, lengths = load_mat_demos(fixtures_dir, "tpgmm-v1.1/Data2.mat", "Data0")
    drops = {}
    for reg in (1e-6, 1e-8, 1e-10):
        with at_max_iter():
            gmm = GMM(5, 7, dtype=torch.float64).fit(X, lengths=lengths, max_iter=100, tol=0.0, reg_covar=reg,
                                                     n_iter_no_change=101)
        h = gmm.log_likelihood_history_
        # EM hands back its best iterate, not the last (score's path differs from the E-step's by rounding)
        assert gmm.score(X).item() == pytest.approx(h.max().item(), rel=1e-13)
        drops[reg] = (h[:-1] - h[1:]).max().item()
    assert drops[1e-6] > 1e-8 and drops[1e-8] < 1e-2 * drops[1e-6] and drops[1e-10] <= 1e-9
    start = GMM(5, 7, dtype=torch.float64).fit(X, lengths=lengths, max_iter=0)
    w0, m0, c0 = (p.detach().clone().numpy() for p in (start.weights, start.means, start.covariances))
    ours = []
    theirs = []
    for n in (64, 65, 66, 67):
        with at_max_iter():
            g = GMM.from_parameters(*map(torch.from_numpy, (w0, m0, c0))).fit(
                X, init="none", max_iter=n, tol=0.0, n_iter_no_change=n + 1)
        ours.append(g.log_likelihood_history_[-1].item())  # the last iterate (the model keeps the best)
        theirs.append(_sklearn_fit(X.numpy(), w0, m0, c0, n, 1e-6).score(X.numpy()))
    assert min(np.diff(theirs)) < -1e-8  # scikit-learn decreases too ...
    np.testing.assert_allclose(np.diff(ours), np.diff(theirs), rtol=1e-4, atol=1e-12)  # ... by the same amounts


@pytest.mark.parametrize("name", DATASETS)
def test_em_log_likelihood_never_decreases_float32(name, request):
    X, lengths, K = get_dataset(name, request)
    X = X.float()
    with at_max_iter():  # all 100 iterations (tol = 0, n_iter_no_change = 101)
        gmm = GMM(K, X.shape[-1]).fit(X, init="kbins", lengths=lengths, max_iter=100, tol=0.0, reg_covar=1e-6,
                                      n_iter_no_change=101)
    h = gmm.log_likelihood_history_
    assert h.dtype == torch.float32 and gmm.means.dtype == torch.float32
    assert torch.isfinite(h).all()
    assert_monotone(h, 1e-5)


# ---------------------------------------------------------------- equal to scikit-learn
def _sklearn_fit(X, w0, m0, c0, n_iter, reg_covar, covariance_type="full"):
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    if covariance_type == "full":
        prec = np.linalg.inv(c0)
    else:
        prec = 1.0 / np.diagonal(c0, axis1=-2, axis2=-1)
    sk = GaussianMixture(
        len(w0), covariance_type=covariance_type, reg_covar=reg_covar, max_iter=n_iter, tol=0.0,
        weights_init=w0, means_init=m0, precisions_init=prec, random_state=0,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        sk.fit(X)
    assert sk.n_iter_ == n_iter
    return sk


@pytest.mark.parametrize("name", ["synthetic", "blobs", "letter-S", "lasa-Angle"])
@pytest.mark.parametrize("n_iter", [1, 30])
def test_em_equals_sklearn_from_same_start(name, n_iter, request):
    pytest.importorskip("sklearn")
    X, lengths, K = get_dataset(name, request)
    reg = 1e-6
    # a start both implementations receive: one k-means M-step, parameters copied out
    start = GMM(K, X.shape[-1], dtype=torch.float64).fit(X, init="kmeans", max_iter=0, seed=1, reg_covar=reg)
    w0 = start.weights.detach().clone().numpy()
    m0 = start.means.detach().clone().numpy()
    c0 = start.covariances.detach().clone().numpy()
    gmm = GMM.from_parameters(torch.from_numpy(w0), torch.from_numpy(m0), torch.from_numpy(c0))
    with at_max_iter():
        gmm.fit(X, init="none", max_iter=n_iter, tol=0.0, reg_covar=reg)
    sk = _sklearn_fit(X.numpy(), w0, m0, c0, n_iter, reg)
    assert gmm.n_iter_ == n_iter
    np.testing.assert_allclose(gmm.weights.detach().numpy(), sk.weights_, rtol=0, atol=1e-6)
    np.testing.assert_allclose(gmm.means.detach().numpy(), sk.means_, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(gmm.covariances.detach().numpy(), sk.covariances_, rtol=1e-6, atol=1e-6)
    # the history's last value is the mean log-likelihood of the final parameters
    np.testing.assert_allclose(gmm.log_likelihood_history_[-1].item(), sk.score(X.numpy()), rtol=1e-9)
    np.testing.assert_allclose(gmm.score(X).item(), sk.score(X.numpy()), rtol=1e-9)


def _tight_far_clusters(spread, sep, offset=0.0, n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = torch.tensor([[-sep, 0.0], [sep, 0.0], [0.0, sep]], dtype=torch.float64) + offset
    return torch.cat([c[k] + spread * torch.randn(n, 2, generator=g, dtype=torch.float64) for k in range(3)])


@pytest.mark.parametrize("spread,sep,offset", [(1.0, 10.0, 1e8), (0.1, 1.0, -1e6)])
def test_em_covariances_relative_accuracy_large_offset(spread, sep, offset):
    """Data far from the origin: covariances match scikit-learn's two-pass formula
    *relatively* (1e-6 of their size)."""
    X = _tight_far_clusters(spread, sep, offset)
    start = GMM(3, 2, dtype=torch.float64).fit(X, init="kmeans", max_iter=0, seed=0, reg_covar=1e-9)
    w0, m0, c0 = (p.detach().clone().numpy() for p in (start.weights, start.means, start.covariances))
    with at_max_iter():
        gmm = GMM.from_parameters(*map(torch.from_numpy, (w0, m0, c0))).fit(X, init="none", max_iter=10, tol=0.0,
                                                                           reg_covar=1e-9)
    sk = _sklearn_fit(X.numpy(), w0, m0, c0, 10, 1e-9)
    scale = np.abs(sk.covariances_).max()
    np.testing.assert_allclose(gmm.covariances.detach().numpy() / scale, sk.covariances_ / scale, atol=1e-6)
    assert_monotone(gmm.log_likelihood_history_, 1e-9)


@pytest.mark.parametrize("spread,sep,offset", [(1e-3, 1e3, 1e4), (1e-4, 1e2, 0.0), (1e-2, 1e3, 0.0), (1e-3, 1e4, 0.0)])
def test_em_covariances_relative_accuracy_tight_far_clusters(spread, sep, offset):
    """Tight clusters far from the data mean (cancellation-prone for one-pass moments and for
    quadratic-feature E-steps): covariances and the recorded log-likelihood stay exact."""
    from scipy.special import logsumexp
    from scipy.stats import multivariate_normal

    X = _tight_far_clusters(spread, sep, offset)
    start = GMM(3, 2, dtype=torch.float64).fit(X, init="kmeans", max_iter=0, seed=0, reg_covar=1e-9)
    w0, m0, c0 = (p.detach().clone().numpy() for p in (start.weights, start.means, start.covariances))
    with at_max_iter():
        gmm = GMM.from_parameters(*map(torch.from_numpy, (w0, m0, c0))).fit(X, init="none", max_iter=10, tol=0.0,
                                                                           reg_covar=1e-9)
    sk = _sklearn_fit(X.numpy(), w0, m0, c0, 10, 1e-9)
    scale = np.abs(sk.covariances_).max()
    np.testing.assert_allclose(gmm.covariances.detach().numpy() / scale, sk.covariances_ / scale, atol=1e-6)
    w, m, c = (p.detach().numpy() for p in (gmm.weights, gmm.means, gmm.covariances))
    comp = np.stack([np.log(w[k]) + multivariate_normal(m[k], c[k]).logpdf(X.numpy()) for k in range(3)], 1)
    ref = logsumexp(comp, 1).mean()
    np.testing.assert_allclose(gmm.log_likelihood_history_[-1].item(), ref, rtol=1e-10)
    np.testing.assert_allclose(gmm.score(X).item(), ref, rtol=1e-10)


def test_em_diag_equals_sklearn():
    X = blobs(300, D=3, K=3)
    start = GMM(3, 3, dtype=torch.float64).fit(X, init="kmeans", max_iter=0, seed=0, covariance_type="diag")
    w0, m0, c0 = (t.detach().clone().numpy() for t in (start.weights, start.means, start.covariances))
    gmm = GMM.from_parameters(*map(torch.from_numpy, (w0, m0, c0)))
    with at_max_iter():
        gmm.fit(X, init="none", max_iter=20, tol=0.0, covariance_type="diag")
    sk = _sklearn_fit(X.numpy(), w0, m0, c0, 20, 1e-6, "diag")
    cov = gmm.covariances.detach()
    assert torch.equal(cov, torch.diag_embed(cov.diagonal(dim1=-2, dim2=-1)))
    np.testing.assert_allclose(cov.diagonal(dim1=-2, dim2=-1).numpy(), sk.covariances_, atol=1e-6)
    np.testing.assert_allclose(gmm.means.detach().numpy(), sk.means_, atol=1e-6)


def test_single_component_is_maximum_likelihood_gaussian():
    X = blobs(200, D=3, K=2)
    gmm = GMM(1, 3, dtype=torch.float64).fit(X, max_iter=5)
    torch.testing.assert_close(gmm.means[0].detach(), X.mean(0))
    ref = torch.cov(X.T, correction=0) + 1e-6 * torch.eye(3, dtype=X.dtype)
    torch.testing.assert_close(gmm.covariances[0].detach(), ref)
    torch.testing.assert_close(gmm.weights.detach(), torch.ones(1, dtype=X.dtype))


def test_em_m_step_formulas():
    X = blobs(100, D=2, K=2)
    g = torch.Generator().manual_seed(0)
    R = torch.softmax(torch.randn(100, 3, generator=g, dtype=torch.float64), -1)
    lw, mu, L = em_m_step(X, R, 1e-3)
    nk = R.sum(0)
    torch.testing.assert_close(lw.exp(), nk / 100)
    mu_ref = (R.T @ X) / nk[:, None]
    torch.testing.assert_close(mu, mu_ref)
    for k in range(3):
        d = X - mu_ref[k]
        S = (R[:, k, None] * d).T @ d / nk[k] + 1e-3 * torch.eye(2, dtype=X.dtype)
        torch.testing.assert_close(L[k] @ L[k].T, S)


# ---------------------------------------------------------------- convergence bookkeeping
def test_fit_attributes_and_tolerance():
    X, lengths = make_demos_txy()
    gmm = GMM(5, 3, dtype=torch.float64).fit(X, lengths=lengths, max_iter=500, tol=1e-4)
    assert gmm.converged_ is True and 0 < gmm.n_iter_ < 500
    h = gmm.log_likelihood_history_
    assert h.shape == (gmm.n_iter_ + 1,)
    assert abs(h[-1] - h[-2]) < 1e-4
    torch.testing.assert_close(h[-1], gmm.score(X))
    with at_max_iter():
        gmm2 = GMM(5, 3, dtype=torch.float64).fit(X, lengths=lengths, max_iter=3, tol=0.0)
    assert gmm2.converged_ is False and gmm2.n_iter_ == 3


def test_warm_start_continues():
    X, lengths = make_demos_txy()
    with at_max_iter():  # 20 iterations = 10 + 10
        a = GMM(5, 3, dtype=torch.float64).fit(X, lengths=lengths, max_iter=20, tol=0.0)
    with at_max_iter():
        b = GMM(5, 3, dtype=torch.float64).fit(X, lengths=lengths, max_iter=10, tol=0.0)
    with at_max_iter():
        b.fit(X, init="none", max_iter=10, tol=0.0)
    torch.testing.assert_close(a.means, b.means, atol=1e-12, rtol=0)
    torch.testing.assert_close(a.covariances, b.covariances, atol=1e-12, rtol=0)


def test_seeded_inits_are_reproducible():
    X = blobs(300, D=2, K=3)
    for init in ("kmeans", "random"):
        # to convergence (k-means: 1 iteration, random: 155)
        a = GMM(3, 2, dtype=torch.float64).fit(X, init=init, seed=5, max_iter=300)
        b = GMM(3, 2, dtype=torch.float64).fit(X, init=init, seed=5, max_iter=300)
        assert a.converged_ and torch.equal(a.means, b.means)


# ---------------------------------------------------------------- batching
def test_batch_of_64_equals_64_separate_fits():
    B, N, K = 64, 120, 3
    data = torch.stack([blobs(N, D=2, K=3, seed=s) for s in range(B)])
    with at_max_iter():  # some members reach max_iter on purpose
        batched = GMM(K, 2, batch_shape=(B,), dtype=torch.float64).fit(data, init="kbins", max_iter=60, tol=1e-7)
    assert batched.means.shape == (B, K, 2) and batched.n_iter_.shape == (B,)
    assert len(set(batched.n_iter_.tolist())) > 1, "the test should mix models converging at different iterations"
    for b in range(B):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", tg.ConvergenceWarning)
            single = GMM(K, 2, dtype=torch.float64).fit(data[b], init="kbins", max_iter=60, tol=1e-7)
        # the warning exactly when max_iter stopped this member
        assert any(issubclass(w.category, tg.ConvergenceWarning) for w in caught) == (not bool(batched.converged_[b]))
        assert single.n_iter_ == int(batched.n_iter_[b])
        assert single.converged_ == bool(batched.converged_[b])
        torch.testing.assert_close(batched.weights[b], single.weights, atol=1e-10, rtol=0)
        torch.testing.assert_close(batched.means[b], single.means, atol=1e-10, rtol=0)
        torch.testing.assert_close(batched.covariances[b], single.covariances, atol=1e-10, rtol=0)
        n = single.n_iter_ + 1
        torch.testing.assert_close(batched.log_likelihood_history_[:n, b], single.log_likelihood_history_, atol=1e-10, rtol=0)
    lp = batched.log_prob(data)
    assert lp.shape == (B, N)
    torch.testing.assert_close(batched.score(data), lp.mean(-1))


def test_batched_log_prob_gmr_and_sample_shapes():
    data = torch.stack([blobs(60, D=3, K=2, seed=s) for s in range(4)]).reshape(2, 2, 60, 3)
    gmm = GMM(2, 3, batch_shape=(2, 2), dtype=torch.float64).fit(data)
    assert bool(gmm.converged_.all())
    assert gmm.log_prob(data).shape == (2, 2, 60)
    assert gmm.sample(7).shape == (2, 2, 7, 3)
    x = torch.linspace(-1, 1, 9, dtype=torch.float64)[:, None]
    mean, cov = gmm.regress(x, [0], [1, 2])
    assert mean.shape == (2, 2, 9, 2) and cov.shape == (2, 2, 9, 2, 2)


# ---------------------------------------------------------------- refinement
def _poor_start(X, K):
    D = X.shape[-1]
    g = torch.Generator().manual_seed(0)
    means = X.mean(0) + 0.01 * torch.randn(K, D, generator=g, dtype=X.dtype)
    covs = torch.eye(D, dtype=X.dtype).expand(K, D, D) * 10.0
    return GMM.from_parameters(torch.full((K,), 1.0 / K, dtype=X.dtype), means, covs)


def _assert_pd(gmm):
    cov = gmm.covariances.detach()
    assert torch.isfinite(cov).all()
    assert (torch.linalg.eigvalsh(cov) > 0).all()
    assert torch.linalg.cholesky_ex(cov)[1].eq(0).all()


@pytest.mark.parametrize("optimizer,steps,lr", [("adam", 300, 0.05), ("lbfgs", 15, 1.0)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_refine_raises_log_likelihood_and_keeps_pd(optimizer, steps, lr, dtype):
    X = blobs(300, D=2, K=3).to(dtype)
    gmm = _poor_start(X, 3)
    before = gmm.score(X).item()
    gmm.refine(X, steps=steps, lr=lr, optimizer=optimizer)
    after = gmm.score(X).item()
    assert after > before + 0.5, (before, after)
    _assert_pd(gmm)
    assert gmm.means.dtype == dtype
    h = gmm.refine_history_
    assert h[0].item() == pytest.approx(before, rel=1e-6) and max(h.tolist()) == pytest.approx(after, rel=1e-6)


def test_refine_from_em_never_ends_below():
    X, lengths = make_demos_txy()
    with at_max_iter():  # a model EM has not finished: refine has room
        gmm = GMM(5, 3, dtype=torch.float64).fit(X, lengths=lengths, max_iter=30)
    before = gmm.score(X).item()
    gmm.refine(X, steps=20, lr=0.5)  # a large step size that overshoots
    assert gmm.score(X).item() >= before
    _assert_pd(gmm)


def test_refine_sample_weight_and_batch():
    X = blobs(200, D=2, K=2)
    w = torch.zeros(200, dtype=X.dtype)
    w[:100] = 3.0
    gmm = _poor_start(X, 2)
    gmm.refine(X, steps=1, lr=1e-3, sample_weight=w)
    start = _poor_start(X, 2)
    assert gmm.refine_history_[0].item() == pytest.approx(start.score(X[:100]).item(), rel=1e-6)
    data = torch.stack([blobs(100, D=2, K=2, seed=s) for s in range(3)])
    with at_max_iter():  # an unfinished EM: refine has room
        b = GMM(2, 2, batch_shape=(3,), dtype=torch.float64).fit(data, max_iter=3)
    before = b.score(data)
    b.refine(data, steps=30, lr=0.02)
    assert (b.score(data) >= before).all()


# ---------------------------------------------------------------- bad input
def _fitted():
    g = GMM(2, 3, dtype=torch.float64).fit(blobs(50, D=3, K=2))
    assert g.converged_  # a fitted model that converged (no ConvergenceWarning in the bad-input cases)
    return g


X_OK = blobs(50, D=3, K=2)

BAD_CALLS = [
    ("n_components", lambda: GMM(0, 3)),
    ("n_components", lambda: GMM(-2, 3)),
    ("n_components", lambda: GMM(2.5, 3)),
    ("n_features", lambda: GMM(2, 0)),
    ("X", lambda: GMM(2, 3).fit(torch.zeros(10, 4))),
    ("X", lambda: GMM(2, 3).fit(torch.zeros(10))),
    ("X", lambda: GMM(2, 3).fit(torch.zeros(2, 10, 3))),
    ("X", lambda: GMM(2, 3).fit(torch.zeros(10, 3, dtype=torch.long))),
    ("X", lambda: GMM(2, 3).fit(X_OK.clone().index_put_((torch.tensor([3]), torch.tensor([1])), torch.tensor(float("nan"), dtype=torch.float64)))),
    ("X", lambda: GMM(2, 3).fit(X_OK.clone().index_put_((torch.tensor([0]), torch.tensor([0])), torch.tensor(float("inf"), dtype=torch.float64)))),
    ("X", lambda: GMM(5, 3).fit(X_OK[:4])),
    ("X", lambda: GMM(2, 3, batch_shape=(3,)).fit(X_OK)),
    ("X", lambda: GMM(2, 3).fit(torch.zeros(0, 3))),
    ("lengths", lambda: GMM(2, 3).fit(X_OK, lengths=[20, 20])),
    ("lengths", lambda: GMM(2, 3).fit(X_OK, lengths=[60, -10])),
    ("lengths", lambda: GMM(2, 3).fit(X_OK, lengths=[25.5, 24.5])),
    ("lengths", lambda: GMM(30, 3).fit(X_OK, lengths=[25, 25])),
    ("max_iter", lambda: GMM(2, 3).fit(X_OK, max_iter=-1)),
    ("tol", lambda: GMM(2, 3).fit(X_OK, tol=-1.0)),
    ("reg_covar", lambda: GMM(2, 3).fit(X_OK, reg_covar=-1e-3)),
    ("reg_covar", lambda: GMM(2, 3).fit(X_OK, reg_covar=float("nan"))),
    ("init", lambda: GMM(2, 3).fit(X_OK, init="bogus")),
    ("covariance_type", lambda: GMM(2, 3).fit(X_OK, covariance_type="spherical")),
    ("X", lambda: _fitted().log_prob(X_OK.float())),
    ("X", lambda: _fitted().log_prob(X_OK[:, :2])),
    ("X", lambda: _fitted().score(torch.full((5, 3), float("nan"), dtype=torch.float64))),
    ("steps", lambda: _fitted().refine(X_OK, steps=-1)),
    ("lr", lambda: _fitted().refine(X_OK, lr=0.0)),
    ("optimizer", lambda: _fitted().refine(X_OK, optimizer="sgd")),
    ("sample_weight", lambda: _fitted().refine(X_OK, sample_weight=torch.ones(10))),
    ("sample_weight", lambda: _fitted().refine(X_OK, sample_weight=-torch.ones(50))),
    ("n", lambda: _fitted().sample(0)),
    ("weights", lambda: GMM.from_parameters(torch.ones(3) / 3, torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3))),
    ("weights", lambda: GMM.from_parameters(torch.tensor([1.0, 0.0]), torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3))),
    ("covariances", lambda: GMM.from_parameters(torch.ones(2) / 2, torch.zeros(2, 3), -torch.eye(3).expand(2, 3, 3))),
    ("covariances", lambda: GMM.from_parameters(torch.ones(2) / 2, torch.zeros(2, 3), torch.eye(2).expand(2, 2, 2))),
    ("means", lambda: GMM.from_parameters(torch.ones(2) / 2, torch.full((2, 3), float("nan")), torch.eye(3).expand(2, 3, 3))),
    ("x_in", lambda: _fitted().regress(torch.full((4, 1), float("nan"), dtype=torch.float64), [0], [1, 2])),
    ("x_in", lambda: _fitted().regress(torch.zeros(4, 2, dtype=torch.float64), [0], [1, 2])),
    ("x_in", lambda: _fitted().regress(torch.zeros(4, 1), [0], [1, 2])),
    ("input_dims", lambda: _fitted().regress(torch.zeros(4, 1, dtype=torch.float64), [7], [1, 2])),
    ("covariance_type", lambda: _fitted().regress(torch.zeros(4, 1, dtype=torch.float64), [0], [1, 2], covariance_type="x")),
]


@pytest.mark.parametrize("arg,call", BAD_CALLS, ids=[f"{a}-{i}" for i, (a, _) in enumerate(BAD_CALLS)])
def test_bad_input_raises_value_error_naming_argument(arg, call):
    with pytest.raises(ValueError, match=arg):
        call()


# ---------------------------------------------------------------- singular clusters
@pytest.mark.parametrize("init", ["kbins", "kmeans", "random"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_duplicated_points_handled_by_reg_covar(init, dtype):
    X = duplicated_points(dtype)
    gmm = GMM(5, 3).fit(X, init=init, seed=0, max_iter=50, reg_covar=1e-4)
    for t in (gmm.weights, gmm.means, gmm.covariances, gmm.log_likelihood_history_, gmm.log_prob(X)):
        assert torch.isfinite(t).all()
    assert (torch.linalg.eigvalsh(gmm.covariances.detach().double()) >= 1e-4 * 0.99).all()
    mean, cov = gmm.regress(X[:10, :1], [0], [1, 2])
    assert torch.isfinite(mean).all() and torch.isfinite(cov).all()
    # every point identical, K = 2: both clusters singular
    same = torch.ones(20, 3, dtype=dtype)
    g2 = GMM(2, 3).fit(same, max_iter=10)
    assert torch.isfinite(g2.log_prob(same)).all() and torch.isfinite(g2.covariances).all()


def test_duplicated_points_without_regularisation_raise_not_nan():
    X = torch.ones(20, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="reg_covar"):
        GMM(2, 3).fit(X, reg_covar=0.0)


# ---------------------------------------------------------------- I/O, export, sampling
def test_state_dict_round_trip_exact(tmp_path):
    data = torch.stack([blobs(80, D=3, K=2, seed=s) for s in range(2)])
    gmm = GMM(3, 3, batch_shape=(2,), dtype=torch.float64).fit(data, init="kmeans", seed=0, max_iter=300)
    assert bool(gmm.converged_.all())
    path = tmp_path / "gmm.pt"
    torch.save(gmm.state_dict(), path)
    fresh = GMM(3, 3, batch_shape=(2,), dtype=torch.float64)
    fresh.load_state_dict(torch.load(path))
    for k, v in gmm.state_dict().items():
        if torch.is_tensor(v):
            assert torch.equal(v, fresh.state_dict()[k]), k
        else:  # the extra state: hyperparameters and the fitted flag
            assert v == fresh.state_dict()[k], k
    assert torch.equal(gmm.log_prob(data), fresh.log_prob(data))
    assert torch.equal(gmm.covariances, fresh.covariances)
    buf = io.BytesIO()
    torch.save(gmm.state_dict(), buf)
    buf.seek(0)
    other = GMM(3, 3, batch_shape=(2,), dtype=torch.float64)
    other.load_state_dict(torch.load(buf))
    assert torch.equal(other.means, gmm.means)


@pytest.mark.parametrize("batch", [(), (3,)])
def test_as_distribution_log_prob_equals_log_prob(batch):
    data = torch.stack([blobs(50, D=2, K=2, seed=s) for s in range(3)]) if batch else blobs(50, D=2, K=2)
    with at_max_iter():  # 4 components for 2 blobs: EM is slow; 5 iterations are enough here
        gmm = GMM(4, 2, batch_shape=batch, dtype=torch.float64).fit(data, init="kmeans", seed=0, max_iter=5)
    dist = gmm.as_distribution()
    assert isinstance(dist, torch.distributions.MixtureSameFamily)
    ref = dist.log_prob(data.transpose(0, -2)).transpose(0, -1) if batch else dist.log_prob(data)
    torch.testing.assert_close(gmm.log_prob(data), ref, atol=1e-12, rtol=1e-12)


def test_sample_shapes_and_moments():
    w = torch.tensor([0.2, 0.5, 0.3], dtype=torch.float64)
    mu = torch.tensor([[0.0, 0.0], [3.0, 1.0], [-2.0, 4.0]], dtype=torch.float64)
    A = torch.tensor([[[1.0, 0.0], [0.5, 0.5]], [[0.3, 0.0], [0.0, 0.2]], [[0.8, 0.0], [-0.4, 0.6]]], dtype=torch.float64)
    cov = A @ A.transpose(-1, -2)
    gmm = GMM.from_parameters(w, mu, cov)
    g = torch.Generator().manual_seed(0)
    n = 200_000
    s = gmm.sample(n, generator=g)
    assert s.shape == (n, 2) and s.dtype == torch.float64
    m_ref = (w[:, None] * mu).sum(0)
    d = mu - m_ref
    c_ref = (w[:, None, None] * (cov + d[:, :, None] * d[:, None, :])).sum(0)
    se = (c_ref.diagonal() / n).sqrt()
    assert ((s.mean(0) - m_ref).abs() < 5 * se).all()
    torch.testing.assert_close(torch.cov(s.T), c_ref, atol=0.05, rtol=0.02)
    s2 = gmm.sample(10, generator=torch.Generator().manual_seed(1))
    s3 = gmm.sample(10, generator=torch.Generator().manual_seed(1))
    assert torch.equal(s2, s3)
    assert GMM.from_parameters(w.float(), mu.float(), cov.float()).sample(5).dtype == torch.float32


def test_from_parameters_round_trip_and_predict_proba():
    w = torch.tensor([0.3, 0.7], dtype=torch.float64)
    mu = torch.tensor([[0.0, 1.0], [2.0, -1.0]], dtype=torch.float64)
    cov = torch.tensor([[[1.0, 0.3], [0.3, 0.5]], [[0.2, 0.0], [0.0, 2.0]]], dtype=torch.float64)
    gmm = GMM.from_parameters(w, mu, cov)
    torch.testing.assert_close(gmm.weights, w, atol=1e-15, rtol=0)
    torch.testing.assert_close(gmm.covariances, cov, atol=1e-15, rtol=0)
    X = blobs(30, D=2, K=2)
    p = gmm.predict_proba(X)
    torch.testing.assert_close(p.sum(-1), torch.ones(30, dtype=torch.float64))
    assert isinstance(tg.GMM, type) and tg.GMM is GMM


def test_float32_fit_matches_float64():
    X, lengths = make_demos_txy()
    with at_max_iter():  # the same 20 iterations in both precisions
        g64 = GMM(4, 3, dtype=torch.float64).fit(X, lengths=lengths, max_iter=20, tol=0.0)
    with at_max_iter():
        g32 = GMM(4, 3).fit(X.float(), lengths=lengths, max_iter=20, tol=0.0)
    assert g32.means.dtype == torch.float32 and g32.log_prob(X.float()).dtype == torch.float32
    torch.testing.assert_close(g32.means.double(), g64.means, atol=2e-3, rtol=2e-3)
    torch.testing.assert_close(g32.score(X.float()).double(), g64.score(X), atol=1e-3, rtol=1e-4)


def test_fit_moves_module_to_data_dtype():
    X = blobs(60, D=2, K=2)
    gmm = GMM(2, 2, dtype=torch.float32).fit(X)
    assert gmm.converged_
    assert gmm.means.dtype == torch.float64


# ---------------------------------------------------------------- gradients w.r.t. raw parameters
class _Method(torch.nn.Module):
    """Calls ``getattr(model, name)`` as ``forward`` so ``torch.func.functional_call`` can swap
    the model's raw parameters (GMM has no ``forward``)."""

    def __init__(self, model, name):
        super().__init__()
        self.model, self.name = model, name

    def forward(self, *args, **kwargs):
        return getattr(self.model, self.name)(*args, **kwargs)


def test_gradcheck_log_prob_wrt_module_raw_parameters_and_inputs():
    X = blobs(12, D=2, K=2)
    with at_max_iter():  # any parameters will do for gradcheck: 3 iterations
        gmm = GMM(2, 2, dtype=torch.float64).fit(X, max_iter=3)
    params = {k: v.detach().clone().requires_grad_() for k, v in gmm.named_parameters()}
    names = list(params)
    assert set(names) == {"logits", "means", "raw_scale_tril"}

    wrapper = _Method(gmm, "log_prob")

    def f(x, *vals):
        return functional_call(wrapper, {f"model.{n}": v for n, v in zip(names, vals)}, (x,), strict=True)

    x = X.clone().requires_grad_()
    assert gradcheck(f, (x, *params.values()))
    # as_distribution is differentiable too
    lp = gmm.as_distribution().log_prob(X).sum()
    lp.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in gmm.parameters())


def test_streamed_em_equals_unstreamed(monkeypatch):
    """EM over row chunks (used for large N) gives the same fit as the one-shot iteration."""
    import torch_tpgmm.mixtures.gmm as gmm_module

    g = torch.Generator().manual_seed(3)
    t = torch.rand(6000, generator=g, dtype=torch.float64)
    X = torch.stack([t, torch.sin(6 * t), torch.cos(3 * t)], -1) + 0.05 * torch.randn(6000, 3, generator=g, dtype=torch.float64)
    with at_max_iter():  # the same 25 iterations streamed and not
        whole = GMM(6, 3).fit(X, max_iter=25, tol=0.0)
    monkeypatch.setattr(gmm_module, "EM_CHUNK", 1000)
    with at_max_iter():
        chunked = GMM(6, 3).fit(X, max_iter=25, tol=0.0)
    torch.testing.assert_close(chunked.means, whole.means, rtol=0, atol=1e-10)
    torch.testing.assert_close(chunked.covariances, whole.covariances, rtol=0, atol=1e-10)
    torch.testing.assert_close(chunked.log_likelihood_history_, whole.log_likelihood_history_, rtol=0, atol=1e-10)
    assert bool((chunked.log_likelihood_history_.diff() >= -1e-9).all())
