"""RiemannianGMM and RiemannianTPGMM: equal to GMM / TPGMM on Euclidean spaces (same
initialisation), recovery of known quaternion clusters drawn with the exponential map,
antipodal invariance, task-parameterized frames acting by the quaternion product,
gradients, float32, the estimator API and errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.manifolds import Euclidean, ManifoldFrames, Product, RiemannianGMM, RiemannianTPGMM, Sphere3
from torch_tpgmm.manifolds import gaussian as MG
from torch_tpgmm.manifolds import quaternion as Q

D64 = torch.float64
S3 = Sphere3()


def unit(n, seed=0, dtype=D64):
    q = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return (q / q.norm(dim=-1, keepdim=True)).to(dtype)


def same_orientation(p, q, atol):
    return bool(((p * q).sum(-1).abs() - 1).abs().max() < atol)


def gaussian_blobs(seed=0):
    g = torch.Generator().manual_seed(seed)
    centres = torch.tensor([[0.0, 0, 0], [4, 0, 1], [0, 4, -1]], dtype=D64)
    A = torch.randn(3, 3, 3, generator=g, dtype=D64) * 0.6
    X = torch.cat([centres[k] + torch.randn(120, 3, generator=g, dtype=D64) @ A[k] for k in range(3)])
    return X


def quaternion_clusters(n=300, seed=0, flip=True):
    """Three clusters drawn as Exp_mu(L eps) from known means and tangent covariances; half
    the samples' signs flipped (the same orientations)."""
    mus = unit(3, 100 + seed)
    covs = torch.stack([torch.diag(torch.tensor(v, dtype=D64)) for v in
                        ([0.010, 0.020, 0.005], [0.030, 0.010, 0.010], [0.005, 0.008, 0.020])])
    R = Q.to_rotation_matrix(unit(3, 200 + seed))
    covs = R @ covs @ R.transpose(-1, -2)  # not axis-aligned
    X = torch.cat([MG.sample(S3, mus[k], covs[k], n, torch.Generator().manual_seed(seed + k)) for k in range(3)])
    if flip:
        X = torch.where(torch.rand(len(X), 1, generator=torch.Generator().manual_seed(9), dtype=D64) < 0.5, -X, X)
    return X, mus, covs


# ---------------------------------------------------------------------- Euclidean: the same model as GMM
@pytest.mark.parametrize("init,covariance_type", [("kbins", "full"), ("random", "full"), ("kmeans", "full"),
                                                   ("kbins", "diag")])
def test_euclidean_case_equals_gmm(init, covariance_type):
    X = gaussian_blobs()
    lengths = [120, 120, 120]
    ref = tg.GMM(3, 3, dtype=D64).fit(X, init=init, seed=4, lengths=lengths, covariance_type=covariance_type)
    ours = RiemannianGMM(3, Euclidean(3), init=init, random_state=4, covariance_type=covariance_type,
                         dtype=D64).fit(X, lengths=lengths)
    assert ours.n_iter_ == ref.n_iter_ and ours.converged_ == ref.converged_
    for a, b in [(ours.weights, ref.weights), (ours.means, ref.means), (ours.covariances, ref.covariances)]:
        np.testing.assert_allclose(a.detach().numpy(), b.detach().numpy(), atol=1e-12)
    np.testing.assert_allclose(ours.log_likelihood_history_.numpy(), ref.log_likelihood_history_.numpy(), atol=1e-12)
    np.testing.assert_allclose(ours.log_prob(X).detach().numpy(), ref.log_prob(X).detach().numpy(), atol=1e-12)
    assert abs(ours.score(X) - float(ref.score(X))) < 1e-12
    t = torch.linspace(-1, 4, 11, dtype=D64)[:, None]
    for ct in ("moment", "weighted", "weighted_squared"):
        m1, c1 = ours.regress(t, [0], [2, 1], covariance_type=ct)
        m2, c2 = ref.regress(t, [0], [2, 1], covariance_type=ct)
        np.testing.assert_allclose(m1.detach().numpy(), m2.detach().numpy(), atol=1e-12)
        np.testing.assert_allclose(c1.detach().numpy(), c2.detach().numpy(), atol=1e-12)


