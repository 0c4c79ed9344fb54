"""TP-GMM fast paths agree with the literal formulas (issue 3, Performance).

- the datapoint-last thesis E-step equals the log-density under the explicit product
  (3.1)-(3.3) evaluated with ``G.log_prob``, with missing frames;
- TP-GMR's few-step path (LAPACK on K T matrices) equals the batched time-last path, and
  its cache of frame-independent parts follows in-place parameter updates;
- ``Frames.inverse_affine`` equals ``inverse()`` and ``inverse() @ b``.
"""
from __future__ import annotations

import torch

from torch_tpgmm.core import gaussian as G
from torch_tpgmm.mixtures.frames import Frames
from torch_tpgmm.mixtures.tpgmm import TPGMM
from helpers import fit_warns_iff_not_converged
F64 = torch.float64


def _random_frames(g, N, P, D, p_missing=0.0):
    A = torch.randn(N, P, D, D, generator=g, dtype=F64) + 2 * torch.eye(D, dtype=F64)
    b = torch.randn(N, P, D, generator=g, dtype=F64)
    mask = torch.rand(N, P, generator=g) >= p_missing
    mask[:, 0] = True
    A = torch.where(mask[..., None, None], A, torch.full_like(A, float("nan")))
    b = torch.where(mask[..., None], b, torch.full_like(b, float("nan")))
    return Frames(A, b, mask)


def _fitted(g, N=240, P=3, D=4, K=3, p_missing=0.3):
    fr = _random_frames(g, N, P, D, p_missing)
    X = torch.randn(N, D, generator=g, dtype=F64)
    # 5 iterations: converged or stopped by max_iter depending on the data (warned exactly then)
    tp = fit_warns_iff_not_converged(lambda: TPGMM(K, P, D, dtype=F64).fit(X, fr, max_iter=5, init="kmeans", seed=0))
    return tp, X, fr


def test_thesis_e_step_equals_explicit_product():
    g = torch.Generator().manual_seed(3)
    tp, X, fr = _fitted(g)
    with torch.no_grad():
        lp = tp.log_prob(X, fr)
        _, mu, cov = tp.product_parameters(fr)
        ref = G.logsumexp(tp.log_weights + G.log_prob(X[:, None], mu, G.cholesky(cov)), -1)
    assert torch.allclose(lp, ref, rtol=0, atol=1e-9 * (1 + ref.abs().max()))


def test_e_step_gradients_flow_to_parameters():
    g = torch.Generator().manual_seed(4)
    tp, X, fr = _fitted(g, N=60)
    tp.zero_grad()
    tp.score(X, fr).backward()
    for p in (tp.means, tp.raw_scale_tril, tp.logits):
        assert p.grad is not None and bool(torch.isfinite(p.grad).all())


def test_small_and_batched_regression_paths_agree_and_cache_follows_updates():
    g = torch.Generator().manual_seed(5)
    tp, X, fr = _fitted(g, N=120, P=3, D=4, K=3)
    T = 40  # K T = 120 > 64: batched path; one step: few-step path
    frr = fr[:T]
    x = X[:T, :1]
    for ct in ("moment", "weighted", "weighted_squared"):
        with torch.no_grad():
            m_all, c_all, h_all = tp.regress(x, frr, [0], [2, 3], covariance_type=ct, return_weights=True)
            for t in (0, 7, T - 1):
                m1, c1, h1 = tp.regress(x[t:t + 1], frr[t:t + 1], [0], [2, 3], covariance_type=ct, return_weights=True)
                assert torch.allclose(m1[0], m_all[t], atol=1e-12, rtol=1e-10)
                assert torch.allclose(c1[0], c_all[t], atol=1e-12, rtol=1e-10)
                assert torch.allclose(h1[0], h_all[t], atol=1e-12)
    with torch.no_grad():
        before, _ = tp.regress(x[:1], frr[:1], [0], [2, 3])
        tp.means.add_(0.5)  # in-place update: the cached frame-free parts must be rebuilt
        after, _ = tp.regress(x[:1], frr[:1], [0], [2, 3])
        full, _ = tp.regress(x, frr, [0], [2, 3])
    assert not torch.allclose(before, after)
    assert torch.allclose(after[0], full[0], atol=1e-12, rtol=1e-10)


def test_few_step_regression_gradcheck():
    g = torch.Generator().manual_seed(6)
    tp, X, fr = _fitted(g, N=60, P=2, D=3, K=2, p_missing=0.0)
    A0, b0, x0 = fr.A[:2].clone(), fr.b[:2].clone(), X[:2, :1].clone()

    def f(A, b, x):
        return tp.regress(x, Frames(A, b), [0], [1, 2])

    assert torch.autograd.gradcheck(f, (A0.requires_grad_(), b0.requires_grad_(), x0.requires_grad_()),
                                    eps=1e-6, atol=1e-5)


def test_inverse_affine_matches_inverse():
    g = torch.Generator().manual_seed(7)
    fr = _random_frames(g, 10, 3, 4, p_missing=0.3)
    M, c = fr.inverse_affine()
    A_inv = fr.inverse()
    assert torch.allclose(M, A_inv, atol=1e-12)
    assert torch.allclose(c, (A_inv @ fr.safe_b().unsqueeze(-1)).squeeze(-1), atol=1e-11)
    rect = Frames(torch.randn(5, 2, 4, 3, generator=g, dtype=F64), torch.randn(5, 2, 4, generator=g, dtype=F64))
    M, c = rect.inverse_affine()
    assert torch.allclose(M, torch.linalg.pinv(rect.A), atol=1e-12)
    f32 = Frames(fr.A.float(), fr.b.float(), fr.mask)
    assert f32.inverse_affine()[0].dtype == torch.float32
