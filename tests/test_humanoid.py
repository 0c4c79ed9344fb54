"""Issue 14: the humanoid's bimanual skills (thesis 3.3) on the simulated COMAN.

One ``--quick`` run of ``python -m torch_tpgmm.experiments.humanoid`` (module-scoped) checks the
output contract and the acceptance points, and one of its skills run again in two worker processes
checks that the workers do not change the numbers; small unit tests check the per-step TP-GMR
against ``TPGMM.regress``, the per-direction frame importance, and the bad-input errors.
"""
from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.dynamics import BimanualSystem, SpringDamperSystem
from torch_tpgmm.mixtures.frames import Frames
from torch_tpgmm.tasks import humanoid as H
from torch_tpgmm.dynamics import BlockStiffness, stiffness_from_covariance
from torch_tpgmm.tasks.humanoid_control import BimanualController, Broom, SimulationError, StepTPGMR, add_floor



@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """One ``--quick`` run of the experiment's command line, in this process (its ``main``: the
    flags and the output contract are the same; no second interpreter and imports)."""
    from torch_tpgmm.experiments.humanoid import main
    out = tmp_path_factory.mktemp("humanoid")
    threads = torch.get_num_threads()
    try:
        assert main(["--out", str(out), "--quick"]) == 0
    finally:
        torch.set_num_threads(threads)
    return out, json.loads((out / "metrics.json").read_text())


def test_contract(quick_run):
    out, m = quick_run
    keys = {
        "clapping": ["hand_distance_at_clap_m", "other_hand_importance_mean", "box_importance_max",
                     "push_peak_deviation_m", "push_relative_recovery_m"],
        "tracking": ["hand_selection_accuracy", "pointing_error_m", "max_joint_acceleration"],
        "sweeping": ["vertical_std_m", "robot_frame_importance_vertical", "robot_frame_importance_horizontal",
                     "box_importance_max", "broom_floor_contact_fraction", "broom_penetration_max_m",
                     "broom_head_height_mean_m"],
    }
    for task, names in keys.items():
        for k in names:
            assert np.isfinite(m[task][k]), (task, k)
    assert np.isfinite(m["tracking_rms_m"])
    for f in ["clapping.png", "tracking.png", "sweeping.png", "snapshot_clapping.png", "snapshot_tracking.png",
              "snapshot_sweeping.png"]:
        assert (out / f).stat().st_size > 2000, f
    img = __import__("matplotlib.pyplot", fromlist=["imread"]).imread(out / "snapshot_sweeping.png")
    assert img.std() > 0.02           # a rendered scene, not a blank image


def test_acceptance(quick_run):
    _, m = quick_run
    assert m["tracking_rms_m"] < 0.01
    c, t, s = m["clapping"], m["tracking"], m["sweeping"]
    assert c["n_claps"] >= 1
    assert c["clap_distance_error_m"] < 0.02
    assert c["other_hand_importance_mean"] > max(c["torso_importance_mean"], c["box_importance_max"])
    assert c["box_importance_max"] < 0.05
    assert c["push_peak_deviation_m"] > 0.02            # the push did move the hand
    assert c["push_relative_recovery_m"] < 0.005
    assert t["max_joint_acceleration"] < 100.0          # no step when switching (rad/s^2)
    assert t["n_frames"] == 3
    # the broom on the floor, read from PyBullet
    assert s["broom_floor_contact_fraction"] >= 0.8
    assert s["broom_penetration_max_m"] <= 0.005
    assert abs(s["broom_head_height_mean_m"]) < 0.005   # a height above the floor, not a world z
    assert min(s["demo_broom_floor_contact_fraction"]) >= 0.8   # the teacher's demonstrations pass it too
    assert s["vertical_std_m"] < 0.01
    assert s["robot_frame_importance_vertical"] > 0.5
    assert s["box_importance_max"] < 0.05


def test_tracking_hand_selection(quick_run):
    """Issue 22 item 2: the closed loop (1 kHz, the other-hand frames at the executed hands)
    selects the demonstrated hands in at least 95 % of the steps, and the hands in use point
    within 5 cm (RMS) of their pointing targets; three frames per arm, K = 3, the default
    k-bins initialisation."""
    _, m = quick_run
    t = m["tracking"]
    assert t["n_frames"] == 3 and t["n_components"] == 3 and t["em_init"].startswith("kbins")
    assert t["hand_selection_accuracy"] >= 0.95
    assert t["pointing_error_m"] < 0.05


