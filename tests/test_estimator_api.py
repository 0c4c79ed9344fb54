"""The one estimator API of every model: refused calls change nothing, ``save`` of an unfitted
model refuses, scores are floats, ``set_params`` semantics, the extrapolation warning of ``regress``.

Each property is checked on every model that has it, against the model's own state before the
call (``state_dict`` compared bit for bit, dtype, hyperparameters): a refused call must leave the
model exactly as it was, whatever it was asked.
"""
from __future__ import annotations

import inspect
import math
import warnings

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import (DMPGPR, GPRTrajectoryDatabase, HMM, MultiStreamGMR, ParametricDMP,
                                   ParametricHMM, PGMM, StyleHMM)
from torch_tpgmm.datasets.synthetic import reaching_task
from torch_tpgmm.exceptions import ExtrapolationWarning, NotFittedError

pytestmark = [pytest.mark.usefixtures("single_thread"),
              pytest.mark.filterwarnings("ignore::torch_tpgmm.exceptions.ConvergenceWarning")]
F32, F64 = torch.float32, torch.float64


def _task(dtype=F32):
    d = reaching_task(n_demos=4, n_steps=40, moving=False)
    return d.X.to(dtype), tg.Frames(d.frames.A.to(dtype), d.frames.b.to(dtype)), d.lengths


def _periodic(dtype=F32):
    phase = torch.linspace(0, 4 * math.pi, 160, dtype=F64)
    return torch.stack([phase % (2 * math.pi), torch.sin(phase)], -1).to(dtype)


def _snapshot(m):
    """Everything a refused call must leave alone: tensors of the state_dict (cloned), the extra
    state's plain data, the hyperparameters, the fitted flag."""
    tensors, plain = {}, {}
    for k, v in m.state_dict().items():
        if torch.is_tensor(v):
            tensors[k] = v.detach().clone()
        else:
            plain[k] = repr(v)
    return tensors, plain, repr(m.get_params()), m.is_fitted


def _unchanged(m, snap):
    tensors, plain, params, fitted = snap
    now = m.state_dict()
    assert set(now) == set(tensors) | set(plain)
    for k, v in tensors.items():
        assert now[k].dtype == v.dtype and torch.equal(now[k], v), k
    for k, v in plain.items():
        assert repr(now[k]) == v, k
    assert repr(m.get_params()) == params and m.is_fitted == fitted


# every model, fitted on float32 data: (name, fitted model, its fit arguments (float32), a regress call)
def _fitted_models():
    X, fr, L = _task()
    Xw = _periodic()
    dt = float(X[1, 0] - X[0, 0])
    out = [
        ("GMM", tg.GMM(3, 3, max_iter=30).fit(X, lengths=L), (X,), dict(lengths=L)),
        ("WrappedGMM", tg.WrappedGMM(3, 2, [2 * math.pi, 0.0], max_iter=30).fit(Xw), (Xw,), {}),
        ("TPGMM", tg.TPGMM(3, 2, 3, max_iter=30).fit(X, fr, lengths=L), (X, fr), dict(lengths=L)),
        ("PatternTPGMM", tg.PatternTPGMM(3, 2, 3, max_iter=30).fit(X, fr, lengths=L), (X, fr), dict(lengths=L)),
        ("HMM", HMM(3, 3, max_iter=20).fit(X, lengths=L), (X,), dict(lengths=L)),
        ("PGMM", PGMM(3, 2, 3, max_iter=20).fit(X, fr, lengths=L), (X, fr), dict(lengths=L)),
        ("ParametricHMM", ParametricHMM(3, 2, 3, max_iter=20).fit(X, fr, lengths=L), (X, fr), dict(lengths=L)),
        ("StyleHMM", StyleHMM(3, 2, 3, max_iter=10, style_iter=3).fit(X, fr, lengths=L), (X, fr), dict(lengths=L)),
        ("MultiStreamGMR", MultiStreamGMR(3, 2, 3, max_iter=20).fit(X, fr, lengths=L), (X, fr), dict(lengths=L)),
        ("GPRTrajectoryDatabase", GPRTrajectoryDatabase(3, 2, 3, gp_steps=3, max_iter=20).fit(X, fr, lengths=L),
         (X, fr), dict(lengths=L)),
        ("ParametricDMP", ParametricDMP(2, 3, n_basis=6, gp_steps=3).fit(X, fr, lengths=L, dt=dt), (X, fr),
         dict(lengths=L, dt=dt)),
        ("DMPGPR", DMPGPR(2, 3, n_basis=6, gp_steps=3).fit(X, fr, lengths=L, dt=dt), (X, fr), dict(lengths=L, dt=dt)),
        ("DMP", tg.DMP(2, 6, forcing="gmr2", max_iter=20).fit(X[:40, 1:], dt=dt), (X[:40, 1:],), dict(dt=dt)),
        ("RiemannianGMM", tg.RiemannianGMM(3, tg.manifolds.Euclidean(3), max_iter=20).fit(X, lengths=L), (X,),
         dict(lengths=L)),
        ("RiemannianTPGMM", tg.RiemannianTPGMM(3, 2, tg.manifolds.Euclidean(3), max_iter=20).fit(X, fr, lengths=L),
         (X, fr), dict(lengths=L)),
    ]
    return out


