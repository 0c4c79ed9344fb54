"""Benchmark: robot kinematics on pytorch-kinematics, differentiable rollouts through FK, PyBullet loop.

1. FK + Jacobian of 1000 WAM configurations (float64): ours (``Robot.jacobian(...,
   return_pose=True)``: the float64-built pytorch-kinematics chain, ``SerialChain.jacobian``)
   vs pytorch-kinematics built the default way (``build_serial_chain_from_urdf(...).to(float64)``,
   offsets through float32) on the same URDF and the same q; the ratio is the cost of the
   float64 build plus the ``Robot`` wrapper (names, limits, reshapes);
2. differentiable rollouts through the WAM's FK with backward of a task-space loss:
   64 time-driven joint-space GMR skills x 200 steps (ours vs the same GMR with the default
   pytorch-kinematics chain), and 64 TP-GMR reproductions (2 frames, one frame set per
   reproduction) x 200 steps -> FK -> loss -> backward to the TP-GMM's parameters and frames;
3. PyBullet WAM control loop at 1 kHz with the controller in the loop and every step recorded:
   ``track_joint_trajectory`` (computed torque: one inverse-dynamics call per step) and
   ``track_task_trajectory`` (task-space impedance with stiffness from GMR-like covariances:
   Jacobian, mass matrix, inverse dynamics, operational-space inertia per step) vs a bare loop
   (read state, constant torques, step) as the floor; simulated steps per second;
4. wall time of the fine-tuning examples in ``--quick`` mode (skipped by ``--tiny`` unless
   ``--scripts``, and by ``--no-scripts``).

Medians of several runs (after a warm-up), absolute times, ratio ours/theirs, one process.
``--threads`` torch threads (default 1: small problems on a shared CPU).

    python bench/bench_robots.py [--tiny] [--repeats 7] [--threads 1] [--scripts | --no-scripts]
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
from torch_tpgmm.robot import kinematics as K  # noqa: E402
from torch_tpgmm.robot.skills import gmr_fk_rollout, gmr_mean  # noqa: E402

# process CPU time: the cost of the loop itself, without the waits for a core of a shared CPU
median_cpu_time = functools.partial(median_time, timer=time.process_time)
row = functools.partial(_common.row, width=60, digits=3)


def interleaved_cpu(fns, repeats: int, timer=time.process_time):
    """Median process CPU time of each of ``fns``, called in turn ``repeats`` times (after a
    warm-up), the order reversed every other round (a slow drift of the shared CPU then hits
    every function alike)."""
    for f in fns:
        f()
    ts = [[] for _ in fns]
    for r in range(repeats):
        order = range(len(fns)) if r % 2 == 0 else range(len(fns) - 1, -1, -1)
        for i in order:
            t0 = timer()
            fns[i]()
            ts[i].append(timer() - t0)
    return [float(np.median(t)) for t in ts]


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
    ap.add_argument("--scripts", action="store_true", help="also time the fine-tuning examples (--quick); "
                    "on by default except with --tiny")
    ap.add_argument("--no-scripts", action="store_true", help="skip the fine-tuning examples' wall times")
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
    import pytorch_kinematics as pk
    sc = pk.build_serial_chain_from_urdf(robot.urdf_path.read_bytes(), "wam_tool").to(dtype=torch.float64)
    # process CPU time (a shared CPU), ours and theirs interleaved call by call; each call is a few ms
    ours_fk, theirs_fk, ours_fkj, theirs, raw_fkj = interleaved_cpu(
        [lambda: robot.forward_kinematics(Q), lambda: sc.forward_kinematics(Q),
         lambda: robot.jacobian(Q, return_pose=True), lambda: sc.jacobian(Q, ret_eef_pose=True),
         lambda: robot.serial_chain().jacobian(Q, ret_eef_pose=True)], 15 * reps)
    J1, T1 = robot.jacobian(Q, return_pose=True)
    J2, T2 = sc.jacobian(Q, ret_eef_pose=True)
    print(f"[check] max |T_ours - T_pk default| = {float((T1 - T2).abs().max()):.2e} m "
          f"(the default build parses offsets in float32), max |J_ours - J_pk| = {float((J1 - J2).abs().max()):.2e}")
    row(f"FK, {n_cfg} WAM configs, CPU time (ours | pk default build)", ours_fk, theirs_fk)
    row(f"FK + Jacobian, {n_cfg} WAM configs, CPU time (ours | pk default build)", ours_fkj, theirs)
    row(f"  of which the float64 chain alone (its SerialChain.jacobian | pk default)", raw_fkj, theirs)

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
        m = mu.clone().requires_grad_(True)
        q = gmr_mean(w.unsqueeze(-2), m.unsqueeze(-3), cov.unsqueeze(-4), t.unsqueeze(-1), [0], list(range(1, 8)))
        T = sc.forward_kinematics(q.reshape(-1, 7)).get_matrix().reshape(n_traj, n_steps, 4, 4)
        loss = ((T[..., :3, 3] - target) ** 2).sum()
        loss.backward()
        return m.grad

    def autograd_roll():
        robot.fk_backward = "autograd"
        try:
            return ours_roll()
        finally:
            robot.fk_backward = "jacobian"

    ours_r, theirs_r, auto_r = interleaved_cpu([ours_roll, pk_roll, autograd_roll], reps)
    gdiff = float((ours_roll() - pk_roll()).abs().max())
    print(f"[check] max |grad_ours - grad_pk| = {gdiff:.2e}, max |grad_ours - grad_autograd| = "
          f"{float((ours_roll() - autograd_roll()).abs().max()):.2e}")
    print("rollouts: process CPU time, interleaved; ours = FK backward by the chain's Jacobian "
          "(every order), pk = pytorch-kinematics' analytical backward (first order only)")
    row(f"GMR rollout {n_traj}x{n_steps} -> FK -> loss + backward (ours | pk FK)", ours_r, theirs_r)
    row(f"  the same, FK backward by plain autograd (robot.fk_backward='autograd' | pk FK)", auto_r, theirs_r)

    # TP-GMR: a joint-space TP-GMM [t, q] with 2 frames, one frame set per reproduction
    import torch_tpgmm as tg
    from torch_tpgmm.robot.skills import tpgmr_fk_rollout
    g = torch.Generator().manual_seed(1)
    P, K_, D = 2, 6, 8
    L = 0.1 * torch.randn(P, K_, D, D, generator=g, dtype=torch.float64)
    tp = tg.TPGMM.from_parameters(torch.full((K_,), 1.0 / K_, dtype=torch.float64),
                                  0.3 * torch.randn(P, K_, D, generator=g, dtype=torch.float64),
                                  L @ L.transpose(-1, -2) + 0.05 * torch.eye(D, dtype=torch.float64))
    A = torch.eye(D, dtype=torch.float64).repeat(n_traj, 1, P, 1, 1)                # (n_traj, 1, P, D, D)
    b = torch.zeros(n_traj, 1, P, D, dtype=torch.float64)
    b[..., 1:] = 0.1 * torch.randn(n_traj, 1, P, D - 1, generator=g, dtype=torch.float64)
    x_in = t[:, None].expand(n_traj, n_steps, 1)

    def tp_roll():
        tp.zero_grad()
        bb = b.clone().requires_grad_(True)
        _, _, q, poses = tpgmr_fk_rollout(tp, x_in, tg.Frames(A, bb), robot, [0], list(range(1, 8)), space="joint")
        loss = ((poses[..., :3, 3] - target) ** 2).sum()
        loss.backward()
        return bb.grad

    def tp_roll_autograd():
        robot.fk_backward = "autograd"
        try:
            return tp_roll()
        finally:
            robot.fk_backward = "jacobian"

    tp_j, tp_a = interleaved_cpu([tp_roll, tp_roll_autograd], reps)
    row(f"TP-GMR {n_traj} reproductions x {n_steps} -> FK -> loss + backward (ours | autograd FK)", tp_j, tp_a)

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
    from torch_tpgmm.dynamics import stiffness_from_covariance
    cov = np.eye(3) * (1e-4 + 1e-3 * np.sin(np.pi * tr)[:, None, None] ** 2)   # GMR-like covariances
    Kt = stiffness_from_covariance(cov, 100.0, 2500.0).numpy()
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

    # 4. fine-tuning scripts ----------------------------------------------------------------
    if (a.scripts or not a.tiny) and not a.no_scripts:
        import importlib.util
        import tempfile
        ex = Path(__file__).resolve().parents[1] / "examples"
        sys.path.insert(0, str(ex))
        for name in ("finetune_tpgmm_wam", "finetune_coman", "finetune_wam", "finetune_dmp_wam"):
            spec = importlib.util.spec_from_file_location(name, ex / f"{name}.py")
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            with tempfile.TemporaryDirectory() as d:
                t0, c0 = time.perf_counter(), time.process_time()
                m = mod.run(out=d, quick=True)
                print(f"{'examples/' + name + '.py --quick':60s} {time.perf_counter() - t0:8.1f} s wall "
                      f"{time.process_time() - c0:8.1f} s CPU  (task loss -{100 * m['loss_reduction']:.1f}%)")


if __name__ == "__main__":
    main()
