"""Frames inferred from an observed movement (issue 23, item 3): ``TPGMM.infer_frames``.

Checked against the generating process (the true poses of synthetic demonstrations), the
likelihood at the truth, the library's own E-step code (a different implementation), autograd
(gradcheck of the objective; a zero gradient at the estimate) and the GEM monotonicity.
"""
from __future__ import annotations

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.datasets.via_points import sample_via_point_situations, via_point_ground_truth
from torch_tpgmm.mixtures.frame_inference import (frame_log_likelihood, impute_missing_demonstration_frames,
                                                  infer_frames)
from torch_tpgmm.mixtures.frames import Frames, block_diag_frames

from frames_helpers import F64, fit_tpgmm, heading_task, via_point_model

pytestmark = pytest.mark.usefixtures("single_thread")
WORKSPACE = 1.0  # the via-point task spans about 1 x 0.8 (start at 0, goal near x = 1)


@pytest.fixture(scope="module")
def fitted():
    return via_point_model(8, 6, 0)


@pytest.fixture(scope="module")
def watched():
    """Ten new situations, their noisy movements (frames per row, the via frame hidden)."""
    M = 10
    sit = sample_via_point_situations(M, torch.Generator().manual_seed(3))
    X, fr = via_point_ground_truth(sit, 100)
    X = X + 0.005 * torch.randn(X.shape, generator=torch.Generator().manual_seed(1), dtype=F64) \
        * torch.tensor([0, 1, 1], dtype=F64)
    flat = Frames(fr.A.reshape(-1, 3, 3, 3), fr.b.reshape(-1, 3, 3))
    return X.reshape(-1, 3), flat, flat.with_mask(torch.tensor([True, False, True])), sit, M


def test_recovers_a_hidden_frame(fitted, watched):
    _, tp = fitted
    X, truth, hidden, sit, M = watched
    out, res = tp.infer_frames(X, hidden, which=[1], lengths=[100] * M, b_dims=[1, 2], rotation="planar",
                               rotation_dims=[1, 2], return_result=True)
    assert bool(res.converged.all())
    pos_err = (res.b[:, 0, 1:] - sit["via_pos"]).norm(dim=-1)
    ang_err = (res.angle[:, 0] - sit["via_angle"]).abs()
    assert float(pos_err.max()) < 0.01 * WORKSPACE
    assert float(ang_err.max()) < 0.08
    assert float(res.b[:, 0, 0].abs().max()) == 0.0  # the time coordinate is not estimated
    # the returned frames hold the estimate, observed everywhere; the other frames are untouched
    assert bool(out.mask.all())
    torch.testing.assert_close(out.b[::100, 1], res.b[:, 0])
    torch.testing.assert_close(out.A[:, [0, 2]], truth.A[:, [0, 2]])
    # the likelihood at the estimate is at least the likelihood at the truth (up to rounding)
    with torch.no_grad():
        at_truth = torch.stack([frame_log_likelihood(tp, X[100 * m:100 * (m + 1)], truth[100 * m:100 * (m + 1)]).mean()
                                for m in range(M)])
    assert float((res.log_likelihood - at_truth).min()) > -1e-9
    # a generalised EM: the exact likelihood never decreases
    assert float((res.history[1:] - res.history[:-1]).min()) > -1e-10


def test_estimate_is_a_stationary_point_of_the_exact_likelihood(fitted, watched):
    _, tp = fitted
    X, _, hidden, _, _ = watched
    X1, fr1 = X[:100], hidden[:100]
    out, res = tp.infer_frames(X1, fr1, which=[1], b_dims=[1, 2], rotation="planar", rotation_dims=[1, 2],
                               tol=1e-12, return_result=True)
    b = res.b[0, 0].clone().requires_grad_(True)
    angle = res.angle[0].clone().requires_grad_(True)
    c, s = angle.cos(), angle.sin()
    R = torch.stack([torch.stack([c, -s]), torch.stack([s, c])]).squeeze(-1)
    A_j = block_diag_frames([torch.ones(1, 1, dtype=F64), R])
    A = torch.cat([out.A[:, :1], A_j.expand(100, 1, 3, 3), out.A[:, 2:]], 1)
    bb = torch.cat([out.b[:, :1], b.expand(100, 1, 3), out.b[:, 2:]], 1)
    ll = frame_log_likelihood(tp, X1, Frames(A, bb)).sum()
    g_b, g_a = torch.autograd.grad(ll, (b, angle))
    assert float(g_b[1:].abs().max()) < 1e-3 and float(g_a.abs().max()) < 1e-3  # of a sum over 100 rows


