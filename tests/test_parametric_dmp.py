"""Parametric DMP (2.20)-(2.22) on data whose answer is known."""
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import ParametricDMP
from torch_tpgmm.baselines.parametric_dmp import style_dimension
from helpers import DMP_DT, own_dmp, reaching_family, reaching_family_dataset, rms


pytestmark = pytest.mark.usefixtures("single_thread")


def test_style_dimension_criterion():
    assert style_dimension(torch.tensor([9.0, 0.5, 0.5]), 0.9) == 1
    assert style_dimension(torch.tensor([8.0, 1.5, 0.5]), 0.9) == 2
    assert style_dimension(torch.tensor([8.0, 1.5, 0.5]), 1.0) == 3
    assert style_dimension(torch.tensor([5.0, 1.0, 1e-15]), 1.0) == 2


def test_rank_two_family_gives_two_styles_and_exact_factorisation():
    # the reaching_family is linear in q (affine: two shapes), and so are its target forces: rank 2
    X, frames, lengths, parts = reaching_family_dataset([0.0, 0.3, 0.6, 1.0])
    model = ParametricDMP(2, 2, energy=0.999, gp_steps=20).fit(X, frames, lengths=lengths, dt=DMP_DT)
    assert model.n_styles_ == 2
    assert model.singular_values_[2] < 1e-9 * model.singular_values_[0]
    # S F_basis reconstructs every demonstration's target force (2.21)
    recon = model.styles @ model.basis_targets.flatten(1)
    f = torch.stack([tg.DMP(2, 25).targets(p[0], DMP_DT)["f"] for p in parts]).flatten(1)
    assert torch.allclose(recon, f, atol=1e-8 * f.abs().max())


def test_reproduces_training_demonstrations():
    X, frames, lengths, parts = reaching_family_dataset([0.0, 0.4, 0.7, 1.0])
    model = ParametricDMP(2, 2, energy=1.0, noise_std=1e-4, optimize_noise=False, gp_steps=20).fit(
        X, frames, lengths=lengths, dt=DMP_DT)
    assert model.n_styles_ == 2  # rank-2 forces: J = 2 even with energy = 1
    for m, (y, A, b) in enumerate(parts):
        rep = model.rollout(tg.Frames(A, b), y.shape[0], DMP_DT)
        assert rep.shape == y.shape and torch.isfinite(rep).all()
        assert rms(rep, own_dmp(y)) < 1e-5  # measured 6e-7
        assert rms(rep, y) < 0.02  # the WLS DMP's own error (0.010-0.015)
        # the demonstration's own style gives the same movement
        own = model.rollout(tg.Frames(A, b), y.shape[0], DMP_DT, style=model.styles[m])
        assert rms(own, rep) < 1e-3


def test_interpolates_between_two_demonstrations_and_unequal_lengths():
    (y0, A0, b0), (y1, A1, b1) = reaching_family(0.0, T=100), reaching_family(1.0, T=130)  # 130: time-scaled to the nominal
    X = torch.cat([y0, y1])
    frames = tg.Frames(torch.cat([A0.expand(100, 2, 2, 2), A1.expand(130, 2, 2, 2)]),
                       torch.cat([b0.expand(100, 2, 2), b1.expand(130, 2, 2)]))
    model = ParametricDMP(2, 2, gp_steps=20).fit(X, frames, lengths=[100, 130], dt=DMP_DT)
    assert model.basis_targets.shape[1] == 100  # C of the nominal (median -> the shorter one)
    y_half, A, b = reaching_family(0.5, T=115)  # the mean duration
    rep = model.rollout(tg.Frames(A, b), 115, DMP_DT)
    assert rms(rep, own_dmp(y_half)) < 5e-3
    assert rms(rep, y_half) < 0.02
    assert rms(rep, y_half) < 0.15 * rms(reaching_family(0.0, T=115)[0], y_half)