def test_clapping_with_the_executed_rotation(quick_run):
    """Issue 22 item 3: the clapping reproduction with the other hand's executed rotation in its
    frame (3.17)/(3.19) and the arms' redundant joints holding the demonstrated hand orientation
    is stable and claps as demonstrated; the coupling's loop gain says why the posture null space
    is not: above the fixed rotation's, below 1 with the orientation held."""
    _, m = quick_run
    e = m["clapping"]["executed_rotation"]
    assert e["posture"] == "orientation" and not e["diverged"]
    assert e["clap_distance_error_m"] < 0.02
    assert e["max_deviation_from_demonstrations_m"] < 2 * e["demonstrations_max_deviation_from_their_mean_m"]
    assert e["push_peak_deviation_m"] > 0.02                          # the push did move the hand
    g = e["loop_gain_max"]
    assert g["executed_posture"] > g["fixed_rotation"]
    assert g["executed_orientation"] < 1.0 and g["fixed_rotation"] < 1.0


@pytest.mark.xfail(strict=True, reason="not met (docs/humanoid.md): under contact the sweeping robot frame's horizontal "
                                       "importance (4.7) is 0.44 in the quick run (0.16-0.44 over seeds): the thesis's "
                                       "'robot frame relevant for the vertical only' holds as a ranking (vertical 0.74), "
                                       "not below 0.2")
def test_sweeping_robot_frame_horizontal_not_met(quick_run):
    _, m = quick_run
    assert m["sweeping"]["robot_frame_importance_horizontal"] < 0.2


def test_tracking_importance_and_pattern(quick_run):
    """The tracking metrics: every phase, hand and frame; the importances of a hand sum to 1; each
    claim's verdict follows from its numbers."""
    _, m = quick_run
    t = m["tracking"]
    imp = t["importance_by_phase"]
    assert set(imp) == {"box_right", "box_middle", "box_left"}
    for phase in imp.values():
        assert set(phase) == {"right_hand", "left_hand"}
        for hand in phase.values():
            assert set(hand) == {"box", "torso", "other_hand"}
            assert sum(hand.values()) == pytest.approx(1.0, abs=1e-9)
    for c in t["thesis_pattern"]:
        if "most important for the pointing hand" in c["claim"]:
            assert c["held"] == (max(c["numbers"], key=c["numbers"].get) == "box")
        elif "most important for the resting hand" in c["claim"]:
            assert c["held"] == (max(c["numbers"], key=c["numbers"].get) == "torso")
        elif "not relevant" in c["claim"]:
            assert c["held"] == all(v < 1 / 3 for v in c["numbers"].values())
    assert t["thesis_pattern_held"] == all(c["held"] for c in t["thesis_pattern"])
    # the measured pattern on the sides (quick run, seed 0): box frame for the pointing hand, torso for the resting one
    assert imp["box_right"]["right_hand"]["box"] > 0.5 and imp["box_right"]["left_hand"]["torso"] > 0.5
    assert imp["box_left"]["left_hand"]["box"] > 0.5 and imp["box_left"]["right_hand"]["torso"] > 0.5


#: measured times in metrics.json besides "timing": every other number is the same with any workers
TIMED_SWEEPING = ("real_time_factor",)


def test_two_workers_equal_the_serial_run(quick_run, tmp_path):
    """Issue 24 item 5: a skill of the quick run as a job in two spawned workers at once
    (``pool_map(evaluate_skill, ..., workers=2)``, the jobs of ``run(workers=2)``, each in its own
    PyBullet world) gives the numbers of the serial run, apart from the measured times. Sweeping is
    the skill (the shortest, about 6 s); the whole quick and full runs with ``--workers 2`` are
    compared in docs/humanoid.md."""
    from torch_tpgmm.experiments.humanoid import evaluate_skill
    from torch_tpgmm.experiments.parallel import pool_map
    _, serial = quick_run
    jobs = [dict(skill="sweeping", out=str(tmp_path / f"w{i}"), config=serial["config"],
                 random_state=serial["config"]["seed"]) for i in range(2)]
    for job in jobs:
        Path(job["out"]).mkdir()
    par = [json.loads(json.dumps(r["metrics"])) for r in pool_map(evaluate_skill, jobs, workers=2)]
    untimed = [k for k in serial["sweeping"] if k not in TIMED_SWEEPING]
    for m in par:
        assert set(m) == set(serial["sweeping"])
        assert {k: m[k] for k in untimed} == {k: serial["sweeping"][k] for k in untimed}
    for job in jobs:
        assert sorted(f.name for f in Path(job["out"]).glob("*.png")) == ["snapshot_sweeping.png", "sweeping.png"]


def test_run_bad_input(tmp_path):
    from torch_tpgmm.experiments.humanoid import evaluate_skill, run
    with pytest.raises(ValueError, match="random_state"):
        run(tmp_path, quick=True, random_state=0.5)
    with pytest.raises(ValueError, match="workers"):
        run(tmp_path, quick=True, workers=0)
    with pytest.raises(ValueError, match="backend"):
        run(tmp_path, quick=True, backend="threads")
    for skills in ((), ("clapping", "juggling")):
        with pytest.raises(ValueError, match="skills"):
            run(tmp_path, quick=True, skills=skills)
    with pytest.raises(ValueError, match="skill"):
        evaluate_skill(dict(skill="juggling", out=str(tmp_path), config={}, random_state=0))


