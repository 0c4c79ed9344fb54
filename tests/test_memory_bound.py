"""Bounded memory: TP-GMR, frame importance and the TP-GMM E-step work in chunks whose
temporaries stay below ``set_max_memory``; the results are bit-identical to the unchunked
call (chunks of a multiple of ``CHUNK_ALIGN`` items), and a long reproduction's peak RSS
stays bounded (measured in a subprocess)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.core import linalg as _linalg
from helpers import at_max_iter
ROOT = Path(__file__).resolve().parents[1]


@contextmanager
def max_memory(n_bytes):
    old = tg.set_max_memory(n_bytes)
    try:
        yield
    finally:
        tg.set_max_memory(old)


def _model(P, D, K, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    tp = tg.TPGMM(K, P, D, dtype=dtype)
    with torch.no_grad():
        tp.means.copy_(torch.randn(P, K, D, generator=g, dtype=torch.float64).to(dtype))
        tp.raw_scale_tril.copy_((0.2 * torch.randn(P, K, D, D, generator=g, dtype=torch.float64)).to(dtype))
        tp.logits.copy_(torch.randn(K, generator=g, dtype=torch.float64).to(dtype))
    tp._mark_fitted()  # parameters written by hand
    return tp


def _frames(T, P, D, dtype, seed=1, mask=True):
    g = torch.Generator().manual_seed(seed)
    A = torch.eye(D, dtype=torch.float64) + 0.3 * torch.randn(T, P, D, D, generator=g, dtype=torch.float64)
    b = torch.randn(T, P, D, generator=g, dtype=torch.float64)
    m = None
    if mask:
        m = torch.ones(T, P, dtype=torch.bool)
        m[T // 4: T // 2, 0] = False
    return tg.Frames(A.to(dtype), b.to(dtype), m)


def _equal(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b))


def test_chunk_slices_cover_aligned_and_bounded():
    for n, per, bound in [(1000, 10, 640), (1000, 10, 10**9), (130, 1, 64), (65, 1, 64), (7, 100, 1)]:
        sl = _linalg.chunk_slices(n, per, bound)
        assert sl[0].start == 0 and sl[-1].stop == n
        assert all(a.stop == b.start for a, b in zip(sl, sl[1:]))
        assert all(s.start % _linalg.CHUNK_ALIGN == 0 for s in sl)
        if len(sl) > 1:
            assert all(s.stop - s.start >= _linalg.CHUNK_ALIGN for s in sl)
            assert all((s.stop - s.start) * per <= max(bound, per * _linalg.CHUNK_ALIGN) for s in sl[:-1])
    # the last 40 items are merged into the previous chunk (chunks hold >= CHUNK_ALIGN items)
    assert _linalg.chunk_slices(1000, 10, 640) == [slice(s, s + 64) for s in range(0, 896, 64)] + [slice(896, 1000)]


def test_set_max_memory_checks_and_restores():
    with pytest.raises(ValueError, match="n_bytes"):
        tg.set_max_memory(0)
    with pytest.raises(ValueError, match="n_bytes"):
        tg.set_max_memory(1.5)
    old = tg.set_max_memory(12345)
    assert tg.get_max_memory() == 12345
    assert tg.set_max_memory(None) == 12345 and tg.get_max_memory() == _linalg.DEFAULT_MAX_MEMORY
    tg.set_max_memory(old)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_regress_chunked_is_bit_identical(dtype):
    P, D, K, T = 3, 4, 5, 1000
    tp, fr = _model(P, D, K, dtype), _frames(T, P, D, dtype)
    x = torch.linspace(0, 1, T, dtype=dtype)[:, None]
    for ct in ("moment", "weighted", "weighted_squared"):
        full = tp.regress(x, fr, [0], [1, 3], covariance_type=ct, return_weights=True)
        with max_memory(1):  # one chunk of CHUNK_ALIGN steps at a time
            part = tp.regress(x, fr, [0], [1, 3], covariance_type=ct, return_weights=True)
        assert _equal(full, part)
    # fixed frames, many queries; the general path (two leading dims)
    full = tp.regress(x, fr[3], [0], [1, 2, 3])
    with max_memory(1):
        assert _equal(full, tp.regress(x, fr[3], [0], [1, 2, 3]))
    xb, frb = x[:960].reshape(320, 3, 1), fr[:960]
    frb = tg.Frames(frb.A.reshape(320, 3, P, D, D), frb.b.reshape(320, 3, P, D), frb.mask.reshape(320, 3, P))
    full = tp.regress(xb, frb, [0], [2])
    with max_memory(1):
        assert _equal(full, tp.regress(xb, frb, [0], [2]))
    # chunks of other sizes agree to rounding
    parts = torch.cat([tp.regress(x[s:s + 100], fr[s:s + 100], [0], [1, 3])[0] for s in range(0, T, 100)])
    torch.testing.assert_close(parts, tp.regress(x, fr, [0], [1, 3])[0], rtol=0, atol=50 * torch.finfo(dtype).eps)


def test_frame_importance_chunked_is_bit_identical():
    P, D, K, T = 3, 3, 4, 700
    tp, fr = _model(P, D, K, torch.float64), _frames(T, P, D, torch.float64)
    x = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
    with torch.no_grad():
        full = tp.frame_importance(x, fr, [0], [1, 2])
        with max_memory(1):
            part = tp.frame_importance(x, fr, [0], [1, 2])
    assert torch.equal(full, part)


def test_chunked_regress_under_autograd_same_values_and_gradients():
    """With autograd recording, chunks run under activation checkpointing: the same
    forward values, and gradients equal to rounding (summed chunk by chunk)."""
    P, D, K, T = 2, 3, 4, 400
    fr = _frames(T, P, D, torch.float64, mask=False)
    x = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
    grads, values = [], []
    for bound in (None, 1):
        tp = _model(P, D, K, torch.float64)
        with max_memory(bound or _linalg.DEFAULT_MAX_MEMORY):
            mean, cov = tp.regress(x, fr, [0], [1, 2])
        (mean.square().sum() + cov.sum()).backward()
        values.append((mean.detach(), cov.detach()))
        grads.append([p.grad.clone() for p in (tp.logits, tp.means, tp.raw_scale_tril)])
    assert _equal(values[0], values[1])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("per_demo", [False, True])
def test_e_steps_chunked_are_bit_identical(monkeypatch, per_demo):
    """TP-GMM fit with frames per datapoint (the thesis E-step without precomputed
    features) or per demonstration (the grouped E-step): chunked, the same fit."""
    from torch_tpgmm.mixtures import tpgmm

    monkeypatch.setattr(tpgmm, "POINT_FEATURES_MAX_ENTRIES", 0)
    g = torch.Generator().manual_seed(3)
    N, P, D, K = 600, 2, 3, 3
    X = torch.randn(N, D, generator=g, dtype=torch.float64)
    lengths = [200, 200, 200]
    fr = _frames(3 if per_demo else N, P, D, torch.float64, seed=4)
    kw = dict(max_iter=5, init="random", seed=0, lengths=lengths)
    with at_max_iter():
        full = tg.TPGMM(K, P, D, dtype=torch.float64).fit(X, fr, **kw)
    with max_memory(1):
        with at_max_iter():
            part = tg.TPGMM(K, P, D, dtype=torch.float64).fit(X, fr, **kw)
        lp = part.log_prob(X, fr, lengths=lengths)
    assert torch.equal(full.log_likelihood_history_, part.log_likelihood_history_)
    assert torch.equal(full.means, part.means) and torch.equal(full.covariances, part.covariances)
    assert torch.equal(full.log_prob(X, fr, lengths=lengths), lp)


def test_long_reproduction_peak_rss_is_bounded():
    """2e4 steps, P = 8, D = 7, K = 20, frames moving at every step, autograd on (the
    default): unchunked this needs ~3 GB of temporaries; chunked the whole process stays
    well below 1 GB."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, str(ROOT / "bench" / "bench_memory.py"), "--steps", "20000", "--no-importance", "--autograd",
           "--json"]  # P = 8, D = 7, K = 20
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["peak_rss_MB"] < 1024, r
    assert r["peak_rss_MB"] - r["rss_before_MB"] < 2 * _linalg.DEFAULT_MAX_MEMORY / 2**20, r


