"""The Fig. 3.6 comparison harness (torch_tpgmm.experiments.comparison)."""
import math

import pytest
import torch

from torch_tpgmm.datasets import load_pbdlib
from torch_tpgmm.experiments import comparison as C

from helpers import find_fixtures_dir, two_frame_demos


pytestmark = pytest.mark.usefixtures("single_thread")


def _fixtures():
    return find_fixtures_dir()  # tests/data, part of the clone


def _methods(K=3):
    return C.default_methods(K)  # the library's EM defaults: every fit of these tests converges


def test_harness_on_synthetic_demos_without_fixtures():
    X, frames, lengths, t = two_frame_demos(M=4, T=40)
    demos = list(X.split(lengths))
    start = torch.tensor([0, 40, 80, 120])
    A, b = frames.A[start], frames.b[start]
    new_A = torch.cat([A[:2], A[2:] * 1.0])
    new_b = b.clone()
    new_b[2:, 1, 1:] += 5.0  # far away: extrapolation
    res = C.compare(demos, A, b, new_A, new_b, methods=_methods(), n_timing=1)
    assert res.n_interp == 2 and res.n_extrap == 2
    table = res.table()
    assert table.count("| ") >= len(res.rows) + 1 and math.isfinite(res.demo_score)
    for r in res.rows:
        assert not r["errors"], r["errors"]
        for key in ("rms", "rms_train", "loglik", "loglik_train", "step_us", "latency_ms", "score_interp", "score_extrap"):
            assert math.isfinite(r[key]), (r["method"], key)
        assert r["rms_train"] < 0.5


def test_task_reference_and_interpolation_split():
    folder = _fixtures()
    data = load_pbdlib("Data02", folder)
    assert len(data["demos"]) == 4 and data["A"].shape == (4, 2, 3, 3)
    ref = C.TaskReference.from_demos(data["demos"], data["A"], data["b"], [1, 2])
    # frame 1 (the start) dominates at the beginning, frame 2 (the target) at the end
    assert ref.dominant[0] == 0 and ref.dominant[-1] == 1
    # a demonstration scores well against its own situation
    for m in range(4):
        assert ref.score(data["demos"][m][:, 1:], data["A"][m], data["b"][m]) < 0.15
    # path mode ignores timing: a demonstration scores (near) zero against its own path
    # shape in its own situation only up to the demonstrations' spread, never more than time mode
    for m in range(4):
        sp = ref.score(data["demos"][m][:, 1:], data["A"][m], data["b"][m], mode="path")
        st = ref.score(data["demos"][m][:, 1:], data["A"][m], data["b"][m], mode="time")
        assert sp <= st + 1e-12
    with pytest.raises(ValueError, match="mode"):
        ref.score(data["demos"][0][:, 1:], data["A"][0], data["b"][0], mode="dtw")
    # taskParams2/3: the first 10 situations are inside the demonstrated range, the last 10 outside
    for f in ("taskParams2", "taskParams3"):
        A, b = data["new"][f]
        mask = C.interpolation_mask(A, b, data["A"], data["b"])
        assert mask[:10].all() and not mask[10:].any()


def test_harness_on_data02_fast():
    folder = _fixtures()
    methods = C.default_methods(3, include_gpr_marginal_likelihood=True)
    res = C.run_data02(folder, n_components=3, n_timing=1, methods=methods)
    print("\n" + res.table())
    rows = {r["method"]: r for r in res.rows}
    assert res.n_interp == 20 and res.n_extrap == 20
    for name, r in rows.items():
        assert not r["errors"], (name, r["errors"][:2])
        for key in ("rms", "rms_train", "loglik_train", "step_us", "score_interp", "score_extrap"):
            assert math.isfinite(r[key]), (name, key)
        assert r["rms_train"] < 0.2, name
    # the thesis's qualitative finding (3.2.2): the frame-based products extrapolate far
    # better than the standard PGMM, whose centres only move linearly with the parameters
    assert rows["multi-streams GMR"]["score_extrap"] < rows["standard PGMM"]["score_extrap"]
    if "TP-GMM" in rows:
        assert rows["TP-GMM"]["score_extrap"] < rows["standard PGMM"]["score_extrap"]
        # against the GPR database with marginal-likelihood hyper-parameters (the check as it was);
        # with the thesis's extrapolation-chosen (leave-one-out) hyper-parameters the database
        # extrapolates Data02 about as well as TP-GMM (measured: 0.261 vs 0.266, docs/pizza.md)
        assert rows["TP-GMM"]["score_extrap"] < rows["GPR + GMM database (marginal likelihood)"]["score_extrap"]