# ---------------------------------------------------------------------------- units
@functools.lru_cache(maxsize=None)
def _toy_bimanual(seed=0):
    """A small time-driven bimanual model in 3-D (torso, box, other hand), fitted directly."""
    g = torch.Generator().manual_seed(seed)
    M, T = 3, 60
    t = torch.linspace(0, 1, T, dtype=torch.float64)
    xr = torch.stack([0.25 + 0 * t, -0.15 + 0.1 * torch.sin(np.pi * t) ** 2, 0 * t], -1)
    demos_r, demos_l, boxes = [], [], []
    for m in range(M):
        c = 0.02 * torch.randn(3, generator=g, dtype=torch.float64)
        demos_r.append(xr + c + 0.002 * torch.randn(T, 3, generator=g, dtype=torch.float64))
        demos_l.append(xr * torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64) + c
                       + 0.002 * torch.randn(T, 3, generator=g, dtype=torch.float64))
        boxes.append(torch.rand(T, 3, generator=g, dtype=torch.float64))
    box = torch.cat(boxes)
    fr = H.bimanual_frames(box.numpy(), np.broadcast_to(np.eye(3), (M * T, 3, 3)))
    return BimanualSystem.from_demonstrations(t.repeat(M)[:, None], torch.cat(demos_l), torch.cat(demos_r), fr,
                                              lengths=[T] * M, dt=0.01, n_components=3, kP=100.0)


def test_step_tpgmr_equals_tpgmr():
    system = _toy_bimanual()
    T = 50
    box = np.random.default_rng(0).uniform(0, 1, (T, 3))
    t = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
    shared = H.bimanual_frames(box, np.broadcast_to(np.eye(3), (T, 3, 3)))
    reg = StepTPGMR([system.right, system.left], t, shared, other_frame=-1)
    xo = np.array([[0.25, 0.12, 0.01], [0.24, -0.13, -0.02]])
    # uncoupled: the other hand as a fixed shared frame, every step's moments precomputed
    fixed = [Frames.cat([shared, BimanualSystem.other_hand_frames(torch.as_tensor(xo[h]).expand(T, 3), 1)],
                        dim="frames") for h in range(2)]
    unc = [StepTPGMR([s], t, fixed[h], other_frame=None) for h, s in enumerate((system.right, system.left))]
    for n in (0, 17, 49):
        mean, cov = reg.regress(n, xo)
        for h, s in enumerate((system.right, system.left)):
            m_ref, c_ref = s.model.regress(t[n:n + 1], fixed[h][n:n + 1], [0], [1, 2, 3])
            np.testing.assert_allclose(mean[h], m_ref.detach().numpy()[0], atol=1e-12)
            np.testing.assert_allclose(cov[h], c_ref.detach().numpy()[0], atol=1e-14)
            m_u, c_u = unc[h].regress(n, None)
            np.testing.assert_allclose(m_u[0], m_ref.detach().numpy()[0], atol=1e-12)
            np.testing.assert_allclose(c_u[0], c_ref.detach().numpy()[0], atol=1e-14)


def test_step_tpgmr_with_rotation_equals_tpgmr():
    """With the other hand's rotation in its frame (3.17)/(3.19), A = blockdiag(1, R): the per-step
    TP-GMR of ``set_rotation`` equals TPGMM.regress on those frames, and the rotation holds for
    ``rotation_every`` steps."""
    from scipy.spatial.transform import Rotation
    system = _toy_bimanual()
    hands = (system.right, system.left)
    T = 40
    t = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
    box = np.random.default_rng(0).uniform(0, 1, (T, 3))
    shared = H.bimanual_frames(box, Rotation.random(T, random_state=1).as_matrix())
    reg = StepTPGMR(hands, t, shared, other_frame=-1, rotation_every=5)
    rng = np.random.default_rng(2)
    for n0 in (0, 10, 35):
        R = Rotation.random(2, random_state=n0).as_matrix()
        reg.set_rotation(n0, R)
        for n in (n0, n0 + 4):
            xo = 0.1 * rng.standard_normal((2, 3))
            mean, cov = reg.regress(n, xo)
            for h, s in enumerate(hands):
                fr = Frames.cat([shared[n:n + 1], BimanualSystem.other_hand_frames(
                    torch.as_tensor(xo[h:h + 1]), 1, torch.as_tensor(R[h:h + 1]))], dim="frames")
                m_ref, c_ref = s.model.regress(t[n:n + 1], fr, [0], [1, 2, 3])
                np.testing.assert_allclose(mean[h], m_ref.detach().numpy()[0], atol=1e-12)
                np.testing.assert_allclose(cov[h], c_ref.detach().numpy()[0], atol=1e-14)
    # a rotation per step known before the run (set_rotations) = set_rotation at that step
    Rs = Rotation.random(2 * T, random_state=7).as_matrix().reshape(T, 2, 3, 3)
    reg.set_rotations(Rs)
    one = StepTPGMR(hands, t, shared, other_frame=-1, rotation_every=1)
    xo = 0.1 * rng.standard_normal((2, 3))
    for n in (0, 13, 39):
        one.set_rotation(n, Rs[n])
        for a, b in zip(reg.regress(n, xo), one.regress(n, xo)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="rotations"):
        reg.set_rotations(Rs[:5])


