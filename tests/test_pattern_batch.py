"""A batch of pattern-gated TP-GMMs (issue 21, item 5): :class:`PatternTPGMM` with ``batch_shape=(B,)``.

Every member of the batch must equal the PatternTPGMM fitted to its data alone (each member stops at
its own iteration); members showing different sets of observation patterns, and the one-model
methods on a batch, are refused.
"""
from __future__ import annotations

import warnings

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.datasets.observation_patterns import observation_pattern_task
from torch_tpgmm.mixtures.observation_patterns import PatternTPGMM

pytestmark = pytest.mark.usefixtures("single_thread")
B = 3
KEYS = ("logits", "means", "raw_scale_tril", "pattern_log_weights", "pattern_counts")


def _stack(tasks):
    """B demonstration sets of the same size -> X (B, N, D), frames (B, N), lengths."""
    fr = tg.Frames(torch.stack([t.frames.A for t in tasks]), torch.stack([t.frames.b for t in tasks]),
                   torch.stack([t.frames.mask for t in tasks]))
    return torch.stack([t.X for t in tasks]), fr, tasks[0].lengths


@pytest.fixture(scope="module")
def data():
    return _stack([observation_pattern_task(2, ("both", "only_a", "none"), 40, random_state=s) for s in range(B)])


def _fit(X, fr, lengths, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        return PatternTPGMM(6, 3, 3, random_state=0, **kw).fit(X, fr, lengths=lengths)


@pytest.mark.parametrize("init, e_step", [("kbins", "thesis"), ("kmeans", "thesis"), ("kbins", "tensor")])
def test_batch_equals_separate_fits(data, init, e_step):
    X, fr, lengths = data
    batch = _fit(X, fr, lengths, init=init, e_step=e_step, batch_shape=(B,))
    singles = [_fit(X[b], fr[b], lengths, init=init, e_step=e_step) for b in range(B)]
    assert batch.n_iter_.tolist() == [s.n_iter_ for s in singles]
    assert len({s.n_iter_ for s in singles}) > 1  # the members stop at different iterations
    for b, s in enumerate(singles):
        assert torch.equal(batch.patterns, s.patterns)
        for k in KEYS:
            assert torch.allclose(getattr(batch, k)[b], getattr(s, k), rtol=0, atol=1e-10), (b, k)
        assert batch.converged_[b] == s.converged_


def test_batch_state_dict_round_trip(data):
    X, fr, lengths = data
    batch = _fit(X, fr, lengths, batch_shape=(B,))
    other = PatternTPGMM(6, 3, 3, batch_shape=(B,), dtype=X.dtype)
    other.load_state_dict(batch.state_dict())
    for k in KEYS + ("patterns",):
        assert torch.equal(getattr(other, k), getattr(batch, k))
    assert batch.pattern_log_weights.shape == (B, batch.patterns.shape[0], 6)


def test_members_with_different_pattern_sets_are_refused_naming_frames(data):
    X, fr, lengths = data
    other = observation_pattern_task(3, ("both", "only_a"), 40, random_state=5)  # same N, no "none" pattern
    X2, fr2, _ = _stack([observation_pattern_task(2, ("both", "only_a", "none"), 40, random_state=0), other])
    with pytest.raises(ValueError, match="frames: the members .* same set of observation patterns"):
        _fit(X2, fr2, lengths, batch_shape=(2,))


def test_batched_log_prob_score_and_gate_equal_each_members(data):
    X, fr, lengths = data
    batch = _fit(X, fr, lengths, batch_shape=(B,))
    singles = [_fit(X[b], fr[b], lengths) for b in range(B)]
    Xq, frq = X.flip(0), tg.Frames(fr.A.flip(0), fr.b.flip(0), fr.mask.flip(0))  # each member scores another's data
    lp, sc = batch.log_prob(Xq, frq), batch.score(Xq, frq)
    masks = torch.tensor([[(i >> j) & 1 for j in range(3)] for i in range(8)], dtype=torch.bool)  # seen and unseen
    mlw = batch.mixing_log_weights(masks.expand(B, 8, 3))
    assert lp.shape == (B, X.shape[1]) and sc.shape == (B,) and mlw.shape == (B, 8, 6)
    for b, s in enumerate(singles):
        ref = s.log_prob(Xq[b], frq[b])
        assert torch.allclose(lp[b], ref, rtol=0, atol=1e-10)
        assert abs(float(sc[b]) - s.score(Xq[b], frq[b])) < 1e-10
        assert torch.allclose(mlw[b], s.mixing_log_weights(masks), rtol=0, atol=1e-10)
        assert torch.allclose(batch.pattern_given_component()[b], s.pattern_given_component(), rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="mask"):
        batch.mixing_log_weights(masks)


def test_batch_refuses_the_one_model_methods_naming_batch_shape(data):
    X, fr, lengths = data
    batch = _fit(X, fr, lengths, batch_shape=(B,))
    calls = [lambda: batch.regress(X[:, :5, :1], fr[:, :5], [0], [1, 2]),
             lambda: batch.product_parameters(fr[:, :5]), lambda: batch.product(fr[:, :5]),
             lambda: batch.predict_proba(X, fr), lambda: batch.refine(X, fr),
             lambda: batch.frame_importance(X[:, :5, :1], fr[:, :5], [0], [1, 2])]
    for call in calls:
        with pytest.raises(ValueError, match="batch_shape"):
            call()
    with pytest.raises(ValueError, match="batch_shape"):
        PatternTPGMM(3, 2, 3, batch_shape=(2, 2))
