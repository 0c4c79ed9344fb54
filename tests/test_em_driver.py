"""The EM driver's rules on every mixture: best iterate, stopping, ConvergenceWarning,
n_init restarts, the history convention; BIC/AIC against scikit-learn."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import HMM, PGMM
from torch_tpgmm.datasets.synthetic import reaching_task
from torch_tpgmm.datasets.via_points import via_point_task

from helpers import fit_tpgmm, make_demos_txy, moving_frames_txy


def _quiet(f, *a, **k):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        return f(*a, **k)


def test_exceptions_exported():
    from torch_tpgmm.exceptions import ConvergenceWarning, NotFittedError

    assert tg.ConvergenceWarning is ConvergenceWarning and issubclass(ConvergenceWarning, UserWarning)
    assert tg.NotFittedError is NotFittedError and issubclass(NotFittedError, ValueError)


# ------------------------------------------------------------------ score == max(history)
def _fits():
    """(name, fitted model, score of the returned model) on every fixture and task at hand."""
    X, lengths = make_demos_txy(vary_amplitude=False)
    out = []
    g = tg.GMM(5, 3).fit(X, lengths=lengths)
    out.append(("GMM", g, g.score(X)))
    phase = torch.linspace(0, 4 * math.pi, 400, dtype=torch.float64)
    Xw = torch.stack([phase % (2 * math.pi), torch.sin(phase)], -1)
    w = tg.WrappedGMM(4, 2, periods=[2 * math.pi, 0]).fit(Xw)
    out.append(("WrappedGMM", w, w.score(Xw)))
    h = HMM(5, 3).fit(X, lengths=lengths)
    out.append(("HMM", h, h.score(X, lengths=lengths)))
    readme = reaching_task(n_demos=6, n_steps=200, moving=True)  # the README example
    for e_step in ("thesis", "tensor"):
        t = tg.TPGMM(6, 2, 3).fit(readme.X, readme.frames, lengths=readme.lengths, e_step=e_step, max_iter=300)
        out.append((f"TPGMM README {e_step}", t, t.score(readme.X, readme.frames) if e_step == "thesis" else None))
    via = via_point_task()
    t = tg.TPGMM(6, 3, 3).fit(via.X, via.frames, lengths=via.lengths)
    out.append(("TPGMM via-point", t, t.score(via.X, via.frames)))
    small = reaching_task(n_demos=6, n_steps=100, moving=True)
    p = PGMM(4, 2, 3).fit(small.X, small.frames, lengths=small.lengths)
    out.append(("PGMM", p, p.score(small.X, small.frames)))
    return out


@pytest.fixture(scope="module")
def fits():
    return _fits()


def test_score_of_returned_model_is_the_best_of_the_history(fits):
    for name, m, score in fits:
        h = m.log_likelihood_history_
        assert h.shape == (m.n_iter_ + 1,), name
        assert m.converged_ is True, name
        assert float(m.best_log_likelihood_) == float(h.max()) == float(m.lower_bound_), name
        if score is not None:  # (the tensor E-step's history is its own objective, not the product likelihood)
            assert float(score) == pytest.approx(float(h.max()), rel=1e-12, abs=1e-12), name


def test_readme_example_returns_its_peak(fits):
    """The README example's likelihood peaks and then falls (the thesis E-step): the fit stops
    on the no-improvement rule and hands back the peak (4.615), not the last iterate."""
    name, m, score = next(f for f in fits if f[0] == "TPGMM README thesis")
    h = m.log_likelihood_history_
    best = int(h.argmax())
    assert float(h[-1]) < float(h[best]) - 1e-3
    assert m.n_iter_ == best + 20  # default n_iter_no_change
    assert float(score) == pytest.approx(4.6152, abs=1e-4)


def test_large_tpgmm_p8_d7_k20_returns_its_best():
    g = torch.Generator().manual_seed(0)
    M, T, P, D = 10, 100, 8, 7
    Q, _ = torch.linalg.qr(torch.randn(M, P, D, D, generator=g, dtype=torch.float64))
    b = torch.randn(M, P, D, generator=g, dtype=torch.float64)
    X = torch.randn(M * T, D, generator=g, dtype=torch.float64).cumsum(0) * 0.05
    fr = tg.Frames(Q, b)
    m = _quiet(tg.TPGMM(20, P, D).fit, X, fr, lengths=[T] * M, max_iter=15)
    h = m.log_likelihood_history_
    assert float(m.score(X, fr, lengths=[T] * M)) == pytest.approx(float(h.max()), rel=1e-12)


# ------------------------------------------------------------------ stopping and warnings
def test_convergence_warning_at_max_iter_and_not_when_converged():
    X, lengths = make_demos_txy(vary_amplitude=False)
    with pytest.warns(tg.ConvergenceWarning, match="max_iter=3"):
        g = tg.GMM(5, 3).fit(X, lengths=lengths, max_iter=3)
    assert g.converged_ is False and g.n_iter_ == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error", tg.ConvergenceWarning)
        g = tg.GMM(5, 3).fit(X, lengths=lengths, max_iter=500)
        assert g.converged_ is True
        tg.GMM(5, 3).fit(X, lengths=lengths, max_iter=0)  # no iteration asked: no warning
    with pytest.warns(tg.ConvergenceWarning, match="of 2 models"):
        tg.GMM(5, 3, batch_shape=(2,)).fit(torch.stack([X, X + 1]), lengths=lengths, max_iter=2)


def test_n_iter_no_change_rule_on_a_falling_likelihood():
    """Closed-form check of the rule on the driver with a scripted likelihood sequence."""
    from torch_tpgmm.mixtures.em import run_em

    seq = [0.0, 1.0, 2.0, 1.5, 1.4, 1.3, 1.2, 2.5, 2.4, 2.3, 2.2, 2.1]

    def e_step(p):
        return torch.tensor(seq[int(p[0])], dtype=torch.float64), p

    def m_step(p):
        return (p[0] + 1,)

    r = run_em((torch.tensor(0),), e_step, m_step, max_iter=11, tol=1e-3, n_iter_no_change=4)
    assert r.history.tolist() == seq[:7] and bool(r.converged) and int(r.n_iter) == 6  # 4 without improvement
    assert int(r.params[0]) == 2 and float(r.best_log_likelihood) == 2.0
    r = run_em((torch.tensor(0),), e_step, m_step, max_iter=11, tol=1e-3, n_iter_no_change=5)
    assert int(r.params[0]) == 7 and float(r.best_log_likelihood) == 2.5 and not bool(r.converged)  # max_iter
    r = run_em((torch.tensor(0),), e_step, m_step, max_iter=11, tol=2.0, n_iter_no_change=50)
    assert int(r.n_iter) == 1  # |1 - 0| < 2: stationary by scikit-learn's rule


def test_options_are_validated_before_the_model_changes():
    X, lengths = make_demos_txy(vary_amplitude=False)
    g = tg.GMM(5, 3, dtype=torch.float32)
    for kw in (dict(n_init=0), dict(n_iter_no_change=0), dict(tol=-1.0), dict(tol=float("nan")),
               dict(max_iter=-1), dict(reg_covar=float("inf"))):
        with pytest.raises(ValueError, match=next(iter(kw))):
            g.fit(X, **kw)
    assert g.dtype == torch.float32  # a refused fit leaves the model as it was


# ------------------------------------------------------------------ restarts
def test_n_init_keeps_the_best_restart():
    """The driver keeps the run of the highest best log-likelihood (scripted runs), and on a
    GMM the first of n_init restarts is the n_init = 1 fit, so more restarts never end lower."""
    from torch_tpgmm.mixtures.em import fit_em

    peaks = iter([1.0, 3.0, 2.0])

    def init():
        return (torch.tensor(next(peaks), dtype=torch.float64),)

    def e_step(p):
        return p[0], p

    r = fit_em(init, e_step, lambda p: (p[0] - 1,), n_init=3, max_iter=5, tol=1e-6, n_iter_no_change=1)
    assert float(r.best_log_likelihood) == 3.0 and float(r.params[0]) == 3.0
    X, _ = make_demos_txy(vary_amplitude=False)
    one = _quiet(tg.GMM(6, 3).fit, X, init="random", seed=0, max_iter=30)
    four = _quiet(tg.GMM(6, 3).fit, X, init="random", seed=0, n_init=4, max_iter=30)
    assert float(four.best_log_likelihood_) > float(one.best_log_likelihood_) + 1e-6  # (measured: a better restart)
    assert float(four.score(X)) == pytest.approx(float(four.best_log_likelihood_), rel=1e-12)


def test_n_init_on_a_batch_picks_per_member():
    X, _ = make_demos_txy(vary_amplitude=False)
    Xb = torch.stack([X, X * 2 + 1])
    b = _quiet(tg.GMM(6, 3, batch_shape=(2,)).fit, Xb, init="random", seed=1, n_init=3, max_iter=20)
    assert b.best_log_likelihood_.shape == (2,)
    torch.testing.assert_close(b.score(Xb), b.best_log_likelihood_, rtol=1e-12, atol=1e-12)


def test_n_init_for_tpgmm_hmm_pgmm():
    task = reaching_task(n_demos=4, n_steps=60, moving=True)
    one = _quiet(tg.TPGMM(4, 2, 3).fit, task.X, task.frames, init="random", seed=0, max_iter=30)
    many = _quiet(tg.TPGMM(4, 2, 3).fit, task.X, task.frames, init="random", seed=0, n_init=3, max_iter=30)
    assert float(many.best_log_likelihood_) >= float(one.best_log_likelihood_)
    X, lengths = make_demos_txy(vary_amplitude=False)
    h = _quiet(HMM(4, 3, topology="ergodic").fit, X, lengths=lengths, init="random", seed=0, n_init=2, max_iter=20)
    assert float(h.score(X, lengths=lengths)) == pytest.approx(float(h.log_likelihood_history_.max()), rel=1e-12)
    p = _quiet(PGMM(3, 2, 3).fit, task.X, task.frames, init="random", seed=0, n_init=2, max_iter=20)
    assert float(p.score(task.X, task.frames)) == pytest.approx(float(p.log_likelihood_history_.max()), rel=1e-12)


# ------------------------------------------------------------------ BIC / AIC
def test_bic_aic_match_sklearn_on_the_same_parameters():
    sk = pytest.importorskip("sklearn.mixture")
    X, lengths = make_demos_txy(vary_amplitude=False)
    g = tg.GMM(4, 3).fit(X, lengths=lengths)
    ref = sk.GaussianMixture(4, covariance_type="full")
    ref.weights_ = g.weights.detach().numpy()
    ref.means_ = g.means.detach().numpy()
    ref.covariances_ = g.covariances.detach().numpy()
    ref.precisions_cholesky_ = np.linalg.cholesky(np.linalg.inv(ref.covariances_)).astype(np.float64)
    Xn = X.numpy()
    assert float(g.bic(X)) == pytest.approx(ref.bic(Xn), rel=1e-12)
    assert float(g.aic(X)) == pytest.approx(ref.aic(Xn), rel=1e-12)
    assert g.n_parameters == ref._n_parameters()
    # batched: one value per model
    gb = tg.GMM(4, 3, batch_shape=(2,)).fit(torch.stack([X, X]), lengths=lengths)
    assert gb.bic(torch.stack([X, X])).shape == (2,)


def test_tpgmm_bic_aic_closed_form():
    task = reaching_task(n_demos=4, n_steps=60, moving=True)
    t = tg.TPGMM(4, 2, 3).fit(task.X, task.frames, lengths=task.lengths)
    N, k = task.X.shape[0], 3 + 2 * 4 * (3 + 6)
    assert t.n_parameters == k
    s = float(t.score(task.X, task.frames))
    assert float(t.bic(task.X, task.frames)) == pytest.approx(-2 * N * s + k * math.log(N), rel=1e-12)
    assert float(t.aic(task.X, task.frames)) == pytest.approx(-2 * N * s + 2 * k, rel=1e-12)


def test_thesis_e_step_returns_its_best_iterate():
    """Where the thesis E-step's likelihood falls (frames moving at every step, K = 4), the
    fit hands back exactly the parameters of a fit stopped at its best iteration, with and
    without the no-improvement stop; ``score`` is the history's maximum."""
    X, lengths = make_demos_txy(4, 60, vary_amplitude=False)
    fr = moving_frames_txy(X.shape[0], 2, seed=1)

    def fit(max_iter, n_iter_no_change=100):
        return _quiet(fit_tpgmm, X, fr, 4, lengths=lengths, max_iter=max_iter, n_iter_no_change=n_iter_no_change)

    free, stopped = fit(30), fit(30, n_iter_no_change=1)
    assert stopped.converged_ and not free.converged_
    for m in (free, stopped):
        h = m.log_likelihood_history_
        best = int(h.argmax())
        assert 0 < best < len(h) - 1 and float(h[-1]) < float(h[best])  # the likelihood does fall in this case
        at_best = fit(best)
        assert torch.equal(m.means, at_best.means) and torch.equal(m.raw_scale_tril, at_best.raw_scale_tril)
        assert m.best_log_likelihood_.item() == h.max().item()
        assert m.score(X, fr, lengths=lengths).item() == pytest.approx(h.max().item(), rel=1e-12)