def test_bimanual_fit_uses_the_other_hands_rotation():
    """``from_demonstrations(rotation_left=, rotation_right=)``: each hand's last frame is the
    other hand with its rotation, the same TP-GMM as one fitted on frames built from the poses."""
    from scipy.spatial.transform import Rotation
    g = np.random.default_rng(5)
    T, M = 40, 3
    t = np.tile(np.linspace(0, 1, T), M)[:, None]
    xr = 0.1 * g.standard_normal((M * T, 3)) + [0.25, -0.15, 0.0]
    xl = xr + [0.0, 0.3, 0.0] + 0.01 * g.standard_normal((M * T, 3))
    Rr = Rotation.from_rotvec(0.3 * g.standard_normal((M * T, 3))).as_matrix()
    Rl = Rotation.from_rotvec(0.3 * g.standard_normal((M * T, 3))).as_matrix()
    T_ = torch.as_tensor
    fit = dict(init="kbins")
    sysm = BimanualSystem.from_demonstrations(T_(t), T_(xl), T_(xr), None, lengths=[T] * M, dt=0.01, n_components=2, rotation_left=T_(Rl),
                                              rotation_right=T_(Rr), model_options=fit)
    ref = SpringDamperSystem.from_demonstrations(T_(t), T_(xl), Frames.from_poses(T_(xr)[:, None], T_(Rr)[:, None]),
                                                 lengths=[T] * M, dt=0.01, n_components=2, model_options=fit)
    torch.testing.assert_close(sysm.left.model.means, ref.model.means, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(sysm.left.model.covariances, ref.model.covariances, rtol=1e-10, atol=1e-14)
    plain = BimanualSystem.from_demonstrations(T_(t), T_(xl), T_(xr), None, lengths=[T] * M, dt=0.01, n_components=2, model_options=fit)
    assert (plain.left.model.means - sysm.left.model.means).abs().max() > 1e-3     # the rotation mattered
    with pytest.raises(ValueError, match="rotation_left"):
        BimanualSystem.from_demonstrations(T_(t), T_(xl), T_(xr), None, lengths=[T] * M, dt=0.01, n_components=2, rotation_left=T_(Rl[:5]))


def test_block_stiffness_equals_dynamics():
    """The NumPy stiffness map of the control loop equals dynamics.stiffness_from_covariance
    (log mapping) to 1e-12, inside and outside (clipped) the precision range."""
    rng = np.random.default_rng(3)
    k_min, k_max = np.array([200.0, 50.0]), np.array([800.0, 400.0])
    lo, hi = np.array([1e2, 3e3]), np.array([1e5, 2e6])
    stiff = BlockStiffness(k_min, k_max, lo, hi)
    for _ in range(20):
        Q, _ = np.linalg.qr(rng.standard_normal((2, 3, 3)))
        w = 10.0 ** rng.uniform(-7, -1.5, (2, 3))                      # some eigenvalues clipped
        cov = (Q * w[:, None, :]) @ Q.transpose(0, 2, 1)
        K6, S6 = stiff(cov)
        for h in range(2):
            K_ref = stiffness_from_covariance(torch.as_tensor(cov[h]), k_min[h], k_max[h], (lo[h], hi[h])).numpy()
            blk = slice(3 * h, 3 * h + 3)
            np.testing.assert_allclose(K6[blk, blk], K_ref, rtol=0, atol=1e-12 * np.abs(K_ref).max())
            np.testing.assert_allclose(S6[blk, blk] @ S6[blk, blk], K_ref, rtol=0, atol=1e-12 * np.abs(K_ref).max())
        assert np.all(K6[:3, 3:] == 0) and np.all(S6[3:, :3] == 0)
    with pytest.raises(ValueError, match="k_min"):
        BlockStiffness(k_min, k_min / 2, lo, hi)


def _law_reference(sim, ctl, hands, shared, t, run, n, u):
    """The torques of the control law at step ``n`` of ``run`` by the plain formulas with the
    general functions (``TPGMM.regress``, ``dynamics.stiffness_from_covariance``,
    ``RobotSim.end_effector`` / ``mass_matrix`` / ``inverse_dynamics``), for the null-space joint
    acceleration ``u (n,)``."""
    q, qd = run.q[n], run.qd[n]
    x, xd, xv, vv = (a[n].reshape(6) for a in (run.x, run.xd, run.x_ref, run.xd_ref))
    y, K, S = np.zeros(6), np.zeros((6, 6)), np.zeros((6, 6))
    for h, s in enumerate(hands):
        fr = Frames.cat([shared[n:n + 1], BimanualSystem.other_hand_frames(
            torch.as_tensor(run.x[n, 1 - h][None]), 1, torch.as_tensor(run.R[n, 1 - h][None]))], dim="frames")
        m, c = s.model.regress(t[n:n + 1], fr, [0], [1, 2, 3])
        Kh = stiffness_from_covariance(c[0].detach(), s.kP_min, s.kP_max, s.precision_range).numpy()
        w, V = np.linalg.eigh(Kh)
        blk = slice(3 * h, 3 * h + 3)
        y[blk], K[blk, blk], S[blk, blk] = m.detach().numpy()[0], Kh, (V * np.sqrt(w)) @ V.T
    av = K @ (y - xv) - np.repeat([s.kV for s in hands], 3) * vv
    a6 = av + ctl.kr_scale * (K @ (xv - x)) + 2.0 * np.sqrt(ctl.kr_scale) * (S @ (vv - xd))
    sim.reset(q, qd)
    J = sim.end_effector(q, qd)[2][:, :3].reshape(6, sim.n)
    M, bias = sim.mass_matrix(q), sim.inverse_dynamics(q, qd, np.zeros(sim.n))
    tau0 = M @ u
    MinvJT = np.linalg.solve(M, J.T)
    return J.T @ np.linalg.solve(J @ MinvJT + 1e-8 * np.eye(6), a6 - MinvJT.T @ tau0) + tau0 + bias


def _toy_run(sim, T=300, **run_options):
    """The toy bimanual model reproduced on COMAN from ``Q_READY`` for ``T`` steps: (controller,
    hands, shared frames, inputs t (T, 1), regressor, run)."""
    system = _toy_bimanual()
    hands = (system.right, system.left)
    t = torch.as_tensor(1e-3 * np.arange(T) + 0.2)[:, None]
    box = np.random.default_rng(4).uniform(0, 1, 3) + 0.1 * H.s_path(T)       # within the toy's boxes
    shared = H.bimanual_frames(box, np.broadcast_to(np.eye(3), (T, 3, 3)))
    reg = StepTPGMR(hands, t, shared, other_frame=-1)
    ctl = BimanualController(sim, hands)
    return ctl, hands, shared, t, reg, ctl.run(reg, H.Q_READY, **run_options)


def test_control_law_equals_reference():
    """The loop's law (per-step TP-GMR, NumPy stiffness, stacked operational-space solve) gives
    the torques of the plain formulas with the general functions (TPGMM.regress,
    dynamics.stiffness_from_covariance, RobotSim.end_effector / mass_matrix /
    inverse_dynamics) on the states of a recorded reproduction, to 1e-12."""
    from torch_tpgmm.sim import RobotSim
    sim = RobotSim("coman")
    q0 = H.Q_READY
    ctl, hands, shared, t, reg, run = _toy_run(sim)
    assert np.ptp(run.x, 0).max() > 0.01                                       # the hands moved
    # the rotations the other-hand frames take (PyBullet's hand orientations) are the hands' (FK of q)
    R_fk = sim.robot.forward_kinematics(torch.as_tensor(run.q), limits="ignore")[..., :3, :3].numpy()
    assert np.abs(run.R - R_fk).max() < 5e-6             # (PyBullet's float32 quaternions)
    worst = 0.0
    for n in range(0, len(run.t), 23):
        q, qd = run.q[n], run.qd[n]
        x, xd, xv, vv = (a[n].reshape(6) for a in (run.x, run.xd, run.x_ref, run.xd_ref))
        tau = ctl.law(reg, n, q.tolist(), qd.tolist(), q, qd, x, xd, xv, vv, q0, R=run.R[n])[0]
        u = ctl.k_null * (q0 - q) - 2.0 * np.sqrt(ctl.k_null) * qd
        tau_ref = _law_reference(sim, ctl, hands, shared, t, run, n, u)
        worst = max(worst, float(np.abs(tau - tau_ref).max() / np.abs(tau_ref).max()))
    sim.close()
    assert worst < 1e-12, worst                 # 3e-15 measured


def test_orientation_null_space_equals_reference():
    """The null space holding the hands' orientations
    (``BimanualController.orientation_null_space``): its joint acceleration lies in each arm's
    positional null space (the hands' task is untouched), equals ``nu lstsq(J_w nu, alpha)`` with
    the null vector from SciPy, ``alpha = k_o e - 2 sqrt(k_o) w`` (Siciliano's orientation
    error), and the law's torques with it equal the plain formulas; in a run towards targets
    tilted by 0.1 rad, the error along the direction the redundant joint turns decays."""
    from scipy.linalg import null_space
    from scipy.spatial.transform import Rotation
    from torch_tpgmm.robot.ik import orientation_error
    from torch_tpgmm.sim import RobotSim
    sim = RobotSim("coman")
    T = 300
    R0 = sim.robot.forward_kinematics(torch.as_tensor(H.Q_READY))[..., :3, :3].numpy()
    targets = np.broadcast_to(Rotation.from_rotvec([0.1, 0.0, 0.0]).as_matrix() @ R0, (T, 2, 3, 3))
    ctl, hands, shared, t, reg, run = _toy_run(sim, T, orientation_targets=targets)
    dofs = H.arm_dofs(sim.robot.joint_names)
    k_o = ctl.k_orientation
    worst, along = 0.0, []
    for n in range(0, T, 23):
        q, qd = run.q[n], run.qd[n]
        x, xd, xv, vv = (a[n].reshape(6) for a in (run.x, run.xd, run.x_ref, run.xd_ref))
        tau = ctl.law(reg, n, q.tolist(), qd.tolist(), q, qd, x, xd, xv, vv, H.Q_READY, R=run.R[n],
                      R_target=targets[n])[0]
        sim.reset(q, qd)
        J6 = sim.end_effector(q, qd)[2]                                        # (2, 6, n)
        u = np.zeros(sim.n)
        for h in range(2):
            d = dofs[h]
            nu = null_space(J6[h, :3][:, d])[:, 0]
            c = J6[h, 3:][:, d] @ nu
            e = orientation_error(run.R[n, h], targets[n, h])
            alpha = k_o * e - 2.0 * np.sqrt(k_o) * (J6[h, 3:][:, d] @ qd[d])
            u[d] = nu * np.linalg.lstsq(c[:, None], alpha, rcond=None)[0][0]
            if h == 0:                                                          # the right hand's error along c
                along.append(abs(c @ e) / np.linalg.norm(c))
        J, _, Jw = sim.jacobians_and_inertia(q.tolist(), angular=True)
        u_law = ctl.orientation_null_space(J, Jw, qd, run.R[n], targets[n])
        np.testing.assert_allclose(u_law, u, rtol=0, atol=1e-10 * max(1.0, np.abs(u).max()))
        assert np.abs(J @ u_law).max() < 1e-12 * max(1.0, np.abs(u_law).max())   # in the positional null space
        tau_ref = _law_reference(sim, ctl, hands, shared, t, run, n, u)
        worst = max(worst, float(np.abs(tau - tau_ref).max() / np.abs(tau_ref).max()))
    sim.close()
    assert worst < 1e-9, worst
    assert along[0] > 0.05 and along[-1] < 0.2 * along[0], along
    with pytest.raises(ValueError, match="orientation_targets"):
        BimanualController(RobotSim("coman"), hands).run(reg, H.Q_READY, orientation_targets=targets[:5])


def test_coupling_loop_gain_equals_autograd():
    """``coupling_loop_gain``: the eigenvalues of the coupled attractor map's Jacobian, with the
    TP-GMR derivatives by autograd (the other hand's frame origin and a rotation
    ``expm(skew(w)) R``) and the arms' rotation-position maps from ``RobotSim.end_effector`` /
    ``mass_matrix``, in the three cases."""
    from scipy.linalg import null_space
    from torch_tpgmm.sim import RobotSim
    sim = RobotSim("coman")
    ctl, hands, shared, t, reg, run = _toy_run(sim)
    run.frame_rotation = None
    box = shared.b[:, 1, 1:].numpy()
    task = H.BimanualTask(BimanualSystem(hands[1], hands[0]), 0.3, [])
    gain = H.coupling_loop_gain(sim, task, run, box, every=120)
    dofs = H.arm_dofs(sim.robot.joint_names)

    def skew(w):
        z = torch.zeros((), dtype=w.dtype)
        return torch.stack([torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]),
                            torch.stack([-w[1], w[0], z])])
    for i, n in enumerate(range(0, len(run.t), 120)):
        dpos, drot = [], []
        for h, s in enumerate(hands):
            xo, Ro = torch.as_tensor(run.x[n, 1 - h]), torch.as_tensor(run.R[n, 1 - h])

            def F(b, w):
                fr = Frames.cat([shared[n:n + 1], BimanualSystem.other_hand_frames(
                    b[None], 1, (torch.linalg.matrix_exp(skew(w)) @ Ro)[None])], dim="frames")
                return s.model.regress(t[n:n + 1], fr, [0], [1, 2, 3])[0][0]
            Jb, Jw_ = torch.autograd.functional.jacobian(F, (xo, torch.zeros(3, dtype=torch.float64)))
            dpos.append(Jb.numpy())
            drot.append(Jw_.numpy())
        sim.reset(run.q[n])
        J6, M = sim.end_effector(run.q[n], np.zeros(sim.n))[2], sim.mass_matrix(run.q[n])
        Wp, Wo = [], []
        for h in range(2):
            d = dofs[h]
            Jv, Ja, Mh = J6[h, :3][:, d], J6[h, 3:][:, d], M[np.ix_(d, d)]
            Js = np.linalg.solve(Mh, Jv.T) @ np.linalg.inv(Jv @ np.linalg.solve(Mh, Jv.T))
            c = Ja @ null_space(Jv)[:, 0]
            Wp.append(Ja @ Js)
            Wo.append(Ja @ Js - np.outer(c, c @ Ja @ Js) / (c @ c))
        for key, Ws in (("fixed_rotation", None), ("executed_posture", Wp), ("executed_orientation", Wo)):
            G = np.zeros((6, 6))
            for h in range(2):
                A = dpos[h] if Ws is None else dpos[h] + drot[h] @ Ws[1 - h]
                G[3 * h:3 * h + 3, 3 * (1 - h):3 * (1 - h) + 3] = A
            assert gain[key][i] == pytest.approx(np.linalg.eigvals(G).real.max(), abs=1e-6), key
    sim.close()


