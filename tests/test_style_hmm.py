"""Style machine (2.11)-(2.13), thesis 2.2.1: a known style machine recovered, reduction to the
library's HMM, the prior M-step against the formulas, positive covariances for any style."""
import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import HMM, StyleHMM
from torch_tpgmm.baselines.style_hmm import prior_m_step

from helpers import at_max_iter, frames_or_namespace, two_frame_demos
pytestmark = pytest.mark.usefixtures("single_thread")

DT = torch.float64


def _machine(seed=0):
    """A known style machine: K = 4 left-right states in 2-D, d = 2 styles; ``W_{i,k}`` scaled
    so that ``Sigma_i + W_i v`` stays positive definite for v in [-1, 1]^2."""
    g = torch.Generator().manual_seed(seed)
    K, D, d = 4, 2, 2
    mu = torch.tensor([[0., 0.], [3., 0.], [3., 3.], [0., 3.]], dtype=DT)
    U = torch.randn(K, D, d, generator=g, dtype=DT) * 0.7
    Sig = 0.1 * torch.eye(D, dtype=DT).expand(K, D, D).clone()
    R = torch.randn(K, D, D, d, generator=g, dtype=DT)
    Rs = (R + R.transpose(1, 2)).permute(0, 3, 1, 2)
    W = (0.04 * Rs / torch.linalg.matrix_norm(Rs, ord=2)[..., None, None]).permute(0, 2, 3, 1)
    P = torch.tensor([[0.95, 0.05, 0, 0], [0, 0.95, 0.05, 0], [0, 0, 0.95, 0.05], [0, 0, 0, 1.]], dtype=DT)
    return mu, U, Sig, W, P, g


def _sample(machine, v, n_seq, T):
    mu, U, Sig, W, P, g = machine
    m = mu + torch.einsum("kde,e->kd", U, v)
    S = Sig + torch.einsum("kdfe,e->kdf", W, v)
    X, _ = HMM.from_parameters(torch.eye(4, dtype=DT)[0], P, m, S).sample(n_seq, T, generator=g)
    return X.reshape(-1, 2)


def _no_frames(N):
    return frames_or_namespace(torch.eye(2, dtype=DT).expand(N, 1, 2, 2), torch.zeros(N, 1, 2, dtype=DT))


@pytest.fixture(scope="module")
def trained():
    machine = _machine()
    S, reps, T = 10, 3, 100
    v_true = torch.rand(S, 2, generator=machine[-1], dtype=DT) * 2 - 1
    X = torch.cat([_sample(machine, v_true[s], reps, T) for s in range(S)])
    labels = [s for s in range(S) for _ in range(reps)]
    model = StyleHMM(4, 1, 2, n_style_dims=2).fit(X, _no_frames(X.shape[0]), lengths=[T] * (S * reps), styles=labels)
    return model, machine, v_true, X, T


def _principal_angles_deg(A, B):
    qa, _ = torch.linalg.qr(A)
    qb, _ = torch.linalg.qr(B)
    return torch.rad2deg(torch.arccos(torch.linalg.svdvals(qa.T @ qb).clamp(max=1.0)))


def test_style_subspace_recovered(trained):
    model, (mu, U, Sig, W, P, _), v_true, X, T = trained
    assert model.n_style_dims_ == 2 and model.styles_.shape == (10, 2)
    true = torch.cat([U.reshape(-1, 2), W.reshape(-1, 2)])  # columns: [vec U_.k; vec W_.k] in theta-space
    learned = torch.cat([model.U.reshape(-1, 2), model.W.reshape(-1, 2)])
    ang = _principal_angles_deg(true, learned)
    assert (ang < 5.0).all(), ang
    # the style-free centre is the machine at the mean training style
    assert (model.means - (mu + U @ v_true.mean(0))).abs().max() < 0.05
    # the learned styles are an affine image of the true ones
    Om = torch.cat([v_true, torch.ones(10, 1, dtype=DT)], -1)
    fit = Om @ torch.linalg.lstsq(Om, model.styles_).solution
    assert (fit - model.styles_).abs().max() < 0.05 * model.styles_.abs().max()


def test_held_out_styles_recovered(trained):
    model, machine, v_true, X, T = trained
    n = 12
    vh = torch.rand(n, 2, generator=machine[-1], dtype=DT) * 2 - 1
    Xh = torch.cat([_sample(machine, vh[s], 1, T) for s in range(n)])
    v_hat = model.estimate_style(Xh, lengths=[T] * n)
    # learned coordinates -> true ones by the training styles' affine map
    Om = torch.cat([model.styles_, torch.ones(10, 1, dtype=DT)], -1)
    to_true = torch.linalg.lstsq(Om, v_true).solution
    pred = torch.cat([v_hat, torch.ones(n, 1, dtype=DT)], -1) @ to_true
    for k in range(2):
        r = torch.corrcoef(torch.stack([pred[:, k], vh[:, k]]))[0, 1]
        assert r > 0.95, (k, r)
    # the estimate is a likelihood maximum: no training style explains a held-out sequence better
    ll = model.log_likelihood(Xh, lengths=[T] * n, style=v_hat)
    for s in range(10):
        assert (ll >= model.log_likelihood(Xh, lengths=[T] * n, style=model.styles_[s]) - 1e-6).all()


