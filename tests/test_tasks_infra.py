"""Shared WAM task infrastructure (torch_tpgmm.tasks): scene, teacher, execution, rendering."""
import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.tasks import (Camera, Scene, minimum_jerk, record_kinesthetic, reproduce, save_gif, save_strip,
                               snapshot, start_posture, tool_rotation, tool_yaw, vary_timing)


@pytest.fixture(scope="module")
def scene():
    sc = Scene(random_state=0)
    sc.add_tool("broom")
    yield sc
    sc.close()


def test_minimum_jerk_closed_form():
    W = np.array([[0.0, 1.0], [1.0, 3.0], [4.0, 3.0]])
    x = minimum_jerk(W, [1.0, 2.0], 0.001)
    assert x.shape == (3001, 2)
    np.testing.assert_allclose(x[[0, 1000, 3000]], W, atol=1e-12)
    np.testing.assert_allclose(x[500], [0.5, 2.0], atol=1e-12)         # s = 1/2 -> half way
    np.testing.assert_allclose(x[250, 0], 10 / 64 - 15 / 256 + 6 / 1024, atol=1e-12)
    v = np.gradient(x, 0.001, axis=0)
    assert np.abs(v[[0, 1000, 3000]]).max() < 1e-3                     # rest at every waypoint
    with pytest.raises(ValueError, match="durations"):
        minimum_jerk(W, [1.0], 0.001)


def test_vary_timing_keeps_total():
    d = vary_timing([1.0, 0.5, 2.0], np.random.default_rng(0), 0.2)
    assert abs(d.sum() - 3.5) < 1e-12 and not np.allclose(d, [1.0, 0.5, 2.0])


def test_tool_yaw_convention():
    yaw = np.array([0.3, 1.5, 2.9])
    R = tool_rotation(yaw)
    np.testing.assert_allclose(tool_yaw(R), yaw, atol=1e-14)
    np.testing.assert_allclose(R[:, :, 2], np.tile([0, 0, -1.0], (3, 1)), atol=1e-15)   # z down
    np.testing.assert_allclose(R[:, :2, 1], np.c_[np.cos(yaw), np.sin(yaw)], atol=1e-15)


def test_recording_is_fk_of_joint_states(scene):
    W = np.array([[0.45, 0.0, 0.10, np.pi / 2], [0.55, -0.1, 0.03, 1.8]])
    path = minimum_jerk(W, [0.4], scene.sim.dt)
    q0 = start_posture(scene, W[0, :3], W[0, 3])
    rec = record_kinesthetic(scene, path, q0)
    assert rec.q.shape == (41, 7) and np.allclose(np.diff(rec.t), 0.01)
    # independent: FK from kinematics in float64, tool point by hand
    T = scene.sim.robot.forward_kinematics(torch.as_tensor(rec.q)).numpy().reshape(-1, 4, 4)
    Rt = T[:, :3, :3] @ scene.tool.mount
    x = T[:, :3, 3] + Rt[:, :, 2] * scene.tool.length
    np.testing.assert_allclose(rec.x[:, :3], x, atol=1e-9)
    np.testing.assert_allclose(rec.x[:, 3], np.arctan2(Rt[:, 1, 1], Rt[:, 0, 1]), atol=1e-9)
    # the robot moved where the hand led it (a few mm / a few degrees of lag)
    assert np.abs(rec.x[-1, :3] - W[1, :3]).max() < 0.02 and abs(rec.x[-1, 3] - W[1, 3]) < 0.1


def test_reproduce_follows_attractor_and_renders(scene, tmp_path):
    # a one-frame model of a straight minimum-jerk movement
    W = np.array([[0.45, 0.0, 0.10, np.pi / 2], [0.55, -0.15, 0.03, 1.9]])
    t = np.arange(101) * 0.01
    x = minimum_jerk(W, [1.0], 0.01)
    X = torch.as_tensor(np.c_[t, x])
    fr = tg.Frames(torch.eye(5, dtype=torch.float64)[None], torch.zeros(1, 5, dtype=torch.float64))
    model = tg.TPGMM(3, 1, 5, dtype=torch.float64, init="kbins", reg_covar=1e-5).fit(X, fr)  # converges (32 iterations)
    rep = reproduce(scene, model, fr, 1.0, camera=Camera(width=80, height=60), snapshot_times=[0.0, 0.5])
    assert rep.followed and rep.tracking_rms < 0.005
    assert np.abs(rep.x[:, 3] - rep.attractor[:, 3]).max() < 0.05
    ref, _ = model.regress(torch.as_tensor(rep.t)[:, None], fr, [0], [1, 2, 3, 4])
    np.testing.assert_allclose(rep.attractor, ref.detach().numpy(), atol=1e-12)
    assert len(rep.images) == 2 and rep.images[0].shape == (60, 80, 3) and rep.images[0].std() > 5
    assert save_strip(rep.images, tmp_path / "s.png", rep.image_times).stat().st_size > 1000
    assert save_gif(rep.images, tmp_path / "s.gif").stat().st_size > 500