def test_demonstration_box_is_shaken():
    """``random_box_path``: within every 0.5 s the shaken box is not an affine function of time
    (what makes the box frame of a time-driven skill broad in every direction), the unshaken
    one nearly is; both stay inside the workspace."""
    def residual(pos, win=500):
        r = []
        for k in range(0, len(pos) - win, win):
            A = np.stack([np.ones(win), np.arange(win)], -1)
            c, *_ = np.linalg.lstsq(A, pos[k:k + win], rcond=None)
            r.append(np.sqrt(np.mean((pos[k:k + win] - A @ c) ** 2, 0)).min())
        return min(r)
    for seed in range(3):
        shaken, _ = H.random_box_path(np.random.default_rng(seed), 4001)
        smooth, _ = H.random_box_path(np.random.default_rng(seed), 4001, wobble=0.0)
        assert residual(shaken) > 0.005 and residual(smooth) < 0.002
        for pos in (shaken, smooth):
            H.check_box_path(pos)


def test_step_tpgmr_wrong_frame_set():
    system = _toy_bimanual()
    t = torch.zeros(5, 1, dtype=torch.float64)
    with pytest.raises(ValueError, match="shared"):
        StepTPGMR([system.right, system.left], t, Frames.identity(4, 1, batch_shape=(5,), dtype=torch.float64))
    with pytest.raises(ValueError, match="shared"):
        StepTPGMR([system.right, system.left], t, None)


