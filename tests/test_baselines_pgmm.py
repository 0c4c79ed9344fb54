"""Standard PGMM (Table 3.3, (3.10)) and its EM."""
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import PGMM
from torch_tpgmm.baselines.pgmm import task_parameter_vector

from helpers import frames_or_namespace, two_frame_demos

pytestmark = pytest.mark.usefixtures("single_thread")


def _linear_task(dtype=torch.float64, M=12, T=60, K=3, seed=0, noise=0.02):
    """Demonstrations whose centres depend exactly linearly on the task parameters."""
    g = torch.Generator().manual_seed(seed)
    D, P = 2, 1
    b = torch.rand(M, P, D, generator=g, dtype=dtype) * 2 - 1  # one moving frame, translation only
    A = torch.eye(D, dtype=dtype).expand(M, P, D, D).clone()
    A[:, 0, 0, 0] += 0.3 * torch.rand(M, generator=g, dtype=dtype)  # and a scale
    Q = task_parameter_vector(A, b)  # (M, q)
    q = Q.shape[-1]
    Z = torch.randn(K, D, q + 1, generator=g, dtype=dtype)
    Z[:, :, -1] += torch.tensor([[-4.0, 0.0], [0.0, 4.0], [4.0, 0.0]], dtype=dtype)[:K]
    Om = torch.cat([Q, torch.ones(M, 1, dtype=dtype)], -1)
    mu = torch.einsum("kdr,mr->mkd", Z, Om)  # (M, K, D)
    # each demonstration visits component 0, 1, 2 in equal time slices
    k = torch.arange(T) * K // T
    X = mu[:, k] + noise * torch.randn(M, T, D, generator=g, dtype=dtype)
    frames = frames_or_namespace(A.repeat_interleave(T, 0), b.repeat_interleave(T, 0))
    return X.reshape(-1, D), frames, [T] * M, Z, A, b


@pytest.mark.parametrize("features", ["pca", "raw"])
def test_recovers_exact_linear_dependence(features):
    X, frames, lengths, Z, A, b = _linear_task()
    model = PGMM(3, 1, 2, features=features, ridge=0.0).fit(X, frames, lengths=lengths, tol=1e-12)
    h = model.log_likelihood_history_
    assert (h[1:] - h[:-1]).min() > -1e-9  # exact EM is monotone
    # centres at new task parameters follow (3.10) (the constant entries of A are not
    # identifiable separately from the offset, so compare centres, not raw Z~)
    g = torch.Generator().manual_seed(5)
    bn = torch.rand(7, 1, 2, generator=g, dtype=torch.float64) * 2 - 1
    An = torch.eye(2, dtype=torch.float64).expand(7, 1, 2, 2).clone()
    An[:, 0, 0, 0] += 0.3 * torch.rand(7, generator=g, dtype=torch.float64)
    Qn = task_parameter_vector(An, bn)
    On = torch.cat([Qn, torch.ones(7, 1, dtype=torch.float64)], -1)
    ref = torch.einsum("kdr,mr->mkd", Z, On)
    err = (model.centres(frames_or_namespace(An, bn)) - ref).abs().max()
    assert err < 0.02, err
    assert (torch.einsum("kdr,mr->mkd", model.raw_coefficients(), On) - ref).abs().max() < 0.02
    assert model.covariances.diagonal(dim1=-2, dim2=-1).max() < 3 * 0.02 ** 2


def test_regress_time_driven_and_dtype():
    for dtype in (torch.float32, torch.float64):
        g = torch.Generator().manual_seed(1)
        M, T = 5, 50
        b = torch.zeros(M, 1, 3, dtype=dtype)
        b[:, 0, 1:] = torch.rand(M, 2, generator=g, dtype=dtype)
        A = torch.eye(3, dtype=dtype).expand(M, 1, 3, 3)
        t = torch.linspace(0, 1, T, dtype=dtype)
        X = torch.cat([t.expand(M, T)[..., None], b[:, :, 1:] + torch.stack([t, t ** 2], -1)], -1)
        fr = frames_or_namespace(A.repeat_interleave(T, 0), b.repeat_interleave(T, 0))
        model = PGMM(4, 1, 3).fit(X.reshape(-1, 3), fr, lengths=[T] * M)
        assert model.coefficients.dtype == dtype
        mean, cov = model.regress(t[:, None], frames_or_namespace(A[0], b[0]), [0], [1, 2])
        assert mean.shape == (T, 2) and cov.shape == (T, 2, 2) and mean.dtype == dtype
        assert (mean - X[0, :, 1:]).abs().max() < 0.08
        # per-step frames give the same answer as constant frames
        mean2, _ = model.regress(t[:, None], frames_or_namespace(A[0].expand(T, 1, 3, 3), b[0].expand(T, 1, 3)), [0], [1, 2])
        assert torch.allclose(mean, mean2, atol=1e-5)


