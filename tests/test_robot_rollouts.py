"""Every rollout composes with FK and stays differentiable (issue 12): gradcheck in float64 of
TP-GMR -> FK (local means, Cholesky factors, priors, frames' A and b), DS -> FK, DMP -> FK."""
import math

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.robot import kinematics as K
from torch_tpgmm.robot import skills as RS

pytestmark = pytest.mark.usefixtures("single_thread")
DT = torch.float64


@pytest.fixture(scope="module")
def wam():
    return K.load_robot("wam")


def wam_q0(wam):
    return torch.tensor([0.0, 0.8, 0.0, 1.6, 0.0, 0.6, 0.0], dtype=DT)


def task_tpgmm(wam, seed=0, K_=2):
    """A time-driven task-space TP-GMM [t, x, y, z] with 2 frames near the WAM's workspace."""
    g = torch.Generator().manual_seed(seed)
    P, D = 2, 4
    L = torch.randn(P, K_, D, D, generator=g, dtype=DT) * 0.05
    cov = L @ L.transpose(-1, -2) + 0.02 * torch.eye(D, dtype=DT)
    means = 0.05 * torch.randn(P, K_, D, generator=g, dtype=DT)
    means[..., 0] = torch.linspace(0.2, 0.8, K_, dtype=DT)
    model = tg.TPGMM.from_parameters(torch.full((K_,), 1.0 / K_, dtype=DT), means, cov)
    x0 = wam.positions(wam_q0(wam))
    A = torch.eye(D, dtype=DT).repeat(P, 1, 1)
    A[1, 1:, 1:] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=DT)
    b = torch.zeros(P, D, dtype=DT)
    b[0, 1:], b[1, 1:] = x0, x0 + torch.tensor([0.05, 0.1, -0.05], dtype=DT)
    return model, A, b


def test_tpgmr_fk_gradcheck_wrt_local_parameters_and_frames(wam):
    model, A, b = task_tpgmm(wam)
    t = torch.tensor([[0.3], [0.6]], dtype=DT)
    q0 = wam_q0(wam)
    target = wam.positions(q0) + 0.02

    def loss(logits, means, raw, A_, b_):
        fr = tg.Frames(A_, b_)
        _, _, q, poses = RS.tpgmr_fk_rollout(model, t, fr, wam, [0], [1, 2, 3], space="task", q0=q0,
                                            parameters={"logits": logits, "means": means, "raw_scale_tril": raw})
        return ((poses[..., :3, 3] - target) ** 2).sum(-1) + 0.1 * poses[..., 0, 0]

    args = [x.detach().clone().requires_grad_(True) for x in (model.logits, model.means, model.raw_scale_tril, A, b)]
    assert torch.autograd.gradcheck(loss, args, atol=1e-6, rtol=1e-5)
    # the model's own parameters are untouched by the functional call
    assert torch.equal(model.means, args[1].detach())
    # and the result equals the plain call
    fr = tg.Frames(A, b)
    ref = RS.tpgmr_fk_rollout(model, t, fr, wam, [0], [1, 2, 3], space="task", q0=q0)
    assert torch.allclose(loss(*[a.detach() for a in args]),
                          ((ref[3][..., :3, 3] - target) ** 2).sum(-1) + 0.1 * ref[3][..., 0, 0], atol=1e-14)


def test_task_to_joint_tracks_and_task_covariance(wam):
    q0 = wam_q0(wam)
    x0 = wam.positions(q0)
    s = torch.linspace(0, 1, 30, dtype=DT)[:, None]
    x = x0 + s * torch.tensor([0.1, -0.1, 0.05], dtype=DT)
    q = RS.task_to_joint(wam, x, q0, iterations=3)
    assert float((wam.positions(q) - x).norm(dim=-1).max()) < 1e-8
    # Sigma_x = J Sigma_q J^T: for a small joint Gaussian, compare with sampled FK (independent)
    Sq = torch.diag(torch.full((7,), 1e-6, dtype=DT))
    Sx = RS.task_covariance(wam, q0, Sq)
    g = torch.Generator().manual_seed(0)
    qs = q0 + torch.randn(20000, 7, generator=g, dtype=DT) * 1e-3
    xs = wam.positions(qs, limits="ignore")
    emp = torch.cov(xs.T)
    assert float((Sx - emp).abs().max()) < 0.05 * float(Sx.abs().max())   # sampling error ~1e-2 relative
    with pytest.raises(ValueError, match="q0"):
        RS.tpgmr_fk_rollout(task_tpgmm(wam)[0], s, tg.Frames(*task_tpgmm(wam)[1:]), wam, [0], [1, 2, 3])


