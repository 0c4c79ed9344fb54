"""A batch of TP-GMMs (``TPGMM(..., batch_shape=(B,))``, many skills at once) equals B separate fits.

Each skill of the batch must equal the fit of its own data and frames alone: the same ``n_iter_``
and ``converged_`` (each skill stops on its own and is frozen from then on), the same history and
parameters to 1e-10 relative in float64 (measured: 0 to 3e-13). TP-GMR, the score and the
spring-damper reproduction of the batch equal those of the separate models; batched TP-GMR passes
``gradcheck`` in float64.
"""
from __future__ import annotations

import pytest
import torch
from torch.autograd import gradcheck

import torch_tpgmm as tg
from torch_tpgmm.dynamics import SpringDamperSystem

from helpers import quiet_max_iter, skill_batch

pytestmark = pytest.mark.usefixtures("single_thread")
F64 = torch.float64
B = 4


def _masked(fr):
    """Some frames unseen in some demonstrations of some skills (mixed masked / unmasked skills)."""
    m = fr.mask.clone()
    m[1, 0, 1] = False
    m[3, 2, 0] = False
    return tg.Frames(fr.A, fr.b, m)


CASES = {
    # name: (data builder, constructor options)
    "thesis-per-demo-masked": (lambda: _with(_masked, skill_batch(B)), dict(e_step="thesis")),
    "tensor-per-demo-masked": (lambda: _with(_masked, skill_batch(B)), dict(e_step="tensor")),
    "thesis-fixed": (lambda: _with(lambda f: tg.Frames(f.A[:, 0], f.b[:, 0]), skill_batch(B)), dict()),
    "thesis-kmeans-seeded": (lambda: skill_batch(B), dict(init="kmeans", random_state=3)),
    "thesis-random-n_init": (lambda: skill_batch(B), dict(init="random", random_state=3, n_init=2)),
    "tensor-per-point": (lambda: skill_batch(B, per_point=True), dict(e_step="tensor")),
    "thesis-per-point": (lambda: skill_batch(B, per_point=True), dict(e_step="thesis")),
}


def _with(f, data):
    X, fr, L = data
    return X, f(fr), L


def _rel(a, b):
    return float((a - b).abs().max() / b.abs().max())


@pytest.mark.parametrize("case", list(CASES))
def test_batch_of_skills_equals_separate_fits(case, record_property):
    make, options = CASES[case]
    X, fr, L = make()
    kw = dict(max_iter=150, tol=1e-8, dtype=F64, **options)
    with quiet_max_iter():
        batch = tg.TPGMM(3, 2, 3, batch_shape=(B,), **kw).fit(X, fr, lengths=L)
    assert batch.means.shape == (B, 2, 3, 3) and batch.n_iter_.shape == (B,)
    assert len(set(batch.n_iter_.tolist())) > 1, "the case should mix skills stopping at different iterations"
    worst = 0.0
    for b in range(B):
        with quiet_max_iter():
            single = tg.TPGMM(3, 2, 3, **kw).fit(X[b], fr[b], lengths=L)
        assert single.n_iter_ == int(batch.n_iter_[b]) and single.converged_ == bool(batch.converged_[b])
        for name in ("weights", "means", "covariances"):
            worst = max(worst, _rel(getattr(batch, name)[b], getattr(single, name)))
        n = single.n_iter_ + 1
        torch.testing.assert_close(batch.log_likelihood_history_[:n, b], single.log_likelihood_history_,
                                   atol=1e-10, rtol=0)
        torch.testing.assert_close(batch.reference_b[b], single.reference_b, atol=1e-12, rtol=0)
    record_property("max_relative_difference", worst)
    assert worst < 1e-10


def test_float32_batch_equals_separate_fits():
    X, fr, L = skill_batch(3, dtype=torch.float32)
    kw = dict(max_iter=60, tol=1e-5, dtype=torch.float32)
    with quiet_max_iter():
        batch = tg.TPGMM(3, 2, 3, batch_shape=(3,), **kw).fit(X, fr, lengths=L)
        for b in range(3):
            single = tg.TPGMM(3, 2, 3, **kw).fit(X[b], fr[b], lengths=L)
            assert single.n_iter_ == int(batch.n_iter_[b])
            torch.testing.assert_close(batch.means[b], single.means, atol=1e-5, rtol=1e-5)


@pytest.fixture(scope="module")
def fitted():
    X, fr, L = skill_batch(B)
    with quiet_max_iter():
        batch = tg.TPGMM(3, 2, 3, batch_shape=(B,), max_iter=60, dtype=F64).fit(X, fr, lengths=L)
        singles = [tg.TPGMM(3, 2, 3, max_iter=60, dtype=F64).fit(X[b], fr[b], lengths=L) for b in range(B)]
    return batch, singles, X, fr, L


def _query_frames(fr, L, kind):
    """Query frames of each skill's first demonstration: moving (B, T), shared (T,), fixed per skill (B,)."""
    T = L[0]
    per_step = fr[:, 0]  # (B,) frames of demo 0, fixed over its steps
    if kind == "fixed":
        return per_step
    A = per_step.A.unsqueeze(1).expand(B, T, 2, 3, 3).clone()
    bb = per_step.b.unsqueeze(1).expand(B, T, 2, 3).clone()
    bb[..., 1, 1:] += torch.linspace(0, 0.3, T, dtype=F64)[None, :, None]  # the goal moves
    moving = tg.Frames(A, bb)
    return moving if kind == "moving" else moving[0]