def test_bad_situations_raise(scene):
    with pytest.raises(ValueError, match="reachable"):
        scene.add_ellipse("far", 1.2, 0.0, 0.0, 0.1, 0.05)
    scene.add_ellipse("a", 0.55, 0.0, 0.0, 0.12, 0.05)
    scene.add_pan("b", 0.58, 0.02, 0.0)
    with pytest.raises(ValueError, match="overlap"):
        scene.check_overlap()
    scene.clear()
    assert not scene.objects


def test_online_tpgmr_equals_regress():
    from torch_tpgmm.tasks import OnlineTPGMR
    g = torch.Generator().manual_seed(0)
    P, K, D = 3, 4, 5
    means = torch.randn(P, K, D, generator=g, dtype=torch.float64)
    L = torch.randn(P, K, D, D, generator=g, dtype=torch.float64) * 0.3 + 2 * torch.eye(D, dtype=torch.float64)
    model = tg.TPGMM.from_parameters(torch.full((K,), 1.0 / K, dtype=torch.float64), means, L @ L.transpose(-1, -2))
    A = torch.eye(D, dtype=torch.float64).repeat(P, 1, 1)
    A[1, 1:3, 1:3] = torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=torch.float64)
    b = torch.randn(P, D, generator=g, dtype=torch.float64)
    b[:, 0] = 0
    fr = tg.Frames(A, b, torch.tensor([True, True, False]))
    t = torch.linspace(-2, 2, 9, dtype=torch.float64)[:, None]
    mean, cov = model.regress(t, fr, [0], [1, 2, 3, 4])
    online = OnlineTPGMR(model, fr)
    for k in range(9):
        m, c = online(float(t[k]))
        np.testing.assert_allclose(m, mean[k].detach().numpy(), atol=1e-10)
        np.testing.assert_allclose(c, cov[k].detach().numpy(), atol=1e-10)


def test_unfollowable_reproduction_is_reported_not_nan(scene):
    # a [t, x] model whose attractor jumps 30 cm in 10 ms: flagged with the reason and the numbers
    t = np.arange(41) * 0.01
    x = np.where(t[:, None] < 0.2, [0.45, 0.0, 0.10], [0.45, 0.30, 0.10])
    X = torch.as_tensor(np.c_[t, x])
    fr = tg.Frames(torch.eye(4, dtype=torch.float64)[None], torch.zeros(1, 4, dtype=torch.float64))
    model = tg.TPGMM(2, 1, 4, dtype=torch.float64, init="kbins", max_iter=20, reg_covar=1e-6).fit(X, fr)
    rep = reproduce(scene, model, fr, 0.4, follow_tol=0.01)
    assert not rep.followed and ("tracking error" in rep.message or "joint speed" in rep.message)
    assert np.isfinite(rep.x).all() and np.isfinite(rep.max_error) and len(rep.t) < 401   # stopped, numbers kept