def test_reduces_to_hmm_without_priors_and_style():
    X, fr, lengths, t = two_frame_demos(M=4, T=40)
    with at_max_iter():  # tol=0: a fixed 15 iterations on purpose, compared step by step
        s = StyleHMM(4, 2, 3, entropy_prior=0.0, cross_entropy_prior=0.0).fit(X, fr, lengths=lengths, max_iter=15, tol=0)
    with at_max_iter():
        h = HMM(4, 3).fit(X, lengths=lengths, max_iter=15, tol=0)
    hs, hh = (torch.as_tensor(x, dtype=torch.float64) for x in (s.log_likelihood_history_, h.log_likelihood_history_))
    assert hs.shape == hh.shape and (hs - hh).abs().max() < 1e-9
    assert (s.generic_means - h.means).abs().max() < 1e-9
    assert (s.generic_covariances - h.covariances).abs().max() < 1e-9
    assert (s.transitions - h.transitions).abs().max() < 1e-9
    # at v = 0 the style machine is the HMM of its style-free centre
    ref = HMM.from_parameters(s.init_probs, s.transitions, s.means, s.covariances, topology="left-right")
    assert (s.log_likelihood(X, lengths=lengths) - ref.log_likelihood(X, lengths=lengths)).abs().max() < 1e-9
    mean, cov = s.regress(t[:, None], frames_or_namespace(fr.A[0], fr.b[0]), [0], [1, 2], style=torch.zeros(s.n_style_dims_, dtype=DT))
    m2, c2 = ref.regress(t[:, None], [0], [1, 2])
    assert (mean - m2).abs().max() < 1e-9 and (cov - c2).abs().max() < 1e-9


def test_prior_m_step_is_2_12_2_13():
    g = torch.Generator().manual_seed(4)
    N, K, D = 40, 3, 2
    X = torch.randn(N, D, generator=g, dtype=DT)
    R = torch.softmax(torch.randn(N, K, generator=g, dtype=DT), -1)
    mu_ref = torch.randn(K, D, generator=g, dtype=DT)
    A = torch.randn(K, D, D, generator=g, dtype=DT)
    S_ref = A @ A.transpose(-1, -2) + 0.1 * torch.eye(D, dtype=DT)
    Z, Zc, reg = 2.5, 7.0, 1e-3
    mu, cov = prior_m_step(X, R, Z, Zc, reg, mu_ref, S_ref)
    x, r, mr, sr = X.numpy(), R.numpy(), mu_ref.numpy(), S_ref.numpy()
    for i in range(K):  # (2.12)-(2.13) term by term, weighted by the posteriors
        n = r[:, i].sum()
        m_i = (sum(r[t, i] * x[t] for t in range(N)) + Zc * mr[i]) / (n + Zc)
        s_i = sum(r[t, i] * np.outer(x[t] - m_i, x[t] - m_i) for t in range(N))
        s_i = (s_i + Zc * (np.outer(mr[i] - m_i, mr[i] - m_i) + sr[i])) / (n + Z + Zc) + reg * np.eye(D)
        assert np.abs(mu[i].numpy() - m_i).max() < 1e-12
        assert np.abs(cov[i].numpy() - s_i).max() < 1e-12
    # no priors: the Baum-Welch M-step (2.9)-(2.10)
    mu0, cov0 = prior_m_step(X, R, 0.0, 0.0, 0.0)
    from torch_tpgmm.mixtures.gmm import em_m_step

    _, mu1, L1 = em_m_step(X, R, 0.0)
    assert (mu0 - mu1).abs().max() < 1e-12 and (cov0 - L1 @ L1.transpose(-1, -2)).abs().max() < 1e-12


def test_covariances_positive_for_any_style(trained):
    model = trained[0]
    floor = model.min_eig_ratio * torch.linalg.eigvalsh(model.covariances)[:, 0]
    v = torch.tensor([[0.0, 0.0], [1e3, -1e3], [-50.0, 20.0]], dtype=DT)
    _, S = model.style_parameters(v)
    ev = torch.linalg.eigvalsh(S)
    assert (ev[..., 0] >= floor * (1 - 1e-9)).all()
    # a covariance above the floor is untouched
    base = model.covariances + torch.einsum("kdfe,e->kdf", model.W, v[0])
    assert torch.equal(S[0], model.style_parameters(v[0])[1]) and torch.allclose(S[0], base, atol=1e-15)
    assert torch.isfinite(model.log_likelihood(trained[3][:100], style=v[1])).all()


