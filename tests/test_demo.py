"""The README's main job and usage example run as written."""
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


KINDS = ["same_all_frames", "same_one_missing", "new_all_frames", "new_one_missing", "new_robot_frame_only",
         "new_both_missing"]


def _in_pan_by_hand(grains, pan, inner, rim, table_z):
    """The pan test written out from metrics.json's geometry (independent of tasks.sweeping): the grain's
    centre inside the pan's inner footprint in its frame (x, y, yaw) and not above the rim."""
    c, s = np.cos(pan[2]), np.sin(pan[2])
    u = c * (grains[:, 0] - pan[0]) + s * (grains[:, 1] - pan[1])
    v = -s * (grains[:, 0] - pan[0]) + c * (grains[:, 1] - pan[1])
    return (np.abs(u) <= inner[0] / 2) & (np.abs(v) <= inner[1] / 2) & (grains[:, 2] <= table_z + rim)


def test_demo_cli_is_dust_sweeping(tmp_path):
    """The main job: dust sweeping on the simulated WAM writes every output of the contract; success
    recomputed from reproductions.npz with the pan geometry of metrics.json equals the reported one;
    every kept demonstration passed the dust-in-pan test."""
    out = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, "-m", "torch_tpgmm", "demo", "--out", str(out), "--quick"],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
        env={**__import__("os").environ, "MPLBACKEND": "Agg", "PYTHONWARNINGS": "default"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Warning" not in proc.stderr, proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("success_rate", "dust_collected_mean", "n_reproductions", "visit_rate"):
        assert set(metrics[key]) == set(KINDS), key
    for k in ["tracking_rms_m", "importance_peak_order", "missing_frame_importance_max", "demonstrations_dust_collected",
              "demonstrations_redone", "pan_inner_size_m", "pan_rim_height_m", "table_height_m"]:
        assert k in metrics, k
    assert metrics["missing_frame_importance_max"] == 0.0
    assert metrics["tracking_rms_m"] < 0.01
    assert len(metrics["demonstrations_dust_collected"]) == 6
    assert min(metrics["demonstrations_dust_collected"]) >= 0.95 and metrics["demonstrations_redone"] >= 0
    inner, rim, table_z = metrics["pan_inner_size_m"], metrics["pan_rim_height_m"], metrics["table_height_m"]
    assert len(inner) == 2 and max(inner) <= 0.35 and min(inner) <= 0.30
    npz = np.load(out / "reproductions.npz")
    n = sum(metrics["n_reproductions"].values())
    ok = {k: [] for k in KINDS}
    coll = {k: [] for k in KINDS}
    for r in range(n):
        g0, g1, area = npz[f"grains_start_{r}"], npz[f"grains_end_{r}"], npz[f"grain_area_{r}"]
        assert g0.shape == g1.shape == (len(area), 3) and area.dtype.kind == "i"
        assert npz[f"exec_{r}"].shape[1] == 4 and npz[f"pan_{r}"].shape == (3,) and npz[f"dust_{r}"].shape == (2, 5)
        assert npz[f"observed_{r}"].shape == (4,)
        kind = str(npz[f"kind_{r}"])
        inside = _in_pan_by_hand(g1, npz[f"pan_{r}"], inner, rim, table_z)
        present = [j for j in (0, 1) if np.any(area == j)]
        assert all(len(np.flatnonzero(area == j)) >= 20 for j in present)
        assert set(present) == {j for j in (0, 1) if np.isfinite(npz[f"dust_{r}"][j, 0])}
        ok[kind].append(all(inside[area == j].mean() >= 0.8 for j in present))
        if len(area):
            coll[kind].append(inside.mean())
        assert np.isfinite(g0).all() and np.isfinite(g1).all()
    for k in KINDS:
        assert metrics["n_reproductions"][k] == len(ok[k]) >= 1, k
        assert metrics["success_rate"][k] == pytest.approx(np.mean(ok[k]), abs=1e-12), k
        if coll[k]:
            assert metrics["dust_collected_mean"][k] == pytest.approx(np.mean(coll[k]), abs=1e-12), k
    assert metrics["success_rate"]["same_all_frames"] == 1.0
    for name in ["model_in_frames.png", "reproductions_new_all_frames.png", "precision.png", "snapshots.png",
                 "grains_before_after.png", "sweeping.webp", "model_state_dict.pt", "reproductions.npz"]:
        assert (out / name).stat().st_size > 5_000, name
    from PIL import Image
    with Image.open(out / "sweeping.webp") as im:
        assert im.n_frames >= 10 and im.size[0] >= 480
        im.seek(1)                                   # Pillow reads a WebP frame's duration when it loads it
        im.load()
        assert im.info["duration"] <= 100            # >= 10 frames/s


def test_demo_cli_reaching_task_writes_figures_and_metrics(tmp_path):
    out = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, "-m", "torch_tpgmm", "demo", "--task", "reaching", "--out", str(out), "--quick"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**__import__("os").environ, "MPLBACKEND": "Agg"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    for name in ["demonstrations.png", "model_in_frames.png", "reproductions.png", "frame_importance.png"]:
        assert (out / name).stat().st_size > 10_000, name
    rep = metrics["reproduction"]
    # TP-GMR beats the plain GMM in every situation and reaches the moving target
    for case in ["demonstrated", "interpolation", "extrapolation"]:
        assert rep[case]["rms_error_m_median"] < 0.6 * rep[case]["plain_gmm_rms_error_m_median"]
        assert rep[case]["goal_error_m_median"] < 0.01
    assert rep["interpolation"]["rms_error_m_median"] < 0.06
    # Fig. 4.9: only the start frame seen -> the average demonstration in that frame
    assert rep["only_start_frame"]["rms_to_average_demonstration_m"+"_median"] < 0.03
    assert metrics["log_likelihood_refined"] >= metrics["log_likelihood_em"]
    imp = metrics["frame_importance"]
    assert imp["start_frame_first_10pct"] > 0.9 and imp["target_frame_last_10pct"] > 0.9


def test_readme_usage_example_runs(tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README has no python example"
    monkeypatch.chdir(tmp_path)
    namespace = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102
    assert namespace["mean"].shape == (200, 2)


def test_readme_names_the_two_commands():
    text = (ROOT / "README.md").read_text()
    assert "bash scripts/demo.sh" in text and "bash scripts/test.sh" in text
    ci = (ROOT / ".ci" / "run").read_text()
    assert "scripts/test.sh" in ci
