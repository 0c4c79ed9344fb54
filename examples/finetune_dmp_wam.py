"""Fine-tune a WAM joint-space DMP through the robot's FK so the tool passes a new via-point.

Pipeline (5.4 DMP reaching on the WAM, simulated):

1. the sweeping strokes of ``finetune_wam.py`` are demonstrated in PyBullet (scripted teacher,
   gravity-compensated WAM, seeded variations);
2. a discrete DMP (5.1)-(5.3) with a WLS forcing term (5.6) is fitted to the joint trajectories
   of all demos; its rollout is the skill. The demonstrations also give a trajectory
   distribution ``N(q_t | mean_t, Sigma_t)`` per step (their spread, + 1e-4 rad^2 I), whose
   log-likelihood of the demonstrations under the DMP rollout as mean is the likelihood term;
3. new constraint: at t_v the tool must pass a via-point lifted ``--lift`` m above the learned
   path; Adam on the DMP's forcing weights minimises ``|FK(q(t_v)) - x_v|^2`` (through FK,
   :func:`~torch_tpgmm.robot.skills.dmp_fk_rollout`) ``- LL_WEIGHT x`` the likelihood term;
4. the DMP rollout is executed in PyBullet before and after under task-space impedance
   (attractor: FK of the rollout; stiffness from the demonstrations' precision mapped to task
   space, ``J Sigma_t J^T``; tool orientation held), not by replaying joints; the tool's
   distance to the via-point at t_v is measured; figures go to ``--out``.

Run: ``python examples/finetune_dmp_wam.py --out /tmp/dmp`` (``--quick`` for the test-sized run).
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
from finetune_wam import make_demos  # noqa: E402

DT = torch.float64
LL_WEIGHT, LR = 1e-5, 10.0     # likelihood-term weight, Adam step (forcing weights, rad/s^2 units)


def run(out="finetune_dmp_wam_out", quick=False, seed=0, lift=0.08, steps=None, plot=True):
    with C.one_torch_thread():
        return _run(out, quick, seed, lift, steps, plot)


def _run(out, quick, seed, lift, steps, plot):
    import torch_tpgmm as tg
    import torch_tpgmm.robot.kinematics as K
    from torch_tpgmm.robot.skills import dmp_fk_rollout, finetune_parameters, via_point_loss
    from torch_tpgmm.sim import RobotSim

    t_start = time.perf_counter()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    out = C.output_folder(out)
    robot = K.load_robot("wam")
    sim = RobotSim(robot, dt=1e-3, random_state=seed)
    T_home = torch.eye(4, dtype=DT)
    T_home[:3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=DT))
    T_home[:3, 3] = torch.tensor([0.6, 0.0, 0.25], dtype=DT)
    q_home = robot.inverse_kinematics(T_home, q0=torch.tensor([0.0, 0.8, 0.0, 1.6, 0.0, 0.6, 0.0], dtype=DT)).q.numpy()
    demos = make_demos(sim, q_home, 3 if quick else 5, 2.0, 0.02, rng)
    n = min(len(d.q) for d in demos)
    Q = torch.stack([torch.as_tensor(d.q[:n], dtype=DT) for d in demos])             # (M, T, 7)
    dt = 0.02
    dmp = tg.DMP(7, 15, forcing="wls").to(DT)
    dmp.fit(list(Q), dt=dt)
    mean_demo = Q.mean(0)
    cov_demo = torch.einsum("mti,mtj->tij", Q - mean_demo, Q - mean_demo) / max(1, len(Q) - 1) \
        + 1e-4 * torch.eye(7, dtype=DT)
    L_demo = torch.linalg.cholesky(cov_demo)                                           # (T, 7, 7)

    def log_likelihood(q):
        """Mean over demos and steps of log N(q_demo_t | q_t, Sigma_t) (nats per step)."""
        return torch.distributions.MultivariateNormal(q, scale_tril=L_demo).log_prob(Q).mean()

    def rollout():
        return dmp_fk_rollout(dmp, robot, n, dt)

    with torch.no_grad():
        q0_traj, poses0 = rollout()
    ll0 = float(log_likelihood(q0_traj))
    k_v = n // 2
    via = poses0[k_v, :3, 3].clone() + torch.tensor([0.0, 0.0, lift], dtype=DT)

    def objective():
        q, poses = rollout()
        lt = via_point_loss(poses, k_v, via)
        return lt - LL_WEIGHT * log_likelihood(q), lt

    hist = finetune_parameters([dmp.forcing_weights], objective, steps=steps or 400, lr=LR)   # --quick at 250 steps: 3.4 mm, 400: 2.3 mm
    with torch.no_grad():
        q1_traj, poses1 = rollout()
    ll1 = float(log_likelihood(q1_traj))

    def measure(ex):
        k_sim = int(np.argmin(np.abs(ex.t - k_v * dt)))
        return {"via_error_m": float(np.linalg.norm(ex.x[k_sim, 0] - via.numpy())),
                "tracking_rms_m": ex.tracking_rms(), "x": ex.x[:, 0]}

    res = C.execute(sim, {"before": (q0_traj, cov_demo), "after": (q1_traj, cov_demo)}, dt, measure)
    sim.close()
    x_before, x_after = poses0[:, :3, 3].numpy(), poses1[:, :3, 3].numpy()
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
    }
    if plot:
        fig, ax = C.new_figure()
        for d in demos:
            ax[0].plot(d.x[:, 0, 1], d.x[:, 0, 2], color="0.8", lw=1)
            ax[1].plot(d.x[:, 0, 1], d.x[:, 0, 0], color="0.8", lw=1)
        for a, (i, j) in zip(ax[:2], ((1, 2), (1, 0))):
            a.plot(x_before[:, i], x_before[:, j], "b-", label="DMP before")
            a.plot(x_after[:, i], x_after[:, j], "r-", label="DMP after fine-tuning")
            a.plot(res["after"]["x"][:, i], res["after"]["x"][:, j], "k--", lw=1, label="PyBullet impedance (after)")
            a.plot(via[i], via[j], "g*", ms=14, label="via-point")
            a.set_xlabel("xyz"[i] + " (m)")
            a.set_ylabel("xyz"[j] + " (m)")
        ax[0].set_title("tool path, side view")
        ax[1].set_title("tool path, top view")
        ax[0].legend(fontsize=7)
        C.plot_task_loss(ax[2], hist)
        C.save_figure(fig, out, "finetune_dmp_wam", metrics)
    return C.write_metrics(out, metrics)


def main(argv=None):
    ap = C.parser(__doc__.splitlines()[0], "finetune_dmp_wam_out")
    ap.add_argument("--lift", type=float, default=0.08, help="via-point height above the learned path (m)")
    a = ap.parse_args(argv)
    print(json.dumps(run(a.out, a.quick, a.seed, a.lift, a.steps), indent=2))


if __name__ == "__main__":
    main()