def test_frame_importance_per_dimension():
    system = _toy_bimanual()
    model = system.right.model
    T = 20
    t = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
    box = np.random.default_rng(1).uniform(0, 1, (T, 3))
    fr = Frames.cat([H.bimanual_frames(box, np.broadcast_to(np.eye(3), (T, 3, 3))),
                     BimanualSystem.other_hand_frames(torch.full((T, 3), 0.1, dtype=torch.float64), 1)], dim="frames")
    imp = model.frame_importance(t, fr, [0], [1, 2, 3], per_dimension=True)
    assert imp.shape == (T, 3, 3)
    torch.testing.assert_close(imp.sum(-2), torch.ones(T, 3, dtype=torch.float64))
    # independent reference: (4.7) on the 1-D marginals computed by hand (4.8)
    _, _, h = model.regress(t, fr, [0], [1, 2, 3], return_weights=True)
    A = fr.A
    ref = torch.empty(T, 3, 3, dtype=torch.float64)
    for n in range(T):
        for d in range(3):
            prec = []
            for j in range(3):
                S = A[n, j] @ model.covariances[j] @ A[n, j].T                  # (K, 4, 4)
                cond = S[:, 1 + d, 1 + d] - S[:, 1 + d, 0] ** 2 / S[:, 0, 0]  # 1-D conditional variance
                prec.append(1.0 / (h[n] * cond).sum())
            prec = torch.stack(prec)
            ref[n, :, d] = prec / prec.sum()
    torch.testing.assert_close(imp, ref.detach(), rtol=1e-9, atol=1e-12)
    # one frame: 1 in every direction
    one = tg.TPGMM.from_parameters(model.weights.detach(), model.means[:1].detach(), model.covariances[:1].detach())
    imp1 = one.frame_importance(t, fr.select([0]), [0], [1, 2, 3], per_dimension=True)
    torch.testing.assert_close(imp1, torch.ones(T, 1, 3, dtype=torch.float64))


