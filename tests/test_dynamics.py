"""Statistical dynamical systems (3.14)-(3.19): attractors, stiffness, pushes, bimanual coupling."""
import math
import warnings

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.datasets.bimanual import FRAME_NAMES, clapping_task
from torch_tpgmm.dynamics.bimanual import BimanualSystem
from torch_tpgmm.dynamics import (SpringDamperSystem, attractor_path, demonstration_attractors, push,
                                  stiffness_from_covariance)
from torch_tpgmm.exceptions import ConvergenceWarning

DT = 0.01


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def demo():
    return clapping_task(n_demos=5, n_steps=200, dt=DT, random_state=0)


def _flat(fr, M, T):
    return tg.Frames(fr.A.reshape(M * T, *fr.A.shape[2:]), fr.b.reshape(M * T, *fr.b.shape[2:]))


@pytest.fixture(scope="module")
def one_hand(demo):
    """The left hand alone, with the box and torso frames (time-driven, [t, y])."""
    M, T = demo.n_demos, demo.n_steps
    t = demo.t.expand(M, T).reshape(-1, 1)
    return SpringDamperSystem.from_demonstrations(t, demo.x_left.reshape(-1, 2), _flat(demo.fixed_frames(), M, T),
                                                  lengths=demo.lengths, dt=DT, n_components=10)


@pytest.fixture(scope="module")
def bimanual(demo):
    M, T = demo.n_demos, demo.n_steps
    t = demo.t.expand(M, T).reshape(-1, 1)
    # a hand's TP-GMM (K = 10) needs more than 100 iterations: it converges with the default max_iter
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        system = BimanualSystem.from_demonstrations(t, demo.x_left.reshape(-1, 2), demo.x_right.reshape(-1, 2),
                                                    _flat(demo.fixed_frames(), M,
                                                          T), lengths=demo.lengths, dt=DT, n_components=10)
    assert system.left.model.converged_ and system.right.model.converged_
    assert max(system.left.model.n_iter_, system.right.model.n_iter_) > 100
    return system


# ----------------------------------------------------------------------------- pieces
def test_attractor_path_inverts_the_spring_damper():
    t = DT * torch.arange(300, dtype=torch.float64)
    x = torch.stack([torch.sin(2 * t), 0.5 * torch.cos(3 * t)], -1)
    xd = torch.stack([2 * torch.cos(2 * t), -1.5 * torch.sin(3 * t)], -1)
    xdd = torch.stack([-4 * torch.sin(2 * t), -4.5 * torch.cos(3 * t)], -1)
    kP, kV = 100.0, 20.0
    y = attractor_path(x, xd, xdd, kP, kV)
    # independent reference: the attractor of these curves worked out by hand,
    # y = x + (x'' + kV x') / kP, e.g. sin 2t + (-4 sin 2t + 2 kV cos 2t) / kP (measured 2e-16)
    y_ref = torch.stack([torch.sin(2 * t) + (-4 * torch.sin(2 * t) + 2 * kV * torch.cos(2 * t)) / kP,
                         0.5 * torch.cos(3 * t) + (-4.5 * torch.cos(3 * t) - 1.5 * kV * torch.sin(3 * t)) / kP], -1)
    assert (y - y_ref).abs().max() < 1e-14
    # from positions only (finite differences, O(dt^2)), two demonstrations: measured 4.7e-5
    y2, xd2, xdd2 = demonstration_attractors(torch.cat([x, x]), lengths=[300, 300], dt=DT, kP=kP, kV=kV)
    assert (y2[5:295] - y[5:295]).abs().max() < 1e-4
    assert (y2[305:595] - y[5:295]).abs().max() < 1e-4
    xx = x.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda a: attractor_path(a, xd, xdd, kP, kV), (xx,))