def test_joint_space_tpgmr_fk_gradcheck():
    coman = K.load_robot("coman")
    g = torch.Generator().manual_seed(1)
    P, K_, D = 2, 2, 9
    L = torch.randn(P, K_, D, D, generator=g, dtype=DT) * 0.1
    cov = L @ L.transpose(-1, -2) + 0.05 * torch.eye(D, dtype=DT)
    means = 0.2 * torch.randn(P, K_, D, generator=g, dtype=DT)
    model = tg.TPGMM.from_parameters(torch.tensor([0.4, 0.6], dtype=DT), means, cov)
    A = torch.eye(D, dtype=DT).repeat(P, 1, 1) + 0.05 * torch.randn(P, D, D, generator=g, dtype=DT)
    A[:, 0, :], A[:, :, 0] = 0.0, 0.0
    A[:, 0, 0] = 1.0
    b = 0.1 * torch.randn(P, D, generator=g, dtype=DT)
    b[:, 0] = 0.0
    t = torch.tensor([[0.1], [0.5]], dtype=DT)

    def loss(logits, means_, raw, A_, b_):
        _, _, q, poses = RS.tpgmr_fk_rollout(model, t, tg.Frames(A_, b_), coman, [0], list(range(1, 9)),
                                            space="joint",
                                            parameters={"logits": logits, "means": means_, "raw_scale_tril": raw})
        return RS.hand_distance_loss(poses, 0.2) + poses[..., 0, 2, 3].sum()

    args = [x.detach().clone().requires_grad_(True) for x in (model.logits, model.means, model.raw_scale_tril, A, b)]
    assert torch.autograd.gradcheck(loss, args, atol=1e-6, rtol=1e-5)


def test_ds_rollout_fk_gradcheck(wam):
    from torch_tpgmm.dynamics import SpringDamperSystem
    model, A, b = task_tpgmm(wam, seed=2)
    sys_ = SpringDamperSystem(model, n_inputs=1, kP=50.0, precision_range=(1.0, 1e3))
    q0 = wam_q0(wam)
    fr = tg.Frames(A, b)
    x_start = wam.positions(q0)

    def loss(means, A_, b_):
        r, q, poses = RS.ds_fk_rollout(sys_, wam, 4, 0.05, tg.Frames(A_, b_), q0, x0=x_start,
                                       parameters={"model.means": means})
        return (poses[..., :3, 3] ** 2).sum() + (q ** 2).sum()

    args = [x.detach().clone().requires_grad_(True) for x in (model.means, A, b)]
    assert torch.autograd.gradcheck(loss, args, atol=1e-6, rtol=1e-5)
    r, q, poses = RS.ds_fk_rollout(sys_, wam, 4, 0.05, fr, q0, x0=x_start)
    assert torch.allclose(poses[..., :3, 3], r.x, atol=1e-3)      # the arm follows the DS


def test_dmp_fk_gradcheck(wam):
    n = 7
    tt = torch.linspace(0, 1, 40, dtype=DT)[:, None]
    q0 = wam_q0(wam)
    demo = q0 + 0.3 * torch.sin(math.pi * tt) * torch.linspace(0.5, 1.0, n, dtype=DT) + 0.2 * tt
    dmp = tg.DMP(n, 6, forcing="wls").to(DT)
    dmp.fit(demo, 0.025)

    def loss(w, goal):
        q, poses = RS.dmp_fk_rollout(dmp, wam, 12, 0.1, goal=goal, parameters={"forcing_weights": w})
        return (poses[..., 6, :3, 3] ** 2).sum() + poses[..., -1, 2, 3]

    args = [dmp.forcing_weights.detach().clone().requires_grad_(True), demo[-1].clone().requires_grad_(True)]
    assert torch.autograd.gradcheck(loss, args, atol=1e-6, rtol=1e-5)


def test_gmr_mean_is_the_library_conditional_mixture():
    from torch_tpgmm.mixtures.gmr import regress
    g = torch.Generator().manual_seed(3)
    K_, D = 3, 4
    L = torch.randn(K_, D, D, generator=g, dtype=DT)
    cov = L @ L.transpose(-1, -2) + 0.1 * torch.eye(D, dtype=DT)
    means = torch.randn(K_, D, generator=g, dtype=DT)
    w = torch.tensor([0.2, 0.3, 0.5], dtype=DT)
    x = torch.randn(10, 1, generator=g, dtype=DT)
    m = RS.gmr_mean(w, means, cov, x, [0], [1, 2, 3])
    assert torch.allclose(m, regress(w, means, cov, x, [0], [1, 2, 3])[0], atol=1e-13)
    # one Gaussian: the Gaussian conditional (Appendix B), independent closed form
    m1 = RS.gmr_mean(torch.ones(1, dtype=DT), means[:1], cov[:1], x, [0], [1, 2, 3])
    ref = means[0, 1:] + (x - means[0, 0]) * (cov[0, 1:, 0] / cov[0, 0, 0])
    assert torch.allclose(m1, ref, atol=1e-13)