def test_regress_interface_task_parameter_map_and_gradcheck():
    X, fr, lengths, t = two_frame_demos(M=5, T=30)
    m = StyleHMM(3, 2, 3).fit(X, fr, lengths=lengths)
    f0 = frames_or_namespace(fr.A[0], fr.b[0])
    mean, cov = m.regress(t[:, None], f0, [0], [1, 2])
    assert mean.shape == (30, 2) and cov.shape == (30, 2, 2)
    assert torch.isfinite(mean).all() and (torch.linalg.eigvalsh(cov) > 0).all()
    # the adaptation: in a training situation, the map gives (about) that demonstration's style
    assert torch.allclose(m.style_of(f0), m.styles_[0], atol=1e-6 * (1 + m.styles_.abs().max()))
    x = t[::6, None].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: m.regress(x, f0, [0], [1, 2]), (x,))


def test_gradcheck_log_likelihood(trained):
    model, *_ = trained
    X = trained[3][:15].clone().requires_grad_()
    v = model.styles_[2].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x, v: model.log_likelihood(x, style=v), (X, v))


def test_float32():
    X, fr, lengths, t = two_frame_demos(dtype=torch.float32, M=4, T=30)
    m = StyleHMM(3, 2, 3).fit(X, fr, lengths=lengths)
    assert m.U.dtype == torch.float32
    mean, cov = m.regress(t[:, None], frames_or_namespace(fr.A[0], fr.b[0]), [0], [1, 2])
    assert mean.dtype == torch.float32 and torch.isfinite(mean).all()


def test_state_dict_round_trip(trained):
    model, _, _, X, T = trained
    fresh = StyleHMM(4, 1, 2, n_style_dims=2, dtype=DT)
    fresh.load_state_dict(model.state_dict())
    v = model.styles_[:3]
    assert torch.equal(fresh.log_likelihood(X[:3 * T], lengths=[T] * 3, style=v), model.log_likelihood(X[:3 * T], lengths=[T] * 3, style=v))
    x = torch.linspace(0, 3, 8, dtype=DT)[:, None]
    f = _no_frames(1)
    assert torch.equal(fresh.regress(x, f, [0], [1])[0], model.regress(x, f, [0], [1])[0])


def test_bad_input_names_the_argument(trained):
    model, _, _, X, T = trained
    for kwargs, name in (({"topology": "ring"}, "topology"), ({"entropy_prior": -1.0}, "entropy_prior"),
                         ({"cross_entropy_prior": float("nan")}, "cross_entropy_prior"), ({"anneal": 2.0}, "anneal"),
                         ({"min_eig_ratio": 0.0}, "min_eig_ratio"), ({"n_style_dims": -1}, "n_style_dims"),
                         ({"features": "x"}, "features")):
        with pytest.raises(ValueError, match=name):
            StyleHMM(4, 1, 2, **kwargs)
    with pytest.raises(ValueError, match="n_components"):
        StyleHMM(0, 1, 2)
    N = 2 * T
    bad = X[:N].clone()
    bad[5, 1] = float("inf")
    with pytest.raises(ValueError, match="X"):
        StyleHMM(4, 1, 2).fit(bad, _no_frames(N), lengths=[T, T])
    with pytest.raises(ValueError, match="styles"):
        StyleHMM(4, 1, 2).fit(X[:N], _no_frames(N), lengths=[T, T], styles=[0, 1, 2])
    with pytest.raises(ValueError, match="lengths"):
        StyleHMM(4, 1, 2).fit(X[:N], _no_frames(N), lengths=[T, T + 1])
    with pytest.raises(ValueError, match="frames"):
        StyleHMM(4, 1, 2).fit(X[:N], _no_frames(7), lengths=[T, T])
    with pytest.raises(ValueError, match="style"):
        model.log_likelihood(X[:T], style=torch.zeros(3, dtype=DT))
    with pytest.raises(ValueError, match="style"):
        model.regress(X[:5, :1], _no_frames(1), [0], [1], style=torch.tensor([float("nan"), 0.0], dtype=DT))
    with pytest.raises(ValueError, match="frames"):
        StyleHMM(4, 1, 2).regress(X[:5, :1], _no_frames(1), [0], [1])


@pytest.mark.parametrize("cls", [StyleHMM, tg.baselines.ParametricHMM])
def test_ergodic_topology(cls):
    X, fr, lengths, t = two_frame_demos(M=4, T=30)
    # 20 iterations on purpose: the transitions are all still positive (converged, EM drives
    # some of them to 0, which is a legitimate ergodic model but not what this test checks)
    with at_max_iter():
        m = cls(3, 2, 3, topology="ergodic").fit(X, fr, lengths=lengths, max_iter=20)
    assert (m.transitions > 0).all() and torch.allclose(m.transitions.sum(-1), torch.ones(3, dtype=DT))
    mean, cov = m.regress(t[:, None], frames_or_namespace(fr.A[0], fr.b[0]), [0], [1, 2])
    assert torch.isfinite(mean).all() and (torch.linalg.eigvalsh(cov) > 0).all()