def test_objective_matches_the_models_log_prob_and_gradcheck(fitted, watched):
    _, tp = fitted
    X, truth, _, _, _ = watched
    with torch.no_grad():
        torch.testing.assert_close(frame_log_likelihood(tp, X[:300], truth[:300]), tp.log_prob(X[:300], truth[:300]))
    small = tg.TPGMM.from_parameters(tp.weights.detach(), tp.means.detach(), tp.covariances.detach())
    X5, fr5 = X[45:50], truth[45:50]

    def objective(A_via, b_via):
        A = torch.cat([fr5.A[:, :1], A_via.expand(5, 1, 3, 3), fr5.A[:, 2:]], 1)
        b = torch.cat([fr5.b[:, :1], b_via.expand(5, 1, 3), fr5.b[:, 2:]], 1)
        return frame_log_likelihood(small, X5, Frames(A, b, validate=False))

    A0 = fr5.A[0, 1:2].clone().requires_grad_(True)
    b0 = fr5.b[0, 1:2].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(objective, (A0, b0))


def test_two_frames_at_once_and_start_grid(fitted, watched):
    _, tp = fitted
    X, _, hidden, sit, M = watched
    M = 5
    X, hidden, sit = X[:100 * M], hidden[:100 * M], {k: v[:M] for k, v in sit.items()}
    both = hidden.with_mask(torch.tensor([True, False, False]))
    _, res = infer_frames(tp, X, both, which=[1, 2], lengths=[100] * M, b_dims=[1, 2], rotation="planar",
                          rotation_dims=[1, 2], return_result=True)
    assert float((res.b[:, 0, 1:] - sit["via_pos"]).norm(dim=-1).max()) < 0.01
    assert float((res.b[:, 1, 1:] - sit["goal_pos"]).norm(dim=-1).max()) < 0.01
    # without the start grid, from the mean frame, some situations end in another local maximum
    _, plain = infer_frames(tp, X, hidden, which=[1], lengths=[100] * M, b_dims=[1, 2], rotation="planar",
                            rotation_dims=[1, 2], start_grid=(1, 1), return_result=True)
    _, grid = infer_frames(tp, X, hidden, which=[1], lengths=[100] * M, b_dims=[1, 2], rotation="planar",
                           rotation_dims=[1, 2], return_result=True)
    assert bool((grid.log_likelihood >= plain.log_likelihood - 1e-9).all())


def test_angle_coordinate_of_b_moves_with_the_rotation():
    """Frames of the sweeping task's form (4.2.1): ``b = (0, p, theta)``, ``A = blockdiag(1, R(theta), 1)``."""
    X, frames, lengths, sit = heading_task(8, seed=0)
    tp = fit_tpgmm(X, frames, lengths, 6)
    Xn, fn, ln, sn = heading_task(4, seed=7)
    hidden = fn.with_mask(torch.tensor([True, False, True]))
    _, res = tp.infer_frames(Xn, hidden, which=[1], lengths=ln, b_dims=[1, 2], rotation="planar", rotation_dims=[1, 2],
                             b_angle_dim=3, return_result=True)
    assert float((res.b[:, 0, 1:3] - sn["via_pos"]).norm(dim=-1).max()) < 0.01
    assert float((res.angle[:, 0] - sn["via_angle"]).abs().max()) < 0.08
    # b_alpha moved with the angle: their difference is that of the start (the mean frame: the arithmetic
    # mean of the angles against the circular mean of the rotations)
    offset = tp.reference_b[1, 3] - torch.atan2(tp.reference_A[1, 2, 1], tp.reference_A[1, 1, 1])
    torch.testing.assert_close(res.b[:, 0, 3] - res.angle[:, 0], offset.expand(4))