def test_euclidean_em_is_monotone():
    X = gaussian_blobs(1)
    m = RiemannianGMM(4, Euclidean(3), init="random", random_state=0, tol=0.0, max_iter=60, dtype=D64)
    with pytest.warns(tg.ConvergenceWarning):
        m.fit(X)
    h = m.log_likelihood_history_
    assert float((h[1:] - h[:-1]).min()) > -1e-12


# ---------------------------------------------------------------------- quaternions
def test_recovers_known_quaternion_clusters():
    X, mus, covs = quaternion_clusters()
    # k-means (on the chordal embedding) may stop in a local optimum: 3 of 20 seeds with n_init=1,
    # 0 of 20 with n_init=3 (measured); the best of 3 restarts is kept
    m = RiemannianGMM(3, S3, init="kmeans", random_state=0, n_init=3, dtype=D64).fit(X)
    assert m.converged_
    d = S3.distance(m.means.detach().unsqueeze(1), mus.unsqueeze(0))  # (K, 3)
    match = d.argmin(0)
    assert sorted(match.tolist()) == [0, 1, 2]
    # sampling error of a mean of 300 draws: sqrt(tr Sigma / 300) ~ 0.01 rad
    assert float(d[match, torch.arange(3)].max()) < 0.03
    for k in range(3):
        err = (m.covariances[match[k]].detach() - covs[k]).abs().max()
        assert float(err) < 0.3 * float(covs[k].abs().max())
    np.testing.assert_allclose(m.weights.detach().numpy(), 1 / 3, atol=0.02)


def test_antipodal_invariance_of_the_model():
    X, _, _ = quaternion_clusters(100, seed=1, flip=False)
    flips = torch.where(torch.rand(len(X), 1, generator=torch.Generator().manual_seed(3), dtype=D64) < 0.5, -1.0, 1.0)
    a = RiemannianGMM(3, S3, init="kmeans", random_state=1, dtype=D64).fit(X)
    b = RiemannianGMM(3, S3, init="kmeans", random_state=1, dtype=D64).fit(X * flips)
    assert same_orientation(a.means.detach(), b.means.detach(), 1e-9)
    np.testing.assert_allclose(a.covariances.detach().numpy(), b.covariances.detach().numpy(), atol=1e-9)
    np.testing.assert_allclose(a.log_prob(X).detach().numpy(), a.log_prob(-X).detach().numpy(), atol=1e-12)
    np.testing.assert_allclose(a.predict_proba(X * flips).detach().numpy(), a.predict_proba(X).detach().numpy(),
                               atol=1e-12)


def test_time_and_orientation_regression():
    """GMR on R x S^3: a slerp-like orientation trajectory over time is reproduced."""
    q0, q1 = unit(1, 5)[0], unit(1, 6)[0]
    q1 = q1 if float((q0 * q1).sum()) > 0 else -q1
    u = S3.log(q1, q0)
    t = torch.linspace(0, 1, 200, dtype=D64)
    g = torch.Generator().manual_seed(0)
    q = S3.exp(t[:, None] * u + 0.01 * torch.randn(200, 3, generator=g, dtype=D64), q0)
    X = torch.cat([t[:, None], q], -1)
    M = Product(Euclidean(1), S3)
    m = RiemannianGMM(6, M, dtype=D64).fit(X)
    tq = torch.linspace(0.05, 0.95, 13, dtype=D64)[:, None]
    mean, cov = m.regress(tq, [0], [1, 2, 3, 4])
    truth = S3.exp(tq * u, q0)
    assert float(S3.distance(mean.detach(), truth).max()) < 0.01
    assert cov.shape == (13, 3, 3)
    assert float(torch.linalg.eigvalsh(cov.detach()).min()) > 0


