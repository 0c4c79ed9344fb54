"""Bench: the WAM reproduction loop of both thesis tasks (TP-GMR + impedance + PyBullet step at 1 kHz).

``python bench/bench_tasks.py [--tiny] [--repeats R] [--metrics DIR/metrics.json]``

TP-GMMs are fitted to the teachers' scripted paths (no recording: this bench times the
reproduction): dust sweeping (P = 4, D = 4 + t, K = 6, 6 situations, 2 with a dust area absent) and
pizza dough (P = 2, D = 3 + t, K = 6, 4 situations). Then :func:`torch_tpgmm.tasks.execute.reproduce`
is run exactly as the experiments run it, in a new situation, in process CPU time, median of
``R`` runs (default 3):

- sweeping without grains (the scene of ``new_both_missing``: the broom head still pressed on the table
  by the impedance, its soft contact and friction);
- sweeping with the 2 x 20 flat grains of every other kind of the experiment, asleep except near the
  broom (:meth:`Scene.update_loose`): the broom pushes them dust 1 -> dust 2 -> pan, so most of the
  movement carries 20-40 grains in contact with the table and the head;
- pizza (``experiments.pizza``: ``PizzaScene.execute``, the dough with collision geometry).

In every configuration the TP-GMR of all control steps is one batched call before the loop
(``reproduce``; the time input is open loop, the same numbers as one call per step). Real-time
factor = simulated time / CPU time of the whole ``reproduce`` call (with its preparation: the batched
TP-GMR, the gains, the start posture, the records), and of its 1 kHz control loop alone
(``Reproduction.timings["loop_cpu_s"]``: joint-state reads, impedance law, PyBullet steps, the loose
bodies' sleep management). Then one instrumented run per
configuration splits a step: TP-GMR (the per-step :class:`OnlineTPGMR` call an online controller
would make, and the batched call's share per step), impedance (joint-state read + torque),
PyBullet (tool sync + torques + ``stepSimulation`` + the loose bodies' sleep management), and the
real-time factor with per-step TP-GMR. With ``--metrics`` it also prints the main job's split
(recording, fitting, reproduction, rendering) from a run's metrics.json. Shared, oversubscribed
2-core machine: quote the medians as such.

Measured (``python bench/bench_tasks.py --repeats 5`` twice, quiet machine, load average 0.5-0.8):
sweeping with 2 x 20 grains, the 1 kHz control loop 3.57x and 3.67x real time (medians; runs
2.70-3.79x), the whole ``reproduce`` call 3.34x and 3.16x; without grains 5.9x, pizza 7.4x; the grains'
contacts cost 128-178 us per step, 9-12 us per awake grain per step, 14.9 of the 40 awake on average;
instrumented, PyBullet's step with grains 210 us, the impedance law 86 us per step (``docs/sweeping.md``).
"""
from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import limit_blas_threads, load_average  # noqa: E402

limit_blas_threads()

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torch_tpgmm as tg  # noqa: E402
from torch_tpgmm.tasks import execute as ex  # noqa: E402
from torch_tpgmm.tasks import pizza as pz  # noqa: E402
from torch_tpgmm.experiments.sweeping import K_ROT, KP_RANGE  # noqa: E402
from torch_tpgmm.tasks.sweeping import SweepingTask, teacher_waypoints  # noqa: E402
from torch_tpgmm.tasks.teacher import minimum_jerk  # noqa: E402

clock = time.process_time


def _sweeping(tiny: bool):
    task = SweepingTask(random_state=0)
    demos = task.sample_demonstrations(6, 2)
    Xs, frs, lengths = [], [], []
    rng = np.random.default_rng(0)
    for sit in demos:
        task.build(sit, grains=False)
        path = minimum_jerk(teacher_waypoints(sit, rng), task.durations, 0.01)
        path[:, 2] = np.maximum(path[:, 2], -0.0035)   # the broom's tip as recorded on the table (soft contact)
        Xs.append(np.c_[np.arange(len(path)) * 0.01, path])
        frs.append(task.frames(sit.observed))
        lengths.append(len(path))
    frames = tg.Frames(torch.stack([f.A for f in frs]), torch.stack([f.b for f in frs]), torch.stack([f.mask for f in frs]))
    model = tg.TPGMM(6, 4, 5, dtype=torch.float64, init="kbins", max_iter=50,
                     reg_covar=1e-5).fit(torch.as_tensor(np.concatenate(Xs)), frames, lengths=lengths)
    sit = task.sample_new(demos, 1, "interpolation")[0]
    duration = 1.0 if tiny else task.duration

    def make(grains: bool):
        def run():
            task.build(sit, grains=grains, grain_random_state=7)    # the same grains every run
            fr = task.frames(sit.observed)
            return lambda: ex.reproduce(task.scene, model, fr, duration, kP_range=KP_RANGE, k_rot=K_ROT)
        return run
    return task, model, lambda: task.frames(sit.observed), make(False), make(True), lambda: task.collected(sit)