def test_three_d_rotation_recovers_a_yaw():
    """The via-point task lifted to 3-D (z = 0 with noise): an axis-angle estimate finds the yaw, no roll or pitch."""
    task, tp2 = via_point_model(8, 6, 0)
    g = torch.Generator().manual_seed(2)

    def lift(X, fr):
        z = 0.005 * torch.randn(X.shape[0], 1, generator=g, dtype=F64)
        R = fr.A[..., 1:, 1:]
        A = block_diag_frames([torch.ones(*R.shape[:-2], 1, 1, dtype=F64), R,
                               torch.ones(*R.shape[:-2], 1, 1, dtype=F64)])
        b = torch.cat([fr.b, torch.zeros(*fr.b.shape[:-1], 1, dtype=F64)], -1)
        return torch.cat([X, z], -1), Frames(A, b)

    X3, f3 = lift(task.X, task.frames)
    tp = fit_tpgmm(X3, f3, task.lengths, 6)
    sit = sample_via_point_situations(3, torch.Generator().manual_seed(4))
    Xn, fn = via_point_ground_truth(sit, 100)
    Xn3, fn3 = lift(Xn.reshape(-1, 3), Frames(fn.A.reshape(-1, 3, 3, 3), fn.b.reshape(-1, 3, 3)))
    hidden = fn3.with_mask(torch.tensor([True, False, True]))
    _, res = tp.infer_frames(Xn3, hidden, which=[1], lengths=[100] * 3, b_dims=[1, 2], rotation="3d",
                             rotation_dims=[1, 2, 3], return_result=True)
    R_true = fn3.A[::100, 1, 1:, 1:]
    R_est = res.A[:, 0, 1:, 1:]
    cos = ((R_true.transpose(-1, -2) @ R_est).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    assert float(torch.arccos(cos.clamp(-1, 1)).max()) < 0.1  # the angle of R_true^T R_est
    assert float((res.b[:, 0, 1:3] - sit["via_pos"]).norm(dim=-1).max()) < 0.01


def test_missing_demonstration_frames_imputed_before_fitting():
    task, tp = via_point_model(8, 6, 0, hidden=(0, 1))  # the via frame is not seen in demonstrations 0 and 1
    full = impute_missing_demonstration_frames(tp, task.X, task.frames, lengths=task.lengths, b_dims=[1, 2],
                                               rotation="planar", rotation_dims=[1, 2])
    assert bool(full.mask.all())
    est = full.b[[0, 100], 1, 1:]
    assert float((est - task.situations["via_pos"][:2]).norm(dim=-1).max()) < 0.01
    torch.testing.assert_close(full.b[200:, 1], task.frames.b[200:, 1])  # observed entries untouched
    refit = fit_tpgmm(task.X, full, task.lengths, 6)  # every row now counts for the via frame (4.5)-(4.6)
    assert refit.is_fitted


def test_bad_arguments(fitted, watched):
    _, tp = fitted
    X, _, hidden, _, _ = watched
    with pytest.raises(ValueError, match="which"):
        tp.infer_frames(X[:100], hidden[:100], which=[7])
    with pytest.raises(ValueError, match="rotation_dims"):
        tp.infer_frames(X[:100], hidden[:100], which=[1], rotation="planar", rotation_dims=[1])
    with pytest.raises(ValueError, match="b_angle_dim"):
        tp.infer_frames(X[:100], hidden[:100], which=[1], b_angle_dim=2)
    with pytest.raises(ValueError, match="frames"):
        tp.infer_frames(X[:100], hidden[:50], which=[1])
