"""Parametric HMM (2.36), thesis 2.2.5: extended Baum-Welch, PGMM as its transition-free case,
recovery of a known generator, the reverse problem (task parameters from a movement)."""
import pytest
import torch

from torch_tpgmm.baselines import HMM, PGMM, ParametricHMM
from torch_tpgmm.exceptions import NotFittedError

from helpers import at_max_iter, fit_phmm, frames_or_namespace, parametric_hmm_data, two_frame_demos
pytestmark = pytest.mark.usefixtures("single_thread")

NOISE = 0.1


def _truth(dtype=torch.float64):
    """K = 4 left-right states in 2-D, means ``mu_bar_i + W_i phi`` with phi in 2-D."""
    g = torch.Generator().manual_seed(1)
    mu_bar = torch.tensor([[0., 0.], [3., 0.], [3., 3.], [0., 3.]], dtype=dtype)
    W = torch.randn(4, 2, 2, generator=g, dtype=dtype) * 0.8
    P = torch.tensor([[0.95, 0.05, 0, 0], [0, 0.95, 0.05, 0], [0, 0, 0.95, 0.05], [0, 0, 0, 1.]], dtype=dtype)
    return mu_bar, W, P, g


def _sample(mu_bar, W, P, phi, T, g):
    """One sequence (T, 2) of the generator at task parameter phi (2,)."""
    cov = NOISE ** 2 * torch.eye(2, dtype=phi.dtype).expand(4, 2, 2)
    h = HMM.from_parameters(torch.eye(4, dtype=phi.dtype)[0], P, mu_bar + W @ phi, cov)
    return h.sample(1, T, generator=g)[0][0]


def _frames_of(phis, T):
    """One frame per datapoint: A = I, b = phi (the task parameter the means depend on)."""
    M = phis.shape[0]
    b = phis.repeat_interleave(T, 0)[:, None, :]
    A = torch.eye(2, dtype=phis.dtype).expand(M * T, 1, 2, 2)
    return frames_or_namespace(A, b)


def _data(M=12, T=80):
    mu_bar, W, P, g = _truth()
    phis = torch.rand(M, 2, generator=g, dtype=torch.float64) * 2 - 1
    X = torch.cat([_sample(mu_bar, W, P, phis[m], T, g) for m in range(M)])
    return X, _frames_of(phis, T), [T] * M, phis, (mu_bar, W, P, g)


@pytest.fixture(scope="module")
def fitted():
    X, fr, lengths, phis, truth = _data()
    return ParametricHMM(4, 1, 2).fit(X, fr, lengths=lengths), X, fr, lengths, phis, truth


def test_baum_welch_is_monotone():
    X, fr, lengths, _, _ = _data(M=6, T=60)
    with at_max_iter():  # tol=0: a fixed 40 iterations on purpose
        m = ParametricHMM(4, 1, 2, ridge=0.0).fit(X, fr, lengths=lengths, init="random", seed=3, max_iter=40, tol=0)
    h = m.log_likelihood_history_.to(torch.float64)
    assert len(h) == 41
    assert (h.diff() >= -1e-12 * h.abs().max()).all(), h.diff().min()
    assert h[-1] > h[0] + 0.5


def test_known_generator_recovered(fitted):
    m, X, fr, lengths, phis, (mu_bar, W, P, _) = fitted
    T = lengths[0]
    first = frames_or_namespace(fr.A[::T], fr.b[::T])  # the frames of each demonstration
    mu = m.centres(first)  # (M, K, D)
    true = mu_bar + torch.einsum("kde,me->mkd", W, phis)
    assert (mu - true).abs().max() < 3 * NOISE
    assert torch.allclose(m.covariances, NOISE ** 2 * torch.eye(2, dtype=X.dtype).expand(4, 2, 2), atol=0.3 * NOISE ** 2)
    assert (m.transitions - P).abs().max() < 0.03
    # (3.10) in raw coordinates: Z~_i [vec(A); b; 1] with A = I, b = phi
    Z = m.raw_coefficients()  # (K, D, q + 1), q = 4 + 2
    om = torch.cat([torch.eye(2, dtype=X.dtype).flatten().expand(len(phis), 4), phis,
                    torch.ones(len(phis), 1, dtype=X.dtype)], -1)
    assert (torch.einsum("kdr,mr->mkd", Z, om) - true).abs().max() < 3 * NOISE


