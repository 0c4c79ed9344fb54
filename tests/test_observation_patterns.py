"""Behaviour that depends on which frames are observed (issue 23, item 1): :class:`PatternTPGMM`.

One model learned from demonstrations where frames A and B present go via both, only A goes to
A, none stays put, reproduces all three in new situations; the thesis's model on the same
demonstrations does not stay put (so the test can fail). The gate is checked against its
formula (P3), its limits (alpha -> inf is the thesis's model), and the unseen-pattern rules.
"""
from __future__ import annotations

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.datasets.observation_patterns import (observation_pattern_ground_truth, observation_pattern_task,
                                                       sample_observation_pattern_situations)
from torch_tpgmm.mixtures.observation_patterns import PatternTPGMM

from helpers import F64, fit_pattern_tpgmm, fit_tpgmm_quiet

pytestmark = pytest.mark.usefixtures("single_thread")
STAY_PUT = 0.03  # "stay put": within this distance of the start for the whole reproduction (the sweeping task's 3 cm)
PASS = 0.02     # passing through an object's origin
ALLOCATION = {(0, 1, 2): 6, (0, 1): 5, (0,): 1}


@pytest.fixture(scope="module")
def demos():
    return observation_pattern_task(5, ("both", "only_a", "none"), 100, random_state=0)


@pytest.fixture(scope="module")
def gated(demos):
    return fit_pattern_tpgmm(demos.X, demos.frames, demos.lengths, 12, components_per_pattern=ALLOCATION)


def _reproduce(model, behaviour, n=10, seed=9):
    sit = sample_observation_pattern_situations(n, torch.Generator().manual_seed(seed))
    X, fr = observation_pattern_ground_truth(sit, behaviour, 100)
    with torch.no_grad():
        mu = torch.stack([model.regress(X[k, :, :1], fr[k], [0], [1, 2])[0] for k in range(n)])
    return mu, sit


def test_one_model_reproduces_the_three_behaviours(gated):
    mu, sit = _reproduce(gated, "both")
    assert float((mu - sit["a_pos"][:, None]).norm(dim=-1).amin(1).max()) < PASS
    assert float((mu[:, -1] - sit["b_pos"]).norm(dim=-1).max()) < PASS
    mu, sit = _reproduce(gated, "only_a")
    assert float((mu[:, -1] - sit["a_pos"]).norm(dim=-1).max()) < PASS
    mu, _ = _reproduce(gated, "none")
    start = torch.zeros(2, dtype=F64)  # the robot frame's origin, where every demonstration starts
    excursion = (mu - start).norm(dim=-1).amax(1)  # (10,): the farthest each reproduction goes from the start
    assert float(excursion.max()) < STAY_PUT  # success_rate["new_both_missing"] = 1.0 on this synthetic task


def test_the_thesis_model_does_not_stay_put(demos):
    tp = fit_tpgmm_quiet(demos.X, demos.frames, 12, lengths=demos.lengths, max_iter=100)
    mu, _ = _reproduce(tp, "none")
    assert float(mu.norm(dim=-1).amax(1).min()) > 10 * STAY_PUT  # the average movement (Fig. 4.9)


