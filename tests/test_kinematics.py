"""Kinematics of the project's URDFs: DH agreement, PyBullet agreement, Jacobians, IK, bad input."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm import robot as K

pytestmark = pytest.mark.usefixtures("single_thread")

# Barrett WAM standard DH (robots.md): a, alpha, d ; J1 0.346 m above the base; libbarrett tool plate
DH = [(0, -math.pi / 2, 0), (0, math.pi / 2, 0), (0.045, -math.pi / 2, 0.55), (-0.045, math.pi / 2, 0),
      (0, -math.pi / 2, 0.3), (0, math.pi / 2, 0), (0, -math.pi / 2, 0.0609)]


def dh_tool_plate(q):
    """Independent numpy DH product T_i = Rz(theta) Tz(d) Tx(a) Rx(alpha), then Rx(+pi/2)."""
    T = np.eye(4)
    T[2, 3] = 0.346
    for (a, al, d), th in zip(DH, q):
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                          [0, sa, ca, d], [0, 0, 0, 1]])
    Rx = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]])
    return T @ Rx


def random_q(robot, n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.joint_limits(dtype)
    return lo + (hi - lo) * torch.rand(n, robot.n_joints, generator=g, dtype=dtype)


@pytest.fixture(scope="module")
def wam():
    return K.load_robot("wam")


@pytest.fixture(scope="module")
def coman():
    return K.load_robot("coman")


def test_load_and_names(wam, coman):
    assert wam.joint_names == tuple(f"wam_j{i}" for i in range(1, 8))
    assert coman.joint_names == ("RShSag", "RShLat", "RShYaw", "RElbj", "LShSag", "LShLat", "LShYaw", "LElbj")
    assert wam.urdf_path.is_file() and coman.urdf_path.is_file()
    assert tg.robot.load_robot("wam").end_links == ("wam_tool",)
    lo, hi = coman.joint_limits()
    assert lo[5] == pytest.approx(-0.314) and hi[5] == pytest.approx(2.094)   # mirrored roll


def test_every_link_has_inertial(wam, coman):
    import xml.etree.ElementTree as ET
    for r in (wam, coman):
        root = ET.parse(r.urdf_path).getroot()
        for link in root.findall("link"):
            assert link.find("inertial") is not None, link.get("name")
            assert link.find("visual") is not None and link.find("collision") is not None


def test_wam_fk_matches_dh_table():
    plate = K.load_robot("wam", end_links=["wam_tool_plate"])
    Q = random_q(plate, 200)
    T = plate.forward_kinematics(Q).numpy()
    err = max(np.abs(T[i] - dh_tool_plate(Q[i].numpy())).max() for i in range(len(Q)))
    assert err < 1e-12          # acceptance: 1e-9 m
    T0 = plate.forward_kinematics(torch.zeros(7, dtype=torch.float64))
    assert torch.allclose(T0[:3, :3], torch.eye(3, dtype=torch.float64), atol=1e-15)
    assert float(T0[2, 3]) == pytest.approx(0.346 + 0.9109, abs=1e-15)


def test_fk_matches_pybullet(wam, coman):
    p = pytest.importorskip("pybullet")
    cid = p.connect(p.DIRECT)
    try:
        for r in (wam, coman):
            b = p.loadURDF(str(r.urdf_path), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                           physicsClientId=cid)
            info = [p.getJointInfo(b, i, physicsClientId=cid) for i in range(p.getNumJoints(b, physicsClientId=cid))]
            jmap = {x[1].decode(): x[0] for x in info}
            lmap = {x[12].decode(): x[0] for x in info}
            links = [l for l in r.link_names if l != r.base_link]
            Q = random_q(r, 200, seed=1)
            T = r.forward_kinematics(Q, links=links).numpy()
            pe = oe = 0.0
            for k in range(len(Q)):
                for n, v in zip(r.joint_names, Q[k].tolist()):
                    p.resetJointState(b, jmap[n], v, physicsClientId=cid)
                for li, l in enumerate(links):
                    st = p.getLinkState(b, lmap[l], computeForwardKinematics=True, physicsClientId=cid)
                    R = np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
                    pe = max(pe, np.abs(np.array(st[4]) - T[k, li, :3, 3]).max())
                    D = R.T @ T[k, li, :3, :3]
                    oe = max(oe, np.linalg.norm([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]]) / 2)
            print(r.name, "max position error", pe, "max rotation error", oe)
            assert pe < 1e-6 and oe < 1e-6
    finally:
        p.disconnect(cid)


def test_jacobian_matches_autograd(wam, coman):
    for r in (wam, coman):
        q = random_q(r, 3, seed=2)
        J = r.jacobian(q)
        for k in range(3):
            Jp = torch.autograd.functional.jacobian(lambda x: r.positions(x), q[k])   # (E?, 3, n)
            assert torch.allclose(J[k][..., :3, :], Jp, atol=1e-12)


def test_fk_gradcheck_and_float32(wam):
    q = random_q(wam, 2, seed=3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: wam.forward_kinematics(x, limits="ignore"), (q,))
    assert torch.autograd.gradgradcheck(lambda x: wam.positions(x, limits="ignore"), (q,))
    T32 = wam.forward_kinematics(q.detach().float())
    assert T32.dtype == torch.float32
    assert torch.allclose(T32.double(), wam.forward_kinematics(q.detach()), atol=1e-5)


@pytest.mark.parametrize("name", ["wam", "coman"])
def test_fk_jacobian_backward_gradcheck_and_equals_autograd(name):
    """The end links' FK backward by the chain's Jacobian (default): gradcheck, gradgradcheck
    (rotation and position entries), gradients equal to plain autograd through the FK kernel,
    values equal bit for bit to FK without grad."""
    r = K.load_robot(name)
    assert r.fk_backward == "jacobian"
    q = random_q(r, 3, seed=11).requires_grad_(True)
    W = torch.randn((3,) + r.forward_kinematics(q.detach()).shape[1:], generator=torch.Generator().manual_seed(0),
                    dtype=torch.float64)

    def f(x):
        T = r.forward_kinematics(x, limits="ignore")
        return (T * W).sum() + (T[..., :3, 3] ** 2).sum()
    assert torch.autograd.gradcheck(f, (q,))
    assert torch.autograd.gradgradcheck(f, (q,))
    T = r.forward_kinematics(q)
    assert T.grad_fn is not None and torch.equal(T.detach(), r.forward_kinematics(q.detach()))
    g_jac = torch.autograd.grad(f(q), q)[0]
    r.fk_backward = "autograd"
    g_auto = torch.autograd.grad(f(q), q)[0]
    assert torch.allclose(g_jac, g_auto, atol=1e-12, rtol=0)
    assert not torch.equal(g_jac, torch.zeros_like(g_jac))


def test_matches_pytorch_kinematics(wam):
    pytest.importorskip("pytorch_kinematics")
    q = random_q(wam, 50, seed=4)
    ours = wam.forward_kinematics(q)
    theirs = wam.chain.forward_kinematics(q)["wam_tool"].get_matrix()
    assert torch.equal(ours, theirs)     # FK is the (float64-built) pytorch-kinematics chain


@pytest.mark.parametrize("name", ["wam", "coman"])
def test_ik_batched(name):
    r = K.load_robot(name)
    Q = random_q(r, 40, seed=5)
    # WAM: full poses (7 DOF); COMAN: both hand positions (two 4-DOF arms)
    target = r.forward_kinematics(Q) if name == "wam" else r.positions(Q)
    res = r.inverse_kinematics(target)
    assert bool(res.converged.all())
    assert float(res.position_error.max()) < 1e-6
    lo, hi = r.joint_limits()
    assert bool(((res.q >= lo) & (res.q <= hi)).all())
    p_t = target[..., :3, 3] if name == "wam" else target
    assert torch.allclose(r.positions(res.q), p_t, atol=1e-6)


def test_bad_input(wam):
    with pytest.raises(ValueError, match="joint_names"):
        K.load_robot("wam", joint_names=["wam_j1", "wam_j9"])
    with pytest.raises(ValueError, match="end_links"):
        K.load_robot("wam", end_links=["no_such_link"])
    with pytest.raises(ValueError, match="name"):
        K.load_robot("atlas")
    q = torch.zeros(7, dtype=torch.float64)
    q[3] = 3.5  # above the elbow limit 3.1
    with pytest.raises(ValueError, match="wam_j4"):
        wam.forward_kinematics(q)
    Tc = wam.forward_kinematics(q, limits="clamp")
    q2 = q.clone()
    q2[3] = 3.1
    assert torch.equal(Tc, wam.forward_kinematics(q2))
    with pytest.raises(ValueError, match="q"):
        wam.forward_kinematics(torch.full((7,), float("nan")))
    with pytest.raises(ValueError, match="q"):
        wam.forward_kinematics(torch.zeros(6))
    with pytest.raises(ValueError, match="out of reach"):
        wam.inverse_kinematics(torch.tensor([2.0, 0.0, 0.5], dtype=torch.float64))
    res = wam.inverse_kinematics(torch.tensor([[2.0, 0.0, 0.5], [0.3, 0.2, 0.8]], dtype=torch.float64),
                                 on_failure="return")
    assert res.converged.tolist() == [False, True]
    assert bool(torch.isfinite(res.q).all()) and bool(torch.isfinite(res.position_error).all())


def test_robots_dir_env(tmp_path, monkeypatch):
    import shutil
    shutil.copy(K.robot_path("wam"), tmp_path / "wam.urdf")
    monkeypatch.setenv("TORCH_TPGMM_ROBOTS", str(tmp_path))
    assert K.robot_path("wam") == tmp_path / "wam.urdf"
    with pytest.raises(FileNotFoundError):
        K.robot_path("coman")


def test_ik_float32_and_generated_urdfs_in_sync(wam):
    Q = random_q(wam, 10, seed=7, dtype=torch.float32)
    res = wam.inverse_kinematics(wam.positions(Q))
    assert res.q.dtype == torch.float32 and bool(res.converged.all())
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_urdfs", K.robots_dir() / "make_urdfs.py")
    if spec is None or not (K.robots_dir() / "make_urdfs.py").is_file():
        pytest.skip("generator not shipped")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.wam_urdf() == K.robot_path("wam").read_text()
    assert mod.coman_urdf() == K.robot_path("coman").read_text()


def test_robots_dir_fallbacks(tmp_path, monkeypatch):
    """Without the env var and without a checkout next to the package, the wheel's package
    data is used; when that is missing too, a clear FileNotFoundError."""
    monkeypatch.delenv("TORCH_TPGMM_ROBOTS", raising=False)
    import torch_tpgmm.robot.urdf as U     # robots_dir lives in the URDF module (re-exported by kinematics)
    monkeypatch.setattr(U, "__file__", str(tmp_path / "torch_tpgmm" / "robot" / "urdf.py"))
    import importlib.resources as res
    pkg = tmp_path / "pkg"
    (pkg / "robots").mkdir(parents=True)
    import shutil
    shutil.copy(Path(__file__).resolve().parents[1] / "robots" / "wam.urdf", pkg / "robots" / "wam.urdf")
    monkeypatch.setattr(res, "files", lambda name: pkg)
    assert K.robots_dir() == pkg / "robots"
    monkeypatch.setattr(res, "files", lambda name: tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="TORCH_TPGMM_ROBOTS"):
        K.robots_dir()
