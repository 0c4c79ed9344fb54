"""Dust sweeping with missing frames (4.2): frames, situations, the physical success test, the scene's physics."""
import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.tasks import reproduce
from torch_tpgmm.tasks.sweeping import (DURATIONS, FRAME_NAMES, LAND_MARGIN, PAN_INNER, PAN_RIM, PATH_REACH, PRESS,
                                        SWEEP_MARGIN,
                                        TABLE_Z, Situation, SweepingTask, collected_fractions, dust_in_pan,
                                        frames_from_scene, physical_success, situation_error, sweep_direction,
                                        visit_test)
from torch_tpgmm.tasks.teacher import minimum_jerk, record_kinesthetic, start_posture


@pytest.fixture(scope="module")
def task():
    t = SweepingTask(random_state=3, n_grains=20)
    yield t
    t.scene.close()


def _sit():
    """A situation on the task's nominal line (dust 1 -> dust 2 -> pan along +y)."""
    return SweepingTask.layout(0.05, -0.1, 0.02, [0.0, 0.01, -0.01], [0.005, -0.005, 0.0], [0.05, -0.04, 0.03],
                               [(0.14, 0.06), (0.13, 0.055)])


def _pan_local(uv, pan):
    """Pan-frame table-plane points (n, 2) -> world (n, 2), written out by hand."""
    c, s = np.cos(pan[2]), np.sin(pan[2])
    return np.stack([pan[0] + c * uv[:, 0] - s * uv[:, 1], pan[1] + s * uv[:, 0] + c * uv[:, 1]], -1)


def test_dust_in_pan_against_hand_placed_grains():
    pan = np.array([0.55, 0.2, 0.4])
    ix, iy = 0.5 * PAN_INNER[0], 0.5 * PAN_INNER[1]
    uv = np.array([[0.0, 0.0], [ix - 1e-4, iy - 1e-4], [-ix + 1e-4, -iy + 1e-4], [ix + 2e-3, 0.0], [0.0, -iy - 2e-3],
                   [0.0, 0.0], [0.0, 0.0]])
    z = np.array([-0.02, -0.02, -0.02, 0.0015, 0.0015, TABLE_Z + PAN_RIM + 1e-3, TABLE_Z + PAN_RIM - 1e-3])
    g = np.c_[_pan_local(uv, pan), z]
    expect = np.array([True, True, True, False, False, False, True])    # outside sideways, before the lip, above the rim
    np.testing.assert_array_equal(dust_in_pan(g, pan), expect)
    area = np.array([0, 0, 0, 1, 1, 1, 1])
    np.testing.assert_allclose(collected_fractions(g, area, pan), [1.0, 0.25])
    np.testing.assert_allclose(collected_fractions(g, area, pan, observed=[True, True, True, False]), [1.0, np.nan])
    assert physical_success([1.0, 0.8]) and not physical_success([1.0, 0.79]) and physical_success([np.nan, 0.8])
    assert physical_success([np.nan, np.nan])           # vacuous: nothing to collect
    with pytest.raises(ValueError, match="grains_end"):
        dust_in_pan(np.zeros((3, 2)), pan)
    with pytest.raises(ValueError, match="pan_pose"):
        dust_in_pan(g, [0.5, np.nan, 0.0])


def test_frames_from_pybullet_poses_equal_the_thesis_formulas(task):
    sit = _sit()
    task.build(sit, grains=False)
    fr = task.frames(sit.observed)
    assert fr.A.shape == (4, 5, 5) and fr.b.shape == (4, 5) and bool(fr.mask.all())
    np.testing.assert_array_equal(fr.A[0].numpy(), np.eye(5))
    np.testing.assert_array_equal(fr.b[0].numpy(), np.zeros(5))
    z = {"pan": TABLE_Z, "dust1": TABLE_Z + 0.0005, "dust2": TABLE_Z + 0.0005}  # pan frame at the table top, decal centres
    poses = {"pan": sit.pan, "dust1": sit.dust[0, :3], "dust2": sit.dust[1, :3]}
    for j, name in enumerate(FRAME_NAMES[1:], start=1):
        x, y, a = poses[name]
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        A = np.eye(5)
        A[1:4, 1:4] = R                                      # A_j = blockdiag(1, R_j, 1)
        b = np.array([0.0, x, y, z[name], a])                # b_j = [0, p_j, alpha_j]
        np.testing.assert_allclose(fr.A[j].numpy(), A, atol=1e-7, rtol=0)
        np.testing.assert_allclose(fr.b[j].numpy(), b, atol=1e-7, rtol=0)


