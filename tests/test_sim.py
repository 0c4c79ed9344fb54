"""PyBullet harness: gravity compensation, computed torque, task-space impedance, pushes, demos."""
import shutil

import numpy as np
import pytest
import torch

from torch_tpgmm import robot as K  # noqa: E402
from torch_tpgmm.sim.harness import RobotSim  # noqa: E402
from torch_tpgmm.dynamics import damping_from_stiffness, stiffness_from_covariance  # noqa: E402
from torch_tpgmm.sim.records import resample  # noqa: E402

pytestmark = pytest.mark.usefixtures("single_thread")
Q_WAM = np.array([0.0, 0.6, 0.0, 1.8, 0.0, 0.3, 0.0])


@pytest.fixture(scope="module")
def wam_sim():
    sim = RobotSim("wam", dt=1e-3)
    yield sim
    sim.close()


def test_gravity_compensation_holds_pose(wam_sim):
    g = np.random.default_rng(0)
    worst = 0.0
    for q in [Q_WAM, wam_sim.lower + (wam_sim.upper - wam_sim.lower) * g.random(7)]:
        ex = wam_sim.hold(q, 2.0)
        worst = max(worst, float(np.abs(ex.q - q).max()))
    print("gravity-compensation drift over 2 s (rad):", worst)
    assert worst < 1e-4
    # without compensation the arm falls: the test is not vacuous
    wam_sim.reset(Q_WAM)
    for _ in range(200):
        wam_sim.step(np.zeros(7))
    assert np.abs(wam_sim.state()[0] - Q_WAM).max() > 1e-2


def test_computed_torque_tracking(wam_sim):
    t = np.linspace(0, 2, 101)
    qt = Q_WAM + 0.3 * np.sin(np.pi * t)[:, None] * np.array([1, 0.5, 0.5, -0.5, 0.5, 0.5, 1])
    ex = wam_sim.track_joint_trajectory(qt, t[1] - t[0])
    assert np.abs(ex.q - ex.q_des).max() < 1e-3
    assert ex.tracking_rms() < 1e-3


def sweeping_gmr(sim, q0, n_demos=3, duration=2.0, seed=0):
    """Record sweeping-like strokes with the scripted teacher, fit a GMM on [t, x], GMR mean + cov."""
    from torch_tpgmm.mixtures.gmm import GMM
    rng = np.random.default_rng(seed)
    x0 = sim.robot.positions(torch.as_tensor(q0)).numpy()
    rows, lengths = [], []
    for _ in range(n_demos):
        amp = 0.12 + 0.02 * rng.standard_normal()

        def teacher(t, amp=amp):   # back-and-forth strokes along y while advancing along x
            return x0 + np.array([0.05 * t / duration, amp * np.sin(2 * np.pi * t / duration) ** 2 *
                                  np.sign(np.sin(2 * np.pi * t / duration)), 0.0])
        d = sim.record_demonstration(teacher, duration, q0, sample_dt=0.02)
        rows.append(np.concatenate([d.t[:, None] - d.t[0], d.x[:, 0]], 1))
        lengths.append(len(d.t))
    X = torch.as_tensor(np.concatenate(rows))
    gmm = GMM(8, 4, dtype=torch.float64, init="kbins", reg_covar=1e-6, random_state=seed).fit(X, lengths=lengths)
    t = torch.as_tensor(rows[0][:, 0])
    mean, cov = gmm.regress(t[:, None], [0], [1, 2, 3])
    return t.numpy(), mean.detach().numpy(), cov.detach().numpy()


