"""The README's main job: learn a task-parameterized skill and reproduce it in new situations.

Steps (all on built-in data, headless):

1. demonstrations of the reaching skill with frames that move during each demonstration
   (:func:`torch_tpgmm.datasets.synthetic.reaching_task`);
2. one TP-GMM fitted by EM (3.4)-(3.7), then refined by gradient on the exact
   likelihood;
3. TP-GMR reproductions (3.8)-(3.9) in the demonstrated situations, in new situations
   inside the demonstrated range (interpolation) and beyond it (extrapolation), and with
   the target frame occluded for part of the movement (Ch. 4), against the known ground
   truth; a plain GMM on [t, x] (no task parameters) as the reference;
4. figures (PNG) and ``metrics.json`` in the output folder (every key explained in the
   README, "The reaching demo's metrics").

Jumps in the extrapolation panel: far outside the demonstrated range the two frames' local
models predict points far apart (more than 1 m in the worst situations); every component's
product (3.2)-(3.3) is a precision-weighted compromise between them, with weights that differ
from component to component, so while the GMR weights hand over from one component to the
next (a few steps) the reproduction moves from one compromise to the other: up to ~0.2 m in
a few steps, where the ground truth moves ~0.01 m per step. This is TP-GMR extrapolating,
not a numerical fault; ``max_step_m`` in ``metrics.json`` measures it (largest displacement
between consecutive steps) next to the ground truth's, and the refined model reduces it.
"""
from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import torch

from ..core.validation import int_seed
from ..datasets.synthetic import reaching_ground_truth, reaching_task, sample_reaching_situations
from ..mixtures.frames import Frames
from ..mixtures.gmm import GMM
from ..mixtures.tpgmm import TPGMM
from .. import plotting as plots

__all__ = ["run"]


