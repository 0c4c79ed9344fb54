"""Fine-tune the dust-sweeping TP-GMM skill (4.2) so its reproductions in new situations keep the broom clear of an obstacle on the table.

Pipeline (the thesis's dust-sweeping task, :mod:`torch_tpgmm.tasks.sweeping`, on the simulated WAM):

1. the task's 6 kinesthetic demonstrations (2 with one dust area absent), each checked by the
   dust-in-pan test and recorded in PyBullet through FK at 100 Hz; frames (4.2.1) robot, pan,
   dust 1, dust 2 read back from PyBullet; TP-GMM with P = 4, D = 4 + time (``[t, x1, x2, x3,
   yaw]``), K = 6 fitted by EM: the main job's own steps (``experiments.sweeping.record_demonstrations``,
   ``fit_model``);
2. new constraint: a ball of radius ``--radius`` hangs over the broom's descent onto dust 1 (a
   fraction ``BALL_AT`` of the way from its start to dust area 1's sweep start), its bottom ``INTRUSION``
   m below the nominal approach there, where the demonstrated broom comes down through the air: the broom has
   to come down under it (the sweep itself, which carries the dust on the table from dust 1 to the
   pan, passes under it; in the task's layouts the approach often passes over dust 1, so a ball
   resting on the table there would sit on the dust). The broom head is the segment of length
   ``HEAD_WIDTH`` through the tool point along the yaw direction; its clearance is the smallest
   signed distance of ``N_HEAD`` points of it to the ball. The task loss over a set of training
   situations (new situations, not the test ones) is
   ``mean_s sum_t relu(margin - clearance_st)^2`` (m^2) on the TP-GMR mean (3.8)-(3.9), 50 Hz;
   the objective adds ``w_keep * mean |x - x_before|^2`` (the reproduction stays where it was
   away from the ball, so the dust areas and the pan are still reached) and
   ``-w_ll * (mean log-likelihood of the demonstrations)`` (the likelihood term keeping the
   skill close to them) and a worktop term
   ``W_TABLE * mean_s sum_t near_st relu(z_st - x3_st)^2``, ``z_st = min(table_z, x3 before
   fine-tuning)``, ``near_st``: the reproduction before fine-tuning within ``NEAR`` m of the
   ball (beside or under the ball, lowering the broom below the ball's centre also raises its
   clearance, i.e. pressing it into the table). Adam on the TP-GMM's local means
   (P, K, D): gradients through the product of Gaussians (3.1)-(3.3)/(4.1)-(4.3) and GMR;
3. validation in *new* situations (interpolation and extrapolation, none used in fine-tuning,
   all frames observed). A sampled candidate is a test situation only if the robot can execute
   the skill *before* fine-tuning there (``Reproduction.followed``: an extrapolated dust area
   near the inner reach limit drives the WAM's wrist joint 6 into its limit and the impedance
   execution loses its attractor); the others are counted and listed in the metrics
   (``n_test_candidates_not_executable_before``). In each test situation the skill is executed
   before and after fine-tuning by the task's own controller,
   :func:`torch_tpgmm.tasks.execute.reproduce` (TP-GMR attractor at 1 kHz, stiffness
   from the precision, task-space impedance, broom perpendicular to the worktop with the model's
   yaw); measured on the executed path: the broom head's minimum clearance to the ball and the
   task's physical success test (:func:`torch_tpgmm.tasks.sweeping.physical_success`: the grains
   in the pan at the end, read from PyBullet).

The ball is geometry of the loss and of the measurement, not a PyBullet body (a collision body
would make the "before" run push against it instead of showing the intrusion).

Run: ``python examples/finetune_tpgmm_wam.py --out /tmp/sweep_ft`` (``--quick`` for the test-sized run).
"""
from __future__ import annotations

import copy
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # run from a checkout without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))
import _finetune_common as C  # noqa: E402

