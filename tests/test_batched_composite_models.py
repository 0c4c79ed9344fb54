"""A batch of style machines, phase TP-GMMs or multi-stream GMRs (``batch_shape``) fitted in one
call equals the separate fits; the methods that take one model refuse a batch naming ``batch_shape``.

**StyleHMM.** Stage 1 (the generic Baum-Welch) runs the EM driver on the batch (each member stops
on its own, an int ``random_state`` seeds every member's own generator); stages 2-3 and the
task-parameter map follow for every member at once. Each member has its own style dimension d;
the batch holds the largest and a member's directions beyond its own are zero. So member ``i``
must equal the fit of its data alone: the same ``n_iter_``, history and parameters to 1e-10
(the same arithmetic on differently shaped tensors). Measured (``max_relative_difference``,
recorded as a test property): 1e-13. The style map's intercept is compared as part of the
whole map: it is zero to rounding (the styles are centred), so its own relative error is
meaningless. With ``features="raw"`` and frames whose ``A`` never changes the task-parameter
features have constant columns whose least squares is determined by the ridge alone (condition
number ~1/ridge), where a batched product's rounding (1e-15) grows to 1e-7 in the map: not a
batching error, so not a case here (as PGMM's note in ``tests/test_batched_baselines.py``).
"""
from __future__ import annotations

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import StyleHMM

from helpers import make_demos_txy, quiet_max_iter, rel_err

pytestmark = pytest.mark.usefixtures("single_thread")
F64 = torch.float64
B = 3


def _style_data(B=B, M=5, T=20):
    """X (B, M T, 3) (seeds 0 .. B-1), frames (B, N, 2) constant per demonstration, lengths."""
    X = torch.stack([make_demos_txy(M, T, seed=s)[0] for s in range(B)])
    g = torch.Generator().manual_seed(0)
    b = torch.randn(B, M, 2, 3, generator=g, dtype=F64).repeat_interleave(T, 1)
    A = torch.eye(3, dtype=F64).expand(B, M * T, 2, 3, 3).clone()
    return X, tg.Frames(A, b), [T] * M


def _member_frames(fr, i):
    return tg.Frames(fr.A[i], fr.b[i])


STYLE_CASES = {
    "kbins-left-right-own-style-dims": dict(style_variance=0.9),
    "kmeans-seeded-two-style-dims": dict(init="kmeans", random_state=3, n_style_dims=2),
    "random-n_init-ergodic-labels": dict(init="random", random_state=1, n_init=2, topology="ergodic"),
}
STYLE_PARAMS = ("init_probs", "transitions", "means", "covariances", "generic_means", "generic_covariances",
                "style_means_", "style_covariances_")


@pytest.mark.parametrize("case", list(STYLE_CASES))
def test_batched_style_hmm_equals_separate_fits(case, record_property):
    X, fr, L = _style_data()
    styles = [0, 0, 1, 1, 2] if case.endswith("labels") else None
    kw = dict(max_iter=30, tol=1e-6, style_iter=10, dtype=F64, **STYLE_CASES[case])
    with quiet_max_iter():
        batch = StyleHMM(3, 2, 3, batch_shape=(B,), **kw).fit(X, fr, lengths=L, styles=styles)
    assert batch.means.shape == (B, 3, 3) and batch.n_iter_.shape == (B,)
    assert len(set(batch.n_iter_.tolist())) > 1, "the case should mix members stopping at different iterations"
    worst, dims = 0.0, []
    for i in range(B):
        with quiet_max_iter():
            single = StyleHMM(3, 2, 3, **kw).fit(X[i], _member_frames(fr, i), lengths=L, styles=styles)
        assert single.n_iter_ == int(batch.n_iter_[i]) and single.converged_ == bool(batch.converged_[i])
        torch.testing.assert_close(batch.log_likelihood_history_[:single.n_iter_ + 1, i],
                                   single.log_likelihood_history_, atol=1e-10, rtol=0)
        d = single.n_style_dims_
        dims.append(d)
        for name in STYLE_PARAMS:
            worst = max(worst, rel_err(getattr(batch, name)[i], getattr(single, name)))
        worst = max(worst, rel_err(batch.U[i][..., :d], single.U), rel_err(batch.W[i][..., :d], single.W),
                    rel_err(batch.styles_[i][:, :d], single.styles_),
                    rel_err(batch.style_map[i][:d], single.style_map))
        # beyond the member's own style dimension: zero directions, zero coordinates
        assert bool((batch.U[i][..., d:] == 0).all() and (batch.W[i][..., d:] == 0).all())
        assert bool((batch.styles_[i][:, d:] == 0).all() and (batch.style_map[i][d:] == 0).all())
    record_property("n_iter", batch.n_iter_.tolist())
    record_property("style_dims", dims)
    record_property("max_relative_difference", worst)
    assert batch.n_style_dims_ == max(dims)
    if case.endswith("own-style-dims"):
        assert len(set(dims)) > 1, "the case should mix members of different style dimensions"
    assert worst < 1e-10


