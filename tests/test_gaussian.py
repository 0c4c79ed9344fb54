"""Gaussian algebra in Cholesky form (App. B, (3.2)-(3.3)): torch_tpgmm.core.gaussian."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from torch.autograd import gradcheck

from torch_tpgmm.core import gaussian as G

pytestmark = pytest.mark.usefixtures("single_thread")


def random_spd(*shape, D, generator=None, dtype=torch.float64, jitter=0.3):
    A = torch.randn(*shape, D, D, generator=generator, dtype=torch.float64)
    S = A @ A.transpose(-1, -2) / D + jitter * torch.eye(D, dtype=torch.float64)
    return S.to(dtype)


def np_spd(rng, D, jitter=0.3):
    A = rng.standard_normal((D, D))
    return A @ A.T / D + jitter * np.eye(D)


# ---------------------------------------------------------------- log-density
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_log_prob_matches_torch_distributions(dtype):
    g = torch.Generator().manual_seed(0)
    S = random_spd(4, 3, D=3, generator=g, dtype=dtype)
    mu = torch.randn(4, 3, 3, generator=g).to(dtype)
    x = torch.randn(4, 3, 3, generator=g).to(dtype)
    L = torch.linalg.cholesky(S)
    ref = torch.distributions.MultivariateNormal(mu, covariance_matrix=S).log_prob(x)
    out = G.log_prob(x, mu, L)
    assert out.dtype == dtype and out.shape == (4, 3)
    tol = 1e-4 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(out, ref, atol=tol, rtol=tol)


def test_log_prob_matches_scipy():
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(1)
    S, mu, x = np_spd(rng, 4), rng.standard_normal(4), rng.standard_normal((7, 4))
    out = G.log_prob(torch.from_numpy(x), torch.from_numpy(mu), torch.linalg.cholesky(torch.from_numpy(S)))
    np.testing.assert_allclose(out.numpy(), multivariate_normal(mu, S).logpdf(x), rtol=1e-12, atol=1e-12)


def test_component_log_prob_equals_broadcast_log_prob():
    g = torch.Generator().manual_seed(2)
    X = torch.randn(2, 50, 3, generator=g, dtype=torch.float64)
    mu = torch.randn(2, 4, 3, generator=g, dtype=torch.float64)
    L = torch.linalg.cholesky(random_spd(2, 4, D=3, generator=g))
    out = G.component_log_prob(X, mu, L)
    ref = G.log_prob(X.unsqueeze(-2), mu.unsqueeze(-3), L.unsqueeze(-4))
    assert out.shape == (2, 50, 4)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=1e-12)


def test_mahalanobis_matches_explicit_inverse():
    g = torch.Generator().manual_seed(3)
    S = random_spd(5, D=4, generator=g)
    d = torch.randn(5, 4, generator=g, dtype=torch.float64)
    ref = torch.einsum("...i,...ij,...j->...", d, torch.linalg.inv(S), d)
    torch.testing.assert_close(G.mahalanobis(d, torch.linalg.cholesky(S)), ref, atol=1e-11, rtol=1e-11)


# ---------------------------------------------------------------- product of Gaussians
def closed_form_product(means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Product of P Gaussians in *covariance* form, folding pairs:
    Sigma = S1 (S1 + S2)^{-1} S2,  mu = S2 (S1 + S2)^{-1} mu1 + S1 (S1 + S2)^{-1} mu2."""
    mu, S = means[0], covs[0]
    for m2, S2 in zip(means[1:], covs[1:]):
        Sinv = np.linalg.inv(S + S2)
        mu = S2 @ Sinv @ mu + S @ Sinv @ m2
        S = S @ Sinv @ S2
    return mu, 0.5 * (S + S.T)


@settings(max_examples=40, deadline=None)
@given(
    P=st.integers(1, 4),
    D=st.integers(1, 4),
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(0.05, 20.0),
)
def test_product_property_matches_covariance_form(P, D, seed, scale):
    rng = np.random.default_rng(seed)
    covs = np.stack([scale * np_spd(rng, D, jitter=0.1) if j % 2 else np_spd(rng, D, jitter=0.1) for j in range(P)])
    means = rng.standard_normal((P, D)) * 3
    mu_ref, S_ref = closed_form_product(means, covs)
    mu, S = G.product(torch.from_numpy(means), torch.from_numpy(covs))
    cond = np.linalg.cond(S_ref)
    np.testing.assert_allclose(mu.numpy(), mu_ref, rtol=1e-8 * cond, atol=1e-8 * cond * (1 + np.abs(mu_ref).max()))
    np.testing.assert_allclose(S.numpy(), S_ref, rtol=1e-8 * cond, atol=1e-9 * cond * np.abs(S_ref).max())
    assert torch.allclose(S, S.transpose(-1, -2))