def test_bad_input():
    X, frames, lengths, t = two_frame_demos(M=2, T=20)
    demos = list(X.split(lengths))
    with pytest.raises(ValueError, match="demos"):
        C.compare(demos[:1], frames.A[:1], frames.b[:1])
    with pytest.raises(ValueError, match="A"):
        C.compare(demos, frames.A[:3], frames.b[:3])
    with pytest.raises(ValueError, match="score_mode"):
        C.compare(demos, frames.A[[0, 20]], frames.b[[0, 20]], score_mode="dtw")


def test_step_time_vs_frames_runs():
    rows = C.step_time_vs_frames(n_frames=(2, 3), T=30, n_timing=1)
    assert [r["P"] for r in rows] == [2, 3]
    assert all(r["tpgmm_us"] > 0 and r["multistream_us"] > 0 and math.isfinite(r["ratio"]) for r in rows)


class _FakeDMP:
    """Stands in for a DMP-based baseline: replays the mean demonstration."""

    def __init__(self, n_frames, n_features):
        self.D = n_features

    def fit(self, X, frames, *, lengths, dt):
        self.mean = torch.stack(list(X.split(lengths))).mean(0)
        return self

    def rollout(self, frames, n_steps, dt):
        return self.mean[:n_steps]


def test_rollout_adapter_for_dmp_baselines():
    X, frames, lengths, t = two_frame_demos(M=3, T=25)
    demos = list(X.split(lengths))
    start = torch.tensor([0, 25, 50])
    methods = {"fake DMP": lambda P, D: C._RolloutAdapter(_FakeDMP, P, D, 0.04, {})}
    res = C.compare(demos, frames.A[start], frames.b[start], frames.A[start], frames.b[start], methods=methods, n_timing=1)
    r = res.rows[0]
    assert not r["errors"] and math.isfinite(r["rms"]) and math.isnan(r["loglik"])
    assert "n/a" in res.table()


def test_harness_with_the_dmp_baselines_when_present():
    folder = _fixtures()
    data = load_pbdlib("Data02", folder)
    t = data["demos"][0][:, 0]
    methods = {k: v for k, v in C.default_methods(3, include_dmp=True, dt=float(t[1] - t[0])).items() if "DMP" in k}
    A, b = data["new"]["taskParams2"]
    res = C.compare(data["demos"], data["A"], data["b"], A[:12], b[:12], methods=methods, n_timing=1,
                    leave_one_out=False)
    for r in res.rows:
        assert not r["errors"], (r["method"], r["errors"][:2])
        assert r["rms_train"] < 0.1 and math.isnan(r["loglik_train"]) and math.isfinite(r["score_interp"])


def test_default_methods_are_the_thesis_four():
    """The names of Fig. 3.6's four methods; the GPR database chooses its GP for extrapolation
    (leave-one-out), the marginal-likelihood variant only on request."""
    from torch_tpgmm.baselines import GPRTrajectoryDatabase

    m = C.default_methods(3)
    assert tuple(m) == C.THESIS_METHODS
    gpr = m["GPR + GMM database"](2, 3)
    assert isinstance(gpr, GPRTrajectoryDatabase) and gpr.hyperparameters == "leave_one_out"
    extra = C.default_methods(3, include_gpr_marginal_likelihood=True)
    assert extra["GPR + GMM database (marginal likelihood)"](2, 3).hyperparameters == "marginal_likelihood"
    assert tuple(extra)[:4] == C.THESIS_METHODS
