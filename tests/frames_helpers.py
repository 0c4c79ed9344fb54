"""Shared by the tests of the frames beyond the thesis (issue 23): how models are built and fitted.

Every test constructs and fits its models through these few functions, so a change of the
estimator API (hyperparameters moving into the constructors) is an edit here only. Also the
synthetic data the tests share (a distractor frame, the via-point task with an angle coordinate).
Not a test module.
"""
from __future__ import annotations

import functools
import warnings

import torch

import torch_tpgmm as tg
from torch_tpgmm.datasets.via_points import ANCHOR_TIMES, sample_via_point_situations, via_point_task
from torch_tpgmm.exceptions import ConvergenceWarning
from torch_tpgmm.mixtures.frames import Frames, rotation_2d

F64 = torch.float64


def make_tpgmm(n_components: int, n_frames: int, n_features: int, **options) -> tg.TPGMM:
    """An unfitted TP-GMM (hyperparameters that the constructor takes)."""
    return tg.TPGMM(n_components, n_frames, n_features, dtype=F64, **options)


def fit_tpgmm(X, frames, lengths, n_components: int, **fit_options) -> tg.TPGMM:
    """A TP-GMM fitted by the thesis's EM (``fit_options``: EM settings)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return make_tpgmm(n_components, frames.n_frames, X.shape[1]).fit(X, frames, lengths=lengths, **fit_options)


def fit_pattern_tpgmm(X, frames, lengths, n_components: int, pattern_prior: float = 1.0, unseen: str = "superset",
                      **fit_options) -> tg.PatternTPGMM:
    """A pattern-gated TP-GMM (:mod:`torch_tpgmm.mixtures.observation_patterns`) fitted by its EM."""
    model = tg.PatternTPGMM(n_components, frames.n_frames, X.shape[1], pattern_prior=pattern_prior, unseen=unseen,
                            dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return model.fit(X, frames, lengths=lengths, **fit_options)


def tpgmm_fitter(n_components: int, **fit_options):
    """``fit_model(X, frames, lengths) -> fitted TPGMM`` for :func:`~torch_tpgmm.mixtures.select_frames`."""
    def fit(X, frames, lengths):
        return fit_tpgmm(X, frames, lengths, n_components, **fit_options)
    return fit


@functools.lru_cache(maxsize=None)
def via_point_model(n_demos: int = 8, n_components: int = 6, seed: int = 0, hidden: tuple = ()):
    """The via-point task (frames robot, via, goal) and a TP-GMM fitted on it (cached: tests only read it).

    hidden: demonstrations in which the via frame is not seen.
    """
    task = via_point_task(n_demos, 100, missing={1: list(hidden)} if hidden else {}, seed=seed)
    return task, fit_tpgmm(task.X, task.frames, task.lengths, n_components)


def distractor_frames(n_demos: int, n_steps: int, seed: int = 100) -> Frames:
    """A frame per demonstration posed at random in the workspace (uncorrelated with the movement),
    given per datapoint: (n_demos n_steps, 1)."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(n_demos, 2, generator=g, dtype=F64) * torch.tensor([1.2, 0.8], dtype=F64) \
        - torch.tensor([0.1, 0.4], dtype=F64)
    ang = (torch.rand(n_demos, generator=g, dtype=F64) * 2 - 1) * 3.1
    return Frames.from_poses(pos[:, None], ang[:, None]).repeat_interleave([n_steps] * n_demos)


def heading_task(n_demos: int, n_steps: int = 100, seed: int = 0, noise: float = 0.005):
    """The via-point movement with a heading coordinate, rows ``[t, x1, x2, alpha]``, and frames of
    the thesis's sweeping form (4.2.1): ``A = blockdiag(1, R(theta), 1)``, ``b = (0, p, theta)``.

    ``alpha(t)`` blends the frames' angles with the movement's weights (it is the frame's angle
    where the movement is anchored in it). Returns X (M T, 4), frames (M T, 3), lengths, situations.
    """
    g = torch.Generator().manual_seed(seed)
    sit = sample_via_point_situations(n_demos, g, dtype=F64)
    t = torch.linspace(0, 1, n_steps, dtype=F64)
    pos = torch.stack([torch.zeros(n_demos, 2, dtype=F64), sit["via_pos"], sit["goal_pos"]], 1)
    ang = torch.stack([torch.zeros(n_demos, dtype=F64), sit["via_angle"], sit["goal_angle"]], 1)
    tk = torch.tensor(ANCHOR_TIMES, dtype=F64)
    local = torch.stack([0.8 * (t[:, None] - tk), torch.zeros(n_steps, 3, dtype=F64)], -1)
    glob = (rotation_2d(ang)[:, None] @ local[None, ..., None]).squeeze(-1) + pos[:, None]
    w = torch.softmax(-0.5 * ((t[:, None] - tk) / 0.12) ** 2, -1)
    x = (w[None, ..., None] * glob).sum(-2)
    alpha = (w[None] * ang[:, None]).sum(-1, keepdim=True)
    X = torch.cat([t.view(1, -1, 1).expand(n_demos, -1, 1), x, alpha], -1)
    X[..., 1:] += noise * torch.randn(X[..., 1:].shape, generator=g, dtype=F64)
    fr = Frames.from_poses(pos[:, None].expand(n_demos, n_steps, 3, 2), ang[:, None].expand(n_demos, n_steps, 3),
                           trailing=ang[:, None].expand(n_demos, n_steps, 3))
    N = n_demos * n_steps
    frames = Frames(fr.A.reshape(N, 3, 4, 4), fr.b.reshape(N, 3, 4))
    return X.reshape(N, 4), frames, [n_steps] * n_demos, sit