def test_product_batched_and_dtype():
    g = torch.Generator().manual_seed(4)
    covs = random_spd(6, 3, D=2, generator=g)
    means = torch.randn(6, 3, 2, generator=g, dtype=torch.float64)
    mu, S = G.product(means, covs)
    assert mu.shape == (6, 2) and S.shape == (6, 2, 2)
    for b in range(6):
        m_ref, S_ref = closed_form_product(means[b].numpy(), covs[b].numpy())
        np.testing.assert_allclose(mu[b].numpy(), m_ref, atol=1e-10)
        np.testing.assert_allclose(S[b].numpy(), S_ref, atol=1e-10)
    mu32, S32 = G.product(means.float(), covs.float())
    assert mu32.dtype == torch.float32 and S32.dtype == torch.float32
    torch.testing.assert_close(mu32.double(), mu, atol=1e-4, rtol=1e-4)


def test_product_single_gaussian_is_identity():
    g = torch.Generator().manual_seed(5)
    S = random_spd(1, D=3, generator=g)
    mu = torch.randn(1, 3, generator=g, dtype=torch.float64)
    m, C = G.product(mu, S)
    torch.testing.assert_close(m, mu[0])
    torch.testing.assert_close(C, S[0])


def test_product_mask_ignores_unobserved_even_nan():
    g = torch.Generator().manual_seed(6)
    covs = random_spd(4, 3, D=2, generator=g)
    means = torch.randn(4, 3, 2, generator=g, dtype=torch.float64)
    mask = torch.tensor([[True, True, True], [True, False, True], [False, False, True], [True, True, False]])
    covs_nan = torch.where(mask[..., None, None], covs, torch.full_like(covs, float("nan")))
    means_nan = torch.where(mask[..., None], means, torch.full_like(means, float("nan")))
    mu, S = G.product(means_nan, covs_nan, mask)
    assert torch.isfinite(mu).all() and torch.isfinite(S).all()
    for b in range(4):
        m_ref, S_ref = G.product(means[b, mask[b]], covs[b, mask[b]])
        torch.testing.assert_close(mu[b], m_ref, atol=1e-12, rtol=1e-12)
        torch.testing.assert_close(S[b], S_ref, atol=1e-12, rtol=1e-12)


def test_product_empty_mask_raises():
    covs = random_spd(2, D=2)
    means = torch.zeros(2, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="mask"):
        G.product(means, covs, torch.tensor([False, False]))


def test_product_non_pd_raises():
    covs = torch.stack([torch.eye(2), -torch.eye(2)]).double()
    with pytest.raises(ValueError, match="covariances"):
        G.product(torch.zeros(2, 2, dtype=torch.float64), covs)


def test_product_precision_form():
    g = torch.Generator().manual_seed(7)
    covs = random_spd(3, D=3, generator=g)
    means = torch.randn(3, 3, generator=g, dtype=torch.float64)
    mu, L_lam = G.product_precision(means, torch.linalg.inv(covs))
    # against the numpy closed form (G.product itself goes through product_precision)
    mu_ref, S_ref = closed_form_product(means.numpy(), covs.numpy())
    np.testing.assert_allclose(mu.numpy(), mu_ref, atol=1e-12, rtol=1e-10)
    np.testing.assert_allclose(torch.cholesky_inverse(L_lam).numpy(), S_ref, atol=1e-12, rtol=1e-10)


# ---------------------------------------------------------------- linear transform
def sigma_point_moments(mu, S, f):
    """Mean and covariance of f(z), z ~ N(mu, S), from the 2D symmetric sigma points
    mu +- sqrt(D) L e_i (exact for an affine f): the moments of the mapped points, not A S A^T."""
    D = mu.shape[-1]
    L = torch.linalg.cholesky(S)
    pts = torch.cat([mu + math.sqrt(D) * L.T, mu - math.sqrt(D) * L.T])  # (2D, D)
    y = f(pts)
    m = y.mean(0)
    return m, (y - m).T @ (y - m) / (2 * D)


