"""Pizza-dough task on the simulated WAM (thesis 3.2) and its Fig. 3.6 comparison (issue 13)."""
import json
import math

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.experiments import pizza as ex
from torch_tpgmm.tasks import pizza as pz

CONTRACT = ("rms_same_m", "loglik_same", "ms_per_step", "elongation_interp_mean", "elongation_interp_std",
            "elongation_extrap_mean", "elongation_extrap_std")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pizza")
    # the GPR database keeps the README table's EM budget (ex.GPR_DATABASE_FIT, max_iter=100),
    # which one of its per-demonstration GMMs reaches on the quick run's demonstrations
    with pytest.warns(tg.ConvergenceWarning, match=r"GMM.fit: EM reached max_iter=100 \(1 of \d models\)") as rec:
        metrics = ex.run(out, quick=True, verbose=False)
    cw = [w for w in rec if issubclass(w.category, tg.ConvergenceWarning)]
    assert len(cw) == 1, [str(w.message) for w in cw]  # the other methods' EM converges
    return out, metrics


@pytest.fixture(scope="module")
def scene():
    s = pz.PizzaScene()
    yield s
    s.close()


# ------------------------------------------------------------------------------ output contract
def test_quick_run_contract_and_acceptance(quick_run):
    out, metrics = quick_run
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["methods"].keys() == metrics["methods"].keys()
    for name in ex.REQUIRED:  # the four measures of Fig. 3.6 for at least these
        row = on_disk["methods"][name]
        # a reproduction the robot could not start or follow is reported (with its reason), never NaN
        assert len(row["errors"]) == len(row["failed_reproductions"]), (name, row["errors"])
        assert all(f["reason"] for f in row["failed_reproductions"])
        for key in CONTRACT:
            assert isinstance(row[key], float) and math.isfinite(row[key]), (name, key, row[key])
        assert row["elongation_interp_std"] >= 0 and row["elongation_extrap_std"] >= 0
        assert 0 < row["rms_same_m"] < 0.1
        assert row["ms_per_step"] > 0
    assert not on_disk["methods"]["TP-GMM"]["failed_reproductions"]
    # executed reproductions follow their attractor
    assert on_disk["tracking_rms_m"] < 0.01
    assert on_disk["n_failed_reproductions"] == sum(len(r["failed_reproductions"]) for r in on_disk["methods"].values())
    for f in ("fig_3_4_same_situations.png", "fig_3_5_new_situations.png", "fig_3_6_comparison.png",
              "snapshots_tpgmm.png", "table.md"):
        assert (out / f).stat().st_size > 200, f
    assert "TP-GMM" in (out / "table.md").read_text()


def test_thesis_methods_and_claims(quick_run):
    """The four methods of Fig. 3.6 are the rows flagged ``thesis_method``; ``claims`` gives, beside
    each measure, the thesis's claim and whether it holds, and its verdict follows from the numbers."""
    out, metrics = quick_run
    rows = metrics["methods"]
    assert metrics["thesis_methods"] == list(ex.REQUIRED)
    assert all(rows[n]["thesis_method"] for n in ex.REQUIRED)
    assert all(not r["thesis_method"] for n, r in rows.items() if n not in ex.REQUIRED)
    gp = rows["GPR + GMM database"]["gpr_hyperparameters"]
    assert gp["selection"] == "leave_one_out" and gp["loo_criterion_min_m"] <= gp["loo_criterion_max_m"]
    claims = {c["measure"]: c for c in metrics["claims"]}
    assert set(claims) == {"rms_same_m", "loglik_same", "ms_per_step", "elongation_extrap_mean", "elongation_extrap_std"}
    for key, sign in (("rms_same_m", 1), ("loglik_same", -1), ("elongation_extrap_mean", -1)):
        c = claims[key]
        vals = {n: rows[n][key] for n in ex.REQUIRED}
        assert c["numbers"] == pytest.approx(vals)
        best = sorted(vals.values(), key=lambda v: sign * v)
        assert c["held"] == (sign * vals["TP-GMM"] == sign * best[0] and best[0] != best[1])
        assert (c["reason"] is None) == c["held"]
    c = claims["ms_per_step"]
    assert c["held"] == all(rows["TP-GMM"][k] < rows["multi-streams GMR"][k] for k in ("ms_per_step", "ms_per_step_online"))
    for f in ("fig_3_6_rms_same.png", "fig_3_6_loglik_same.png"):
        assert (out / f).stat().st_size > 2000, f
    assert "holds here" in (out / "table.md").read_text()


