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


def execute(sim, trajectories: dict, dt: float, measure, k_range=(400.0, 2500.0), orientation=None) -> dict:
    """PyBullet execution of each skill reproduction under task-space impedance:
    ``trajectories = {name: (q (T, n), joint covariance (T, n, n))}`` from joint-space GMR.
    The attractor is FK of the GMR mean (T, E, 3); the stiffness comes from the GMR precision
    mapped to task space, ``Sigma_x = J Sigma_q J^T`` (:func:`~torch_tpgmm.robot.skills.task_covariance`)
    and ``stiffness_from_covariance`` (precise -> stiff, in ``k_range`` 1/s^2); the start is at
    rest at ``q[0]``, orientation held as at ``q[0]`` when the robot has one end link. Not a joint
    replay: the joints go wherever the impedance controller takes them.
    Returns ``{name: measure(execution)}``."""
    from torch_tpgmm.robot.skills import task_covariance
    from torch_tpgmm.dynamics import stiffness_from_covariance

    robot = sim.robot
    out = {}
    for name, (q, cov) in trajectories.items():
        q, cov = q.detach(), cov.detach()
        x = robot.positions(q, limits="clamp").reshape(len(q), -1, 3)
        Sx = task_covariance(robot, robot.clamp(q), cov).reshape(len(q), -1, 3, 3)
        K_t = stiffness_from_covariance(Sx.double(), *k_range).numpy()
        q0 = robot.clamp(q[0]).numpy()
        R0 = robot.forward_kinematics(torch.as_tensor(q0)).reshape(-1, 4, 4)[:, :3, :3].numpy()
        ex = sim.track_task_trajectory(x.numpy(), dt, stiffness=K_t, q0=q0,
                                       R_des=R0 if (orientation if orientation is not None else x.shape[1] == 1) else None,
                                       orientation=orientation if orientation is not None else x.shape[1] == 1)
        out[name] = measure(ex)
    return out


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