def test_gate_is_the_smoothed_pattern_share_of_the_responsibilities(demos):
    """(P3) at EM's fixed point: pi_{i|s} = (n_{i,s} + alpha pi_bar_i) / (N_s + alpha), with n_{i,s} from the
    model's responsibilities (predict_proba: the gated E-step (P2)). With the tensor E-step EM is exact (and
    monotone), so at convergence (tol 1e-9) the M-step reproduces the gate it started from."""
    gated = fit_pattern_tpgmm(demos.X, demos.frames, demos.lengths, 12, components_per_pattern=ALLOCATION,
                              e_step="tensor", tol=1e-9)
    assert gated.converged_
    with torch.no_grad():
        gamma = gated.predict_proba(demos.X, demos.frames)  # (N, K): the tensor E-step, the model's own
    pats, inverse = torch.unique(demos.frames.mask, dim=0, return_inverse=True)
    torch.testing.assert_close(pats, gated.patterns)
    onehot = torch.nn.functional.one_hot(inverse, pats.shape[0]).to(F64)
    n_is = onehot.t() @ gamma  # (S, K)
    N_s = onehot.sum(0)
    pooled = gamma.mean(0)
    a = gated.pattern_prior
    expected = (n_is + a * pooled) / (N_s[:, None] + a)
    torch.testing.assert_close(gated.pattern_log_weights.exp(), expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(gated.pattern_counts, N_s)
    # a component never used under a pattern keeps a small non-zero weight (the Dirichlet prior)
    assert float(gated.pattern_log_weights.exp().min()) > 0
    rho = gated.pattern_given_component()  # p(s | i): each component's distribution over the patterns
    torch.testing.assert_close(rho.sum(-1), torch.ones(12, dtype=F64))


def test_log_prob_is_the_gated_mixture(demos, gated):
    """Rows of pattern s: log p = that of a TP-GMM with the priors pi_{.|s} (built by from_parameters)."""
    X, fr = demos.X, demos.frames
    with torch.no_grad():
        lp = gated.log_prob(X, fr)
        for s in range(gated.patterns.shape[0]):
            rows = (fr.mask == gated.patterns[s]).all(-1)
            plain = tg.TPGMM.from_parameters(gated.pattern_log_weights[s].exp(), gated.means, gated.covariances)
            torch.testing.assert_close(lp[rows], plain.log_prob(X[rows], fr[rows]))


def test_infinite_prior_is_the_thesis_model(demos):
    kw = dict(init="random", random_state=3, max_iter=40, tol=0.0)
    tp = fit_tpgmm_quiet(demos.X, demos.frames, 6, lengths=demos.lengths, **kw)
    pt = fit_pattern_tpgmm(demos.X, demos.frames, demos.lengths, 6, pattern_prior=1e15, **kw)
    torch.testing.assert_close(pt.means, tp.means, atol=1e-8, rtol=0)
    torch.testing.assert_close(pt.pattern_log_weights.exp(), tp.weights.detach().expand(3, 6), atol=1e-8, rtol=0)


def test_unseen_pattern_rules(gated, demos):
    only_b = torch.tensor([True, False, True])  # never demonstrated
    both = torch.tensor([True, True, True])
    s_both = int(torch.nonzero((gated.patterns == both).all(-1)))
    torch.testing.assert_close(gated.mixing_log_weights(only_b), gated.pattern_log_weights[s_both])  # its superset
    pooled = fit_pattern_tpgmm(demos.X, demos.frames, demos.lengths, 12, unseen="pooled",
                               components_per_pattern=ALLOCATION)
    torch.testing.assert_close(pooled.mixing_log_weights(only_b), pooled.log_weights)
    seen = gated.patterns[0]
    torch.testing.assert_close(gated.mixing_log_weights(seen), gated.pattern_log_weights[0])


def test_moving_frames_switch_behaviour_and_state_dict_round_trip(gated):
    """A frame that disappears during the reproduction switches the gate at that step; a fresh model
    loaded from the state_dict gives the same reproduction."""
    sit = sample_observation_pattern_situations(1, torch.Generator().manual_seed(4))
    X, fr = observation_pattern_ground_truth(sit, "both", 100)
    mask = torch.ones(100, 3, dtype=torch.bool)
    mask[60:, 2] = False
    frames = fr[0].with_mask(mask)
    t = X[0, :, :1]
    with torch.no_grad():
        mu, cov, h = gated.regress(t, frames, [0], [1, 2], return_weights=True)
        mu_a, _, h_a = gated.regress(t[60:], frames[60:], [0], [1, 2], return_weights=True)
    torch.testing.assert_close(mu[60:], mu_a)
    torch.testing.assert_close(h[60:], h_a)
    fresh = PatternTPGMM(12, 3, 3, dtype=F64)
    fresh.load_state_dict(gated.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(fresh.regress(t, frames, [0], [1, 2])[0], mu)


def test_bad_arguments(demos):
    with pytest.raises(ValueError, match="pattern_prior"):
        PatternTPGMM(4, 3, 3, pattern_prior=-1.0)
    with pytest.raises(ValueError, match="unseen"):
        PatternTPGMM(4, 3, 3, unseen="nearest")
    with pytest.raises(ValueError, match="components_per_pattern"):
        fit_pattern_tpgmm(demos.X, demos.frames, demos.lengths, 6, components_per_pattern={(0, 1, 2): 6})
    with pytest.raises(ValueError, match="n_components"):
        fit_pattern_tpgmm(demos.X, demos.frames, demos.lengths, 2)
