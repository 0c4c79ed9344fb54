"""Frame relevance and selection: which candidate frames a task needs (beyond the thesis: Ch. 4.3,
"other approaches should be developed to automatically discard redundant and irrelevant frames
from larger sets of candidate frames").

Two measures:

- **relevance** (:func:`frame_relevance`): the thesis's frame importance (4.7)-(4.9),
  ``F_{n,j} = |Sigma_{n,j}^{-1}| / sum_k |Sigma_{n,k}^{-1}|`` with ``Sigma_{n,j}`` the GMR-weighted
  conditional covariance of frame ``j``'s Gaussians at step ``n`` (4.8)-(4.9), averaged over the
  demonstrations' steps where frame ``j`` is observed, each step with its own frames:
  ``R_j = mean_{n in W_j} F_{n,j}``. It says how much of the reproduction frame ``j`` shapes; it
  is a share (it sums to about 1 over frames), not a test.
- **model selection** (:func:`select_frames`): the criterion of the model fitted with and
  without each candidate frame, on the same rows ``X`` in global coordinates, so the exact
  product likelihoods (3.1)-(3.4) of models with different frame sets are comparable:
  ``"bic"`` (``-2 N score + n_parameters log N``: a frame adds ``K (Dj + Dj (Dj+1)/2)`` parameters)
  or ``"heldout"`` (minus the mean log-likelihood of each demonstration under the model fitted
  on the others, averaged: leave-one-demonstration-out cross-validation). Lower is better.

:func:`select_frames` runs backward elimination from all frames: at each round, the candidate
whose removal lowers the criterion most is removed; it stops when no removal lowers it (or no
candidate is left). A frame that carries no information on the movement (a distractor, posed
at random) only adds parameters and is dropped; a frame the movement depends on loses
likelihood when removed and is kept.

Why BIC alone is not a test of relevance (measured on the sweeping task, docs/frames_beyond_the_thesis.md):
the product likelihood (3.1)-(3.4) multiplies every frame's Gaussian into one, as if the frames were
independent experts, while the TP-GMM EM fits each frame's Gaussians on its own (the M-step is not
the product's maximum likelihood). Two frames that carry the same information (dust 1 and dust 2,
whose areas lie on one line with the pan) are counted twice, the product is too narrow, and removing
one of them *raises* even the training likelihood. BIC then removes a frame the task needs.

The third rule, ``criterion="relevance"``, uses both measures: a frame may be removed only if it is
**irrelevant** by (4.7)-(4.9) **and** BIC does not get worse. With ``S`` the kept frames
(``|S|`` of them), ``R^S`` the relevance of the model fitted on ``S`` and ``rho = min_relevance``:

    I(S)  = { j in C ∩ S : R^S_j < rho / |S| }            (irrelevant candidates: below rho of the uniform share)
    j*    = argmin_{j in I(S)} BIC(S - {j})
    S    <- S - {j*}   if I(S) is non-empty and BIC(S - {j*}) <= BIC(S); else stop.

The relevance is recomputed from the model of the current ``S`` at every round. A frame above the
threshold is never removed, whatever BIC says (BIC only decides among the irrelevant ones); a frame
below it is kept when removing it makes BIC worse.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch
from torch import Tensor

from ..core import gaussian as G
from ..core.validation import check_lengths
from .frames import Frames

__all__ = ["FrameSelection", "frame_relevance", "select_frames", "CRITERIA"]

CRITERIA = ("bic", "heldout", "relevance")


@dataclass
class FrameSelection:
    """The result of :func:`select_frames`.

    Attributes
    ----------
    kept : list of int
        The frame indices kept (sorted).
    relevance : Tensor (P,)
        :func:`frame_relevance` of the model with every frame.
    criterion : dict
        The criterion of every frame subset evaluated, keyed by the sorted tuple of kept frames
        (lower is better).
    path : list of (int, float)
        The removals in order, ``(frame, criterion after removing it)``.
    name : {"bic", "heldout", "relevance"}
        The criterion (for ``"relevance"``, ``criterion`` holds BIC values).
    relevance_by_subset : dict
        For ``"relevance"``, the relevance (|S|,) of the model fitted on each kept set ``S`` of the
        path (keyed like ``criterion``), else empty.
    """

    kept: list
    relevance: Tensor
    criterion: dict = field(default_factory=dict)
    path: list = field(default_factory=list)
    name: str = "bic"
    relevance_by_subset: dict = field(default_factory=dict)


def frame_relevance(model, X: Tensor, frames: Frames, *, lengths: Sequence[int] | None = None,
                    input_dims: Sequence[int] = (0,), output_dims: Sequence[int] | None = None) -> Tensor:
    """Per-frame relevance over a whole task, ``R_j = mean_{n in W_j} F_{n,j}`` with the importance
    (4.7)-(4.9) (module docstring). A frame never observed gets 0.

    Parameters
    ----------
    model : TPGMM
        Fitted, square frames.
    X : Tensor (N, D)
        Demonstration rows (inputs ``X[:, input_dims]``, e.g. time).
    frames : Frames
        Per row (N,), per demonstration (M,) with ``lengths``, or fixed ().
    lengths : sequence of int, optional
    input_dims : sequence of int, default (0,)
    output_dims : sequence of int, optional
        Default: every other dimension.

    Returns
    -------
    Tensor (P,)

    Raises
    ------
    ValueError
        Naming ``frames`` (leading shape matches neither N nor lengths) or the dims.
    """
    D = model.n_features
    i, o = G.split_dims(input_dims, [d for d in range(D) if d not in G.as_index(input_dims, D, "input_dims")]
                        if output_dims is None else output_dims, D)
    N = X.shape[0]
    fb = frames.batch_shape
    if len(fb) == 0:
        fr = frames.expand(N)
    elif fb[0] == N:
        fr = frames
    elif lengths is not None and fb[0] == len(check_lengths(lengths, N)):
        fr = frames.repeat_interleave(check_lengths(lengths, N))
    else:
        raise ValueError(f"frames: leading shape {tuple(fb)} matches neither N={N} nor lengths")
    with torch.no_grad():
        F = model.frame_importance(X[:, i], fr, i, o)  # (N, P)
        m = fr.mask.to(F.dtype)
        return (F * m).sum(0) / m.sum(0).clamp_min(1)


def _default_fit(n_components: int):
    from .tpgmm import TPGMM

    def fit(X, frames, lengths):
        return TPGMM(n_components, frames.n_frames, X.shape[1], dtype=X.dtype).fit(X, frames, lengths=lengths)
    return fit


def _split(frames: Frames, lengths: list[int], N: int):
    """Per-demonstration views of frames given per row (N,) or per demonstration (M,)."""
    per_row = frames.batch_shape[0] == N
    starts = [0]
    for n in lengths:
        starts.append(starts[-1] + n)

    def take(demos: list[int]):
        rows = torch.cat([torch.arange(starts[m], starts[m + 1]) for m in demos])
        fr = frames[rows] if per_row else frames[torch.as_tensor(demos)]
        return rows, fr
    return take


def _bic(model, X: Tensor, frames: Frames, lengths, N: int) -> float:
    per_demo = bool(frames.batch_shape) and frames.batch_shape[0] != N
    with torch.no_grad():
        return float(model.bic(X, frames, lengths=lengths if per_demo else None))


def select_frames(
    X: Tensor,
    frames: Frames,
    candidates: Sequence[int] | None = None,
    *,
    lengths: Sequence[int] | None = None,
    n_components: int | None = None,
    fit_model: Callable | None = None,
    criterion: str = "bic",
    input_dims: Sequence[int] = (0,),
    output_dims: Sequence[int] | None = None,
    min_relevance: float = 0.1,
) -> FrameSelection:
    """Propose which candidate frames to keep (module docstring: backward elimination on BIC or
    held-out likelihood; beyond the thesis, Ch. 4.3).

    Cost: one fit per subset evaluated (``"heldout"``: one per demonstration per subset), at most
    ``|C| (|C| + 1) / 2 + 1`` subsets (``"relevance"``: only subsets without an irrelevant frame).

    Parameters
    ----------
    X : Tensor (N, D)
        Demonstration rows.
    frames : Frames
        Per row (N,) or per demonstration (M,) with ``lengths`` (P frames).
    candidates : sequence of int, optional
        The frames that may be dropped (default all; the others are always kept).
    lengths : sequence of int, optional
        Demonstration lengths (needed for ``"heldout"`` and frames per demonstration).
    n_components : int, optional
        K of the default models (``TPGMM(K, P, D).fit(X, frames, lengths=...)``).
    fit_model : callable, optional
        ``fit_model(X, frames, lengths) -> fitted model`` for any other estimator or settings.
    criterion : {"bic", "heldout", "relevance"}, default "bic"
        ``"relevance"`` (module docstring): a frame is removed only if its relevance is below
        ``min_relevance / |S|`` and BIC does not get worse.
    input_dims : sequence of int, default (0,)
    output_dims : sequence of int, optional
        For the relevance (default time in, the rest out).
    min_relevance : float, default 0.1
        ``rho`` in (0, 1], the fraction of the uniform share ``1/|S|`` below which a frame counts
        as irrelevant (``"relevance"`` only).

    Returns
    -------
    FrameSelection

    Raises
    ------
    ValueError
        Naming ``criterion``, ``frames``, ``candidates``, ``n_components`` (neither it nor
        ``fit_model``), ``lengths`` or ``min_relevance``.
    """
    if criterion not in CRITERIA:
        raise ValueError(f"criterion: expected one of {CRITERIA}, got {criterion!r}")
    if not (isinstance(min_relevance, (int, float)) and 0 < float(min_relevance) <= 1):
        raise ValueError(f"min_relevance: expected a number in (0, 1], got {min_relevance!r}")
    if not isinstance(frames, Frames):
        raise ValueError(f"frames: expected a torch_tpgmm.Frames, got {type(frames).__name__}")
    P, N = frames.n_frames, X.shape[0]
    candidates = list(range(P)) if candidates is None else [int(j) for j in candidates]
    if any(j < 0 or j >= P for j in candidates) or len(set(candidates)) != len(candidates):
        raise ValueError(f"candidates: expected distinct frame indices in range({P}), got {candidates}")
    if fit_model is None:
        if n_components is None:
            raise ValueError("n_components: give n_components or fit_model")
        fit_model = _default_fit(int(n_components))
    if frames.batch_shape and frames.batch_shape[0] not in (N,) and lengths is None:
        raise ValueError("lengths: frames per demonstration need lengths")
    if criterion == "heldout":
        if lengths is None:
            raise ValueError("lengths: criterion='heldout' needs the demonstration lengths")
        lengths = check_lengths(lengths, N)
        if len(lengths) < 2:
            raise ValueError("lengths: criterion='heldout' needs at least two demonstrations")
    elif lengths is not None:
        lengths = check_lengths(lengths, N)

    cache: dict[tuple, float] = {}
    models: dict[tuple, object] = {}  # "relevance": the fitted model of each subset evaluated

    def value(kept: tuple) -> float:
        if kept in cache:
            return cache[kept]
        if not kept:  # no frame left: nothing to fit
            cache[kept] = math.inf
            return math.inf
        sub = frames.select(list(kept))
        if not bool(sub.mask.any(-1).all()):
            cache[kept] = math.inf  # some rows would have no observed frame
            return math.inf
        if criterion in ("bic", "relevance"):
            model = fit_model(X, sub, lengths)
            v = _bic(model, X, sub, lengths, N)
            if criterion == "relevance":
                models[kept] = model
        else:
            take = _split(sub, lengths, N)
            M = len(lengths)
            scores = []
            for m in range(M):
                train = [k for k in range(M) if k != m]
                rows, fr = take(train)
                model = fit_model(X[rows], fr, [lengths[k] for k in train])
                rows_m, fr_m = take([m])
                fr_m = fr_m if fr_m.batch_shape[0] == rows_m.numel() else fr_m.repeat_interleave([lengths[m]])
                with torch.no_grad():
                    scores.append(float(model.score(X[rows_m], fr_m)))
            v = -sum(scores) / M
        cache[kept] = v
        return v

    full = tuple(range(P))
    model_full = fit_model(X, frames, lengths)
    if criterion in ("bic", "relevance"):
        cache[full] = _bic(model_full, X, frames, lengths, N)
    relevance = frame_relevance(model_full, X, frames, lengths=lengths, input_dims=input_dims,
                                output_dims=output_dims)
    if criterion == "relevance":
        return _select_relevant(frames, candidates, float(min_relevance), value, models, model_full, relevance,
                                cache, X, lengths, input_dims, output_dims)
    kept, current, path = list(full), value(full), []
    left = list(candidates)
    while left:
        trials = {j: value(tuple(k for k in kept if k != j)) for j in left}
        j_best = min(trials, key=trials.get)
        if not trials[j_best] < current:
            break
        kept.remove(j_best)
        left.remove(j_best)
        current = trials[j_best]
        path.append((j_best, current))
    return FrameSelection(sorted(kept), relevance, dict(cache), path, criterion)


def _select_relevant(frames, candidates, rho, value, models, model_full, relevance, cache, X, lengths,
                     input_dims, output_dims) -> FrameSelection:
    """Backward elimination among the irrelevant frames only (module docstring, ``"relevance"``)."""
    kept = list(range(frames.n_frames))
    models[tuple(kept)] = model_full
    by_subset = {tuple(kept): relevance}
    current, path, R = value(tuple(kept)), [], relevance
    while True:
        share = rho / len(kept)
        irrelevant = [j for j in candidates if j in kept and float(R[kept.index(j)]) < share]
        if not irrelevant:
            break
        trials = {j: value(tuple(k for k in kept if k != j)) for j in irrelevant}
        j_best = min(trials, key=trials.get)
        if not trials[j_best] <= current:
            break
        kept.remove(j_best)
        current = trials[j_best]
        path.append((j_best, current))
        R = frame_relevance(models[tuple(kept)], X, frames.select(kept), lengths=lengths, input_dims=input_dims,
                            output_dims=output_dims)
        by_subset[tuple(kept)] = R
    return FrameSelection(sorted(kept), relevance, dict(cache), path, "relevance", by_subset)
