"""Differentiable rollouts through the robots, gradchecks, and the two fine-tuning scripts."""
import importlib.util
from pathlib import Path

import pytest
import torch

from torch_tpgmm.robot import kinematics as K
from torch_tpgmm.robot.skills import (JointSkill, finetune, gmr_fk_rollout, hand_distance_loss, joint_limit_penalty,
                                      via_point_loss)

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("single_thread")


def small_gmm_params(n, K_=2, b=(), seed=0):
    g = torch.Generator().manual_seed(seed)
    D = n + 1
    w = torch.softmax(torch.randn(*b, K_, generator=g, dtype=torch.float64), -1)
    mu = torch.randn(*b, K_, D, generator=g, dtype=torch.float64) * 0.3
    mu[..., 0] = torch.linspace(0.2, 0.8, K_, dtype=torch.float64)
    A = torch.randn(*b, K_, D, D, generator=g, dtype=torch.float64) * 0.2
    cov = A @ A.transpose(-1, -2) + 0.05 * torch.eye(D, dtype=torch.float64)
    return w, mu, cov


@pytest.mark.parametrize("name", ["wam", "coman"])
def test_gradcheck_gmr_fk_loss(name):
    robot = K.load_robot(name)
    w, mu, cov = small_gmm_params(robot.n_joints)
    t = torch.linspace(0, 1, 5, dtype=torch.float64)
    target = torch.tensor([0.3, 0.1, 0.4], dtype=torch.float64)

    def loss(w, mu, cov):
        cov = 0.5 * (cov + cov.transpose(-1, -2))
        q, poses = gmr_fk_rollout(w, mu, cov, t, robot)
        p = poses[..., :3, 3]
        if name == "coman":
            return hand_distance_loss(poses, 0.2) + (p[..., 2, :, :] ** 2).sum()
        return via_point_loss(poses, 2, target) + (p ** 2).sum() * 1e-2
    assert torch.autograd.gradcheck(loss, tuple(x.clone().requires_grad_(True) for x in (w, mu, cov)))


def test_gradcheck_through_gmm_module_parameters():
    from torch_tpgmm.mixtures.gmm import GMM
    robot = K.load_robot("wam")
    w, mu, cov = small_gmm_params(7, K_=3)
    gmm = GMM.from_parameters(w, mu, cov)
    skill = JointSkill(gmm, robot, torch.linspace(0, 1, 4, dtype=torch.float64))
    names = [n for n, _ in skill.named_parameters()]
    assert set(names) == {"gmm.logits", "gmm.means", "gmm.raw_scale_tril"}
    params = dict(skill.named_parameters())

    def f(logits, means, raw):
        out = torch.func.functional_call(skill, {"gmm.logits": logits, "gmm.means": means,
                                                 "gmm.raw_scale_tril": raw}, ())
        return via_point_loss(out[1], 1, torch.tensor([0.4, 0.0, 0.5], dtype=torch.float64))
    args = tuple(params[k].detach().clone().requires_grad_(True)
                 for k in ("gmm.logits", "gmm.means", "gmm.raw_scale_tril"))
    assert torch.autograd.gradcheck(f, args)


def test_batched_rollout_shapes_and_backward():
    robot = K.load_robot("wam")
    w, mu, cov = small_gmm_params(7, K_=4, b=(8,))
    mu.requires_grad_(True)
    t = torch.linspace(0, 1, 50, dtype=torch.float64)
    q, poses = gmr_fk_rollout(w, mu, cov, t, robot)
    assert q.shape == (8, 50, 7) and poses.shape == (8, 50, 4, 4)
    poses[..., :3, 3].square().sum().backward()
    assert mu.grad is not None and bool(torch.isfinite(mu.grad).all())
    c = K.load_robot("coman")
    q, poses = gmr_fk_rollout(*small_gmm_params(8, K_=3, b=(2, 3)), t, c)
    assert poses.shape == (2, 3, 50, 2, 4, 4)


def test_joint_limit_penalty_and_finetune_reduces_loss():
    from torch_tpgmm.mixtures.gmm import GMM
    robot = K.load_robot("wam")
    lo, hi = robot.joint_limits()
    q = torch.stack([lo - 0.1, hi + 0.2, (lo + hi) / 2])[None]
    assert float(joint_limit_penalty(q, robot)) == pytest.approx((7 * 0.01 + 7 * 0.04) / 3)
    t = torch.linspace(0, 1, 30, dtype=torch.float64)
    qs = 0.2 * torch.sin(3 * t[:, None] + torch.arange(7)) + torch.tensor([0, 0.8, 0, 1.6, 0, 0.6, 0.0])
    gmm = GMM(4, 8, dtype=torch.float64, init="kbins").fit(torch.cat([t[:, None], qs], 1))
    skill = JointSkill(gmm, robot, t)
    via = skill()[1][15, :3, 3].detach() + 0.03
    hist = finetune(skill, lambda q, p: via_point_loss(p, 15, via), steps=80, lr=2e-2, reg_weight=1e-3)
    assert hist.reduction > 0.9


def test_finetune_rejects_non_finite_objective_and_bad_arguments():
    from torch_tpgmm.mixtures.gmm import GMM
    robot = K.load_robot("wam")
    t = torch.linspace(0, 1, 20, dtype=torch.float64)
    qs = 0.2 * torch.sin(3 * t[:, None] + torch.arange(7)) + torch.tensor([0, 0.8, 0, 1.6, 0, 0.6, 0.0])
    skill = JointSkill(GMM(3, 8, dtype=torch.float64).fit(torch.cat([t[:, None], qs], 1)), robot, t)
    before = [p.detach().clone() for p in skill.parameters()]
    with pytest.raises(ValueError, match="task_loss"):
        finetune(skill, lambda q, p: (q * float("nan")).sum(), steps=5)
    assert all(torch.equal(a, p) for a, p in zip(before, skill.parameters()))  # no NaN step taken
    with pytest.raises(ValueError, match="lr"):
        finetune(skill, lambda q, p: q.sum(), steps=5, lr=0.0)
    with pytest.raises(ValueError, match="steps"):
        finetune(skill, lambda q, p: q.sum(), steps=-1)
    assert finetune(skill, lambda q, p: q.sum() * 0, steps=2).reduction == 0.0


