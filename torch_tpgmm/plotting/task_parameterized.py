"""TP-GMM figures of Ch. 3-4 (matplotlib imported inside each function).

Built on the axes-level helpers of :mod:`torch_tpgmm.plotting` (ellipses, GMR tubes,
trajectories, frames, importance lines); this module only assembles them into the
thesis's figures:

- :func:`plot_demos_in_frames` — Fig. 4.3 / 3.1 (b-c): one axis per frame, the data seen
  from that frame (``z = A^{-1}(x - b)``, only where the frame is observed) and the local
  Gaussians ``Z^mu_{i,j}``, ``Z^Sigma_{i,j}``.
- :func:`plot_reproductions` — Fig. 4.4 middle row / 4.5-4.7: TP-GMR reproductions in new
  (possibly moving, partially observed) situations with their frames drawn.
- :func:`plot_importance_timelines` — Fig. 4.4 bottom row: frame importance (4.7)-(4.9)
  per situation; unobserved frames are at 0.
- :func:`plot_precision` — Fig. 4.8: the precision measure ``1/det(Sigma_hat)`` over time.
- :func:`plot_tpgmm_overview` — Fig. 4.4: demonstrations, reproductions and importance in
  three rows.

Every function takes an optional array of axes and returns ``(fig, axes)``; nothing here
chooses a backend or writes files (``fig.savefig(out_dir / "name.png")``).
Situations are given as a list of :class:`~torch_tpgmm.mixtures.frames.Frames`, one per
reproduction, each with leading dims ``(T,)`` (moving) or ``()`` (fixed).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from .axes import plot_frames, plot_gmm_ellipses, plot_trajectories, plot_gmr, plot_frame_importance

__all__ = [
    "FRAME_COLORS",
    "plot_demos_in_frames",
    "plot_reproductions",
    "plot_importance_timelines",
    "plot_precision",
    "plot_tpgmm_overview",
]

#: the thesis's frame colours (Fig. 4.4: black, blue, red, green for frames 1-4), then more
FRAME_COLORS = ("black", "tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink")


def _np(x) -> np.ndarray:
    if torch.is_tensor(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _axes(axes, n: int, ncols: int | None = None, size=(3.2, 3.0)):
    import matplotlib.pyplot as plt

    if axes is None:
        ncols = ncols or n
        nrows = -(-n // ncols)
        fig, ax = plt.subplots(nrows, ncols, figsize=(size[0] * ncols, size[1] * nrows), squeeze=False)
        flat = list(ax.ravel())
        for extra in flat[n:]:
            extra.set_visible(False)
        return fig, flat[:n]
    flat = list(np.ravel(np.asarray(axes, dtype=object)))
    if len(flat) < n:
        raise ValueError(f"axes: need {n} axes, got {len(flat)}")
    return flat[0].figure, flat[:n]


def _frame_labels(P: int, labels):
    labels = list(labels) if labels is not None else [f"frame {j + 1}" for j in range(P)]
    if len(labels) != P:
        raise ValueError(f"frame_labels: expected {P} labels, got {len(labels)}")
    return labels


def _per_datapoint(frames, n: int, lengths):
    """Frames aligned with n datapoints: leading dims (), (n,) or (M,) with lengths."""
    fb = frames.batch_shape
    if len(fb) == 0:
        return frames.expand(n)
    if fb[0] == n:
        return frames
    if lengths is not None and fb[0] == len(lengths):
        return frames.repeat_interleave(lengths)
    raise ValueError(f"frames: leading shape {tuple(fb)} matches neither {n} datapoints nor lengths")


def plot_demos_in_frames(
    model,
    X,
    frames,
    *,
    lengths: Sequence[int] | None = None,
    dims: Sequence[int] = (1, 2),
    axes=None,
    frame_labels: Sequence[str] | None = None,
    n_std: float = 1.0,
    ncols: int | None = None,
):
    """Fig. 4.3: the demonstrations and the model seen from each frame.

    Axis ``j`` shows ``z_{n,j}`` for the datapoints where frame ``j`` is observed (one line per
    demonstration, start marked) and the ellipses of ``N(Z^mu_{i,j}, Z^Sigma_{i,j})`` (opacity
    by prior), with the frame's own axes at the origin.

    Parameters
    ----------
    model : TPGMM
        A fitted model.
    X : Tensor (N, D)
        The demonstrations.
    frames : Frames
        Leading dimensions ``(N,)``, ``(M,)`` with ``lengths``, or ``()``.
    lengths : sequence of int or None, default None
        Samples per demonstration.
    dims : (int, int), default (1, 2)
        The local dimensions drawn (default: the position after time).
    axes : sequence of matplotlib.axes.Axes or None, default None
        Axes to draw on (default: a new figure).
    frame_labels : sequence of str or None, default None
        One title per frame.
    n_std : float, default 1.0
        Ellipse size in standard deviations.
    ncols : int or None, default None
        Columns of the new figure.

    Returns
    -------
    fig : matplotlib.figure.Figure
    axes : numpy.ndarray of matplotlib.axes.Axes

    Raises
    ------
    ValueError
        If ``frames`` does not have the model's number of frames.
    """

    X = torch.as_tensor(X)
    P = frames.n_frames
    if P != model.n_frames:
        raise ValueError(f"frames: {P} frames, the model has {model.n_frames}")
    labels = _frame_labels(P, frame_labels)
    fr = _per_datapoint(frames, X.shape[0], lengths)
    Z = _np(fr.project(X.to(fr.dtype)))  # (N, P, Dj)
    mask = _np(fr.mask)
    lengths = list(lengths) if lengths is not None else [X.shape[0]]
    bounds = np.cumsum([0] + lengths)
    fig, axs = _axes(axes, P, ncols)
    Dj = Z.shape[-1]
    eye = np.eye(Dj)
    for j, ax in enumerate(axs):
        demos = []
        for m in range(len(lengths)):
            sl = slice(bounds[m], bounds[m + 1])
            zj = np.where(mask[sl, j, None], Z[sl, j], np.nan)  # gaps where unobserved
            if np.isfinite(zj).any():
                demos.append(zj)
        if demos:
            plot_trajectories(ax, demos, dims=dims, color="0.35", alpha=0.7)
        plot_gmm_ellipses(ax, model.means[j], model.covariances[j], dims=dims, n_std=n_std,
                          color=FRAME_COLORS[j % len(FRAME_COLORS)], weights=model.weights, alpha=0.35)
        span = np.nanmax(np.abs(Z[mask[:, j]][:, list(dims)])) if mask[:, j].any() else 1.0
        plot_frames(ax, (eye, np.zeros(Dj)), scale=0.15 * float(span), dims=dims)
        ax.set_title(f"seen from {labels[j]}" + ("" if mask[:, j].all() else f" ({int(mask[:, j].sum())}/{len(mask)} obs.)"),
                     fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
    return fig, axs


def _situations(situations):
    if hasattr(situations, "A"):
        return [situations]
    return list(situations)


def _draw_situation_frames(ax, fr, dims, frame_labels, scale, every):
    """The observed frames of one situation; moving frames drawn every ``every`` steps (fading)."""

    P = fr.n_frames
    if not fr.batch_shape:
        fr = fr.expand(1)
    T = fr.batch_shape[0]
    steps = sorted(set(list(range(0, T, max(1, every))) + [T - 1]))
    for j in range(P):
        c = FRAME_COLORS[j % len(FRAME_COLORS)]
        for k, s in enumerate(steps):
            if not bool(fr.mask[s, j]):
                continue
            last = s == steps[-1]
            alpha = 1.0 if last or len(steps) == 1 else 0.25 + 0.5 * k / max(1, len(steps) - 1)
            plot_frames(ax, (fr.A[s, j], fr.b[s, j]), scale=scale, dims=dims, colors=(c, c), alpha=alpha,
                        labels=[frame_labels[j]] if last else None)


def plot_reproductions(
    model,
    x_in,
    situations,
    input_dims: Sequence[int],
    output_dims: Sequence[int],
    dims: Sequence[int] = (1, 2),
    demos=None,
    axes=None,
    frame_labels: Sequence[str] | None = None,
    frame_scale: float = 0.1,
    frames_every: int = 50,
    tube_every: int = 5,
    ncols: int | None = None,
):
    """Reproductions with their frames drawn (Fig. 4.4 middle row, 4.5-4.7).

    Each axis: the TP-GMR mean with its covariance tube and the frames.

    Parameters
    ----------
    model : TPGMM
        A fitted model.
    x_in : Tensor (T, Di) or list of them
        The regression input (e.g. time), shared by all situations or one per situation.
    situations : list of Frames
        One per axis, batch ``(T,)`` or ``()``; unobserved frames are not drawn and not used.
    input_dims : sequence of int
        The model's input dimensions.
    output_dims : sequence of int
        The model's output dimensions.
    dims : (int, int), default (1, 2)
        *Global* dimensions drawn (e.g. x1, x2 when dimension 0 is time), among ``output_dims``.
    demos : list of array-like (T, D) or None, default None
        Movements drawn in grey, one per situation (e.g. the demonstration of the same situation).
    axes : sequence of matplotlib.axes.Axes or None, default None
        Axes to draw on (default: a new figure).
    frame_labels : sequence of str or None, default None
        One label per frame.
    frame_scale : float, default 0.1
        Arrow length of the frames.
    frames_every : int, default 50
        Draw moving frames every ``frames_every`` steps.
    tube_every : int, default 5
        Draw the covariance ellipse every ``tube_every`` steps.
    ncols : int or None, default None
        Columns of the new figure.

    Returns
    -------
    fig : matplotlib.figure.Figure
    axes : numpy.ndarray of matplotlib.axes.Axes

    Raises
    ------
    ValueError
        If ``dims`` is not among ``output_dims``, or ``x_in`` / ``demos`` do not match the situations.
    """

    sits = _situations(situations)
    out = list(output_dims)
    if any(d not in out for d in dims):
        raise ValueError(f"dims: {dims} must be among output_dims {out}")
    od = (out.index(dims[0]), out.index(dims[1]))
    xs = x_in if isinstance(x_in, (list, tuple)) else [x_in] * len(sits)
    if len(xs) != len(sits):
        raise ValueError(f"x_in: {len(xs)} inputs for {len(sits)} situations")
    if demos is not None and len(demos) != len(sits):
        raise ValueError(f"demos: {len(demos)} movements for {len(sits)} situations")
    labels = _frame_labels(model.n_frames, frame_labels)
    fig, axs = _axes(axes, len(sits), ncols)
    for s, (ax, fr, xi) in enumerate(zip(axs, sits, xs)):
        with torch.no_grad():
            mu, cov = model.regress(torch.as_tensor(xi, dtype=model.dtype), fr, input_dims, out)
        if demos is not None:
            plot_trajectories(ax, [demos[s]], dims=dims, color="0.5", alpha=0.8)
        plot_gmr(ax, None, mu, cov, dim=od, color="tab:orange", every=tube_every)
        _draw_situation_frames(ax, fr, dims, labels, frame_scale, frames_every)
        seen = _np(fr.mask.reshape(-1, fr.n_frames).any(0))
        missing = [labels[j] for j in range(len(seen)) if not seen[j]]
        ax.set_title(f"reproduction {s + 1}" + (f" (no {', '.join(missing)})" if missing else ""), fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
    return fig, axs


def plot_importance_timelines(
    model,
    x_in,
    situations,
    input_dims: Sequence[int],
    output_dims: Sequence[int],
    t=None,
    axes=None,
    frame_labels: Sequence[str] | None = None,
    stacked: bool = False,
    ncols: int | None = None,
):
    """Fig. 4.4 bottom row: frame importance (4.7)-(4.9) over time, one axis per situation.

    Unobserved frames are drawn at 0.

    Parameters
    ----------
    model : TPGMM
        A fitted model.
    x_in : Tensor (T, Di) or list of them
        The regression input (e.g. time), shared by all situations or one per situation.
    situations : list of Frames
        One per axis, batch ``(T,)`` or ``()``; unobserved frames are not drawn and not used.
    input_dims : sequence of int
        The model's input dimensions.
    output_dims : sequence of int
        The model's output dimensions.
    t : array-like (T,) or None, default None
        Abscissa (default ``x_in[:, 0]``).
    axes : sequence of matplotlib.axes.Axes or None, default None
        Axes to draw on (default: a new figure).
    frame_labels : sequence of str or None, default None
        One label per frame.
    stacked : bool, default False
        Stack plots instead of lines.
    ncols : int or None, default None
        Columns of the new figure.

    Returns
    -------
    fig : matplotlib.figure.Figure
    axes : numpy.ndarray of matplotlib.axes.Axes
    """

    sits = _situations(situations)
    xs = x_in if isinstance(x_in, (list, tuple)) else [x_in] * len(sits)
    labels = _frame_labels(model.n_frames, frame_labels)
    colors = [FRAME_COLORS[j % len(FRAME_COLORS)] for j in range(model.n_frames)]
    fig, axs = _axes(axes, len(sits), ncols, size=(3.2, 2.2))
    for ax, fr, xi in zip(axs, sits, xs):
        xi = torch.as_tensor(xi, dtype=model.dtype)
        with torch.no_grad():
            F = model.frame_importance(xi, fr, input_dims, output_dims)
        plot_frame_importance(ax, _np(xi)[:, 0] if t is None else t, F, labels=labels, colors=colors, stacked=stacked)
    return fig, axs


def plot_precision(ax, t, precision, label: str | None = None, color=None, log: bool = True):
    """Fig. 4.8: the precision measure ``1/det(Sigma_hat_n)`` (e.g. ``TPGMM.precision``) against t.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axis drawn on.
    t : array-like (T,)
        Abscissa (s).
    precision : array-like (T,) or (R, T)
        The measure; several reproductions are drawn as their mean with the range as a band.
    label : str or None, default None
        Legend label.
    color : color or None, default None
        Colour (default ``C0``).
    log : bool, default True
        Log scale.

    Returns
    -------
    list
        The artists.

    Raises
    ------
    ValueError
        If the shape does not match ``t`` or a value is not finite and positive.
    """
    p = _np(precision)
    tt = _np(t).reshape(-1)
    if p.ndim == 1:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != tt.shape[0]:
        raise ValueError(f"precision: expected ({tt.shape[0]},) or (R, {tt.shape[0]}), got {p.shape}")
    if not np.all(np.isfinite(p)) or np.any(p <= 0):
        raise ValueError("precision: expected finite positive values")
    artists = []
    if p.shape[0] > 1:
        artists.append(ax.fill_between(tt, p.min(0), p.max(0), color=color or "C0", alpha=0.2, lw=0))
    artists.append(ax.plot(tt, p.mean(0), color=color or "C0", lw=2, label=label)[0])
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("t")
    ax.set_ylabel(r"$|\hat\Sigma|^{-1}$")
    if label:
        ax.legend(loc="best", fontsize=8)
    return artists


def plot_tpgmm_overview(
    model,
    x_in,
    situations,
    input_dims: Sequence[int],
    output_dims: Sequence[int],
    demos=None,
    dims: Sequence[int] = (1, 2),
    frame_labels: Sequence[str] | None = None,
    **kw,
):
    """Fig. 4.4: demonstrations (top, when ``demos`` is given), reproductions (middle), importance (bottom).

    One column per situation.

    Parameters
    ----------
    model : TPGMM
        A fitted model.
    x_in : Tensor (T, Di) or list of them
        The regression input (e.g. time), shared by all situations or one per situation.
    situations : list of Frames
        One per axis, batch ``(T,)`` or ``()``; unobserved frames are not drawn and not used.
    input_dims : sequence of int
        The model's input dimensions.
    output_dims : sequence of int
        The model's output dimensions.
    demos : list of array-like (T, D) or None, default None
        One demonstration per situation, drawn in the top row.
    dims : (int, int), default (1, 2)
        Global dimensions drawn.
    frame_labels : sequence of str or None, default None
        One label per frame.
    **kw
        Passed on to :func:`plot_reproductions`.

    Returns
    -------
    fig : matplotlib.figure.Figure
    axes : numpy.ndarray (rows, n_situations) of matplotlib.axes.Axes
    """
    import matplotlib.pyplot as plt

    sits = _situations(situations)
    n = len(sits)
    rows = 3 if demos is not None else 2
    fig, axs = plt.subplots(rows, n, figsize=(3.2 * n, 2.8 * rows), squeeze=False)
    r = 0
    if demos is not None:

        labels = _frame_labels(model.n_frames, frame_labels)
        for s, ax in enumerate(axs[0]):
            plot_trajectories(ax, [demos[s]], dims=dims, color="0.3")
            _draw_situation_frames(ax, sits[s], dims, labels, kw.get("frame_scale", 0.1), kw.get("frames_every", 50))
            ax.set_title(f"demonstration {s + 1}", fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
        r = 1
    plot_reproductions(model, x_in, sits, input_dims, output_dims, dims=dims, axes=axs[r], frame_labels=frame_labels, **kw)
    plot_importance_timelines(model, x_in, sits, input_dims, output_dims, axes=axs[r + 1], frame_labels=frame_labels)
    fig.tight_layout()
    return fig, axs
