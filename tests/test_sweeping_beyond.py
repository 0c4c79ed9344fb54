"""Issue 23's measurements on the physical dust-sweeping task (experiments.sweeping_beyond).

The --quick run checks the output contract and recomputes the stay-put test from the saved 1 kHz
trajectories; the frame-selection test runs on the sweeping teacher's planned paths (no simulator)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import planned_sweeping_demonstrations

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("new_all_frames", "new_one_missing", "new_both_missing")
STRATEGIES = ("observed", "mean", "broad", "infer")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("beyond")
    proc = subprocess.run([sys.executable, "-m", "torch_tpgmm.experiments.sweeping_beyond", "--out", str(out), "--quick",
                           "--no-render", "--workers", "2"], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "metrics.json").read_text()), np.load(out / "reproductions.npz")


def test_quick_run_output_contract(quick_run):
    m, npz = quick_run
    assert set(m["success_rate"]) == set(KINDS) == set(m["n_reproductions"])
    for k in KINDS:
        assert m["n_reproductions"][k] >= 1 and 0.0 <= m["success_rate"][k] <= 1.0
    assert isinstance(m["stay_put_test"], str) and m["stay_put_radius_m"] == 0.03
    th = m["thesis_model_both_missing"]
    assert th["n_reproductions"] == m["n_reproductions"]["new_both_missing"] and 0.0 <= th["success_rate"] <= 1.0
    assert set(m["missing_frame_strategies"]) == set(STRATEGIES) == set(m["missing_frame_strategies_regress_ms"])
    for s in STRATEGIES:
        assert 0.0 <= m["missing_frame_strategies"][s]["new_one_missing"] <= 1.0
        assert m["missing_frame_strategies_regress_ms"][s] > 0
    fi = m["frame_inference"]
    assert fi["n"] == 2 * m["n_reproductions"]["new_all_frames"] == len(fi["position_error_m"]) == len(fi["yaw_error_rad"])
    assert fi["position_error_m_median"] == pytest.approx(np.median(fi["position_error_m"]))
    assert all(0 <= e <= np.pi / 2 for e in fi["yaw_error_rad"])
    ta = m["third_area"]
    assert ta["n"] >= 1 and len(ta["collected_fraction_per_area"]) == ta["n"]
    assert all(len(f) == 3 for f in ta["collected_fraction_per_area"])
    sel = m["frame_selection"]
    assert sel["frames"] == ["robot", "pan", "dust1", "dust2", "distractor"] and len(sel["relevance"]) == 5
    assert sel["criterion"] == "relevance" and sel["bic"]["criterion"] == "bic"
    assert sel["bic"]["frames"] == sel["frames"] and sel["relevance_threshold"] == pytest.approx(0.1 / 5)
    settings = m["settings"]
    assert settings["n_stay_put_demonstrations"] >= 1
    assert settings["pattern_model"]["n_components"] == 6 + 1


def test_quick_run_stay_put_recomputed_from_trajectories(quick_run):
    """The stay-put verdicts from the saved executed trajectories (every 1 kHz sample), recomputed here;
    the pattern model stays put and the thesis's model does not (it performs its mean sweep)."""
    m, npz = quick_run
    n = sum(1 for k in npz.files if k.startswith("label_"))
    got = {"pattern": [], "thesis": []}
    for r in range(n):
        if str(npz[f"kind_{r}"]) != "new_both_missing":
            continue
        x = npz[f"exec_1khz_{r}"]
        assert x.shape[1] == 4 and len(x) > 5000                       # 5.3 s at 1 kHz
        disp = np.sqrt(((x[:, :3] - x[0, :3]) ** 2).sum(1)).max()
        got[str(npz[f"model_{r}"])].append(bool(npz[f"followed_{r}"]) and disp <= 0.03)
        assert npz[f"grains_end_{r}"].shape == (0, 3)                  # no dust in the scene
    assert np.mean(got["pattern"]) == m["success_rate"]["new_both_missing"]
    assert np.mean(got["thesis"]) == m["thesis_model_both_missing"]["success_rate"]
    assert all(got["pattern"]) and not any(got["thesis"])


def test_the_teacher_stays_put_without_dust():
    """With both dust areas absent every waypoint of the teacher's plan is its (varied) start."""
    from torch_tpgmm.tasks.sweeping import START, Situation, teacher_waypoints
    sit = Situation(np.array([0.57, 0.22, 0.0]), np.full((2, 5), np.nan))
    W = teacher_waypoints(sit, np.random.default_rng(0))
    assert W.shape == (11, 4) and np.all(W == W[0])
    assert np.abs(W[0, :3] - START[:3]).max() < 0.05
    np.testing.assert_array_equal(teacher_waypoints(sit, vary=False), np.repeat(START[None], 11, 0))


def test_reproduce_passes_the_missing_frame_strategy_to_tp_gmr():
    """execute.attractor (what reproduce executes) with missing=name equals TPGMM.regress(..., missing=name);
    missing=None is the thesis's rule; the mean frame changes the attractor of a one-missing situation."""
    from torch_tpgmm.mixtures.tpgmm import TPGMM
    from torch_tpgmm.tasks.execute import attractor

    X, lengths, fr, _ = planned_sweeping_demonstrations()
    model = TPGMM(6, 4, 5, dtype=torch.float64, max_iter=100).fit(X, fr, lengths=lengths)
    one = next(m for m in range(6) if not bool(fr.mask[m].all()))
    frames = fr[one]
    t = torch.arange(0, 5.3001, 0.01, dtype=torch.float64)[:, None]
    _, base, _ = attractor(model, frames, 5.3, 0.01)
    for name in ("observed", "mean"):
        _, mean, cov = attractor(model, frames, 5.3, 0.01, missing=name)
        want, want_cov = model.regress(t, frames, [0], [1, 2, 3, 4], missing=name)
        np.testing.assert_allclose(mean, want.detach().numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(cov, want_cov.detach().numpy(), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(attractor(model, frames, 5.3, 0.01, missing="observed")[1], base)
    assert np.abs(attractor(model, frames, 5.3, 0.01, missing="mean")[1] - base).max() > 1e-3


def test_frame_selection_drops_a_distractor_from_the_sweeping_frames():
    """select_frames (BIC, K = 6) on the sweeping teacher's planned movements (25 Hz) in 6 demonstration
    situations (2 with one dust area absent) plus a random fixed pose per demonstration: the distractor is
    the first frame removed and is not kept, robot, pan and dust 2 are kept, and the distractor's
    relevance is far below every task frame's. (BIC then also removes dust 1 here and on the recorded
    demonstrations: measured, docs/frames_beyond_the_thesis.md; not asserted either way.)"""
    from torch_tpgmm.experiments.sweeping_beyond import distractor_frames
    from torch_tpgmm.mixtures.frame_selection import select_frames

    X, lengths, fr, _ = planned_sweeping_demonstrations()
    fr = distractor_frames(fr, np.random.default_rng(2))
    sel = select_frames(X, fr, lengths=lengths, n_components=6)
    assert sel.path[0][0] == 4 and 4 not in sel.kept
    assert {0, 1, 3} <= set(sel.kept)
    assert float(sel.relevance[4]) < 0.01 * float(sel.relevance[:4].min())
