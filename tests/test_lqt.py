"""Linear quadratic tracking: the batch and Riccati forms against an independent dense KKT
solve in NumPy (tests/reference/manifolds.py), optimality (perturbations raise the cost, zero
gradient), the feedback gains, batching, gradients, errors, and the (mu, Q) reference."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.control import lqt, lqt_cost, lqt_gains, reference_from_regression, rollout, tracking_reference

from reference.manifolds import double_integrator as np_double_integrator
from reference.manifolds import lqt_cost as np_lqt_cost
from reference.manifolds import lqt_kkt

D64 = torch.float64


def problem(T=30, d=2, batch=(), seed=0, scale=100.0):
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, T, dtype=D64)
    p = torch.stack([torch.sin(3 * t + k) for k in range(d)], -1)
    v = torch.gradient(p, spacing=(t,), dim=0)[0]
    mu = torch.cat([p, v], -1).expand(*batch, T, 2 * d) + 0.01 * torch.randn(*batch, T, 2 * d, generator=g, dtype=D64)
    A = torch.randn(*batch, T, 2 * d, 2 * d, generator=g, dtype=D64)
    Q = scale * (A @ A.transpose(-1, -2)) / (2 * d)
    Q[..., : T // 3, d:, :] = 0  # some steps weight positions only (semi-definite Q_t)
    Q[..., : T // 3, :, d:] = 0
    x0 = torch.randn(*batch, 2 * d, generator=g, dtype=D64)
    return mu, Q, x0


@pytest.mark.parametrize("method", ["riccati", "batch"])
def test_lqt_matches_a_dense_kkt_solve(method):
    mu, Q, x0 = problem()
    dt, r = 0.05, 1e-2
    x, u = lqt(mu, Q, x0, dt=dt, r=r, method=method)
    x_ref, u_ref = lqt_kkt(mu.numpy(), Q.numpy(), x0.numpy(), dt, r)
    assert x.shape == (31, 4) and u.shape == (30, 2)
    np.testing.assert_allclose(x.numpy(), x_ref, atol=1e-9)
    np.testing.assert_allclose(u.numpy(), u_ref, atol=1e-8)
    assert torch.equal(x[0], x0)
    A, B = np_double_integrator(2, dt)  # the trajectory obeys the dynamics
    np.testing.assert_allclose(x[1:].numpy(), x[:-1].numpy() @ A.T + u.numpy() @ B.T, atol=1e-12)


def test_riccati_and_batch_give_the_same_trajectory():
    for seed, (T, d) in enumerate([(5, 1), (40, 3), (80, 2)]):
        mu, Q, x0 = problem(T, d, seed=seed)
        x1, u1 = lqt(mu, Q, x0, dt=0.02, r=1e-3)
        x2, u2 = lqt(mu, Q, x0, dt=0.02, r=1e-3, method="batch")
        assert float((x1 - x2).abs().max()) < 1e-10
        assert float((u1 - u2).abs().max()) < 1e-9


def test_the_solution_is_minimal():
    mu, Q, x0 = problem(T=25)
    dt, r = 0.05, 1e-2
    x, u = lqt(mu, Q, x0, dt=dt, r=r)
    A, B = np_double_integrator(2, dt)
    J = np_lqt_cost(x.numpy(), u.numpy(), mu.numpy(), Q.numpy(), r)
    assert abs(J - float(lqt_cost(x, u, mu, Q, r))) < 1e-9 * J
    rng = np.random.default_rng(0)
    for scale in (1e-4, 1e-2, 1.0):
        for _ in range(20):
            du = scale * rng.normal(size=u.shape)
            up = u.numpy() + du
            xp = [x0.numpy()]
            for t in range(len(up)):
                xp.append(A @ xp[-1] + B @ up[t])
            assert np_lqt_cost(np.stack(xp), up, mu.numpy(), Q.numpy(), r) > J
    # and the gradient of the cost with respect to the controls vanishes there
    uu = u.clone().requires_grad_(True)
    xs = [x0]
    At, Bt = torch.from_numpy(A), torch.from_numpy(B)
    for t in range(len(uu)):
        xs.append(At @ xs[-1] + Bt @ uu[t])
    lqt_cost(torch.stack(xs), uu, mu, Q, r).backward()
    assert float(uu.grad.abs().max()) < 1e-8 * J


def test_gains_give_the_optimal_control_from_any_state():
    """u_t = k_t - K_t x_t is the optimal feedback: rolled out from another start it is the LQT
    solution from that start; around the plan it is u*_t + K_t (x*_t - x_t)."""
    mu, Q, x0 = problem(T=30)
    gains = lqt_gains(mu, Q, dt=0.05, r=1e-2)
    assert gains.K.shape == (30, 2, 4) and gains.k.shape == (30, 2)
    x_star, u_star = lqt(mu, Q, x0, dt=0.05, r=1e-2)
    other = x0 + torch.tensor([0.3, -0.2, 1.0, 0.5], dtype=D64)
    x_fb, u_fb = rollout(gains, other)
    x_ref, u_ref = lqt_kkt(mu.numpy(), Q.numpy(), other.numpy(), 0.05, 1e-2)
    np.testing.assert_allclose(x_fb.numpy(), x_ref, atol=1e-9)
    track = u_star + (gains.K @ (x_star[:-1] - x_fb[:-1]).unsqueeze(-1)).squeeze(-1)
    np.testing.assert_allclose(u_fb.numpy(), track.numpy(), atol=1e-9)
    np.testing.assert_allclose(gains.control(3, x_fb[3]).numpy(), u_fb[3].numpy(), atol=1e-12)


def test_batched_over_leading_dims():
    mu, Q, x0 = problem(T=12, d=2, batch=(2, 3))
    for method in ("riccati", "batch"):
        x, u = lqt(mu, Q, x0, dt=0.1, r=0.1, method=method)
        assert x.shape == (2, 3, 13, 4) and u.shape == (2, 3, 12, 2)
        for i in range(2):
            for j in range(3):
                xi, ui = lqt(mu[i, j], Q[i, j], x0[i, j], dt=0.1, r=0.1, method=method)
                np.testing.assert_allclose(x[i, j].numpy(), xi.numpy(), atol=1e-11)
    # broadcasting: one reference, many starts
    x, _ = lqt(mu[0, 0], Q[0, 0], x0.reshape(6, 4), dt=0.1, r=0.1)
    assert x.shape == (6, 13, 4)


@pytest.mark.parametrize("method", ["riccati", "batch"])
def test_gradcheck(method):
    mu, Q, x0 = problem(T=6, d=1, seed=3, scale=5.0)
    mu, x0 = mu.requires_grad_(True), x0.requires_grad_(True)
    Qr = (Q + torch.eye(2, dtype=D64)).requires_grad_(True)  # definite: gradcheck's steps keep it valid
    f = lambda mu, Q, x0: lqt(mu, 0.5 * (Q + Q.transpose(-1, -2)), x0, dt=0.1, r=0.05, method=method)
    assert torch.autograd.gradcheck(f, (mu, Qr, x0))


def test_float32():
    mu, Q, x0 = problem(T=20)
    x, u = lqt(mu.float(), Q.float(), x0.float(), dt=0.05, r=1e-2)
    x64, _ = lqt(mu, Q, x0, dt=0.05, r=1e-2)
    assert x.dtype == torch.float32
    assert float((x.double() - x64).abs().max()) < 1e-3


def test_bad_input_raises_value_error_naming_the_argument():
    mu, Q, x0 = problem(T=5)
    with pytest.raises(ValueError, match="^dt:"):
        lqt(mu, Q, x0, dt=0.0, r=1.0)
    with pytest.raises(ValueError, match="^r:"):
        lqt(mu, Q, x0, dt=0.1, r=-1.0)
    with pytest.raises(ValueError, match="^Q:"):
        lqt(mu, Q[:-1], x0, dt=0.1, r=1.0)
    bad = Q.clone()
    bad[2, 0, 1] += 1.0
    with pytest.raises(ValueError, match="^Q:.*symmetric"):
        lqt(mu, bad, x0, dt=0.1, r=1.0)
    with pytest.raises(ValueError, match="^Q:.*semi-definite"):
        lqt(mu, -Q - torch.eye(4, dtype=D64), x0, dt=0.1, r=1.0)
    with pytest.raises(ValueError, match="^x0:"):
        lqt(mu, Q, x0[:3], dt=0.1, r=1.0)
    with pytest.raises(ValueError, match="^mu:"):
        lqt(mu[..., :3], Q, x0, dt=0.1, r=1.0)
    with pytest.raises(ValueError, match="^mu:"):
        lqt(torch.full_like(mu, float("nan")), Q, x0, dt=0.1, r=1.0)
    with pytest.raises(ValueError, match="^method:"):
        lqt(mu, Q, x0, dt=0.1, r=1.0, method="ilqr")


# ---------------------------------------------------------------------- the reference (mu, Q)
def test_tracking_reference_finite_differences():
    T, dt = 6, 0.1
    t = torch.arange(T, dtype=D64) * dt
    mean = torch.stack([2 * t + 1, -t * t], -1)  # velocity 2 and -2 t
    s = torch.tensor([0.01, 0.02, 0.04, 0.02, 0.01, 0.03], dtype=D64)
    cov = torch.diag_embed(torch.stack([s, 2 * s], -1))
    mu, Q = tracking_reference(mean, cov, dt=dt)
    assert mu.shape == (T, 4) and Q.shape == (T, 4, 4)
    np.testing.assert_allclose(mu[:, :2].numpy(), mean.numpy())
    np.testing.assert_allclose(mu[:, 2].numpy(), 2.0, atol=1e-12)  # exact for a linear motion
    np.testing.assert_allclose(mu[1:-1, 3].numpy(), (-2 * t[1:-1]).numpy(), atol=1e-12)  # central: exact for t^2
    np.testing.assert_allclose(mu[0, 3].item(), -(t[1] ** 2 - t[0] ** 2).item() / dt, atol=1e-12)
    np.testing.assert_allclose(Q[:, 0, 0].numpy(), (1 / s).numpy(), rtol=1e-12)
    np.testing.assert_allclose(Q[:, 1, 1].numpy(), (1 / (2 * s)).numpy(), rtol=1e-12)
    # velocity weight: the precision of (p_{t+1} - p_{t-1}) / (2 dt) for independent p
    np.testing.assert_allclose(Q[2, 2, 2].item(), (4 * dt * dt / (s[1] + s[3])).item(), rtol=1e-12)
    np.testing.assert_allclose(Q[0, 2, 2].item(), (dt * dt / (s[0] + s[1])).item(), rtol=1e-12)
    assert float(Q[:, :2, 2:].abs().max()) == 0
    mu0, Q0 = tracking_reference(mean, cov, dt=dt, velocity="zero", velocity_precision=0.5)
    assert float(mu0[:, 2:].abs().max()) == 0
    np.testing.assert_allclose(Q0[:, 2:, 2:].numpy(), np.broadcast_to(0.5 * np.eye(2), (T, 2, 2)))
    with pytest.raises(ValueError, match="^velocity_precision:"):
        tracking_reference(mean, cov, dt=dt, velocity="zero")
    with pytest.raises(ValueError, match="^covariance:"):
        tracking_reference(mean, -cov, dt=dt)
    with pytest.raises(ValueError, match="^velocity:"):
        tracking_reference(mean, cov, dt=dt, velocity="spline")


def test_lqt_tracks_a_tpgmr_reference():
    from torch_tpgmm.datasets.via_points import via_point_task

    task = via_point_task(n_demos=6, n_steps=100)
    X = task.X.double()
    fr = tg.Frames(task.frames.A.double(), task.frames.b.double(), task.frames.mask)
    tp = tg.TPGMM(6, 3, 3, dtype=D64).fit(X, fr, lengths=task.lengths)
    full = torch.nonzero(fr.mask.all(-1))[0, 0]
    frames = tg.Frames(fr.A[full], fr.b[full])
    dt = 0.01
    t = (torch.arange(100, dtype=D64) * dt)[:, None] / (99 * dt)  # the model's time input in [0, 1]
    mu, Q = reference_from_regression(tp, t, [0], [1, 2], frames=frames, dt=dt)
    mean, cov = tp.regress(t, frames, [0], [1, 2])
    np.testing.assert_allclose(mu[:, :2].detach().numpy(), mean.detach().numpy())
    x, u = lqt(mu[1:].detach(), Q[1:].detach(), mu[0].detach(), dt=dt, r=1e-6)
    err = (x[:, :2] - mean.detach()).norm(dim=-1)
    spread = torch.linalg.eigvalsh(cov.detach())[:, -1].sqrt()
    assert float((err / spread).max()) < 1.0  # within one standard deviation of the reference everywhere
