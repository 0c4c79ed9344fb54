"""DMP (thesis Ch. 5): forcing learners, representation check, rollouts, gradients, errors."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.dmp import forcing as F
from torch_tpgmm.dmp.integrate import integrate, integrate_recurrence

from helpers import demo_curve

DT64 = torch.float64


pytestmark = pytest.mark.usefixtures("single_thread")


# ----------------------------------------------------------------------------- representation
@pytest.mark.parametrize("phase_factor", [False, True])
def test_gmr1_equal_priors_variances_equals_normalised_rbf(phase_factor):
    """Footnote 2 of 5.3.1: GMR1 with equal priors, equal variances, centres at the WLS
    centres and output means = weights is the normalised RBF regression (to 1e-8)."""
    N, D = 7, 3
    g = torch.Generator().manual_seed(1)
    w = torch.randn(N, D, generator=g, dtype=DT64) * 50
    wls = tg.DMP(D, N, forcing="wls", dtype=DT64)
    sigma = 0.07
    with torch.no_grad():
        wls.widths.fill_(sigma)
        wls.forcing_weights.copy_(w)
    gmr = tg.DMP(D, N, forcing="gmr1", phase_factor=phase_factor, dtype=DT64)
    means = torch.cat([wls.centres[:, None], w], -1)
    var = torch.cat([torch.full((1,), sigma**2, dtype=DT64), torch.full((D,), 3.0, dtype=DT64)])
    L = torch.diag_embed(var.sqrt()).expand(N, D + 1, D + 1)
    gmr.gmm.set_parameters(torch.zeros(N, dtype=DT64), means, L)
    for m in (wls, gmr):  # parameters written by hand: a model the user declares fitted
        m._mark_fitted()
    x = torch.linspace(0, 1.05, 501, dtype=DT64)
    f_gmr = gmr.forcing(x)
    rbf = F.normalised_rbf(x, wls.centres, torch.full((N,), sigma, dtype=DT64)) @ w  # sum psi w / sum psi
    if phase_factor:
        torch.testing.assert_close(f_gmr, wls.forcing(x), atol=1e-8, rtol=0)  # = (5.3) with the factor x
        rbf = rbf * x[:, None]
    torch.testing.assert_close(f_gmr, rbf, atol=1e-8, rtol=0)


def test_parameter_counts():
    for D in (1, 2, 3, 12):
        for N in (2, 5, 20):
            assert tg.DMP(D, N, "wls").n_parameters == N * (2 + D)
            assert tg.DMP(D, N, "gmr1").n_parameters == N * (3 + D) - 1
            assert tg.DMP(D, N, "gmr2", periodic=True).n_parameters == N * (3 + 2 * D) - 1


def test_wls_matches_closed_form_5_6():
    y, dt = demo_curve(150, 2)
    dmp = tg.DMP(2, 6).fit(y, dt=dt)
    tg_ = dmp.targets(y, dt)
    x, f = tg_["s"], tg_["f"]
    for i in range(6):
        psi = torch.exp(-0.5 * ((x - dmp.centres[i]) / dmp.widths[i]) ** 2)
        X = x[:, None]
        Gm = torch.diag(psi)
        wi = torch.linalg.solve(X.T @ Gm @ X, X.T @ Gm @ f)  # (5.6)
        torch.testing.assert_close(dmp.forcing_weights[i], wi[0], rtol=1e-7, atol=0)


def test_wls_masked_member_gets_zero_weights_not_nan():
    c = F.rbf_centres(5, 3.0, dtype=DT64)
    w = F.rbf_widths(c)
    s = torch.linspace(1.0, 0.05, 20, dtype=DT64).expand(2, 20)
    f = torch.randn(2, 20, 3, dtype=DT64, generator=torch.Generator().manual_seed(0))
    mask = torch.ones(2, 20, dtype=torch.bool)
    mask[1] = False  # the second member is all padding
    W = F.fit_wls(s, f, c, w, mask=mask)
    assert torch.equal(W[1], torch.zeros(5, 3, dtype=DT64))
    torch.testing.assert_close(W[0], F.fit_wls(s[0], f[0], c, w), rtol=1e-12, atol=0)


def test_target_force_5_7():
    y, dt = demo_curve(100, 2)
    dmp = tg.DMP(2, 4, alpha_z=20.0, beta_z=4.0)
    res = dmp.targets(y, dt)
    yd, ydd = F.finite_differences(y, torch.tensor(dt, dtype=DT64))
    tau = (y.shape[0] - 1) * dt
    g = y[-1]
    expect = tau**2 * ydd - 20.0 * (4.0 * (g - y) - tau * yd)
    torch.testing.assert_close(res["f"], expect)
    # second-order differences are exact for quadratics
    t = torch.arange(50, dtype=DT64) * 0.1
    q = torch.stack([3 * t**2 - t, -t**2], -1)
    v, a = F.finite_differences(q, torch.tensor(0.1, dtype=DT64))
    torch.testing.assert_close(v, torch.stack([6 * t - 1, -2 * t], -1))
    torch.testing.assert_close(a, torch.stack([torch.full_like(t, 6.0), torch.full_like(t, -2.0)], -1))


# ----------------------------------------------------------------------------- learning quality
@pytest.mark.parametrize("forcing", ["wls", "gmr1", "gmr2"])
def test_reproduction_improves_with_basis(forcing):
    y, dt = demo_curve(200, 2)
    errs = []
    for N in (3, 12):
        dmp = tg.DMP(2, N, forcing=forcing).fit(y.float() if forcing == "wls" else y, dt=dt)
        yr, _, _ = dmp.rollout(200)
        errs.append(float((yr.detach().double() - y).pow(2).mean().sqrt()))
    assert errs[1] < errs[0]
    assert errs[1] < 0.15 * float(y.std())


def test_gmr_beats_wls_for_few_basis_functions():
    y, dt = demo_curve(200, 3)
    rms = {}
    for forcing in ("wls", "gmr1", "gmr2"):
        dmp = tg.DMP(3, 4, forcing=forcing).fit(y, dt=dt)
        rms[forcing] = float((dmp.rollout(200)[0] - y).pow(2).mean().sqrt().detach())
    assert rms["gmr2"] < rms["gmr1"] < rms["wls"], rms


def test_multiple_demonstrations():
    y, dt = demo_curve(150, 2)
    demos = [y, y * 1.05 + 0.01, y[::2].contiguous()]
    for forcing in ("wls", "gmr2"):
        dmp = tg.DMP(2, 6, forcing=forcing).fit(demos, dt=[dt, dt, 2 * dt])
        torch.testing.assert_close(dmp.goal, torch.stack([d[-1] for d in demos]).mean(0))
        torch.testing.assert_close(dmp.tau, torch.tensor((149 + 149 + 148) / 3 * dt, dtype=DT64))
        yr, _, _ = dmp.rollout(150, dt, y0=y[0], goal=y[-1])
        single = tg.DMP(2, 6, forcing=forcing).fit(y, dt=dt).rollout(150)[0]
        assert float((yr - y).pow(2).mean().sqrt()) < 1.5 * float((single - y).pow(2).mean().sqrt()) + 0.02


def test_float32_and_float64():
    y, dt = demo_curve(120, 2)
    for dtype in (torch.float32, torch.float64):
        for forcing in ("wls", "gmr1", "gmr2"):
            dmp = tg.DMP(2, 5, forcing=forcing).fit(y.to(dtype), dt=dt)
            out = dmp.rollout(120)
            assert all(o.dtype == dtype for o in out)
            assert all(bool(torch.isfinite(o).all()) for o in out)


def test_constant_dimension_stays_finite():
    y, dt = demo_curve(100, 2)
    y = torch.cat([y, torch.full((100, 1), 0.5, dtype=DT64)], -1)  # a dimension that never moves
    for dtype in (torch.float32, torch.float64):
        for forcing in ("gmr1", "gmr2"):
            out = tg.DMP(3, 4, forcing=forcing).fit(y.to(dtype), dt=dt).rollout(100)[0]
            assert bool(torch.isfinite(out).all())
            assert float((out[:, 2] - 0.5).abs().max()) < 1e-4


def test_fixture_dmp_gmr_release(fixtures_dir):
    from torch_tpgmm.datasets.dmp import load_dmp_gmr_fixture

    d = load_dmp_gmr_fixture(fixtures_dir)
    rms = {}
    for forcing in ("wls", "gmr1", "gmr2"):
        dmp = tg.DMP(2, 5, forcing=forcing).fit(d["pos"], dt=d["dt"], yd=d["vel"], ydd=d["acc"])
        rms[forcing] = float((dmp.rollout(200)[0] - d["pos"]).pow(2).mean().sqrt())
    assert rms["gmr2"] < rms["wls"], rms
    assert rms["gmr2"] < 0.1 * float(d["pos"].std())


# ----------------------------------------------------------------------------- integration
def test_integration_exact_recurrence_and_ode():
    from scipy.integrate import solve_ivp

    T, D, tau, a, b = 400, 3, 1.3, 25.0, 6.25
    dt = tau / (T - 1)
    t = np.arange(T) * dt
    ff = lambda tt: np.stack([300 * np.sin(3 * tt), 100 * np.cos(5 * tt), 50 * tt], -1)  # noqa: E731
    f = torch.from_numpy(ff(t))
    y0 = torch.tensor([1.0, 2.0, 3.0], dtype=DT64)
    g = torch.tensor([0.0, -1.0, 0.5], dtype=DT64)
    yd0 = torch.tensor([0.5, 0.0, -1.0], dtype=DT64)
    y, yd, ydd = integrate(f, y0, g, tau, dt, a, b, yd0)
    y2, yd2, ydd2 = integrate_recurrence(f, y0, g, tau, dt, a, b, yd0)
    torch.testing.assert_close(y, y2, atol=1e-10, rtol=0)
    torch.testing.assert_close(yd, yd2, atol=1e-9, rtol=0)

    def rhs(tt, s):
        return np.concatenate([s[D:], (a * (b * (g.numpy() - s[:D]) - tau * s[D:]) + ff(tt)) / tau**2])

    sol = solve_ivp(rhs, (0, t[-1]), np.concatenate([y0.numpy(), yd0.numpy()]), t_eval=t, rtol=1e-11, atol=1e-11,
                    method="DOP853")
    assert np.abs(sol.y[:D].T - y.numpy()).max() < 1e-4  # only the first-order hold of f differs
    # accelerations satisfy (5.1) exactly
    torch.testing.assert_close(tau**2 * ydd, a * (b * (g - y) - tau * yd) + f)


@pytest.mark.parametrize("beta", [6.25, 3.0, 9.0])  # critically, over- and underdamped
def test_integration_damping_regimes(beta):
    g = torch.Generator().manual_seed(0)
    f = torch.randn(60, 2, generator=g, dtype=DT64).cumsum(0)
    y0 = torch.tensor([1.0, -1.0], dtype=DT64)
    out = integrate(f, y0, torch.zeros(2, dtype=DT64), 0.7, 0.01, 25.0, beta)
    ref = integrate_recurrence(f, y0, torch.zeros(2, dtype=DT64), 0.7, 0.01, 25.0, beta)
    for o, r in zip(out, ref):
        torch.testing.assert_close(o, r, atol=1e-10, rtol=1e-10)


def test_substeps_converge():
    y, dt = demo_curve(100, 2)
    dmp = tg.DMP(2, 8, forcing="gmr2").fit(y, dt=dt)
    fine = dmp.rollout(100, substeps=16)[0]
    e1 = float((dmp.rollout(100)[0] - fine).abs().max())
    e4 = float((dmp.rollout(100, substeps=4)[0] - fine).abs().max())
    assert e4 < e1 / 8  # second-order hold error


# ----------------------------------------------------------------------------- generalisation
def test_translation_and_time_scaling():
    y, dt = demo_curve(150, 2)
    dmp = tg.DMP(2, 8, forcing="gmr2").fit(y, dt=dt)
    base = dmp.rollout(150)[0]
    shift = torch.tensor([0.3, -2.0], dtype=DT64)
    moved = dmp.rollout(150, y0=dmp.y0 + shift, goal=dmp.goal + shift)[0]
    torch.testing.assert_close(moved, base + shift)
    slow = dmp.rollout(150, dt=2 * dmp.dt, tau=2 * dmp.tau, yd0=dmp.yd0 / 2)[0]  # twice as slow
    torch.testing.assert_close(slow, base)
    new_goal = dmp.rollout(400, goal=torch.tensor([2.0, 1.0], dtype=DT64), tau=dmp.tau)[0]
    assert float((new_goal[-1] - torch.tensor([2.0, 1.0], dtype=DT64)).norm()) < 0.05


def test_spatial_scaling_of_the_forcing():
    y, dt = demo_curve(150, 3)  # dims 0 and 2 move from start to goal, dim 1 returns to its start
    dmp = tg.DMP(3, 8, forcing="gmr2").fit(y, dt=dt)
    zero = torch.zeros(3, dtype=DT64)
    base = dmp.rollout(150, yd0=zero)[0]
    c = torch.tensor([2.0, -3.0, -0.5], dtype=DT64)
    goal = dmp.y0 + c * (dmp.goal - dmp.y0)
    scaled = dmp.rollout(150, goal=goal, yd0=zero, scale_forcing=True)[0]
    expect = dmp.y0 + c * (base - dmp.y0)
    expect[:, 1] = base[:, 1]  # a dimension that did not move in the demonstration is not scaled
    torch.testing.assert_close(scaled, expect)
    with pytest.raises(ValueError, match="scale_forcing"):
        tg.DMP(2, 3, periodic=True).rollout(5, scale_forcing=True)


# ----------------------------------------------------------------------------- batching
def test_batched_rollouts_equal_separate():
    y, dt = demo_curve(120, 2)
    for forcing in ("wls", "gmr2"):
        dmp = tg.DMP(2, 6, forcing=forcing).fit(y, dt=dt)
        g = torch.Generator().manual_seed(0)
        y0 = dmp.y0 + 0.1 * torch.randn(5, 2, generator=g, dtype=DT64)
        goal = dmp.goal + 0.1 * torch.randn(5, 2, generator=g, dtype=DT64)
        tau = dmp.tau * (1 + 0.2 * torch.rand(5, generator=g, dtype=DT64))
        Yb, Ydb, Yddb = dmp.rollout(120, y0=y0, goal=goal, tau=tau)
        assert Yb.shape == (5, 120, 2)
        for i in range(5):
            Yi, Ydi, Yddi = dmp.rollout(120, y0=y0[i], goal=goal[i], tau=tau[i])
            torch.testing.assert_close(Yb[i], Yi, atol=1e-10, rtol=1e-10)
            torch.testing.assert_close(Ydb[i], Ydi, atol=1e-9, rtol=1e-10)
            torch.testing.assert_close(Yddb[i], Yddi, atol=1e-7, rtol=1e-10)


@pytest.mark.parametrize("forcing", ["wls", "gmr1", "gmr2"])
def test_batch_of_dmps_equals_separate_dmps(forcing):
    y, dt = demo_curve(100, 2)
    Y = torch.stack([y, 0.8 * y + 0.1, y.flip(-1)])
    dts = torch.tensor([dt, 1.5 * dt, 0.7 * dt], dtype=DT64)
    batch = tg.DMP(2, 5, forcing=forcing, batch_shape=(3,)).fit(Y, dt=dts)
    Yr = batch.rollout(100)[0]
    assert Yr.shape == (3, 100, 2)
    for i in range(3):
        one = tg.DMP(2, 5, forcing=forcing).fit(Y[i], dt=float(dts[i]))
        # measured: 0 (wls), 5e-16 (gmr1), 1.5e-14 (gmr2: EM with converged members frozen)
        torch.testing.assert_close(Yr[i], one.rollout(100)[0], atol=1e-12, rtol=0)


@pytest.mark.parametrize("forcing", ["wls", "gmr2"])
def test_batch_of_periodic_dmps_equals_separate(forcing):
    from torch_tpgmm.datasets.dmp import periodic_dataset

    Y = torch.stack([periodic_dataset("clapping", n_periods=2, points_per_period=60, random_state=s)["y"] for s in range(3)])
    dt = periodic_dataset("clapping", n_periods=2, points_per_period=60)["dt"]
    batch = tg.DMP(6, 4, forcing=forcing, periodic=True, batch_shape=(3,)).fit(Y, dt=dt, n_periods=2)
    Yr = batch.rollout(120)[0]
    for i in range(3):
        one = tg.DMP(6, 4, forcing=forcing, periodic=True).fit(Y[i], dt=dt, n_periods=2)
        torch.testing.assert_close(Yr[i], one.rollout(120)[0], atol=1e-12, rtol=0)  # measured: 0


# ----------------------------------------------------------------------------- gradients
def test_gradcheck_rollout_wls_weights_goal_start_tau():
    y, dt = demo_curve(40, 2)
    dmp = tg.DMP(2, 4).fit(y, dt=dt)
    from torch.func import functional_call

    def fn(weights, goal, y0, tau):
        out = functional_call(dmp, {"forcing_weights": weights}, (25,), {"y0": y0, "goal": goal, "tau": tau})
        return out[0], out[1]

    args = (dmp.forcing_weights.detach().clone().requires_grad_(), dmp.goal.clone().requires_grad_(),
            dmp.y0.clone().requires_grad_(), dmp.tau.clone().requires_grad_())
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("forcing", ["gmr1", "gmr2"])
def test_gradcheck_rollout_gmm_parameters(forcing):
    y, dt = demo_curve(40, 2)
    dmp = tg.DMP(2, 3, forcing=forcing).fit(y, dt=dt)
    from torch.func import functional_call

    def fn(logits, means, raw, goal):
        p = {"gmm.logits": logits, "gmm.means": means, "gmm.raw_scale_tril": raw}
        return functional_call(dmp, p, (20,), {"goal": goal})[0]

    args = tuple(t.detach().clone().requires_grad_() for t in
                 (dmp.gmm.logits, dmp.gmm.means, dmp.gmm.raw_scale_tril, dmp.goal))
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_gradcheck_periodic_amplitude_and_wgmr():
    from torch_tpgmm.datasets.dmp import periodic_dataset

    d = periodic_dataset("clapping", n_periods=2, points_per_period=40)
    dmp = tg.DMP(6, 3, forcing="gmr2", periodic=True).fit(d["y"], dt=d["dt"], n_periods=2)
    from torch.func import functional_call

    def fn(means, amplitude, tau):
        return functional_call(dmp, {"gmm.means": means}, (15,), {"amplitude": amplitude, "tau": tau})[0]

    args = (dmp.gmm.means.detach().clone().requires_grad_(), torch.tensor(1.2, dtype=DT64, requires_grad=True),
            dmp.tau.clone().requires_grad_())
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-5, rtol=1e-4)


# ----------------------------------------------------------------------------- periodic
@pytest.mark.parametrize("forcing", ["wls", "gmr1", "gmr2"])
def test_periodic_dmp_reproduces_multi_period_data(forcing):
    from torch_tpgmm.datasets.dmp import periodic_dataset

    d = periodic_dataset("walking")
    y = d["y"]
    dmp = tg.DMP(12, 10, forcing=forcing, periodic=True).fit(y, dt=d["dt"], n_periods=d["n_periods"])
    torch.testing.assert_close(dmp.tau, torch.tensor(d["period"] / (2 * math.pi), dtype=DT64))
    yr = dmp.rollout(y.shape[0])[0]
    assert float((yr - y).pow(2).mean().sqrt()) < 0.3 * float(y.std(0).mean())
    # amplitude r scales the oscillation about the anchor (5.4) once transients decay
    big = dmp.rollout(3 * y.shape[0], amplitude=2.0, y0=dmp.goal + 2 * (dmp.y0 - dmp.goal), yd0=2 * dmp.yd0)[0]
    ref = dmp.rollout(3 * y.shape[0])[0]
    torch.testing.assert_close(big - dmp.goal, 2 * (ref - dmp.goal))


@pytest.mark.parametrize("forcing", ["wls", "gmr1", "gmr2"])
def test_periodic_forcing_continuous_across_boundary(forcing):
    from torch_tpgmm.datasets.dmp import periodic_dataset

    d = periodic_dataset("clapping")
    dmp = tg.DMP(6, 6, forcing=forcing, periodic=True).fit(d["y"], dt=d["dt"], n_periods=d["n_periods"])
    eps = 1e-7
    f = dmp.forcing(torch.tensor([eps, 2 * math.pi - eps, 2 * math.pi, 4 * math.pi + 0.3, 0.3], dtype=DT64))
    scale = float(dmp.forcing(torch.linspace(0, 2 * math.pi, 200, dtype=DT64)).abs().max())
    assert float((f[0] - f[1]).abs().max()) < 1e-5 * scale  # continuous across 0 / 2 pi
    torch.testing.assert_close(f[2], dmp.forcing(torch.zeros(1, dtype=DT64))[0])
    torch.testing.assert_close(f[3], f[4])  # periodic
    if forcing != "wls":
        # the same GMM read by a plain (non-wrapped) GMR jumps at the boundary
        plain = tg.GMM.from_parameters(dmp.gmm.weights, dmp.gmm.means, dmp.gmm.covariances)
        fp = plain.regress(torch.tensor([[eps], [2 * math.pi - eps]], dtype=DT64), [0], list(range(1, 7)))[0]
        assert float((fp[0] - fp[1]).abs().max()) > 100 * float((f[0] - f[1]).abs().max())


# ----------------------------------------------------------------------------- errors
def test_bad_input_raises_value_error_naming_argument():
    y, dt = demo_curve(50, 2)
    dmp = tg.DMP(2, 4, forcing="gmr1")
    with pytest.raises(ValueError, match="y"):
        dmp.fit([y, torch.zeros(50, 3, dtype=DT64)], dt=dt)  # demonstrations of different dimension
    with pytest.raises(ValueError, match="n_dims"):
        dmp.fit(torch.zeros(50, 3, dtype=DT64), dt=dt)
    with pytest.raises(ValueError, match="too short"):
        dmp.fit(y[:2], dt=dt)
    bad = y.clone()
    bad[10, 1] = float("nan")
    with pytest.raises(ValueError, match="y.*NaN"):
        dmp.fit(bad, dt=dt)
    for v in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="dt"):
            dmp.fit(y, dt=v)
    dmp.fit(y, dt=dt)
    with pytest.raises(ValueError, match="dt"):
        dmp.rollout(10, dt=0.0)
    with pytest.raises(ValueError, match="tau"):
        dmp.rollout(10, tau=-1.0)
    with pytest.raises(ValueError, match="goal"):
        dmp.rollout(10, goal=torch.zeros(3, dtype=DT64))
    with pytest.raises(ValueError, match="n_steps"):
        dmp.rollout(0)
    with pytest.raises(ValueError, match="forcing"):
        tg.DMP(2, 3, forcing="lwr")
    with pytest.raises(ValueError, match="alpha_z"):
        tg.DMP(2, 3, alpha_z=-1.0)


# ----------------------------------------------------------------------------- cross-check
def test_cross_check_movement_primitives():
    mp = pytest.importorskip("movement_primitives.dmp")
    from movement_primitives.dmp._dmp import determine_forces

    T, D = 300, 3
    y, _ = demo_curve(T, D)
    execution_time = 1.0
    dt = execution_time / (T - 1)
    t = np.linspace(0, execution_time, T)
    theirs = mp.DMP(n_dims=D, execution_time=execution_time, dt=dt, n_weights_per_dim=20, int_dt=dt / 10)
    theirs.imitate(t, y.numpy())
    alpha_x = theirs.forcing_term.alpha_z
    ours = tg.DMP(D, 20, alpha_z=25.0, beta_z=6.25, alpha_x=alpha_x, wls_solver="global")
    # same target force (5.7) where the finite differences agree (theirs zero the last velocity
    # and acceleration and use first-order differences at the ends)
    F_theirs = determine_forces(t, y.numpy(), np.full(D, 25.0), np.full(D, 6.25), alpha_x, True)[0]
    F_ours = ours.targets(y, dt)["f"].numpy()
    scale = np.abs(F_ours).max()
    assert np.abs(F_theirs[2:-2] - F_ours[2:-2]).max() < 0.05 * scale
    ours.fit(y, dt=dt)
    _, Y_theirs = theirs.open_loop()
    Y_ours = ours.rollout(T, yd0=torch.zeros(D, dtype=DT64))[0].detach().numpy()
    n = min(len(Y_theirs), T)
    err = np.sqrt(((Y_theirs[:n] - Y_ours[:n]) ** 2).mean())
    assert err < 0.02 * float(y.std()), err
