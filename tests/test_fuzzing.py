"""Issue 21, item 6: bad input answered everywhere.

``tests/fuzzing.py`` calls 47 public entry points with bad values of each argument (``None``,
strings, NaN, Inf, the other float dtype, complex, empty, one dimension too many or too few,
a wrong last size, out-of-range and non-integer dimension selections, bad frames, bad
hyperparameters); each call must raise a ``ValueError``/``TypeError`` naming the argument or
succeed with a finite result. Target: at most 2 % unclear errors and no NaN returned silently.
"""
import math
import warnings

import pytest
import torch

import fuzzing
import torch_tpgmm as tg
from torch_tpgmm.core import gaussian


@pytest.fixture(scope="module")
def fuzzed():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fuzzing.run()


def test_every_valid_call_succeeds(fuzzed):
    assert fuzzed["baseline_failures"] == []
    assert fuzzed["n_entries"] >= 40 and len(fuzzed["calls"]) >= 1000


def test_at_most_two_percent_unclear_and_no_silent_nan(fuzzed):
    calls, counts = fuzzed["calls"], fuzzed["counts"]
    bad = [c for c in calls if c[3] in ("unclear", "nan")]
    assert counts["nan"] == 0, [c for c in bad if c[3] == "nan"]
    assert counts["unclear"] <= 0.02 * len(calls), bad[:20]


def test_the_classifier_can_fail():
    """The fuzzer's verdicts on known cases: a raw torch error is unclear, a message without
    the argument's name is unclear, a NaN result is flagged, a named ValueError is clear."""
    fx = None

    def raw(fx, x):
        return torch.zeros(2) @ torch.zeros(3)

    def unnamed(fx, x):
        raise ValueError("something is wrong")

    def named(fx, x):
        raise ValueError("x: something is wrong")

    def nan(fx, x):
        return torch.tensor([math.nan])

    assert fuzzing.classify(raw, fx, dict(x=1), "x")[0] == "unclear"
    assert fuzzing.classify(unnamed, fx, dict(x=1), "x")[0] == "unclear"
    assert fuzzing.classify(named, fx, dict(x=1), "x")[0] == "clear"
    assert fuzzing.classify(nan, fx, dict(x=1), "x")[0] == "nan"


def test_the_named_cases_of_the_issue():
    """The cases issue 21 lists: the functional API with NumPy arrays, lists or None, mixed
    dtypes, an infinite covariance in ``condition``, ``Frames.identity`` with bad sizes."""
    L = torch.eye(2, dtype=torch.float64)
    with pytest.raises(TypeError, match="x:"):
        gaussian.log_prob([1.0, 2.0], torch.zeros(2, dtype=torch.float64), L)
    with pytest.raises(ValueError, match="mean: dtype"):
        gaussian.log_prob(torch.zeros(2, dtype=torch.float64), torch.zeros(2), L)
    cov = torch.eye(3, dtype=torch.float64)
    cov[2, 2] = math.inf
    with pytest.raises(ValueError, match="covariance"):
        gaussian.condition(torch.zeros(3, dtype=torch.float64), cov, torch.zeros(4, 1, dtype=torch.float64), [0], [1, 2])
    with pytest.raises(ValueError, match="n_frames"):
        tg.Frames.identity(3, n_frames=-1)
    with pytest.raises(ValueError, match="dim"):
        tg.Frames.identity(None)
    # NumPy arrays are converted
    import numpy as np
    out = gaussian.log_prob(np.zeros(2), np.zeros(2), np.eye(2))
    assert torch.isfinite(out)
