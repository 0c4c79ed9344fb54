"""Not fitted is an error; save / load and state_dict round-trips keep hyperparameters."""
from __future__ import annotations

import math
import warnings

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import DMPGPR, HMM, PGMM, MultiStreamGMR, ParametricDMP, ParametricHMM, StyleHMM
from torch_tpgmm.datasets.synthetic import reaching_task

from helpers import at_max_iter, make_demos_txy
NotFitted = tg.NotFittedError
F64 = dict(dtype=torch.float64)


@pytest.fixture(scope="module")
def task():
    return reaching_task(n_demos=4, n_steps=50, moving=True)


def _at_max_iter(f, *a, **k):
    """``f(*a, **k)``, a fit stopped by a small ``max_iter`` on purpose (asserts its warning)."""
    with at_max_iter():
        return f(*a, **k)


# ------------------------------------------------------------------ not fitted
def test_unfitted_models_raise_not_fitted(task):
    X, _ = make_demos_txy(vary_amplitude=False)
    x_in = X[:10, :1]
    fr = task.frames[:10]
    cases = [
        (tg.GMM(3, 3, **F64), [lambda m: m.log_prob(X), lambda m: m.score(X), lambda m: m.predict_proba(X),
                        lambda m: m.regress(x_in, [0], [1, 2]), lambda m: m.sample(3), lambda m: m.as_distribution(),
                        lambda m: m.refine(X, steps=1), lambda m: m.bic(X), lambda m: m.aic(X)]),
        (tg.WrappedGMM(3, 3, periods=[1.0, 0, 0], **F64), [lambda m: m.log_prob(X), lambda m: m.regress(x_in, [0], [1, 2]),
                                                    lambda m: m.sample(3)]),
        (tg.TPGMM(3, 2, 3, **F64), [lambda m: m.log_prob(task.X[:10], fr), lambda m: m.score(task.X[:10], fr),
                             lambda m: m.predict_proba(task.X[:10], fr), lambda m: m.regress(x_in, fr, [0], [1, 2]),
                             lambda m: m.frame_importance(x_in, fr, [0], [1, 2]), lambda m: m.product(fr),
                             lambda m: m.product_parameters(fr), lambda m: m.refine(task.X[:10], fr, steps=1),
                             lambda m: m.refine_reproduction(task.X[:10], fr, [0], [1, 2], steps=1),
                             lambda m: m.bic(task.X[:10], fr)]),
        (HMM(3, 3, **F64), [lambda m: m.log_likelihood(X, lengths=[1000]), lambda m: m.score(X, lengths=[1000]),
                     lambda m: m.predict_proba(X, lengths=[1000]), lambda m: m.regress(x_in, [0], [1, 2]),
                     lambda m: m.sample(2, 5)]),
        (PGMM(3, 2, 3, **F64), [lambda m: m.regress(x_in, fr, [0], [1, 2]), lambda m: m.log_prob(task.X[:10], fr),
                         lambda m: m.centres(fr)]),
        (MultiStreamGMR(3, 2, 3, **F64), [lambda m: m.regress(x_in, fr, [0], [1, 2]),
                                   lambda m: m.score_frames(task.X[:10], fr)]),
        (tg.DMP(2, 5, **F64), [lambda m: m.rollout(10, 0.01), lambda m: m.forcing(torch.linspace(0, 1, 5))]),
        (tg.DMP(2, 5, forcing="gmr2", **F64), [lambda m: m.rollout(10, 0.01)]),
    ]
    for model, calls in cases:
        assert not model.is_fitted
        for call in calls:
            with pytest.raises(NotFitted, match="not fitted"):
                call(model)
    from torch_tpgmm.baselines import DMPGPR, GPRTrajectoryDatabase, ParametricDMP

    for model in (DMPGPR(2, 3, **F64), ParametricDMP(2, 3, **F64)):
        with pytest.raises(NotFitted):
            model.rollout(fr[:1], 10, 0.01)
    with pytest.raises(NotFitted):
        GPRTrajectoryDatabase(3, 2, 3, **F64).regress(x_in, fr[:1], [0], [1, 2])


