"""Plotting helpers (torch_tpgmm.plotting) with the Agg backend: they draw, limits are sane."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import matplotlib as mpl  # noqa: E402

mpl.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Ellipse, FancyArrow  # noqa: E402

from torch_tpgmm import plotting  # noqa: E402
from torch_tpgmm.mixtures.gmm import GMM  # noqa: E402
from helpers import make_demos_txy

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture
def ax():
    fig, ax = plt.subplots(figsize=(4, 3))
    yield ax
    plt.close(fig)


@pytest.fixture(scope="module")
def fitted():
    X, lengths = make_demos_txy()
    gmm = GMM(6, 3, dtype=torch.float64).fit(X, lengths=lengths)  # converges (53 iterations)
    return X, lengths, gmm


def _inside(ax, x, y):
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    return x0 <= x <= x1 and y0 <= y <= y1


def test_ellipse_parameters_axis_aligned_and_rotated():
    w, h, a = plotting.ellipse_parameters(np.diag([4.0, 1.0]), 1.0)
    assert w == pytest.approx(4.0) and h == pytest.approx(2.0) and (abs(a) % 180) == pytest.approx(0.0, abs=1e-9)
    R = np.array([[math.cos(0.5), -math.sin(0.5)], [math.sin(0.5), math.cos(0.5)]])
    w, h, a = plotting.ellipse_parameters(R @ np.diag([9.0, 1.0]) @ R.T, 2.0)
    assert w == pytest.approx(12.0) and h == pytest.approx(4.0)
    assert math.radians(a) % math.pi == pytest.approx(0.5)


def test_plot_gmm_ellipses_draws_each_component(ax, fitted):
    X, lengths, gmm = fitted
    patches = plotting.plot_gmm_ellipses(
        ax, gmm.means, gmm.covariances, dims=(1, 2), n_std=(1.0, 2.0), color="tab:blue", weights=gmm.weights
    )
    assert len(patches) == 12 and all(isinstance(p, Ellipse) for p in patches)
    assert len(ax.patches) == 12
    for mu in gmm.means.detach().numpy():
        assert _inside(ax, mu[1], mu[2])
    # the data's extent is covered by the 2-sigma ellipses' limits
    x0, x1 = ax.get_xlim()
    assert x0 < X[:, 1].min().item() + 0.3 and x1 > X[:, 1].max().item() - 0.3
    assert all(math.isfinite(v) for v in (*ax.get_xlim(), *ax.get_ylim()))


def test_plot_gmm_ellipses_batched_and_bad_dims(ax):
    mu = torch.zeros(2, 3, 2)
    cov = torch.eye(2).expand(2, 3, 2, 2)
    assert len(plotting.plot_gmm_ellipses(ax, mu, cov, show_means=False)) == 6
    with pytest.raises(ValueError, match="dims"):
        plotting.plot_gmm_ellipses(ax, mu, cov, dims=(0, 0))
    with pytest.raises(ValueError, match="dims"):
        plotting.plot_gmm_ellipses(ax, mu, cov, dims=(0, 5))
    with pytest.raises(ValueError, match="covariances"):
        plotting.plot_gmm_ellipses(ax, mu, cov[..., :1, :1])


def test_plot_gmr_time_band(ax, fitted):
    X, lengths, gmm = fitted
    t = torch.linspace(0, 1, 100, dtype=torch.float64)[:, None]
    with torch.no_grad():
        mean, cov = gmm.regress(t, [0], [1, 2])
    line, band = plotting.plot_gmr(ax, t, mean, cov, dim=0, color="tab:orange", label="GMR")
    np.testing.assert_allclose(line.get_ydata(), mean[:, 0].numpy())
    y0, y1 = ax.get_ylim()
    sd = cov[:, 0, 0].sqrt().max().item()
    assert y0 <= mean[:, 0].min().item() - sd and y1 >= mean[:, 0].max().item() + sd
    assert ax.get_xlim()[0] <= 0.0 and ax.get_xlim()[1] >= 1.0
    with pytest.raises(ValueError, match="dim"):
        plotting.plot_gmr(ax, t, mean, cov, dim=2)
    with pytest.raises(ValueError, match="t"):
        plotting.plot_gmr(ax, t[:5], mean, cov, dim=0)


def test_plot_gmr_planar_tube(ax, fitted):
    X, lengths, gmm = fitted
    t = torch.linspace(0, 1, 60, dtype=torch.float64)[:, None]
    with torch.no_grad():
        mean, cov = gmm.regress(t, [0], [1, 2])
    artists = plotting.plot_gmr(ax, None, mean, cov, dim=(0, 1), every=3)
    assert len(artists) == 1 + 20
    for m in mean.numpy():
        assert _inside(ax, *m)


def test_plot_trajectories_forms(ax):
    X, lengths = make_demos_txy(n_demos=3, n_steps=50)
    lines = plotting.plot_trajectories(ax, X, dims=(1, 2), lengths=lengths)
    assert len(lines) == 3
    lines = plotting.plot_trajectories(ax, X.reshape(3, 50, 3), dims=(1, 2), color="k")
    assert len(lines) == 3
    lines = plotting.plot_trajectories(ax, [X[:50].numpy(), X[50:80]], dims=(1, 2))
    assert len(lines) == 2 and len(lines[1].get_xdata()) == 30
    assert _inside(ax, X[:, 1].min().item(), X[:, 2].min().item())
    assert _inside(ax, X[:, 1].max().item(), X[:, 2].max().item())
    with pytest.raises(ValueError, match="lengths"):
        plotting.plot_trajectories(ax, X, dims=(1, 2), lengths=[10, 10])


def test_plot_frames_from_arrays_and_frames_object(ax):
    c, s = math.cos(0.3), math.sin(0.3)
    # time + 2-D position, A = blockdiag(1, 2 R): a scaled rotated frame and a reflected one
    A = torch.tensor(
        [[[1, 0, 0], [0, 2 * c, -2 * s], [0, 2 * s, 2 * c]], [[1, 0, 0], [0, 1, 0], [0, 0, -1]]], dtype=torch.float64
    )
    b = torch.tensor([[0.0, 1.0, 2.0], [0.0, -3.0, 0.5]], dtype=torch.float64)
    arrows = plotting.plot_frames(ax, (A, b), scale=0.5, dims=(1, 2), labels=["obj 1", "obj 2"])
    assert len(arrows) == 4 and all(isinstance(a, FancyArrow) for a in arrows)
    assert _inside(ax, 1.0, 2.0) and _inside(ax, -3.0, 0.5)
    # the tip of the first arrow of frame 1 is at b + scale * A[pos, 1]
    tip = np.array([1.0 + 0.5 * 2 * c, 2.0 + 0.5 * 2 * s])
    assert _inside(ax, *tip)
    # a masked-out frame is not drawn, NaN allowed there
    A2 = A.clone()
    A2[1] = float("nan")
    assert len(plotting.plot_frames(ax, (A2, b, torch.tensor([True, False])), dims=(1, 2))) == 2
    import torch_tpgmm as tg

    frames = tg.Frames(A.expand(4, 2, 3, 3), b.expand(4, 2, 3))
    assert len(plotting.plot_frames(ax, frames, dims=(1, 2))) == 16
    with pytest.raises(ValueError, match="frames"):
        plotting.plot_frames(ax, "not frames")


def test_plot_frame_importance(ax):
    t = np.linspace(0, 1, 50)
    imp = np.stack([1 - t, t, 0.5 * np.ones_like(t)], 1)
    lines = plotting.plot_frame_importance(ax, t, imp, labels=["start", "goal", "fixed"])
    assert len(lines) == 3
    y0, y1 = ax.get_ylim()
    assert y0 <= 0.0 and 1.0 <= y1 <= 1.2
    assert [txt.get_text() for txt in ax.get_legend().get_texts()] == ["start", "goal", "fixed"]
    fig2, ax2 = plt.subplots()
    plotting.plot_frame_importance(ax2, torch.from_numpy(t), torch.from_numpy(imp), stacked=True)
    assert ax2.get_ylim()[1] >= imp.sum(1).max()
    plt.close(fig2)
    with pytest.raises(ValueError, match="labels"):
        plotting.plot_frame_importance(ax, t, imp, labels=["a"])
    with pytest.raises(ValueError, match="importance"):
        plotting.plot_frame_importance(ax, t[:10], imp)


def test_full_figure_saves_png(tmp_path, fitted):
    X, lengths, gmm = fitted
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    plotting.plot_trajectories(axes[0], X, dims=(1, 2), lengths=lengths, label="demos")
    plotting.plot_gmm_ellipses(axes[0], gmm.means, gmm.covariances, dims=(1, 2), n_std=(1, 2), weights=gmm.weights)
    t = torch.linspace(0, 1, 200, dtype=torch.float64)[:, None]
    with torch.no_grad():
        mean, cov = gmm.regress(t, [0], [1, 2])
    plotting.plot_gmr(axes[0], None, mean, cov, dim=(0, 1), every=10, color="tab:orange", label="GMR")
    A = torch.eye(3, dtype=torch.float64).expand(2, 3, 3).clone()
    A[1, 1:, 1:] = torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=torch.float64)
    b = torch.tensor([[0.0, X[0, 1].item(), X[0, 2].item()], [1.0, X[199, 1].item(), X[199, 2].item()]], dtype=torch.float64)
    plotting.plot_frames(axes[0], (A, b), scale=0.2, dims=(1, 2), labels=["start", "end"])
    axes[0].legend(fontsize=7)
    plotting.plot_trajectories(axes[1], X, dims=(0, 1), lengths=lengths)
    plotting.plot_gmr(axes[1], t, mean, cov, dim=0, label="x")
    t_np = t[:, 0].numpy()
    plotting.plot_frame_importance(axes[2], t_np, np.stack([1 - t_np, t_np], 1), labels=["start", "end"])
    out = tmp_path / "plotting.png"
    fig.savefig(out, dpi=80)
    plt.close(fig)
    assert out.stat().st_size > 10_000
    img = plt.imread(out)
    assert img.shape[0] > 200 and img.std() > 0.05  # not a blank canvas