def test_stiffness_mapping_bounded_and_monotone():
    g = torch.Generator().manual_seed(0)
    B = torch.randn(50, 3, 3, generator=g, dtype=torch.float64)
    cov = B @ B.transpose(-1, -2) * torch.logspace(-4, 1, 50, dtype=torch.float64)[:, None, None] + 1e-6 * torch.eye(3)
    lam = 1 / torch.linalg.eigvalsh(cov)
    rng = (float(lam.min()) * 2, float(lam.max()) / 2)  # some eigenvalues fall outside: clamped
    for mapping in ("log", "linear"):
        K = stiffness_from_covariance(cov, 10.0, 400.0, rng, mapping)
        assert torch.allclose(K, K.transpose(-1, -2))
        k = torch.linalg.eigvalsh(K)
        assert k.min() >= 10.0 - 1e-9 and k.max() <= 400.0 + 1e-9
    # isotropic covariances: stiffness increases with precision; log mapping: middle -> geometric mean
    scales = torch.logspace(-3, 1, 9, dtype=torch.float64)
    iso = scales[:, None, None] * torch.eye(2, dtype=torch.float64)
    K = stiffness_from_covariance(iso, 50.0, 200.0, (1 / scales.max(), 1 / scales.min()))
    kk = K[:, 0, 0]
    assert (kk[1:] < kk[:-1]).all()  # larger covariance -> softer
    assert math.isclose(float(kk[4]), 100.0, rel_tol=1e-9)
    # closed form: Sigma = R diag(sigma) R^T with a known rotation R; K = R diag(k) R^T with
    # k = kmin (kmax / kmin)^s (log) or kmin + (kmax - kmin) s (linear), s from 1 / sigma in
    # the range, computed here with Python floats (no eigendecomposition)
    th = 0.7
    R = torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]], dtype=torch.float64)
    sig = (0.02, 0.5)  # precisions 50 and 2
    S = R @ torch.diag(torch.tensor(sig, dtype=torch.float64)) @ R.T
    lo, hi = 1.0, 100.0
    for mapping in ("log", "linear"):
        if mapping == "log":
            k = [10.0 * (400.0 / 10.0) ** ((math.log(1 / v) - math.log(lo)) / (math.log(hi) - math.log(lo))) for v in sig]
        else:
            k = [10.0 + 390.0 * (1 / v - lo) / (hi - lo) for v in sig]
        K_ref = R @ torch.diag(torch.tensor(k, dtype=torch.float64)) @ R.T
        K = stiffness_from_covariance(S, 10.0, 400.0, (lo, hi), mapping)
        assert (K - K_ref).abs().max() < 1e-12, mapping
    c = (B[:4] @ B[:4].transpose(-1, -2) + torch.eye(3, dtype=torch.float64)).requires_grad_()
    lam = 1 / torch.linalg.eigvalsh(c.detach())
    rng = (float(lam.min()) / 2, float(lam.max()) * 2)  # inside: no clamping at the check
    assert torch.autograd.gradcheck(lambda c: stiffness_from_covariance(c, 10.0, 400.0, rng), (c,))


def test_push_builder():
    u = push(100, DT, 0.2, 0.05, [1.0, -2.0], dtype=torch.float64)
    assert u.shape == (100, 2) and int((u[:, 0] != 0).sum()) == 5 and float(u[20, 1]) == -2.0
    assert push(10, DT, 0.0, 0.02, torch.ones(4, 3)).shape == (4, 10, 3)


# ----------------------------------------------------------------------------- one hand
def test_push_then_return_to_the_learned_path(demo, one_hand):
    T = demo.n_steps
    fr = demo.fixed_frames()[1]  # a demonstrated situation (box path of demo 1)
    x0 = demo.x_left[:, 0].mean(0)
    free = one_hand.rollout(T, DT, fr, x0=x0)
    # the learned path: within the demonstrations' spread of the mean path
    dev = (free.x - demo.x_left.mean(0)).norm(dim=-1).max()
    spread = (demo.x_left - demo.x_left.mean(0)).norm(dim=-1).max()
    assert dev < spread  # measured 0.038 vs 0.079
    u = push(T, DT, 0.5, 0.1, [8.0, 0.0], dtype=torch.float64)  # 0.8 m/s of velocity change
    pushed = one_hand.rollout(T, DT, fr, x0=x0, perturbation=u)
    dist = (pushed.x - free.x).norm(dim=-1)
    assert float(dist[:51].detach().max()) == 0.0  # identical before the push
    peak = float(dist.max())
    assert peak > 0.02  # measured 0.030 (at t = 0.66 s)
    assert float(dist[110:].max()) < 0.2 * peak  # 0.5 s after the push ended: measured 0.0049
    assert float(dist[-1]) < 0.01 * peak  # measured 6e-5
    assert torch.isfinite(pushed.stiffness).all()
    k = torch.linalg.eigvalsh(pushed.stiffness)
    assert k.min() >= one_hand.kP_min - 1e-9 and k.max() <= one_hand.kP_max + 1e-9