@pytest.fixture(scope="module")
def fitted():
    return _fitted_models()


def _as64(args):
    return tuple(a.double() if torch.is_tensor(a) else a.to(F64) for a in args)


def test_refused_calls_leave_every_model_bit_identical(fitted):
    """float64 data into a float32 model with a bad argument beside it (the model would follow the
    data's dtype if the fit went ahead), a bad hyperparameter, an unknown one, a fit that fails
    inside EM (k-bins with demonstrations shorter than K), a bad regress argument: each raises a
    ValueError naming the argument, and the model's state, dtype and hyperparameters are unchanged."""
    for name, m, args, kw in fitted:
        snap = _snapshot(m)
        a64 = _as64(args)
        bad_lengths = dict(kw, lengths=[1] * (a64[0].shape[0] // 1)) if "lengths" in kw else None
        calls = [(lambda: m.set_params(max_iter=-1), "max_iter") if "max_iter" in m.get_params() else None,
                 (lambda: m.set_params(bogus=3), "bogus"),
                 (lambda: m.fit(*a64, **{**kw, "lengths": [7, 7]}), "lengths") if "lengths" in kw else None,
                 (lambda: m.fit(a64[0][:, :-1], *a64[1:], **kw), "X|y|x|frames|n_features|dimension"),
                 (lambda: m.fit(*a64, **bad_lengths), "lengths|X|demonstration|k-bins")
                 if bad_lengths is not None and name not in ("ParametricDMP", "DMPGPR") else None]
        if "covariance" in str(getattr(m, "regress", None) and m.regress.__doc__):
            calls.append((lambda: _regress(m, name, covariance="bogus"), "covariance"))
        for call in filter(None, calls):
            fn, match = call
            with pytest.raises(ValueError, match=match):
                fn()
            _unchanged(m, snap)


def _regress(m, name, **kw):
    x = torch.zeros(5, 1, dtype=m.dtype)
    if name in ("GMM", "HMM", "RiemannianGMM"):
        return m.regress(x, [0], [1, 2], **kw)
    if name == "WrappedGMM":
        return m.regress(x, [0], [1], **kw)
    X, fr, _ = _task(m.dtype)
    return m.regress(x, fr[0], [0], [1, 2], **kw)


def test_refused_fit_with_float64_data_keeps_a_float32_model():
    """The issue's case: ``fit(X64, ...)`` of a bad option used to turn a float32 model into float64
    before it refused; with the options in the constructor, a float64 fit that fails (here: frames
    of another dtype, a frame never observed) leaves the model float32 and as it was."""
    X, fr, L = _task()
    tp = tg.TPGMM(3, 2, 3, max_iter=20).fit(X, fr, lengths=L)
    snap = _snapshot(tp)
    with pytest.raises(ValueError, match="frames: dtype"):
        tp.fit(X.double(), fr, lengths=L)
    never = tg.Frames(fr.A.double(), fr.b.double(), torch.tensor([[True, False]]).expand(X.shape[0], 2))
    with pytest.raises(ValueError, match="never observed"):
        tp.fit(X.double(), never, lengths=L)
    _unchanged(tp, snap)
    assert tp.dtype == F32


def test_failed_em_leaves_the_model_as_it_was():
    """A fit that fails inside EM (a covariance that cannot be factored with reg_covar=0 on
    duplicated points) raises, and the model keeps its parameters and dtype."""
    X, _, L = _task()
    g = tg.GMM(3, 3, max_iter=30).fit(X, lengths=L)
    snap = _snapshot(g)
    dup = torch.zeros(30, 3, dtype=F64)
    with pytest.raises(ValueError):
        g.set_params(reg_covar=0.0)
        g.fit(dup)
    g.set_params(reg_covar=1e-6)
    _unchanged(g, snap)


@pytest.mark.parametrize("cls,args", [
    (tg.GMM, (2, 2)), (tg.WrappedGMM, (2, 2, [1.0, 0.0])), (tg.TPGMM, (2, 1, 2)), (tg.PatternTPGMM, (2, 1, 2)),
    (HMM, (2, 2)),
    (PGMM, (2, 1, 2)), (ParametricHMM, (2, 1, 2)), (StyleHMM, (2, 1, 2)), (MultiStreamGMR, (2, 1, 2)),
    (GPRTrajectoryDatabase, (2, 1, 2)), (ParametricDMP, (1, 2)), (DMPGPR, (1, 2)), (tg.DMP, (2, 3)),
    (tg.RiemannianGMM, (2, tg.manifolds.Euclidean(2))), (tg.RiemannianTPGMM, (2, 1, tg.manifolds.Euclidean(2))),
])
def test_save_of_an_unfitted_model_refuses(cls, args, tmp_path):
    m = cls(*args)
    with pytest.raises(NotFittedError, match="save"):
        m.save(tmp_path / "m.pt")
    assert not (tmp_path / "m.pt").exists()


def test_scores_are_python_floats(fitted):
    X, fr, L = _task()
    Xw = _periodic()
    for name, m, args, kw in fitted:
        if not hasattr(m, "score") or name in ("GPRTrajectoryDatabase", "ParametricDMP", "DMPGPR", "DMP"):
            continue
        if name == "MultiStreamGMR":
            continue  # score_frames: one value per frame
        takes = lambda f: {k: v for k, v in kw.items() if k in inspect.signature(f).parameters}  # noqa: E731
        values = [m.score(*args, **takes(m.score))]
        for crit in ("bic", "aic"):
            if hasattr(m, crit):
                f = getattr(m, crit)
                values.append(f(*args, **takes(f)))
        for v in values:
            assert type(v) is float and math.isfinite(v), (name, v)
    # a batch of models: one detached value per member
    g = tg.GMM(3, 3, batch_shape=(2,), max_iter=20).fit(torch.stack([X, X + 1]), lengths=L)
    for v in (g.score(torch.stack([X, X + 1])), g.bic(torch.stack([X, X + 1])), g.aic(torch.stack([X, X + 1]))):
        assert torch.is_tensor(v) and v.shape == (2,) and not v.requires_grad
    assert type(tg.WrappedGMM(3, 2, [2 * math.pi, 0.0], max_iter=20).fit(Xw).score(Xw)) is float


def test_forward_is_the_log_density(fitted):
    by = {name: m for name, m, _, _ in fitted}
    X, fr, L = _task()
    assert torch.equal(by["GMM"](X), by["GMM"].log_prob(X))
    assert torch.equal(by["TPGMM"](X, fr, lengths=L), by["TPGMM"].log_prob(X, fr, lengths=L))
    Xw = _periodic()
    assert torch.equal(by["WrappedGMM"](Xw), by["WrappedGMM"].log_prob(Xw))
    assert torch.equal(by["RiemannianGMM"](X), by["RiemannianGMM"].log_prob(X))


def test_set_params_structural_unfits_other_keeps_the_fit():
    X, fr, L = _task(F64)
    tp = tg.TPGMM(3, 2, 3, max_iter=50, dtype=F64).fit(X, fr, lengths=L)
    before = tp.means.detach().clone()
    tp.set_params(max_iter=80, reg_covar=1e-5, e_step="tensor", keep="last", random_state=torch.Generator())
    assert tp.is_fitted and torch.equal(tp.means, before) and tp.n_iter_ > 0  # a later fit uses them
    tp.set_params(n_components=4)
    assert not tp.is_fitted and tp.means.shape == (2, 4, 3) and not hasattr(tp, "n_iter_")
    with pytest.raises(NotFittedError):
        tp.regress(X[:5, :1], fr[0], [0], [1, 2])
    tp.fit(X, fr, lengths=L)
    assert tp.is_fitted and tp.means.shape == (2, 4, 3)
    # dtype and device are constructor arguments too: set_params moves the model
    tp.set_params(dtype=F32)
    assert tp.dtype == F32 and tp.is_fitted


def test_random_state_int_generator_none():
    X, _, _ = _task(F64)
    a = tg.GMM(4, 3, init="random", random_state=3, max_iter=5, dtype=F64).fit(X)
    b = tg.GMM(4, 3, init="random", random_state=3, max_iter=5, dtype=F64).fit(X)
    assert torch.equal(a.means, b.means)  # an int: the same draws at every fit
    assert torch.equal(a.fit(X).means, b.means)
    g = torch.Generator().manual_seed(3)
    c = tg.GMM(4, 3, init="random", random_state=g, max_iter=5, dtype=F64).fit(X)
    assert torch.equal(c.means, a.means)  # the same seed, the first draw
    assert not torch.equal(c.fit(X).means, a.means)  # a Generator advances
    assert a.get_params()["random_state"] == 3
    s1 = a.sample(5, random_state=1)
    assert torch.equal(s1, a.sample(5, random_state=torch.Generator().manual_seed(1)))
    with pytest.raises(ValueError, match="^random_state:"):
        a.sample(5, random_state="seed")


# ---------------------------------------------------------------------- extrapolation
def _extrapolation_cases(fitted):
    """(name, inside call, outside call) for every model with a regress on Euclidean inputs."""
    X, fr, L = _task()
    t_in, t_out = X[:40, :1], X[:40, :1] + 5.0  # time in [0, 1]: 5 s later is outside
    cases = []
    for name, m, _, _ in fitted:
        if name in ("GMM", "HMM"):
            cases.append((name, lambda m=m: m.regress(t_in, [0], [1, 2]), lambda m=m: m.regress(t_out, [0], [1, 2])))
        elif name in ("TPGMM", "PatternTPGMM", "PGMM", "ParametricHMM", "StyleHMM", "MultiStreamGMR"):
            cases.append((name, lambda m=m: m.regress(t_in, fr[:40], [0], [1, 2]),
                          lambda m=m: m.regress(t_out, fr[:40], [0], [1, 2])))
        elif name == "GPRTrajectoryDatabase":
            cases.append((name, lambda m=m: m.regress(t_in, fr[0], [0], [1, 2]),
                          lambda m=m: m.regress(t_out, fr[0], [0], [1, 2])))
    return cases


def test_regress_outside_the_demonstrated_range_warns_once_per_call(fitted):
    cases = _extrapolation_cases(fitted)
    assert {c[0] for c in cases} == {"GMM", "HMM", "TPGMM", "PatternTPGMM", "PGMM", "ParametricHMM", "StyleHMM",
                                     "MultiStreamGMR", "GPRTrajectoryDatabase"}
    for name, inside, outside in cases:
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            inside()
        assert not [x for x in w if issubclass(x.category, ExtrapolationWarning)], name
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            outside()
        ext = [x for x in w if issubclass(x.category, ExtrapolationWarning)]
        assert len(ext) == 1, (name, [str(x.message) for x in w])
        assert "input dimension(s) [0]" in str(ext[0].message) and name in str(ext[0].message)
        assert ext[0].filename == __file__  # points at the caller's line


def test_extrapolation_rule_margin_and_periodic_inputs(fitted):
    """Inside [min - 0.1 w, max + 0.1 w] no warning, beyond it one; a periodic input never
    extrapolates; a model from from_parameters has no range and never warns."""
    by = {name: m for name, m, _, _ in fitted}
    g = by["GMM"]
    lo, hi = (float(v) for v in g.data_range_[:, 0])
    w = hi - lo
    for x, warns in ((lo - 0.09 * w, False), (hi + 0.09 * w, False), (lo - 0.11 * w, True), (hi + 0.11 * w, True)):
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            g.regress(torch.tensor([[x]]), [0], [1, 2])
        assert any(issubclass(r.category, ExtrapolationWarning) for r in rec) == warns, x
    with warnings.catch_warnings():
        warnings.simplefilter("error", ExtrapolationWarning)
        by["WrappedGMM"].regress(torch.tensor([[100.0]]), [0], [1])  # periodic: wrapped, never outside
        tg.GMM.from_parameters(g.weights.detach(), g.means.detach(), g.covariances.detach()).regress(
            torch.tensor([[1e3]]), [0], [1, 2])
    assert tg.ExtrapolationWarning is ExtrapolationWarning and issubclass(ExtrapolationWarning, UserWarning)


def test_a_refused_regress_does_not_warn_first(fitted):
    """A query outside the range with a bad argument beside it (an unknown covariance estimator,
    overlapping input and output dims) is refused with the ValueError alone: every argument is
    checked before the extrapolation warning."""
    X, fr, L = _task()
    t_out = X[:40, :1] + 5.0
    calls = []
    for name, m, _, _ in fitted:
        if name in ("GMM", "HMM"):
            calls.append((name, lambda m=m, **kw: m.regress(t_out, [0], kw.pop("o", [1, 2]), **kw)))
        elif name in ("TPGMM", "PatternTPGMM", "PGMM", "ParametricHMM", "StyleHMM", "MultiStreamGMR"):
            calls.append((name, lambda m=m, **kw: m.regress(t_out, fr[:40], [0], kw.pop("o", [1, 2]), **kw)))
        elif name == "GPRTrajectoryDatabase":
            calls.append((name, lambda m=m, **kw: m.regress(t_out, fr[0], [0], kw.pop("o", [1, 2]), **kw)))
    assert len(calls) == 9
    for name, call in calls:
        for kw, match in ((dict(covariance="bogus"), "covariance"), (dict(o=[0, 1]), "overlap")):
            with warnings.catch_warnings():
                warnings.simplefilter("error", ExtrapolationWarning)
                with pytest.raises(ValueError, match=match):
                    call(**kw)