def test_float32_fit_and_regress():
    X, mus, _ = quaternion_clusters(150)
    m = RiemannianGMM(3, S3, init="kmeans", random_state=0, dtype=torch.float32).fit(X.float())
    assert m.means.dtype == torch.float32 and m.converged_
    assert float(S3.distance(m.means.detach().double().unsqueeze(1), mus).min(0).values.max()) < 0.05
    M = Product(Euclidean(1), S3)
    Xt = torch.cat([torch.linspace(0, 1, len(X), dtype=torch.float32)[:, None], X.float()], -1)
    mt = RiemannianGMM(2, M, dtype=torch.float32).fit(Xt)
    mean, cov = mt.regress(torch.tensor([[0.2], [0.8]]), [0], [1, 2, 3, 4])
    assert mean.dtype == torch.float32 and bool(torch.isfinite(cov).all())


def test_gradcheck_regress_through_the_fitted_parameters():
    X, _, _ = quaternion_clusters(40, seed=2)
    M = Product(Euclidean(1), S3)
    Xt = torch.cat([torch.linspace(0, 1, len(X), dtype=D64)[:, None], X], -1)
    m = RiemannianGMM(2, M, dtype=D64).fit(Xt)
    t = torch.tensor([[0.3], [0.7]], dtype=D64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: m.regress(t, [0], [1, 2, 3, 4]), (t,))
    raw = m.raw_scale_tril.detach().clone().requires_grad_(True)

    def through_covariances(raw):
        L = tg.core.gaussian.cholesky_from_unconstrained(raw)
        return MG.gmr(M, m.log_weights.detach(), m.means.detach(), L @ L.transpose(-1, -2), t.detach(), [0],
                      [1, 2, 3, 4])

    assert torch.autograd.gradcheck(through_covariances, (raw,))


# ---------------------------------------------------------------------- estimator API, persistence, errors
def test_hyperparameters_in_the_constructor_and_get_set_params():
    m = RiemannianGMM(3, S3, init="kmeans", max_iter=50, random_state=2)
    p = m.get_params()
    assert p["n_components"] == 3 and p["manifold"] == S3 and p["init"] == "kmeans" and p["max_iter"] == 50
    m.set_params(tol=1e-4, reg_covar=1e-5)
    assert (m.tol, m.reg_covar) == (1e-4, 1e-5)
    with pytest.raises(ValueError, match="^n_components:"):
        m.set_params(n_components=4)
    with pytest.raises(ValueError, match="^max_iter:"):
        m.set_params(max_iter=-1)
    with pytest.raises(ValueError, match="^bogus:"):
        m.set_params(bogus=1)


def test_save_and_load(tmp_path):
    X, _, _ = quaternion_clusters(60)
    M = Product(Euclidean(2), S3)
    Xp = torch.cat([torch.randn(len(X), 2, dtype=D64), X], -1)
    m = RiemannianGMM(2, M, init="kmeans", random_state=0, dtype=D64).fit(Xp)
    m.save(tmp_path / "m.pt")
    back = RiemannianGMM.load(tmp_path / "m.pt")
    assert back.manifold == M and back.init == "kmeans"
    np.testing.assert_allclose(back.log_prob(Xp).detach().numpy(), m.log_prob(Xp).detach().numpy(), atol=0)


