"""Dust sweeping with the broom head's full orientation on S^3 (issue 25, item 3): the quaternion data
pipeline (FK -> head quaternion), the frames' action on orientations, the Euclidean/yaw consistency of
the Riemannian TP-GMM, the log-map orientation error, and the output contract of a quick run.

References that are not the code: SciPy's rotations (quaternions, rotation vectors), the yaw frames of
the main job (``tasks.sweeping.frames_from_scene``), ``tg.TPGMM`` on the half yaw angle (for rotations
about one axis ``S^3`` with body coordinates is the line of half angles: ``Log_e(q_z(psi)) = (0, 0, psi/2)``),
and the pan test and the rotation angle written out here.
"""
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torch_tpgmm import TPGMM
from torch_tpgmm.experiments import sweeping as exp
from torch_tpgmm.manifolds import RiemannianTPGMM
from torch_tpgmm.mixtures.frames import Frames
from torch_tpgmm.tasks.scene import tool_rotation
from torch_tpgmm.tasks.sweeping import SweepingTask
from torch_tpgmm.tasks.teacher import start_posture
from torch_tpgmm.tasks.tool_orientation import (flange_target_quaternion, head_quaternion, orientation_error_angle,
                                                 quaternion_yaw, rotation_log_error, yaw_quaternion)


@pytest.fixture(scope="module")
def task():
    t = SweepingTask(random_state=0, n_grains=0)
    yield t
    t.scene.close()


def _same_rotation(q, p, atol):
    """q and p (w, x, y, z) the same orientation: equal up to sign."""
    q, p = np.asarray(q), np.asarray(p)
    return np.allclose(q, p, atol=atol) or np.allclose(q, -p, atol=atol)


def _xyzw(q):
    return np.r_[q[1:], q[0]]


def test_upright_head_at_a_yaw_gives_the_yaw_quaternion(task):
    """IK puts the upright head at yaw psi; FK of those joint angles -> q = (cos psi/2, 0, 0, sin psi/2)
    up to sign, and the pipeline's X rows hold [t, tool point, q]."""
    sc = task.scene
    for x, psi in [((0.55, -0.25, 0.02), 0.3), ((0.6, 0.1, 0.0), 1.4), ((0.5, 0.0, 0.05), -0.6)]:
        q_joint = start_posture(sc, np.array(x), psi)
        X = exp.demonstration_poses(task, {"t": np.array([0.0, 0.01]), "q": np.stack([q_joint, q_joint])})
        assert X.shape == (2, 8)
        np.testing.assert_allclose(X[0, 1:4], x, atol=2e-4)              # IK tolerance
        assert _same_rotation(X[0, 4:], [np.cos(psi / 2), 0, 0, np.sin(psi / 2)], atol=2e-4), X[0, 4:]
        assert quaternion_yaw(X[0, 4:]) == pytest.approx(psi, abs=5e-4)


def test_head_quaternion_of_a_tilted_pose_against_scipy(task):
    """Any tool-link pose: the head quaternion is SciPy's quaternion of R_link mount R_ref^T (up to sign),
    and the flange target built from it returns the same tool-link rotation and tool point."""
    rng = np.random.default_rng(3)
    R_link = Rotation.random(5, random_state=4).as_matrix()
    pose = np.tile(np.eye(4), (5, 1, 1))
    pose[:, :3, :3], pose[:, :3, 3] = R_link, rng.uniform(-0.5, 0.5, (5, 3))
    q = head_quaternion(task.scene, pose)
    mount = task.scene.tool.mount
    ref = Rotation.from_matrix(R_link @ mount @ tool_rotation(0.0).T).as_quat()      # (x, y, z, w)
    for a, b in zip(q, ref):
        assert _same_rotation(_xyzw(a), b, atol=1e-12)
    xt, _ = task.scene.tool_point(pose)
    fl, Rf = flange_target_quaternion(task.scene, xt, q)
    np.testing.assert_allclose(Rf, R_link, atol=1e-12)
    np.testing.assert_allclose(fl, pose[:, :3, 3], atol=1e-12)
    # with a yaw quaternion it is the yaw path's flange target
    psi = np.array([0.2, -1.0, 2.5])
    p = rng.uniform(0.3, 0.6, (3, 3))
    f1, R1 = flange_target_quaternion(task.scene, p, yaw_quaternion(psi))
    f0, R0 = task.scene.flange_target(p, psi)
    np.testing.assert_allclose(f1, f0, atol=1e-12)
    np.testing.assert_allclose(R1, R0, atol=1e-12)


