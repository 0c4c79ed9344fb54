"""HMM: Baum-Welch (2.1)-(2.10) in log space, forward-variable GMR (2.28)-(2.33)."""
import itertools

import pytest
import torch

from torch_tpgmm.baselines import HMM
from torch_tpgmm.exceptions import ExtrapolationWarning


pytestmark = pytest.mark.usefixtures("single_thread")


def _true_left_right(dtype=torch.float64):
    K, D = 4, 2
    P = torch.tensor([[0.9, 0.1, 0, 0], [0, 0.85, 0.15, 0], [0, 0, 0.9, 0.1], [0, 0, 0, 1.0]], dtype=dtype)
    mu = torch.tensor([[0.0, 0.0], [3.0, 1.0], [6.0, 0.0], [9.0, -1.0]], dtype=dtype)
    cov = torch.stack([torch.tensor([[0.3, 0.1], [0.1, 0.2]]), torch.eye(2) * 0.4,
                       torch.tensor([[0.5, -0.2], [-0.2, 0.3]]), torch.eye(2) * 0.2]).to(dtype)
    pi = torch.tensor([1.0, 0, 0, 0], dtype=dtype)
    return HMM.from_parameters(pi, P, mu, cov, topology="left-right")


def _brute_force_loglik(hmm, x):
    """(2.2) by summing over all state sequences (tiny T only)."""
    K, T = hmm.n_states, x.shape[0]
    lb = torch.distributions.MultivariateNormal(hmm.means, scale_tril=hmm.scale_tril).log_prob(x[:, None, :])
    terms = []
    for seq in itertools.product(range(K), repeat=T):
        v = hmm.log_init[seq[0]] + lb[0, seq[0]]
        for t in range(1, T):
            v = v + hmm.log_transitions[seq[t - 1], seq[t]] + lb[t, seq[t]]
        terms.append(v)
    return torch.logsumexp(torch.stack(terms), 0)


def test_forward_equals_brute_force_sum_over_paths():
    hmm = _true_left_right()
    hmm.log_transitions.copy_(torch.tensor([[0.7, 0.2, 0.1, 0.0], [0.1, 0.6, 0.2, 0.1],
                                            [0.0, 0.3, 0.5, 0.2], [0.25, 0.25, 0.25, 0.25]],
                                           dtype=torch.float64).log())
    hmm.log_init.copy_(torch.tensor([0.4, 0.3, 0.2, 0.1], dtype=torch.float64).log())
    g = torch.Generator().manual_seed(0)
    x = torch.randn(5, 2, generator=g, dtype=torch.float64) * 3 + 3
    ll = hmm.log_likelihood(x)
    assert ll.shape == (1,)
    assert abs(ll.item() - _brute_force_loglik(hmm, x).item()) < 1e-9
    # posteriors sum to one and batched/ragged inputs agree with one-by-one
    x2 = torch.randn(3, 2, generator=g, dtype=torch.float64)
    both = hmm.log_likelihood(torch.cat([x, x2]), lengths=[5, 3])
    assert torch.allclose(both, torch.cat([hmm.log_likelihood(x), hmm.log_likelihood(x2)]))
    gam = hmm.predict_proba(torch.cat([x, x2]), lengths=[5, 3])
    assert gam.shape == (8, 4) and torch.allclose(gam.sum(-1), torch.ones(8, dtype=torch.float64))


def test_baum_welch_monotone_and_recovers_left_right():
    true = _true_left_right()
    g = torch.Generator().manual_seed(1)
    X, S = true.sample(40, 60, random_state=g)
    lengths = [60] * 40
    model = HMM(4, 2, topology="left-right", max_iter=200, tol=1e-10).fit(X.reshape(-1, 2), lengths=lengths)
    h = model.log_likelihood_history_
    assert (h[1:] - h[:-1]).min() > -1e-9, "Baum-Welch must not decrease the likelihood"
    assert (model.means - true.means).abs().max() < 0.15
    # compare with the complete-data estimate from the true state sequences (what EM can
    # at best recover from this sample) and, more loosely, with the generating matrix
    C = torch.zeros(4, 4, dtype=torch.float64)
    C.index_put_((S[:, :-1].reshape(-1), S[:, 1:].reshape(-1)), torch.ones(40 * 59, dtype=torch.float64), accumulate=True)
    P_emp = C / C.sum(-1, keepdim=True)
    assert (model.transitions - P_emp).abs().max() < 0.02
    assert (model.transitions - true.transitions).abs().max() < 0.06
    assert (model.covariances - true.covariances).abs().max() < 0.1
    # the topology is preserved: forbidden transitions stay exactly zero
    assert (model.transitions[~model._allowed()] == 0).all()
    assert model.init_probs[0].item() == pytest.approx(1.0)
    # the fitted model explains held-out data as well as the truth
    Xt, _ = true.sample(20, 60, random_state=g)
    assert model.score(Xt) > true.score(Xt) - 0.02


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ergodic_monotone_and_batched_input(dtype):
    P = torch.tensor([[0.8, 0.1, 0.1], [0.2, 0.7, 0.1], [0.1, 0.2, 0.7]], dtype=dtype)
    mu = torch.tensor([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]], dtype=dtype)
    true = HMM.from_parameters(torch.tensor([0.5, 0.3, 0.2], dtype=dtype), P, mu,
                               torch.eye(2, dtype=dtype).expand(3, 2, 2) * 0.5)
    X, _ = true.sample(10, 80, random_state=torch.Generator().manual_seed(2))
    model = HMM(3, 2, topology="ergodic", init="kmeans", random_state=0, max_iter=100).fit(X)
    h = model.log_likelihood_history_.double()
    slack = 1e-4 if dtype == torch.float32 else 1e-9
    assert (h[1:] - h[:-1]).min() > -slack
    assert model.means.dtype == dtype
    # states are identifiable up to a permutation
    order = torch.cdist(model.means, mu).argmin(0)
    assert sorted(order.tolist()) == [0, 1, 2]
    assert (model.transitions[order][:, order] - P).abs().max() < 0.08


