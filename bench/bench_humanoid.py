"""Benchmark of issue 14: both COMAN arms' DS-GMR + impedance + PyBullet step at 1 kHz.

The clapping model (P = 3 frames per hand: torso, box, other hand; K = 4) is learned from
scripted demonstrations, then reproduced for ``--seconds`` of simulated time. Reported, as
medians over ``--repeats`` runs, in CPU time (``time.process_time``, one thread) and wall
time, per control step:

* the whole closed loop (``BimanualController.run``): real-time factor = 1 ms / (CPU time
  per step), required >= 5;
* its split, in CPU time: ``tpgmr``: the per-step TP-GMR of both hands
  (``StepTPGMR.regress_affine``, the other hand's executed position as a frame, with the
  demonstrated rotations (3.17)/(3.19) set for every step before the loop,
  ``StepTPGMR.set_rotations``) + the
  stiffness spectrum from the precision (``BlockStiffness.spectrum``); ``impedance``: the rest of
  the law (the loop's kernel ``BimanualController._law``: the virtual spring-damper update
  (3.15) and the task-space impedance of both arms: ``RobotSim.jacobians_and_inertia`` =
  Jacobians and mass matrix, the operational-space solve, one inverse-dynamics call); both replayed on the run's recorded states
  (warm caches: a slight under-estimate); ``pybullet``: the remainder of the loop (state
  read-out, records, ``RobotSim.step`` with ``stepSimulation``);
* beside it, the general ``TPGMM.regress`` for one query (what the per-step evaluation
  replaces), the one-off precomputation of ``StepTPGMR`` for the run, and a bare
  ``stepSimulation`` of the scene (the machine's current speed).

    python bench/bench_humanoid.py [--tiny] [--repeats 3] [--seconds 2]
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from torch_tpgmm.dynamics import BimanualSystem  # noqa: E402
from torch_tpgmm.mixtures.frames import Frames  # noqa: E402
from torch_tpgmm.sim import RobotSim  # noqa: E402
from torch_tpgmm.tasks import humanoid as H  # noqa: E402
from torch_tpgmm.tasks.humanoid_control import BimanualController, StepTPGMR  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tiny", action="store_true", help="2 short demonstrations, 0.3 s reproduction, 1 repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=2.0)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    n_demos, dur, seconds, repeats = (2, 1.0, 0.3, 1) if a.tiny else (4, 3.0, a.seconds, a.repeats)
    sim = RobotSim("coman", collision=False)      # as the humanoid experiments run it
    rng = np.random.default_rng(0)
    n = int(round(dur / sim.dt))
    teach = [H.clapping_teacher(rng, dur)[0] for _ in range(n_demos)]
    demos = H.record_bimanual_demos(sim, teach, dur, [H.random_box_path(rng, n + 1) for _ in teach])
    task = H.BimanualTask(H.learn_bimanual(demos, 4, kP=400.0), dur, demos)
    T = int(round(seconds / sim.dt))
    box = H.s_path(T)
    t = torch.as_tensor(sim.dt * np.arange(T))[:, None]
    shared = H.bimanual_frames(box, np.broadcast_to(np.eye(3), (T, 3, 3)))

    c0, w0 = time.process_time(), time.perf_counter()
    reg = StepTPGMR(task.hands, t, shared, other_frame=-1)
    pre_cpu, pre_wall = time.process_time() - c0, time.perf_counter() - w0

    # the general TP-GMR for one query, as a per-step evaluation would need it
    xo = demos[0].x[0]
    fr = Frames.cat([shared[:1], BimanualSystem.other_hand_frames(torch.as_tensor(xo[1:2]), 1)], dim="frames")
    task.hands[0].model.regress(t[:1], fr, [0], [1, 2, 3])
    k = 50 if a.tiny else 300
    c0 = time.process_time()
    for _ in range(k):
        task.hands[0].model.regress(t[:1], fr, [0], [1, 2, 3])
    general_us = 1e6 * (time.process_time() - c0) / k
    c0 = time.process_time()
    for i in range(k):
        reg.regress(i % T, demos[0].x[0][::-1])     # (the loop calls regress_affine on its state array)
    step_us = 1e6 * (time.process_time() - c0) / k

    q0 = H.start_posture(sim.robot, np.mean([d.x[0] for d in demos], 0))
    # as the clapping experiment runs it: the other-hand frames with the demonstrated rotations
    # (set every reg.rotation_every steps), the demonstrated posture in the null space
    R_demo, q_demo = H.demonstrated_schedule(demos, sim.dt * np.arange(T))
    c0 = time.process_time()
    reg.set_rotations(np.ascontiguousarray(R_demo[:, ::-1]))     # before the run, as reproduce_bimanual
    rot_cpu = time.process_time() - c0
    ctl = BimanualController(sim, task.hands)
    rows = []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        run = ctl.run(reg, q0, q_rest=q_demo, box_path=None)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        # replay the recorded states: the law's CPU time, and its TP-GMR + stiffness part
        # (the loop's own kernel ``_law`` on its state array and buffer, as ``run`` calls it)
        X = run.x.reshape(T, 6)
        states = [np.concatenate([run.q[i], run.qd[i], X[i], run.xd[i].reshape(6), [1.0], X[i, 3:], X[i, :3]])
                  for i in range(T)]
        bufs = [ctl._buffer() for _ in range(T)]
        for i, (_, views) in enumerate(bufs):
            views[0][1], views[0][2] = run.x_ref[i].reshape(6), run.xd_ref[i].reshape(6)
        QL, QDL = run.q.tolist(), run.qd.tolist()
        ku = ctl.k_null * q_demo
        c0 = time.process_time()
        for i in range(T):
            ctl._law(reg, i, QL[i], QDL[i], states[i], bufs[i][1], ku[i])
        law = time.process_time() - c0
        c0 = time.process_time()
        for i in range(T):
            vb, y23, cov9, cov, V, k = bufs[i][1]
            reg.regress_affine(i, states[i][ctl._z], y23, cov9)
            ctl._stiffness.spectrum(cov, V, k[:3])
        gmr = time.process_time() - c0
        rows.append((cpu / T, wall / T, gmr / T, (law - gmr) / T, (cpu - law) / T, run.tracking_rms()))
    r = np.median(np.array(rows), 0)
    # the machine's current speed: a bare PyBullet step of the same scene (CPU time)
    c0 = time.process_time()
    for _ in range(T):
        sim.p.stepSimulation(physicsClientId=sim.cid)
    bare = (time.process_time() - c0) / T
    print(f"humanoid DS-GMR at 1 kHz, {T} steps x {repeats} runs (medians; shared 2-core machine, one thread)")
    print(f"  per step: CPU {1e6 * r[0]:.0f} us, wall {1e6 * r[1]:.0f} us -> real-time factor "
          f"{1e-3 / r[0]:.1f}x (CPU), {1e-3 / r[1]:.1f}x (wall); required >= 5x")
    print(f"  split (CPU, per step): TP-GMR + stiffness {1e6 * r[2]:.0f} us, DS + impedance (Jacobians, mass "
          f"matrix, inverse dynamics, solve) {1e6 * r[3]:.0f} us, state read-out + records + PyBullet step "
          f"{1e6 * r[4]:.0f} us")
    print(f"  TP-GMR of one hand: general TPGMM.regress {general_us:.0f} us (CPU) vs per-step StepTPGMR.regress "
          f"of both hands {step_us:.0f} us; precomputation for the run {1e3 * pre_cpu:.0f} ms CPU "
          f"({1e3 * pre_wall:.0f} ms wall), the other-hand frames' rotations for every step (set_rotations) "
          f"{1e3 * rot_cpu:.0f} ms CPU")
    print(f"  a bare p.stepSimulation of the scene now costs {1e6 * bare:.0f} us CPU: the whole control step is "
          f"{r[0] / bare:.1f} bare PyBullet steps")
    print(f"  tracking RMS (hands vs impedance attractors): {r[5]:.2e} m")
    sim.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