def test_absent_dust_is_an_unobserved_frame(task):
    sit = _sit().without(0)
    task.build(sit)
    fr = task.frames(sit.observed)
    assert fr.mask.tolist() == [True, True, False, True]
    assert torch.isnan(fr.A[2]).all() and torch.isnan(fr.b[2]).all()
    assert "dust1" not in task.scene.objects
    pos, area = task.grains()
    assert pos.shape == (20, 3) and np.all(area == 1)          # only the present area's grains


def test_bad_input_raises_naming_it(task):
    bad = _sit()
    bad.dust[1, :2] = bad.dust[0, :2] + 0.02
    with pytest.raises(ValueError, match="overlap"):
        task.build(bad)
    far = _sit()
    far.pan[:2] = [1.2, 0.4]
    with pytest.raises(ValueError, match="pan.*reachable"):
        task.build(far)
    with pytest.raises(ValueError, match="observed"):
        frames_from_scene(task.scene, [True, True, True])
    task.build(_sit(), grains=False)
    model = tg.TPGMM(2, 3, 5, dtype=torch.float64)
    with pytest.raises(ValueError, match="frames"):
        reproduce(task.scene, model, task.frames([True] * 4), 0.1)


def test_sampler_regions_and_reachability(task):
    demos = task.sample_demonstrations(6, 2)
    assert sum(not s.observed.all() for s in demos) == 2
    from scipy.spatial import Delaunay
    interp = task.sample_new(demos, 3, "interpolation")
    extrap = task.sample_new(demos, 3, "extrapolation")
    hulls = [Delaunay(np.array([d.dust[j, :2] for d in demos if d.observed[2 + j]])) for j in range(2)]
    pan_hull = Delaunay(np.array([d.pan[:2] for d in demos]))
    for s in interp:
        assert all(h.find_simplex(s.dust[j, :2][None])[0] >= 0 for j, h in enumerate(hulls))
        assert pan_hull.find_simplex(s.pan[:2][None])[0] >= 0
    for s in extrap:
        assert all(h.find_simplex(s.dust[j, :2][None])[0] < 0 for j, h in enumerate(hulls))
    for s in demos + interp + extrap:
        assert situation_error(s, task.scene.reach) is None
        # the line: dust 1 -> dust 2 -> pan, each next object ahead along the previous one's sweep direction
        if s.observed.all():
            assert (s.dust[1, :2] - s.dust[0, :2]) @ sweep_direction(s.dust[0, 2]) > 0.15
            assert (s.pan[:2] - s.dust[1, :2]) @ sweep_direction(s.dust[1, 2]) > 0.15
    # a demonstration the teacher cannot sweep is replaced by a feasible one with the same absent areas
    for i in (0, 5):
        r = task.redraw_demonstration(demos, i)
        np.testing.assert_array_equal(r.observed, demos[i].observed)
        assert situation_error(r, task.scene.reach, path_reach=PATH_REACH) is None
    with pytest.raises(ValueError, match="i:"):
        task.redraw_demonstration(demos, 6)


def test_teacher_waypoints_sweep_along_the_line(task):
    sit = _sit()
    W = task.waypoints(sit, np.random.default_rng(0), vary=False)
    assert W.shape == (len(DURATIONS) + 1, 4)
    np.testing.assert_allclose(W[3:9, 2], -PRESS, atol=1e-12)             # on the table from dust 1 into the pan
    for j, (a, b) in enumerate([(3, 4), (5, 6)]):
        x, y, yaw, major, minor = sit.dust[j]
        n = sweep_direction(yaw)
        back = 0.5 * minor + (LAND_MARGIN if j == 0 else SWEEP_MARGIN)     # dust 1: the broom lands well behind it
        np.testing.assert_allclose(W[a, :2], [x, y] - back * n, atol=1e-12)
        np.testing.assert_allclose(W[b, :2], [x, y] + (0.5 * minor + SWEEP_MARGIN) * n, atol=1e-12)   # across the minor axis
        np.testing.assert_allclose(W[[a, b], 3], yaw, atol=1e-12)          # head along the major axis
    loc = (W[8, :2] - sit.pan[:2]) @ np.array([[np.cos(sit.pan[2]), -np.sin(sit.pan[2])], [np.sin(sit.pan[2]), np.cos(sit.pan[2])]])
    assert abs(loc[0]) < 1e-12 and -0.5 * PAN_INNER[1] + 0.05 < loc[1] < 0.5 * PAN_INNER[1] - 0.05   # inside the pan
    assert W[8, 3] == sit.pan[2] and W[-1, 2] > 0.03                         # across the pan's width, lifted at the end
    W1 = task.waypoints(sit.without(1), np.random.default_rng(0), vary=False)  # dust 2 absent: the same line
    assert np.all(W1[3:9, 2] == -PRESS)
    d = W1[8, :2] - W1[4, :2]
    e = W1[5, :2] - W1[4, :2]
    assert abs(d[0] * e[1] - d[1] * e[0]) / (np.linalg.norm(d) * np.linalg.norm(e)) < 0.1    # sin of the angle


