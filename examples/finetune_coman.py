"""Fine-tune a bimanual COMAN skill through FK: keep both hands at a set distance during a clapping-like movement.

Pipeline (4.2 humanoid setting, simulated):

1. a scripted teacher guides both gravity-compensated arms of the COMAN upper body in PyBullet
   through a clapping-like movement: the hands rise in front of the chest, meet (about 8 cm
   apart) and open again (kinesthetic-like; seeded variations between demos);
2. a GMM over [t, q] (8 joints, both arms) is fitted by EM; time-driven GMR reproduces q(t);
3. new constraint: the hands must stay ``--distance`` m apart during the whole movement (as if
   holding a ball) while the midpoint between them keeps the demonstrated path; the task loss
   mean_t (||p_R - p_L|| - d*)^2 is minimised through FK by Adam on the GMM parameters, with the
   midpoint deviation as regulariser;
   and a likelihood term (``-LL_WEIGHT`` x mean log-likelihood of the demonstrations);
4. the skill is executed in PyBullet before and after under task-space impedance of both
   hands (attractor: FK of the GMR mean; stiffness from the GMR precision mapped to task space,
   ``J Sigma_q J^T``), not by replaying joints; the worst deviation of the simulated hand
   distance from d* and any joint-limit violation are measured; figures go to ``--out``.

Run: ``python examples/finetune_coman.py --out /tmp/coman`` (``--quick`` for the test-sized run).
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

# --quick, model's worst hand-distance error after fine-tuning (CPU s of Adam): LR 6e-3, 800 steps
# 5.4 mm; 6e-3, 1600: 3.0 mm (but likelihood drop 84); 8e-3, 1200: 3.9 mm; 8e-3, 1600: 2.9 mm (drop 21)
LL_WEIGHT, LR, STEPS = 1e-5, 8e-3, 1600
Q_GUESS = [-0.3, -0.2, 0.0, -1.8, -0.3, 0.2, 0.0, -1.8]


def make_demos(sim, n_demos, duration, sample_dt, rng):
    """Clapping-like: midpoint rises and falls, the half-distance closes from 0.18 to ~0.04 m and reopens."""
    demos = []
    for _ in range(n_demos):
        x_fwd, rise, close = 0.22 + 0.01 * rng.standard_normal(), 0.12 + 0.01 * rng.standard_normal(), \
            0.04 + 0.005 * rng.standard_normal()

        def teacher(t, x_fwd=x_fwd, rise=rise, close=close):
            s = np.clip(t / duration, 0.0, 1.0)
            bump = np.sin(np.pi * s) ** 2                         # 0 -> 1 -> 0, zero slope at the ends
            h = 0.18 - (0.18 - close) * bump
            z = 0.0 + rise * bump
            return np.array([[x_fwd, -h, z], [x_fwd, h, z]])

        q0 = sim.robot.inverse_kinematics(torch.as_tensor(teacher(0.0)),
                                          q0=torch.tensor(Q_GUESS, dtype=torch.float64)).q.numpy()
        demos.append(sim.record_demonstration(teacher, duration, q0, sample_dt=sample_dt,
                                              hand_stiffness=1500.0, posture_stiffness=1.0, joint_damping=0.2))
    return demos


def run(out="finetune_coman_out", quick=False, seed=0, distance=0.20, steps=None, plot=True):
    import torch_tpgmm.robot.kinematics as K
    from torch_tpgmm.robot.skills import fit_joint_skill, finetune, hand_distance_loss
    from torch_tpgmm.sim import RobotSim

    t_start = time.perf_counter()
    with C.one_torch_thread():
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        out = C.output_folder(out)
        robot = K.load_robot("coman")
        sim = RobotSim(robot, dt=1e-3, random_state=seed)
        duration, sample_dt = 2.0, 0.02
        demos = make_demos(sim, 3 if quick else 5, duration, sample_dt, rng)
        t = torch.as_tensor(demos[0].t - demos[0].t[0])
        skill = fit_joint_skill(robot, [torch.as_tensor(d.q) for d in demos], t, n_components=8, random_state=seed)
        with torch.no_grad():
            q0_traj, poses0 = skill()
            S0 = skill.joint_trajectory(return_covariance=True)[1]
        X_demo = torch.cat([torch.cat([t[:len(d.q), None], torch.as_tensor(d.q)], 1) for d in demos])
        ll0 = float(skill.gmm.score(X_demo))
        mid0 = poses0[..., :3, 3].mean(-2)

        def task(q, poses):
            return hand_distance_loss(poses, distance)

        def reg(q, poses):
            # midpoint + joint deviation + the likelihood term (mean log-likelihood of the demonstrations)
            return (((poses[..., :3, 3].mean(-2) - mid0) ** 2).sum(-1).mean() + 1e-3 * ((q - q0_traj) ** 2).sum(-1).mean()
                    - LL_WEIGHT * skill.gmm.log_prob(X_demo).mean())

        hist = finetune(skill, task, steps=steps or STEPS, lr=LR, reg_weight=0.1, reg=reg)
        with torch.no_grad():
            q1_traj, poses1 = skill()
            S1 = skill.joint_trajectory(return_covariance=True)[1]
        ll1 = float(skill.gmm.score(X_demo))

        def measure(ex):
            d = np.linalg.norm(ex.x[:, 0] - ex.x[:, 1], axis=-1)
            lo, hi = robot.lower.numpy(), robot.upper.numpy()
            return {"d": d, "t": ex.t, "max_dev": float(np.abs(d - distance).max()),
                    "limit_violation_rad": float(np.maximum(ex.q - hi, lo - ex.q).max().clip(min=0.0)),
                    "tracking_rms_m": ex.tracking_rms()}

        res = C.execute(sim, {"before": (q0_traj, S0), "after": (q1_traj, S1)}, float(t[1] - t[0]), measure)
        sim.close()
        d_model = (poses1[..., 0, :3, 3] - poses1[..., 1, :3, 3]).norm(dim=-1).numpy()
        d_model0 = (poses0[..., 0, :3, 3] - poses0[..., 1, :3, 3]).norm(dim=-1).numpy()
        metrics = {
            "target_distance_m": distance,
            "task_loss_before": hist.task_loss[0], "task_loss_after": hist.task_loss[-1],
            "loss_reduction": hist.reduction,
            "demo_log_likelihood_before": ll0, "demo_log_likelihood_after": ll1, "demo_log_likelihood_drop": ll0 - ll1,
            "model_max_distance_error_m": float(np.abs(d_model - distance).max()),
            "pybullet_max_distance_error_before_m": res["before"]["max_dev"],
            "pybullet_max_distance_error_after_m": res["after"]["max_dev"],
            "pybullet_tracking_rms_m": res["after"]["tracking_rms_m"],
            "pybullet_max_joint_limit_violation_rad": res["after"]["limit_violation_rad"],
            "model_max_joint_limit_violation_rad": float(torch.maximum(q1_traj - robot.upper, robot.lower - q1_traj)
                                                         .max().clamp_min(0.0)),
            "midpoint_rms_change_m": float(((poses1[..., :3, 3].mean(-2) - mid0) ** 2).sum(-1).mean().sqrt()),
            "seconds": time.perf_counter() - t_start,
        }
        if plot:
            fig, ax = C.new_figure()
            tt = t.numpy()
            for d in demos:
                ax[0].plot(d.t - d.t[0], np.linalg.norm(d.x[:, 0] - d.x[:, 1], axis=-1), color="0.8", lw=1)
            ax[0].plot(tt, d_model0, "b-", label="GMR before")
            ax[0].plot(tt, d_model, "r-", label="GMR after fine-tuning")
            ax[0].plot(res["after"]["t"], res["after"]["d"], "k--", lw=1, label="PyBullet (after)")
            ax[0].axhline(distance, color="g", lw=0.8, label="target distance")
            ax[0].set_xlabel("t (s)")
            ax[0].set_ylabel("hand distance (m)")
            ax[0].legend(fontsize=7)
            for e, col in ((0, "b"), (1, "c")):
                ax[1].plot(poses0[:, e, 1, 3], poses0[:, e, 2, 3], col + "-", lw=1)
                ax[1].plot(poses1[:, e, 1, 3], poses1[:, e, 2, 3], "r-", lw=1.5)
            ax[1].set_xlabel("y (m)")
            ax[1].set_ylabel("z (m)")
            ax[1].set_title("hand paths, front view (blue: before, red: after)")
            C.plot_task_loss(ax[2], hist)
            C.save_figure(fig, out, "finetune_coman", metrics)
        return C.write_metrics(out, metrics)


def main(argv=None):
    ap = C.parser(__doc__.splitlines()[0], "finetune_coman_out")
    ap.add_argument("--distance", type=float, default=0.20, help="hand distance to keep (m)")
    a = ap.parse_args(argv)
    print(json.dumps(run(a.out, a.quick, a.seed, a.distance, a.steps), indent=2))


if __name__ == "__main__":
    main()