def test_bad_input_raises_value_error_naming_the_argument():
    with pytest.raises(ValueError, match="^n_components:"):
        RiemannianGMM(0, S3)
    with pytest.raises(ValueError, match="^manifold:"):
        RiemannianGMM(2, "sphere")
    with pytest.raises(ValueError, match="^init:"):
        RiemannianGMM(2, S3, init="bogus")
    with pytest.raises(ValueError, match="^covariance_type:"):
        RiemannianGMM(2, S3, covariance_type="tied")
    with pytest.raises(ValueError, match="^reg_covar:"):
        RiemannianGMM(2, S3, reg_covar=-1.0)
    m = RiemannianGMM(2, S3, dtype=D64)
    with pytest.raises(ValueError, match="^X:"):
        m.fit(torch.ones(10, 4, dtype=D64))  # not unit quaternions
    with pytest.raises(ValueError, match="^X:"):
        m.fit(unit(10)[:, :3])
    with pytest.raises(ValueError, match="^X:"):
        m.fit(torch.full((10, 4), float("nan"), dtype=D64))
    with pytest.raises(ValueError, match="^X:"):
        m.fit(unit(1))
    with pytest.raises(ValueError, match="^lengths:"):
        m.fit(unit(10), lengths=[3, 3])
    M = Product(Euclidean(1), S3)
    fitted = RiemannianGMM(2, M, dtype=D64).fit(torch.cat([torch.rand(20, 1, dtype=D64), unit(20)], -1))
    with pytest.raises(ValueError, match="^dims:"):
        fitted.regress(torch.rand(3, 1, dtype=D64), [0], [1, 2])  # half a quaternion
    with pytest.raises(ValueError, match="overlap"):
        fitted.regress(torch.rand(3, 1, dtype=D64), [0], [0, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="^x_in:"):
        fitted.regress(torch.rand(3, 2, dtype=D64), [0], [1, 2, 3, 4])
    with pytest.raises(tg.NotFittedError):
        RiemannianGMM(2, S3).log_prob(unit(3, dtype=torch.float32))


# ---------------------------------------------------------------------- the task-parameterized model
def _via_point_data():
    from torch_tpgmm.datasets.via_points import via_point_task

    task = via_point_task(n_demos=6, n_steps=60)
    fr = task.frames
    return task.X.double(), tg.Frames(fr.A.double(), fr.b.double(), fr.mask), task.lengths


@pytest.mark.parametrize("e_step", ["thesis", "tensor"])
def test_euclidean_tpgmm_equals_tpgmm(e_step):
    X, frames, lengths = _via_point_data()  # moving frames, one frame unobserved in two demonstrations
    ref = tg.TPGMM(4, 3, 3, dtype=D64).fit(X, frames, lengths=lengths, e_step=e_step)
    ours = RiemannianTPGMM(4, 3, Euclidean(3), e_step=e_step, dtype=D64).fit(X, frames, lengths=lengths)
    assert ours.n_iter_ == ref.n_iter_
    for a, b in [(ours.weights, ref.weights), (ours.means, ref.means), (ours.covariances, ref.covariances)]:
        np.testing.assert_allclose(a.detach().numpy(), b.detach().numpy(), atol=1e-12)
    assert abs(ours.score(X, frames) - float(ref.score(X, frames))) < 1e-12
    full = torch.nonzero(frames.mask.all(-1))[0, 0]
    f0 = tg.Frames(frames.A[full], frames.b[full])  # fixed frames of one observed situation
    t = torch.linspace(0, 1, 20, dtype=D64)[:, None]
    m1, c1 = ours.regress(t, f0, [0], [1, 2])
    m2, c2 = ref.regress(t, f0, [0], [1, 2])
    np.testing.assert_allclose(m1.detach().numpy(), m2.detach().numpy(), atol=1e-12)
    np.testing.assert_allclose(c1.detach().numpy(), c2.detach().numpy(), atol=1e-12)
    _, mu_p, cov_p = ours.product_parameters(frames)
    _, mu_r, cov_r = ref.product_parameters(frames)
    np.testing.assert_allclose(mu_p.detach().numpy(), mu_r.detach().numpy(), atol=1e-12)
    np.testing.assert_allclose(cov_p.detach().numpy(), cov_r.detach().numpy(), atol=1e-12)


def _pose_task(n_demos=4, n_steps=40, seed=0):
    """(time, position, orientation) demonstrations relative to a moving object: in the object's
    frame every demonstration is the same orientation trajectory and a straight approach."""
    g = torch.Generator().manual_seed(seed)
    M = Product(Euclidean(1), Euclidean(3), S3)
    t = torch.linspace(0, 1, n_steps, dtype=D64)
    local_q = S3.exp(t[:, None] * torch.tensor([0.4, -0.2, 0.3], dtype=D64), S3.identity(D64))
    local_p = torch.stack([1 - t, 0.2 * t, 0 * t], -1)
    X, b, A = [], [], []
    for m in range(n_demos):
        qf = unit(1, 300 + m + 10 * seed)[0]
        pf = torch.randn(3, generator=g, dtype=D64)
        R = Q.to_rotation_matrix(qf)
        noise_q = S3.exp(0.01 * torch.randn(n_steps, 3, generator=g, dtype=D64), local_q)
        p = local_p @ R.T + pf + 0.005 * torch.randn(n_steps, 3, generator=g, dtype=D64)
        X.append(torch.cat([t[:, None], p, Q.multiply(qf, noise_q)], -1))
        b.append(torch.cat([torch.zeros(1, dtype=D64), pf, qf])[None])  # one frame (P = 1)
        A.append(torch.block_diag(torch.ones(1, 1, dtype=D64), R)[None])
    frames = ManifoldFrames(M, torch.stack(b), torch.stack(A))
    return M, torch.cat(X), frames, [n_steps] * n_demos, local_p, local_q


def test_pose_tpgmm_generalises_to_a_new_frame():
    M, X, frames, lengths, local_p, local_q = _pose_task()
    tp = RiemannianTPGMM(4, 1, M, dtype=D64).fit(X, frames, lengths=lengths)
    qf, pf = unit(1, 999)[0], torch.tensor([0.3, -1.0, 2.0], dtype=D64)
    R = Q.to_rotation_matrix(qf)
    new = ManifoldFrames(M, torch.cat([torch.zeros(1, dtype=D64), pf, qf])[None],
                         torch.block_diag(torch.ones(1, 1, dtype=D64), R)[None])
    t = torch.linspace(0, 1, 40, dtype=D64)[:, None]
    mean, cov = tp.regress(t, new, [0], list(range(1, 8)))
    p_true = local_p @ R.T + pf
    q_true = Q.multiply(qf, local_q)
    assert float((mean[:, :3] - p_true).norm(dim=-1).max()) < 0.03
    assert float(S3.distance(mean[:, 3:], q_true).max()) < 0.02
    assert cov.shape == (40, 6, 6)


def test_tpgmm_local_parameters_are_invariant_to_a_global_rotation():
    """Rotating all demonstrations and all frames by the same quaternion (and the positions by
    its matrix) leaves the local parameters unchanged and rotates the reproduction."""
    M, X, frames, lengths, _, _ = _pose_task(seed=1)
    qg = unit(1, 77)[0]
    Rg = Q.to_rotation_matrix(qg)
    Cg = torch.block_diag(torch.ones(1, 1, dtype=D64), Rg)

    def rotate(points):
        return torch.cat([points[..., :1], points[..., 1:4] @ Rg.T, Q.multiply(qg, points[..., 4:])], -1)

    frames2 = ManifoldFrames(M, rotate(frames.b), Cg @ frames.euclidean.A)
    a = RiemannianTPGMM(3, 1, M, e_step="tensor", dtype=D64).fit(X, frames, lengths=lengths)
    b = RiemannianTPGMM(3, 1, M, e_step="tensor", dtype=D64).fit(rotate(X), frames2, lengths=lengths)
    np.testing.assert_allclose(a.covariances.detach().numpy(), b.covariances.detach().numpy(), atol=1e-10)
    np.testing.assert_allclose(a.means[..., :4].detach().numpy(), b.means[..., :4].detach().numpy(), atol=1e-10)
    assert same_orientation(a.means[..., 4:].detach(), b.means[..., 4:].detach(), 1e-10)
    t = torch.linspace(0, 1, 5, dtype=D64)[:, None]
    ma, _ = a.regress(t, frames[0], [0], list(range(1, 8)))
    mb, _ = b.regress(t, frames2[0], [0], list(range(1, 8)))
    ma, mb = ma.detach(), mb.detach()
    np.testing.assert_allclose((ma[:, :3] @ Rg.T).numpy(), mb[:, :3].numpy(), atol=1e-10)
    assert same_orientation(Q.multiply(qg, ma[:, 3:]), mb[:, 3:], 1e-10)


def test_frames_act_exactly_on_gaussians():
    """frame(Exp_mu(u)) = Exp_{frame(mu)}(J u): the transformed Gaussian is exact."""
    M = Product(Euclidean(2), S3)
    b = torch.cat([torch.randn(2, dtype=D64), unit(1, 40)[0]])[None]
    A = torch.randn(1, 2, 2, dtype=D64) + 2 * torch.eye(2, dtype=D64)
    fr = ManifoldFrames(M, b, A)
    mu = torch.cat([torch.randn(2, dtype=D64), unit(1, 41)[0]])
    u = 0.3 * torch.randn(10, 5, dtype=D64)
    lhs = fr.to_global(M.exp(u, mu).unsqueeze(-2))[:, 0]
    J = fr.jacobian()[0]
    rhs = M.exp(u @ J.T, fr.to_global(mu[None, None])[0, 0])
    np.testing.assert_allclose(lhs[:, :2].numpy(), rhs[:, :2].numpy(), atol=1e-14)
    assert same_orientation(lhs[:, 2:], rhs[:, 2:], 1e-14)
    z = fr.project(lhs)[:, 0]  # projection inverts the action
    np.testing.assert_allclose(z[:, :2].numpy(), M.exp(u, mu)[:, :2].numpy(), atol=1e-13)


def test_frames_from_poses_and_persistence(tmp_path):
    M, X, frames, lengths, _, _ = _pose_task()
    again = ManifoldFrames.from_poses(frames.b[..., 1:4], frames.b[..., 4:])
    assert again.manifold == M
    np.testing.assert_allclose(again.euclidean.A.numpy(), frames.euclidean.A.numpy(), atol=1e-15)
    np.testing.assert_allclose(again.b.numpy(), frames.b.numpy(), atol=0)
    tp = RiemannianTPGMM(3, 1, M, init="kmeans", random_state=0, dtype=D64).fit(X, frames, lengths=lengths)
    tp.save(tmp_path / "tp.pt")
    back = RiemannianTPGMM.load(tmp_path / "tp.pt")
    assert back.manifold == M and back.init == "kmeans"
    assert back.score(X, frames, lengths=lengths) == tp.score(X, frames, lengths=lengths)


def test_tpgmm_errors_name_the_argument():
    M, X, frames, lengths, _, _ = _pose_task(n_demos=2, n_steps=10)
    with pytest.raises(ValueError, match="^e_step:"):
        RiemannianTPGMM(2, 1, M, e_step="bogus")
    with pytest.raises(ValueError, match="^frames:"):
        RiemannianTPGMM(2, 2, M, dtype=D64).fit(X, frames, lengths=lengths)  # 1 frame given, 2 expected
    with pytest.raises(ValueError, match="^frames:"):
        RiemannianTPGMM(2, 1, M, dtype=D64).fit(X, frames)  # per-demonstration frames without lengths
    with pytest.raises(ValueError, match="^b:"):
        ManifoldFrames(M, torch.ones(1, 8, dtype=D64))  # a quaternion of norm 2
    with pytest.raises(ValueError, match="^A:"):
        ManifoldFrames(M, frames.b[0], torch.zeros(1, 4, 4, dtype=D64))  # singular
    with pytest.raises(ValueError, match="^A:"):
        ManifoldFrames(S3, unit(1), torch.eye(3, dtype=D64)[None])  # no Euclidean coordinates
