"""The robot layer on pytorch-kinematics (issue 12): FK is the chain's FK, any URDF agrees with
PyBullet (every link, 200 configurations), Jacobians vs finite differences and PyBullet, IK."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torch_tpgmm import robot as K

pb = pytest.importorskip("pybullet")
pybullet_data = pytest.importorskip("pybullet_data")

pytestmark = pytest.mark.usefixtures("single_thread")

DATA = Path(pybullet_data.getDataPath())
# name -> (load_robot argument, end link): URDFs nobody here wrote, plus the two project robots
URDFS = {
    "wam": ("wam", None),
    "coman": ("coman", None),
    "kuka_iiwa": (str(DATA / "kuka_iiwa" / "model.urdf"), ["lbr_iiwa_link_7"]),
    "panda": (str(DATA / "franka_panda" / "panda.urdf"), ["panda_grasptarget"]),
}


def load(name):
    arg, ends = URDFS[name]
    return K.load_robot(arg, end_links=ends)


def random_q(robot, n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.joint_limits(dtype)
    lo, hi = lo.clamp_min(-math.pi), hi.clamp_max(math.pi)
    return lo + (hi - lo) * torch.rand(n, robot.n_joints, generator=g, dtype=dtype)


class Bullet:
    """The same URDF in a PyBullet DIRECT client, joints and links matched by name."""

    def __init__(self, robot):
        self.cid = pb.connect(pb.DIRECT)
        self.b = pb.loadURDF(str(robot.urdf_path), useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE,
                             physicsClientId=self.cid)
        info = [pb.getJointInfo(self.b, i, physicsClientId=self.cid)
                for i in range(pb.getNumJoints(self.b, physicsClientId=self.cid))]
        self.jmap = {x[1].decode(): x[0] for x in info}
        self.lmap = {x[12].decode(): x[0] for x in info}
        self.movable = [x[0] for x in info if x[2] != pb.JOINT_FIXED]     # PyBullet's DoF order
        self.robot = robot

    def set(self, q):
        for n, v in zip(self.robot.joint_names, q):
            pb.resetJointState(self.b, self.jmap[n], float(v), physicsClientId=self.cid)

    def link(self, name):
        st = pb.getLinkState(self.b, self.lmap[name], computeForwardKinematics=True, physicsClientId=self.cid)
        return np.array(st[4]), np.array(pb.getMatrixFromQuaternion(st[5])).reshape(3, 3)

    def jacobian(self, name, q):
        qd = {self.jmap[n]: float(v) for n, v in zip(self.robot.joint_names, q)}
        ql = [qd.get(i, 0.0) for i in self.movable]
        z = [0.0] * len(ql)
        jl, ja = pb.calculateJacobian(self.b, self.lmap[name], [0.0, 0.0, 0.0], ql, z, z, physicsClientId=self.cid)
        J = np.vstack([np.array(jl), np.array(ja)])                             # (6, n_dof) in DoF order
        cols = [self.movable.index(self.jmap[n]) for n in self.robot.joint_names]
        return J[:, cols]

    def close(self):
        pb.disconnect(self.cid)


@pytest.mark.parametrize("name", list(URDFS))
def test_fk_is_the_pytorch_kinematics_chain_bit_for_bit(name):
    import pytorch_kinematics as pk
    r = load(name)
    assert isinstance(r.chain, pk.Chain) and r.chain.dtype == torch.float64
    q = random_q(r, 50, seed=3)
    order = r.chain_joint_order()
    th = torch.stack([q[:, k] if k >= 0 else torch.zeros(50, dtype=q.dtype) for k in order], -1)
    theirs = r.chain.forward_kinematics(th)
    ours = r.forward_kinematics(q, links=list(r.end_links) + [r.link_names[-1]])
    for e, l in enumerate(list(r.end_links) + [r.link_names[-1]]):
        assert torch.equal(ours[:, e], theirs[l].get_matrix())
    # the float64 build is exact where the default build went through float32 (about 1e-8 m)
    default = pk.build_chain_from_urdf(r.urdf_path.read_bytes()).to(dtype=torch.float64)
    d = (default.forward_kinematics(th)[r.end_links[0]].get_matrix() - ours[:, 0]).abs().max()
    assert 0 < float(d) < 1e-6


@pytest.mark.parametrize("name", list(URDFS))
def test_every_link_matches_pybullet_and_jacobians(name):
    r = load(name)
    sim = Bullet(r)
    try:
        links = [l for l in r.link_names if l != r.base_link]
        Q = random_q(r, 200, seed=1)
        T = r.forward_kinematics(Q, links=links).numpy()
        J = r.jacobian(Q[:20]).numpy()
        J = J[:, None] if J.ndim == 3 else J                                  # (20, E, 6, n)
        pe = oe = je = 0.0
        for k in range(len(Q)):
            sim.set(Q[k].tolist())
            for li, l in enumerate(links):
                x, R = sim.link(l)
                pe = max(pe, np.abs(x - T[k, li, :3, 3]).max())
                oe = max(oe, np.abs(K.orientation_error(T[k, li, :3, :3], R)).max())
            if k < 20:
                for e, l in enumerate(r.end_links):
                    je = max(je, np.abs(sim.jacobian(l, Q[k].tolist()) - J[k, e]).max())
        print(name, "PyBullet: max link position error", pe, "orientation", oe, "Jacobian", je)
        assert pe < 1e-6 and oe < 1e-6 and je < 1e-6
    finally:
        sim.close()


@pytest.mark.parametrize("name", list(URDFS))
def test_jacobian_matches_finite_differences(name):
    r = load(name)
    q = random_q(r, 5, seed=2)
    J = r.jacobian(q, limits="ignore")
    J = J.unsqueeze(1) if J.dim() == 3 else J
    h = 1e-6
    for i in range(r.n_joints):
        dq = torch.zeros(r.n_joints, dtype=q.dtype)
        dq[i] = h
        Tp, Tm = r.forward_kinematics(q + dq, limits="ignore"), r.forward_kinematics(q - dq, limits="ignore")
        Tp, Tm = (Tp.unsqueeze(1), Tm.unsqueeze(1)) if Tp.dim() == 3 else (Tp, Tm)
        v = (Tp[..., :3, 3] - Tm[..., :3, 3]) / (2 * h)
        # angular velocity: vee(dR R^T) by central differences
        T0 = r.forward_kinematics(q, limits="ignore")
        T0 = T0.unsqueeze(1) if T0.dim() == 3 else T0
        W = (Tp[..., :3, :3] - Tm[..., :3, :3]) / (2 * h) @ T0[..., :3, :3].transpose(-1, -2)
        w = 0.5 * torch.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0],
                               W[..., 1, 0] - W[..., 0, 1]], -1)
        err = max(float((v - J[..., :3, i]).abs().max()), float((w - J[..., 3:, i]).abs().max()))
        assert err < 1e-7, (name, i, err)


@pytest.mark.parametrize("name", list(URDFS))
def test_jacobian_pose_is_the_fk_pose(name):
    r = load(name)
    q = random_q(r, 30, seed=8)
    J, P = r.jacobian(q, return_pose=True)
    assert torch.equal(P, r.forward_kinematics(q))


def test_jacobian_return_pose_and_float32():
    r = load("coman")
    q = random_q(r, 4, seed=7)
    J, P = r.jacobian(q, return_pose=True)
    assert J.shape == (4, 2, 6, 8) and torch.equal(P, r.forward_kinematics(q))
    assert (J[:, 0, :, 4:] == 0).all() and (J[:, 1, :, :4] == 0).all()      # each hand moves with its arm
    J32 = r.jacobian(q.float())
    assert J32.dtype == torch.float32 and torch.allclose(J32.double(), J, atol=1e-5)


@pytest.mark.parametrize("name", ["wam", "kuka_iiwa", "panda", "coman"])
def test_ik_reaches_200_random_targets(name):
    r = load(name)
    Q = random_q(r, 200, seed=5)
    target = r.positions(Q)
    res = r.inverse_kinematics(target, on_failure="return")
    print(name, "IK converged", int(res.converged.sum()), "of 200, max position error",
          float(res.position_error.max()), "iterations", res.n_iter)
    assert bool(res.converged.all())
    assert float(res.position_error.max()) < 1e-6
    lo, hi = r.joint_limits()
    assert bool(((res.q >= lo) & (res.q <= hi)).all())
    assert float((r.positions(res.q) - target).norm(dim=-1).max()) < 1e-6


def test_ik_failures_are_reported_never_nan():
    r = load("wam")
    bad = torch.tensor([[2.0, 0.0, 0.5], [0.3, 0.2, 0.8]], dtype=torch.float64)
    with pytest.raises(ValueError, match="out of reach"):
        r.inverse_kinematics(bad)
    res = r.inverse_kinematics(bad, on_failure="return")
    assert res.converged.tolist() == [False, True]
    assert bool(torch.isfinite(res.q).all()) and bool(torch.isfinite(res.position_error).all())
    # max_iter=0: the start is evaluated (finite errors), nothing converges by accident
    res0 = r.inverse_kinematics(bad[1:], max_iter=0, on_failure="return")
    assert bool(torch.isfinite(res0.position_error).all()) and not bool(res0.converged.any())
    assert float(res0.position_error.max()) == pytest.approx(
        float((r.positions(res0.q) - bad[1:]).norm()), abs=1e-12)
    with pytest.raises(ValueError, match="max_iter"):
        r.inverse_kinematics(bad[1:], max_iter=-1)
    # a target inside the reach sphere that needs joints beyond their limits: a per-target flag
    lim = K.load_robot("wam", joint_names=None)
    below = torch.tensor([0.0, 0.0, -0.5], dtype=torch.float64)   # under the base, within reach
    res = lim.inverse_kinematics(below, on_failure="return", n_restarts=1, max_iter=50)
    assert bool(torch.isfinite(res.q).all())
    lo, hi = lim.joint_limits()
    assert bool(((res.q >= lo) & (res.q <= hi)).all())
    if not bool(res.converged):
        with pytest.raises(ValueError, match="did not converge"):
            lim.inverse_kinematics(below, n_restarts=1, max_iter=50)


def test_any_urdf_needs_end_links_and_names_errors():
    with pytest.raises(ValueError, match="end_links"):
        K.load_robot(URDFS["panda"][0])
    with pytest.raises(ValueError, match="end_links"):
        K.load_robot(URDFS["panda"][0], end_links=["nope"])
    r = load("panda")
    assert r.n_joints == 9 and r.joint_names[-2:] == ("panda_finger_joint1", "panda_finger_joint2")
    arm = K.load_robot(URDFS["panda"][0], end_links=["panda_grasptarget"],
                       joint_names=[f"panda_joint{i}" for i in range(1, 8)])
    q = random_q(arm, 3, seed=9)
    full = torch.cat([q, torch.zeros(3, 2, dtype=q.dtype)], -1)
    assert torch.equal(arm.forward_kinematics(q), r.forward_kinematics(full))