def test_reproductions_npz_contract(quick_run):
    out, metrics = quick_run
    z = np.load(out / "reproductions.npz")
    n = sum(1 for k in z.files if k.startswith("exec_"))
    M = len(metrics["methods"])
    # every reproduction executed: 4 same, 1 interp, 1 extrap (quick), but those the robot could not follow
    assert n == M * (4 + 1 + 1) - metrics["n_failed_reproductions"]
    T = int(round(metrics["settings"]["duration_s"] / pz.SAMPLE_DT)) + 1
    kinds = {}
    for r in range(n):
        e, d = z[f"exec_{r}"], z[f"dough_{r}"]
        assert e.shape == (T, 3) and np.all(np.isfinite(e))
        assert d.shape == (5,)
        k, m = str(z[f"kind_{r}"]), str(z[f"method_{r}"])
        assert k in ("same", "interp", "extrap") and m in metrics["methods"]
        kinds[(m, k)] = kinds.get((m, k), 0) + 1
        # executed path close to its attractor (the 100 Hz samples of the 1 kHz run)
        assert np.sqrt(((e - z[f"attractor_{r}"]) ** 2).sum(-1).mean()) < 0.01
    for m, row in metrics["methods"].items():
        for k, n_k in (("same", 4), ("interp", 1), ("extrap", 1)):
            n_failed = sum(f["kind"] == k for f in row["failed_reproductions"])
            assert kinds.get((m, k), 0) == n_k - n_failed


def test_elongation_recomputed_from_npz(quick_run):
    """metrics.json's elongation means are the Fig. 3.6 score of the stored executed paths."""
    out, metrics = quick_run
    z = np.load(out / "reproductions.npz")
    n = sum(1 for k in z.files if k.startswith("exec_"))
    for r in range(n):
        if str(z[f"method_{r}"]) == "TP-GMM" and str(z[f"kind_{r}"]) == "extrap":
            s = pz.elongation_score(z[f"exec_{r}"], z[f"dough_{r}"])
            assert s == pytest.approx(metrics["methods"]["TP-GMM"]["elongation_extrap_mean"], abs=1e-12)


# ------------------------------------------------------------------------------ frames (3.2)
@pytest.mark.parametrize("dough", [[0.55, -0.05, 0.3, 0.2, 0.12], [0.62, 0.18, -1.2, 0.22, 0.1],
                                   [0.5, 0.0, 0.0, 0.18, 0.18]])
def test_frames_from_pybullet_pose_equal_thesis_formula(scene, dough):
    scene.set_dough(dough)
    A, b = scene.dough_frames()
    x, y, a = dough[:3]
    c, s = math.cos(a), math.sin(a)
    A_ref = torch.zeros(2, 4, 4, dtype=torch.float64)
    A_ref[0] = torch.eye(4, dtype=torch.float64)
    A_ref[1] = torch.tensor([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]], dtype=torch.float64)
    b_ref = torch.tensor([[0, 0, 0, 0], [0, x, y, pz.TABLE_Z + 0.5 * pz.DOUGH_THICKNESS]], dtype=torch.float64)
    assert (A - A_ref).abs().max() < 1e-12
    assert (b - b_ref).abs().max() < 1e-12


def test_demonstration_positions_are_fk_of_recorded_joints(scene):
    demo = scene.record_demonstration([0.55, 0.02, 0.4, 0.2, 0.12], np.random.default_rng(3), duration=1.0)
    assert demo.x.shape == (101, 3) and demo.q.shape == (101, 7)
    # the tool point = the tool link's pose (FK of the recorded joints) + the tool offset along its z
    T = scene.sim.robot.forward_kinematics(torch.as_tensor(demo.q)).numpy().reshape(-1, 4, 4)
    x = T[:, :3, 3] + T[:, :3, 2] * pz.TOOL_LENGTH
    assert np.abs(x - demo.x).max() < 1e-9
    # the robot did move (guided by the teacher's hand, not replayed from the script), not exactly on the plan
    assert np.linalg.norm(demo.x[-1] - demo.x[0]) > 0.02
    p = scene.sim.p
    for k in (0, 50, 100):  # PyBullet's own forward kinematics of the same joints
        for j, a in zip(scene.sim.joint_indices, demo.q[k]):
            p.resetJointState(scene.sim.body, j, float(a), 0.0, physicsClientId=scene.sim.cid)
        st = p.getLinkState(scene.sim.body, scene.sim.ee_indices[0], computeForwardKinematics=True,
                            physicsClientId=scene.sim.cid)
        assert np.abs(np.array(st[4]) - T[k, :3, 3]).max() < 1e-5