def test_chunked_autograd_gradients_wrt_inputs_frames_and_parameters():
    """Moving frames and inputs that require grad, regress and frame importance: chunked
    (one autograd node recomputing chunk by chunk), the same values and the same gradients
    w.r.t. x_in, A and b (bit for bit: each chunk's rows) and the parameters (to rounding:
    summed over chunks)."""
    P, D, K, T = 2, 3, 4, 400
    res = []
    for bound in (None, 1):
        tp, fr0 = _model(P, D, K, torch.float64), _frames(T, P, D, torch.float64)
        A, b = fr0.A.clone().requires_grad_(), fr0.b.clone().requires_grad_()
        x = torch.linspace(0, 1, T, dtype=torch.float64)[:, None].requires_grad_()
        fr = tg.Frames(A, b, fr0.mask)
        with max_memory(bound or _linalg.DEFAULT_MAX_MEMORY):
            mean, cov = tp.regress(x, fr, [0], [1, 2])
            imp = tp.frame_importance(x, fr, [0], [1, 2])
        (mean.square().sum() + cov.sum() + (imp[:, 0] * torch.arange(T)).sum()).backward()
        res.append(([mean.detach(), cov.detach(), imp.detach(), x.grad, A.grad, b.grad],
                    [tp.means.grad, tp.raw_scale_tril.grad, tp.logits.grad]))
    (exact0, close0), (exact1, close1) = res
    assert all(g is not None for g in exact0 + close0)
    assert _equal(exact0, exact1)
    for a, c in zip(close0, close1):
        torch.testing.assert_close(a, c, rtol=1e-12, atol=1e-12)


def test_chunked_autograd_detects_inputs_modified_in_place():
    tp, fr = _model(2, 3, 4, torch.float64), _frames(400, 2, 3, torch.float64, mask=False)
    x = torch.linspace(0, 1, 400, dtype=torch.float64)[:, None].requires_grad_()
    with max_memory(1):
        mean, _ = tp.regress(x, fr, [0], [1, 2])
    with torch.no_grad():
        x.add_(1.0)
    with pytest.raises(RuntimeError, match="modified in place"):
        mean.sum().backward()


def test_long_reproduction_with_frame_importance_under_autograd_is_bounded():
    """1e4 moving steps, P = 8, D = 7, K = 20, regress and frame importance with autograd on
    (the default user call): the forward keeps no per-chunk graph or output pieces between
    the chunks' temporaries (with per-chunk torch.utils.checkpoint the heap fragmented:
    +161 MB over the frames at 1e4 steps, +392 MB at 2e4, 3.3 GB peak at 1e5)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, str(ROOT / "bench" / "bench_memory.py"), "--steps", "10000", "--autograd", "--json"]
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["peak_rss_MB"] - r["rss_before_MB"] < 2 * _linalg.DEFAULT_MAX_MEMORY / 2**20, r