def test_batched_style_hmm_refuses_bad_input_and_single_model_methods():
    X, fr, L = _style_data(B=2, M=4, T=20)
    for bad in ("2", (0,)):
        with pytest.raises(ValueError, match="batch_shape"):
            StyleHMM(3, 2, 3, batch_shape=bad)
    m = StyleHMM(3, 2, 3, batch_shape=(2,), dtype=F64, max_iter=3)
    with pytest.raises(ValueError, match="^X"):
        m.fit(X[0], _member_frames(fr, 0), lengths=L)
    with pytest.raises(ValueError, match="^frames"):
        m.fit(X, _member_frames(fr, 0), lengths=L)
    with pytest.raises(ValueError, match="lengths"):
        m.fit(X, fr, lengths=[7])
    with quiet_max_iter():
        m.fit(X, fr, lengths=L)
    one = _member_frames(fr, 0)
    v = torch.zeros(m.n_style_dims_, dtype=F64)
    for call in (lambda: m.regress(X[0, :20, :1], one[:20], [0], [1, 2]), lambda: m.style_of(one),
                 lambda: m.hmm(v), lambda: m.log_likelihood(X[0], lengths=L), lambda: m.style_parameters(v),
                 lambda: m.estimate_style(X[0], lengths=L)):
        with pytest.raises(ValueError, match="batch_shape"):
            call()


def test_batched_style_hmm_state_round_trip():
    X, fr, L = _style_data(B=2, M=4, T=20)
    with quiet_max_iter():
        m = StyleHMM(3, 2, 3, batch_shape=(2,), dtype=F64, max_iter=3).fit(X, fr, lengths=L)
    fresh = StyleHMM(3, 2, 3, batch_shape=(2,), dtype=F64)
    fresh.load_state_dict(m.state_dict())
    for k, v in m.state_dict().items():
        if torch.is_tensor(v):
            assert torch.equal(fresh.state_dict()[k], v), k


# ====================================================================== PhaseTPGMM
def _reach(start, goal, T):
    """A minimum-jerk reach from start to goal with a sideways bump: (T, 2)."""
    s = torch.linspace(0, 1, T, dtype=F64)[:, None]
    d = goal - start
    n = torch.stack([-d[1], d[0]]) / d.norm()
    return start + (10 * s**3 - 15 * s**4 + 6 * s**5) * d + 0.3 * torch.sin(torch.pi * s) * n


def _phase_member(seed, M=4):
    """One member's M noisy reaches of lengths 30, 40, ... and their start and goal frames."""
    g = torch.Generator().manual_seed(seed)
    demos, A, b = [], [], []
    for m in range(M):
        st = torch.randn(2, generator=g, dtype=F64)
        gl = st + torch.tensor([2.0, 0.5], dtype=F64) + 0.5 * torch.randn(2, generator=g, dtype=F64)
        T = 30 + 10 * m
        demos.append(_reach(st, gl, T) + 0.02 * torch.randn(T, 2, generator=g, dtype=F64))
        v = (gl - st) / (gl - st).norm()
        R = torch.stack([v, torch.stack([-v[1], v[0]])], -1)
        A.append(torch.stack([R, R]))
        b.append(torch.stack([st, gl]))
    return demos, torch.stack(A), torch.stack(b)