def _pizza(tiny: bool):
    scene = pz.PizzaScene(random_state=0)
    doughs = pz.sample_situations("demo", 4, random_state=0)
    rng = np.random.default_rng(0)
    duration = 3.0 if tiny else pz.DURATION
    Xs, As, bs = [], [], []
    for d in doughs:
        W, dur = pz.teacher_waypoints(d, rng, duration=duration)
        path = minimum_jerk(W, dur, pz.SAMPLE_DT)[:, :3]
        Xs.append(np.c_[np.arange(len(path)) * pz.SAMPLE_DT, path])
        A, b = pz.frames_from_poses(np.array([[d[0], d[1], pz.TABLE_Z + pz.DOUGH_THICKNESS / 2]]),
                                    pz.yaw_rotation(d[2])[None])
        As.append(A.expand(len(path), 2, 4, 4))
        bs.append(b.expand(len(path), 2, 4))
    model = tg.TPGMM(6, 2, 4, dtype=torch.float64, init="kbins", max_iter=50,
                     reg_covar=1e-5).fit(torch.as_tensor(np.concatenate(Xs)), tg.Frames(torch.cat(As), torch.cat(bs)),
                                         lengths=[len(x) for x in Xs])
    new = pz.sample_situations("interp", 1, 1, doughs)[0]

    def frames():
        A, b = scene.dough_frames()
        return tg.Frames(A, b)

    def run():
        scene.set_dough(new)
        fr = frames()
        return lambda: scene.execute(model, fr, duration=duration)
    return scene.scene, model, frames, run