def test_impedance_tracks_reproduced_sweep_and_recovers_from_push(wam_sim):
    t, mu, cov = sweeping_gmr(wam_sim, Q_WAM)
    K_t = stiffness_from_covariance(cov, 400.0, 2500.0).numpy()
    w = np.linalg.eigvalsh(K_t)
    assert w.min() >= 400.0 - 1e-6 and w.max() <= 2500.0 + 1e-6
    dt = t[1] - t[0]
    q0 = wam_sim.robot.inverse_kinematics(torch.as_tensor(mu[0]), q0=torch.as_tensor(Q_WAM)).q.numpy()
    ex = wam_sim.track_task_trajectory(mu, dt, stiffness=K_t, q0=q0)
    rms = ex.tracking_rms()
    print("impedance tracking RMS of the reproduced sweep (m):", rms)
    assert rms < 0.01
    # push the elbow for 0.2 s: the tool deviates, then returns to the path
    wam_sim.pushes.clear()
    wam_sim.add_push("wam_link4", [0.0, 0.0, -40.0], 0.8, 1.0)
    wam_sim.add_push("wam_tool", [25.0, 25.0, 0.0], 0.8, 1.0)
    exp = wam_sim.track_task_trajectory(mu, dt, stiffness=K_t, q0=q0, settle=0.3)
    wam_sim.pushes.clear()
    e = exp.tracking_error[:, 0]
    ref = wam_sim.track_task_trajectory(mu, dt, stiffness=K_t, q0=q0, settle=0.3).tracking_error[:, 0]
    during = e[(exp.t >= 0.8) & (exp.t < 1.05)].max()
    late = exp.t >= 1.5
    after = e[late].max()
    extra = np.abs(e[late] - ref[late]).max()
    print(f"push: max deviation {during:.4f} m; from 0.5 s after the push: max error {after:.5f} m, "
          f"max difference to the unpushed run {extra:.2e} m, final {e[-1]:.2e} m")
    assert during > 10 * rms and during > 0.01      # the push really moved the tool
    assert extra < 1e-3 and after < 0.005 and e[-1] < 1e-3   # and it came back to the path


def test_thesis_attractor_form_and_damping(wam_sim):
    D = damping_from_stiffness(np.diag([100.0, 400.0, 900.0]), zeta=0.7)
    assert np.allclose(np.diag(D), 2 * 0.7 * np.array([10.0, 20.0, 30.0]))
    x0 = wam_sim.robot.positions(torch.as_tensor(Q_WAM)).numpy()
    target = x0 + np.array([0.0, 0.05, 0.0])
    ex = wam_sim.track_task_trajectory(np.stack([target, target]), 1.0, q0=Q_WAM, feedforward=False, settle=0.5)
    assert ex.goal_error < 1e-3


def test_demonstration_records_pose_joints_and_object_frames():
    with RobotSim("wam", random_state=3) as sim:
        sim.add_object("dough", position=(0.6, 0.0, 0.0))
        x0 = sim.robot.positions(torch.as_tensor(Q_WAM)).numpy()
        demo = sim.record_demonstration(
            lambda t: x0 + np.array([0.0, 0.1 * np.sin(np.pi * t), 0.0]), 1.0, Q_WAM, sample_dt=0.01,
            object_motion=lambda t: {"dough": ((0.6, 0.1 * t, 0.0), None)})
        assert demo.q.shape == (101, 7) and demo.pose.shape == (101, 1, 4, 4)
        assert demo.A.shape == (101, 1, 3, 3) and demo.b.shape == (101, 1, 3)
        assert demo.object_names == ["dough"]
        assert np.allclose(demo.b[-1, 0], [0.6, 0.1, 0.0], atol=1e-3)
        assert np.allclose(demo.A[:, 0], np.eye(3), atol=1e-6)
        ref = x0 + np.stack([0 * demo.t, 0.1 * np.sin(np.pi * demo.t), 0 * demo.t], 1)
        assert np.abs(demo.x[:, 0] - ref).max() < 0.02       # the teacher guided the tool
        # FK of the recorded joints = recorded pose (same URDF in PyBullet and in kinematics)
        st = sim.p.getLinkState(sim.body, sim.ee_indices[0], computeForwardKinematics=True, physicsClientId=sim.cid)
        assert np.allclose(np.array(st[4]), sim.robot.positions(torch.as_tensor(sim.state()[0])).numpy(), atol=1e-6)


def test_seeded_determinism():
    def run(seed):
        with RobotSim("wam", random_state=seed, torque_noise=0.5) as sim:
            return sim.hold(Q_WAM, 0.3).q
    a, b, c = run(1), run(1), run(2)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_coman_two_hands():
    with RobotSim("coman") as sim:
        q = np.array([-0.3, -0.2, 0.0, -1.8, -0.3, 0.2, 0.0, -1.8])
        ex = sim.hold(q, 1.0)
        assert np.abs(ex.q - q).max() < 1e-4
        x0 = sim.robot.positions(torch.as_tensor(q)).numpy()
        t = np.linspace(0, 1, 51)
        xs = x0[None] + 0.05 * np.sin(np.pi * t)[:, None, None] * np.array([[0, 1.0, 0], [0, -1.0, 0]])
        ex = sim.track_task_trajectory(xs, t[1] - t[0], q0=q)
        assert ex.x.shape == (len(ex.t), 2, 3)
        assert ex.tracking_rms() < 0.005