@pytest.mark.parametrize("forcing", ["wls", "gmr2"])
def test_dmp_fk_gradcheck(forcing):
    """DMP (5.1)-(5.3) rollout in joint space -> FK -> task loss: gradients w.r.t. the forcing
    parameters (WLS weights / the GMR2 GMM's means) and the goal."""
    import torch_tpgmm.dmp as dmp_mod

    from torch_tpgmm.robot.skills import dmp_fk_rollout
    robot = K.load_robot("wam")
    dt = 0.02
    s = torch.linspace(0, 1, 40, dtype=torch.float64)[:, None]
    demo = (torch.tensor([0, 0.8, 0, 1.6, 0, 0.6, 0.0], dtype=torch.float64)
            + 0.3 * s * s * (3 - 2 * s) + 0.05 * torch.sin(6 * s))
    dmp = dmp_mod.DMP(7, 4, forcing=forcing, dtype=torch.float64)
    dmp.fit(demo, dt=dt)
    target = torch.tensor([0.4, 0.1, 0.5], dtype=torch.float64)
    pname = "forcing_weights" if forcing == "wls" else "gmm.means"
    p0 = dict(dmp.named_parameters())[pname].detach().clone()

    def loss(param, goal):
        y, _, _ = torch.func.functional_call(dmp, {pname: param}, (15, dt), {"y0": demo[0], "goal": goal})
        poses = robot.forward_kinematics(y, limits="ignore")
        return ((poses[..., -1, :3, 3] - target) ** 2).sum() + 1e-2 * (poses[..., :3, 3] ** 2).sum()
    assert torch.autograd.gradcheck(loss, (p0.requires_grad_(True), demo[-1].clone().requires_grad_(True)))
    q, poses = dmp_fk_rollout(dmp, robot, 15, dt, y0=demo[0], goal=demo[-1])
    assert q.shape == (15, 7) and poses.shape == (15, 4, 4)


def _load_example(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# (script, metric, bound, stated bound on the drop of the demonstrations' mean log-likelihood)
@pytest.mark.parametrize("name,key,bound,ll_drop", [
    ("finetune_wam", "pybullet_via_error_after_m", 0.005, 5.0),
    ("finetune_coman", "pybullet_max_distance_error_after_m", 0.005, 60.0),
    ("finetune_dmp_wam", "pybullet_via_error_after_m", 0.005, 10.0),
])
def test_finetune_scripts(tmp_path, name, key, bound, ll_drop):
    m = _load_example(name).run(out=tmp_path, quick=True)
    print(name, {k: v for k, v in m.items() if not isinstance(v, str)})
    assert m["loss_reduction"] >= 0.9
    assert m[key] < bound
    assert m["demo_log_likelihood_drop"] < ll_drop
    assert (tmp_path / f"{name}.png").is_file() and (tmp_path / "metrics.json").is_file()
    if name == "finetune_coman":
        assert m["pybullet_max_joint_limit_violation_rad"] < 1e-3


def test_finetune_tpgmm_sweeping_obstacle(tmp_path):
    """The dust-sweeping TP-GMM (P = 4, K = 6) fine-tuned around a ball on the broom's approach to dust 1;
    validated by the task's impedance execution in PyBullet in new situations."""
    m = _load_example("finetune_tpgmm_wam").run(out=tmp_path, quick=True)
    print({k: v for k, v in m.items() if not isinstance(v, (str, list, dict))})
    assert m["loss_reduction"] >= 0.9
    assert m["pybullet_min_clearance_before_m"] < 0                         # the ball is in the way
    assert min(m["pybullet_clearance_after_per_situation_m"]) > 0           # every new situation
    # the task's success test (the dust in the pan, read from PyBullet): fine-tuning keeps
    # every success of the skill before it
    assert all(a for a, b in zip(m["success_after"], m["success_before"]) if b) and any(m["success_after"])
    assert m["demo_log_likelihood_drop"] < 1.0
    assert (tmp_path / "finetune_tpgmm_wam.png").is_file() and (tmp_path / "metrics.json").is_file()
    # the impedance execution follows its attractor in every test situation, before and after
    # (candidates where the skill before fine-tuning cannot be executed are not test situations:
    # counted in the metrics, at most one per wanted situation in quick mode)
    assert m["all_followed"] and m["pybullet_tracking_rms_after_m"] < 0.01
    assert m["n_test_candidates_not_executable_before"] <= m["n_test_situations"]
    assert len(m["pybullet_clearance_after_per_situation_m"]) == m["n_test_situations"] == 3


def test_gmr_mean_equals_regress_mean():
    from torch_tpgmm.mixtures.gmr import regress
    from torch_tpgmm.robot.skills import gmr_mean
    w, mu, cov = small_gmm_params(7, K_=4, b=(3,))
    x = torch.linspace(0, 1, 9, dtype=torch.float64)[:, None]
    ref, _ = regress(w.unsqueeze(-2), mu.unsqueeze(-3), cov.unsqueeze(-4), x, [0], list(range(1, 8)))
    ours = gmr_mean(w.unsqueeze(-2), mu.unsqueeze(-3), cov.unsqueeze(-4), x, [0], list(range(1, 8)))
    assert torch.allclose(ours, ref, atol=1e-12)
