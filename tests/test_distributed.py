"""Data-parallel EM (fit(..., distributed=True)) on 2 gloo processes against the single-process
fit on all the data: parameters, records and decisions equal to 1e-10 relative (float64) on
every rank (the sums differ only in their order: a few ulps amplified by the covariances'
condition number, hence well-conditioned data), and the ranks identical to each other (they
reduce the same statistics). One process spawn for the module (a module-scoped fixture)."""
from __future__ import annotations

import math

import pytest
import torch

import torch_tpgmm as tg
from distributed_helpers import cases_and_bad_calls_worker, fit_single, run_ranks
from helpers import RTOL_EM_F64, assert_rel_close, blobs, make_demos_txy, moving_frames_txy, two_frame_demos

pytestmark = pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed unavailable")


def _compare(ranks, single, what):
    for r, got in enumerate(ranks):
        assert got["n_iter"] == single["n_iter"], f"{what}: rank {r} ran {got['n_iter']} iterations, single {single['n_iter']}"
        assert got["converged"] == single["converged"]
        for k, want in single.items():
            if not (torch.is_tensor(want) and want.is_floating_point()):
                continue
            have = got[k]
            if k.startswith("log_"):  # the HMM's log-probabilities as probabilities (log 1 = 0 has no relative scale)
                want, have = want.exp(), have.exp()
            fin = torch.isfinite(want)
            assert torch.equal(fin, torch.isfinite(have)), f"{what}: {k}"
            assert_rel_close(have[fin], want[fin], RTOL_EM_F64, f"{what}: rank {r} {k}")
    for k, v in ranks[0].items():  # every rank took the same numbers
        if torch.is_tensor(v):
            assert torch.equal(v, ranks[1][k]), f"{what}: ranks differ in {k}"


def _noisy_two_frame_demos(M=4, T=50):
    X, frames, lengths, _ = two_frame_demos(M=M, T=T)
    g = torch.Generator().manual_seed(5)
    return X + 0.05 * torch.randn(X.shape, generator=g, dtype=X.dtype), frames, lengths


def _cases() -> dict:
    X, lengths = make_demos_txy(n_demos=6, n_steps=100)
    Xb = blobs(n=400, D=2, K=3)
    Xt, frames, lt = _noisy_two_frame_demos()
    Xm, lm = make_demos_txy(n_demos=2, n_steps=120)
    fm = moving_frames_txy(240, 2, mask=True)  # frames moving at every step, one hidden for a third of them
    Xd, ld = make_demos_txy(n_demos=4, n_steps=60)
    g = torch.Generator().manual_seed(0)
    Xw = torch.randn(400, 2, generator=g, dtype=torch.float64)
    Xw[:, 0] = 0.4 * Xw[:, 0] + 3.0 * (torch.arange(400) % 2)
    Xh, lh = make_demos_txy(n_demos=4, n_steps=40)
    return {
        "gmm": [
            dict(model="gmm", X=X, lengths=lengths, hyper=dict(K=4, init="kbins")),
            dict(model="gmm", X=X, lengths=lengths, hyper=dict(K=4, init="kmeans", random_state=0, n_init=2)),
            dict(model="gmm", X=X, lengths=lengths, hyper=dict(K=4, init="random", random_state=1, covariance_type="diag")),
            # one demonstration spanning both ranks: k-bins slices all the data, rank 0's rows first
            dict(model="gmm", X=Xb, lengths=[100, 100, 100, 100], hyper=dict(K=3, init="kbins")),
            dict(model="gmm", X=X, lengths=lengths, hyper=dict(K=3, init="kbins", keep="last")),
            # every rank streams its own chunks (fit_chunks(..., distributed=True))
            dict(model="gmm", X=X, lengths=lengths, stream=True, hyper=dict(K=4, init="random", random_state=4)),
        ],
        "tpgmm": [
            dict(model="tpgmm", X=Xt, A=frames.A, b=frames.b, lengths=lt, hyper=dict(K=3, P=2, e_step="thesis")),
            dict(model="tpgmm", X=Xt, A=frames.A, b=frames.b, lengths=lt, hyper=dict(K=3, P=2, e_step="tensor")),
            dict(model="tpgmm", X=Xm, A=fm.A, b=fm.b, mask=fm.mask, lengths=lm,
                 hyper=dict(K=3, P=2, init="kmeans", random_state=0)),
            dict(model="tpgmm", X=Xd, A=frames.A[::50].contiguous(), b=frames.b[::50].contiguous(), lengths=ld,
                 per_demo=True, hyper=dict(K=3, P=2, e_step="tensor")),
        ],
        "wrapped": [dict(model="wrapped", X=Xw, lengths=[200, 200], hyper=dict(K=2, periods=[2 * math.pi, 0.0]))],
        "hmm": [dict(model="hmm", X=Xh, lengths=lh, hyper=dict(K=4)),
                dict(model="hmm", X=Xh, lengths=lh, hyper=dict(K=3, topology="ergodic", init="kmeans", random_state=2))],
    }


@pytest.fixture(scope="module")
def spawned():
    """Every case fitted on 2 gloo processes, and the bad calls: one spawn for the module (about 10 s)."""
    cases = _cases()
    flat = [c for group in cases.values() for c in group]
    (fits0, bad0), (fits1, bad1) = run_ranks(cases_and_bad_calls_worker, flat)
    out, i = {}, 0
    for name, group in cases.items():
        out[name] = [(case, fits0[i + k], fits1[i + k]) for k, case in enumerate(group)]
        i += len(group)
    out["bad"] = (bad0, bad1)
    return out


def _check(results):
    for case, r0, r1 in results:
        _compare([r0, r1], fit_single(case), f"{case['model']} {case['hyper']}")


def test_gmm_equals_single_process_fit(spawned):
    _check(spawned["gmm"])


def test_tpgmm_both_e_steps_missing_frames_frames_per_demo(spawned):
    _check(spawned["tpgmm"])


def test_wrapped_gmm(spawned):
    _check(spawned["wrapped"])


def test_hmm(spawned):
    _check(spawned["hmm"])


def test_bad_input_raises_value_error_on_every_rank(spawned):
    out = spawned["bad"]
    assert out[0] == out[1]
    distributed, batch, lengths, one_rank = out[0]
    assert distributed is not None and "distributed" in distributed
    assert batch is not None and "batch_shape" in batch
    assert lengths is not None and "lengths" in lengths
    assert one_rank is not None and one_rank.startswith("X") and "rank 1" in one_rank


def test_without_a_process_group_raises():
    with pytest.raises(ValueError, match="distributed"):
        tg.GMM(2, 2).fit(torch.randn(20, 2, dtype=torch.float64), distributed=True)
