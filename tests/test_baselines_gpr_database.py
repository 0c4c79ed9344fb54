"""GPR with a trajectory-models database (Table 3.4, (3.11)-(3.13))."""

import pytest
import torch

from torch_tpgmm.baselines import GPRTrajectoryDatabase

from helpers import frames_or_namespace, two_frame_demos


pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_interpolates_training_task_parameters(dtype):
    X, frames, lengths, t = two_frame_demos(dtype, M=5, T=50)
    model = GPRTrajectoryDatabase(4, 2, 3, noise_std=1e-5, optimize_noise=False).fit(X, frames, lengths=lengths)
    assert model.database.shape == (5, model.n_theta) and model.database.dtype == dtype
    start = torch.tensor([0, 50, 100, 150, 200])
    theta = model.predict_parameters(frames_or_namespace(frames.A[start], frames.b[start]))
    tol = 2e-3 if dtype == torch.float32 else 1e-4
    scale = model.database.abs().max()
    assert (theta - model.database).abs().max() < tol * scale
    # hence reproduction in a demonstrated situation is GMR of that demonstration's own GMM
    m = 2
    own = model.gmms[0]
    mean, cov = model.regress(t[:, None], frames_or_namespace(frames.A[start[m]], frames.b[start[m]]), [0], [1, 2])
    from torch_tpgmm.mixtures.gmr import regress
    ref_m, ref_c = regress(own.weights[m], own.means[m], own.covariances[m], t[:, None], [0], [1, 2])
    assert (mean - ref_m).abs().max() < 20 * tol
    assert (cov - ref_c).abs().max() < 20 * tol * ref_c.abs().max() + 1e-6
    # and close to the demonstration itself
    assert (mean - X[m * 50:(m + 1) * 50, 1:]).norm(dim=-1).max() < 0.3


def test_pack_unpack_roundtrip_and_spd_extrapolation():
    X, frames, lengths, t = two_frame_demos(M=4, T=40)
    model = GPRTrajectoryDatabase(3, 2, 3).fit(X, frames, lengths=lengths)
    w, mu, cov = model.unpack(model.database)
    g = model.gmms[0]
    assert torch.allclose(w, g.weights, atol=1e-10)
    assert torch.allclose(mu, g.means) and torch.allclose(cov, g.covariances, atol=1e-10)
    # far outside the demonstrated task parameters: still a valid GMM, finite GMR
    A = frames.A[0].clone()
    b = frames.b[0].clone()
    b[1, 1:] = torch.tensor([50.0, -40.0], dtype=b.dtype)
    w, mu, cov = model.predict_gmm(frames_or_namespace(A, b))
    assert torch.allclose(w.sum(), torch.ones((), dtype=w.dtype))
    assert (torch.linalg.eigvalsh(cov) > 0).all()
    mean, c = model.regress(t[:, None], frames_or_namespace(A, b), [0], [1, 2])
    assert torch.isfinite(mean).all() and (torch.linalg.eigvalsh(c) > 0).all()
    theta, var = model.predict_parameters(frames_or_namespace(A, b), return_cov=True)
    assert var.shape == () and var >= 0
    # a GMM per reproduction step when the frames are given per step
    m2, _ = model.regress(t[:, None], frames_or_namespace(frames.A[:40], frames.b[:40]), [0], [1, 2])
    m1, _ = model.regress(t[:, None], frames_or_namespace(frames.A[0], frames.b[0]), [0], [1, 2])
    assert m2.shape == (40, 2) and torch.allclose(m1, m2, atol=1e-8)


def test_marginal_likelihood_is_optimised():
    X, frames, lengths, t = two_frame_demos(M=6, T=30)
    fixed = GPRTrajectoryDatabase(3, 2, 3, gp_steps=0).fit(X, frames, lengths=lengths)
    opt = GPRTrajectoryDatabase(3, 2, 3, gp_steps=50).fit(X, frames, lengths=lengths)
    assert opt.gp.log_marginal_likelihood() >= fixed.gp.log_marginal_likelihood() - 1e-8


