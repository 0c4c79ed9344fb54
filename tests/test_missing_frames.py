"""Missing-frame strategies (issue 23, item 2): the demonstrations' mean frame, a broad frame, the
thesis's rule, imputation by inference (:mod:`torch_tpgmm.mixtures.missing_frames`).

Checked against things that are not the code: the circular mean of the angles (NumPy), the
derived bounds of the broad frame on the actual products, its 1/s limit, the state_dict.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.datasets.via_points import sample_via_point_situations, via_point_ground_truth
from torch_tpgmm.mixtures.frames import Frames, block_diag_frames, rotation_2d
from torch_tpgmm.mixtures.missing_frames import broad_scale, impute_frames, mean_frames

from frames_helpers import F64, via_point_model

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def fitted():
    return via_point_model(8, 6, 0, hidden=(0, 1))


def _situation(seed=5, via_missing=True):
    sit = sample_via_point_situations(1, torch.Generator().manual_seed(seed))
    X, fr = via_point_ground_truth(sit, 100)
    frames = Frames(fr.A[0, 0], fr.b[0, 0], torch.tensor([True, not via_missing, True]))
    return X[0], frames, sit


def test_mean_frame_is_the_circular_mean():
    g = torch.Generator().manual_seed(0)
    theta = (torch.rand(9, 2, generator=g, dtype=F64) * 2 - 1) * 2.5
    pos = torch.randn(9, 2, 2, generator=g, dtype=F64)
    mask = torch.rand(9, 2, generator=g) > 0.3
    mask[:, 0] |= ~mask[:, 1]  # every entry observes a frame
    fr = Frames.from_poses(pos, theta, mask=mask)
    ref = mean_frames(fr)
    for j in range(2):
        th = theta[:, j].numpy()[mask[:, j].numpy()]
        bar = math.atan2(np.sin(th).mean(), np.cos(th).mean())
        np.testing.assert_allclose(ref.A[j, 1:, 1:].numpy(), [[math.cos(bar), -math.sin(bar)],
                                                             [math.sin(bar), math.cos(bar)]], atol=1e-12)
        assert float(ref.A[j, 0, 0]) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(ref.b[j, 1:].numpy(), pos[:, j].numpy()[mask[:, j].numpy()].mean(0), atol=1e-12)
        assert int(ref.count[j]) == int(mask[:, j].sum())


def test_mean_of_scaled_rotations_and_of_reflections():
    theta = torch.tensor([0.1, 0.3, -0.2], dtype=F64)
    scale = torch.tensor([0.5, 1.0, 1.5], dtype=F64)
    A = scale[:, None, None] * rotation_2d(theta)
    ref = mean_frames(Frames(A[:, None], torch.zeros(3, 1, 2, dtype=F64)))
    bar = math.atan2(float(theta.sin().mean()), float(theta.cos().mean()))
    np.testing.assert_allclose(ref.A[0].numpy(), (scale.mean() * rotation_2d(torch.tensor(bar, dtype=F64))).numpy(),
                               atol=1e-12)
    flip = torch.diag(torch.tensor([1.0, -1.0], dtype=F64))
    refl = mean_frames(Frames((rotation_2d(theta) @ flip)[:, None], torch.zeros(3, 1, 2, dtype=F64)))
    assert float(torch.linalg.det(refl.A[0])) == pytest.approx(-1.0, abs=1e-12)


def test_fit_keeps_the_mean_frames_in_the_state_dict(fitted):
    task, tp = fitted
    ref = mean_frames(task.frames)
    for name, value in zip(("reference_A", "reference_b", "reference_b_std", "reference_count"), ref):
        torch.testing.assert_close(getattr(tp, name), value)
    assert int(tp.reference_count[1]) == 600  # the via frame is hidden in 2 of the 8 demonstrations
    fresh = tg.TPGMM(6, 3, 3, dtype=F64)
    fresh.load_state_dict(tp.state_dict())
    _, frames, _ = _situation()
    a = impute_frames(tp, frames, "mean")
    b = impute_frames(fresh, frames, "mean")
    torch.testing.assert_close(a.A, b.A)
    torch.testing.assert_close(a.b, b.b)


def test_observed_and_mean_strategies(fitted):
    _, tp = fitted
    X, frames, _ = _situation()
    assert impute_frames(tp, frames, "observed") is frames
    full = impute_frames(tp, frames, "mean")
    assert bool(full.mask.all())
    torch.testing.assert_close(full.A[1], tp.reference_A[1])
    torch.testing.assert_close(full.b[1], tp.reference_b[1])
    torch.testing.assert_close(full.A[[0, 2]], frames.A[[0, 2]])
    t = X[:, :1]
    with torch.no_grad():
        via_option = tp.regress(t, frames, [0], [1, 2], missing="mean")[0]
        direct = tp.regress(t, full, [0], [1, 2])[0]
    torch.testing.assert_close(via_option, direct)


def test_broad_frame_bounds_hold_on_the_products(fitted):
    """The derived scale keeps the product's mean within tol of its standard deviations and its
    precision within a factor 1 + tol (checked on the products themselves, every step and component)."""
    _, tp = fitted
    X, frames, _ = _situation()
    tol = 1e-3
    s = broad_scale(tp, frames, [1], tol=tol)
    broad = impute_frames(tp, frames, "broad", tol=tol)
    torch.testing.assert_close(broad.A[1], s[0] * tp.reference_A[1])
    with torch.no_grad():
        _, mu_o, cov_o = tp.product_parameters(frames)
        _, mu_b, cov_b = tp.product_parameters(broad)
    L_o = torch.linalg.cholesky(cov_o)
    shift = torch.linalg.solve_triangular(L_o, (mu_b - mu_o).unsqueeze(-1), upper=False).squeeze(-1).norm(dim=-1)
    assert float(shift.max()) <= tol * (1 + 1e-6)
    # precision ratio: eigenvalues of Sigma_o Lambda_b in [1, 1 + tol]
    ratio = torch.linalg.eigvals(cov_o @ torch.linalg.inv(cov_b)).real
    assert float(ratio.min()) >= 1 - 1e-9 and float(ratio.max()) <= 1 + tol * (1 + 1e-6)
    # and the bound is not loose by orders of magnitude: at s / 10 the mean moves by more than tol / 100
    with torch.no_grad():
        _, mu_10, _ = tp.product_parameters(impute_frames(tp, frames, "broad", scale=s / 10))
    shift10 = torch.linalg.solve_triangular(L_o, (mu_10 - mu_o).unsqueeze(-1), upper=False).squeeze(-1).norm(dim=-1)
    assert float(shift10.max()) > tol / 100


def test_broad_frame_tends_to_the_thesis_rule_as_one_over_s(fitted):
    _, tp = fitted
    X, frames, _ = _situation()
    t = X[:, :1]
    with torch.no_grad():
        ref = tp.regress(t, frames, [0], [1, 2])[0]
        errs = [float((tp.regress(t, impute_frames(tp, frames, "broad", scale=s), [0], [1, 2])[0] - ref).abs().max())
                for s in (1e2, 1e3, 1e4)]
        default = tp.regress(t, frames, [0], [1, 2], missing="broad")[0]
    assert errs[0] > errs[1] > errs[2]
    assert errs[1] / errs[0] == pytest.approx(0.1, rel=0.2) and errs[2] / errs[1] == pytest.approx(0.1, rel=0.2)
    assert float((default - ref).abs().max()) < 1e-3


def test_infer_strategy_from_a_watched_movement_finds_the_frame(fitted):
    _, tp = fitted
    X, frames, sit = _situation(seed=11)
    full = impute_frames(tp, frames, "infer", X=X, rotation="planar", rotation_dims=[1, 2])
    assert bool(full.mask.all())
    assert float((full.b[1, 1:] - sit["via_pos"][0]).norm()) < 0.01
    # without X: the rows of the model's own reproduction with the observed frames
    self_consistent = impute_frames(tp, frames, "infer", x_in=X[:, :1], input_dims=[0], output_dims=[1, 2])
    assert bool(self_consistent.mask.all()) and bool(torch.isfinite(self_consistent.b).all())
    with torch.no_grad():
        a = tp.regress(X[:, :1], frames, [0], [1, 2], missing="infer")[0]
    assert bool(torch.isfinite(a).all())


def test_bad_arguments(fitted):
    _, tp = fitted
    _, frames, _ = _situation()
    with pytest.raises(ValueError, match="strategy"):
        impute_frames(tp, frames, "random")
    with pytest.raises(ValueError, match="which"):
        impute_frames(tp, frames, "mean", which=[5])
    bare = tg.TPGMM.from_parameters(tp.weights.detach(), tp.means.detach(), tp.covariances.detach())
    with pytest.raises(ValueError, match="reference"):
        impute_frames(bare, frames, "mean")
    with pytest.raises(ValueError, match="X"):
        impute_frames(tp, frames, "infer")