def test_task_parameters_from_an_observed_movement(fitted):
    m, *_, (mu_bar, W, P, g) = fitted
    phi_true = torch.tensor([[0.8, -0.6], [-0.5, -0.9]], dtype=torch.float64)
    X = torch.cat([_sample(mu_bar, W, P, p, 120, g) for p in phi_true])
    phi, Q = m.estimate_task_parameters(X, lengths=[120, 120])
    assert phi.shape == (2, 2) and Q.shape == (2, 6)
    b_hat = Q[:, 4:6]
    rel = (b_hat - phi_true).norm(dim=-1) / phi_true.norm(dim=-1)
    assert (rel < 0.05).all(), rel
    assert torch.allclose(Q[:, :4], torch.eye(2, dtype=Q.dtype).flatten().expand(2, 4), atol=1e-9)
    # the estimate maximises the likelihood: moving it lowers it
    fr = _frames_of(b_hat, 120)
    ll = m.log_likelihood(X, fr, lengths=[120, 120]).sum()
    for delta in ([0.05, 0.0], [0.0, 0.05]):
        fr2 = _frames_of(b_hat + torch.tensor(delta, dtype=Q.dtype), 120)
        assert m.log_likelihood(X, fr2, lengths=[120, 120]).sum() < ll


def test_independent_transitions_equal_pgmm():
    """One state per time slice at the start (k-bins) and no transitions: PGMM exactly."""
    X, fr, lengths, t = two_frame_demos(M=4, T=40)
    with at_max_iter():
        a = ParametricHMM(3, 2, 3, transitions="independent").fit(X, fr, lengths=lengths, max_iter=25, tol=0)
    with at_max_iter():
        b = PGMM(3, 2, 3).fit(X, fr, lengths=lengths, max_iter=25, tol=0)
    ha, hb = (torch.as_tensor(h, dtype=torch.float64) for h in (a.log_likelihood_history_, b.log_likelihood_history_))
    assert ha.shape == hb.shape and (ha - hb).abs().max() < 1e-9
    assert (a.coefficients - b.coefficients).abs().max() < 1e-9
    assert (a.covariances - b.covariances).abs().max() < 1e-9
    assert (a.weights - b.weights).abs().max() < 1e-9
    assert torch.allclose(a.transitions, a.weights.expand(3, 3), atol=1e-12)
    # with tied transitions the HMM likelihood is the mixture's
    assert abs(float(a.score(X, fr, lengths=lengths)) - float(b.score(X, fr))) < 1e-9


def test_regress_interface_and_gradcheck():
    X, fr, lengths, t = two_frame_demos(M=4, T=30)
    m = ParametricHMM(3, 2, 3).fit(X, fr, lengths=lengths)
    f0 = frames_or_namespace(fr.A[0], fr.b[0])
    mean, cov = m.regress(t[:, None], f0, [0], [1, 2])
    assert mean.shape == (30, 2) and cov.shape == (30, 2, 2)
    assert torch.isfinite(mean).all() and (torch.linalg.eigvalsh(cov) > 0).all()
    assert (mean - X[:30, 1:]).norm(dim=-1).mean() < 0.3
    # per-step frames give the same as constant ones when they are constant
    mean2, _ = m.regress(t[:, None], frames_or_namespace(fr.A[:30], fr.b[:30]), [0], [1, 2])
    assert torch.allclose(mean, mean2, atol=1e-10)
    x = t[::6, None].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: m.regress(x, f0, [0], [1, 2]), (x,))


def test_gradcheck_log_likelihood(fitted):
    m, X, fr, lengths, phis, _ = fitted
    T = 12
    x = X[:T].clone().requires_grad_()
    b = fr.b[:T].clone().requires_grad_()
    f = lambda x, b: m.log_likelihood(x, frames_or_namespace(fr.A[:T], b))
    assert torch.autograd.gradcheck(f, (x, b))


def test_float32():
    X, fr, lengths, t = two_frame_demos(dtype=torch.float32, M=4, T=30)
    m = ParametricHMM(3, 2, 3).fit(X, fr, lengths=lengths)
    assert m.coefficients.dtype == torch.float32
    mean, cov = m.regress(t[:, None], frames_or_namespace(fr.A[0], fr.b[0]), [0], [1, 2])
    assert mean.dtype == torch.float32 and torch.isfinite(mean).all()