def test_batched_rollouts_match_single_ones(demo, one_hand):
    T = 60
    fr = demo.fixed_frames()[2][:T]
    g = torch.Generator().manual_seed(1)
    acc = 5 * torch.randn(8, 2, generator=g, dtype=torch.float64)
    U = push(T, DT, 0.1, 0.1, acc, dtype=torch.float64)
    x0 = demo.x_left[2, 0] + 0.01 * torch.randn(8, 2, generator=g, dtype=torch.float64)
    batch = one_hand.rollout(T, DT, fr, x0=x0, perturbation=U, substeps=2)
    assert batch.x.shape == (8, T, 2) and batch.stiffness.shape == (T, 2, 2)
    for r in (0, 5):
        single = one_hand.rollout(T, DT, fr, x0=x0[r], perturbation=U[r], substeps=2)
        assert torch.allclose(single.x, batch.x[r], atol=1e-12, rtol=0)
    X, _, _ = one_hand.integrate(batch.attractor, batch.stiffness, DT, x0=x0, perturbation=U, substeps=2)
    assert torch.equal(X, batch.x)
    with pytest.raises(ValueError, match="stiffness"):
        one_hand.integrate(batch.attractor, batch.stiffness[:-1], DT)
    # one frame set per rollout: frames (R, T)
    per = demo.fixed_frames()[:3, :T]
    many = one_hand.rollout(T, DT, per)
    assert many.x.shape == (3, T, 2)
    assert torch.allclose(many.x[2], one_hand.rollout(T, DT, per[2]).x, atol=1e-12, rtol=0)


def test_time_invariant_tracking_of_an_object():
    """[o, y]: the hand keeps an offset from an object, driven by the object's position, not time."""
    g = torch.Generator().manual_seed(2)
    M, T = 6, 300
    u = torch.linspace(0, 1, T, dtype=torch.float64)
    offset = torch.tensor([0.1, -0.05], dtype=torch.float64)
    starts = torch.rand(M, 2, generator=g, dtype=torch.float64) - 0.5
    ends = torch.rand(M, 2, generator=g, dtype=torch.float64) - 0.5
    s = (10 * u**3 - 15 * u**4 + 6 * u**5)[None, :, None]
    o = starts[:, None] + (ends - starts)[:, None] * s  # (M, T, 2)
    x = o + offset + 0.002 * torch.randn(M, T, 2, generator=g, dtype=torch.float64)
    frames = tg.Frames.identity(4, 1, dtype=torch.float64)  # the robot frame, on [o, y]
    sys = SpringDamperSystem.from_demonstrations(o.reshape(-1, 2), x.reshape(-1, 2), frames.expand(M * T),
                                                 lengths=[T] * M, dt=DT, n_components=1, kP=400.0)
    assert sys.n_inputs == 2 and sys.output_dims == [2, 3]
    # a new object path (a circle inside the demonstrated region), then pushed
    o_new = torch.stack([0.2 * torch.cos(3 * u), 0.2 * torch.sin(3 * u)], -1)
    free = sys.rollout(T, DT, frames, inputs=o_new, x0=o_new[0] + offset)
    assert float((free.attractor - (o_new + offset)).norm(dim=-1).max()) < 0.03  # measured 0.020
    err = (free.x - (o_new + offset)).norm(dim=-1)
    assert float(err.mean()) < 0.05  # the mass lags the moving attractor by ~ v kV / kP: measured 0.035
    pushed = sys.rollout(T, DT, frames, inputs=o_new, x0=o_new[0] + offset,
                         perturbation=push(T, DT, 1.0, 0.1, [0.0, 10.0], dtype=torch.float64))
    dist = (pushed.x - free.x).norm(dim=-1)
    assert float(dist.max()) > 0.01 and float(dist[-1]) < 0.01 * float(dist.max())  # measured 0.014, 3e-7
    with pytest.raises(ValueError, match="inputs"):
        sys.rollout(T, DT, frames)


