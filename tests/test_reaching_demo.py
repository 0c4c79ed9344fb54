"""The reaching demo's figures a reader understands (issue 11.7): labels with units, legends,
titles that say which situations (and how many) are shown; no warnings; the jumps measured."""
from __future__ import annotations

import warnings

import matplotlib
import pytest

matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402

from torch_tpgmm.experiments import reaching_demo  # noqa: E402

pytestmark = pytest.mark.usefixtures("single_thread")


def test_figures_labelled_and_no_warnings(tmp_path, monkeypatch):
    saved = {}
    original = Figure.savefig

    def recording_savefig(fig, fname, *args, **kwargs):
        saved[str(fname).rsplit("/", 1)[-1]] = [
            (ax.get_xlabel(), ax.get_ylabel(), ax.get_title(), ax.get_legend() is not None) for ax in fig.axes]
        return original(fig, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", recording_savefig)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the demo's output has no warnings
        metrics = reaching_demo.run(tmp_path, quick=True)
    assert set(saved) == {"demonstrations.png", "model_in_frames.png", "reproductions.png", "frame_importance.png"}
    for name, axes in saved.items():
        for xlabel, ylabel, title, legend in axes:
            assert "[" in xlabel and "]" in xlabel, (name, xlabel)  # a unit
            assert "[" in ylabel and "]" in ylabel, (name, ylabel)
            assert title, name
            assert legend, (name, title)
    titles = [t for _, _, t, _ in saved["reproductions.png"]]
    assert "interpolation" in titles[0] and "extrapolation" in titles[1] and "occluded" in titles[2]
    assert all("the first 6 of 20" in t for t in titles)  # how many situations are shown
    assert "All 8 demonstrations" in saved["demonstrations.png"][0][2]
    # the extrapolation jumps are measured, and bounded as explained in the module docstring
    ex = metrics["reproduction"]["extrapolation"]
    assert ex["ground_truth_max_step_m_max"] < ex["max_step_m_max"] < 0.25
    assert metrics["reproduction"]["interpolation"]["max_step_m_max"] < ex["max_step_m_max"]
    # every metrics.json key is explained on the demo's docs page
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "reaching.md").read_text()
    section = page.split("## `metrics.json`", 1)[1].split("\n## ", 1)[0]

    def keys(d):
        for k, v in d.items():
            yield k
            if isinstance(v, dict):
                yield from keys(v)

    cases = {"demonstrated", "interpolation", "extrapolation"}  # documented as reproduction.<case>
    missing = sorted({k for k in keys(metrics) if f"`{k}`" not in section and k not in cases})
    assert not missing, f"explain in docs/reaching.md: {missing}"