def test_state_dict_round_trip(fitted):
    m, X, fr, lengths, *_ = fitted
    fresh = ParametricHMM(4, 1, 2, dtype=torch.float64)
    fresh.load_state_dict(m.state_dict())
    assert torch.equal(fresh.log_likelihood(X, fr, lengths=lengths), m.log_likelihood(X, fr, lengths=lengths))
    assert torch.equal(fresh.transitions, m.transitions)
    f0 = frames_or_namespace(fr.A[0], fr.b[0])
    x = torch.linspace(0, 3, 10, dtype=X.dtype)[:, None]
    assert torch.equal(fresh.regress(x, f0, [0], [1])[0], m.regress(x, f0, [0], [1])[0])


def test_bad_input_names_the_argument(fitted):
    m, X, fr, lengths, *_ = fitted
    for kwargs, name in (({"topology": "ring"}, "topology"), ({"transitions": "none"}, "transitions"),
                         ({"max_jump": 0}, "max_jump"), ({"ridge": -1.0}, "ridge")):
        with pytest.raises(ValueError, match=name):
            ParametricHMM(4, 1, 2, **kwargs)
    with pytest.raises(ValueError, match="n_components"):
        ParametricHMM(0, 1, 2)
    bad = X.clone()
    bad[3, 0] = float("nan")
    with pytest.raises(ValueError, match="X"):
        ParametricHMM(4, 1, 2).fit(bad, fr, lengths=lengths)
    with pytest.raises(ValueError, match="lengths"):
        ParametricHMM(4, 1, 2).fit(X, fr, lengths=[5, 7])
    with pytest.raises(ValueError, match="frames"):
        ParametricHMM(4, 1, 2).fit(X, frames_or_namespace(fr.A[:10], fr.b[:10]), lengths=lengths)
    with pytest.raises(ValueError, match="init"):
        ParametricHMM(4, 1, 2).fit(X, fr, lengths=lengths, init="nope")
    with pytest.raises(NotFittedError, match="not fitted"):  # a model never fitted (core-em's NotFittedError)
        ParametricHMM(4, 1, 2).regress(X[:5, :1], frames_or_namespace(fr.A[0], fr.b[0]), [0], [1])
    with pytest.raises(ValueError, match="x_in"):
        m.regress(torch.full((4, 1), float("nan"), dtype=X.dtype), frames_or_namespace(fr.A[0], fr.b[0]), [0], [1])
    with pytest.raises(ValueError, match="frames"):
        m.regress(X[:5, :1], frames_or_namespace(fr.A[:3], fr.b[:3]), [0], [1])
    with pytest.raises(ValueError, match="X"):
        m.estimate_task_parameters(X[:, :1])


def test_both_hmm_models_in_the_comparison_harness():
    from torch_tpgmm.experiments import comparison as C

    X, frames, lengths, t = two_frame_demos(M=4, T=30)
    demos = list(X.split(lengths))
    start = torch.tensor([0, 30, 60, 90])
    A, b = frames.A[start], frames.b[start]
    methods = {k: v for k, v in C.default_methods(3, include_hmm_models=True).items()
               if k in ("parametric HMM", "style machine")}
    assert len(methods) == 2
    res = C.compare(demos, A, b, A, b, methods=methods, n_timing=1, leave_one_out=False)
    for r in res.rows:
        assert not r["errors"], (r["method"], r["errors"][:2])
        assert r["rms_train"] < 0.3, r["method"]


def test_task_parameters_of_the_training_demonstrations():
    """The reverse problem with rotated, translated frames: each demonstration's own features."""
    X, fr, lengths, t = two_frame_demos(M=4, T=30)
    m = ParametricHMM(3, 2, 3).fit(X, fr, lengths=lengths)
    phi, Q = m.estimate_task_parameters(X, lengths=lengths)
    Qt = torch.cat([fr.A.flatten(-2), fr.b], -1).flatten(-2)[::30]
    f = m._feat(Qt)
    assert (phi - f).norm(dim=-1).max() < 0.01 * f.norm(dim=-1).min()
    assert (phi - m.demo_features_).abs().max() < 0.01


def test_history_is_the_driver_convention():
    """The history is a tensor with the initial parameters' value first and one entry per
    iteration; ``score`` of the returned model is its maximum."""
    X, fr, lengths = parametric_hmm_data()
    m = fit_phmm(X, fr, 4, lengths=lengths, max_iter=40, tol=1e-10)
    h = m.log_likelihood_history_
    assert torch.is_tensor(h) and h.shape == (m.n_iter_ + 1,)
    assert m.best_log_likelihood_.item() == h.max().item()
    assert m.score(X, fr, lengths=lengths).item() == pytest.approx(h.max().item(), rel=1e-12)