def test_frame_importance_per_dimension_gradcheck():
    system = _toy_bimanual()
    model = system.right.model
    T = 3
    t = torch.linspace(0.2, 0.8, T, dtype=torch.float64)[:, None]
    box = torch.tensor(np.random.default_rng(2).uniform(0, 1, (T, 3)), requires_grad=True)

    def f(b):
        fr = Frames.cat([H.bimanual_frames(np.zeros((T, 3)), np.broadcast_to(np.eye(3), (T, 3, 3))),
                         BimanualSystem.other_hand_frames(b, 1)], dim="frames")
        return model.frame_importance(t, fr, [0], [1, 2, 3], per_dimension=True)
    assert torch.autograd.gradcheck(f, (box,), eps=1e-6, atol=1e-6)


def test_bad_box_path():
    path = H.s_path(100)
    path[50, 0] = 2.0
    with pytest.raises(ValueError, match="box_path.*reachable workspace"):
        H.check_box_path(path)
    with pytest.raises(ValueError, match="box_path"):
        H.check_box_path(np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match="box_path"):
        H.check_box_path(np.zeros((10, 2)))


def test_lost_constraint_and_nan_are_reported():
    from torch_tpgmm.sim import RobotSim
    sim = RobotSim("coman", collision=False)
    floor = (add_floor(sim, H.FLOOR_Z), H.FLOOR_Z)
    sim.reset(H.start_posture(sim.robot, np.array(H.SWEEP_GRIPS)))
    broom = Broom.attach(sim, H.sweeping_broom(), *floor, tolerance=0.01)
    x = np.array([st[4] for st in sim.p.getLinkStates(sim.body, sim.ee_indices, physicsClientId=sim.cid)])
    broom.check(sim, x, 0.0)                     # attached: fine
    sim.p.removeConstraint(broom.constraints[0], physicsClientId=sim.cid)
    for _ in range(300):                         # the broom falls from the right hand
        sim.step(sim.gravity_torque(sim.state()[0]))
    x = np.array([st[4] for st in sim.p.getLinkStates(sim.body, sim.ee_indices, physicsClientId=sim.cid)])
    with pytest.raises(SimulationError, match="constraint lost"):
        broom.check(sim, x, sim.t)
    with pytest.raises(ValueError, match="tau"):
        sim.step(np.full(sim.n, np.nan))
    sim.close()