def test_joint_mapping_by_name_and_errors(tmp_path):
    # a permuted joint order gives the same physics
    names = ["wam_j7", "wam_j1", "wam_j2", "wam_j3", "wam_j4", "wam_j5", "wam_j6"]
    perm = [6, 0, 1, 2, 3, 4, 5]
    with RobotSim(K.load_robot("wam", joint_names=names)) as s1, RobotSim("wam") as s2:
        e1, e2 = s1.hold(Q_WAM[perm], 0.2), s2.hold(Q_WAM, 0.2)
        assert np.allclose(e1.q, e2.q[:, perm], atol=1e-12)
        assert np.allclose(s1.gravity_torque(Q_WAM[perm]), s2.gravity_torque(Q_WAM)[perm])
        with pytest.raises(ValueError, match="q"):
            s2.reset(np.full(7, 3.5))
        with pytest.raises(ValueError, match="q_traj"):
            s2.track_joint_trajectory(np.full((3, 7), np.nan), 0.1)
        ex = s2.track_joint_trajectory(np.full((3, 7), 3.5), 0.1)    # documented clamping
        assert np.all(np.isfinite(ex.q)) and np.all(ex.q_des <= s2.upper + 1e-12)
        with pytest.raises(ValueError, match="link"):
            s2.add_push("nope", [1, 0, 0], 0, 1)
    # the PyBullet model lacks a joint the robot names
    bad = tmp_path / "wam.urdf"
    shutil.copy(K.robot_path("wam"), bad)
    bad.write_text(bad.read_text().replace('joint name="wam_j3"', 'joint name="renamed"'))
    robot = K.load_robot("wam")
    robot.urdf_path = bad
    with pytest.raises(ValueError, match="wam_j3"):
        RobotSim(robot)


def test_gain_helpers_errors():
    with pytest.raises(ValueError, match="covariance"):
        stiffness_from_covariance(np.full((2, 3, 3), np.nan), 100.0, 1000.0)
    with pytest.raises(ValueError, match="covariance: not positive definite"):
        stiffness_from_covariance(-np.eye(3)[None], 100.0, 1000.0)
    with pytest.raises(ValueError, match="k_min"):
        stiffness_from_covariance(np.eye(3)[None], 10.0, 1.0)
    cov = np.stack([np.diag([1e-4, 1e-2, 1.0]), np.diag([1e-3, 1e-3, 1e-3])])
    Kt = stiffness_from_covariance(cov, 100.0, 1000.0).numpy()
    assert np.allclose(np.diag(Kt[0]), [1000.0, 100.0 * 10 ** 0.5, 100.0])
    y, yd, ydd = resample(np.stack([np.zeros(2), np.ones(2)]), 1.0, 11, 0.1)
    assert np.allclose(y[:, 0], np.linspace(0, 1, 11)) and np.allclose(yd[:-1, 0], 1.0)


def test_sim_jacobian_matches_kinematics():
    for name in ("wam", "coman"):
        with RobotSim(name) as sim:
            g = np.random.default_rng(4)
            for _ in range(3):
                q = sim.lower + (sim.upper - sim.lower) * g.random(sim.n)
                sim.reset(q)
                x, R, J, _ = sim.end_effector(q, np.zeros(sim.n))
                Jk = sim.robot.jacobian(torch.as_tensor(q)).numpy().reshape(-1, 6, sim.n)
                Tk = sim.robot.forward_kinematics(torch.as_tensor(q)).numpy().reshape(-1, 4, 4)
                assert np.abs(J - Jk).max() < 1e-5
                assert np.abs(x - Tk[:, :3, 3]).max() < 1e-6


