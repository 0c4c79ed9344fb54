"""Which iterate EM returns (``keep``), against independent NumPy transcriptions of the thesis's
releases' EM (tests/reference/releases.py) on the releases' own data.

- The releases return their last iterate. From the release's start (its time-based k-bins), the
  thesis E-step's EM on the v1.1 release's moving-frames data (``Data2.mat``) and on the Ch. 4
  release's via-point data with hidden frames (``task_param_data.mat``) dips near convergence; with
  ``keep="last"`` the fit equals the release's after 19 iterations (measured max |diff|, relative,
  below 1e-12 on both), while a best-iterate rule returns an earlier iterate (Data2: iteration 16,
  3.5e-4 away in absolute terms; via-point data: iteration 5, 35 away): the default ``keep="best"``
  does too, because those dips are real (3.1e-6 and 1.3e-2, 90x and more above its margin).
- PbDlib's tensor E-step is exact EM; with ``reg`` added after each M-step its likelihood drifts
  down by ~1e-11 per iteration on Data02 after iteration 20 while the parameters still move. A
  best-iterate rule would return iteration 20 and differ from pbdlib-python's EM by 1.4e-6
  (relative) after 30 iterations; ``keep="best"`` trades no such rounding-level gain (margin
  ``sqrt(eps) max(1, |ll|)``, :func:`torch_tpgmm.mixtures.em.keep_margin`): it returns the last
  iterate and agrees to 4e-13.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from helpers import DATA_DIR, load_data02, load_data2, load_missing_frames
from reference import releases as R

pytestmark = pytest.mark.usefixtures("single_thread")
REG = 1e-8  # PbDlib's diagRegularizationFactor of its EM (EM_tensorGMM) and pbdlib-python's default reg


def _err(model, ref) -> float:
    """max |ours - reference| over priors, local means and covariances, relative to max(1, |ref|)."""
    ours = (model.weights, model.means, model.covariances)
    return max(float(np.abs(o.detach().numpy() - r).max()) / max(1.0, float(np.abs(r).max())) for o, r in zip(ours, ref))


def _fit_from(start, X, frames, n_iter, keep, e_step="thesis", lengths=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        tp = tg.TPGMM.from_parameters(*map(torch.from_numpy, start), e_step=e_step, init="none", max_iter=n_iter,
                                      tol=0.0, n_iter_no_change=10 * n_iter, reg_covar=REG, keep=keep)
        return tp.fit(torch.from_numpy(X), frames, lengths=lengths)


def _cases():
    X, A, b, L = (t.numpy() if torch.is_tensor(t) else t for t in load_data2(DATA_DIR))
    yield "Data2 (v1.1 release, moving frames)", X, A, b, None, L
    X, frames, L, _ = load_missing_frames(DATA_DIR)  # frames per demonstration: one set per datapoint here
    X, A, b = X.numpy(), np.repeat(frames.A.numpy(), L, 0), np.repeat(frames.b.numpy(), L, 0)
    mask = np.ones((len(X), 4), dtype=bool)
    T = L[0]
    mask[0:T, 2] = mask[T:2 * T, 2] = mask[3 * T:4 * T, 3] = False  # a via frame hidden in 2 demos, another in 1
    yield "task_param_data (Ch. 4 release, missing frames)", X, A, b, mask, L


@pytest.mark.parametrize("case", list(range(2)))
def test_thesis_e_step_last_iterate_equals_the_release(case):
    name, X, A, b, mask, L = list(_cases())[case]
    n_iter, K = 19, 3
    An = A if mask is None else np.where(mask[..., None, None], A, np.eye(3))
    bn = b if mask is None else np.where(mask[..., None], b, 0.0)
    Z = R.local_data(X, An, bn)
    if mask is not None:
        Z = np.where(mask[..., None], Z, 0.0)
    start = R.time_based_start(X, Z, K, REG, mask)
    ref, ref_h = R.em(X, An, bn, start, n_iter, REG, mask=mask)
    if mask is None:
        frames = tg.Frames(torch.from_numpy(A), torch.from_numpy(b))
    else:  # the hidden frames' poses are NaN: never read
        frames = tg.Frames(torch.from_numpy(np.where(mask[..., None, None], A, np.nan)),
                           torch.from_numpy(np.where(mask[..., None], b, np.nan)), torch.from_numpy(mask))
    last = _fit_from(start, X, frames, n_iter, "last")
    h = last.log_likelihood_history_.numpy()
    np.testing.assert_allclose(h[:n_iter], ref_h, rtol=0, atol=1e-12)  # the same E-steps
    assert _err(last, ref) < 1e-12, (name, _err(last, ref))
    # the thesis E-step dips here: the best iterate is earlier, by far more than the margin
    best_at = int(h.argmax())
    margin = math.sqrt(np.finfo(np.float64).eps) * max(1.0, abs(h[-1]))
    assert best_at < n_iter and h.max() - h[-1] > 10 * margin, (name, best_at, h.max() - h[-1])
    default = _fit_from(start, X, frames, n_iter, "best")
    ref_best, _ = R.em(X, An, bn, start, best_at, REG, mask=mask)
    assert _err(default, ref_best) < 1e-12, (name, _err(default, ref_best))
    assert _err(default, ref) > 1e-6  # what the release's users would have seen differ


def test_tensor_e_step_drift_is_not_traded_for_another_model():
    """Data02, K = 3, PbDlib's tensor E-step, 30 iterations from pbdlib-python's k-bins start."""
    X, A, b, L, _ = (t.numpy() if torch.is_tensor(t) else t for t in load_data02(DATA_DIR))
    Ap, bp = np.repeat(A, L, 0), np.repeat(b, L, 0)
    Z = R.local_data(X, Ap, bp)
    start = R.kbins_start(Z, L, 3, REG)
    n_iter = 30
    ref, ref_h = R.em(X, Ap, bp, start, n_iter, REG, e_step="tensor")
    frames = tg.Frames(torch.from_numpy(A), torch.from_numpy(b))
    for keep in ("last", "best"):
        tp = _fit_from(start, X, frames, n_iter, keep, e_step="tensor", lengths=L)
        h = tp.log_likelihood_history_.numpy()
        np.testing.assert_allclose(h[:n_iter], ref_h, rtol=0, atol=1e-12)
        assert _err(tp, ref) < 1e-12, (keep, _err(tp, ref))
    # the likelihood's maximum is iteration 20, above the last by 6.2e-11 (relative 2.5e-11): a
    # best-iterate rule would return a model 1.4e-6 (relative) away from pbdlib-python's
    best_at = int(h.argmax())
    assert best_at == 20 and 0 < h.max() - h[-1] < 1e-9
    ref_20, _ = R.em(X, Ap, bp, start, best_at, REG, e_step="tensor")
    assert _err(tp, ref_20) > 1e-7