# ----------------------------------------------------------------------------- bimanual
def test_box_irrelevant_other_hand_relevant(demo, bimanual):
    assert FRAME_NAMES == ("box", "torso", "other hand")
    for hand, system in (("left", bimanual.left), ("right", bimanual.right)):
        frames = demo.hand_frames(hand)
        for m in range(demo.n_demos):
            with torch.no_grad():
                imp = system.model.frame_importance(demo.t[:, None], frames[m], [0], [1, 2])
            assert float(imp[:, 0].max()) < 0.01  # box: measured < 1e-6
            assert float(imp[:, 2].mean()) > 0.9  # other hand: measured ~0.9999
            assert (imp[:, 2] > imp[:, 1]).all()


def test_hands_stay_coupled_and_adapt_to_a_push(demo, bimanual):
    T = demo.n_steps
    new = clapping_task(n_demos=1, random_state=11).fixed_frames()[0]  # a box path never demonstrated
    left, right = bimanual.rollout(T, DT, frames=new)
    sep = (right.x - left.x).norm(dim=-1)
    sep_demo = (demo.x_right - demo.x_left).norm(dim=-1)  # (M, T)
    amplitude = float(sep_demo.mean(0).max() - sep_demo.mean(0).min())
    sep_err = float((sep - sep_demo.mean(0)).pow(2).mean().sqrt())
    assert sep_err < 0.06 * amplitude  # measured ~0.013 for an amplitude of 0.34
    assert float((sep - sep_demo.mean(0)).abs().max()) < 0.1 * amplitude
    # the clap: hands close to the demonstrated minimum distance
    assert abs(float(sep.min()) - float(sep_demo.mean(0).min())) < 0.03
    # push the right hand sideways; the left hand follows it, the distance profile recovers
    u = push(T, DT, 0.5, 0.1, [6.0, 0.0], dtype=torch.float64)
    pl, pr = bimanual.rollout(T, DT, frames=new, perturbation_right=u)
    dr = (pr.x - right.x).norm(dim=-1)
    dl = (pl.x - left.x).norm(dim=-1)
    assert float(dr[:51].max()) == 0.0 and float(dl[:51].max()) == 0.0  # identical before the push
    assert float(dr.max()) > 0.015  # measured 0.023
    assert float(dl[-1]) > 0.5 * float(dr[-1])  # the other hand adapted (coupling): measured 0.0125 vs 0.0125
    sep_p = (pr.x - pl.x).norm(dim=-1)
    dsep = (sep_p - sep).abs()
    assert float(dsep[-1]) < 0.2 * float(dsep.max())  # relative motion restored: measured 2e-7 vs 0.019
    assert float(dsep.max()) < float(dr.max())  # the left hand moved with the pushed one


def test_bimanual_batched_rollouts(demo, bimanual):
    T = 40
    fr = demo.fixed_frames()[0][:T]
    x0l = demo.x_left[:, 0]  # 5 rollouts, each from one demonstration's start
    x0r = demo.x_right[:, 0]
    left, right = bimanual.rollout(T, DT, frames=fr, x0_left=x0l, x0_right=x0r)
    assert left.x.shape == (5, T, 2) and right.stiffness.shape == (5, T, 2, 2)
    l1, r1 = bimanual.rollout(T, DT, frames=fr, x0_left=x0l[3], x0_right=x0r[3])
    assert torch.allclose(l1.x, left.x[3], atol=1e-12, rtol=0) and torch.allclose(r1.x, right.x[3], atol=1e-12, rtol=0)
    eye = torch.eye(2, dtype=torch.float64).expand(T, 2, 2)
    l2, r2 = bimanual.rollout(T, DT, frames=fr, x0_left=x0l[3], x0_right=x0r[3], rotation_left=eye, rotation_right=eye)
    assert torch.allclose(l2.x, l1.x, atol=1e-12, rtol=0) and torch.allclose(r2.x, r1.x, atol=1e-12, rtol=0)
    # importance along a reproduction, from the other hand's recorded path
    fr_l = bimanual.frames_along(r1, fr)
    imp = bimanual.left.model.frame_importance(demo.t[:T, None], fr_l, [0], [1, 2])
    assert imp.shape == (T, 3) and float(imp[:, 0].max()) < 0.01


