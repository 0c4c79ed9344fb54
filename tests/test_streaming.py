"""Streaming EM (fit_chunks: exact EM by passes over chunks) against the in-memory fit on the
concatenated chunks (1e-10 relative in float64: only the order of the sums differs), chunks read
from .npy shards through a DataLoader; stepwise online EM (fit_online) against the batch fit."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import HMM
from torch_tpgmm.datasets.shards import NpyShards, write_shards
from torch_tpgmm.exceptions import ConvergenceWarning
from torch_tpgmm.mixtures.streaming import fit_chunks, fit_online
from helpers import RTOL_EM_F64, assert_rel_close, blobs, make_demos_txy, moving_frames_txy, two_frame_demos, quiet_max_iter

PARAMS = {"GMM": ("weights", "means", "covariances"), "TPGMM": ("weights", "means", "covariances"),
          "WrappedGMM": ("weights", "means", "covariances"), "HMM": ("init_probs", "transitions", "means", "covariances")}


def _same_fit(got, want):
    assert got.n_iter_ == want.n_iter_ and got.converged_ == want.converged_
    for name in PARAMS[type(want).__name__]:
        assert_rel_close(getattr(got, name).detach(), getattr(want, name).detach(), RTOL_EM_F64, name)
    assert_rel_close(got.log_likelihood_history_, want.log_likelihood_history_, RTOL_EM_F64, "history")
    fin = torch.isfinite(want.data_range_)
    assert torch.equal(got.data_range_[fin], want.data_range_[fin])


def _frames(f, s):
    return tg.Frames(f.A[s], f.b[s], None if f.mask is None else f.mask[s])


@pytest.mark.parametrize("hyper", [dict(init="kbins"), dict(init="random", random_state=3, n_init=2),
                                   dict(covariance_type="diag"), dict(init="kbins", keep="last", tol=0.0, max_iter=30)])
def test_gmm_chunks_equal_in_memory_fit(hyper):
    X, lengths = make_demos_txy(n_demos=6, n_steps=100)
    chunks = [(X[:100], [100]), (X[100:350], [100, 150]), (X[350:], [150, 100])]  # k-bins per declared demo
    with quiet_max_iter():   # the fixed-iteration case stops at max_iter on purpose
        want = tg.GMM(4, 3, **hyper).fit(X, lengths=[100, 100, 150, 150, 100])
        _same_fit(fit_chunks(tg.GMM(4, 3, **hyper), chunks), want)


def test_gmm_one_demonstration_over_all_chunks_and_kmeans_with_cache():
    X = blobs(n=900, D=3, K=4)
    want = tg.GMM(4, 3).fit(X)  # lengths=None: one demonstration, k-bins over all rows
    _same_fit(fit_chunks(tg.GMM(4, 3), [X[:400], X[400:700], X[700:]]), want)
    want = tg.GMM(4, 3, init="kmeans", random_state=0).fit(X)
    _same_fit(fit_chunks(tg.GMM(4, 3, init="kmeans", random_state=0), [X[:400], X[400:]], cache=True), want)


def test_tpgmm_chunks_both_e_steps_and_missing_frames():
    X, frames, lengths, _ = two_frame_demos(M=4, T=50)
    X = X + 0.05 * torch.randn(X.shape, generator=torch.Generator().manual_seed(5), dtype=X.dtype)
    for e_step in ("thesis", "tensor"):
        want = tg.TPGMM(3, 2, 3, e_step=e_step).fit(X, frames, lengths=lengths)
        chunks = [(X[:100], _frames(frames, slice(0, 100)), [50, 50]), (X[100:], _frames(frames, slice(100, 200)), [50, 50])]
        got = fit_chunks(tg.TPGMM(3, 2, 3, e_step=e_step), chunks)
        _same_fit(got, want)
        for name in ("reference_A", "reference_b", "reference_b_std", "reference_count"):  # merged chunk by chunk
            assert torch.allclose(getattr(got, name), getattr(want, name), rtol=1e-12, atol=1e-12), name
    Xm, _ = make_demos_txy(n_demos=1, n_steps=240)
    fm = moving_frames_txy(240, 2, mask=True)  # the hidden third of frame 2 spans the chunk boundary
    want = tg.TPGMM(3, 2, 3).fit(Xm, fm)
    _same_fit(fit_chunks(tg.TPGMM(3, 2, 3), [(Xm[:60], _frames(fm, slice(0, 60))), (Xm[60:], _frames(fm, slice(60, 240)))]), want)


def test_wrapped_and_hmm_chunks():
    g = torch.Generator().manual_seed(0)
    X = torch.randn(400, 2, generator=g, dtype=torch.float64)
    X[:, 0] = 0.4 * X[:, 0] + 3.0 * (torch.arange(400) % 2)
    want = tg.WrappedGMM(2, 2, periods=[2 * math.pi, 0.0]).fit(X)
    _same_fit(fit_chunks(tg.WrappedGMM(2, 2, periods=[2 * math.pi, 0.0]), [X[:150], X[150:]]), want)
    Xh, lh = make_demos_txy(n_demos=4, n_steps=40)
    want = HMM(4, 3).fit(Xh, lengths=lh)
    _same_fit(fit_chunks(HMM(4, 3), [(Xh[:80], [40, 40]), (Xh[80:], [40, 40])]), want)


def test_npy_shards_through_a_dataloader(tmp_path):
    X = blobs(n=3000, D=3, K=5, seed=2)
    write_shards(X, tmp_path, rows_per_shard=700)
    shards = NpyShards(tmp_path)
    assert len(shards) == 5
    loader = torch.utils.data.DataLoader(shards, batch_size=None)
    want = tg.GMM(5, 3, init="random", random_state=0).fit(X)
    _same_fit(fit_chunks(tg.GMM(5, 3, init="random", random_state=0), loader), want)
    _same_fit(fit_chunks(tg.GMM(5, 3, init="random", random_state=0), shards), want)  # the data set itself


def test_every_pass_reads_every_chunk_once():
    class Counting:
        def __init__(self, chunks):
            self.chunks, self.reads = chunks, 0

        def __iter__(self):
            for c in self.chunks:
                self.reads += 1
                yield c

    X = blobs(n=600, D=2, K=3)
    src = Counting([X[:200], X[200:400], X[400:]])
    m = fit_chunks(tg.GMM(3, 2), src)
    # constants (2 passes: float64 fast path), initial M-step, one E-step per iteration (n_iter + 1), and
    # the residual passes of the M-steps whose one-pass covariance failed its rounding bound (none here)
    assert src.reads == 3 * (2 + 1 + m.n_iter_ + 1)


def test_bad_input_raises_value_error():
    X = blobs(n=300, D=2, K=3)
    with pytest.raises(ValueError, match="chunks"):
        fit_chunks(tg.GMM(3, 2), iter([X]))
    with pytest.raises(ValueError, match="init"):
        fit_chunks(tg.GMM(3, 2, init="kmeans"), [X])
    with pytest.raises(ValueError, match="lengths"):
        fit_chunks(tg.GMM(3, 2), [(X[:100], [100]), X[100:]])
    with pytest.raises(ValueError, match="X"):
        fit_chunks(tg.GMM(3, 2), [X, X[:, :1]])
    with pytest.raises(ValueError, match="X"):
        fit_chunks(tg.GMM(3, 2), [X, X.float()])
    with pytest.raises(ValueError, match="frames"):
        fit_chunks(tg.TPGMM(3, 2, 2), [X])
    with pytest.raises(ValueError, match="model"):
        fit_chunks(tg.GMM(3, 2, batch_shape=(2,)), [X])
    with pytest.raises(ValueError, match="distributed"):
        fit_chunks(tg.GMM(3, 2), [X], distributed=1)
    with pytest.raises(ValueError, match="paths"):
        NpyShards([])
    with pytest.raises(ValueError, match="alpha"):
        fit_online(tg.GMM(3, 2), [X], alpha=0.4)


def test_stepwise_online_em_approaches_the_batch_fit():
    """Stepwise EM (Cappé & Moulines 2009) is a stochastic approximation: after one pass over many
    chunks its log-likelihood is close to batch EM's, not equal; with step sizes that never decay
    (alpha -> 0.5 is the slowest allowed) it is still close; it differs from the exact fit."""
    X = blobs(n=40000, D=2, K=3, seed=4)
    X = X[torch.randperm(X.shape[0], generator=torch.Generator().manual_seed(0))]
    batch = tg.GMM(3, 2, init="kmeans", random_state=0).fit(X)
    chunks = list(torch.split(X, 500))
    online = fit_online(tg.GMM(3, 2, init="kmeans", random_state=0), chunks, alpha=0.6)
    gap = batch.score(X) - online.score(X)
    assert 0 <= gap < 5e-3, gap
    assert online.n_chunks_seen_ == len(chunks)
    assert online.online_log_likelihood_.shape == (len(chunks) - 1,)
    assert not torch.allclose(online.means, batch.means, rtol=1e-8, atol=1e-8)
    order = torch.sort(online.means[:, 0]).indices, torch.sort(batch.means[:, 0]).indices
    assert torch.allclose(online.means[order[0]], batch.means[order[1]], atol=0.05)


def test_chunks_longer_than_the_em_block():
    """A chunk of more than EM_CHUNK rows is processed in row blocks (as the in-memory streamed iteration)."""
    from torch_tpgmm.mixtures.gmm import EM_CHUNK

    X = blobs(n=EM_CHUNK * 2 + 5000, D=2, K=3, seed=3)
    hyper = dict(max_iter=8, tol=0.0, keep="last")
    with pytest.warns(ConvergenceWarning):
        want = tg.GMM(3, 2, **hyper).fit(X)
    with pytest.warns(ConvergenceWarning):
        got = fit_chunks(tg.GMM(3, 2, **hyper), [X[:EM_CHUNK * 2 + 1000], X[EM_CHUNK * 2 + 1000:]], cache=True)
    _same_fit(got, want)


def test_float32_follows_the_data():
    """float32 chunks give a float32 model; its mean log-likelihood matches the in-memory float32
    fit's to float32 rounding of a mean of O(1) logs (the parameters themselves differ more: EM
    amplifies rounding over the iterations)."""
    X = blobs(n=900, D=2, K=3).float()
    want = tg.GMM(3, 2).fit(X)
    got = fit_chunks(tg.GMM(3, 2), [X[:450], X[450:]])
    assert got.means.dtype == torch.float32 and got.data_range_.dtype == torch.float32
    assert abs(got.score(X) - want.score(X)) < 1e-4