def test_frames_from_poses_rejects_wrong_frame_sets():
    with pytest.raises(ValueError, match="positions"):
        pz.frames_from_poses(np.zeros((2, 2)), np.tile(np.eye(3), (2, 1, 1)))
    with pytest.raises(ValueError, match="rotations"):
        pz.frames_from_poses(np.zeros((2, 3)), np.tile(np.eye(3), (3, 1, 1)))
    with pytest.raises(ValueError, match="rotations"):
        pz.frames_from_poses(np.zeros((1, 3)), 2 * np.eye(3)[None])
    # a reproduction asked with the wrong number of frames
    A = torch.eye(4, dtype=torch.float64).expand(3, 4, 4)
    with pytest.raises(ValueError, match="frames"):
        ex._regress(None, torch.zeros(5, 1, dtype=torch.float64), A, torch.zeros(3, 4, dtype=torch.float64))


# ------------------------------------------------------------------------------ bad situations
def test_bad_situations_raise_naming_the_dough():
    with pytest.raises(ValueError, match="dough.*base"):
        pz.check_dough([0.2, 0.0, 0.0, 0.2, 0.12])        # on top of the robot's base
    with pytest.raises(ValueError, match="dough.*reachable"):
        pz.check_dough([0.86, 0.2, 0.0, 0.2, 0.12])       # beyond the arm's reach
    with pytest.raises(ValueError, match="dough.*worktop"):
        pz.check_dough([0.5, 0.6, 0.0, 0.2, 0.12])        # off the table
    with pytest.raises(ValueError, match="dough"):
        pz.check_dough([0.5, 0.0, 0.0, 0.1, 0.2])         # minor > major
    with pytest.raises(ValueError, match="dough"):
        pz.check_dough([0.5, float("nan"), 0.0, 0.2, 0.1])
    with pytest.raises(ValueError, match="dough"):
        pz.PizzaScene.set_dough(None, [0.2, 0.0, 0.0, 0.2, 0.12])


def test_execute_rejects_invalid_attractor(scene):
    scene.set_dough([0.55, 0.0, 0.0, 0.2, 0.12])
    mu = np.full((10, 3), 0.3)
    mu[3, 1] = np.nan
    with pytest.raises(ValueError, match="attractor"):
        scene.execute((mu, None))


# ------------------------------------------------------------------------------ sampler, teacher, score
def test_situation_regions():
    demo = pz.sample_situations("demo", 4, random_state=0)
    assert np.array_equal(demo, pz.sample_situations("demo", 4, random_state=0))
    interp = pz.sample_situations("interp", 10, random_state=1, demo_doughs=demo)
    extrap = pz.sample_situations("extrap", 10, random_state=2, demo_doughs=demo)
    assert pz.in_hull(interp[:, :2], demo[:, :2]).all()
    assert not pz.in_hull(extrap[:, :2], demo[:, :2]).any()
    assert (pz._hull_distance(extrap[:, :2], demo[:, :2]) >= pz.EXTRAP_MARGIN).all()
    lo, hi = demo.min(0), demo.max(0)
    assert ((interp[:, 2:] >= lo[2:]) & (interp[:, 2:] <= hi[2:])).all()
    for d in np.concatenate([demo, interp, extrap]):
        pz.check_dough(d)
    with pytest.raises(ValueError, match="region"):
        pz.sample_situations("far", 2)


