"""Frames (3.1, 4.1): projection by solve, the thesis's frame builders, masks, validation.

Includes the PbDlib fixture check: ``Data02.mat``'s ``Data`` (D x P x N, the data already
projected in each frame, ``A \\ (x - b)``) equals ``Frames.project`` to 1e-12, on frames
that are scaled reflections (det = +-0.1), where projecting with ``A^T`` would fail.
"""
from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings, strategies as st

from torch_tpgmm.mixtures.frames import Frames, block_diag_frames, rotation_2d

from helpers import load_data02

pytestmark = pytest.mark.usefixtures("single_thread")


def random_frames(N=7, P=3, D=3, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(N, P, D, D, generator=g, dtype=torch.float64) + 2 * torch.eye(D, dtype=torch.float64)
    b = torch.randn(N, P, D, generator=g, dtype=torch.float64)
    return Frames(A.to(dtype), b.to(dtype))


# ---------------------------------------------------------------- fixture: scaled reflections
def test_data02_projection_matches_fixture(fixtures_dir):
    X, A, b, lengths, data = load_data02(fixtures_dir)
    dets = torch.linalg.det(A)
    assert torch.allclose(dets.abs(), torch.full_like(dets, 0.1), atol=1e-12)
    assert bool((dets < 0).any()), "Data02 has reflections"
    fr = Frames(A, b).repeat_interleave(lengths)  # (800, 2)
    Z = fr.project(X)  # (800, 2, 3)
    err = (Z.permute(2, 1, 0) - data).abs().max().item()
    assert err < 1e-12, err
    # A^T instead of A^{-1} is wrong on these frames (the point of the fixture)
    Z_t = (fr.A.transpose(-1, -2) @ (X[:, None, :] - fr.b).unsqueeze(-1)).squeeze(-1)
    assert (Z_t.permute(2, 1, 0) - data).abs().max().item() > 1.0
    # and back
    assert torch.allclose(fr.to_global(Z), X[:, None, :].expand(-1, 2, -1), atol=1e-12)


# ---------------------------------------------------------------- projection
def test_project_is_solve_and_to_global_inverts():
    fr = random_frames()
    x = torch.randn(7, 3, dtype=torch.float64)
    z = fr.project(x)
    assert z.shape == (7, 3, 3)
    ref = torch.linalg.solve(fr.A, (x[:, None, :] - fr.b).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(z, ref, atol=1e-12, rtol=0)
    torch.testing.assert_close(fr.to_global(z), x[:, None, :].expand(-1, 3, -1), atol=1e-12, rtol=0)
    torch.testing.assert_close(fr.inverse() @ fr.A, torch.eye(3, dtype=torch.float64).expand(7, 3, 3, 3), atol=1e-12, rtol=0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(0.05, 20.0), reflect=st.booleans())
def test_project_roundtrip_property(seed, scale, reflect):
    g = torch.Generator().manual_seed(seed)
    Q, _ = torch.linalg.qr(torch.randn(4, 3, 3, generator=g, dtype=torch.float64))
    if reflect:
        Q[..., 0] = -Q[..., 0]
    A = scale * Q
    b = torch.randn(4, 3, generator=g, dtype=torch.float64)
    fr = Frames(A, b)
    z = torch.randn(5, 4, 3, generator=g, dtype=torch.float64)
    x = fr.to_global(z)[:, 0]  # global points of frame 0's local z
    zz = fr.project(x)
    torch.testing.assert_close(zz[:, 0], z[:, 0], atol=1e-9 * max(1.0, 1 / scale), rtol=0)


def test_nonsquare_frames_use_least_squares():
    g = torch.Generator().manual_seed(1)
    A = torch.randn(2, 4, 2, generator=g, dtype=torch.float64)  # D = 4, Dj = 2
    b = torch.randn(2, 4, generator=g, dtype=torch.float64)
    fr = Frames(A, b)
    assert (fr.n_features, fr.local_features) == (4, 2)
    z = torch.randn(2, 2, dtype=torch.float64)
    x = fr.to_global(z[None].expand(1, 2, 2))[0, 0]  # a point in the range of frame 0
    zz = fr.project(x)
    torch.testing.assert_close(zz[0], z[0], atol=1e-10, rtol=0)
    ref = torch.linalg.lstsq(A[1], (x - b[1]).unsqueeze(-1)).solution.squeeze(-1)
    torch.testing.assert_close(zz[1], ref, atol=1e-10, rtol=0)


# ---------------------------------------------------------------- builders (3.2.1), (4.2.1)
def test_from_poses_thesis_forms():
    p = torch.tensor([[0.3, -0.2], [1.0, 2.0]], dtype=torch.float64)
    ang = torch.tensor([0.4, -1.1], dtype=torch.float64)
    fr = Frames.from_poses(p, ang)  # A = blockdiag(1, R), b = (0, p)
    R = rotation_2d(ang)
    assert fr.A.shape == (2, 3, 3)
    torch.testing.assert_close(fr.A[:, 0, 0], torch.ones(2, dtype=torch.float64))
    torch.testing.assert_close(fr.A[:, 1:, 1:], R)
    assert float(fr.A[:, 0, 1:].abs().max()) == 0 and float(fr.A[:, 1:, 0].abs().max()) == 0
    torch.testing.assert_close(fr.b, torch.cat([torch.zeros(2, 1, dtype=torch.float64), p], -1))
    # (4.2.1): D = 5 (t, x1, x2, x3, alpha), A = blockdiag(1, R, 1), b = (0, p, alpha)
    p3 = torch.randn(6, 4, 3, dtype=torch.float64)
    alpha = torch.randn(6, 4, dtype=torch.float64)
    c, s = alpha.cos(), alpha.sin()
    z0, o = torch.zeros_like(c), torch.ones_like(c)
    R3 = torch.stack([torch.stack([c, -s, z0], -1), torch.stack([s, c, z0], -1), torch.stack([z0, z0, o], -1)], -2)
    fr5 = Frames.from_poses(p3, R3, trailing=alpha)
    assert fr5.A.shape == (6, 4, 5, 5) and fr5.b.shape == (6, 4, 5)
    ref = block_diag_frames([torch.ones(6, 4, 1, 1, dtype=torch.float64), R3, torch.ones(6, 4, 1, 1, dtype=torch.float64)])
    torch.testing.assert_close(fr5.A, ref)
    torch.testing.assert_close(fr5.b, torch.cat([torch.zeros(6, 4, 1, dtype=torch.float64), p3, alpha[..., None]], -1))
    # time and the angle pass through: an angle seen from a frame is relative to its alpha
    x = torch.tensor([0.5, 1.0, 2.0, 3.0, 0.7], dtype=torch.float64)
    z = fr5[0].project(x)
    torch.testing.assert_close(z[:, 0], torch.full((4,), 0.5, dtype=torch.float64))
    torch.testing.assert_close(z[:, -1], 0.7 - alpha[0])


def test_identity_builder():
    fr = Frames.identity(3, n_frames=2, batch_shape=(4,))
    x = torch.randn(4, 3)
    torch.testing.assert_close(fr.project(x), x[:, None].expand(-1, 2, -1))


# ---------------------------------------------------------------- masks and NaN
def test_masked_values_are_never_read():
    fr = random_frames(N=5, P=3)
    A, b = fr.A.clone(), fr.b.clone()
    mask = torch.ones(5, 3, dtype=torch.bool)
    mask[1:3, 2] = False
    A[1:3, 2] = float("nan")
    b[1:3, 2] = float("nan")
    frm = Frames(A, b, mask)  # NaN where masked is fine
    x = torch.randn(5, 3, dtype=torch.float64)
    z = frm.project(x)
    assert bool(torch.isfinite(z).all())
    assert float(z[1:3, 2].abs().max()) == 0.0
    torch.testing.assert_close(z[mask], fr.project(x)[mask])
    assert bool(torch.isfinite(frm.safe_A()).all()) and bool(torch.isfinite(frm.inverse()).all())
    # the same garbage in another form: Inf
    A[1:3, 2] = float("inf")
    torch.testing.assert_close(Frames(A, b, mask).project(x), z)


def test_select_with_mask_and_reshaping():
    fr = random_frames(N=4, P=3)
    sel = fr.select([0, 2])
    assert sel.n_frames == 2
    torch.testing.assert_close(sel.A, fr.A[:, [0, 2]])
    m = torch.tensor([True, False, True])
    wm = fr.with_mask(m)
    assert wm.mask.shape == (4, 3) and not bool(wm.mask[:, 1].any())
    rep = fr.repeat_interleave([2, 1, 3, 1])
    assert rep.batch_shape == (7,)
    torch.testing.assert_close(rep.A[2], fr.A[1])
    cat = Frames.cat([fr, fr], 0)
    assert cat.batch_shape == (8,)
    catf = Frames.cat([fr, fr.select([1])], "frames")
    assert catf.n_frames == 4
    ex = Frames.identity(3).expand(5)
    assert ex.batch_shape == (5,) and len(ex) == 5
    assert fr[1:3].batch_shape == (2,)


def test_transform_composes_affine_map():
    fr = random_frames(N=3, P=2)
    C = torch.tensor([[2.0, 0.1, 0.0], [0.0, -1.0, 0.3], [0.2, 0.0, 0.5]], dtype=torch.float64)
    d = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    x = torch.randn(3, 3, dtype=torch.float64)
    fr2 = fr.transform(C, d)
    torch.testing.assert_close(fr2.project(x @ C.T + d), fr.project(x), atol=1e-12, rtol=0)


def test_float32_and_dtype_follow_inputs():
    fr = random_frames(dtype=torch.float32)
    z = fr.project(torch.randn(7, 3))
    assert z.dtype == torch.float32
    ref = random_frames(dtype=torch.float64).project(torch.randn(7, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
    assert ref.dtype == torch.float64
    fr64 = fr.to(torch.float64)
    assert fr64.dtype == torch.float64


# ---------------------------------------------------------------- validation
def test_bad_input_raises_value_error():
    A = torch.eye(3, dtype=torch.float64).expand(4, 2, 3, 3).clone()
    b = torch.zeros(4, 2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="A"):
        Frames(A.long(), b)
    with pytest.raises(ValueError, match="A"):
        Frames(torch.eye(3), torch.zeros(3))
    with pytest.raises(ValueError, match="b"):
        Frames(A, torch.zeros(4, 3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="mask"):
        Frames(A, b, torch.ones(4, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask"):
        Frames(A, b, torch.full((4, 2), 2))
    bad = A.clone()
    bad[1, 0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="A.*NaN"):
        Frames(bad, b)
    badb = b.clone()
    badb[2, 1, 0] = float("inf")
    with pytest.raises(ValueError, match="b"):
        Frames(A, badb)
    sing = A.clone()
    sing[3, 1, 2, 2] = 0.0
    with pytest.raises(ValueError, match="singular"):
        Frames(sing, b)
    # a singular frame is fine where it is not observed
    m = torch.ones(4, 2, dtype=torch.bool)
    m[3, 1] = False
    Frames(sing, b, m)
    # a datapoint with no observed frame
    m[3, 0] = False
    with pytest.raises(ValueError, match="no observed frame"):
        Frames(A, b, m)
    with pytest.raises(ValueError, match="x"):
        Frames(A, b).project(torch.zeros(4, 2, dtype=torch.float64))
