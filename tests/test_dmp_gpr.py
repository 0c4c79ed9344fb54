"""DMP-GPR (Table 2.1, (2.23)-(2.27)) on data whose answer is known."""
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import DMPGPR

from helpers import DMP_DT, own_dmp, reaching_family, reaching_family_dataset, rms



pytestmark = pytest.mark.usefixtures("single_thread")


def test_reproduces_training_demonstrations():
    qs = [0.0, 0.4, 0.7, 1.0]
    X, frames, lengths, parts = reaching_family_dataset(qs)
    model = DMPGPR(2, 2, noise_std=1e-4, optimize_noise=False, gp_steps=30).fit(X, frames, lengths=lengths, dt=DMP_DT)
    assert model.time_dim is None and model.database.shape == (4, model.n_theta)
    for (y, A, b), dmp in zip(parts, model.dmps):
        rep = model.rollout(tg.Frames(A, b), y.shape[0], DMP_DT)
        own, _, _ = dmp.rollout(y.shape[0], DMP_DT)  # the demonstration's own WLS DMP
        assert rep.shape == y.shape and torch.isfinite(rep).all()
        assert rms(rep, own) < 1e-5  # the GP interpolates its database: measured 5e-7
        assert rms(rep, y) < 0.02  # the WLS DMP's own error, 0.010-0.015 with 25 bases


def test_interpolates_between_two_demonstrations():
    X, frames, lengths, _ = reaching_family_dataset([0.0, 1.0])
    model = DMPGPR(2, 2, gp_steps=30).fit(X, frames, lengths=lengths, dt=DMP_DT)  # default: marginal likelihood incl. noise
    y_half, A, b = reaching_family(0.5)
    rep = model.rollout(tg.Frames(A, b), y_half.shape[0], DMP_DT)
    # the DMP parameters are linear in the trajectory and the reaching_family is linear in q,
    # and a 2-point GP's mean at the midpoint is the mean of its outputs
    assert rms(rep, own_dmp(y_half)) < 1e-6  # measured 8e-10 (the truth itself: 0.0125, the DMP's own error)
    assert rms(rep, y_half) < 0.02
    assert rms(rep, y_half) < 0.15 * rms(reaching_family(0.0)[0], y_half)


def test_time_column_detected_and_regenerated():
    X, frames, lengths, parts = reaching_family_dataset([0.0, 0.5, 1.0], time_column=True)
    model = DMPGPR(2, 3, gp_steps=20).fit(X, frames, lengths=lengths, dt=DMP_DT)
    assert model.time_dim == 0 and model.n_dims == 2
    y, A, b = parts[1]
    rep = model.rollout(tg.Frames(A, b), 100, DMP_DT)
    assert rep.shape == (100, 3)
    assert torch.allclose(rep[:, 0], y[:, 0])
    assert rms(rep[:, 1:], y[:, 1:]) < 0.02
    batch = model.rollout(tg.Frames(torch.stack([p[1] for p in parts]), torch.stack([p[2] for p in parts])), 100, DMP_DT)
    assert batch.shape == (3, 100, 3) and torch.allclose(batch[1], rep)
    none = DMPGPR(2, 3, gp_steps=0, time_dim=None).fit(X, frames, lengths=lengths, dt=DMP_DT)
    assert none.time_dim is None and none.rollout(tg.Frames(A, b), 100, DMP_DT).shape == (100, 3)


def test_float32_and_override_start():
    X, frames, lengths, parts = reaching_family_dataset([0.0, 0.5, 1.0], dtype=torch.float32)
    model = DMPGPR(2, 2, gp_steps=10).fit(X, frames, lengths=lengths, dt=DMP_DT)
    y, A, b = parts[2]
    rep = model.rollout(tg.Frames(A, b), 100, DMP_DT, y0=torch.tensor([0.1, -0.1]))
    assert rep.dtype == torch.float32 and torch.isfinite(rep).all()
    assert torch.allclose(rep[0], torch.tensor([0.1, -0.1]), atol=1e-5)
    assert rms(rep[-10:], y[-10:]) < 0.03  # still reaches the goal


def test_gradient_through_task_parameters():
    X, frames, lengths, parts = reaching_family_dataset([0.0, 0.5, 1.0], T=40)
    model = DMPGPR(2, 2, n_basis=8, gp_steps=10).fit(X, frames, lengths=lengths, dt=DMP_DT)
    _, A, b = parts[1]
    bb = b.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda bb: model.rollout(tg.Frames(A, bb), 10, DMP_DT), (bb,))


def test_bad_input():
    X, frames, lengths, parts = reaching_family_dataset([0.0, 1.0], T=40)
    m = DMPGPR(2, 2, gp_steps=0)
    with pytest.raises(ValueError, match="frames"):
        m.rollout(tg.Frames(parts[0][1], parts[0][2]), 10, DMP_DT)
    with pytest.raises(ValueError, match="dt"):
        m.fit(X, frames, lengths=lengths, dt=-0.1)
    with pytest.raises(ValueError, match="dt"):
        m.fit(X, frames, lengths=lengths)
    Xn = X.clone()
    Xn[3, 1] = float("nan")
    with pytest.raises(ValueError, match="X"):
        m.fit(Xn, frames, lengths=lengths, dt=DMP_DT)
    with pytest.raises(ValueError, match="lengths"):
        m.fit(X, frames, lengths=[40, 41], dt=DMP_DT)
    with pytest.raises(ValueError, match="lengths"):
        m.fit(X[:40], frames[:40], lengths=[40], dt=DMP_DT)
    with pytest.raises(ValueError, match="frames"):
        DMPGPR(3, 2).fit(X, frames, lengths=lengths, dt=DMP_DT)
    with pytest.raises(ValueError, match="time_dim"):
        DMPGPR(2, 2, time_dim=5)
    with pytest.raises(ValueError, match="n_basis"):
        DMPGPR(2, 2, n_basis=0)
    m.fit(X, frames, lengths=lengths, dt=DMP_DT)
    with pytest.raises(ValueError, match="n_steps"):
        m.rollout(tg.Frames(parts[0][1], parts[0][2]), 0, DMP_DT)
    with pytest.raises(ValueError, match="y0"):
        m.rollout(tg.Frames(parts[0][1], parts[0][2]), 10, DMP_DT, y0=torch.zeros(3))
    out = m.rollout(tg.Frames(parts[0][1], parts[0][2] + 5.0), 10, DMP_DT)  # far extrapolation: finite
    assert torch.isfinite(out).all()