def test_frames_act_on_orientations_by_the_quaternion_product(task):
    """The frames read from PyBullet, on the pose manifold: a global [t, p, q] seen from frame j is
    [t, R_j^T (p - p_j), q_z(alpha_j)* q] (SciPy's composition), and for an upright head q_z(psi) the
    local orientation is q_z(psi - alpha_j): the yaw frames' local yaw psi - alpha_j."""
    sit = task.sample_new(task.sample_demonstrations(6), 1, "interpolation")[0]
    task.build(sit, grains=False)
    fr = task.frames(sit.observed)                    # the yaw variant's Frames (4, 5, 5), (4, 5)
    mf = exp.manifold_frames(fr)
    psi, p = 0.4, np.array([0.5, -0.1, 0.01])
    tilted = np.roll((Rotation.from_rotvec([0.05, -0.08, 0.0]) * Rotation.from_euler("z", psi)).as_quat(), 1)
    for q_glob, upright in [(yaw_quaternion(psi), True), (tilted, False)]:
        x = torch.as_tensor(np.r_[1.3, p, q_glob])
        z = mf.project(x).numpy()                     # (4, 8)
        zy = fr.project(torch.as_tensor(np.r_[1.3, p, psi])).numpy()     # (4, 5)
        for j in range(4):
            R_j, p_j = fr.A[j, 1:4, 1:4].numpy(), fr.b[j, 1:4].numpy()
            alpha = float(fr.b[j, 4])
            np.testing.assert_allclose(z[j, :4], np.r_[1.3, R_j.T @ (p - p_j)], atol=1e-12)
            np.testing.assert_allclose(z[j, :4], zy[j, :4], atol=1e-12)
            loc = (Rotation.from_euler("z", alpha).inv() * Rotation.from_quat(_xyzw(q_glob))).as_quat()
            assert _same_rotation(_xyzw(z[j, 4:]), loc, atol=1e-12)
            if upright:
                assert _same_rotation(z[j, 4:], yaw_quaternion(zy[j, 4]), atol=1e-12)
        np.testing.assert_allclose(mf.to_global(torch.as_tensor(z)).numpy()[0], x.numpy(), atol=1e-12)


