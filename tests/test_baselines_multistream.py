"""Multi-streams GMR (Table 3.2)."""
from types import SimpleNamespace

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.core import gaussian as G
from torch_tpgmm.baselines import MultiStreamGMR

from helpers import frames_or_namespace, two_frame_demos

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_one_frame_equals_gmr_in_that_frame(dtype):
    X, frames, lengths, t = two_frame_demos(dtype)
    A, b = frames.A[:, 1:2], frames.b[:, 1:2]  # keep only the moving, scaled, rotated frame
    ms = MultiStreamGMR(4, 1, 3).fit(X, frames_or_namespace(A, b), lengths=lengths)
    # reference: a GMM on the locally projected data, GMR in the frame, mapped back
    Z = torch.linalg.solve(A[:, 0], (X - b[:, 0]).unsqueeze(-1)).squeeze(-1)
    gmm = tg.GMM(4, 3, dtype=dtype).fit(Z, lengths=lengths)
    An, bn = A[0, 0], torch.tensor([0.0, -2.0, 3.0], dtype=dtype)
    mu_l, cov_l = gmm.regress(t[:, None], [0], [1, 2])
    ref_mu = mu_l @ An[1:, 1:].T + bn[1:]
    ref_cov = An[1:, 1:] @ cov_l @ An[1:, 1:].T
    mean, cov = ms.regress(t[:, None], frames_or_namespace(An[None], bn[None]), [0], [1, 2])
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    assert mean.dtype == dtype and mean.shape == (len(t), 2) and cov.shape == (len(t), 2, 2)
    assert (mean - ref_mu).abs().max() < tol
    assert (cov - ref_cov).abs().max() < tol
    # identity frame: exactly GMR of a GMM in global coordinates
    eye = torch.eye(3, dtype=dtype)[None]
    zero = torch.zeros(1, 3, dtype=dtype)
    ms0 = MultiStreamGMR(4, 1, 3).fit(X, frames_or_namespace(eye, zero), lengths=lengths)
    g0 = tg.GMM(4, 3, dtype=dtype).fit(X, lengths=lengths)
    m0, c0 = ms0.regress(t[:, None], frames_or_namespace(eye, zero), [0], [1, 2])
    r0, rc0 = g0.regress(t[:, None], [0], [1, 2])
    assert (m0 - r0).abs().max() < tol and (c0 - rc0).abs().max() < tol


def test_two_frames_product_and_reproduction():
    X, frames, lengths, t = two_frame_demos(M=5, T=60)
    ms = MultiStreamGMR(5, 2, 3).fit(X, frames, lengths=lengths)
    # reproduce the first demonstration in its own situation
    A0, b0 = frames.A[0], frames.b[0]
    mean, cov, mu_f, cov_f = ms.regress(t[:, None], frames_or_namespace(A0, b0), [0], [1, 2], return_frames=True)
    assert mu_f.shape == (60, 2, 2) and cov_f.shape == (60, 2, 2, 2)
    ref_m, ref_c = G.product(mu_f, cov_f)
    assert torch.allclose(mean, ref_m) and torch.allclose(cov, ref_c)
    err = (mean - X[:60, 1:]).norm(dim=-1)
    assert err.max() < 0.6 and err[:5].max() < 0.1 and err[-5:].max() < 0.2
    # time-varying frames given per step: same answer
    m2, _ = ms.regress(t[:, None], frames_or_namespace(A0.expand(60, 2, 3, 3), b0.expand(60, 2, 3)), [0], [1, 2])
    assert torch.allclose(mean, m2)
    assert (torch.linalg.eigvalsh(cov) > 0).all()


def test_components_per_frame():
    X, frames, lengths, t = two_frame_demos()
    ms = MultiStreamGMR([3, 5], 2, 3).fit(X, frames, lengths=lengths)
    assert ms.weights.shape == (2, 5)
    assert (ms.weights[0, 3:] == 0).all() and torch.allclose(ms.weights.sum(-1), torch.ones(2, dtype=X.dtype))
    mean, cov = ms.regress(t[:, None], frames_or_namespace(frames.A[0], frames.b[0]), [0], [1, 2])
    assert torch.isfinite(mean).all() and torch.isfinite(cov).all()


