"""Fine-tune a learned WAM joint-space skill through the robot's FK so the tool passes a new via-point.

Pipeline (3.2 pizza-dough / dust-sweeping setting, simulated):

1. a scripted teacher guides the gravity-compensated WAM in PyBullet through a sweeping stroke
   across the worktop (kinesthetic-like; several demos with seeded variations);
2. a GMM over [t, q] (7 joints) is fitted by EM; time-driven GMR (2.29)-(2.31) reproduces q(t);
3. a new constraint: at t_v the tool must pass a via-point lifted ``--lift`` m above the
   learned path (e.g. over an obstacle); the task loss ||FK(q(t_v)) - x_v||^2 is minimised by
   Adam on the GMM parameters, with a joint-deviation regulariser keeping the rest of the stroke
   and a likelihood term (``-LL_WEIGHT`` x mean log-likelihood of the demonstrations);
4. the skill is executed in PyBullet before and after under task-space impedance (attractor: FK
   of the GMR mean; stiffness from the GMR precision mapped to task space, ``J Sigma_q J^T``;
   tool orientation held), not by replaying joints; the tool's distance to the via-point at
   t_v is measured; figures go to ``--out``.

Run: ``python examples/finetune_wam.py --out /tmp/wam`` (``--quick`` for the test-sized run).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # run from a checkout without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))
import _finetune_common as C  # noqa: E402


LL_WEIGHT, LR = 1e-3, 3e-3   # likelihood-term weight, Adam step


def make_demos(sim, q_home, n_demos, duration, sample_dt, rng):
    """Sweeping strokes: tool from y=-0.25 to y=+0.25 m over the worktop with a forward bulge."""
    x0 = sim.robot.positions(torch.as_tensor(q_home)).numpy()
    demos = []
    for _ in range(n_demos):
        bulge, dz = 0.06 + 0.02 * rng.standard_normal(), 0.01 * rng.standard_normal()

        def teacher(t, bulge=bulge, dz=dz):
            s = np.clip(t / duration, 0.0, 1.0)
            s = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5          # minimum-jerk timing
            y = -0.25 + 0.5 * s
            return x0 + np.array([bulge * np.sin(np.pi * s), y - x0[1], dz * np.sin(np.pi * s)])

        # the demo starts at the stroke's first point: bring the arm there by IK first
        start = torch.as_tensor(teacher(0.0))
        R0 = sim.robot.forward_kinematics(torch.as_tensor(q_home))[:3, :3]
        T0 = torch.eye(4, dtype=torch.float64)
        T0[:3, :3], T0[:3, 3] = R0, start
        q0 = sim.robot.inverse_kinematics(T0, q0=torch.as_tensor(q_home)).q.numpy()
        demos.append(sim.record_demonstration(teacher, duration, q0, sample_dt=sample_dt))
    return demos


def run(out="finetune_wam_out", quick=False, seed=0, lift=0.08, steps=None, plot=True):
    with C.one_torch_thread():
        return _run(out, quick, seed, lift, steps, plot)


def _run(out, quick, seed, lift, steps, plot):
    import torch_tpgmm.robot.kinematics as K
    from torch_tpgmm.robot.skills import fit_joint_skill, finetune, via_point_loss
    from torch_tpgmm.sim import RobotSim

    t_start = time.perf_counter()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    out = C.output_folder(out)
    robot = K.load_robot("wam")
    sim = RobotSim(robot, dt=1e-3, random_state=seed)
    # home: tool 0.6 m in front, 0.25 m above the J1-base level, pointing down
    T_home = torch.eye(4, dtype=torch.float64)
    T_home[:3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))
    T_home[:3, 3] = torch.tensor([0.6, 0.0, 0.25], dtype=torch.float64)
    q_home = robot.inverse_kinematics(T_home, q0=torch.tensor([0.0, 0.8, 0.0, 1.6, 0.0, 0.6, 0.0],
                                                              dtype=torch.float64)).q.numpy()
    duration, sample_dt = 2.0, 0.02
    t0 = time.perf_counter()
    demos = make_demos(sim, q_home, 3 if quick else 5, duration, sample_dt, rng)
    t_demos = time.perf_counter() - t0
    T = len(demos[0].t)
    t = torch.as_tensor(demos[0].t - demos[0].t[0])
    skill = fit_joint_skill(robot, [torch.as_tensor(d.q) for d in demos], t, n_components=6, random_state=seed)

    # new constraint: via-point lifted above the learned path at mid-stroke
    k_v = T // 2
    with torch.no_grad():
        q0_traj, poses0 = skill()
        S0 = skill.joint_trajectory(return_covariance=True)[1]
    X_demo = torch.cat([torch.cat([t[:len(d.q), None], torch.as_tensor(d.q)], 1) for d in demos])
    ll0 = float(skill.gmm.score(X_demo))
    x_before = poses0[:, :3, 3].numpy()
    via = poses0[k_v, :3, 3].detach().clone() + torch.tensor([0.0, 0.0, lift], dtype=torch.float64)

    def task(q, poses):
        return via_point_loss(poses, k_v, via)

    def reg(q, poses):   # joint deviation + the likelihood term (mean log-likelihood of the demonstrations)
        return ((q - q0_traj) ** 2).sum(-1).mean() - LL_WEIGHT * skill.gmm.log_prob(X_demo).mean()

    hist = finetune(skill, task, steps=steps or (150 if quick else 400), lr=LR, reg_weight=1e-2, reg=reg)
    with torch.no_grad():
        q1_traj, poses1 = skill()
        S1 = skill.joint_trajectory(return_covariance=True)[1]
    ll1 = float(skill.gmm.score(X_demo))
    x_after = poses1[:, :3, 3].numpy()

    # PyBullet validation: computed-torque execution of before / after joint trajectories
    def measure(ex):
        k_sim = int(np.argmin(np.abs(ex.t - float(t[k_v]))))
        return {"via_error_m": float(np.linalg.norm(ex.x[k_sim, 0] - via.numpy())),
                "tracking_rms_m": ex.tracking_rms(), "x": ex.x[:, 0]}

    res = C.execute(sim, {"before": (q0_traj, S0), "after": (q1_traj, S1)}, float(t[1] - t[0]), measure)
    sim.close()
    metrics = {
        "task_loss_before": hist.task_loss[0], "task_loss_after": hist.task_loss[-1],
        "loss_reduction": hist.reduction,
        "demo_log_likelihood_before": ll0, "demo_log_likelihood_after": ll1, "demo_log_likelihood_drop": ll0 - ll1,
        "model_via_error_m": float(np.linalg.norm(x_after[k_v] - via.numpy())),
        "pybullet_via_error_before_m": res["before"]["via_error_m"],
        "pybullet_via_error_after_m": res["after"]["via_error_m"],
        "pybullet_tracking_rms_m": res["after"]["tracking_rms_m"],
        "max_joint_change_rad": float((q1_traj - q0_traj).abs().max()),
        "seconds": time.perf_counter() - t_start,
        "seconds_demos": t_demos,
    }
    if plot:
        fig, ax = C.new_figure()
        for d in demos:
            ax[0].plot(d.x[:, 0, 1], d.x[:, 0, 2], color="0.8", lw=1)
            ax[1].plot(d.x[:, 0, 1], d.x[:, 0, 0], color="0.8", lw=1)
        for a, (i, j) in zip(ax[:2], ((1, 2), (1, 0))):
            a.plot(x_before[:, i], x_before[:, j], "b-", label="GMR before")
            a.plot(x_after[:, i], x_after[:, j], "r-", label="GMR after fine-tuning")
            a.plot(res["after"]["x"][:, i], res["after"]["x"][:, j], "k--", lw=1, label="PyBullet (after)")
            a.plot(via[i], via[j], "g*", ms=14, label="via-point")
            a.set_xlabel("xyz"[i] + " (m)")
            a.set_ylabel("xyz"[j] + " (m)")
        ax[0].set_title("tool path, side view")
        ax[1].set_title("tool path, top view")
        ax[0].legend(fontsize=7)
        C.plot_task_loss(ax[2], hist)
        C.save_figure(fig, out, "finetune_wam", metrics)
    return C.write_metrics(out, metrics)


def main(argv=None):
    ap = C.parser(__doc__.splitlines()[0], "finetune_wam_out")
    ap.add_argument("--lift", type=float, default=0.08, help="via-point height above the learned path (m)")
    a = ap.parse_args(argv)
    m = run(a.out, a.quick, a.seed, a.lift, a.steps)
    print(json.dumps(m, indent=2))


if __name__ == "__main__":
    main()