@pytest.mark.parametrize("kind", ["moving", "shared", "fixed"])
def test_batched_tpgmr_equals_separate_tpgmr(fitted, kind):
    batch, singles, X, fr, L = fitted
    q = _query_frames(fr, L, kind)
    t = torch.linspace(0, 1, L[0], dtype=F64)[:, None]
    mean, cov, h = batch.regress(t, q, [0], [1, 2], return_weights=True)
    assert mean.shape == (B, L[0], 2) and cov.shape == (B, L[0], 2, 2) and h.shape == (B, L[0], 3)
    for b, single in enumerate(singles):
        qb = q if kind == "shared" else q[b]
        m1, c1, h1 = single.regress(t, qb, [0], [1, 2], return_weights=True)
        torch.testing.assert_close(mean[b], m1, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(cov[b], c1, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(h[b], h1, atol=1e-10, rtol=1e-10)


def test_batched_score_equals_separate_scores(fitted):
    batch, singles, X, fr, L = fitted
    s = batch.score(X, fr, lengths=L)
    assert s.shape == (B,)
    for b, single in enumerate(singles):
        assert abs(float(s[b]) - single.score(X[b], fr[b], lengths=L)) < 1e-10


class _Regress(torch.nn.Module):
    """TP-GMR of a batched model as a module's forward, so ``functional_call`` can swap its parameters."""

    def __init__(self, model, A):
        super().__init__()
        self.m, self.A = model, A

    def forward(self, t, bq):
        return self.m.regress(t, tg.Frames(self.A, bq), [0], [1, 2])


def test_batched_tpgmr_gradcheck(fitted):
    """w.r.t. the inputs, the frames' origins and every skill's local centres and Cholesky tensor."""
    batch, _, X, fr, L = fitted
    q = _query_frames(fr, L, "moving")[:, :3]
    t = torch.linspace(0, 1, 3, dtype=F64)[:, None].expand(B, 3, 1).clone().requires_grad_(True)
    bq = q.b.clone().requires_grad_(True)
    means = batch.means.detach().clone().requires_grad_(True)
    raw = batch.raw_scale_tril.detach().clone().requires_grad_(True)
    wrapper = _Regress(batch, q.A)

    def f(t, bq, means, raw):
        return torch.func.functional_call(wrapper, {"m.means": means, "m.raw_scale_tril": raw}, (t, bq))

    assert gradcheck(f, (t, bq, means, raw), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_batched_rollout_equals_separate_rollouts(fitted):
    """The reproduction loop (3.15) of B skills in one call (one batched TP-GMR, one closed loop)."""
    batch, singles, X, fr, L = fitted
    q = _query_frames(fr, L, "moving")
    rng = (0.5, 500.0)
    sys_b = SpringDamperSystem(batch, n_inputs=1, kP=100.0, precision_range=rng)
    roll = sys_b.rollout(L[0], 0.01, q)
    assert roll.x.shape == (B, L[0], 2)
    for b, single in enumerate(singles):
        r1 = SpringDamperSystem(single, n_inputs=1, kP=100.0, precision_range=rng).rollout(L[0], 0.01, q[b])
        torch.testing.assert_close(roll.x[b], r1.x, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(roll.stiffness[b], r1.stiffness, atol=1e-8, rtol=1e-10)


def test_save_load_and_from_parameters_keep_the_batch(fitted, tmp_path):
    batch, singles, X, fr, L = fitted
    batch.save(tmp_path / "skills.pt")
    loaded = tg.TPGMM.load(tmp_path / "skills.pt")
    again = tg.TPGMM.from_parameters(batch.weights.detach(), batch.means.detach(), batch.covariances.detach())
    assert loaded.batch_shape == again.batch_shape == (B,)
    t = torch.linspace(0, 1, 5, dtype=F64)[:, None]
    ref = singles[2].regress(t, fr[2, 0], [0], [1, 2])[0]
    for m in (loaded, again):
        torch.testing.assert_close(m.regress(t, fr[:, 0], [0], [1, 2])[0][2], ref, atol=1e-10, rtol=1e-10)


def test_batch_refuses_what_takes_one_model(fitted):
    batch, _, X, fr, L = fitted
    with pytest.raises(ValueError, match="batch_shape"):
        batch.refine(X, fr, lengths=L, steps=1)
    with pytest.raises(ValueError, match="batch_shape"):
        tg.TPGMM(2, 2, 3, batch_shape=(2, 2))
    with pytest.raises(ValueError, match="frames"):
        tg.TPGMM(2, 2, 3, batch_shape=(3,), dtype=F64).fit(X[:3], fr[:2], lengths=L)
    with pytest.raises(ValueError, match="X"):
        tg.TPGMM(2, 2, 3, batch_shape=(3,), dtype=F64).fit(X[0], fr[:3], lengths=L)