def test_scripted_sweep_collects_a_pile_and_leaves_other_grains_alone(task):
    """Scene physics: a straight scripted push (the teacher's hand on the gravity-compensated WAM) from
    behind dust 2 across it into the pan collects its grains; dust 1's grains, which the broom never
    touches, stay exactly where they were put (asleep); the table holds them at grain height."""
    sit = _sit()
    task.build(sit, grain_random_state=np.random.default_rng([3, 7]))
    start, area = task.grains()
    assert start.shape == (40, 3) and np.allclose(start[:, 2], TABLE_Z + 0.0016, atol=2e-4)
    n = sweep_direction(sit.pan[2])
    a = sit.dust[1, :2] - 0.06 * n
    b = sit.pan[:2] + 0.05 * n
    W = np.array([np.r_[a, 0.04, sit.dust[1, 2]], np.r_[a, -PRESS, sit.dust[1, 2]], np.r_[b, -PRESS, sit.pan[2]],
                  np.r_[b, 0.04, sit.pan[2]]])
    path = minimum_jerk(W, [0.4, 1.6, 0.3], task.scene.sim.dt)
    rec = record_kinesthetic(task.scene, path, start_posture(task.scene, W[0, :3], W[0, 3]), wrist_stiffness=150.0,
                             manage_loose=True)
    end, _ = task.grains()
    frac = collected_fractions(end, area, sit.pan)
    assert frac[1] >= 0.9, frac
    np.testing.assert_array_equal(end[area == 0], start[area == 0])     # untouched grains stay put
    assert frac[0] == 0.0
    assert rec.x[:, 2].min() > -2 * PRESS                                 # the table held the broom up


def test_visit_test_is_only_geometric():
    sit = _sit()
    d1, d2 = sit.dust[:, :3]
    end = np.r_[sit.pan[:2], 0.03, sit.pan[2]]
    path = np.array([[0.45, -0.22, 0.1, 0.0], np.r_[d1[:2], 0.0, d1[2]], np.r_[d2[:2], 0.0, d2[2] + np.pi], end])
    assert visit_test(path, sit)["visited"]                      # yaw modulo pi (symmetric head)
    assert not visit_test(path[[0, 2, 1, 3]], sit)["visited"]    # wrong order
    high = path.copy()
    high[1, 2] = 0.05
    assert not visit_test(high, sit)["visited"]                  # not touching the dust
    assert visit_test(path[[0, 2, 3]], sit.without(0))["visited"]  # dust 1 absent: not needed


def test_unreachable_start_is_reported_not_raised(task):
    # a [t, x] model whose attractor starts 1.4 m from the base (beyond the WAM's reach): no IK
    # solution for the start; the reproduction runs from the closest posture and is flagged
    from torch_tpgmm.tasks.execute import REASONS
    task.build(_sit(), grains=False)
    t = np.arange(21) * 0.01
    x = np.c_[np.full(21, 1.4), np.zeros(21), np.full(21, 0.1)]
    fr = tg.Frames(torch.eye(4, dtype=torch.float64)[None], torch.zeros(1, 4, dtype=torch.float64))
    model = tg.TPGMM(1, 1, 4, dtype=torch.float64, init="kbins", max_iter=5,
                     reg_covar=1e-6).fit(torch.as_tensor(np.c_[t, x]), fr)
    rep = reproduce(task.scene, model, fr, 0.05)
    assert not rep.followed and rep.reason == "start_unreachable" and rep.reason in REASONS
    assert "start pose unreachable" in rep.message
    assert len(rep.t) >= 1 and np.isfinite(rep.x).all() and np.isfinite(rep.max_error) and rep.max_error > 0.3


