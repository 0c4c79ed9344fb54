"""Benchmark: robot kinematics, differentiable rollouts through FK, PyBullet control loop.

1. FK + Jacobian of 1000 WAM configurations (float64): ours (``Robot.jacobian(...,
   return_pose=True)``, exact float64 transforms) vs pytorch-kinematics 0.10
   (``SerialChain.jacobian(..., ret_eef_pose=True)``) on the same URDF and the same q;
2. a differentiable rollout of 64 time-driven GMR skills x 200 steps in joint space through
   the WAM's FK, plus backward of a task-space loss to the GMM parameters: ours vs the same
   GMR (mean only, :func:`torch_tpgmm.robot_skills.gmr_mean`) with pytorch-kinematics' FK;
3. PyBullet WAM control loop at 1 kHz with the controller in the loop and every step recorded:
   ``track_joint_trajectory`` (computed torque: one inverse-dynamics call per step) and
   ``track_task_trajectory`` (task-space impedance with stiffness from GMR-like covariances:
   Jacobian, mass matrix, inverse dynamics, operational-space inertia per step) vs a bare loop
   (read state, constant torques, step) as the floor; simulated steps per second.

Medians of several runs (after a warm-up), absolute times, ratio ours/theirs, one process.
``--threads`` torch threads (default 1: small problems on a shared CPU).

    python bench/bench_robots.py [--tiny] [--repeats 7] [--threads 1]
"""
from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import _common  # noqa: E402
from _common import load_average, median_time  # noqa: E402
from torch_tpgmm import kinematics as K  # noqa: E402
from torch_tpgmm.robot_skills import gmr_fk_rollout  # noqa: E402

# process CPU time: the cost of the loop itself, without the waits for a core of a shared CPU
median_cpu_time = functools.partial(median_time, timer=time.process_time)
row = functools.partial(_common.row, width=60, digits=3)