def test_tpgmm_pipeline_reaches_moved_object():
    """Record kinesthetic-like demos with a tracked object, learn a TP-GMM over [t, x] with the
    robot-base and object frames, reproduce for a new object pose and execute it with the
    impedance controller (stiffness from the TP-GMR covariance): the tool ends on the object."""
    import torch_tpgmm.mixtures.tpgmm as tp_mod

    from torch_tpgmm.mixtures.frames import Frames
    rng = np.random.default_rng(0)
    T_home = torch.eye(4, dtype=torch.float64)
    T_home[:3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))
    T_home[:3, 3] = torch.tensor([0.5, 0.0, 0.35], dtype=torch.float64)
    with RobotSim("wam", random_state=0) as sim:
        q_home = sim.robot.inverse_kinematics(T_home, q0=torch.tensor([0, 0.8, 0, 1.6, 0, 0.6, 0.0],
                                                                      dtype=torch.float64)).q.numpy()
        x0 = sim.robot.positions(torch.as_tensor(q_home)).numpy()
        sim.add_object("dough")
        duration, above = 1.5, np.array([0.0, 0.0, 0.05])
        rows, As, bs, lengths = [], [], [], []
        for _ in range(4):
            obj = np.array([0.6, 0.0, 0.15]) + rng.uniform([-0.08, -0.2, -0.03], [0.08, 0.2, 0.03])
            sim.set_object_pose("dough", obj)

            def teacher(t, obj=obj):
                s = np.clip(t / duration, 0, 1)
                s = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
                return x0 + s * (obj + above - x0)
            d = sim.record_demonstration(teacher, duration + 0.3, q_home, sample_dt=0.02)
            n = len(d.t)
            rows.append(np.concatenate([d.t[:, None] - d.t[0], d.x[:, 0]], 1))
            A = np.zeros((n, 2, 4, 4))
            b = np.zeros((n, 2, 4))
            A[:, 0] = np.eye(4)
            A[:, 1, 0, 0] = 1.0
            A[:, 1, 1:, 1:] = d.A[:, 0]
            b[:, 1, 1:] = d.b[:, 0]
            As.append(A)
            bs.append(b)
            lengths.append(n)
        X = torch.as_tensor(np.concatenate(rows))
        frames = Frames(torch.as_tensor(np.concatenate(As)), torch.as_tensor(np.concatenate(bs)))
        tp = tp_mod.TPGMM(5, 2, 4, dtype=torch.float64, init="kbins").fit(X, frames, lengths=lengths)
        assert tp.converged_  # the library defaults converge here (no ConvergenceWarning)
        new_obj = np.array([0.62, -0.12, 0.13])
        t = torch.as_tensor(rows[0][:, 0])
        A = torch.zeros(2, 4, 4, dtype=torch.float64)
        A[0] = torch.eye(4)
        A[1] = torch.eye(4)
        b = torch.zeros(2, 4, dtype=torch.float64)
        b[1, 1:] = torch.as_tensor(new_obj)
        mu, cov = tp.regress(t[:, None], Frames(A, b), [0], [1, 2, 3])
        K_t = stiffness_from_covariance(cov.detach(), 400.0, 2500.0).numpy()
        ex = sim.track_task_trajectory(mu.detach().numpy(), float(t[1] - t[0]), stiffness=K_t, q0=q_home, settle=0.3)
        final = ex.x[-1, 0]
        err = float(np.linalg.norm(final - (new_obj + above)))
        print(f"TP-GMM reproduction for a new object pose: final tool error {err:.4f} m, "
              f"tracking RMS {ex.tracking_rms():.4f} m")
        assert err < 0.01 and ex.tracking_rms() < 0.01