PHASE_CASES = {
    "kbins-thesis": dict(),
    "kmeans-seeded-tensor": dict(init="kmeans", random_state=2, e_step="tensor"),
    "random-n_init": dict(init="random", random_state=1, n_init=2),
}


@pytest.mark.parametrize("case", list(PHASE_CASES))
def test_batched_phase_tpgmm_equals_separate_fits(case, record_property):
    from torch_tpgmm.dmp.tp import PhaseTPGMM

    members = [_phase_member(s) for s in range(B)]
    demos = [torch.stack([mem[0][m] for mem in members]) for m in range(4)]  # (B, T_m, 2)
    A, b = torch.stack([mem[1] for mem in members]), torch.stack([mem[2] for mem in members])
    kw = dict(max_iter=60, dtype=F64, **PHASE_CASES[case])
    batch = PhaseTPGMM(3, 2, 2, batch_shape=(B,), **kw).fit(demos, A, b, dt=0.01)
    mean, cov = batch.reproduce(A[:, 0], b[:, 0], 25, 0.01)
    assert mean.shape == (B, 25, 2) and cov.shape == (B, 25, 2, 2)
    assert len(set(batch.tp.n_iter_.tolist())) > 1, "the case should mix members stopping at different iterations"
    worst = 0.0
    for i, (d_i, A_i, b_i) in enumerate(members):
        single = PhaseTPGMM(3, 2, 2, **kw).fit(d_i, A_i, b_i, dt=0.01)
        assert single.tp.n_iter_ == int(batch.tp.n_iter_[i])
        torch.testing.assert_close(batch.tp.log_likelihood_history_[:single.tp.n_iter_ + 1, i],
                                   single.tp.log_likelihood_history_, atol=1e-10, rtol=0)
        assert float(single.tau) == float(batch.tau)
        m1, c1 = single.reproduce(A_i[0], b_i[0], 25, 0.01)
        worst = max([worst, rel_err(mean[i], m1), rel_err(cov[i], c1)]
                    + [rel_err(getattr(batch.tp, n)[i], getattr(single.tp, n)) for n in ("weights", "means",
                                                                                         "covariances")])
    record_property("n_iter", batch.tp.n_iter_.tolist())
    record_property("max_relative_difference", worst)
    assert worst < 1e-10


def test_batched_phase_tpgmm_refuses_bad_input():
    from torch_tpgmm.dmp.tp import PhaseTPGMM

    d0, A0, b0 = _phase_member(0, M=2)
    with pytest.raises(ValueError, match="batch_shape"):
        PhaseTPGMM(3, 2, 2, batch_shape=(2, 2))
    m = PhaseTPGMM(3, 2, 2, batch_shape=(2,), dtype=F64, max_iter=2)
    with pytest.raises(ValueError, match="demos"):
        m.fit(d0, A0.expand(2, -1, -1, -1, -1), b0.expand(2, -1, -1, -1), dt=0.01)  # a member's demos
    demos = [y.expand(2, -1, -1) for y in d0]
    with pytest.raises(ValueError, match="^A"):
        m.fit(demos, A0, b0, dt=0.01)  # one member's frames


# ====================================================================== MultiStreamGMR
def _multistream_data(per_point=True):
    """X (B, N, 3), frames (B, N, 2) (moving) or (B,) (each member's first step), lengths."""
    from torch_tpgmm.datasets.synthetic import reaching_task

    ds = [reaching_task(n_demos=3, n_steps=25, moving=True, random_state=s) for s in range(B)]
    A, b = torch.stack([d.frames.A for d in ds]), torch.stack([d.frames.b for d in ds])
    fr = tg.Frames(A, b) if per_point else tg.Frames(A[:, 0], b[:, 0])
    return torch.stack([d.X for d in ds]), fr, ds[0].lengths


