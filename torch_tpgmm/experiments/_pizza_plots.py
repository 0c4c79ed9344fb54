"""Figures of the pizza-dough experiment (as thesis Figs. 3.3-3.6): top views, the four-panel
comparison, rendered snapshots. Inputs are the records of :func:`torch_tpgmm.experiments.pizza.run`."""
from __future__ import annotations

import math

import numpy as np

from ..tasks import pizza as pz
from ..tasks.render import save_strip


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _grid(n):
    cols = min(n, 4)
    return int(math.ceil(n / cols)), cols


def _dough(ax, d, color="0.6", label=None):
    e = pz.dough_outline(d, 80)
    ax.fill(e[:, 0], e[:, 1], color=(0.96, 0.87, 0.62), alpha=0.6, zorder=0)
    ax.plot(e[:, 0], e[:, 1], color=color, lw=0.8, label=label, zorder=1)


def _top(ax, title):
    ax.set_aspect("equal")
    ax.set_xlabel("x1 (m)")
    ax.set_ylabel("x2 (m)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)


def _finish_panels(plt, fig, axes, n: int, title: str, path) -> None:
    """Blank the panels past the ``n`` methods, legend on the first, title, save at 90 dpi and close."""
    for ax in axes.flat[n:]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=6, loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig_same(path, demos, records, names):
    """Fig. 3.4: demonstrations (dashed) and reproductions (executed, solid) in the demonstrated
    situations, one panel per method; start points as dots, doughs as ellipses."""
    plt = _plt()
    rows, cols = _grid(len(names))
    fig, axes = plt.subplots(rows, cols, figsize=(max(3.4 * cols, 8.0), 3.2 * rows), squeeze=False)
    colors = plt.cm.tab10(np.arange(len(demos)))
    for ax, name in zip(axes.flat, names):
        for m, d in enumerate(demos):
            _dough(ax, d.dough, label="dough" if m == 0 else None)
            ax.plot(d.x[:, 0], d.x[:, 1], "--", color=colors[m], lw=1.0, label="demonstration" if m == 0 else None)
            ax.plot(*d.x[0, :2], "o", color=colors[m], ms=4, label="start" if m == 0 else None)
        for r in records:
            if r["method"] == name and r["kind"] == "same":
                c = colors[r["situation"] % len(colors)]
                ax.plot(r["exec"][:, 0], r["exec"][:, 1], "-", color=c, lw=1.3,
                        label="reproduction (executed)" if r["situation"] == 0 else None)
        _top(ax, name)
    _finish_panels(plt, fig, axes, len(names), "Demonstrations and reproductions in the demonstrated situations (top view of the worktop)", path)


def fig_new(path, demos, records, names):
    """Fig. 3.5: executed reproductions in new situations (interpolation: blue, extrapolation:
    red), one panel per method; '+' at the demonstrated dough positions."""
    plt = _plt()
    rows, cols = _grid(len(names))
    fig, axes = plt.subplots(rows, cols, figsize=(max(3.4 * cols, 8.0), 3.4 * rows), squeeze=False)
    dp = np.array([d.dough[:2] for d in demos])
    for ax, name in zip(axes.flat, names):
        first = {"interp": True, "extrap": True}
        for r in records:
            if r["method"] != name or r["kind"] == "same":
                continue
            c = "tab:blue" if r["kind"] == "interp" else "tab:red"
            _dough(ax, r["dough"], color=c)
            lab = ("interpolation" if r["kind"] == "interp" else "extrapolation") if first[r["kind"]] else None
            first[r["kind"]] = False
            ax.plot(r["exec"][:, 0], r["exec"][:, 1], "-", color=c, lw=1.0, label=lab)
            ax.plot(*r["exec"][0, :2], "o", color=c, ms=3)
        ax.plot(dp[:, 0], dp[:, 1], "+", color="k", ms=9, mew=1.5, label="demonstrated dough positions")
        _top(ax, name)
    _finish_panels(plt, fig, axes, len(names), "Reproductions in new situations (executed on the simulated WAM)", path)


def _ordered(metrics, names):
    """The thesis's four methods first (in the thesis's order), then the others."""
    M = metrics["methods"]
    thesis = [n for n in metrics.get("thesis_methods", []) if n in names]
    return thesis + [n for n in names if n not in thesis], len(thesis)


def _bar_measure(path, metrics, names, key, std_key, ylabel, title, claim_measure):
    """One of Fig. 3.6's graphs as a bar chart: the thesis's four methods in colour, the other
    models (Ch. 2 review, extra rows) in grey; error bars one standard deviation; the thesis's
    claim on this measure and whether it holds here in the subtitle."""
    plt = _plt()
    M = metrics["methods"]
    order, n_thesis = _ordered(metrics, names)
    nan = float("nan")
    v = [nan if M[n].get(key) is None else M[n][key] for n in order]
    e = [0.0 if M[n].get(std_key) is None else M[n][std_key] for n in order]
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red"][:n_thesis] + ["0.7"] * (len(order) - n_thesis)
    import textwrap
    fig, ax = plt.subplots(figsize=(max(7.5, 0.9 * len(order) + 3), 5.2))
    x = np.arange(len(order))
    ax.bar(x, v, yerr=e, color=colors, capsize=3, edgecolor="k", lw=0.5)
    ax.set_xticks(x)
    ax.set_xticklabels(order, rotation=30, ha="right", fontsize=8)
    ax.set_xlabel("method")
    ax.set_ylabel(ylabel)
    c = next((c for c in metrics.get("claims", []) if c["measure"] == claim_measure), None)
    lines = [title]
    if c is not None:
        lines += textwrap.wrap(f"thesis: {c['claim']}", 95) + [f"here: {'holds' if c['held'] else 'does not hold'}"]
    ax.set_title("\n".join(lines), fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    from matplotlib.patches import Patch
    ax.legend(handles=[Patch(color="tab:blue", label="the thesis's four methods (colours)"),
                       Patch(color="0.7", label="other models (extra rows)"),
                       plt.Line2D([], [], color="k", label="error bar: 1 standard deviation")], fontsize=7,
              loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig_rms_same(path, metrics, names):
    """Fig. 3.6, first graph: RMS error between the demonstrated and the reproduced (executed)
    trajectories in the demonstrated situations (error bars: std over the situations)."""
    _bar_measure(path, metrics, names, "rms_same_m", "rms_same_std_m", "RMS error, executed vs demonstration (m)",
                 "Fig. 3.6 (1): RMS error in the demonstrated situations", "rms_same_m")


def fig_loglik_same(path, metrics, names):
    """Fig. 3.6, second graph: log-likelihood of the demonstrations under the model retrieved
    after regression (error bars: std over the datapoints)."""
    _bar_measure(path, metrics, names, "loglik_same", "loglik_same_std", "log-likelihood per datapoint (nats)",
                 "Fig. 3.6 (2): likelihood of the retrieved model, demonstrated situations", "loglik_same")


def fig_comparison(path, metrics, names):
    """Fig. 3.6: RMS in the demonstrated situations, log-likelihood, time per reproduction step,
    elongation score in new situations (interp / extrap, mean ± std)."""
    plt = _plt()
    M = metrics["methods"]
    names, _ = _ordered(metrics, names)
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 4, figsize=(17, 4.2))
    nan = float("nan")

    def val(n, k):
        v = M[n].get(k)
        return nan if v is None else v

    axes[0].bar(x, [val(n, "rms_same_m") for n in names], yerr=[val(n, "rms_same_std_m") for n in names], capsize=2,
                color="tab:gray", label="executed vs demonstration")
    axes[0].set_ylabel("RMS error (m)")
    axes[0].set_title("RMS error, demonstrated situations")
    axes[1].bar(x, [val(n, "loglik_same") for n in names], yerr=[val(n, "loglik_same_std") for n in names], capsize=2,
                color="tab:green", label="mean log N(x | mu, Sigma)")
    axes[1].set_ylabel("log-likelihood per datapoint (nats)")
    axes[1].set_title("Log-likelihood of the retrieved model")
    axes[2].bar(x, [val(n, "ms_per_step") for n in names], color="tab:purple", label="batched / T")
    axes[2].set_ylabel("time per reproduction step (ms)")
    axes[2].set_yscale("log")
    axes[2].set_title("Computation time per step")
    w = 0.38
    for k, (kind, c) in enumerate((("interp", "tab:blue"), ("extrap", "tab:red"))):
        axes[3].bar(x + (k - 0.5) * w, [val(n, f"elongation_{kind}_mean") for n in names], w,
                    yerr=[val(n, f"elongation_{kind}_std") for n in names], color=c, capsize=3,
                    label="interpolation" if kind == "interp" else "extrapolation")
    axes[3].axhline(metrics["demo_elongation_mean"], color="k", ls="--", lw=0.8, label="demonstrations")
    axes[3].set_ylabel("elongation score (m)")
    axes[3].set_title("Surface elongation score, new situations")
    for ax in axes:
        ax.set_xticks(x)
        ax.set_xticklabels([n + (" *" if M[n].get("thesis_method") else "") for n in names], rotation=40, ha="right",
                           fontsize=7)
        ax.set_xlabel("method")
        ax.legend(fontsize=7)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Comparison as thesis Fig. 3.6 (simulated WAM; * the thesis's four methods)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def snapshots(path, scene, rec, n: int = 5):
    """A strip of headless renders (the shared :func:`~torch_tpgmm.tasks.render.save_strip`) of the
    robot at n instants of an executed reproduction (its recorded joint states), the dough placed
    as in the situation."""

    scene.set_dough(rec["dough"])
    idx = np.linspace(0, len(rec["q"]) - 1, n).astype(int)
    imgs = [scene.snapshot(rec["q"][i]) for i in idx]
    save_strip(imgs, path, [i * pz.SAMPLE_DT for i in idx],
               f"{rec['method']} rolling a dough in a new ({rec['kind']}) situation (PyBullet, TinyRenderer)")