def gmm_batch(n_models, K_, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    D = n + 1
    w = torch.softmax(torch.randn(n_models, K_, generator=g, dtype=torch.float64), -1)
    mu = 0.3 * torch.randn(n_models, K_, D, generator=g, dtype=torch.float64)
    mu[..., 0] = torch.linspace(0, 1, K_, dtype=torch.float64)
    A = 0.2 * torch.randn(n_models, K_, D, D, generator=g, dtype=torch.float64)
    cov = A @ A.transpose(-1, -2) + 0.05 * torch.eye(D, dtype=torch.float64)
    return w, mu, cov


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--tiny", action="store_true", help="small sizes, few repeats (smoke test)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    reps = a.repeats or (2 if a.tiny else 7)
    n_cfg = 100 if a.tiny else 1000
    n_traj, n_steps = (8, 50) if a.tiny else (64, 200)
    sim_steps = 300 if a.tiny else 3000

    robot = K.load_robot("wam")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float64, median of {reps} runs")

    # 1. FK + Jacobian ------------------------------------------------------------------
    g = torch.Generator().manual_seed(0)
    lo, hi = robot.joint_limits()
    Q = lo + (hi - lo) * torch.rand(n_cfg, 7, generator=g, dtype=torch.float64)
    ours_fk = median_time(lambda: robot.forward_kinematics(Q), reps)
    ours_fkj = median_time(lambda: robot.jacobian(Q, return_pose=True), reps)
    theirs = None
    try:
        sc = robot.serial_chain("wam_tool")
        theirs_fk = median_time(lambda: sc.forward_kinematics(Q), reps)
        theirs = median_time(lambda: sc.jacobian(Q, ret_eef_pose=True), reps)
        J1, T1 = robot.jacobian(Q, return_pose=True)
        J2, T2 = sc.jacobian(Q, ret_eef_pose=True)
        print(f"[check] max |T_ours - T_pk| = {float((T1 - T2).abs().max()):.2e} m "
              f"(pk parses offsets in float32), max |J_ours - J_pk| = {float((J1 - J2).abs().max()):.2e}")
        row(f"FK, {n_cfg} WAM configs (ours | pytorch-kinematics)", ours_fk, theirs_fk)
        row(f"FK + Jacobian, {n_cfg} WAM configs (ours | pytorch-kinematics)", ours_fkj, theirs)
    except Exception as e:  # pragma: no cover
        print("pytorch-kinematics unavailable:", e)
        row(f"FK, {n_cfg} WAM configs (ours)", ours_fk)
        row(f"FK + Jacobian, {n_cfg} WAM configs (ours)", ours_fkj)

    # 2. differentiable rollout -----------------------------------------------------------
    w, mu, cov = gmm_batch(n_traj, 6, 7)
    t = torch.linspace(0, 1, n_steps, dtype=torch.float64)
    target = torch.tensor([0.5, 0.2, 0.6], dtype=torch.float64)

    def ours_roll():
        m = mu.clone().requires_grad_(True)
        q, poses = gmr_fk_rollout(w, m, cov, t, robot)
        loss = ((poses[..., :3, 3] - target) ** 2).sum()
        loss.backward()
        return m.grad

    def pk_roll():
        from torch_tpgmm.robot_skills import gmr_mean
        m = mu.clone().requires_grad_(True)
        q = gmr_mean(w.unsqueeze(-2), m.unsqueeze(-3), cov.unsqueeze(-4), t.unsqueeze(-1), [0], list(range(1, 8)))
        T = sc.forward_kinematics(q.reshape(-1, 7)).get_matrix().reshape(n_traj, n_steps, 4, 4)
        loss = ((T[..., :3, 3] - target) ** 2).sum()
        loss.backward()
        return m.grad

    ours_r = median_time(ours_roll, reps)
    try:
        theirs_r = median_time(pk_roll, reps)
        gdiff = float((ours_roll() - pk_roll()).abs().max())
        print(f"[check] max |grad_ours - grad_pk| = {gdiff:.2e}")
        row(f"GMR rollout {n_traj}x{n_steps} -> FK -> loss + backward (ours | pk FK)", ours_r, theirs_r)
    except Exception as e:  # pragma: no cover
        print("pytorch-kinematics rollout failed:", e)
        row(f"GMR rollout {n_traj}x{n_steps} -> FK -> loss + backward (ours)", ours_r)

    # 3. PyBullet control loop --------------------------------------------------------------
    try:
        from torch_tpgmm.sim import RobotSim
    except ImportError as e:  # pragma: no cover
        print("pybullet unavailable:", e)
        return
    sim = RobotSim(robot, dt=1e-3)
    q0 = np.array([0.0, 0.6, 0.0, 1.8, 0.0, 0.3, 0.0])
    T_ref = sim_steps // 10 + 1                      # reference sampled at 100 Hz, resampled to 1 kHz
    tr = np.arange(T_ref) * 0.01
    qt = q0 + 0.2 * np.sin(np.pi * tr)[:, None]
    x0 = robot.positions(torch.as_tensor(q0)).numpy()
    xt = x0 + 0.1 * np.sin(np.pi * tr)[:, None] * np.array([0, 1.0, 0])
    from torch_tpgmm.sim import stiffness_from_covariance
    cov = np.eye(3) * (1e-4 + 1e-3 * np.sin(np.pi * tr)[:, None, None] ** 2)   # GMR-like covariances
    Kt = stiffness_from_covariance(cov)
    tau_g = sim.gravity_torque(q0)
    n_sim = (T_ref - 1) * 10 + 1

    def bare():
        sim.reset(q0)
        for k in range(n_sim):
            sim.state()
            sim.step(tau_g)

    def ct():
        return sim.track_joint_trajectory(qt, 0.01)

    def imp():
        return sim.track_task_trajectory(xt, 0.01, stiffness=Kt, q0=q0)

    assert len(ct().t) == n_sim and len(imp().t) == n_sim
    r_reps = max(1, reps // 2) if not a.tiny else 1
    tb, tc, ti = (median_time(f, r_reps) for f in (bare, ct, imp))
    cb, cc, ci = (median_cpu_time(f, r_reps) for f in (bare, ct, imp))
    print(f"[check] impedance tracking RMS {imp().tracking_rms():.2e} m, computed-torque RMS {ct().tracking_rms():.2e} m")
    sim.close()
    load = load_average()
    print(f"simulated steps per second, wall clock | per CPU second ({load})")
    for name, tw, tcpu in (("PyBullet WAM 1 kHz, bare loop (state + constant torque + step)", tb, cb),
                           ("PyBullet WAM, track_joint_trajectory (computed torque)", tc, cc),
                           ("PyBullet WAM, track_task_trajectory (impedance, GMR gains)", ti, ci)):
        print(f"{name:60s} {n_sim / tw:8.0f} | {n_sim / tcpu:8.0f} steps/s   time ratio to bare {tw / tb:5.2f}")


if __name__ == "__main__":
    main()
