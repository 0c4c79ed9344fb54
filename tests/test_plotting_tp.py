"""TP-GMM figures (Fig. 4.3, 4.4, 4.8) with the Agg backend: they draw, save, and reject bad input."""
from __future__ import annotations

import pytest
import torch

import matplotlib  # noqa: E402
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from torch_tpgmm.plotting import task_parameterized as pt  # noqa: E402
from torch_tpgmm.datasets.via_points import via_point_ground_truth, via_point_task  # noqa: E402
from torch_tpgmm.mixtures.tpgmm import TPGMM  # noqa: E402

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def fitted():
    task = via_point_task(n_demos=4, n_steps=60)  # via frame hidden in demos 0 and 1
    tp = TPGMM(5, 3, 3, dtype=torch.float64).fit(task.X, task.frames, lengths=task.lengths, max_iter=30)
    truth = via_point_ground_truth(task.situations, 60)[1]  # (4, 60, 3) all observed
    return task, tp, truth


def test_demos_in_frames(fitted, tmp_path):
    task, tp, _ = fitted
    fig, axes = pt.plot_demos_in_frames(tp, task.X, task.frames, lengths=task.lengths,
                                        frame_labels=["robot", "via", "goal"])
    assert len(axes) == 3
    assert "2/4" in axes[1].get_title() or "120/240" in axes[1].get_title()  # via frame partly observed
    assert len(axes[0].patches) >= 5  # 5 local Gaussians (+ frame arrows)
    assert len(axes[1].lines) >= 2  # the 2 demos that saw the via frame
    out = tmp_path / "fig43.png"
    fig.savefig(out, dpi=60)
    assert out.stat().st_size > 1000
    plt.close(fig)


def test_reproductions_importance_and_overview(fitted, tmp_path):
    task, tp, truth = fitted
    t = task.X[:60, :1]
    sits = [truth[2], truth[3].with_mask(torch.tensor([True, False, True]))]
    demos = [task.demo(2)[0], task.demo(3)[0]]
    fig, axes = pt.plot_reproductions(tp, t, sits, [0], [1, 2], demos=demos, frames_every=30)
    assert "no frame 2" in axes[1].get_title()
    plt.close(fig)
    fig, axes = pt.plot_importance_timelines(tp, t, sits, [0], [1, 2])
    line = axes[1].lines[1]  # the hidden frame's importance: 0 everywhere
    assert float(abs(line.get_ydata()).max()) == 0.0
    plt.close(fig)
    fig, axes = pt.plot_tpgmm_overview(tp, t, sits, [0], [1, 2], demos=demos, frame_labels=["robot", "via", "goal"])
    assert axes.shape == (3, 2)
    fig.savefig(tmp_path / "fig44.png", dpi=60)
    plt.close(fig)
    # moving frames (leading dim T) and fixed frames (no leading dim) both draw
    fig, _ = pt.plot_reproductions(tp, t, [truth[1][0]], [0], [1, 2])
    plt.close(fig)


def test_precision_plot(fitted):
    task, tp, truth = fitted
    t = task.X[:60, :1]
    p = torch.stack([tp.precision(t, truth[m], [0], [1, 2]).detach() for m in range(4)])
    fig, ax = plt.subplots()
    arts = pt.plot_precision(ax, t, p, label="all frames")
    assert len(arts) == 2 and ax.get_yscale() == "log"
    plt.close(fig)


def test_bad_input(fitted):
    task, tp, truth = fitted
    t = task.X[:60, :1]
    with pytest.raises(ValueError, match="dims"):
        pt.plot_reproductions(tp, t, [truth[0]], [0], [1, 2], dims=(0, 1))
    with pytest.raises(ValueError, match="frame_labels"):
        pt.plot_demos_in_frames(tp, task.X, task.frames, lengths=task.lengths, frame_labels=["a"])
    with pytest.raises(ValueError, match="frames"):
        pt.plot_demos_in_frames(tp, task.X, truth[0], lengths=task.lengths)  # 60 frame rows for 240 datapoints
    fig, ax = plt.subplots()
    with pytest.raises(ValueError, match="precision"):
        pt.plot_precision(ax, t, -torch.ones(60))
    with pytest.raises(ValueError, match="axes"):
        pt.plot_reproductions(tp, t, [truth[0], truth[1]], [0], [1, 2], axes=[ax])
    plt.close(fig)