def test_forward_variable_gmr_tracks_the_sequence():
    true = _true_left_right()
    X, S = true.sample(30, 60, random_state=torch.Generator().manual_seed(3))
    model = HMM(4, 2).fit(X.reshape(-1, 2), lengths=[60] * 30)
    x_in = X[0, :, :1]
    mean, cov, h = model.regress(x_in, [0], [1], return_weights=True)
    assert mean.shape == (60, 1) and cov.shape == (60, 1, 1) and h.shape == (60, 4)
    assert torch.allclose(h.sum(-1), torch.ones(60, dtype=torch.float64))
    # (2.33): the first weight is the normalised prior-times-input-density
    lb = torch.distributions.Normal(model.means[:, 0], model.covariances[:, 0, 0].sqrt()).log_prob(x_in[0, 0])
    assert torch.allclose(h[0], torch.softmax(model.log_init + lb, -1), atol=1e-10)
    # (2.32) recursion at t = 1
    lb1 = torch.distributions.Normal(model.means[:, 0], model.covariances[:, 0, 0].sqrt()).log_prob(x_in[1, 0])
    ref = torch.softmax((h[0] @ model.transitions).log() + lb1, -1)
    assert torch.allclose(h[1], ref, atol=1e-10)
    # a left-right model cannot go backwards in its state sequence: the expected state index
    # is (almost) non-decreasing
    idx = (h * torch.arange(4, dtype=h.dtype)).sum(-1)
    assert (idx[1:] - idx[:-1]).min() > -0.05
    assert (cov[..., 0, 0] > 0).all()
    # the other covariance types, batched inputs
    for ct in ("weighted", "weighted_squared"):
        m2, c2 = model.regress(X[:3, :, :1], [0], [1], covariance=ct)
        assert m2.shape == (3, 60, 1) and (c2 > 0).all()
        assert torch.allclose(m2[0], mean)


def test_regress_is_gmr_with_one_state():
    X = torch.randn(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    X[:, 2] += 2 * X[:, 0]
    model = HMM(1, 3).fit(X)
    m, c = model.regress(X[:5, :2], [0, 1], [2])
    S = model.covariances[0]
    mu = model.means[0]
    ref = mu[2] + (X[:5, :2] - mu[:2]) @ torch.linalg.solve(S[:2, :2], S[:2, 2])
    assert torch.allclose(m[:, 0], ref)
    assert torch.allclose(c[:, 0, 0], (S[2, 2] - S[2, :2] @ torch.linalg.solve(S[:2, :2], S[:2, 2])).expand(5))


@pytest.mark.parametrize(
    "call, arg",
    [
        (lambda: HMM(0, 2), "n_states"),
        (lambda: HMM(2, 2, topology="ring"), "topology"),
        (lambda: HMM(2, 2).fit(torch.randn(10, 3)), "X"),
        (lambda: HMM(2, 2).fit(torch.full((10, 2), float("nan"))), "X"),
        (lambda: HMM(2, 2).fit(torch.randn(10, 2), lengths=[4, 4]), "lengths"),
        (lambda: HMM(2, 2).fit(torch.randn(10, 2), lengths=[5, -5, 10]), "lengths"),
        (lambda: HMM(2, 2, init="foo").fit(torch.randn(10, 2)), "init"),
        (lambda: HMM(20, 2).fit(torch.randn(10, 2)), "X"),
        (lambda: HMM(2, 2).fit(torch.randn(10, 2)).regress(torch.randn(4, 2), [0], [1]), "x_in"),
        (lambda: HMM(2, 2).fit(torch.randn(10, 2)).regress(torch.randn(4, 1), [0], [0]), "overlap"),
        (lambda: HMM(2, 2).fit(torch.randn(10, 2)).regress(torch.randn(4, 1), [5], [1]), "input_dims"),
    ],
)
def test_bad_input(call, arg):
    with pytest.raises(ValueError, match=arg):
        call()


def test_no_nan_with_far_away_inputs():
    true = _true_left_right()
    X, _ = true.sample(5, 40, random_state=torch.Generator().manual_seed(5))
    model = HMM(4, 2).fit(X)
    with pytest.warns(ExtrapolationWarning, match="HMM.regress"):
        m, c = model.regress(torch.full((10, 1), 1e3, dtype=torch.float64), [0], [1])
    assert torch.isfinite(m).all() and torch.isfinite(c).all()


def test_left_right_max_jump_topology():
    model = HMM(5, 1, max_jump=2)
    allowed = model._allowed()
    assert allowed.sum().item() == 5 + 4 + 3 and not allowed[0, 3] and allowed[0, 2] and not allowed[2, 1]
    X = torch.cat([torch.randn(20, 1) * 0.1 + k for k in range(5)]).double()
    model.fit(X)
    assert (model.transitions[~allowed] == 0).all()
    assert torch.allclose(model.transitions.sum(-1), torch.ones(5, dtype=torch.float64))