def test_from_parameters_and_fit_count_as_fitted(task):
    g = tg.GMM.from_parameters(torch.ones(2) / 2, torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3))
    assert g.is_fitted and g.log_prob(torch.zeros(1, 3)).shape == (1,)
    t = tg.TPGMM.from_parameters(torch.ones(2) / 2, torch.zeros(2, 2, 3), torch.eye(3).expand(2, 2, 3, 3))
    assert t.is_fitted
    h = HMM.from_parameters(torch.tensor([1.0, 0.0]), torch.eye(2), torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3))
    assert h.is_fitted


# ------------------------------------------------------------------ round trips
def _fitted_models(task):
    X, lengths = make_demos_txy(vary_amplitude=False)
    phase = torch.linspace(0, 4 * math.pi, 300, dtype=torch.float64)
    Xw = torch.stack([phase % (2 * math.pi), torch.sin(phase)], -1)
    y = torch.stack([torch.linspace(0, 1, 100), torch.sin(torch.linspace(0, 3, 100))], -1).double()
    with warnings.catch_warnings():
        warnings.simplefilter("error", tg.ConvergenceWarning)  # the default max_iter is enough for both
        ms_temporal = MultiStreamGMR(3, 2, 3, temporal=True).fit(task.X, task.frames, lengths=task.lengths)
        ms_two = MultiStreamGMR([3, 2], 2, 3).fit(task.X, task.frames, lengths=task.lengths)
    return [
        (tg.GMM(4, 3, batch_shape=(2,)).fit(torch.stack([X, X + 1]), lengths=lengths),
         lambda m: m.log_prob(torch.stack([X, X + 1]))),
        (tg.WrappedGMM(3, 2, periods=[2 * math.pi, 0]).fit(Xw), lambda m: m.regress(Xw[:20, :1], [0], [1])[0]),
        (tg.TPGMM(4, 2, 3).fit(task.X, task.frames, lengths=task.lengths),
         lambda m: m.regress(task.X[:30, :1], task.frames[:30], [0], [1, 2])[0]),
        (HMM(4, 3).fit(X, lengths=lengths), lambda m: m.regress(X[:50, :1], [0], [1, 2])[0]),
        (PGMM(3, 2, 3).fit(task.X, task.frames, lengths=task.lengths),
         lambda m: m.regress(task.X[:30, :1], task.frames[:30], [0], [1, 2])[0]),
        (ms_two,
         lambda m: m.regress(task.X[:30, :1], task.frames[:30], [0], [1, 2])[0]),
        (ms_temporal, lambda m: m.regress(task.X[:30, :1], task.frames[:30], [0], [1, 2])[0]),
        (tg.DMP(2, 8, alpha_z=12.0).fit(y, dt=0.01), lambda m: m.rollout(100)[0]),
        (tg.DMP(2, 6, forcing="gmr2").fit(y, dt=0.01), lambda m: m.rollout(100)[0]),
        (tg.DMP(2, 6, forcing="gmr1", periodic=True, n_offsets=2).fit(y, dt=0.01), lambda m: m.rollout(100)[0]),
        # baselines: the time column (task.X[:, 0] grows by task.dt) is detected by fit and saved
        (DMPGPR(2, 3, n_basis=8, alpha_z=20.0, gp_steps=5).fit(task.X, task.frames, lengths=task.lengths, dt=task.dt),
         lambda m: m.rollout(task.frames[0], 40)),
        (ParametricDMP(2, 3, n_basis=8, energy=0.95, gp_steps=5).fit(task.X, task.frames, lengths=task.lengths,
                                                                      dt=task.dt),
         lambda m: m.rollout(task.frames[0], 40)),
        (_at_max_iter(StyleHMM(4, 2, 3, anneal=0.7, max_iter=10, style_iter=5).fit, task.X, task.frames,
                      lengths=task.lengths),
         lambda m: m.regress(task.X[:30, :1], task.frames[:30], [0], [1, 2])[0]),
        (_at_max_iter(ParametricHMM(4, 2, 3, max_jump=2, max_iter=10).fit, task.X, task.frames, lengths=task.lengths),
         lambda m: m.regress(task.X[:30, :1], task.frames[:30], [0], [1, 2])[0]),
        (_at_max_iter(ParametricHMM(4, 2, 3, transition_model="independent", max_iter=10).fit, task.X, task.frames,
                      lengths=task.lengths),
         lambda m: m.regress(task.X[:30, :1], task.frames[:30], [0], [1, 2])[0]),
    ]


@pytest.fixture(scope="module")
def fitted(task):
    return _fitted_models(task)