def _rms(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """RMS Euclidean error over time: (..., T, d) -> (...)."""
    return (a - b).pow(2).sum(-1).mean(-1).sqrt()


def OCCLUDED_UNTIL(n_steps: int) -> int:  # noqa: N802 - a constant of the demo, as a function of T
    """The target frame is unobserved for steps ``0 .. OCCLUDED_UNTIL(T) - 1`` (the first 60 %)."""
    return int(0.6 * n_steps)


def _no_grad(fn, *args):
    with torch.no_grad():
        return fn(*args)


def _median_ms(fn, repeats: int = 7) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * sorted(times)[len(times) // 2]


def run(out: str | Path = "results", n_demos: int = 8, n_components: int = 8, random_state=0, quick: bool = False) -> dict:
    """Run the demo; write figures and ``metrics.json`` into ``out``; return the metrics.

    Also saves the EM model's ``state_dict`` as ``tpgmm_reaching.pt``. Seeds torch's global
    generator with the run's integer seed (``torch.manual_seed``). The new situations are 20 interpolation
    and 20 extrapolation ones; the target frame is occluded for the first 60 % of the movement
    (:func:`OCCLUDED_UNTIL`) in the occlusion case.

    Parameters
    ----------
    out : str or path-like, default "results"
        Output folder (created if missing).
    n_demos : int, default 8
        Number of demonstrations.
    n_components : int, default 8
        Components of the TP-GMM and of the plain GMM.
    random_state : None, int, torch.Generator or numpy.random.Generator, default 0
        The run's randomness, one integer seed (:func:`~torch_tpgmm.core.validation.int_seed`: an int
        is used as it is, a generator gives one draw) of the demonstrations (``seed``) and of the new
        situations (``seed + 1``); the CLI's ``--seed``.
    quick : bool, default False
        100 time steps per movement instead of 200, 30 refinement steps instead of 100.

    Returns
    -------
    dict
        The metrics written to ``metrics.json``: the settings, EM's iterations, convergence, fit
        time and log-likelihoods (EM and refined), ``"reproduction"`` (per case: RMS, goal and
        step errors, m), ``"frame_importance"`` and ``"timing_ms"``.

    Raises
    ------
    ValueError
        Naming ``random_state`` when not one of the above.
    """
    seed = int_seed(random_state)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    dtype = torch.float64
    n_steps = 100 if quick else 200
    demos = reaching_task(n_demos=n_demos, n_steps=n_steps, moving=True, random_state=seed, dtype=dtype)

    # 2. learning ------------------------------------------------------------
    t0 = time.perf_counter()
    model = TPGMM(n_components, n_frames=2, n_features=3, init="kbins", max_iter=200, reg_covar=1e-4, dtype=dtype)
    model.fit(demos.X, demos.frames, lengths=demos.lengths)
    fit_s = time.perf_counter() - t0
    ll_em = float(model.score(demos.X, demos.frames))
    # gradient refinement of the exact product likelihood (kept apart: it may reshape the
    # local models of frames that are irrelevant in a phase, which the EM model keeps
    # faithful to each frame's data — what the occlusion cases below rely on)
    refined = copy.deepcopy(model).refine(demos.X, demos.frames, steps=30 if quick else 100, lr=5e-3)
    ll_refined = float(refined.score(demos.X, demos.frames))
    plain = GMM(n_components, 3, dtype=dtype,
                max_iter=500).fit(demos.X, lengths=demos.lengths)  # quick: converges at 103, full at 84

    t_in = demos.X[: n_steps, :1]  # the time input (T, 1)

    def reproduce(frames: Frames):
        with torch.no_grad():
            mean, cov = model.regress(t_in.expand(*frames.batch_shape[:-1], n_steps, 1), frames, [0], [1, 2])
        return mean, cov

    # 3. reproductions -----------------------------------------------------------
    gen = torch.Generator().manual_seed(seed + 1)
    cases = {
        "demonstrated": demos.situations,
        "interpolation": sample_reaching_situations(20, gen, spread=1.0, dtype=dtype),
        "extrapolation": sample_reaching_situations(20, gen, spread=1.5, dtype=dtype),
    }
    metrics: dict = {
        "task": "2-D reaching with start and target frames moving during each demonstration",
        "n_demos": n_demos, "n_steps": n_steps, "n_components": n_components,
        "em_iterations": model.n_iter_, "em_converged": bool(model.converged_),
        "fit_seconds": round(fit_s, 3),
        "log_likelihood_em": round(ll_em, 4), "log_likelihood_refined": round(ll_refined, 4),
        "reproduction": {},
    }
    with torch.no_grad():
        plain_mean, _ = plain.regress(t_in, [0], [1, 2])
    results = {}
    for name, sit in cases.items():
        X_true, frames = reaching_ground_truth(sit, n_steps, moving=True, dtype=dtype)
        mean, cov = reproduce(frames)
        err = _rms(mean, X_true[..., 1:])
        goal = (mean[:, -1] - X_true[:, -1, 1:]).norm(dim=-1)
        base = _rms(plain_mean.expand_as(mean), X_true[..., 1:])
        max_step = (mean[:, 1:] - mean[:, :-1]).norm(dim=-1).amax(-1)  # (S,) largest step-to-step move
        max_step_true = (X_true[:, 1:, 1:] - X_true[:, :-1, 1:]).norm(dim=-1).amax(-1)
        results[name] = (X_true, frames, mean, cov)
        with torch.no_grad():
            mean_ref, _ = refined.regress(t_in.expand(*frames.batch_shape[:-1], n_steps, 1), frames, [0], [1, 2])
        metrics["reproduction"][name] = {
            "situations": int(X_true.shape[0]),
            "rms_error_m_median": round(float(err.median()), 4),
            "rms_error_m_max": round(float(err.max()), 4),
            "goal_error_m_median": round(float(goal.median()), 4),
            "plain_gmm_rms_error_m_median": round(float(base.median()), 4),
            "refined_tpgmm_rms_error_m_median": round(float(_rms(mean_ref, X_true[..., 1:]).median()), 4),
            "max_step_m_median": round(float(max_step.median()), 4),
            "max_step_m_max": round(float(max_step.max()), 4),
            "ground_truth_max_step_m_max": round(float(max_step_true.max()), 4),
            "refined_tpgmm_max_step_m_max": round(float((mean_ref[:, 1:] - mean_ref[:, :-1]).norm(dim=-1).max()), 4),
        }

    # occlusion: the target frame is not seen during the first 60% of the movement (Ch. 4)
    X_true, frames = reaching_ground_truth(cases["interpolation"], n_steps, moving=True, dtype=dtype)
    seen = torch.ones(frames.mask.shape, dtype=torch.bool)
    seen[:, : OCCLUDED_UNTIL(n_steps), 1] = False
    occluded = frames.with_mask(seen)
    mean_occ, _ = reproduce(occluded)
    metrics["reproduction"]["target_occluded_first_60pct"] = {
        "rms_error_m_median": round(float(_rms(mean_occ, X_true[..., 1:]).median()), 4),
        "goal_error_m_median": round(float((mean_occ[:, -1] - X_true[:, -1, 1:]).norm(dim=-1).median()), 4),
    }
    # only the start frame observed (Fig. 4.9): the reproduction is the demonstrations'
    # average movement as seen from the start frame, carried by the new start frame
    only_start = frames.with_mask(torch.tensor([True, False]))
    mean_avg, _ = reproduce(only_start)
    local = demos.frames.project(demos.X)[:, 0].reshape(n_demos, n_steps, 3).mean(0)  # (T, 3) in frame 1
    expected = only_start.select([0]).to_global(local.unsqueeze(-2).expand(*frames.batch_shape, 1, 3))[..., 0, 1:]
    metrics["reproduction"]["only_start_frame"] = {
        "rms_to_average_demonstration_m_median": round(float(_rms(mean_avg, expected).median()), 4),
        "rms_to_ground_truth_m_median": round(float(_rms(mean_avg, X_true[..., 1:]).median()), 4),
    }

    # frame importance (4.7)-(4.9) along the first new situation
    with torch.no_grad():
        imp = model.frame_importance(t_in, results["interpolation"][1][0], [0], [1, 2])
    metrics["frame_importance"] = {
        "start_frame_first_10pct": round(float(imp[: n_steps // 10, 0].mean()), 3),
        "target_frame_last_10pct": round(float(imp[-(n_steps // 10):, 1].mean()), 3),
    }
    # timing of reproduction: whole trajectory and one control step (new frames each step)
    fr1 = results["interpolation"][1][0]
    metrics["timing_ms"] = {
        "tp_gmr_full_trajectory": round(_median_ms(lambda: reproduce(fr1)), 3),
        "tp_gmr_one_step": round(_median_ms(lambda: _no_grad(model.regress, t_in[:1], fr1[:1], [0], [1, 2])), 3),
    }

    _figures(out, demos, model, results, mean_occ, occluded, imp, t_in)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    torch.save(model.state_dict(), out / "tpgmm_reaching.pt")
    return metrics


N_SHOWN = 6  # situations drawn per panel (of 8 demonstrated / 20 new)
UNITS = "m"


def _label_xy(ax, local: bool = False):
    prefix = "local " if local else ""
    ax.set_xlabel(f"{prefix}$x_1$ [{UNITS}]")
    ax.set_ylabel(f"{prefix}$x_2$ [{UNITS}]")
    ax.grid(alpha=0.3)


def _legend_handles(extra=()):
    from matplotlib.lines import Line2D

    return [Line2D([], [], color="k", ls="--", lw=0.8, label="ground truth"),
            Line2D([], [], color="C0", lw=1.8, label="TP-GMR reproduction (one colour per situation)"),
            Line2D([], [], color="tab:red", lw=2, label="frame axis 1 (origin: black dot)"),
            Line2D([], [], color="tab:green", lw=2, label="frame axis 2"), *extra]


def _figures(out: Path, demos, model, results, mean_occ, occluded, imp, t_in):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D


    # demonstrations with their (moving) frames
    fig, ax = plt.subplots(figsize=(7, 5.5))
    for m in range(demos.n_demos):
        Xm, fm = demos.demo(m)
        ax.plot(Xm[:, 1], Xm[:, 2], color=f"C{m}", lw=1.5)
        plots.plot_frames(ax, fm[:: max(1, len(Xm) // 4)], scale=0.08, dims=(1, 2))
    ax.set_title(f"All {demos.n_demos} demonstrations and their frames\n"
                 "(start and target frames drawn at 0, 25, 50, 75 % of each: they move)")
    _label_xy(ax)
    ax.legend(handles=[Line2D([], [], color="C0", lw=1.5, label="demonstration (one colour each)")] + _legend_handles()[2:],
              loc="upper left", fontsize=8)
    ax.set_aspect("equal", "datalim")
    fig.savefig(out / "demonstrations.png", dpi=110, bbox_inches="tight")
    plt.close(fig)

    # the model seen from each frame (Fig. 4.3 style)
    fig, axs = plt.subplots(1, model.n_frames, figsize=(5.5 * model.n_frames, 4.8))
    Z = demos.frames.project(demos.X)  # (N, P, 3)
    names = ["start frame (frame 1)", "target frame (frame 2)"]
    for j, ax in enumerate(axs):
        ax.plot(Z[:, j, 1], Z[:, j, 2], ".", ms=1.5, color="0.6")
        with torch.no_grad():
            plots.plot_gmm_ellipses(ax, model.means[j], model.covariances[j], dims=(1, 2), color="C3")
        ax.set_title(f"Demonstrations and the {model.n_components} local Gaussians\nseen from the {names[j]}")
        _label_xy(ax, local=True)
        ax.legend(handles=[Line2D([], [], color="0.6", marker=".", ls="", label=f"all {demos.n_demos} demonstrations"),
                           Line2D([], [], color="C3", lw=1.5, label="local Gaussian (1 std)")], loc="best", fontsize=8)
        ax.set_aspect("equal", "datalim")
    fig.savefig(out / "model_in_frames.png", dpi=110, bbox_inches="tight")
    plt.close(fig)

    # reproductions in new situations
    fig, axs = plt.subplots(1, 3, figsize=(18, 6.2))
    spreads = {"interpolation": "inside the demonstrated range", "extrapolation": "up to 1.5x beyond it"}
    for ax, name in zip(axs, ["interpolation", "extrapolation"]):
        X_true, frames, mean, cov = results[name]
        n = min(N_SHOWN, X_true.shape[0])
        for k in range(n):
            ax.plot(X_true[k, :, 1], X_true[k, :, 2], "k--", lw=0.8)
            ax.plot(mean[k, :, 0], mean[k, :, 1], color=f"C{k}", lw=1.8)
            plots.plot_frames(ax, frames[k, :: max(1, X_true.shape[1] // 4)], scale=0.08, dims=(1, 2))
        ax.set_title(f"New situations, {name}\n({spreads[name]}): the first {n} of {X_true.shape[0]};\n"
                     "frames at 0, 25, 50, 75 % of the movement", fontsize=10)
        _label_xy(ax)
        ax.set_aspect("equal", "datalim")
    axs[1].text(0.02, 0.02, "far from the demonstrations the frames' predictions disagree:\n"
                "the reproduction can jump where one Gaussian hands over\nto the next (see max_step_m in metrics.json)",
                transform=axs[1].transAxes, fontsize=7.5, va="bottom")
    for ax in axs[:2]:
        ax.legend(handles=_legend_handles(), loc="upper left", fontsize=7.5)
    X_true, frames, _, _ = results["interpolation"]
    ax = axs[2]
    n = min(N_SHOWN, X_true.shape[0])
    T = X_true.shape[1]
    t_end = OCCLUDED_UNTIL(T)
    for k in range(n):
        ax.plot(X_true[k, :, 1], X_true[k, :, 2], "k--", lw=0.8)
        ax.plot(mean_occ[k, :t_end, 0], mean_occ[k, :t_end, 1], color=f"C{k}", lw=1.8, ls=":")
        ax.plot(mean_occ[k, t_end - 1:, 0], mean_occ[k, t_end - 1:, 1], color=f"C{k}", lw=1.8)
        ax.plot(mean_occ[k, t_end, 0], mean_occ[k, t_end, 1], "o", mfc="none", mec="k", ms=7)
        # the frames where they are observed: the start frame always, the target frame from t_end on
        plots.plot_frames(ax, occluded[k, :: max(1, T // 4)], scale=0.08, dims=(1, 2))
        plots.plot_frames(ax, occluded[k, t_end:: max(1, T // 5)], scale=0.08, dims=(1, 2))
    ax.set_title(f"Target frame occluded for the first 60 % of the movement\n"
                 f"(interpolation situations: the first {n} of {X_true.shape[0]});\nframes drawn where observed",
                 fontsize=10)
    ax.legend(handles=[Line2D([], [], color="k", ls="--", lw=0.8, label="ground truth"),
                       Line2D([], [], color="C0", lw=1.8, ls=":", label="reproduction, target frame occluded"),
                       Line2D([], [], color="C0", lw=1.8, label="reproduction, target frame observed"),
                       Line2D([], [], color="k", marker="o", mfc="none", ls="", label="occlusion ends (60 %)")],
              loc="upper left", fontsize=7.5)
    _label_xy(ax)
    ax.set_aspect("equal", "datalim")
    fig.savefig(out / "reproductions.png", dpi=110, bbox_inches="tight")
    plt.close(fig)

    # importance of the frames along one reproduction (Fig. 4.4 bottom)
    fig, ax = plt.subplots(figsize=(6.5, 3))
    plots.plot_frame_importance(ax, t_in[:, 0], imp, labels=["start frame", "target frame"])
    ax.set_xlabel("time (phase of the movement, 0 to 1) [-]")
    ax.set_ylabel("frame importance (4.7)-(4.9) [-]")
    ax.set_title("Importance of each frame along the first interpolation situation")
    fig.savefig(out / "frame_importance.png", dpi=110, bbox_inches="tight")
    plt.close(fig)