def test_joint_limit_contact_is_named():
    from torch_tpgmm.tasks.execute import _limit_contact
    lo, hi = -np.ones(3), np.ones(3)
    Q = np.zeros((10, 3))
    assert _limit_contact(Q, lo, hi, 0.01) == ""
    Q[4:, 1] = -1.0
    msg = _limit_contact(Q, lo, hi, 0.01)
    assert "joint 2 at its lower limit -1 rad from t = 0.040 s" == msg


def test_a_case_in_a_worker_process_equals_the_serial_run():
    """The experiment's reproductions are independent: one case run in a spawned worker process gives
    the same executed path and grain positions, to the bit, as the same case run here."""
    from torch_tpgmm.experiments.sweeping import _pool_map, run_case
    t = np.arange(81) * 0.01
    sit = _sit()
    n = sweep_direction(sit.dust[1, 2])
    a, b = sit.dust[1, :2] - 0.06 * n, sit.dust[1, :2] + 0.06 * n
    x = np.c_[minimum_jerk(np.array([np.r_[a, 0.02, sit.dust[1, 2]], np.r_[a, -0.003, sit.dust[1, 2]],
                                     np.r_[b, -0.003, sit.dust[1, 2]]]), [0.3, 0.5], 0.01)]
    fr = tg.Frames(torch.eye(5, dtype=torch.float64)[None], torch.zeros(1, 5, dtype=torch.float64))
    one = tg.TPGMM(3, 1, 5, init="kbins", reg_covar=1e-6, dtype=torch.float64).fit(torch.as_tensor(np.c_[t, x]), fr)
    # the same single-frame model as a 4-frame one (frames 2-4 carry the robot frame's Gaussians; only the robot
    # frame is given to new_robot_frame_only)
    params = (one.weights.detach().numpy(), one.means.detach().numpy().repeat(4, 0),
              one.covariances.detach().numpy().repeat(4, 0))
    job = dict(seed=5, index=0, kind="new_robot_frame_only", pan=sit.pan, dust=sit.dust, n_grains=20, params=params,
               duration=0.8, render=False)
    serial = run_case(job)
    worker = _pool_map(run_case, [job, dict(job, index=1)], 2)[0]
    np.testing.assert_array_equal(serial["x"], worker["x"])
    np.testing.assert_array_equal(serial["grains_end"], worker["grains_end"])
    assert not np.array_equal(serial["grains_start"], serial["grains_end"])   # the broom moved some grains


def test_a_situation_the_teacher_cannot_sweep_is_replaced(monkeypatch):
    """record_demonstrations keeps 6 demonstrations: a situation whose every teacher attempt fails the
    dust-in-pan test is replaced by another of the same observed frames, and the replacement is counted."""
    import torch_tpgmm.experiments.sweeping as ex
    calls = []

    def fake_record(job):                       # the teacher fails in demonstration 2's first situation only
        calls.append(job["index"])
        ok = job["index"] != 2
        return dict(t=np.zeros(1) if ok else None, x=np.zeros((1, 4)) if ok else None, q=None, frames=None,
                    collected=np.array([1.0 if ok else 0.5, 1.0]), attempts=1 if ok else ex.MAX_DEMO_ATTEMPTS,
                    rejected=[] if ok else [np.array([0.5, 1.0])] * ex.MAX_DEMO_ATTEMPTS, cpu_s=0.0)

    monkeypatch.setattr(ex, "record_demo", fake_record)
    task = SweepingTask(random_state=4, n_grains=0)
    try:
        first = task.sample_demonstrations(6, 2)
        task.rng = np.random.default_rng(4)      # the same draws again inside record_demonstrations
        demos, recs = ex.record_demonstrations(task, workers=1)
    finally:
        task.scene.close()
    assert calls == [0, 1, 2, 3, 4, 5, 1002]
    assert [r["situations_replaced"] for r in recs] == [0, 0, 1, 0, 0, 0]
    assert recs[2]["attempts"] == ex.MAX_DEMO_ATTEMPTS + 1 and len(recs[2]["rejected"]) == ex.MAX_DEMO_ATTEMPTS
    assert not np.allclose(demos[2].pan, first[2].pan) and np.allclose(demos[1].pan, first[1].pan)
    np.testing.assert_array_equal(demos[2].observed, first[2].observed)