def test_float32(demo):
    M, T = 3, 100
    d = clapping_task(n_demos=M, n_steps=T, dtype=torch.float32, random_state=3)
    t = d.t.expand(M, T).reshape(-1, 1)
    fr = d.fixed_frames()
    sys = SpringDamperSystem.from_demonstrations(t, d.x_left.reshape(-1, 2), _flat(fr, M, T), lengths=d.lengths,
                                                 dt=DT, n_components=5)
    r = sys.rollout(T, DT, fr[0], perturbation=push(T, DT, 0.3, 0.05, [3.0, 0.0], dtype=torch.float32))
    assert r.x.dtype == torch.float32 and torch.isfinite(r.x).all()


def test_bad_input(demo, one_hand, bimanual):
    T = 20
    fr = demo.fixed_frames()[0][:T]
    with pytest.raises(ValueError, match="kP"):
        SpringDamperSystem(one_hand.model, kP=-1.0)
    with pytest.raises(ValueError, match="kP_min"):
        SpringDamperSystem(one_hand.model, kP_min=500.0, kP_max=100.0)
    with pytest.raises(ValueError, match="model"):
        SpringDamperSystem("not a model")
    with pytest.raises(ValueError, match="n_inputs"):
        SpringDamperSystem(one_hand.model, n_inputs=3)
    with pytest.raises(ValueError, match="stiffness"):
        SpringDamperSystem(one_hand.model, stiffness="stiff")
    with pytest.raises(ValueError, match="dt"):
        one_hand.rollout(T, 0.5, fr)
    with pytest.raises(ValueError, match="dt"):
        one_hand.rollout(T, -0.01, fr)
    with pytest.raises(ValueError, match="perturbation"):
        one_hand.rollout(T, DT, fr, perturbation=torch.zeros(T + 1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="x0"):
        one_hand.rollout(T, DT, fr, x0=torch.tensor([float("nan"), 0.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="inputs"):
        one_hand.rollout(T, DT, fr, inputs=torch.zeros(T + 2, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="kP"):
        attractor_path(torch.zeros(3), torch.zeros(3), torch.zeros(3), 0.0, 1.0)
    with pytest.raises(ValueError, match="xd"):
        attractor_path(torch.zeros(3), torch.zeros(2), torch.zeros(3), 1.0, 1.0)
    with pytest.raises(ValueError, match="lengths"):
        demonstration_attractors(torch.zeros(10, 2), lengths=[5, 4], dt=DT, kP=1.0, kV=1.0)
    with pytest.raises(ValueError, match="precision_range"):
        stiffness_from_covariance(torch.eye(2), 1.0, 2.0, (0.0, 1.0))
    with pytest.raises(ValueError, match="frames"):
        bimanual.rollout(T, DT, frames=demo.hand_frames("left")[0][:T])  # 3 frames: the other hand is added
    with pytest.raises(ValueError, match="perturbation_left"):
        bimanual.rollout(T, DT, frames=fr, perturbation_left=torch.zeros(T, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="right"):
        BimanualSystem(one_hand, "x")
    out = one_hand.rollout(T, DT, fr, perturbation=push(T, DT, 0.0, 0.2, [1e3, 0.0], dtype=torch.float64))
    assert torch.isfinite(out.x).all()


def test_exports_and_gradcheck_of_rollouts(demo, one_hand, bimanual):
    assert tg.SpringDamperSystem is SpringDamperSystem
    T = 6
    fr = demo.fixed_frames()[0][:T]
    x0 = demo.x_left[0, 0].clone().requires_grad_()
    u = (0.5 * torch.ones(T, 2, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda x0, u: one_hand.rollout(T, DT, fr, x0=x0, perturbation=u).x, (x0, u))
    xl = demo.x_left[0, 0].clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda xl: torch.cat([r.x for r in bimanual.rollout(4, DT, frames=fr[:4], x0_left=xl)], -1), (xl,))