def _same(a, b) -> bool:
    """Equal values, tensors bit for bit (extra states hold tensors, e.g. EM histories)."""
    if torch.is_tensor(a) or torch.is_tensor(b):
        return torch.is_tensor(a) and torch.is_tensor(b) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def test_save_load_round_trip_bit_exact(fitted, tmp_path):
    for i, (model, out) in enumerate(fitted):
        path = tmp_path / f"m{i}.pt"
        model.save(path)
        loaded = type(model).load(path)
        assert loaded.is_fitted and loaded._config() == model._config()
        # the same keys (sub-models built before loading may register in another order) and values
        sd, sd_loaded = model.state_dict(), loaded.state_dict()
        assert set(sd) == set(sd_loaded), type(model).__name__
        for k, a in sd.items():
            b = sd_loaded[k]
            assert _same(a, b), (type(model).__name__, k)
        with torch.no_grad():
            assert torch.equal(out(model), out(loaded)), type(model).__name__
        # state_dict into a fresh instance built with the same arguments
        fresh = type(model)._from_config(model._config(), model.state_dict()[next(
            k for k, v in model.state_dict().items() if torch.is_tensor(v) and v.is_floating_point())].dtype)
        fresh.load_state_dict(torch.load(path, weights_only=True)["state_dict"])
        with torch.no_grad():
            assert torch.equal(out(model), out(fresh)), type(model).__name__


def test_hyperparameters_travel_with_the_weights(fitted):
    dmp = next(m for m, _ in fitted if isinstance(m, tg.DMP) and m.forcing_type == "wls")
    other = tg.DMP(2, 8, alpha_z=25.0)
    with pytest.raises(ValueError, match="alpha_z"):
        other.load_state_dict(dmp.state_dict())
    w = next(m for m, _ in fitted if isinstance(m, tg.WrappedGMM))
    with pytest.raises(ValueError, match="periods"):
        tg.WrappedGMM(3, 2, periods=[math.pi, 0]).load_state_dict(w.state_dict())


