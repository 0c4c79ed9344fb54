"""GaussianProcess (2.23)-(2.27), (3.11)-(3.13)."""
import math

import pytest
import torch

from torch_tpgmm.baselines.gpr import GaussianProcess, se_kernel


pytestmark = pytest.mark.usefixtures("single_thread")


def _data(dtype=torch.float64, M=12, q=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    Q = torch.rand(M, q, generator=g, dtype=dtype) * 4 - 2
    Y = torch.stack([torch.sin(Q[:, 0]) + 0.5 * Q[:, 1], torch.cos(Q[:, 1])], -1)
    return Q, Y


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_interpolates_training_points_small_noise(dtype):
    Q, Y = _data(dtype)
    gp = GaussianProcess(2, noise_std=1e-4).fit(Q, Y, optimize_noise=False)
    mean, cov = gp.predict(Q)
    assert mean.dtype == dtype and mean.shape == Y.shape and cov.shape == (12, 12)
    tol = 1e-3 if dtype == torch.float32 else 1e-5
    assert (mean - Y).abs().max() < tol
    assert cov.diagonal().abs().max() < 1e-3 * gp.signal_std.item() ** 2 + tol


def test_marginal_likelihood_increases_and_matches_closed_form():
    Q, Y = _data()
    gp = GaussianProcess(2)
    gp.fit(Q, Y, optimize=False)
    before = gp.log_marginal_likelihood().item()
    gp.fit(Q, Y, steps=50)
    after = gp.log_marginal_likelihood().item()
    assert after >= before - 1e-9
    # closed form with explicit dense algebra (test only)
    K = se_kernel(Q, Q, gp.lengthscale, gp.signal_std) + gp.noise_std ** 2 * torch.eye(12, dtype=Q.dtype)
    Yc = Y - Y.mean(0)
    ref = sum(
        torch.distributions.MultivariateNormal(torch.zeros(12, dtype=Q.dtype), K).log_prob(Yc[:, o])
        for o in range(2)
    )
    assert abs(ref.item() - after) < 1e-8


def test_predictive_mean_is_closed_form_and_generalises():
    Q, Y = _data(M=30)
    gp = GaussianProcess(2).fit(Q, Y)
    Qs, Ys = _data(M=10, seed=1)
    mean, var = gp.predict(Qs, full_cov=False)
    assert var.shape == (10,) and (var >= 0).all()
    assert (mean - Ys).abs().max() < 0.1
    K = gp.kernel(Q, Q) + gp.noise_std ** 2 * torch.eye(30, dtype=Q.dtype)
    ref = Y.mean(0) + gp.kernel(Qs, Q) @ torch.linalg.solve(K, Y - Y.mean(0))  # (3.12)
    assert torch.allclose(mean, ref, atol=1e-8)
    _, cov = gp.predict(Qs)
    ref_cov = gp.kernel(Qs, Qs) - gp.kernel(Qs, Q) @ torch.linalg.solve(K, gp.kernel(Q, Qs))  # (3.13)
    assert torch.allclose(cov, ref_cov, atol=1e-8)


def test_normalize_y_and_batched_queries():
    Q, Y = _data()
    Y = Y * torch.tensor([100.0, 0.01], dtype=Y.dtype)
    gp = GaussianProcess(2, normalize_y=True, noise_std=1e-4).fit(Q, Y, optimize_noise=False)
    mean = gp.predict(Q.reshape(3, 4, 2), return_cov=False)
    assert mean.shape == (3, 4, 2)
    assert torch.allclose(mean.reshape(12, 2), Y, atol=1e-4 * Y.abs().max(0).values.max())
    m1, c1 = gp.predict(Q[0])
    assert m1.shape == (2,) and c1.shape == ()


def test_gradcheck_marginal_likelihood_and_prediction():
    Q, Y = _data(M=6)
    gp = GaussianProcess(2).fit(Q, Y, optimize=False)
    raw = [gp.raw_lengthscale.detach().clone(), gp.raw_signal_std.detach().clone(),
           gp.raw_noise_std.detach().clone()]

    def f(ls, sf, sn, Qx, Yx):
        with torch.no_grad():
            gp.raw_lengthscale.copy_(ls.detach())
        # functional evaluation of the same expression through se_kernel
        K = se_kernel(Qx, Qx, ls.exp(), sf.exp()) + (gp.min_noise_std + sn.exp()) ** 2 * torch.eye(6, dtype=Qx.dtype)
        L = torch.linalg.cholesky(K)
        Yc = Yx - Yx.mean(0)
        a = torch.cholesky_solve(Yc, L)
        return -0.5 * (Yc * a).sum() - 2 * L.diagonal().log().sum()

    inputs = [r.requires_grad_() for r in raw] + [Q.clone().requires_grad_(), Y.clone().requires_grad_()]
    assert torch.autograd.gradcheck(f, inputs)

    # the module's own likelihood, through its parameters
    def g(Qx, Yx):
        return gp.log_marginal_likelihood(Qx, Yx)

    assert torch.autograd.gradcheck(g, (Q.clone().requires_grad_(), Y.clone().requires_grad_()))

    def h(Qs):
        m, c = gp.predict(Qs)
        return m, c

    assert torch.autograd.gradcheck(h, (torch.randn(3, 2, dtype=torch.float64).requires_grad_(),))


def test_hyperparameter_gradient_through_module():
    Q, Y = _data(M=6)
    gp = GaussianProcess(2).fit(Q, Y, optimize=False)
    lml = gp.log_marginal_likelihood()
    lml.backward()
    for p in (gp.raw_lengthscale, gp.raw_signal_std, gp.raw_noise_std):
        assert p.grad is not None and torch.isfinite(p.grad).all()

    # gradcheck of the module's own marginal likelihood in its raw hyper-parameters
    class Wrap(torch.nn.Module):
        def __init__(self, gp):
            super().__init__()
            self.gp = gp

        def forward(self, Qx, Yx):
            return self.gp.log_marginal_likelihood(Qx, Yx)

    w = Wrap(gp)

    def lml_of(ls, sf, sn):
        return torch.func.functional_call(
            w, {"gp.raw_lengthscale": ls, "gp.raw_signal_std": sf, "gp.raw_noise_std": sn}, (Q, Y))

    raw = (gp.raw_lengthscale.detach().clone().requires_grad_(),
           gp.raw_signal_std.detach().clone().requires_grad_(),
           gp.raw_noise_std.detach().clone().requires_grad_())
    assert torch.autograd.gradcheck(lml_of, raw)


@pytest.mark.parametrize(
    "call, arg",
    [
        (lambda gp: gp.fit(torch.randn(5, 3), torch.randn(5)), "Q"),
        (lambda gp: gp.fit(torch.randn(5, 2), torch.randn(4)), "Y"),
        (lambda gp: gp.fit(torch.full((5, 2), float("nan")), torch.randn(5)), "Q"),
        (lambda gp: gp.fit(torch.randn(5, 2), torch.tensor([1.0, 2, float("inf"), 3, 4])), "Y"),
        (lambda gp: gp.predict(torch.randn(3, 2)), "Q_star"),
        (lambda gp: gp.fit(torch.randn(5, 2), torch.randn(5), optimizer="sgd"), "optimizer"),
    ],
)
def test_bad_input(call, arg):
    gp = GaussianProcess(2)
    with pytest.raises(ValueError, match=arg):
        call(gp)


def test_bad_constructor():
    with pytest.raises(ValueError, match="n_inputs"):
        GaussianProcess(0)
    with pytest.raises(ValueError, match="noise_std"):
        GaussianProcess(2, noise_std=-1.0)


def test_few_points_and_constant_inputs_no_nan():
    # 3 training points, one input dimension constant: typical of a leave-one-out database
    Q = torch.tensor([[0.0, 1.0], [0.5, 1.0], [1.0, 1.0]], dtype=torch.float64)
    Y = torch.tensor([[0.0], [1.0], [0.5]], dtype=torch.float64)
    gp = GaussianProcess(2, ard=False).fit(Q, Y)
    mean, cov = gp.predict(torch.tensor([[2.0, 1.0], [0.25, 3.0]], dtype=torch.float64))
    assert torch.isfinite(mean).all() and torch.isfinite(cov).all()
    assert math.isfinite(gp.log_marginal_likelihood().item())


def test_matches_scikit_learn_gpr():
    sk = pytest.importorskip("sklearn.gaussian_process")
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    Q, Y = _data(M=15)
    Yc = Y - Y.mean(0)  # scikit-learn's normalize_y=False uses a zero prior mean
    gp = GaussianProcess(2).fit(Q, Yc, steps=30)
    ls = gp.lengthscale.detach().numpy()
    sf2 = float(gp.signal_std.detach()) ** 2
    sn2 = float(gp.noise_std.detach()) ** 2
    kern = ConstantKernel(sf2, "fixed") * RBF(ls, "fixed") + WhiteKernel(sn2, "fixed")
    ref = sk.GaussianProcessRegressor(kern, alpha=0.0, optimizer=None).fit(Q.numpy(), Yc.numpy())
    assert abs(ref.log_marginal_likelihood_value_ - gp.log_marginal_likelihood().item()) < 1e-8
    Qs, _ = _data(M=7, seed=3)
    m_ref, c_ref = ref.predict(Qs.numpy(), return_cov=True)
    m, c = gp.predict(Qs, include_noise=True)  # scikit-learn's WhiteKernel adds the noise to K(Q*, Q*)
    assert torch.allclose(m.detach(), torch.as_tensor(m_ref), atol=1e-8)
    c_ref = torch.as_tensor(c_ref)
    c_ref = c_ref[..., 0] if c_ref.dim() == 3 else c_ref
    assert torch.allclose(c.detach(), c_ref, atol=1e-8)
