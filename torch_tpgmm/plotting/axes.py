"""Plotting helpers (matplotlib is optional: imported inside each function).

Every function draws on a given ``matplotlib.axes.Axes``, accepts torch tensors (detached
and moved to CPU here) or numpy arrays, updates the axes' data limits and returns the
artists it created. Nothing here chooses a backend or writes files; use
``fig.savefig(out_dir / "name.png")`` with a user-given folder (and ``MPLBACKEND=Agg``
on machines without a display).

- :func:`plot_gmm_ellipses` — covariance ellipses of Gaussians in a 2-D projection.
- :func:`plot_gmr` — a GMR mean with its confidence tube, against time (one output dim)
  or in a 2-D plane (a pair of output dims, tube = union of ellipses).
- :func:`plot_trajectories` — demonstrations in a 2-D projection.
- :func:`plot_frames` — coordinate frames ``x = A z + b`` as arrows (position part).
- :func:`plot_frame_importance` — per-frame importance over time (4.7)-(4.9).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np


__all__ = [
    "plot_gmm_ellipses",
    "plot_gmr",
    "plot_trajectories",
    "plot_frames",
    "plot_frame_importance",
    "ellipse_parameters",
]


def _np(x) -> np.ndarray:
    """Tensor or array-like -> float64 numpy array (detached, on CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _dims2(dims, name: str = "dims") -> tuple[int, int]:
    dims = tuple(int(d) for d in dims)
    if len(dims) != 2 or dims[0] == dims[1]:
        raise ValueError(f"{name}: expected two different dimensions, got {dims}")
    return dims


def ellipse_parameters(covariance2: np.ndarray, n_std: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Width, height and angle of the ``n_std`` ellipses of 2x2 covariances.

    The axes are ``2 n_std sqrt(eigenvalue)`` along the eigenvectors.

    Parameters
    ----------
    covariance2 : numpy.ndarray (..., 2, 2)
        Covariances (symmetrised first; negative eigenvalues clipped to 0).
    n_std : float
        Number of standard deviations.

    Returns
    -------
    width : numpy.ndarray (...)
    height : numpy.ndarray (...)
    angle : numpy.ndarray (...)
        In degrees, of the major axis.
    """
    S = 0.5 * (covariance2 + np.swapaxes(covariance2, -1, -2))
    vals, vecs = np.linalg.eigh(S)  # ascending
    vals = np.clip(vals, 0.0, None)
    width = 2.0 * n_std * np.sqrt(vals[..., 1])
    height = 2.0 * n_std * np.sqrt(vals[..., 0])
    angle = np.degrees(np.arctan2(vecs[..., 1, 1], vecs[..., 0, 1]))
    return width, height, angle


def plot_gmm_ellipses(
    ax,
    means,
    covariances,
    dims: Sequence[int] = (0, 1),
    n_std: float | Sequence[float] = 2.0,
    color=None,
    alpha: float = 0.3,
    edgecolor=None,
    weights=None,
    show_means: bool = True,
    label: str | None = None,
    zorder: float = 2,
):
    """Covariance ellipses of Gaussians projected on ``dims``.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axis drawn on.
    means : array-like (..., K, D)
        Means (leading dimensions flattened).
    covariances : array-like (..., K, D, D)
        Covariances.
    dims : (int, int), default (0, 1)
        The two dimensions drawn.
    n_std : float or sequence of float, default 2.0
        One value, or several for nested ellipses (e.g. ``(1, 2)``).
    color : color or None, default None
        Face colour (default ``C0``).
    alpha : float, default 0.3
        Largest opacity.
    edgecolor : color or None, default None
        Edge colour (default the face colour).
    weights : array-like (..., K) or None, default None
        Scales each ellipse's opacity by ``w / max w``.
    show_means : bool, default True
        Mark the means.
    label : str or None, default None
        Legend label (first ellipse).
    zorder : float, default 2
        Drawing order.

    Returns
    -------
    list of matplotlib.patches.Ellipse
        The patches.

    Raises
    ------
    ValueError
        If ``dims`` is out of range or the shapes do not match.
    """
    from matplotlib.patches import Ellipse

    i, j = _dims2(dims)
    mu = _np(means)
    cov = _np(covariances)
    D = mu.shape[-1]
    if max(i, j) >= D:
        raise ValueError(f"dims: {dims} out of range for D={D}")
    if cov.shape[-2:] != (D, D) or cov.shape[:-2] != mu.shape[:-1]:
        raise ValueError(f"covariances: expected shape {mu.shape + (D,)}, got {cov.shape}")
    mu2 = mu[..., [i, j]].reshape(-1, 2)
    cov2 = cov[..., [i, j], :][..., :, [i, j]].reshape(-1, 2, 2)
    if weights is not None:
        w = _np(weights).reshape(-1)
        if w.shape[0] != mu2.shape[0]:
            raise ValueError(f"weights: expected {mu2.shape[0]} values, got {w.shape[0]}")
        rel = w / max(w.max(), np.finfo(float).tiny)
    else:
        rel = np.ones(mu2.shape[0])
    color = color if color is not None else "C0"
    levels = [n_std] if np.isscalar(n_std) else list(n_std)
    patches = []
    for level in levels:
        width, height, angle = ellipse_parameters(cov2, float(level))
        for k in range(mu2.shape[0]):
            e = Ellipse(
                xy=mu2[k], width=width[k], height=height[k], angle=angle[k],
                facecolor=color, edgecolor=edgecolor if edgecolor is not None else color,
                alpha=float(alpha * (0.25 + 0.75 * rel[k])), lw=1.0, zorder=zorder,
                label=label if (k == 0 and level == levels[0]) else None,
            )
            ax.add_patch(e)
            patches.append(e)
    if show_means:
        ax.plot(mu2[:, 0], mu2[:, 1], ".", color=color, ms=4, zorder=zorder + 0.1)
    ax.autoscale_view()
    return patches


def plot_gmr(
    ax,
    t,
    mean,
    covariance,
    dim: int | Sequence[int] = 0,
    color=None,
    n_std: float = 2.0,
    alpha: float = 0.25,
    label: str | None = None,
    every: int = 1,
):
    """GMR output with a confidence tube.

    With ``dim`` an int: ``mean[:, dim]`` against ``t`` with the band
    ``mean +- n_std sqrt(covariance[:, dim, dim])``. With ``dim`` a pair ``(i, j)``: the path
    ``(mean[:, i], mean[:, j])`` in the plane with the ``n_std`` covariance ellipse of every
    ``every``-th step (``t`` is not used and may be None).

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axis drawn on.
    t : array-like (T,) or (T, 1), or None
        Abscissa for ``dim`` an int.
    mean : array-like (T, Do)
        Regressed means (e.g. from ``GMM.regress``).
    covariance : array-like (T, Do, Do)
        Regressed covariances.
    dim : int or (int, int), default 0
        The output dimension(s) drawn.
    color : color or None, default None
        Colour (default ``C1``).
    n_std : float, default 2.0
        Width of the band / ellipses in standard deviations.
    alpha : float, default 0.25
        Opacity of the band / ellipses.
    label : str or None, default None
        Legend label of the line.
    every : int, default 1
        Draw the ellipse of every ``every``-th step (pair ``dim``).

    Returns
    -------
    list
        The artists (line, band or ellipses).

    Raises
    ------
    ValueError
        If the shapes do not match or ``dim`` is out of range.
    """
    mu = _np(mean)
    cov = _np(covariance)
    if mu.ndim != 2 or cov.shape != mu.shape + (mu.shape[-1],):
        raise ValueError(f"covariance: expected shape {mu.shape + (mu.shape[-1],)} for mean {mu.shape}, got {cov.shape}")
    color = color if color is not None else "C1"
    if np.isscalar(dim) or np.ndim(dim) == 0:
        d = int(dim)
        if not 0 <= d < mu.shape[-1]:
            raise ValueError(f"dim: {d} out of range for {mu.shape[-1]} outputs")
        tt = _np(t).reshape(-1)
        if tt.shape[0] != mu.shape[0]:
            raise ValueError(f"t: expected {mu.shape[0]} values, got {tt.shape[0]}")
        sd = n_std * np.sqrt(np.clip(cov[:, d, d], 0.0, None))
        band = ax.fill_between(tt, mu[:, d] - sd, mu[:, d] + sd, color=color, alpha=alpha, lw=0)
        (line,) = ax.plot(tt, mu[:, d], color=color, lw=2, label=label)
        return [line, band]
    i, j = _dims2(dim, "dim")
    if max(i, j) >= mu.shape[-1]:
        raise ValueError(f"dim: {dim} out of range for {mu.shape[-1]} outputs")
    sel = slice(None, None, max(1, int(every)))
    patches = plot_gmm_ellipses(
        ax, mu[sel], cov[sel], dims=(i, j), n_std=n_std, color=color, alpha=alpha,
        edgecolor="none", show_means=False, zorder=1,
    )
    (line,) = ax.plot(mu[:, i], mu[:, j], color=color, lw=2, label=label, zorder=3)
    return [line, *patches]


def _split_demos(demos, lengths):
    if isinstance(demos, (list, tuple)):
        return [_np(d) for d in demos]
    arr = _np(demos)
    if arr.ndim == 3:
        return list(arr)
    if arr.ndim == 2:
        if lengths is None:
            return [arr]
        lengths = [int(v) for v in lengths]
        if sum(lengths) != arr.shape[0]:
            raise ValueError(f"lengths: sum {sum(lengths)} != number of rows {arr.shape[0]}")
        return np.split(arr, np.cumsum(lengths)[:-1])
    raise ValueError(f"demos: expected a list of (T, D) arrays, (M, T, D) or (N, D), got shape {arr.shape}")


def plot_trajectories(
    ax,
    demos,
    dims: Sequence[int] = (0, 1),
    color=None,
    alpha: float = 0.6,
    *,
    lengths: Sequence[int] | None = None,
    mark_start: bool = True,
    label: str | None = None,
    **line_kw,
):
    """Demonstrations projected on ``dims``, each start marked with a dot.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axis drawn on.
    demos : list of array-like (T_m, D), array-like (M, T, D) or (N, D)
        The demonstrations; stacked rows need ``lengths``.
    dims : (int, int), default (0, 1)
        The two dimensions drawn.
    color : color or None, default None
        Line colour (default grey).
    alpha : float, default 0.6
        Opacity.
    lengths : sequence of int or None, default None
        Samples per demonstration, for stacked rows.
    mark_start : bool, default True
        Mark each start.
    label : str or None, default None
        Legend label (first line).
    **line_kw
        Passed on to ``ax.plot``.

    Returns
    -------
    list of matplotlib.lines.Line2D
        The lines.

    Raises
    ------
    ValueError
        If a demonstration's shape does not fit ``dims``.
    """
    i, j = _dims2(dims)
    color = color if color is not None else "0.4"
    lines = []
    for m, d in enumerate(_split_demos(demos, lengths)):
        if d.ndim != 2 or max(i, j) >= d.shape[1]:
            raise ValueError(f"demos: demo {m} has shape {d.shape}, dims {dims} out of range")
        (ln,) = ax.plot(d[:, i], d[:, j], color=color, alpha=alpha, lw=1.0,
                        label=label if m == 0 else None, **line_kw)
        lines.append(ln)
        if mark_start and len(d):
            ax.plot(d[0, i], d[0, j], "o", color=color, alpha=alpha, ms=3)
    return lines


def _frames_arrays(frames):
    """(A (F, D, Dj), b (F, D), mask (F,)) from tg.Frames, an (A, b[, mask]) tuple or a dict."""
    if isinstance(frames, dict):
        A, b, mask = frames["A"], frames["b"], frames.get("mask")
    elif isinstance(frames, (tuple, list)):
        if len(frames) not in (2, 3):
            raise ValueError("frames: expected tg.Frames or a tuple (A, b[, mask])")
        A, b = frames[0], frames[1]
        mask = frames[2] if len(frames) == 3 else None
    elif hasattr(frames, "A") and hasattr(frames, "b"):
        A, b, mask = frames.A, frames.b, getattr(frames, "mask", None)
    else:
        raise ValueError(f"frames: expected tg.Frames or a tuple (A, b[, mask]), got {type(frames).__name__}")
    A, b = _np(A), _np(b)
    if A.ndim < 2 or b.shape != A.shape[:-1]:
        raise ValueError(f"frames: A (..., D, Dj) and b (..., D) do not match: {A.shape} vs {b.shape}")
    if A.ndim == 2:
        A, b = A[None], b[None]
    D, Dj = A.shape[-2:]
    mask = np.ones(A.shape[:-2], dtype=bool) if mask is None else np.broadcast_to(_np(mask).astype(bool), A.shape[:-2])
    return A.reshape(-1, D, Dj), b.reshape(-1, D), mask.reshape(-1)


def plot_frames(
    ax,
    frames,
    scale: float = 1.0,
    dims: Sequence[int] = (0, 1),
    local_dims: Sequence[int] | None = None,
    colors: Sequence = ("tab:red", "tab:green"),
    labels: Sequence[str] | None = None,
    width: float | None = None,
    alpha: float = 1.0,
):
    """Coordinate frames ``x = A z + b`` drawn as two arrows from the origin ``b``.

    Arrows have length ``scale |A e_k|`` (scaled frames look scaled); unobserved frames (mask
    False) are skipped.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axis drawn on.
    frames : Frames or tuple
        ``tg.Frames`` (leading dimensions flattened) or ``(A (..., D, Dj), b (..., D)[, mask])``.
    scale : float, default 1.0
        Arrow length per unit of ``A``'s columns.
    dims : (int, int), default (0, 1)
        The global position dimensions drawn (e.g. ``(1, 2)`` when dimension 0 is time).
    local_dims : (int, int) or None, default None
        The local dimensions whose images ``A[dims, local_dims[k]]`` are the arrows (default
        ``dims``: right for block-diagonal ``A``).
    colors : (color, color), default ("tab:red", "tab:green")
        Colours of the two arrows.
    labels : sequence of str or None, default None
        One per frame (after flattening), or one per frame of the last axis ``P``.
    width : float or None, default None
        Arrow width (default ``0.04 scale``).
    alpha : float, default 1.0
        Opacity.

    Returns
    -------
    list of matplotlib.patches.FancyArrow
        The arrow patches.

    Raises
    ------
    ValueError
        If ``dims`` or ``local_dims`` are out of range.
    """
    i, j = _dims2(dims)
    A, b, mask = _frames_arrays(frames)
    D, Dj = A.shape[-2:]
    li, lj = _dims2(local_dims if local_dims is not None else dims, "local_dims")
    if max(i, j) >= D or max(li, lj) >= Dj:
        raise ValueError(f"dims/local_dims: {dims}/{local_dims} out of range for A of shape (D={D}, Dj={Dj})")
    if width is None:
        width = 0.04 * scale
    arrows = []
    n_labels = 0 if labels is None else len(labels)
    for f in range(A.shape[0]):
        if not mask[f]:
            continue
        o = b[f, [i, j]]
        if not np.all(np.isfinite(o)):
            continue
        for axis, c in zip((li, lj), colors):
            v = scale * A[f, [i, j], axis]
            if not np.all(np.isfinite(v)):
                continue
            arr = ax.arrow(o[0], o[1], v[0], v[1], width=width, head_width=3 * width, head_length=3 * width,
                           length_includes_head=True, color=c, alpha=alpha, zorder=4)
            arrows.append(arr)
        if n_labels:
            ax.annotate(str(labels[f % n_labels]), o, xytext=(4, -10), textcoords="offset points", fontsize=8)
        ax.plot(o[0], o[1], "k.", ms=3, zorder=5)
    ax.autoscale_view()
    return arrows


def plot_frame_importance(
    ax,
    t,
    importance,
    labels: Sequence[str] | None = None,
    stacked: bool = False,
    colors: Sequence | None = None,
):
    """Per-frame importance over time (4.7)-(4.9): one line per frame (or a stack plot), with a legend.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axis drawn on.
    t : array-like (T,)
        Abscissa (e.g. time, s).
    importance : array-like (T, P)
        Importance of each frame at each step.
    labels : sequence of str or None, default None
        One per frame (default ``frame 1 .. P``).
    stacked : bool, default False
        Draw a stack plot instead of lines.
    colors : sequence or None, default None
        One matplotlib colour per frame.

    Returns
    -------
    list
        The matplotlib artists.

    Raises
    ------
    ValueError
        If ``importance`` is not ``(T, P)`` or ``labels`` has the wrong length.
    """
    tt = _np(t).reshape(-1)
    imp = _np(importance)
    if imp.ndim != 2 or imp.shape[0] != tt.shape[0]:
        raise ValueError(f"importance: expected shape ({tt.shape[0]}, P), got {imp.shape}")
    P = imp.shape[1]
    labels = list(labels) if labels is not None else [f"frame {p + 1}" for p in range(P)]
    if len(labels) != P:
        raise ValueError(f"labels: expected {P} labels, got {len(labels)}")
    colors = list(colors) if colors is not None else [f"C{p % 10}" for p in range(P)]
    if stacked:
        artists = ax.stackplot(tt, imp.T, labels=labels, colors=colors, alpha=0.8)
    else:
        artists = [ax.plot(tt, imp[:, p], color=colors[p], lw=2, label=labels[p])[0] for p in range(P)]
    top = float(np.nanmax(imp.sum(1) if stacked else imp)) if imp.size else 1.0
    ax.set_ylim(min(0.0, float(np.nanmin(imp))), max(top, 1e-12) * 1.05)
    ax.set_xlim(tt.min(), tt.max()) if tt.size > 1 else None
    ax.set_xlabel("t")
    ax.set_ylabel("importance")
    ax.legend(loc="best", fontsize=8)
    return artists
