"""Frame relevance and selection (issue 23, item 5): :func:`select_frames`, :func:`frame_relevance`.

A distractor frame (posed at random, uncorrelated with the movement) added to the via-point
task's frames is dropped; the task's three frames are kept, by BIC and by held-out likelihood.
The relevance rule (``criterion="relevance"``) drops a distractor added to the sweeping task's four
frames and keeps the four, where BIC alone also drops dust 1.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_tpgmm.datasets.via_points import via_point_task
from torch_tpgmm.mixtures.frame_selection import frame_relevance, select_frames
from torch_tpgmm.mixtures.frames import Frames

from helpers import distractor_frames, fit_tpgmm_quiet, planned_sweeping_demonstrations, tpgmm_fitter

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def with_distractor():
    task = via_point_task(6, 100, missing={}, random_state=1)
    frames = Frames.cat([task.frames, distractor_frames(6, 100, seed=101)], dim="frames")
    return task, frames


def test_distractor_is_dropped_and_the_task_frames_kept(with_distractor):
    task, frames = with_distractor
    sel = select_frames(task.X, frames, lengths=task.lengths, fit_model=tpgmm_fitter(6))
    assert sel.kept == [0, 1, 2]
    assert sel.path[0][0] == 3
    assert sel.criterion[(0, 1, 2)] < sel.criterion[(0, 1, 2, 3)]
    for j in range(3):  # removing a task frame makes the criterion worse
        assert sel.criterion[tuple(k for k in (0, 1, 2) if k != j)] > sel.criterion[(0, 1, 2)]
    assert float(sel.relevance[3]) < 0.01 and bool((sel.relevance[:3] > 0.1).all())


def test_heldout_criterion_drops_it_too(with_distractor):
    task, frames = with_distractor
    sel = select_frames(task.X, frames, candidates=[3], lengths=task.lengths, fit_model=tpgmm_fitter(6, max_iter=100),
                        criterion="heldout")
    assert sel.kept == [0, 1, 2] and sel.name == "heldout"


def test_relevance_is_the_mean_importance(with_distractor):
    task, frames = with_distractor
    tp = fit_tpgmm_quiet(task.X, task.frames, 6, lengths=task.lengths)
    rel = frame_relevance(tp, task.X, task.frames)
    with torch.no_grad():
        F = tp.frame_importance(task.X[:, :1], task.frames, [0], [1, 2])
    torch.testing.assert_close(rel, F.mean(0))
    torch.testing.assert_close(rel.sum(), torch.ones((), dtype=rel.dtype))


def test_bad_arguments(with_distractor):
    task, frames = with_distractor
    with pytest.raises(ValueError, match="criterion"):
        select_frames(task.X, frames, lengths=task.lengths, n_components=6, criterion="aic")
    with pytest.raises(ValueError, match="n_components"):
        select_frames(task.X, frames, lengths=task.lengths)
    with pytest.raises(ValueError, match="candidates"):
        select_frames(task.X, frames, candidates=[9], lengths=task.lengths, n_components=6)
    for bad in (0.0, 1.5, -0.1, "0.1"):
        with pytest.raises(ValueError, match="min_relevance"):
            select_frames(task.X, frames, lengths=task.lengths, n_components=6, criterion="relevance",
                          min_relevance=bad)


def test_relevance_rule_drops_the_distractor_and_keeps_the_via_point_frames(with_distractor):
    """Synthetic: the distractor (relevance far below rho / P) is dropped, BIC improving; each of the three
    task frames, which shape the movement, is kept. With rho = 1 every frame below the uniform share is a
    candidate, so the task frames below 1/P are tried too, and BIC keeps them (removing one raises it)."""
    task, frames = with_distractor
    sel = select_frames(task.X, frames, lengths=task.lengths, fit_model=tpgmm_fitter(6), criterion="relevance")
    assert sel.name == "relevance" and sel.kept == [0, 1, 2] and [j for j, _ in sel.path] == [3]
    assert sel.criterion[(0, 1, 2)] <= sel.criterion[(0, 1, 2, 3)]
    R = sel.relevance_by_subset[(0, 1, 2, 3)]
    assert float(R[3]) < 0.1 / 4 and bool((R[:3] >= 0.1 / 4).all())
    torch.testing.assert_close(sel.relevance_by_subset[(0, 1, 2, 3)], sel.relevance)

    wide = select_frames(task.X, frames, lengths=task.lengths, fit_model=tpgmm_fitter(6), criterion="relevance",
                         min_relevance=1.0)
    R3 = wide.relevance_by_subset[(0, 1, 2)]
    tried = [j for j in range(3) if float(R3[j]) < 1 / 3]
    assert tried, "some task frame is below the uniform share (else this case tests nothing)"
    assert wide.kept == [0, 1, 2]
    for j in tried:
        assert wide.criterion[tuple(k for k in (0, 1, 2) if k != j)] > wide.criterion[(0, 1, 2)]


def test_relevance_rule_keeps_the_sweeping_frames_and_drops_a_distractor():
    """The sweeping teacher's planned movements (25 Hz, 6 situations, 2 with one dust area absent) plus a
    random fixed pose per demonstration (K = 6): the distractor is removed and the four task frames kept
    (robot, pan, dust 1, dust 2); BIC alone removes dust 1 too on these data (tests/test_sweeping_beyond.py)."""
    from torch_tpgmm.experiments.sweeping_beyond import distractor_frames

    X, lengths, fr, _ = planned_sweeping_demonstrations()
    fr = distractor_frames(fr, np.random.default_rng(2))
    sel = select_frames(X, fr, lengths=lengths, n_components=6, criterion="relevance")
    assert sel.kept == [0, 1, 2, 3] and [j for j, _ in sel.path] == [4]
    R = sel.relevance_by_subset[(0, 1, 2, 3, 4)]
    assert float(R[4]) < 0.1 / 5 <= float(R[:4].min())
    assert bool((sel.relevance_by_subset[(0, 1, 2, 3)] >= 0.1 / 4).all())


def test_the_last_frame_is_never_removed(with_distractor):
    """Backward elimination stops at one frame: the empty frame set has no model (criterion inf), so
    removing the last frame is never proposed (it raised before, once the others were gone)."""
    task, _ = with_distractor
    one = task.frames.select([0])
    sel = select_frames(task.X, one, lengths=task.lengths, fit_model=tpgmm_fitter(3, max_iter=20))
    assert sel.kept == [0] and sel.criterion[()] == float("inf") and sel.path == []