@pytest.mark.parametrize(
    "call, arg",
    [
        (lambda X, fr: PGMM(0, 1, 2), "n_components"),
        (lambda X, fr: PGMM(3, 1, 2, features="poly"), "features"),
        (lambda X, fr: PGMM(3, 1, 2).fit(X[:, :1], fr), "X"),
        (lambda X, fr: PGMM(3, 2, 2).fit(X, fr), "frames"),
        (lambda X, fr: PGMM(3, 1, 2).fit(X, "not frames"), "frames"),
        (lambda X, fr: PGMM(3, 1, 2).fit(X, frames_or_namespace(fr.A[:10], fr.b[:10])), "frames"),
        (lambda X, fr: PGMM(3, 1, 2).fit(X, frames_or_namespace(fr.A, fr.b * float("nan"))), "frames"),
        (lambda X, fr: PGMM(3, 1, 2).fit(X, fr, lengths=[5]), "lengths"),
        (lambda X, fr: PGMM(3, 1, 2).regress(X[:4, :1], frames_or_namespace(fr.A[:4], fr.b[:4]), [0], [1]), "fitted"),
        (lambda X, fr: PGMM(3, 1, 2).fit(X, fr).regress(X[:4], frames_or_namespace(fr.A[:4], fr.b[:4]), [0], [1]), "x_in"),
    ],
)
def test_bad_input(call, arg):
    X, frames, *_ = _linear_task(M=4, T=20)
    with pytest.raises(ValueError, match=arg):
        call(X, frames)


def test_constant_task_parameters_reduce_to_a_gmm():
    """With one constant set of task parameters (3.10) has only its offset, and PGMM's EM is
    a plain GMM's EM: the same fit as tg.GMM (a separate implementation, itself checked
    against scikit-learn in test_gmm) from the same k-bins start, iteration for iteration."""
    import torch_tpgmm as tg

    X, frames, lengths, *_ = _linear_task(M=3, T=30, noise=1.5)  # overlapping: EM needs ~30 iterations
    A, b = frames.A[0], frames.b[0]
    model = PGMM(3, 1, 2).fit(X, frames_or_namespace(A, b), lengths=lengths, tol=1e-10, max_iter=500)
    assert model.coefficients.shape[-1] == 1  # only the offset: an ordinary GMM
    gmm = tg.GMM(3, 2, dtype=torch.float64).fit(X, lengths=lengths, tol=1e-10, max_iter=500)
    assert model.n_iter_ == gmm.n_iter_ > 10
    # measured: centres 4e-15, covariances 3e-14, weights 2e-16, log-likelihood 1e-15
    assert (model.centres(frames_or_namespace(A, b)) - gmm.means).abs().max() < 1e-12
    assert (model.covariances - gmm.covariances).abs().max() < 1e-12
    assert (model.weights - gmm.weights).abs().max() < 1e-13
    assert abs(model.log_likelihood_history_[-1] - float(gmm.log_likelihood_history_[-1])) < 1e-12


def test_float32_matches_float64_with_few_redundant_task_parameters():
    # 3 demonstrations, 2 frames (one fixed): most task-parameter directions carry only
    # rounding noise, which must not be whitened into huge features in float32
        

    out = {}
    X64, frames64, lengths, t64 = two_frame_demos(torch.float64, M=3, T=40, seed=3)
    for dtype in (torch.float32, torch.float64):
        X, t = X64.to(dtype), t64.to(dtype)
        frames = frames_or_namespace(frames64.A.to(dtype), frames64.b.to(dtype))
        # this PGMM's likelihood peaks near iteration 15 and then falls; float32 and float64 find
        # their best iterate one iteration apart there, so compare the (rising) first 14 iterations
        with pytest.warns(tg.ConvergenceWarning):
            model = PGMM(3, 2, 3).fit(X, frames, lengths=lengths, max_iter=14)
        assert int(model.log_likelihood_history_.argmax()) == 14
        A, b = frames.A[0].clone(), frames.b[0].clone()
        b[1, 1:] += 0.3
        out[dtype], _ = model.regress(t[:, None], frames_or_namespace(A, b), [0], [1, 2])
    assert (out[torch.float32].double() - out[torch.float64]).abs().max() < 1e-3


def test_em_from_random_responsibilities_is_monotone_and_reaches_the_kbins_optimum():
    X, frames, lengths, *_ = _linear_task(noise=0.2)
    ref = PGMM(3, 1, 2, ridge=0.0).fit(X, frames, lengths=lengths, tol=1e-10)
    model = PGMM(3, 1, 2, ridge=0.0).fit(X, frames, lengths=lengths, init="random", seed=0, tol=1e-10, max_iter=300)
    h = model.log_likelihood_history_.double()
    assert model.n_iter_ > 5
    assert (h[1:] - h[:-1]).min() > -1e-9
    assert abs(h[-1] - ref.log_likelihood_history_[-1]) < 1e-6