DT = torch.float64
N_HEAD = 9                 # points along the broom head for its clearance
SUB = 4                    # fine-tuning time grid: every SUB-th 100 Hz sample (25 Hz, ~1 cm of broom travel)
LL_SUB = 4                 # the likelihood term of the objective on every LL_SUB-th demonstration sample
# measured (quick run, seed 0, layouts with psi +-0.50): with the ball half way along the approach the
# likelihood drop was 3.8 nats/point at W_LL 1e-3 and 1.3 at 5e-3 (task-loss reduction 0.95 -> 0.76);
# nearer the descent onto dust 1 (BALL_AT 0.8), where the dust-1 frame holds the movement, W_LL 2.2e-3 and
# 1000 Adam steps at 1e-2 (100 steps at 5e-3 had not converged): reduction 0.91, drop 0.95
MARGIN, W_KEEP, W_LL, LR = 0.03, 1.0, 2.2e-3, 1e-2
STEPS = 1000
INTRUSION = 0.01           # the hanging ball's bottom this far below the nominal approach (m)
BALL_AT = 0.8              # ... at this fraction of the way from the broom's start to dust 1's sweep start
W_TABLE, NEAR = 10.0, 0.06   # worktop term: weight, and where it acts (reference within NEAR m of the ball)


def obstacle_of(sit, radius, table_z=0.0, gap=0.005):
    """Ball centre (3,) over the point ``BALL_AT`` of the way from the broom's start to dust area 1's
    sweep start (:func:`~torch_tpgmm.tasks.sweeping.teacher_waypoints`, the nominal plan: waypoints 0 and
    2), its bottom ``INTRUSION`` m below the nominal plan's height there; None if dust 1 is absent or the ball's
    bottom would come closer than ``gap`` to the table top ``table_z``."""
    from torch_tpgmm.tasks.sweeping import teacher_waypoints
    if not np.all(np.isfinite(sit.dust[0])):
        return None
    W = teacher_waypoints(sit, vary=False)
    centre = (1.0 - BALL_AT) * W[0, :3] + BALL_AT * W[2, :3]
    centre[2] += radius - INTRUSION
    if centre[2] - radius < table_z + gap:
        return None
    return centre


def head_clearance(x, centre, radius, head_width):
    """Signed distance (m) of the broom head to a ball: x (..., 4) = [x1, x2, x3, yaw] tool point and
    yaw, centre (..., 3) -> (...,): min over ``N_HEAD`` points of the head segment (length
    ``head_width`` along (cos yaw, sin yaw, 0)) of ``|point - centre| - radius``."""
    s = torch.linspace(-0.5, 0.5, N_HEAD, dtype=x.dtype) * head_width             # (N,)
    d = torch.stack([torch.cos(x[..., 3]), torch.sin(x[..., 3]), torch.zeros_like(x[..., 3])], -1)
    pts = x[..., None, :3] + s[:, None] * d[..., None, :]                         # (..., N, 3)
    return ((pts - centre[..., None, :]) ** 2).sum(-1).add(1e-18).sqrt().min(-1).values - radius


def sample_situations(task, demos, n, radius, region):
    """``n`` new situations of ``region`` where the ball fits (:func:`obstacle_of`)."""
    out = []
    for _ in range(50):
        for sit in task.sample_new(demos, n, region):
            c = obstacle_of(sit, radius, task.scene.table_z)
            if c is not None and len(out) < n:
                out.append((sit, c, region))
        if len(out) == n:
            return out
    raise ValueError(f"radius: no room for a ball of {radius} m in {n} {region} situations")


def run(out="finetune_tpgmm_wam_out", quick=False, seed=0, radius=0.04, steps=None, plot=True):
    with C.one_torch_thread():
        return _run(out, quick, seed, radius, steps, plot)