def test_linear_transform_closed_form_and_change_of_variables():
    g = torch.Generator().manual_seed(8)
    S = random_spd(D=3, generator=g)
    mu = torch.randn(3, generator=g, dtype=torch.float64)
    A = torch.randn(3, 3, generator=g, dtype=torch.float64) + 2 * torch.eye(3, dtype=torch.float64)
    b = torch.randn(3, generator=g, dtype=torch.float64)
    m2, S2 = G.linear_transform(mu, S, A, b)
    m_ref, S_ref = sigma_point_moments(mu, S, lambda z: z @ A.T + b)
    torch.testing.assert_close(m2, m_ref, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(S2, S_ref, atol=1e-12, rtol=1e-12)
    # density of y = A z + b: log p_y(y) = log p_z(z) - log|det A|
    z = torch.randn(10, 3, generator=g, dtype=torch.float64)
    y = z @ A.T + b
    lhs = G.log_prob(y, m2, torch.linalg.cholesky(S2))
    rhs = G.log_prob(z, mu, torch.linalg.cholesky(S)) - torch.linalg.slogdet(A)[1]
    torch.testing.assert_close(lhs, rhs, atol=1e-10, rtol=1e-10)


def test_linear_transform_non_square_batched_no_offset():
    g = torch.Generator().manual_seed(9)
    S = random_spd(4, D=2, generator=g)
    mu = torch.randn(4, 2, generator=g, dtype=torch.float64)
    A = torch.randn(4, 3, 2, generator=g, dtype=torch.float64)  # D=3 from Dj=2
    m2, S2 = G.linear_transform(mu, S, A)
    assert m2.shape == (4, 3) and S2.shape == (4, 3, 3)
    for k in range(4):
        m_ref, S_ref = sigma_point_moments(mu[k], S[k], lambda z: z @ A[k].T)
        torch.testing.assert_close(m2[k], m_ref, atol=1e-12, rtol=1e-12)
        torch.testing.assert_close(S2[k], S_ref, atol=1e-12, rtol=1e-12)
    assert torch.allclose(S2, S2.transpose(-1, -2))


# ---------------------------------------------------------------- conditioning
def np_condition(mu, S, x, i, o):
    Sii, Soi, Soo = S[np.ix_(i, i)], S[np.ix_(o, i)], S[np.ix_(o, o)]
    Kg = Soi @ np.linalg.inv(Sii)
    return mu[o] + Kg @ (x - mu[i]), Soo - Kg @ Soi.T


@pytest.mark.parametrize("i,o", [([0], [1, 2]), ([1, 3], [0, 2]), ([2], [0]), ([3, 0], [2, 1])])
def test_condition_closed_form(i, o):
    rng = np.random.default_rng(10)
    S, mu, x = np_spd(rng, 4), rng.standard_normal(4), rng.standard_normal(len(i))
    m_ref, S_ref = np_condition(mu, S, x, i, o)
    m, C = G.condition(torch.from_numpy(mu), torch.from_numpy(S), torch.from_numpy(x), i, o)
    np.testing.assert_allclose(m.numpy(), m_ref, atol=1e-12)
    np.testing.assert_allclose(C.numpy(), S_ref, atol=1e-12)


def test_condition_matches_gmr_mvn():
    mvn_mod = pytest.importorskip("gmr")
    rng = np.random.default_rng(11)
    S, mu = np_spd(rng, 3), rng.standard_normal(3)
    X = rng.standard_normal((20, 1))
    ref_mean, ref_cov = mvn_mod.MVN(mean=mu, covariance=S).predict([0], X)
    m, C = G.condition(torch.from_numpy(mu), torch.from_numpy(S), torch.from_numpy(X), [0], [1, 2])
    np.testing.assert_allclose(m.numpy(), ref_mean, atol=1e-12)
    np.testing.assert_allclose(C.numpy(), np.broadcast_to(ref_cov, C.shape), atol=1e-12)


def test_condition_bad_dims():
    S = torch.eye(3, dtype=torch.float64)
    mu = torch.zeros(3, dtype=torch.float64)
    with pytest.raises(ValueError, match="overlap"):
        G.condition(mu, S, torch.zeros(1, dtype=torch.float64), [0], [0, 1])
    with pytest.raises(ValueError, match="x_in"):
        G.condition(mu, S, torch.zeros(2, dtype=torch.float64), [0], [1, 2])
    with pytest.raises(ValueError, match="input_dims"):
        G.condition(mu, S, torch.zeros(1, dtype=torch.float64), [5], [1, 2])
    with pytest.raises(ValueError, match="output_dims"):
        G.condition(mu, S, torch.zeros(1, dtype=torch.float64), [0], [])


# ---------------------------------------------------------------- unconstrained <-> Cholesky
def test_unconstrained_cholesky_bijection():
    g = torch.Generator().manual_seed(12)
    raw = torch.randn(5, 3, 3, generator=g, dtype=torch.float64)
    L = G.cholesky_from_unconstrained(raw)
    assert torch.equal(L, L.tril()) and (L.diagonal(dim1=-2, dim2=-1) > 0).all()
    ref = torch.distributions.transform_to(torch.distributions.constraints.lower_cholesky)(raw)
    torch.testing.assert_close(L, ref)
    back = G.unconstrained_from_cholesky(L)
    torch.testing.assert_close(back.tril(), raw.tril(), atol=1e-14, rtol=1e-14)
    torch.testing.assert_close(G.cholesky_from_unconstrained(back), L, atol=0, rtol=0)


def test_cholesky_raises_on_non_pd():
    with pytest.raises(ValueError, match="mycov"):
        G.cholesky(torch.tensor([[1.0, 2.0], [2.0, 1.0]]), "mycov")


def test_as_index():
    assert G.as_index(slice(1, None), 3, "d") == [1, 2]
    assert G.as_index(-1, 3, "d") == [2]
    assert G.as_index(torch.tensor([0, 2]), 3, "d") == [0, 2]
    with pytest.raises(ValueError, match="dd"):
        G.as_index([0, 0], 3, "dd")


# ---------------------------------------------------------------- gradcheck (float64)
def _spd_from(A):
    """Symmetric PD matrix from an unconstrained square tensor (for gradcheck)."""
    return A @ A.transpose(-1, -2) + 0.5 * torch.eye(A.shape[-1], dtype=A.dtype)


def test_gradcheck_log_prob():
    g = torch.Generator().manual_seed(13)
    x = torch.randn(4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    mu = torch.randn(4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    raw = (0.3 * torch.randn(4, 3, 3, generator=g, dtype=torch.float64)).requires_grad_()
    assert gradcheck(lambda x, mu, raw: G.log_prob(x, mu, G.cholesky_from_unconstrained(raw)), (x, mu, raw))
    assert gradcheck(
        lambda X, mu, raw: G.component_log_prob(X, mu, G.cholesky_from_unconstrained(raw)), (x, mu[:2], raw[:2])
    )


def test_gradcheck_product():
    g = torch.Generator().manual_seed(14)
    means = torch.randn(2, 3, 2, generator=g, dtype=torch.float64, requires_grad=True)
    A = (0.5 * torch.randn(2, 3, 2, 2, generator=g, dtype=torch.float64)).requires_grad_()
    mask = torch.tensor([[True, True, True], [True, False, True]])
    assert gradcheck(lambda m, A: G.product(m, _spd_from(A)), (means, A))
    assert gradcheck(lambda m, A: G.product(m, _spd_from(A), mask), (means, A))


def test_gradcheck_linear_transform_and_condition():
    g = torch.Generator().manual_seed(15)
    mu = torch.randn(3, generator=g, dtype=torch.float64, requires_grad=True)
    A = (0.5 * torch.randn(3, 3, generator=g, dtype=torch.float64)).requires_grad_()
    M = torch.randn(3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, generator=g, dtype=torch.float64, requires_grad=True)
    x = torch.randn(5, 1, generator=g, dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda mu, A, M, b: G.linear_transform(mu, _spd_from(A), M, b), (mu, A, M, b))
    assert gradcheck(lambda mu, A, x: G.condition(mu, _spd_from(A), x, [1], [0, 2]), (mu, A, x))