def test_teacher_plan_follows_the_task():
    d = np.array([0.56, 0.05, 0.5, 0.2, 0.12])
    W, dur = pz.teacher_waypoints(d, variability=0.0, duration=8.0)
    assert dur.sum() == pytest.approx(8.0, abs=1e-12) and len(dur) == len(W) - 1
    c = np.array([d[0], d[1], pz.SURFACE_Z])
    assert np.allclose(W[2, :3], c)                       # onto the dough centre
    strokes = W[3:7, :3] - c                              # back and forth along the minor axis
    u_minor = pz.yaw_rotation(d[2])[:, 1]
    assert np.allclose(strokes, np.outer(strokes @ u_minor, u_minor), atol=1e-15)
    assert np.allclose(np.abs(strokes @ u_minor), 0.4 * d[4])
    assert W[-1, 2] == pytest.approx(pz.SURFACE_Z + 0.15)  # lifted
    assert np.all(W[:, 3] == d[2])                        # pin along the major axis
    path = pz.minimum_jerk(W, dur, 1e-4)  # fine sampling: the stroke ends (at rest) are hit to ~1e-9
    assert pz.elongation_score(path[:, :3], d) == pytest.approx(8 * 0.4 * d[4], abs=1e-9)  # a + 2a + 2a + 2a + a


def test_elongation_score_closed_form():
    d = np.array([0.55, 0.05, 0.7, 0.2, 0.12])  # major 0.2, minor 0.12
    R = pz.yaw_rotation(d[2])
    s = np.linspace(-0.05, 0.05, 201)
    c = np.array([d[0], d[1], pz.SURFACE_Z])
    along_minor = c + s[:, None] * R[:, 1]
    along_major = c + s[:, None] * R[:, 0]
    back_forth = np.concatenate([along_minor, along_minor[::-1]])
    assert pz.elongation_score(along_minor, d) == pytest.approx(0.1, abs=1e-12)
    assert pz.elongation_score(back_forth, d) == pytest.approx(0.2, abs=1e-12)
    assert pz.elongation_score(along_major, d) == pytest.approx(-0.1, abs=1e-12)
    lifted = along_minor + np.array([0.0, 0.0, 0.05])  # above the surface: no datapoint counts
    assert pz.elongation_score(lifted, d) == 0.0
    # only the part over the ellipse counts: minor semi-axis 0.06, a stroke from -0.1 to 0.1
    long = c + np.linspace(-0.1, 0.1, 2001)[:, None] * R[:, 1]
    assert pz.elongation_score(long, d) == pytest.approx(0.12, abs=2.5e-4)  # two 1e-4 steps at the rim
    with pytest.raises(ValueError, match="path"):
        pz.elongation_score(np.zeros((5, 2)), d)


def test_registry_has_the_fig_3_6_methods():
    for name in ex.REQUIRED:
        assert name in ex.METHODS
    with pytest.raises(ValueError, match="methods"):
        ex.run("/nonexistent-never-written", methods=["nope"], verbose=False)


def test_start_postures_hold_the_same_pin_pose(scene):
    """Every start posture PizzaScene.start_postures offers puts the pin's lowest line at the same point
    with the same (symmetric: mod pi) yaw, tool perpendicular to the worktop; the first is posture()'s."""
    from torch_tpgmm.tasks.scene import tool_yaw
    x, yaw = np.array([0.312, -0.034, 0.351]), 0.454
    cands = scene.start_postures(x, yaw)
    assert len(cands) >= 2
    q_first, y_first = scene.posture(x, yaw)
    np.testing.assert_allclose(cands[0][0], q_first, atol=1e-12)
    for q, y in cands:
        T = scene.sim.robot.forward_kinematics(torch.as_tensor(q)).numpy().reshape(4, 4)
        pt, yw = scene.scene.tool_point(T)
        np.testing.assert_allclose(pt, x, atol=2e-3)
        assert abs(math.remainder(float(yw) - yaw, math.pi)) < 2e-2 and abs(math.remainder(y - yaw, math.pi)) < 1e-9
        assert np.all(q >= scene.sim.lower) and np.all(q <= scene.sim.upper)
    assert len({tuple(np.round(q, 3)) for q, _ in cands}) == len(cands)


def _without_timings(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in ("fit_s", "ms_per_step", "ms_per_step_online")}


def test_two_workers_equal_the_serial_run(quick_run, tmp_path):
    """``workers=2`` (one job per method, each in its own scene) gives the serial run's metrics for those
    methods, apart from the timings."""
    _, serial = quick_run
    names = ["TP-GMM", "standard PGMM"]
    par = ex.run(tmp_path, quick=True, methods=names, workers=2, snapshots=False, verbose=False)
    for n in names:
        assert _without_timings(par["methods"][n]) == _without_timings(serial["methods"][n]), n