def _run(out, quick, seed, radius, steps, plot):
    from torch_tpgmm.experiments.sweeping import K_ROT, KP_RANGE, _stack_frames, fit_model, record_demonstrations
    from torch_tpgmm.robot.skills import finetune_parameters
    from torch_tpgmm.tasks.execute import reproduce
    from torch_tpgmm.tasks.sweeping import HEAD_WIDTH, SweepingTask, physical_success

    t_start = time.perf_counter()
    torch.manual_seed(seed)
    out = C.output_folder(out)
    task = SweepingTask(random_state=seed)

    # 1. demonstrations (each checked by the dust-in-pan test) and the task's TP-GMM, as experiments.sweeping
    t0 = time.perf_counter()
    demos, recs = record_demonstrations(task, workers=1)
    t_demos = time.perf_counter() - t0
    model, fr_demo, lengths = fit_model(task, recs)
    X = torch.as_tensor(np.concatenate([np.c_[r["t"], r["x"]] for r in recs]))
    before = copy.deepcopy(model)
    ll0 = float(model.score(X, fr_demo, lengths=lengths))
    starts = np.r_[0, np.cumsum(lengths)[:-1]]
    idx = np.concatenate([s0 + np.arange(0, n, LL_SUB) for s0, n in zip(starts, lengths)])
    X_ll, len_ll = X[idx], [len(range(0, n, LL_SUB)) for n in lengths]

    # 2. fine-tuning situations and their frames
    n_train, n_test = (8, 3) if quick else (12, 10)
    train = (sample_situations(task, demos, n_train // 2, radius, "interpolation")
             + sample_situations(task, demos, n_train - n_train // 2, radius, "extrapolation"))
    # test candidates, 3 per wanted test situation and region; a candidate is tested only if the
    # skill *before* fine-tuning can be executed there (see step 3)
    want = {"interpolation": n_test - n_test // 2, "extrapolation": n_test // 2}
    test = [c for reg, k in want.items() for c in sample_situations(task, demos, 3 * k, radius, reg)]

    def frames_of(cases):
        fs = []
        for sit, _, _ in cases:
            task.build(sit, grains=False)
            fs.append(task.frames(sit.observed))
        return fs

    f_train, f_test = frames_of(train), frames_of(test)
    F_train = _stack_frames(f_train, None)
    t_grid = torch.as_tensor(recs[0]["t"][::SUB], dtype=DT)[:, None]               # (T, 1)
    T = len(t_grid)
    c_train = torch.as_tensor(np.stack([c for _, c, _ in train]), dtype=DT)         # (S, 3)
    fr_b = type(F_train)(F_train.A[:, None], F_train.b[:, None], F_train.mask[:, None])  # (S, 1, P, ...)

    def reproduce_model(m, grad=True):
        with torch.set_grad_enabled(grad):
            return m.regress(t_grid.expand(len(train), T, 1), fr_b, [0], [1, 2, 3, 4])[0]   # (S, T, 4)

    x_ref = reproduce_model(model, grad=False).detach()

    def task_loss(x):
        clear = head_clearance(x, c_train[:, None], radius, HEAD_WIDTH)                 # (S, T)
        return (torch.relu(MARGIN - clear) ** 2).sum(-1).mean()

    z_floor = torch.clamp(x_ref[..., 2], max=task.scene.table_z)                          # (S, T)
    near = (head_clearance(x_ref, c_train[:, None], radius, HEAD_WIDTH) < NEAR).to(DT)  # (S, T)

    def objective():
        x = reproduce_model(model)
        lt = task_loss(x)
        keep = (((x - x_ref) * torch.tensor([1.0, 1.0, 1.0, 0.1], dtype=DT)) ** 2).sum(-1).mean()
        # worktop: the clearance to the ball also grows by lowering a broom that is beside or
        # under it below the ball's centre, i.e. by pressing it into the table; near the ball
        # this term keeps the attractor's tool point above the worktop (or no lower than it was)
        ll = model.log_prob(X_ll, fr_demo, lengths=len_ll).mean()
        return lt + W_KEEP * keep + W_TABLE * worktop(x) - W_LL * ll, lt

    def worktop(x):
        return (near * torch.relu(z_floor - x[..., 2]) ** 2).sum(-1).mean()

    t1 = time.perf_counter()
    hist = finetune_parameters([model.means], objective, steps=steps or STEPS, lr=LR)
    t_finetune = time.perf_counter() - t1
    ll1 = float(model.score(X, fr_demo, lengths=lengths))
    with torch.no_grad():
        x_after = reproduce_model(model, grad=False)
        model_clear_train = head_clearance(x_after, c_train[:, None], radius, HEAD_WIDTH).min(-1).values
        worktop_after = float(worktop(x_after))

    # 3. PyBullet: the task's impedance execution, before and after, in the test situations
    t2 = time.perf_counter()
    res = {"before": [], "after": []}
    tested, not_executable = [], []
    for (sit, c, region), fr in zip(test, f_test):
        if sum(r == region for _, _, r in tested) == want[region]:
            continue
        for key, m in (("before", before), ("after", model)):
            task.build(sit, grain_random_state=np.random.default_rng([seed, 77]))                 # the same grains before and after
            rep = reproduce(task.scene, m, fr, task.duration, kP_range=KP_RANGE, k_rot=K_ROT)
            if key == "before" and not rep.followed:
                # the robot cannot execute the original skill here (e.g. a wrist joint limit near the
                # inner reach limit): not a test of the fine-tuning; counted in the metrics
                not_executable.append({"region": region, "message": rep.message})
                break
            if key == "before":
                tested.append((sit, c, region))
            cl = head_clearance(torch.as_tensor(rep.x), torch.as_tensor(c), radius, HEAD_WIDTH).numpy()
            frac = task.collected(sit)
            res[key].append({"clearance": float(cl.min()), "clearance_t": cl[::10], "success": physical_success(frac),
                             "success_detail": {"fraction_in_pan_per_area": [None if not np.isfinite(v) else float(v)
                                                                             for v in frac]},
                             "followed": rep.followed, "message": rep.message, "tracking_rms_m": rep.tracking_rms,
                             "attractor_zmin": float(rep.attractor[:, 2].min() - task.scene.table_z), "x": rep.x[::10],
                             "region": region})
    t_exec = time.perf_counter() - t2
    task.scene.close()
    if any(sum(r == reg for _, _, r in tested) < k for reg, k in want.items()):
        raise RuntimeError(f"only {len(tested)} of {n_test} test situations executable before fine-tuning: "
                           f"{not_executable}")
    test = tested

    metrics = {
        "task": "dust sweeping (4.2), TP-GMM P=4, K=6, D=4+t",
        "obstacle_radius_m": radius, "margin_m": MARGIN, "broom_head_width_m": HEAD_WIDTH,
        "n_demos": len(recs), "n_train_situations": len(train), "n_test_situations": len(test),
        "n_test_candidates_not_executable_before": len(not_executable),
        "test_candidates_not_executable_before": not_executable,
        "worktop_weight": W_TABLE, "worktop_term_after_m2": worktop_after,
        "attractor_min_height_above_table_before_m": min(float(r["attractor_zmin"]) for r in res["before"]),
        "attractor_min_height_above_table_after_m": min(float(r["attractor_zmin"]) for r in res["after"]),
        "pybullet_tracking_rms_before_m": max(r["tracking_rms_m"] for r in res["before"]),
        "pybullet_tracking_rms_after_per_situation_m": [r["tracking_rms_m"] for r in res["after"]],
        "test_regions": [r["region"] for r in res["after"]],
        "task_loss_before": hist.task_loss[0], "task_loss_after": hist.task_loss[-1],
        "loss_reduction": hist.reduction,
        "demo_log_likelihood_before": ll0, "demo_log_likelihood_after": ll1,
        "demo_log_likelihood_drop": ll0 - ll1,
        "model_min_clearance_train_m": float(model_clear_train.min()),
        "pybullet_min_clearance_before_m": min(r["clearance"] for r in res["before"]),
        "pybullet_min_clearance_after_m": min(r["clearance"] for r in res["after"]),
        "pybullet_clearance_before_per_situation_m": [r["clearance"] for r in res["before"]],
        "pybullet_clearance_after_per_situation_m": [r["clearance"] for r in res["after"]],
        "success_before": [r["success"] for r in res["before"]],
        "success_after": [r["success"] for r in res["after"]],
        "success_rate_before": float(np.mean([r["success"] for r in res["before"]])),
        "success_rate_after": float(np.mean([r["success"] for r in res["after"]])),
        "success_detail_before": [r["success_detail"] for r in res["before"]],
        "success_detail_after": [r["success_detail"] for r in res["after"]],
        "all_followed": all(r["followed"] for k in res for r in res[k]),
        "pybullet_tracking_rms_after_m": max(r["tracking_rms_m"] for r in res["after"]),
        "success_test": "physical: every present dust area has >= 80 % of its grains in the pan (tasks.sweeping)",
        "seconds": time.perf_counter() - t_start, "seconds_demos": t_demos, "seconds_finetune": t_finetune,
        "seconds_pybullet_execution": t_exec,
    }
    if plot:
        _figure(out, metrics, res, test, radius, hist, task)
    return C.write_metrics(out, metrics)


def _figure(out, metrics, res, test, radius, hist, task):
    from torch_tpgmm.experiments.sweeping import _draw_objects
    fig, ax = C.new_figure(4)
    fig.set_size_inches(18, 4.5)
    th = np.linspace(0, 2 * np.pi, 60)
    sit, c, _ = test[0]
    _draw_objects(ax[0], sit)
    ax[0].plot(c[0] + radius * np.cos(th), c[1] + radius * np.sin(th), "k-", lw=1.2, label="obstacle (ball)")
    for key, col in (("before", "tab:blue"), ("after", "tab:red")):
        x = res[key][0]["x"]
        ax[0].plot(x[:, 0], x[:, 1], color=col, lw=1.2, label=f"executed {key}")
    ax[0].set_xlabel("x1 (m)")
    ax[0].set_ylabel("x2 (m)")
    ax[0].set_aspect("equal")
    ax[0].set_title("new situation 0, top view (PyBullet)")
    ax[0].plot(*sit.pan[:2], "s", color="tab:blue", ms=3, label="pan centre")
    ax[0].legend(fontsize=7)
    t = np.arange(len(res["after"][0]["x"])) * 0.01
    for key, col in (("before", "tab:blue"), ("after", "tab:red")):
        x = res[key][0]["x"]
        ax[1].plot(t, x[:, 2], color=col, label=f"broom height {key}")
    ax[1].axhline(c[2] + radius, color="k", lw=0.8, ls="--", label="top of the ball")
    ax[1].set_xlabel("t (s)")
    ax[1].set_ylabel("x3 (m)")
    ax[1].set_title("new situation 0, height of the tool point")
    ax[1].legend(fontsize=7)
    for s in range(len(test)):
        for key, col, ls in (("before", "tab:blue", "--"), ("after", "tab:red", "-")):
            cl = res[key][s]["clearance_t"]
            ax[2].plot(np.arange(len(cl)) * 0.01, cl, color=col, ls=ls, lw=1,
                       label=f"{key} fine-tuning" if s == 0 else None)
    ax[2].axhline(0.0, color="k", lw=0.8)
    ax[2].set_ylim(-0.08, 0.25)
    ax[2].set_xlabel("t (s)")
    ax[2].set_ylabel("broom-head clearance to the ball (m)")
    ax[2].set_title(f"all {len(test)} new situations (PyBullet)")
    ax[2].legend(fontsize=7)
    ax[3].semilogy(np.maximum(hist.task_loss, 1e-16), label="obstacle loss")
    ax[3].set_xlabel("Adam step")
    ax[3].set_ylabel("task loss (m^2)")
    ax[3].set_title(f"fine-tuning: reduction {100 * hist.reduction:.1f} %")
    ax[3].legend(fontsize=7)
    C.save_figure(fig, out, "finetune_tpgmm_wam", metrics)


def main(argv=None):
    ap = C.parser(__doc__.splitlines()[0], "finetune_tpgmm_wam_out")
    ap.add_argument("--radius", type=float, default=0.04, help="obstacle ball radius (m)")
    a = ap.parse_args(argv)
    print(json.dumps(run(a.out, a.quick, a.seed, a.radius, a.steps), indent=2))


if __name__ == "__main__":
    main()
