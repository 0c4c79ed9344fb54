"""Manifolds: exp/log, antipodes, parallel transport, Karcher means, the product and GMR on
manifolds, gradients; against independent NumPy transcriptions (tests/reference/manifolds.py),
SciPy's rotations and closed forms."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.core import gaussian as G
from torch_tpgmm.manifolds import Euclidean, Product, Sphere3, quaternion as Q
from torch_tpgmm.manifolds import gaussian as MG

from reference.manifolds import body_log, qmul, transport_r4

S3 = Sphere3()
D64 = torch.float64


def unit(n, seed=0, dtype=D64):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    return (q / q.norm(dim=-1, keepdim=True)).to(dtype)


def tangent(n, scale=1.0, seed=1):
    g = torch.Generator().manual_seed(seed)
    return scale * torch.randn(n, 3, generator=g, dtype=D64)


def same_orientation(p, q, atol):
    """|<p, q>| = 1: the same rotation whatever the signs."""
    return bool(((p * q).sum(-1).abs() - 1).abs().max() < atol)


# ---------------------------------------------------------------------- quaternion algebra
def test_hamilton_product_matches_the_component_formulas():
    p, q = unit(20, 0), unit(20, 1)
    np.testing.assert_allclose(Q.multiply(p, q).numpy(), qmul(p.numpy(), q.numpy()), atol=1e-15)


def test_rotation_matrices_match_scipy():
    Rot = pytest.importorskip("scipy.spatial.transform").Rotation
    q = unit(30, 2)
    ref = Rot.from_quat(Q.to_xyzw(q).numpy()).as_matrix()
    np.testing.assert_allclose(Q.to_rotation_matrix(q).numpy(), ref, atol=1e-14)
    back = Q.from_rotation_matrix(torch.from_numpy(ref))
    assert same_orientation(back, q, 1e-12)
    # the product composes rotations: R(p q) = R(p) R(q)
    p = unit(30, 3)
    np.testing.assert_allclose(Q.to_rotation_matrix(Q.multiply(p, q)).numpy(),
                               (Q.to_rotation_matrix(p) @ Q.to_rotation_matrix(q)).numpy(), atol=1e-14)


def test_log_is_half_the_rotation_vector_of_scipy():
    Rot = pytest.importorskip("scipy.spatial.transform").Rotation
    q = unit(40, 4)
    rotvec = Rot.from_quat(Q.to_xyzw(q).numpy()).as_rotvec()  # angle in [0, pi]
    np.testing.assert_allclose(2 * Q.log_identity(q).numpy(), rotvec, atol=1e-13)


# ---------------------------------------------------------------------- exp / log
def test_exp_log_round_trips_on_the_sphere():
    g = unit(50, 5)
    u = tangent(50, 0.5)
    u = u * (1.5 / u.norm(dim=-1, keepdim=True)).clamp(max=1.0)  # |u| < pi/2: inside the injectivity radius
    np.testing.assert_allclose(S3.log(S3.exp(u, g), g).numpy(), u.numpy(), atol=1e-13)
    x = unit(50, 6)
    assert same_orientation(S3.exp(S3.log(x, g), g), x, 1e-14)


def test_log_matches_zeestratens_arccos_star_formula():
    g, x = unit(30, 7), unit(30, 8)
    ref = np.stack([body_log(xi, gi) for xi, gi in zip(x.numpy(), g.numpy())])
    np.testing.assert_allclose(S3.log(x, g).numpy(), ref, atol=1e-12)


def test_geodesic_distance_is_the_angle_between_orientations():
    g, x = unit(30, 9), unit(30, 10)
    half_angle = torch.arccos((g * x).sum(-1).abs().clamp(max=1))
    np.testing.assert_allclose(S3.distance(x, g).numpy(), half_angle.numpy(), atol=1e-12)


def test_antipodal_invariance_of_log_exp_and_distance():
    g, x = unit(40, 11), unit(40, 12)
    u = S3.log(x, g)
    assert torch.equal(S3.log(-x, g), u)
    assert torch.equal(S3.log(x, -g), u)
    assert torch.equal(S3.log(-x, -g), u)
    assert same_orientation(S3.exp(u, -g), S3.exp(u, g), 1e-15)
    assert float(u.norm(dim=-1).max()) <= math.pi / 2 + 1e-12


def test_log_at_the_base_point_and_its_gradient_are_finite():
    g = unit(3, 13).requires_grad_(True)
    u = S3.log(g, g)
    assert float(u.abs().max()) < 1e-15  # g* g is the identity up to rounding
    u.sum().backward()
    assert bool(torch.isfinite(g.grad).all())


def test_euclidean_and_product_maps():
    E = Euclidean(3)
    a, b = torch.randn(5, 3, dtype=D64), torch.randn(5, 3, dtype=D64)
    assert torch.equal(E.log(a, b), a - b)
    np.testing.assert_allclose(E.exp(a - b, b).numpy(), a.numpy(), atol=1e-15)
    M = Product(Euclidean(1), Euclidean(3), S3)
    assert (M.ambient_dim, M.dim) == (8, 7)
    x = torch.cat([torch.randn(6, 4, dtype=D64), unit(6, 14)], -1)
    base = torch.cat([torch.randn(6, 4, dtype=D64), unit(6, 15)], -1)
    u = M.log(x, base)
    np.testing.assert_allclose(u[:, :4].numpy(), (x - base)[:, :4].numpy(), atol=0)
    np.testing.assert_allclose(u[:, 4:].numpy(), S3.log(x[:, 4:], base[:, 4:]).numpy(), atol=0)
    y = M.exp(u, base)
    np.testing.assert_allclose(y[:, :4].numpy(), x[:, :4].numpy(), atol=1e-14)
    assert same_orientation(y[:, 4:], x[:, 4:], 1e-14)
    assert Product(Product(Euclidean(1), Euclidean(3)), S3) == M  # nested products are flattened
    assert tg.manifolds.from_spec(M.spec) == M


# ---------------------------------------------------------------------- parallel transport
def test_transport_matches_the_r4_formula():
    g, h = unit(25, 16), unit(25, 17)
    v = tangent(25, 1.0, 18)
    ours = S3.transport(v, g, h).numpy()
    ref = np.stack([transport_r4(vi, gi, hi) for vi, gi, hi in zip(v.numpy(), g.numpy(), h.numpy())])
    np.testing.assert_allclose(ours, ref, atol=1e-13)


def test_transport_preserves_inner_products_and_reverses_the_geodesic():
    g, h = unit(25, 19), unit(25, 20)
    a, b = tangent(25, 1.0, 21), tangent(25, 1.0, 22)
    Ta, Tb = S3.transport(a, g, h), S3.transport(b, g, h)
    np.testing.assert_allclose((Ta * Tb).sum(-1).numpy(), (a * b).sum(-1).numpy(), atol=1e-13)
    R = S3.transport_matrix(g, h)
    np.testing.assert_allclose((R @ R.transpose(-1, -2)).numpy(), np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    np.testing.assert_allclose(torch.linalg.det(R).numpy(), 1.0, atol=1e-13)
    # the geodesic's own direction: Gamma_{g->h} Log_g(h) = -Log_h(g); back and forth is the identity
    np.testing.assert_allclose(S3.transport(S3.log(h, g), g, h).numpy(), (-S3.log(g, h)).numpy(), atol=1e-13)
    np.testing.assert_allclose(S3.transport(Ta, h, g).numpy(), a.numpy(), atol=1e-13)
    # the antipode of the target is the same orientation: the same transport
    np.testing.assert_allclose(S3.transport_matrix(g, -h).numpy(), R.numpy(), atol=0)


def test_product_transport_is_block_diagonal():
    M = Product(Euclidean(2), S3, Euclidean(1), S3)
    b = torch.cat([torch.randn(4, 2, dtype=D64), unit(4, 23), torch.randn(4, 1, dtype=D64), unit(4, 24)], -1)
    t = torch.cat([torch.randn(4, 2, dtype=D64), unit(4, 25), torch.randn(4, 1, dtype=D64), unit(4, 26)], -1)
    R = M.transport_matrix(b, t)
    assert R.shape == (4, 9, 9)
    np.testing.assert_allclose(R[:, :2, :2].numpy(), np.broadcast_to(np.eye(2), (4, 2, 2)), atol=0)
    np.testing.assert_allclose(R[:, 2:5, 2:5].numpy(), S3.transport_matrix(b[:, 2:6], t[:, 2:6]).numpy(), atol=0)
    np.testing.assert_allclose(R[:, 6:9, 6:9].numpy(), S3.transport_matrix(b[:, 7:], t[:, 7:]).numpy(), atol=0)
    assert float(R[:, :2, 2:].abs().max()) == 0 and float(R[:, 2:5, 5:].abs().max()) == 0
    v = torch.randn(4, 9, dtype=D64)
    np.testing.assert_allclose(M.transport(v, b, t).numpy(), (R @ v.unsqueeze(-1)).squeeze(-1).numpy(), atol=1e-15)


# ---------------------------------------------------------------------- Karcher mean
def test_karcher_mean_of_symmetric_points_is_their_centre():
    m = unit(1, 27)[0]
    eps = 0.4
    u = torch.cat([eps * torch.eye(3, dtype=D64), -eps * torch.eye(3, dtype=D64)])
    x = S3.exp(u, m)
    x = x * torch.tensor([1, -1, 1, -1, -1, 1], dtype=D64)[:, None]  # signs must not matter
    mean = S3.mean(x)
    assert same_orientation(mean, m, 1e-14)
    # weighted: symmetric pairs with equal weights per pair
    w = torch.tensor([1.0, 2.0, 3.0, 1.0, 2.0, 3.0], dtype=D64)
    assert same_orientation(S3.mean(x, w), m, 1e-14)


def test_karcher_mean_minimises_the_weighted_squared_distances():
    opt = pytest.importorskip("scipy.optimize")
    x = S3.exp(tangent(30, 0.5, 28), unit(1, 29))
    w = torch.rand(30, generator=torch.Generator().manual_seed(0), dtype=D64)
    mean = S3.mean(x, w)
    assert float((w.unsqueeze(-1) * S3.log(x, mean)).sum(0).norm()) < 1e-13  # stationary

    def cost(v):  # objective over orientations near the mean (parameterised by the tangent at it)
        m = S3.exp(torch.from_numpy(v), mean)
        return float((w * S3.distance(x, m) ** 2).sum())

    best = opt.minimize(cost, np.full(3, 0.05), method="Nelder-Mead", options=dict(xatol=1e-10, fatol=1e-14))
    assert np.linalg.norm(best.x) < 1e-5
    assert cost(np.zeros(3)) <= best.fun + 1e-12


def test_karcher_mean_is_batched_and_euclidean_mean_is_the_average():
    x = S3.exp(tangent(40, 0.3, 30).reshape(4, 10, 3), unit(4, 31).unsqueeze(1))
    batched = S3.mean(x)
    for i in range(4):
        assert same_orientation(batched[i], S3.mean(x[i]), 1e-14)
    X = torch.randn(2, 7, 3, dtype=D64)
    w = torch.rand(2, 7, dtype=D64)
    np.testing.assert_allclose(Euclidean(3).mean(X, w).numpy(),
                               ((w.unsqueeze(-1) * X).sum(1) / w.sum(1, keepdim=True)).numpy(), atol=1e-15)


def test_mean_rejects_bad_input():
    with pytest.raises(ValueError, match="^x:"):
        S3.mean(torch.ones(5, 4, dtype=D64))  # not unit quaternions
    with pytest.raises(ValueError, match="^x:"):
        S3.mean(unit(5)[:, :3])
    with pytest.raises(ValueError, match="^weights:"):
        S3.mean(unit(5), -torch.ones(5, dtype=D64))
    with pytest.raises(ValueError, match="^dims:"):
        Product(Euclidean(1), S3).submanifold([0, 1, 2])  # half a quaternion
    with pytest.raises(ValueError, match="^factors:"):
        Product()


# ---------------------------------------------------------------------- Gaussians on manifolds
def test_product_on_euclidean_space_is_the_closed_form():
    P = 3
    means = torch.randn(5, P, 4, dtype=D64)
    A = torch.randn(5, P, 4, 4, dtype=D64)
    covs = A @ A.transpose(-1, -2) + 0.1 * torch.eye(4, dtype=D64)
    m, c = MG.product(Euclidean(4), means, covs)
    m_ref, c_ref = G.product(means, covs)
    np.testing.assert_allclose(m.numpy(), m_ref.numpy(), atol=1e-12)
    np.testing.assert_allclose(c.numpy(), c_ref.numpy(), atol=1e-12)


def test_product_on_the_sphere_is_stationary_and_symmetric():
    M = Product(Euclidean(2), S3)
    centre = torch.cat([torch.zeros(2, dtype=D64), unit(1, 32)[0]])
    u = torch.tensor([[0.1, -0.2, 0.3, 0.1, -0.2], [-0.1, 0.2, -0.3, -0.1, 0.2]], dtype=D64)
    means = M.exp(u, centre)
    covs = torch.diag(torch.tensor([0.1, 0.2, 0.05, 0.05, 0.05], dtype=D64)).expand(2, 5, 5)
    m, c = MG.product(M, means, covs)
    # two Gaussians of equal covariance, isotropic on S^3 (transport leaves it unchanged), placed
    # symmetrically about a point: their product is there
    np.testing.assert_allclose(m[:2].numpy(), centre[:2].numpy(), atol=1e-14)
    assert same_orientation(m[2:], centre[2:], 1e-14)
    # stationarity of the estimate: sum_j Lambda_j' Log_m(mu_j) = 0
    T = M.transport_matrix(means, m)
    lam = T @ torch.linalg.inv(covs) @ T.transpose(-1, -2)
    eta = (lam @ M.log(means, m).unsqueeze(-1)).sum(0)
    assert float(eta.abs().max()) < 1e-12
    np.testing.assert_allclose(torch.linalg.inv(c).numpy(), lam.sum(0).numpy(), rtol=1e-12, atol=1e-12)
    # a masked Gaussian (even NaN) is ignored
    nan = torch.cat([means, torch.full((1, 6), float("nan"), dtype=D64)])
    m2, c2 = MG.product(M, nan, torch.cat([covs, covs[:1]]), torch.tensor([True, True, False]))
    np.testing.assert_allclose(m2.numpy(), m.numpy(), atol=0)


def test_gmr_on_euclidean_space_is_gmr():
    g = tg.GMM(3, 4, dtype=D64).fit(torch.randn(200, 4, dtype=D64) @ torch.randn(4, 4, dtype=D64))
    x_in = torch.randn(9, 2, dtype=D64)
    for ct in ("moment", "weighted", "weighted_squared"):
        m_ref, c_ref = g.regress(x_in, [0, 2], [3, 1], covariance_type=ct)
        m, c = MG.gmr(Euclidean(4), g.log_weights, g.means, g.covariances, x_in, [0, 2], [3, 1], ct)
        np.testing.assert_allclose(m.detach().numpy(), m_ref.detach().numpy(), atol=1e-12)
        np.testing.assert_allclose(c.detach().numpy(), c_ref.detach().numpy(), atol=1e-12)


def test_gmr_on_the_sphere_one_component():
    """K = 1: at x_I = mu_I the conditional is (mu_O, Schur complement); elsewhere the estimate
    solves Log_x(mu_O) + Gamma G Log_{mu_I}(x_I) = 0."""
    M = Product(Euclidean(1), S3)
    mu = torch.cat([torch.tensor([0.5], dtype=D64), unit(1, 33)[0]])[None]
    A = torch.randn(4, 4, generator=torch.Generator().manual_seed(3), dtype=D64)
    cov = (A @ A.T + 0.5 * torch.eye(4, dtype=D64))[None] * 0.05
    lw = torch.zeros(1, dtype=D64)
    m, c = MG.gmr(M, lw, mu, cov, mu[:, :1], [0], [1, 2, 3, 4])
    assert same_orientation(m, mu[:, 1:], 1e-14)
    schur = cov[0, 1:, 1:] - cov[0, 1:, :1] @ cov[0, :1, 1:] / cov[0, 0, 0]
    np.testing.assert_allclose(c[0].numpy(), schur.numpy(), atol=1e-14)
    t = torch.tensor([[1.3]], dtype=D64)
    m, c = MG.gmr(M, lw, mu, cov, t, [0], [1, 2, 3, 4])
    gain = cov[0, 1:, :1] / cov[0, 0, 0]
    R = S3.transport_matrix(mu[:, 1:], m)
    resid = S3.log(mu[:, 1:], m) + (R @ (gain * (t - mu[:, :1]))).squeeze(-1)
    assert float(resid.abs().max()) < 1e-13
    np.testing.assert_allclose(c[0].numpy(), (R[0] @ schur @ R[0].T).numpy(), atol=1e-14)


# ---------------------------------------------------------------------- gradients
def test_gradcheck_exp_log_transport():
    g = unit(3, 34).requires_grad_(True)
    x = unit(3, 35).requires_grad_(True)
    u = tangent(3, 0.6, 36).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda u, g: S3.exp(u, g), (u, g))
    assert torch.autograd.gradcheck(lambda x, g: S3.log(x, g), (x, g))
    assert torch.autograd.gradcheck(lambda g, x: S3.transport_matrix(g, x), (g, x))
    small = (1e-5 * tangent(3, 1.0, 37)).requires_grad_(True)  # the series branches near the identity
    assert torch.autograd.gradcheck(lambda u, g: S3.log(S3.exp(u, g), g), (small, g))


def test_gradcheck_mean_product_and_gmr():
    M = Product(Euclidean(1), S3)
    base = torch.cat([torch.zeros(1, dtype=D64), unit(1, 38)[0]])
    x = M.exp(tangent(8, 0.3, 39).repeat(1, 2)[:, :4], base).detach().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: M.mean(x), (x,))
    means = x[:3].detach().clone().requires_grad_(True)
    covs = (torch.eye(4, dtype=D64) * torch.tensor([[0.2], [0.1], [0.3]], dtype=D64)[..., None]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m, c: MG.product(M, m, G.symmetrize(c)), (means, covs))
    A = torch.randn(2, 4, 4, generator=torch.Generator().manual_seed(5), dtype=D64)
    cov = (A @ A.transpose(-1, -2) * 0.05 + 0.02 * torch.eye(4, dtype=D64)).requires_grad_(True)
    lw = torch.log(torch.tensor([0.4, 0.6], dtype=D64)).requires_grad_(True)
    mu = means[:2].detach().clone().requires_grad_(True)
    t = torch.tensor([[0.1], [-0.2], [0.3]], dtype=D64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda lw, mu, cov, t: MG.gmr(M, lw, mu, G.symmetrize(cov), t, [0], [1, 2, 3, 4]),
                                    (lw, mu, cov, t))


def test_float32_works():
    x = unit(20, 40, torch.float32)
    m = S3.mean(x)
    assert m.dtype == torch.float32
    assert same_orientation(m.double(), S3.mean(x.double()), 1e-5)
    assert S3.transport_matrix(x, m).dtype == torch.float32