@pytest.mark.parametrize(
    "call, arg",
    [
        (lambda X, fr: MultiStreamGMR([3], 2, 3), "n_components"),
        (lambda X, fr: MultiStreamGMR(3, 0, 3), "n_frames"),
        (lambda X, fr: MultiStreamGMR(3, 2, 3).fit(X[:, :2], fr), "X"),
        (lambda X, fr: MultiStreamGMR(3, 3, 3).fit(X, fr), "frames"),
        (lambda X, fr: MultiStreamGMR(3, 2, 3).fit(X, frames_or_namespace(fr.A, fr.b, torch.zeros(fr.A.shape[:-2], dtype=torch.bool))), "mask"),
        (lambda X, fr: MultiStreamGMR(3, 2, 3).regress(X[:4, :1], fr, [0], [1, 2]), "fitted"),
        (lambda X, fr: MultiStreamGMR(3, 2, 3).fit(X, fr).regress(X[:4, :1] * float("nan"), frames_or_namespace(fr.A[0], fr.b[0]), [0], [1, 2]), "x_in"),
        (lambda X, fr: MultiStreamGMR(3, 2, 3).fit(X, fr).regress(X[:4, :1], frames_or_namespace(torch.ones_like(fr.A[0]), fr.b[0]), [0], [1, 2]), "block-diagonal"),
        (lambda X, fr: MultiStreamGMR(3, 2, 3).fit(X, SimpleNamespace(A=fr.A * 0, b=fr.b, mask=None)), "singular"),
        (lambda X, fr: MultiStreamGMR(3, 2, 3).fit(X, fr).regress(X[:4, :1], SimpleNamespace(A=fr.A[0] * 0, b=fr.b[0], mask=None), [0], [1, 2]), "singular"),
    ],
)
def test_bad_input(call, arg):
    X, frames, *_ = two_frame_demos(M=2, T=20)
    with pytest.raises(ValueError, match=arg):
        call(X, frames)


def test_temporal_variant_one_identity_frame_equals_hmm_regression():
    X, frames, lengths, t = two_frame_demos(M=4, T=40)
    eye = torch.eye(3, dtype=X.dtype)[None]
    zero = torch.zeros(1, 3, dtype=X.dtype)
    ms = MultiStreamGMR(4, 1, 3, temporal=True).fit(X, frames_or_namespace(eye, zero), lengths=lengths)
    hmm = tg.baselines.HMM(4, 3).fit(X, lengths=lengths)
    m, c = ms.regress(t[:, None], frames_or_namespace(eye, zero), [0], [1, 2])
    r, rc = hmm.regress(t[:, None], [0], [1, 2])
    assert (m - r).abs().max() < 1e-9 and (c - rc).abs().max() < 1e-9
    # two frames: a valid product at every step
    ms2 = MultiStreamGMR(4, 2, 3, temporal=True, topology="ergodic").fit(X, frames, lengths=lengths)
    m2, c2 = ms2.regress(t[:, None], frames_or_namespace(frames.A[0], frames.b[0]), [0], [1, 2])
    assert torch.isfinite(m2).all() and (torch.linalg.eigvalsh(c2) > 0).all()
    with pytest.raises(ValueError, match="topology"):
        MultiStreamGMR(4, 2, 3, temporal=True, topology="ring")


def test_score_frames_is_each_frame_gmm_score_on_projected_data():
    X, frames, lengths, t = two_frame_demos(M=3, T=40)
    ms = MultiStreamGMR([3, 4], 2, 3).fit(X, frames, lengths=lengths)
    s = ms.score_frames(X, frames)
    assert s.shape == (2,) and bool(torch.isfinite(s).all())
    for j, gmm in enumerate(ms.gmms):
        Z = torch.linalg.solve(frames.A[:, j], (X - frames.b[:, j]).unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(s[j], gmm.score(Z), rtol=1e-9, atol=1e-9)