def _instrumented_stepper(online, parts):
    """An instrumented copy of ``execute._lean_stepper`` (the same calls, in the same order) that
    also calls the per-step TP-GMR and accumulates CPU times into ``parts`` (gmr, impedance, pybullet)."""
    import math

    def stepper(scene, torque, Q, qd_max):
        sim = scene.sim
        p, body, cid, li, idx = sim.p, sim.body, sim.cid, sim.ee_indices[0], list(sim.joint_indices)
        tool = None if scene.tool is None or scene.tool.held else scene.tool.body   # a kinematic tool is moved

        def advance(k):
            a = clock()
            online(k * sim.dt)
            b = clock()
            js = p.getJointStates(body, idx, physicsClientId=cid)
            ql, qdl = [s[0] for s in js], [s[1] for s in js]
            Q[k] = ql
            if not (-qd_max <= min(qdl) and max(qdl) <= qd_max and math.isfinite(sum(qdl))):
                return "joint speed above qd_max"
            st = p.getLinkState(body, li, computeForwardKinematics=True, physicsClientId=cid)
            forces = torque(k, None, None, ql, qdl, st).tolist()
            if not math.isfinite(sum(forces)):
                return "tau: contains NaN or Inf"
            c = clock()
            if tool is not None:
                p.resetBasePositionAndOrientation(tool, st[4], st[5], physicsClientId=cid)
            p.setJointMotorControlArray(body, idx, p.TORQUE_CONTROL, forces=forces, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            sim.t += sim.dt
            sim._step_count += 1
            parts[:3] += (b - a, c - b, clock() - c)
            return ""
        return advance
    return stepper


def _split(name, scene, model, frames_of, run, whole_rtf, collected=None):
    """One instrumented reproduction: per-step parts (us) and shares; prints a block."""
    prepare = run()
    online = ex.OnlineTPGMR(model, frames_of())
    parts = np.zeros(4)      # gmr (online), impedance, pybullet, loose-body management
    awake = []
    orig_stepper, orig_update = ex._lean_stepper, type(scene).update_loose

    def update(self, *a, **k):
        c = clock()
        orig_update(self, *a, **k)
        parts[3] += clock() - c
        awake.append(sum(v is None for v in self._asleep.values()))
    ex._lean_stepper = _instrumented_stepper(online, parts)
    type(scene).update_loose = update
    try:
        rep = prepare()
    finally:
        ex._lean_stepper, type(scene).update_loose = orig_stepper, orig_update
    n = rep.timings["steps"]
    c = clock()
    ex.attractor(model, frames_of(), (n - 1) * 1e-3, 1e-3)
    batched = (clock() - c) / n
    per = 1e6 * parts / n
    gmr_b = 1e6 * batched
    imp, pyb = per[1], per[2] + per[3]
    tot_online, tot_batched = per[0] + imp + pyb, gmr_b + imp + pyb
    nb = sum(len(v) for v in scene.loose.values())
    extra = ""
    if collected is not None and nb:
        extra = (f", awake (in contact or moving) {np.mean(awake):.1f} on average, {np.max(awake)} at most; "
                 f"fraction in the pan at the end per area {np.round(collected(), 2).tolist()}")
    print(f"-- {name}: {n} steps (1 kHz, {n * 1e-3:.1f} s simulated), loose bodies {nb}{extra}, followed {rep.followed}")
    print(f"   real-time factor of the whole reproduce() as the experiment runs it (batched TP-GMR): {whole_rtf:5.2f}x")
    print(f"   TP-GMR  per-step OnlineTPGMR {per[0]:7.1f} us/step | batched (reproduce) {gmr_b:6.1f} us/step")
    print(f"   impedance (joint states + torque)          {imp:7.1f} us/step")
    print(f"   PyBullet (tool sync + step + loose sleep)  {pyb:7.1f} us/step (of which loose-body management {per[3]:.1f})")
    print(f"   instrumented, batched TP-GMR:  {1e6 * 1e-3 / tot_batched:5.2f}x  shares TP-GMR {gmr_b / tot_batched:4.0%}, "
          f"impedance {imp / tot_batched:4.0%}, PyBullet {pyb / tot_batched:4.0%}")
    print(f"   instrumented, per-step TP-GMR: {1e6 * 1e-3 / tot_online:5.2f}x  shares TP-GMR {per[0] / tot_online:4.0%}, "
          f"impedance {imp / tot_online:4.0%}, PyBullet {pyb / tot_online:4.0%}")
    return float(np.mean(awake)) if awake else 0.0


def _whole(run, repeats):
    """CPU real-time factors of whole reproductions (a warm-up run first): the median and the runs,
    and of their 1 kHz control loops alone (``Reproduction.timings["loop_cpu_s"]``): the median."""
    rtf, loop = [], []
    for r in range(repeats + 1):
        go = run()
        c = clock()
        rep = go()
        if r:
            rtf.append(rep.timings["steps"] * 1e-3 / (clock() - c))
            loop.append(rep.timings["steps"] * 1e-3 / rep.timings["loop_cpu_s"])
    return statistics.median(rtf), rtf, statistics.median(loop), loop


def main() -> int:
    tiny = "--tiny" in sys.argv
    repeats = int(sys.argv[sys.argv.index("--repeats") + 1]) if "--repeats" in sys.argv[:-1] else (1 if tiny else 3)
    torch.set_num_threads(1)
    print(f"bench_tasks: {load_average()} (shared machine; process CPU times, medians of {repeats} runs)")
    task, model, frames_of, run_clean, run_dust, collected = _sweeping(tiny)
    meds, awake = {}, 0.0
    for name, run in (("sweeping, no grains (new_both_missing)", run_clean), ("sweeping, 2 x 20 grains (every other kind)", run_dust)):
        med, all_, loop_med, loops = _whole(run, repeats)
        meds[name] = med
        awake = _split(name, task.scene, model, frames_of, run, med, collected)
        print(f"   whole-reproduction runs: {', '.join(f'{x:.2f}x' for x in all_)}")
        print(f"   the 1 kHz control loop alone (reproduce's timings['loop_cpu_s']): {loop_med:5.2f}x "
              f"(runs {', '.join(f'{x:.2f}x' for x in loops)})")
    a, b = meds.values()
    cost = 1e6 * 1e-3 * (1 / b - 1 / a)
    print(f"   the grains' contacts cost {cost:.0f} us per 1 kHz step on average over the movement "
          f"({1e3 / a:.0f} -> {1e3 / b:.0f} us per step), "
          + (f"{cost / awake:.1f} us per awake grain per step ({awake:.1f} awake on average)" if awake > 0
             else "no grain awake (the broom did not reach them)"))
    task.scene.close()
    psc, pmodel, pframes, prun = _pizza(tiny)
    med, all_, loop_med, loops = _whole(prun, repeats)
    _split("pizza (PizzaScene.execute)", psc, pmodel, pframes, prun, med)
    print(f"   whole-reproduction runs: {', '.join(f'{x:.2f}x' for x in all_)}")
    print(f"   the 1 kHz control loop alone: {loop_med:5.2f}x (runs {', '.join(f'{x:.2f}x' for x in loops)})")
    psc.close()
    if "--metrics" in sys.argv[:-1]:
        m = json.loads(Path(sys.argv[sys.argv.index("--metrics") + 1]).read_text())
        print("main job split (s):", json.dumps(m.get("timings_s", {})))
    return 0


if __name__ == "__main__":
    sys.exit(main())