def test_broom_floor_contact_read_from_pybullet():
    """The broom's head touches the floor in PyBullet: with the hands placed 1 cm below the broom's
    grips on the floor (the arms set kinematically every step, the broom simulated), PyBullet reports
    contact points with a normal force and the head's lowest point sits on the floor (within the
    soft contact's millimetre); hands 3 cm up: no contact, the head 3 cm up. An independent
    reading of the same distance: ``getClosestPoints``."""
    from torch_tpgmm.sim import RobotSim
    sim = RobotSim("coman", collision=False)
    floor = (add_floor(sim, H.FLOOR_Z), H.FLOOR_Z)
    spec = H.sweeping_broom()
    grips = np.array(H.SWEEP_GRIPS)
    sim.reset(H.start_posture(sim.robot, grips))
    broom = Broom.attach(sim, spec, *floor)
    assert spec.contact_stiffness > 0 and spec.friction > 0

    def hold(q_des, steps=200):
        for _ in range(steps):
            sim.reset(q_des)
            sim.p.stepSimulation(physicsClientId=sim.cid)
        closest = min(c[8] for c in sim.p.getClosestPoints(broom.body, floor[0], 0.1, physicsClientId=sim.cid))
        return broom.state(sim)[1], len(sim.p.getContactPoints(broom.body, floor[0], physicsClientId=sim.cid)), closest

    (height, pen, force), n_contacts, closest = hold(H.start_posture(sim.robot, grips - [0.0, 0.0, 0.01]))
    assert n_contacts > 0 and force > 1.0
    assert abs(height) < 0.002 and 0.0 < pen < 0.005
    assert closest == pytest.approx(-pen, abs=1e-4) and closest == pytest.approx(height, abs=1e-4)
    (height, pen, force), n_contacts, closest = hold(H.start_posture(sim.robot, grips + [0.0, 0.0, 0.03]))
    assert n_contacts == 0 and force == 0.0 and pen == 0.0
    assert height == pytest.approx(0.03, abs=0.005) and closest == pytest.approx(height, abs=1e-4)
    sim.close()


def test_output_importance_equals_hand_computation():
    """The Fig. 3.10 measure: |Sigma_j^-1| ratios of the GMR-weighted output blocks of the frames'
    covariances, computed by hand."""
    system = _toy_bimanual()
    model = system.right.model
    T = 6
    t = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
    box = np.random.default_rng(1).uniform(0, 1, (T, 3))
    fr = Frames.cat([H.bimanual_frames(box, np.broadcast_to(np.eye(3), (T, 3, 3))),
                     BimanualSystem.other_hand_frames(torch.full((T, 3), 0.1, dtype=torch.float64), 1)], dim="frames")
    imp = H.output_importance(model, t.numpy(), fr, [0], [1, 2, 3])
    _, _, h = model.regress(t, fr, [0], [1, 2, 3], return_weights=True)
    h = h.detach().numpy()
    for n in range(T):
        dets = []
        for j in range(3):
            A = fr.A[n, j].numpy()
            S = sum(h[n, k] * (A @ model.covariances[j, k].detach().numpy() @ A.T)[1:, 1:] for k in range(3))
            dets.append(1.0 / np.linalg.det(S))
        np.testing.assert_allclose(imp[n], np.array(dets) / sum(dets), rtol=1e-9)