def _yaw_only_data(seed=0, n_demos=4, T=40):
    """Demonstrations of [t, p, psi] with moving frames' yaws (3 frames, fixed per demonstration)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, T)
    X, A, b = [], [], []
    for m in range(n_demos):
        alphas = np.r_[0.0, rng.uniform(-0.6, 0.6, 2)]
        ps = np.r_[[np.zeros(3)], rng.uniform(-0.3, 0.3, (2, 3))]
        w = t[:, None]
        p = (1 - w) * ps[1] + w * ps[2] + 0.02 * rng.standard_normal((T, 3))
        psi = (1 - t) * alphas[1] + t * alphas[2] + 0.3 * np.sin(3 * t) + 0.02 * rng.standard_normal(T)
        X.append(np.c_[t, p, psi])
        Am = np.tile(np.eye(5), (3, 1, 1))
        for j in range(3):
            Am[j, 1:4, 1:4] = Rotation.from_euler("z", alphas[j]).as_matrix()
        A.append(Am)
        b.append(np.c_[np.zeros(3), ps, alphas])
    return np.concatenate(X), np.array(A), np.array(b), [T] * n_demos


def test_yaw_only_quaternions_fit_the_same_model_as_the_half_yaw():
    """On upright-head data the Riemannian TP-GMM (thesis E-step, k-bins) on [t, p, q_z(psi)] with the
    sweeping frames' action is tg.TPGMM on [t, p, psi/2] with frames' b = alpha/2: same EM iterations,
    weights, means and TP-GMR (positions and yaw = 2 x the half angle); the quaternion signs do not matter."""
    X, A, b, lengths = _yaw_only_data()
    mask = torch.ones(len(lengths), 3, dtype=torch.bool)
    fr = Frames(torch.as_tensor(A), torch.as_tensor(b), mask)
    Xq = np.c_[X[:, :4], yaw_quaternion(X[:, 4])]
    Xq[::3, 4:] *= -1                                  # sign flips: the same orientations
    rm = RiemannianTPGMM(3, 3, exp.pose_manifold(), e_step="thesis", init="kbins", max_iter=200, tol=1e-8,
                         reg_covar=1e-6, dtype=torch.float64).fit(torch.as_tensor(Xq), exp.manifold_frames(fr),
                                                                   lengths=lengths)
    bh = b.copy()
    bh[..., 4] /= 2
    Xh = X.copy()
    Xh[:, 4] /= 2
    em = TPGMM(3, 3, 5, e_step="thesis", init="kbins", max_iter=200, tol=1e-8, reg_covar=1e-6,
               dtype=torch.float64).fit(torch.as_tensor(Xh), Frames(torch.as_tensor(A), torch.as_tensor(bh), mask),
                                        lengths=lengths)
    assert rm.n_iter_ == em.n_iter_
    rmu, emu = rm.means.detach().numpy(), em.means.detach().numpy()
    np.testing.assert_allclose(rm.weights.detach().numpy(), em.weights.detach().numpy(), atol=1e-9)
    np.testing.assert_allclose(rmu[..., :4], emu[..., :4], atol=1e-9)
    np.testing.assert_allclose(rmu[..., 5:7], 0, atol=1e-12)                    # the local means stay about z
    d = (np.arctan2(rmu[..., 7], rmu[..., 4]) - emu[..., 4] + np.pi / 2) % np.pi - np.pi / 2   # half angles, q ~ -q
    assert np.abs(d).max() < 1e-9
    # TP-GMR in new frames
    new = Frames(torch.as_tensor(A[1]), torch.as_tensor(b[1]), mask[0])
    newh = Frames(torch.as_tensor(A[1]), torch.as_tensor(bh[1]), mask[0])
    tt = torch.linspace(0, 1, 25, dtype=torch.float64)[:, None]
    with torch.no_grad():
        mq, cq = (a.numpy() for a in rm.regress(tt, exp.manifold_frames(new), [0], list(range(1, 8))))
        me, ce = (a.numpy() for a in em.regress(tt, newh, [0], [1, 2, 3, 4]))
    np.testing.assert_allclose(mq[:, :3], me[:, :3], atol=1e-8)
    np.testing.assert_allclose(quaternion_yaw(mq[:, 3:]), 2 * me[:, 3], atol=1e-8)
    np.testing.assert_allclose(cq[:, :3, :3], ce[:, :3, :3], atol=1e-10)
    np.testing.assert_allclose(cq[:, 5, 5], ce[:, 3, 3], rtol=1e-7)             # the z body coordinate = psi/2


def test_log_map_orientation_error_is_the_rotation_vector():
    """The impedance's orientation error with a quaternion target: SciPy's rotation vector of R_d R_c^T
    (world frame), sign-invariant in both quaternions, and the angle helper its norm."""
    Rd, Rc = Rotation.random(20, random_state=1), Rotation.random(20, random_state=2)
    for a, c in zip(Rd, Rc):
        qd = np.roll(a.as_quat(), 1)
        ref = (a * c.inv()).as_rotvec()
        for s1 in (1, -1):
            for s2 in (1, -1):
                e = np.array(rotation_log_error(s1 * qd, s2 * c.as_quat()))
                np.testing.assert_allclose(e, ref, atol=1e-12)
        ang = orientation_error_angle(np.roll(c.as_quat(), 1), -qd)
        assert ang == pytest.approx(np.linalg.norm(ref), abs=1e-12)
    assert rotation_log_error([1.0, 0, 0, 0], [0, 0, 0, 1.0]) == (0.0, 0.0, 0.0)


def test_log_error_kernel_is_the_sims_impedance_at_the_matching_matrix_error(task):
    """The lean impedance kernel with ``orientation_error="log"`` gives the sim's own impedance torque
    (RobotSim._impedance_core, matrix error ``sin(theta) n``) for the target rotated so that its matrix
    error ``sin(theta') n`` equals the log error ``theta n`` (``theta' = arcsin theta``, SciPy)."""
    from torch_tpgmm.tasks.execute import _lean_kernel
    sim = task.scene.sim
    p = sim.p
    rng = np.random.default_rng(5)
    T = 3
    q0 = 0.5 * (sim.lower + sim.upper) + 0.1
    K = np.stack([np.diag(rng.uniform(1000, 8000, 3)) for _ in range(T)])
    K6, D6 = sim.impedance_gains(K[:, None], 2 * np.sqrt(K)[:, None], 6400.0, 1.0, True)
    for k in range(T):
        q = np.clip(q0 + 0.2 * rng.normal(size=sim.n), sim.lower, sim.upper)
        sim.reset(q, rng.normal(size=sim.n))
        q, qd = sim.state()
        st = p.getLinkState(sim.body, sim.ee_indices[0], computeForwardKinematics=True, physicsClientId=sim.cid)
        R_cur = Rotation.from_quat(st[5])
        e = rng.normal(size=3)
        e *= rng.uniform(0.05, 0.6) / np.linalg.norm(e)                     # the rotation vector R_des R^T
        R_des = (Rotation.from_rotvec(e) * R_cur).as_matrix()
        R_match = (Rotation.from_rotvec(np.arcsin(np.linalg.norm(e)) * e / np.linalg.norm(e)) * R_cur).as_matrix()
        flange = np.array(st[4]) + 0.01 * rng.normal(size=3)
        fl, Rd, Rm = np.tile(flange, (T, 1)), np.tile(R_des, (T, 1, 1)), np.tile(R_match, (T, 1, 1))
        torque = _lean_kernel(sim, fl, None, None, K6, D6, Rd, q0, 25.0, orientation_error="log")
        tau = torque(k, None, None, q.tolist(), qd.tolist(), st)
        ref = sim._impedance_core(q, qd, flange[None], None, None, K6[k], D6[k], Rm[k][None], q0, 25.0)
        np.testing.assert_allclose(tau, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    with pytest.raises(ValueError, match="orientation_error"):
        _lean_kernel(sim, fl, None, None, K6, D6, Rd, q0, 25.0, orientation_error="euler")


@pytest.mark.slow
def test_quick_run_output_contract(tmp_path, monkeypatch):
    """A quick quaternion run, cut to fit the tests' time (4 demonstrations instead of 6, one new situation,
    no dust-free case, the yaw path's figures skipped: tests/test_demo.py draws them), writes the main job's
    metrics keys plus the orientation's; success recomputed from the grains equals the reported one; the
    executed and target quaternions are unit, the orientation error recomputed from them is within the
    reported max, and the executed yaw column is the yaw of the executed quaternion."""
    monkeypatch.setattr(SweepingTask, "n_demos", 4)
    monkeypatch.setattr(exp, "N_BOTH_QUICK", 0)
    monkeypatch.setattr(exp, "_figures", lambda *a, **k: None)
    out = tmp_path / "q"
    metrics = exp.run(out, quick=True, n_new=1, orientation="quaternion", render=False, workers=2)
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["orientation"] == "quaternion" and metrics["orientation"] == "quaternion"
    for key in ("success_rate", "dust_collected_mean", "n_reproductions", "visit_rate"):
        assert set(saved[key]) == set(exp.KINDS), key
    for key in ("tracking_rms_m", "pan_inner_size_m", "pan_rim_height_m", "table_height_m",
                "demonstrations_dust_collected", "orientation_tracking_rms_rad", "orientation_tracking_max_rad"):
        assert key in saved, key
    assert 0 < saved["orientation_tracking_rms_rad"] <= saved["orientation_tracking_max_rad"] < 0.5
    inner, rim = saved["pan_inner_size_m"], saved["pan_rim_height_m"]
    npz = np.load(out / "reproductions.npz")
    n = sum(saved["n_reproductions"].values())
    ok = {k: [] for k in exp.KINDS}
    for r in range(n):
        qe, qt, ex = npz[f"exec_quat_{r}"], npz[f"target_quat_{r}"], npz[f"exec_{r}"]
        assert qe.shape == (len(ex), 4) and qt.shape == (len(ex), 4) and ex.shape[1] == 4
        np.testing.assert_allclose(np.linalg.norm(qe, axis=1), 1, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(qt, axis=1), 1, atol=1e-9)
        ang = 2 * np.arccos(np.clip(np.abs(np.sum(qe * qt, 1)), 0, 1))          # angle between orientations
        assert ang.max() <= saved["orientation_tracking_max_rad"] + 1e-9
        d = (ex[:, 3] - quaternion_yaw(qe) + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(d).max() < 1e-9
        g1, area, pan = npz[f"grains_end_{r}"], npz[f"grain_area_{r}"], npz[f"pan_{r}"]
        c, s = np.cos(pan[2]), np.sin(pan[2])
        u = c * (g1[:, 0] - pan[0]) + s * (g1[:, 1] - pan[1])
        v = -s * (g1[:, 0] - pan[0]) + c * (g1[:, 1] - pan[1])
        inside = (np.abs(u) <= inner[0] / 2) & (np.abs(v) <= inner[1] / 2) & (g1[:, 2] <= rim)
        ok[str(npz[f"kind_{r}"])].append(all(inside[area == j].mean() >= 0.8 for j in (0, 1) if np.any(area == j)))
    assert saved["n_reproductions"] == {k: len(ok[k]) for k in exp.KINDS}
    assert saved["n_reproductions"]["new_all_frames"] == saved["n_reproductions"]["new_robot_frame_only"] == 1
    for k in exp.KINDS:
        if ok[k]:
            assert saved["success_rate"][k] == pytest.approx(np.mean(ok[k]), abs=1e-12), k