@pytest.mark.parametrize(
    "call, arg",
    [
        (lambda X, fr, L: GPRTrajectoryDatabase(3, 2, 3, features="x"), "features"),
        (lambda X, fr, L: GPRTrajectoryDatabase(3, 2, 3).fit(X, fr), "lengths"),
        (lambda X, fr, L: GPRTrajectoryDatabase(3, 2, 3).fit(X, fr, lengths=[10, 10]), "lengths"),
        (lambda X, fr, L: GPRTrajectoryDatabase(30, 2, 3).fit(X, fr, lengths=L), "lengths"),
        (lambda X, fr, L: GPRTrajectoryDatabase(3, 2, 3).fit(X, frames_or_namespace(fr.A[:3], fr.b[:3]), lengths=L), "frames"),
        (lambda X, fr, L: GPRTrajectoryDatabase(3, 2, 3).regress(X[:3, :1], frames_or_namespace(fr.A[0], fr.b[0]), [0], [1]), "fitted"),
        (lambda X, fr, L: GPRTrajectoryDatabase(3, 2, 3).fit(X, fr, lengths=L).regress(
            X[:3, :1] * float("inf"), frames_or_namespace(fr.A[0], fr.b[0]), [0], [1]), "x_in"),
    ],
)
def test_bad_input(call, arg):
    X, frames, lengths, _ = two_frame_demos(M=2, T=20)
    with pytest.raises(ValueError, match=arg):
        call(X, frames, lengths)


def test_leave_one_out_picks_the_argmin_of_its_criterion():
    """``hyperparameters="leave_one_out"`` (the thesis's extrapolation-chosen GP, p. 33): every
    grid pair is scored by the RMS of GMR from the GMM the GP of the other demonstrations predicts
    for the left-out one; the model keeps the argmin. One entry is recomputed with a NumPy
    transcription of the GP posterior mean (3.12) (standardised outputs, SE kernel (2.27))."""
    import numpy as np
    from torch_tpgmm.mixtures.gmr import regress

    X, frames, lengths, t = two_frame_demos(M=4, T=30)
    lss, rhos = (0.05, 0.5, 5.0), (0.01, 0.5)
    model = GPRTrajectoryDatabase(3, 2, 3, features="raw", hyperparameters="leave_one_out", loo_lengthscales=lss,
                                  loo_noise_ratios=rhos).fit(X, frames, lengths=lengths)
    crit = model.loo_criterion_
    assert crit.shape == (3, 2) and bool(torch.isfinite(crit).all())
    a, c = divmod(int(crit.argmin()), 2)
    assert model.loo_selected_ == (lss[a], rhos[c])
    assert float(model.gp.lengthscale) == pytest.approx(lss[a])
    assert float(model.gp.noise_std) == pytest.approx(model.gp.min_noise_std + rhos[c] * float(model.gp.signal_std))
    assert float(crit.max() - crit.min()) > 1e-3                     # the grid matters on this case
    # independent recomputation of entry (1, 1): lengthscale 0.5, noise ratio 0.5
    F = model._feat(model.queries).detach().numpy()
    th = model.database.numpy()
    errs = []
    for m in range(4):
        keep = [k for k in range(4) if k != m]
        Y = th[keep]
        mu, sd = Y.mean(0), Y.std(0)
        sd = np.where(sd > 0, sd, 1.0)
        Ys = (Y - mu) / sd
        sf = Ys.std()
        k = lambda A, B: sf ** 2 * np.exp(-0.5 * ((A[:, None] - B[None]) ** 2).sum(-1) / 0.5 ** 2)  # noqa: E731
        K = k(F[keep], F[keep]) + (1e-6 + 0.5 * sf) ** 2 * np.eye(3)
        pred = mu + sd * (k(F[m:m + 1], F[keep]) @ np.linalg.solve(K, Ys))[0]
        w, means, covs = model.unpack(torch.as_tensor(pred, dtype=X.dtype))
        Xm = X[m * 30:(m + 1) * 30]
        mean, _ = regress(w, means, covs, Xm[:, :1], [0], [1, 2])
        errs.append(float((mean - Xm[:, 1:]).pow(2).sum(-1).mean().sqrt()))
    assert float(crit[1, 1]) == pytest.approx(np.mean(errs), rel=1e-8)


def test_leave_one_out_needs_three_demos_and_geometry():
    X, frames, lengths, t = two_frame_demos(M=4, T=30)
    with pytest.raises(ValueError, match="hyperparameters"):
        GPRTrajectoryDatabase(3, 2, 3, hyperparameters="cv")
    with pytest.raises(ValueError, match="loo_input_dims"):
        GPRTrajectoryDatabase(3, 2, 3, loo_input_dims=(0, 1, 2))
    with pytest.raises(ValueError, match="features"):      # whitened PCA of 4 demos: a regular simplex
        GPRTrajectoryDatabase(3, 2, 3, hyperparameters="leave_one_out").fit(X, frames, lengths=lengths)
    X2 = X[:60]
    fr2 = frames_or_namespace(frames.A[:60], frames.b[:60])
    with pytest.raises(ValueError, match="at least 3"):
        GPRTrajectoryDatabase(3, 2, 3, features="raw", hyperparameters="leave_one_out").fit(X2, fr2, lengths=[30, 30])