def test_object_frames_rotation_roundtrip():
    c, s = np.cos(0.7), np.sin(0.7)
    rots = [np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    with RobotSim("coman") as sim:
        for i, R in enumerate(rots):
            sim.add_object(f"o{i}", (0.1 * i, 0.2, 0.3), R)
            A, b = sim.object_frame(f"o{i}")
            assert np.allclose(A, R, atol=1e-12) and np.allclose(b, [0.1 * i, 0.2, 0.3])
        with pytest.raises(ValueError, match="name"):
            sim.set_object_pose("missing", (0, 0, 0))
        with pytest.raises(ValueError, match="name"):
            sim.add_object("o0")


def test_step_rejects_wrong_torque_size_and_the_default_precision_range(wam_sim):
    with pytest.raises(ValueError, match="tau"):
        wam_sim.step(np.zeros(6))
    with pytest.raises(ValueError, match="tau"):
        wam_sim.step(np.zeros((7, 1)))
    # the default precision range is the covariances' own (numpy eigenvalues here, not the code's)
    g = np.random.default_rng(0)
    L = g.normal(size=(5, 3, 3))
    cov = L @ np.swapaxes(L, -1, -2) + 0.1 * np.eye(3)
    lam = 1.0 / np.linalg.eigvalsh(cov)
    ref = (lam.min(), lam.max())
    K_sim = stiffness_from_covariance(cov, 100.0, 2500.0).numpy()
    K_dyn = stiffness_from_covariance(torch.from_numpy(cov), 100.0, 2500.0, ref).numpy()
    assert np.allclose(K_sim, K_dyn, rtol=1e-12, atol=1e-9)
    w = np.linalg.eigvalsh(K_sim)
    assert w.min() >= 100.0 - 1e-9 and w.max() <= 2500.0 + 1e-9


def test_control_loop_dynamics_terms_equal_the_general_calls():
    """RobotSim.jacobians_and_inertia / inverse_dynamics_list / task_dynamics (the control
    loops' forms, lists in and out) equal end_effector, mass_matrix and inverse_dynamics, also
    with a permuted joint order; step() takes a list and an array alike."""
    names = ["wam_j7", "wam_j1", "wam_j2", "wam_j3", "wam_j4", "wam_j5", "wam_j6"]
    for robot in ("wam", "coman", K.load_robot("wam", joint_names=names)):
        with RobotSim(robot) as sim:
            g = np.random.default_rng(5)
            for _ in range(3):
                q = sim.lower + (sim.upper - sim.lower) * g.random(sim.n)
                qd, qdd = g.normal(size=sim.n), g.normal(size=sim.n)
                sim.reset(q, qd)
                J_ref = sim.end_effector(q, qd)[2][:, :3].reshape(-1, sim.n)
                J, M = sim.jacobians_and_inertia(q.tolist())
                assert J.shape == (3 * len(sim.ee_indices), sim.n) and M.shape == (sim.n, sim.n)
                np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-14)
                np.testing.assert_allclose(M, sim.mass_matrix(q), rtol=0, atol=1e-14)
                J3, M3, Jw = sim.jacobians_and_inertia(q.tolist(), angular=True)    # + the angular rows
                np.testing.assert_allclose(Jw, sim.end_effector(q, qd)[2][:, 3:].reshape(-1, sim.n), rtol=0, atol=1e-14)
                assert np.array_equal(J3, J) and np.array_equal(M3, M)
                tau = sim.inverse_dynamics_list(q.tolist(), qd.tolist(), qdd.tolist())
                assert isinstance(tau, list)
                np.testing.assert_allclose(tau, sim.inverse_dynamics(q, qd, qdd), rtol=0, atol=1e-12)
                J2, M2, bias = sim.task_dynamics(q, qd)
                np.testing.assert_allclose(bias, sim.inverse_dynamics(q, qd, np.zeros(sim.n)), rtol=0, atol=1e-12)
                assert np.array_equal(J2, J) and np.array_equal(M2, M)
            # step: a list and an array give the same motion; a NaN in a list is refused
            q0 = 0.5 * (sim.lower + sim.upper)
            runs = []
            for as_list in (False, True):
                sim.reset(q0)
                for _ in range(20):
                    tau = sim.gravity_torque(sim.state()[0]) + 0.1
                    sim.step(tau.tolist() if as_list else tau)
                runs.append(sim.state()[0])
            assert np.array_equal(runs[0], runs[1])
            with pytest.raises(ValueError, match="tau"):
                sim.step([float("nan")] + [0.0] * (sim.n - 1))
            with pytest.raises(ValueError, match="tau"):
                sim.step([0.0] * (sim.n - 1))


def test_robot_without_collision_shapes_moves_the_same():
    """collision=False loads the URDF without collision shapes: no shapes on any link, the same
    inertia and, with nothing touching the robot, the same motion to the bit."""
    runs = []
    for collision in (True, False):
        with RobotSim("coman", collision=collision) as sim:
            shapes = sum(len(sim.p.getCollisionShapeData(sim.body, li, physicsClientId=sim.cid))
                         for li in range(-1, sim.p.getNumJoints(sim.body, physicsClientId=sim.cid)))
            assert (shapes > 0) == collision and sim.collision == collision
            sim.reset(0.5 * (sim.lower + sim.upper))
            for n in range(200):
                q, qd = sim.state()
                sim.step(sim.gravity_torque(q) + np.sin(0.02 * n) - 0.5 * qd)
            runs.append((sim.state(), sim.mass_matrix(q)))
    assert np.array_equal(runs[0][0][0], runs[1][0][0]) and np.array_equal(runs[0][0][1], runs[1][0][1])
    assert np.array_equal(runs[0][1], runs[1][1])