MULTISTREAM_CASES = {
    # name: (K, per-point frames, hyperparameters)
    "kbins-moving-frames": (3, True, dict()),
    "kmeans-seeded-fixed-frames": (3, False, dict(init="kmeans", random_state=3)),
    "components-per-frame-random-diag": ((2, 3), True, dict(init="random", random_state=1,
                                                            covariance_type="diag")),
    "temporal-hmm": (3, True, dict(temporal=True, max_iter=20)),
}


@pytest.mark.parametrize("case", list(MULTISTREAM_CASES))
def test_batched_multistream_equals_separate_fits(case, record_property):
    from torch_tpgmm.baselines import MultiStreamGMR

    K, per_point, options = MULTISTREAM_CASES[case]
    X, fr, L = _multistream_data(per_point)
    kw = {**dict(max_iter=40, tol=1e-4, dtype=F64), **options}
    with quiet_max_iter():
        batch = MultiStreamGMR(K, 2, 3, batch_shape=(B,), **kw).fit(X, fr, lengths=L)
    Kmax = K if isinstance(K, int) else max(K)
    assert batch.means.shape == (B, 2, Kmax, 3)
    n_iter = torch.stack([m.n_iter_.reshape(B, -1) for m in batch.gmms], -1).reshape(B, -1)  # (B, P)
    assert len(set(n_iter.reshape(-1).tolist())) > 1, "the case should mix mixtures stopping at different iterations"
    x_in = X[0, :25, :1]  # shared query; the first demonstration's frames (moving) or the fixed ones
    query = tg.Frames(fr.A[:, :25], fr.b[:, :25]) if per_point else fr
    if options.get("temporal"):
        with pytest.raises(ValueError, match="batch_shape"):
            batch.regress(x_in, query, [0], [1, 2])
    else:
        mean, cov, mu_g, cov_g = batch.regress(x_in, query, [0], [1, 2], return_frames=True)
        assert mean.shape == (B, 25, 2) and mu_g.shape == (B, 25, 2, 2)
    worst = 0.0
    for i in range(B):
        fi = _member_frames(fr, i)
        with quiet_max_iter():
            single = MultiStreamGMR(K, 2, 3, **kw).fit(X[i], fi, lengths=L)
        if not options.get("temporal"):
            ref = single.regress(x_in, _member_frames(query, i), [0], [1, 2], return_frames=True)
            worst = max([worst] + [rel_err(got[i], want) for got, want in zip((mean, cov, mu_g, cov_g), ref)])
        n_single = torch.tensor([n for m in single.gmms for n in torch.as_tensor(m.n_iter_).reshape(-1).tolist()])
        assert torch.equal(n_iter[i], n_single)
        for name in ("weights", "means", "covariances"):
            worst = max(worst, rel_err(getattr(batch, name)[i], getattr(single, name)))
        torch.testing.assert_close(batch.data_range_[i], single.data_range_, atol=0, rtol=0)
    record_property("n_iter", n_iter.tolist())
    record_property("max_relative_difference", worst)
    assert worst < 1e-10


def test_batched_multistream_refuses_bad_input_and_single_model_methods():
    from torch_tpgmm.baselines import MultiStreamGMR

    X, fr, L = _multistream_data()
    with pytest.raises(ValueError, match="batch_shape"):
        MultiStreamGMR(3, 2, 3, batch_shape=(0,))
    m = MultiStreamGMR(3, 2, 3, batch_shape=(B,), dtype=F64, max_iter=3)
    with pytest.raises(ValueError, match="^X"):
        m.fit(X[0], _member_frames(fr, 0), lengths=L)
    with pytest.raises(ValueError, match="^frames"):
        m.fit(X, _member_frames(fr, 0), lengths=L)
    with quiet_max_iter():
        m.fit(X, fr, lengths=L)
    one = _member_frames(fr, 0)
    with pytest.raises(ValueError, match="batch_shape"):
        m.score_frames(X[0], one)
    for bad in (one[:25], tg.Frames(fr.A[:2, :25], fr.b[:2, :25])):  # one member's frames, too few members
        with pytest.raises(ValueError, match="^frames"):
            m.regress(X[0, :25, :1], bad, [0], [1, 2])
