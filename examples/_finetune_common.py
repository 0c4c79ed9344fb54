"""Pieces shared by the fine-tuning examples (``finetune_wam.py``, ``finetune_coman.py``).

Not part of the library: plotting, threads, the command line and the metrics file.
"""
from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path

import torch


@contextlib.contextmanager
def one_torch_thread():
    """Run with one torch thread (small tensors: fastest on shared cores), then restore."""
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n_threads)


def output_folder(out) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def execute(sim, trajectories: dict, dt: float, measure) -> dict:
    """PyBullet execution (computed-torque tracking) of each joint trajectory (T, n_joints):
    ``{name: measure(execution)}``."""
    return {name: measure(sim.track_joint_trajectory(q.numpy(), dt)) for name, q in trajectories.items()}


def plot_task_loss(ax, hist) -> None:
    """The fine-tuning curve: task loss per Adam step (log scale)."""
    ax.semilogy(hist.task_loss)
    ax.set_xlabel("Adam step")
    ax.set_ylabel("task loss (m^2)")
    ax.set_title(f"reduction {100 * hist.reduction:.2f}%")


def new_figure(n_panels: int = 3):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(1, n_panels, figsize=(14, 4))


def save_figure(fig, out: Path, name: str, metrics: dict) -> None:
    """``out/<name>.png``; its path goes to ``metrics["figure"]``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=100)
    plt.close(fig)
    metrics["figure"] = str(out / f"{name}.png")


def write_metrics(out: Path, metrics: dict) -> dict:
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def parser(description: str, default_out: str) -> argparse.ArgumentParser:
    """``--out --quick --seed --steps``; the example adds its own constraint option."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", default=default_out)
    ap.add_argument("--quick", action="store_true", help="reduced size (used by the tests)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=None)
    return ap