def test_wrong_shape_or_nan_on_load_names_the_key(fitted, tmp_path):
    g = fitted[0][0]
    with pytest.raises(ValueError, match="'logits' has shape"):
        tg.GMM(5, 3, batch_shape=(2,)).load_state_dict(g.state_dict())  # K = 5 vs 4
    sd = dict(g.state_dict())
    sd["means"] = sd["means"][..., :2]
    with pytest.raises(ValueError, match="'means' has shape"):
        tg.GMM(4, 3, batch_shape=(2,)).load_state_dict(sd)
    sd = dict(g.state_dict())
    sd["raw_scale_tril"] = sd["raw_scale_tril"].clone()
    sd["raw_scale_tril"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="'raw_scale_tril' contains NaN"):
        tg.GMM(4, 3, batch_shape=(2,)).load_state_dict(sd)
    sd = dict(g.state_dict())
    del sd["logits"]
    with pytest.raises(ValueError, match="missing keys \\['logits'\\]"):
        tg.GMM(4, 3, batch_shape=(2,)).load_state_dict(sd)
    path = tmp_path / "g.pt"
    g.save(path)
    with pytest.raises(ValueError, match="holds a GMM"):
        tg.TPGMM.load(path)
    torch.save({"x": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a file written"):
        tg.GMM.load(tmp_path / "other.pt")


def test_baselines_keep_hyperparameters_fitted_attributes_and_check_keys(fitted, task):
    """DMPGPR / ParametricDMP / StyleHMM / ParametricHMM: the hyperparameters, the attributes
    set by fit (time column, transition model, ...) travel with the weights; a wrong shape or
    a NaN on load is a ValueError naming the key; files are read with weights_only=True."""
    by = {}
    for m, _ in fitted:
        by.setdefault(type(m).__name__, []).append(m)
    dmp_gpr, pdmp, style = by["DMPGPR"][0], by["ParametricDMP"][0], by["StyleHMM"][0]
    phmm, tied = by["ParametricHMM"]
    assert dmp_gpr.time_dim_ == 0 and pdmp.time_dim_ == 0  # the time column was found
    for m in (dmp_gpr, pdmp):
        fresh = type(m)(2, 3, n_basis=8, **({"energy": 0.95} if m is pdmp else {"alpha_z": 20.0}), gp_steps=5, **F64)
        fresh.load_state_dict(m.state_dict())
        assert fresh.is_fitted and fresh.time_dim_ == 0 and fresh.dt_ == m.dt_ and fresh.n_dims == 2
        if m is pdmp:
            assert (fresh.n_styles_, fresh.nominal_) == (m.n_styles_, m.nominal_)
    with pytest.raises(ValueError, match="alpha_z"):
        DMPGPR(2, 3, n_basis=8, gp_steps=5, **F64).load_state_dict(dmp_gpr.state_dict())
    # hyperparameters that only steer a fit (energy, anneal) need not agree: the receiver keeps its own
    other = ParametricDMP(2, 3, n_basis=8, gp_steps=5, **F64)
    other.load_state_dict(pdmp.state_dict())
    assert other.energy == 0.9 and other.n_styles_ == pdmp.n_styles_
    other = StyleHMM(4, 2, 3, **F64)
    other.load_state_dict(style.state_dict())
    assert other.anneal == 0.8 and torch.equal(other.U, style.U)
    with pytest.raises(ValueError, match="transition_model"):
        ParametricHMM(4, 2, 3, **F64).load_state_dict(tied.state_dict())
    with pytest.raises(ValueError, match="max_jump"):
        ParametricHMM(4, 2, 3, **F64).load_state_dict(phmm.state_dict())
    fresh = ParametricHMM(4, 2, 3, max_jump=2, **F64)
    fresh.load_state_dict(phmm.state_dict())
    assert torch.equal(fresh.transitions, phmm.transitions) and torch.equal(fresh.init_probs, phmm.init_probs)
    fresh = StyleHMM(4, 2, 3, anneal=0.7, **F64)
    fresh.load_state_dict(style.state_dict())
    assert fresh.n_iter_ == style.n_iter_ and _same(fresh.log_likelihood_history_, style.log_likelihood_history_)
    # wrong shape / NaN -> ValueError naming the key
    cases = [(dmp_gpr, lambda: DMPGPR(2, 3, n_basis=8, alpha_z=20.0, gp_steps=5, **F64), "database"),
             (pdmp, lambda: ParametricDMP(2, 3, n_basis=8, energy=0.95, gp_steps=5, **F64), "t0"),
             (style, lambda: StyleHMM(4, 2, 3, anneal=0.7, **F64), "means"),
             (phmm, lambda: ParametricHMM(4, 2, 3, max_jump=2, **F64), "log_transitions")]
    for model, make, key in cases:
        sd = dict(model.state_dict())
        sd[key] = sd[key].clone()
        sd[key].view(-1)[0] = float("nan")
        with pytest.raises(ValueError, match=f"'{key}' contains NaN"):
            make().load_state_dict(sd)
    sd = dict(style.state_dict())
    sd["means"] = sd["means"][:, :2]
    with pytest.raises(ValueError, match="'means' has shape"):
        StyleHMM(4, 2, 3, anneal=0.7, **F64).load_state_dict(sd)
    sd = dict(phmm.state_dict())
    sd["log_transitions"] = sd["log_transitions"][:3]
    with pytest.raises(ValueError, match="'log_transitions' has shape"):
        ParametricHMM(4, 2, 3, max_jump=2, **F64).load_state_dict(sd)


def test_unfitted_state_loads_as_unfitted():
    sd = tg.GMM(2, 3).state_dict()
    m = tg.GMM(2, 3)
    m.load_state_dict(sd)
    assert not m.is_fitted


def test_gaussian_process_round_trip(tmp_path):
    from torch_tpgmm.baselines import GaussianProcess

    g = torch.Generator().manual_seed(0)
    Q = torch.rand(20, 2, generator=g, dtype=torch.float64)
    Y = torch.sin(3 * Q).sum(-1, keepdim=True)
    gp = GaussianProcess(2, normalize_y=True, dtype=torch.float64).fit(Q, Y, steps=5)
    gp.save(tmp_path / "gp.pt")
    loaded = GaussianProcess.load(tmp_path / "gp.pt")
    Qs = torch.rand(7, 2, generator=g, dtype=torch.float64)
    with torch.no_grad():
        a, b = gp.predict(Qs), loaded.predict(Qs)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    with pytest.raises(NotFitted):
        GaussianProcess(2, dtype=torch.float64).predict(Qs)


def test_gpr_trajectory_database_round_trip(task, tmp_path):
    from torch_tpgmm.baselines import GPRTrajectoryDatabase

    with warnings.catch_warnings():
        warnings.simplefilter("error", tg.ConvergenceWarning)  # its GMMs converge with the default max_iter
        m = GPRTrajectoryDatabase(3, 2, 3, gp_steps=5, dtype=torch.float64).fit(task.X, task.frames,
                                                                               lengths=task.lengths)
    m.save(tmp_path / "db.pt")
    loaded = GPRTrajectoryDatabase.load(tmp_path / "db.pt")
    x, fr = task.X[:30, :1], task.frames[0]
    with torch.no_grad():
        assert torch.equal(m.regress(x, fr, [0], [1, 2])[0], loaded.regress(x, fr, [0], [1, 2])[0])


def test_dynamical_systems_round_trip_bit_exact(tmp_path):
    """SpringDamperSystem and BimanualSystem: the TP-GMM(s), the gains, the stiffness mapping
    and the calibrated precision range round-trip; rollouts bit-identical; other gains on
    load and a NaN / wrong shape in a hand's TP-GMM are ValueErrors naming them."""
    from torch_tpgmm.dynamics.bimanual import BimanualSystem
    from torch_tpgmm.datasets.bimanual import clapping_task
    from torch_tpgmm.dynamics import SpringDamperSystem

    dt = 0.01
    demo = clapping_task(n_demos=3, n_steps=80, dt=dt, random_state=0)
    M, T = demo.n_demos, demo.n_steps
    t = demo.t.expand(M, T).reshape(-1, 1)
    fr = demo.fixed_frames()
    flat = tg.Frames(fr.A.reshape(M * T, *fr.A.shape[2:]), fr.b.reshape(M * T, *fr.b.shape[2:]))
    one = SpringDamperSystem.from_demonstrations(t, demo.x_left.reshape(-1, 2), flat, lengths=demo.lengths, dt=dt,
                                                 n_components=4,
                                                 kP=80.0, mapping="linear")
    both = BimanualSystem.from_demonstrations(t, demo.x_left.reshape(-1, 2), demo.x_right.reshape(-1, 2),
                                              flat, lengths=demo.lengths, dt=dt, n_components=4)
    assert one.model.converged_ and both.left.model.converged_ and both.right.model.converged_
    assert one.precision_range is not None and one.is_fitted and both.is_fitted
    one.save(tmp_path / "one.pt")
    both.save(tmp_path / "both.pt")
    one_l, both_l = SpringDamperSystem.load(tmp_path / "one.pt"), BimanualSystem.load(tmp_path / "both.pt")
    assert one_l.precision_range == one.precision_range and isinstance(one_l.precision_range, tuple)
    assert (one_l.kP, one_l.kV, one_l.mapping) == (80.0, one.kV, "linear")
    with torch.no_grad():
        a, b = one.rollout(T, dt, fr[1]), one_l.rollout(T, dt, fr[1])
        assert torch.equal(a.x, b.x) and torch.equal(a.xd, b.xd)
        for r, s in zip(both.rollout(T, dt, frames=fr[2]), both_l.rollout(T, dt, frames=fr[2])):
            assert torch.equal(r.x, s.x)
    # state_dict into systems built by hand (unfitted TP-GMMs of the same shape)
    fresh = SpringDamperSystem(tg.TPGMM(4, fr.n_frames, 3, **F64), kP=80.0, mapping="linear")
    assert not fresh.is_fitted
    fresh.load_state_dict(one.state_dict())
    assert fresh.is_fitted and fresh.precision_range == one.precision_range
    with torch.no_grad():
        assert torch.equal(fresh.rollout(T, dt, fr[1]).x, a.x)
    with pytest.raises(ValueError, match="kP"):
        SpringDamperSystem(tg.TPGMM(4, fr.n_frames, 3, **F64)).load_state_dict(one.state_dict())
    sd = dict(both.state_dict())
    sd["right.model.means"] = sd["right.model.means"].clone()
    sd["right.model.means"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="'right.model.means' contains NaN"):
        BimanualSystem.load(tmp_path / "both.pt").load_state_dict(sd)
    sd = dict(one.state_dict())
    sd["model.logits"] = sd["model.logits"][:3]
    with pytest.raises(ValueError, match="'model.logits' has shape"):
        SpringDamperSystem.load(tmp_path / "one.pt").load_state_dict(sd)
    with pytest.raises(ValueError, match="holds a SpringDamperSystem"):
        BimanualSystem.load(tmp_path / "one.pt")