def test_time_column_and_float32():
    X, frames, lengths, parts = reaching_family_dataset([0.0, 0.5, 1.0], time_column=True, dtype=torch.float32)
    model = ParametricDMP(2, 3, gp_steps=10).fit(X, frames, lengths=lengths, dt=DMP_DT)
    assert model.time_dim == 0
    y, A, b = parts[1]
    rep = model.rollout(tg.Frames(A, b), 100, DMP_DT)
    assert rep.dtype == torch.float32 and rep.shape == (100, 3)
    assert rms(rep[:, 1:], y[:, 1:]) < 0.02


def test_bad_input():
    X, frames, lengths, parts = reaching_family_dataset([0.0, 1.0], T=40)
    with pytest.raises(ValueError, match="energy"):
        ParametricDMP(2, 2, energy=1.5)
    with pytest.raises(ValueError, match="nominal"):
        ParametricDMP(2, 2, nominal="first")
    with pytest.raises(ValueError, match="nominal"):
        ParametricDMP(2, 2, nominal=7).fit(X, frames, lengths=lengths, dt=DMP_DT)
    m = ParametricDMP(2, 2, gp_steps=0)
    with pytest.raises(ValueError, match="frames"):
        m.rollout(tg.Frames(parts[0][1], parts[0][2]), 10, DMP_DT)
    with pytest.raises(ValueError, match="dt"):
        m.fit(X, frames, lengths=lengths, dt=float("nan"))
    Xi = X.clone()
    Xi[0, 0] = float("inf")
    with pytest.raises(ValueError, match="X"):
        m.fit(Xi, frames, lengths=lengths, dt=DMP_DT)
    with pytest.raises(ValueError, match="lengths"):
        m.fit(X, frames, lengths=[80], dt=DMP_DT)
    m.fit(X, frames, lengths=lengths, dt=DMP_DT)
    with pytest.raises(ValueError, match="style"):
        m.rollout(tg.Frames(parts[0][1], parts[0][2]), 10, DMP_DT, style=torch.zeros(5))
    out = m.rollout(tg.Frames(parts[0][1], parts[0][2] - 4.0), 40, DMP_DT)
    assert torch.isfinite(out).all()


def test_exports_and_gradient_through_task_parameters():
    import torch_tpgmm.baselines as B

    assert tg.baselines.ParametricDMP is ParametricDMP and "ParametricDMP" in B.__all__ and "DMPGPR" in B.__all__
    X, frames, lengths, parts = reaching_family_dataset([0.0, 0.5, 1.0], T=40)
    model = ParametricDMP(2, 2, n_basis=8, gp_steps=10).fit(X, frames, lengths=lengths, dt=DMP_DT)
    _, A, b = parts[1]
    bb = b.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda bb: model.rollout(tg.Frames(A, bb), 10, DMP_DT), (bb,))


def test_forcing_is_linear_in_style_and_checks_its_inputs():
    X, frames, lengths, parts = reaching_family_dataset([0.0, 0.5, 1.0])
    model = ParametricDMP(2, 2, energy=1.0, gp_steps=0).fit(X, frames, lengths=lengths, dt=DMP_DT)
    x = torch.linspace(1.0, 0.01, 30, dtype=torch.float64)
    s1, s2 = model.styles[0], model.styles[1]
    f = model.forcing(x, torch.stack([s1, s2, 2 * s1 - s2]))
    assert f.shape == (3, 30, model.n_dims)
    torch.testing.assert_close(f[2], 2 * f[0] - f[1], rtol=1e-10, atol=1e-10)  # (2.20): s^T b(x; W)
    with pytest.raises(ValueError, match="style"):
        model.forcing(x, torch.zeros(model.n_styles_ + 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="phase"):
        model.forcing(torch.full((3,), float("nan"), dtype=torch.float64), s1)
    with pytest.raises(ValueError, match="not fitted"):
        ParametricDMP(2, 2).forcing(x, s1)