def test_lean_controller_equals_the_sims_impedance_kernel(scene):
    """The per-step torque of tasks.execute's lean controller equals RobotSim._impedance_core (the
    sim's own operational-space impedance) at random states, with and without feed-forward."""
    from torch_tpgmm.tasks.execute import _lean_controller
    sim = scene.sim
    rng = np.random.default_rng(1)
    T = 4
    q0 = 0.5 * (sim.lower + sim.upper) + 0.1
    flange = np.array([0.5, 0.0, 0.3]) + 0.02 * rng.normal(size=(T, 3))
    R = np.stack([tool_rotation(a) for a in rng.uniform(0, 3, T)])
    K = np.stack([np.diag(rng.uniform(200, 1600, 3)) for _ in range(T)])
    Dm = tg.dynamics.damping_from_stiffness(K)
    K6, D6 = sim.impedance_gains(K[:, None], Dm[:, None], 1600.0, 1.0, True)
    V6 = sim._task_vector(rng.normal(size=(T, 1, 3)), True)
    A6 = sim._task_vector(rng.normal(size=(T, 1, 3)), True)
    for ff in (True, False):
        f = _lean_controller(sim, flange, V6 if ff else None, A6 if ff else None, K6, D6, R, q0, 25.0)
        for k in range(T):
            q = q0 + 0.2 * rng.normal(size=sim.n)
            qd = rng.normal(size=sim.n)
            sim.reset(np.clip(q, sim.lower, sim.upper), qd)
            q, qd = sim.state()
            ref = sim._impedance_core(q, qd, flange[k][None], V6[k] if ff else None, A6[k] if ff else None,
                                      K6[k], D6[k], R[k][None], q0, 25.0)
            np.testing.assert_allclose(f(k, q, qd), ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_lean_step_equals_the_sims_public_step(scene):
    """reproduce's lean 1 kHz step (one getJointStates, the controller's link state reused for the tool
    sync, stepSimulation without RobotSim.step's checks) gives the same executed path as the public
    path (sim.state, the controller, scene.step), which a registered push (never active) forces."""
    from torch_tpgmm.sim.records import Push
    W = np.array([[0.45, 0.0, 0.10, np.pi / 2], [0.55, -0.1, 0.04, 1.8]])
    t = np.arange(31) * 0.01
    X = torch.as_tensor(np.c_[t, minimum_jerk(W, [0.3], 0.01)])
    fr = tg.Frames(torch.eye(5, dtype=torch.float64)[None], torch.zeros(1, 5, dtype=torch.float64))
    model = tg.TPGMM(2, 1, 5, dtype=torch.float64, init="kbins", max_iter=200, reg_covar=1e-5).fit(X, fr)
    import gc
    lean = reproduce(scene, model, fr, 0.3)
    assert gc.isenabled()                       # the loop pauses the cyclic collector and turns it back on
    scene.sim.pushes.append(Push(scene.sim.robot.end_links[0], [0.0, 0.0, 0.0], 1e9, 2e9))
    try:
        public = reproduce(scene, model, fr, 0.3)
    finally:
        scene.sim.pushes.clear()
    assert lean.followed and public.followed
    np.testing.assert_allclose(lean.q, public.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lean.x, public.x, rtol=0, atol=1e-12)


def test_loose_bodies_sleep_until_the_tool_comes_near(scene):
    """Loose bodies start asleep (PyBullet does not move them), do not collide with each other, and
    Scene.update_loose wakes those within reach of the tool point and leaves the far ones asleep."""
    p, cid = scene.p, scene.cid
    scene.clear()
    q0 = start_posture(scene, np.array([0.55, 0.0, 0.012]), np.pi / 2)
    scene.sim.reset(q0)
    scene.sync_tool()
    scene.add_ellipse("near", 0.55, 0.0, 0.0, 0.10, 0.06)
    scene.add_ellipse("far", 0.45, 0.30, 0.0, 0.10, 0.06)
    rng = np.random.default_rng(0)
    near = scene.add_loose_bodies("near", 4, rng)
    far = scene.add_loose_bodies("far", 4, rng)
    p.stepSimulation(physicsClientId=cid)              # forced sleep acts from the next step on
    start = {i: p.getBasePositionAndOrientation(i, physicsClientId=cid)[0] for i in near + far}
    for _ in range(50):
        p.stepSimulation(physicsClientId=cid)
    assert all(p.getBasePositionAndOrientation(i, physicsClientId=cid)[0] == start[i] for i in near + far)  # asleep
    scene.update_loose()
    assert all(scene._asleep[i] is None for i in near) and all(scene._asleep[i] is not None for i in far)
    for _ in range(300):
        p.stepSimulation(physicsClientId=cid)
    z = [p.getBasePositionAndOrientation(i, physicsClientId=cid)[0][2] for i in near]
    assert np.allclose(z, 0.005, atol=2e-4)            # awake: settled on the table (0.1 mm drop)
    # grain-table contact kept; no grain-grain contact (their own filter group): two grains put 5 mm
    # apart (diameter 1 cm) stay overlapped
    assert all(any(c[2] == scene.table for c in p.getContactPoints(i, physicsClientId=cid)) for i in near)
    a, b = far[0], far[1]
    for i in (a, b):
        p.changeDynamics(i, -1, activationState=p.ACTIVATION_STATE_WAKE_UP | p.ACTIVATION_STATE_DISABLE_SLEEPING,
                         physicsClientId=cid)
    scene.sim.reset(q0)                                 # the arm (unpowered here) stays clear for 20 steps
    pa = np.array(p.getBasePositionAndOrientation(a, physicsClientId=cid)[0])
    p.resetBasePositionAndOrientation(b, (pa + [0.005, 0.0, 0.0]).tolist(), [0, 0, 0, 1], physicsClientId=cid)
    for _ in range(20):
        p.stepSimulation(physicsClientId=cid)
    assert not p.getContactPoints(a, b, physicsClientId=cid)
    d = np.subtract(p.getBasePositionAndOrientation(a, physicsClientId=cid)[0], p.getBasePositionAndOrientation(b, physicsClientId=cid)[0])
    assert np.linalg.norm(d) < 0.007
    scene.clear()
    assert not scene._asleep


def test_update_loose_wake_zone_is_the_head_footprint_grown_by_the_margin(scene):
    """The wake zone of Scene.update_loose is the broom head's rectangle (width along the head's axis,
    head depth across it, centred on the tool point) grown by wake_margin on every side, not a disc:
    a grain 7.5 cm in front of the head (inside the 12.6 cm disc) stays asleep, grains 4.5 cm in front
    and 11 cm along the head wake; with wake_radius given the disc applies."""
    scene.clear()
    x0, yaw = np.array([0.55, 0.0, 0.012]), np.pi / 2          # the head along world y, sweeping along x
    q0 = start_posture(scene, x0, yaw)
    scene.sim.reset(q0)
    scene.sync_tool()
    half_width, half_depth = scene.tool.width / 2, scene.tool.head[0] / 2
    margin = 0.04
    points = {"front_in": (0.045, 0.0), "front_out": (0.075, 0.0), "along_in": (0.0, 0.11)}
    assert points["front_in"][0] < half_depth + margin < points["front_out"][0] < 0.126
    assert points["along_in"][1] < half_width + margin
    rng = np.random.default_rng(0)
    ids = {}
    for name, (dx, dy) in points.items():
        scene.add_ellipse(name, x0[0] + dx, x0[1] + dy, 0.0, 0.002, 0.002)
        ids[name] = scene.add_loose_bodies(name, 1, rng, size=0.007)[0]
    scene.update_loose(wake_margin=margin)
    awake = {name: scene._asleep[i] is None for name, i in ids.items()}
    assert awake == {"front_in": True, "front_out": False, "along_in": True}
    scene.update_loose(wake_radius=0.126)                      # the disc: the grain in front wakes too
    assert scene._asleep[ids["front_out"]] is None
    scene.clear()


def test_held_broom_is_a_dynamic_body_on_the_tool_link():
    """A held tool (add_tool(held=True)) is a dynamic body constrained to the tool link: placed on it at
    reset, it follows the link as the arm moves, and the table pushes back on the robot through it
    (the broom pressed on the table stops above it, whereas a hand target below the table is reached
    in the air)."""
    from torch_tpgmm.sim import RobotSim
    sc = Scene(sim=RobotSim("wam", collision=False), solver_iterations=5)
    try:
        tool = sc.add_tool("broom", width=0.18, tilt=-0.35, tilt_axis="x", held=True, head=(0.03, 0.024),
                           head_mass=0.05, contact_stiffness=300.0, contact_damping=7.7)
        assert tool.held and tool.constraint >= 0
        p, cid = sc.p, sc.cid
        q0 = start_posture(sc, np.array([0.55, -0.1, 0.05]), 0.0)
        sc.reset(q0)

        def head_bottom():      # the head's COM sits half its height above the tool point
            pos, orn = p.getBasePositionAndOrientation(tool.body, physicsClientId=cid)
            R = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
            return np.asarray(pos) - R @ (tool.mount @ np.array([0.0, 0.0, -0.012]))
        T = sc.sim.robot.forward_kinematics(torch.as_tensor(q0)).numpy()
        np.testing.assert_allclose(head_bottom(), sc.tool_point(T)[0], atol=1e-6)
        W = np.array([[0.55, -0.1, 0.05, 0.0], [0.55, -0.1, -0.006, 0.0], [0.55, 0.05, -0.006, 0.0]])
        rec = record_kinesthetic(sc, minimum_jerk(W, [0.5, 0.6], sc.sim.dt), q0, wrist_stiffness=150.0)
        fk = rec.x[-1, :3]
        assert np.linalg.norm(head_bottom() - fk) < 2e-3                  # the head is where FK puts the tool point
        assert -0.0045 < fk[2] < 0.0                                       # on the (soft) table, not at -6 mm
        cps = p.getContactPoints(tool.body, sc.table, physicsClientId=cid)
        assert cps and 1.0 < sum(c[9] for c in cps) < 10.0                # a light downward force (N)
        with pytest.raises(ValueError, match="held"):
            Scene(sim=RobotSim("wam", collision=False)).add_tool("rolling_pin", held=True)
    finally:
        sc.close()


def test_recessed_pan_is_a_hole_in_the_table_with_three_walls():
    """A recessed pan: a grain dropped over its inner footprint falls to the floor (depth below the
    table top), one dropped on the table beside it rests at table level; the hole closes when the pan
    is removed; a footprint beyond reach is refused."""
    sc = Scene(random_state=0)
    try:
        p, cid = sc.p, sc.cid
        pan = sc.add_recessed_pan("pan", 0.55, 0.1, 0.3, inner=(0.25, 0.28), depth=0.025, rim=0.015)
        assert pan.kind == "recessed_pan" and pan.size == (0.25, 0.28, 0.015)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.0035, 0.0035, 0.0015], physicsClientId=cid)
        R = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
        inside = np.r_[np.array([0.55, 0.1]) + R @ [0.05, 0.08], 0.01]
        beside = np.r_[np.array([0.55, 0.1]) + R @ [0.2, 0.0], 0.01]
        before_lip = np.r_[np.array([0.55, 0.1]) + R @ [0.0, -0.15], 0.01]
        ids = [p.createMultiBody(3e-4, col, -1, list(map(float, x)), physicsClientId=cid) for x in (inside, beside, before_lip)]
        for _ in range(400):
            p.stepSimulation(physicsClientId=cid)
        z = [p.getBasePositionAndOrientation(i, physicsClientId=cid)[0][2] for i in ids]
        np.testing.assert_allclose(z, [-0.025 + 0.0015, 0.0015, 0.0015], atol=3e-4)
        assert sc.inside("pan", np.array([inside, beside, before_lip])).tolist() == [True, False, False]
        sc.remove("pan")
        p.resetBasePositionAndOrientation(ids[0], list(map(float, inside)), [0, 0, 0, 1], physicsClientId=cid)
        for _ in range(300):
            p.stepSimulation(physicsClientId=cid)
        assert abs(p.getBasePositionAndOrientation(ids[0], physicsClientId=cid)[0][2] - 0.0015) < 3e-4   # hole closed
        with pytest.raises(ValueError, match="reachable"):
            sc.add_recessed_pan("far", 0.8, 0.0, 0.0)
    finally:
        sc.close()


def test_flat_grains_lie_flat_inside_their_area():
    sc = Scene(random_state=0)
    try:
        sc.add_ellipse("dust", 0.55, 0.0, 0.4, 0.14, 0.06)
        rng = np.random.default_rng(3)
        ids = sc.add_loose_bodies("dust", 20, rng, size=0.007, thickness=0.003, mass=3e-4, shape="flat", maximal=True)
        pos = sc.loose_positions()["dust"]
        assert pos.shape == (20, 3) and np.allclose(pos[:, 2], 0.0016, atol=1e-6)
        assert sc.inside("dust", pos).all()
        d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1) + np.eye(20)
        assert d.min() > 0.007 * np.sqrt(2)                  # apart: no two grains overlap whatever their yaws
        aabb = np.array(sc.p.getAABB(ids[0], physicsClientId=sc.cid))
        assert aabb[1, 2] - aabb[0, 2] < 0.006               # flat
        with pytest.raises(ValueError, match="shape"):
            sc.add_loose_bodies("dust", 2, rng, shape="cone")
    finally:
        sc.close()
