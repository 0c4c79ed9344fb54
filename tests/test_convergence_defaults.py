"""The EM defaults converge on ordinary demonstration data: no ConvergenceWarning.

Every case below is a call site that warned with the former default ``max_iter=100``
(DMP: 200) on the test suite's own data, although EM converged a few iterations later
(measured 104-215 iterations at ``tol=1e-6``, see ``torch_tpgmm.mixtures.em.MAX_ITER``): the
baselines' inner fits (MultiStreamGMR's per-frame GMMs, batched and one by one,
GPRTrajectoryDatabase's per-demonstration GMMs), a plain GMM, StyleHMM, DMP's GMR2
forcing and the README's "your own demonstrations" TP-GMM (``test_readme``).
Each fit runs with ConvergenceWarning turned into an error, and ``converged_`` is checked.
"""
from __future__ import annotations

import warnings
from contextlib import contextmanager

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.mixtures.em import MAX_ITER
from torch_tpgmm.baselines import GPRTrajectoryDatabase, HMM, MultiStreamGMR, StyleHMM

from helpers import demo_curve, frames_or_namespace, two_frame_demos

pytestmark = pytest.mark.usefixtures("single_thread")


@contextmanager
def no_convergence_warning():
    """A ConvergenceWarning inside is an error (whatever the filters outside)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", tg.ConvergenceWarning)
        yield


def _all_converged(model) -> bool:
    c = model.converged_
    return bool(c.all()) if torch.is_tensor(c) else bool(c)


def test_default_max_iter_is_shared():
    # one default for every EM fit; the tests below show it is enough, this that it is used
    import inspect

    fits = [tg.GMM.fit, tg.TPGMM.fit, tg.WrappedGMM.fit, HMM.fit, StyleHMM.fit, MultiStreamGMR.fit,
            GPRTrajectoryDatabase.fit, tg.baselines.PGMM.fit, tg.baselines.ParametricHMM.fit, tg.DMP.fit]
    for f in fits:
        f = inspect.unwrap(f)
        assert inspect.signature(f).parameters["max_iter"].default == MAX_ITER, f.__qualname__
    assert MAX_ITER >= 300


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_multistream_gmr_one_frame_and_plain_gmm(dtype):
    X, frames, lengths, t = two_frame_demos(dtype)
    eye, zero = torch.eye(3, dtype=dtype)[None], torch.zeros(1, 3, dtype=dtype)
    with no_convergence_warning():
        ms = MultiStreamGMR(4, 1, 3).fit(X, frames_or_namespace(eye, zero), lengths=lengths)
        g = tg.GMM(4, 3, dtype=dtype).fit(X, lengths=lengths)  # float32: 112 iterations
    assert _all_converged(ms.gmms[0]) and _all_converged(g)


def test_multistream_gmr_batched_frames():
    X, frames, lengths, t = two_frame_demos(M=5, T=60)
    with no_convergence_warning():
        ms = MultiStreamGMR(5, 2, 3).fit(X, frames, lengths=lengths)  # frame 2: 123 iterations
    assert _all_converged(ms.gmms[0])
    assert int(ms.gmms[0].n_iter_.max()) > 100  # the case the former default cut short


def test_multistream_gmr_frames_one_by_one():
    X, frames, lengths, t = two_frame_demos(M=5, T=60)
    with no_convergence_warning():
        ms = MultiStreamGMR([3, 4], 2, 3).fit(X, frames, lengths=lengths)
    assert all(_all_converged(g) for g in ms.gmms)


def test_multistream_hmm_gets_the_shared_em_options():
    X, frames, lengths, t = two_frame_demos(M=4, T=30)
    with no_convergence_warning():
        ms = MultiStreamGMR(3, 2, 3, temporal=True).fit(X, frames, lengths=lengths, n_iter_no_change=5, n_init=1)
    assert all(_all_converged(h) for h in ms.gmms)
    # forwarded: with max_iter=3 every inner HMM stops there and says so
    with pytest.warns(tg.ConvergenceWarning, match="HMM.fit: EM reached max_iter=3"):
        MultiStreamGMR(3, 2, 3, temporal=True).fit(X, frames, lengths=lengths, max_iter=3, tol=0.0)
    before = [p.clone() for p in ms.state_dict().values() if torch.is_tensor(p)]
    with pytest.raises(ValueError, match="covariance_type: not an option of the temporal"):
        ms.fit(X, frames, lengths=lengths, covariance_type="diag")
    after = [p for p in ms.state_dict().values() if torch.is_tensor(p)]
    assert all(torch.equal(a, b) for a, b in zip(before, after))  # a refused fit changes nothing


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gpr_trajectory_database(dtype):
    X, frames, lengths, t = two_frame_demos(dtype, M=5, T=50)
    with no_convergence_warning():
        GPRTrajectoryDatabase(4, 2, 3, noise_std=1e-5, optimize_noise=False).fit(X, frames, lengths=lengths)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_style_hmm(dtype):
    X, fr, lengths, t = two_frame_demos(dtype=dtype, M=4, T=30)
    with no_convergence_warning():
        m = StyleHMM(3, 2, 3).fit(X, fr, lengths=lengths)  # float32: 120 iterations
    assert _all_converged(m)


def test_dmp_gmr_forcing():
    y, dt = demo_curve(200, 2)
    for forcing in ("gmr1", "gmr2"):
        for n_basis in (3, 12):
            with no_convergence_warning():
                tg.DMP(2, n_basis, forcing=forcing).fit(y, dt)  # gmr2, 3 basis functions: 215 iterations
