"""Bad input at the public doors: a ValueError/TypeError naming the argument, never NaN.

One test per finding of issue 11's fuzzing (~5,800 bad-input calls over 54 entry points),
plus a small sweep that calls the main entry points with every bad dtype and with values
that overflow. The checks themselves live in ``torch_tpgmm.core.validation``.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.core import validation as V
from torch_tpgmm.core import gaussian as G
from torch_tpgmm.mixtures import gmr
from torch_tpgmm.baselines import DMPGPR, MultiStreamGMR, ParametricDMP
from torch_tpgmm.baselines._dmp_common import detect_time_dim
from helpers import at_max_iter
pytestmark = pytest.mark.usefixtures("single_thread")
F64 = torch.float64
BAD_DTYPES = [torch.float16, torch.bfloat16, torch.complex64, torch.int64, torch.int32, torch.bool]


def _data(N=120, D=3, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, N, dtype=F64)
    X = torch.stack([t, torch.sin(4 * t), torch.cos(3 * t)], -1)[:, :D] + 0.01 * torch.randn(N, D, generator=g, dtype=F64)
    return X.to(dtype)


@pytest.fixture(scope="module")
def gmm():
    with at_max_iter():
        return tg.GMM(3, 3, dtype=F64, max_iter=20).fit(_data())


def _tp_data(dtype=F64, M=3, T=40):
    """M demos of [t, x, y] from frame 1 (origin) to frame 2 (a moved, rotated goal)."""
    t = torch.linspace(0, 1, T, dtype=F64)
    pos = torch.stack([torch.zeros(M, 2, dtype=F64), torch.tensor([[1.0, 0.5], [1.2, -0.3], [0.8, 0.9]], dtype=F64)[:M]], 1)
    ang = torch.stack([torch.zeros(M, dtype=F64), torch.tensor([0.3, -0.5, 1.0], dtype=F64)[:M]], 1)
    frames = tg.Frames.from_poses(pos, ang)  # (M, 2): A (M, 2, 3, 3)
    s = (3 * t**2 - 2 * t**3)[None, :, None]
    xy = (1 - s) * pos[:, None, 0] + s * pos[:, None, 1] + 0.05 * torch.sin(5 * t)[None, :, None]
    X = torch.cat([t.expand(M, T)[..., None], xy], -1).reshape(-1, 3)
    return X.to(dtype), frames.to(dtype), [T] * M


@pytest.fixture(scope="module")
def tp():
    X, fr, lengths = _tp_data()
    return tg.TPGMM(3, 2, 3, dtype=F64, max_iter=30).fit(X, fr, lengths=lengths), X, fr, lengths


def raises(fn, match, exc=(ValueError, TypeError)):
    with pytest.raises(exc, match=match):
        fn()


# ---------------------------------------------------------------------- the validation module
def test_check_int_and_float():
    assert V.check_int(np.int64(3), "n") == 3 and V.check_int(torch.tensor(2), "n") == 2
    for bad in (2.0, True, "2", None, torch.tensor(2.0)):
        raises(lambda: V.check_int(bad, "n_components"), "n_components")
    raises(lambda: V.check_int(0, "max_iter"), "max_iter: expected an int >= 1")
    assert V.check_positive_float(np.float32(0.5), "dt") == 0.5
    for bad in (0.0, -1.0, float("nan"), float("inf"), "x", None, 1j):
        raises(lambda: V.check_positive_float(bad, "dt"), "dt")
    # ArgumentTypeError is both: old ``except ValueError`` code still catches it
    with pytest.raises(ValueError):
        V.check_int(2.5, "n")
    with pytest.raises(TypeError):
        V.check_int(2.5, "n")


@pytest.mark.parametrize("dtype", BAD_DTYPES)
def test_check_tensor_rejects_every_non_float32_64_dtype(dtype):
    x = torch.zeros(4, 3).to(dtype)
    raises(lambda: V.check_tensor(x, "X"), "X: dtype")


def test_check_lengths_one_implementation():
    assert tg.mixtures.initialisation.check_lengths is V.check_lengths  # init re-exports the one implementation
    assert V.check_lengths(None, 5) == [5]
    assert V.check_lengths(torch.tensor([2, 3]), 5) == [2, 3]
    for bad in ([2, 2], [0, 5], [2.5, 2.5], "ab", torch.tensor([2.0, 3.0]), [True, 4]):
        raises(lambda: V.check_lengths(bad, 5), "lengths")
    raises(lambda: V.check_lengths([2, 3], 5, min_length=3), "at least 3")


# ---------------------------------------------------------------------- issue 11 findings, one each
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_inputs_rejected(gmm, tp, dtype):
    X = _data()
    raises(lambda: tg.GMM(3, 3).fit(X.to(dtype)), "X: dtype")
    raises(lambda: gmm.log_prob(X.to(dtype)), "X: dtype")
    raises(lambda: gmm.regress(X[:, :1].to(dtype), [0], [1, 2]), "x_in: dtype")
    model, Xt, fr, lengths = tp
    raises(lambda: tg.TPGMM(3, 2, 3).fit(Xt.to(dtype), fr, lengths=lengths), "X: dtype")
    raises(lambda: tg.Frames(fr.A.to(dtype), fr.b.to(dtype)), "A: dtype")
    raises(lambda: tg.GMM(3, 3, dtype=dtype), "dtype")
    raises(lambda: tg.TPGMM(3, 2, 3, dtype=dtype), "dtype")


def test_dmp_fit_on_half_data_is_refused():
    y = torch.cumsum(torch.randn(60, 2, generator=torch.Generator().manual_seed(0)), 0) * 0.05
    raises(lambda: tg.DMP(2, 5).fit(y.half(), dt=0.01), "y: dtype")
    raises(lambda: tg.DMP(2, 5).fit(y.bfloat16(), dt=0.01), "y: dtype")


@pytest.mark.parametrize("bad", ["nan", "zero"])
def test_gmr_regress_bad_weights(bad):
    w = torch.tensor([float("nan") if bad == "nan" else 0.0, 1.0 if bad == "nan" else 0.0], dtype=F64)
    m = torch.zeros(2, 3, dtype=F64)
    C = torch.eye(3, dtype=F64).expand(2, 3, 3)
    x = torch.zeros(5, 1, dtype=F64)
    raises(lambda: gmr.regress(w, m, C, x, [0], [1, 2]), "weights")
    raises(lambda: gmr.regress(torch.ones(2, dtype=F64), m, C * float("nan"), x, [0], [1, 2]), "covariances")
    raises(lambda: gmr.regress(torch.ones(2, dtype=F64), m, C * 0, x, [0], [1, 2]), "covariances")


def test_gaussian_functions_bad_arguments():
    x = torch.randn(6, 3, dtype=F64)
    mu = torch.zeros(3, dtype=F64)
    L = torch.eye(3, dtype=F64)
    C = torch.eye(3, dtype=F64).expand(2, 3, 3)
    nan = float("nan")
    calls = {
        "log_prob nan L": (lambda: G.log_prob(x, mu, L * nan), "scale_tril"),
        "log_prob zero L": (lambda: G.log_prob(x, mu, L * 0), "scale_tril"),
        "log_prob nan x": (lambda: G.log_prob(x * nan, mu, L), "x"),
        "mahalanobis zero L": (lambda: G.mahalanobis(x, L * 0), "scale_tril"),
        "half_log_det": (lambda: G.half_log_det(-L), "scale_tril"),
        "component_log_prob": (lambda: G.component_log_prob(x, mu[None] * nan, L[None]), "means"),
        "cholesky nan": (lambda: G.cholesky(C * nan), "covariance"),
        "cholesky zero": (lambda: G.cholesky(C * 0), "covariance"),
        "product zero": (lambda: G.product(torch.zeros(2, 3, dtype=F64), C * 0), "covariances"),
        "product nan mean": (lambda: G.product(torch.full((2, 3), nan, dtype=F64), C), "means"),
        "condition nan": (lambda: G.condition(mu * nan, C[0], x[:, :1], [0], [1, 2]), "mean"),
        "condition zero": (lambda: G.condition(mu, C[0] * 0, x[:, :1], [0], [1, 2]), "covariance"),
        "linear_transform": (lambda: G.linear_transform(mu, C[0], L * nan), "A"),
        "log_prob 1e160": (lambda: G.log_prob(x * 1e160, mu, L), "x"),
    }
    for name, (fn, match) in calls.items():
        with pytest.raises(ValueError, match=match):
            fn()
    # masked-out Gaussians may hold anything, NaN included
    mean, cov = G.product(torch.stack([mu, mu * nan]), torch.stack([C[0], C[0] * nan]),
                          mask=torch.tensor([True, False]))
    assert torch.equal(mean, mu) and torch.allclose(cov, C[0])


def test_values_that_overflow_are_rejected_not_nan(gmm, tp):
    X = _data()
    raises(lambda: gmm.log_prob(X * 1e160), "X: values up to")
    raises(lambda: gmm.regress(X[:, :1] * 1e160, [0], [1, 2]), "x_in: values up to")
    model, Xt, fr, lengths = tp
    raises(lambda: model.regress(Xt[:40, :1] * 1e160, fr[0], [0], [1, 2]), "x_in")
    raises(lambda: tg.GMM(2, 3).fit(X.float() * 1e18), "X: values up to")
    # the largest accepted values give finite results
    big = V.max_abs(F64) / 10
    lp = gmm.log_prob(torch.full((2, 3), big, dtype=F64))
    assert not bool(torch.isnan(lp).any())


def test_from_parameters_integer_tensors():
    w, m, C = torch.ones(2, dtype=torch.int64), torch.zeros(2, 3, dtype=torch.int64), torch.eye(3, dtype=torch.int64).expand(2, 3, 3)
    raises(lambda: tg.GMM.from_parameters(w, m, C), "means: dtype")
    raises(lambda: tg.TPGMM.from_parameters(w, m[None], C[None]), "means: dtype")
    # numpy float arrays are converted
    g = tg.GMM.from_parameters(np.ones(2) / 2, np.zeros((2, 3)), np.broadcast_to(np.eye(3), (2, 3, 3)).copy())
    assert g.means.dtype == F64


def test_frames_bad_construction(tp):
    _, _, fr, _ = tp
    A, b = fr.A, fr.b  # (3, 2, 3, 3), (3, 2, 3)
    raises(lambda: tg.Frames(A, b[:0]), "b: batch shape")
    raises(lambda: tg.Frames(None, b), "A: expected a tensor")
    raises(lambda: tg.Frames(A, None), "b: expected a tensor")
    raises(lambda: tg.Frames(A, b, mask=torch.ones(5, 2, dtype=torch.bool)), "mask")
    raises(lambda: tg.Frames(A[..., :0, :], b[..., :0]), "A: expected shape")


def test_singular_frame_with_validate_false(tp):
    _, X, fr, _ = tp
    sing = tg.Frames(fr.A * 0, fr.b, validate=False)
    raises(lambda: sing.project(X[:3]), "A: a frame is singular")
    raises(lambda: sing.inverse_affine(), "A: a frame is singular")


def test_refine_with_zero_sample_weight(gmm):
    X = _data()
    with at_max_iter():
        g = tg.GMM(3, 3, dtype=F64, max_iter=5).fit(X)
    raises(lambda: g.refine(X, steps=2, sample_weight=torch.zeros(len(X), dtype=F64)), "sample_weight: all weights are zero")
    raises(lambda: g.refine(X, steps=2, sample_weight=-torch.ones(len(X), dtype=F64)), "sample_weight")
    raises(lambda: g.refine(X, steps=2, sample_weight=torch.ones(3, dtype=F64)), "sample_weight: expected shape")


def test_refine_inputs_that_require_grad(tp):
    model, X, fr, lengths = tp
    Xg = X.clone().requires_grad_(True)
    frg = tg.Frames(fr.A.clone().requires_grad_(True), fr.b.clone().requires_grad_(True))
    m1 = tg.TPGMM.from_parameters(model.weights.detach(), model.means.detach(), model.covariances.detach())
    m1.refine(Xg, frg, steps=3, lengths=lengths)
    m2 = tg.TPGMM.from_parameters(model.weights.detach(), model.means.detach(), model.covariances.detach())
    m2.refine_reproduction(Xg, frg, [0], [1, 2], steps=2, lengths=lengths)
    assert bool(torch.isfinite(m1.refine_history_).all()) and bool(torch.isfinite(m2.refine_history_).all())
    # the same numbers as with constant inputs
    m3 = tg.TPGMM.from_parameters(model.weights.detach(), model.means.detach(), model.covariances.detach())
    m3.refine(X, fr, steps=3, lengths=lengths)
    assert torch.equal(m1.refine_history_, m3.refine_history_)
    with at_max_iter():
        g = tg.GMM(3, 3, dtype=F64, max_iter=5).fit(_data())
    g.refine(_data().requires_grad_(True), steps=2)


def test_dmp_fit_tiny_dt():
    y = torch.cumsum(torch.randn(60, 2, generator=torch.Generator().manual_seed(1), dtype=F64), 0) * 0.05
    raises(lambda: tg.DMP(2, 5, dtype=F64).fit(y, dt=1e-300), "dt: values below")
    raises(lambda: tg.DMP(2, 5).fit(y.float(), dt=1e-12), "dt: values below")
    d = tg.DMP(2, 5, dtype=F64).fit(y, dt=1e-60)  # small but representable: finite weights
    assert bool(torch.isfinite(d.forcing_weights).all())


def test_inverse_kinematics_max_iter_zero():
    robot = tg.robot.load_robot("wam")
    target = robot.forward_kinematics(torch.zeros(7, dtype=F64))[..., :3, 3]
    res = robot.inverse_kinematics(target, max_iter=0, on_failure="return")  # the start, evaluated
    assert bool(torch.isfinite(res.position_error).all())
    raises(lambda: robot.inverse_kinematics(target, max_iter=-1), "max_iter")
    raises(lambda: robot.inverse_kinematics(target, max_iter=2.5), "max_iter")
    raises(lambda: robot.inverse_kinematics(target, n_restarts=-1), "n_restarts")


def test_robot_sim_step_wrong_torque_size():
    from torch_tpgmm.sim import RobotSim

    with RobotSim("wam", random_state=0) as sim:
        raises(lambda: sim.step(np.zeros(3)), r"tau: expected shape \(7,\)")
        raises(lambda: sim.step(np.zeros((7, 1))), "tau")
        sim.step(np.zeros(7))


def test_frame_importance_takes_the_batched_input_of_regress(tp):
    model, X, fr, _ = tp
    T = 40
    f0 = fr[0]  # fixed frames ()
    x1 = X[:T, :1]
    xb = torch.stack([x1, x1.flip(0)])  # (2, T, 1)
    mean, _ = model.regress(xb, f0, [0], [1, 2])
    assert mean.shape == (2, T, 2)
    F = model.frame_importance(xb, f0, [0], [1, 2])
    assert F.shape == (2, T, 2)
    assert torch.allclose(F[0], model.frame_importance(x1, f0, [0], [1, 2]), atol=1e-12)
    assert torch.allclose(F[1], model.frame_importance(x1.flip(0), f0, [0], [1, 2]), atol=1e-12)
    # moving frames (T,) with a batch of queries (2, T)
    moving = fr[0].expand(T)
    assert torch.allclose(model.frame_importance(xb, moving, [0], [1, 2]), F, atol=1e-12)


def test_multistream_regress_frames_of_the_wrong_size(tp):
    _, X, fr, lengths = tp
    ms = MultiStreamGMR(3, 2, 3).fit(X, fr.repeat_interleave(lengths), lengths=lengths)
    x_in = X[:40, :1]
    ok, _ = ms.regress(x_in, fr[0].expand(40), [0], [1, 2])
    assert ok.shape == (40, 2)
    raises(lambda: ms.regress(x_in, fr[0].expand(39), [0], [1, 2]), "frames: batch shape")
    raises(lambda: ms.regress(x_in.half(), fr[0], [0], [1, 2]), "x_in: dtype")


@pytest.mark.parametrize("T,dt,t0", [(200, 0.01, 0.0), (1000, 0.001, 0.0), (500, 0.002, 100.0), (200, 1 / 199, 0.0)])
def test_time_column_detected_in_float32_as_in_float64(T, dt, t0):
    t = t0 + dt * torch.arange(T, dtype=F64)
    demos = [torch.stack([t, torch.sin(t + m)], -1) for m in range(3)]
    assert detect_time_dim(demos, dt) == 0
    assert detect_time_dim([d.float() for d in demos], dt) == 0
    assert detect_time_dim([d[:, 1:] for d in demos], dt) is None


def test_failed_fit_leaves_the_model_unchanged(tp):
    _, X, fr, lengths = tp
    model = tg.TPGMM(3, 2, 3, dtype=F64)
    # the state_dict also holds the persistence mixin's '_extra_state' (hyperparameters, fitted flag): a dict
    before = {k: v.clone() if torch.is_tensor(v) else v for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match="frames: dtype torch.float64 does not match X's torch.float32"):
        model.fit(X.float(), fr, lengths=lengths)
    assert model.means.dtype == F64
    after = model.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], v) if torch.is_tensor(v) else before[k] == v for k, v in after.items())
    g = tg.GMM(3, 3, dtype=F64)
    with pytest.raises(ValueError, match="tol"):
        g.set_params(tol=-1.0).fit(_data().float())
    assert g.means.dtype == F64


def test_device_mismatch_names_the_argument(gmm, tp):
    X = _data().to("meta")  # a second device that exists on every machine
    raises(lambda: gmm.log_prob(X), "X: on device meta")
    raises(lambda: gmm.regress(X[:, :1], [0], [1, 2]), "x_in: on device meta")
    model, Xt, fr, lengths = tp
    raises(lambda: model.regress(Xt[:40, :1].to("meta"), fr[0], [0], [1, 2]), "x_in: on device meta")
    raises(lambda: model.score(Xt.to("meta"), fr.repeat_interleave(lengths)), "X: on device meta")


# ---------------------------------------------------------------------- numpy: accepted, converted
def test_numpy_arrays_accepted_and_converted(gmm, tp):
    X = _data()
    with at_max_iter():
        a = tg.GMM(3, 3, dtype=F64, max_iter=5).fit(X.numpy())
    with at_max_iter():
        b = tg.GMM(3, 3, dtype=F64, max_iter=5).fit(X)
    assert torch.equal(a.means, b.means)
    assert torch.equal(gmm.log_prob(X.numpy()), gmm.log_prob(X))
    m_np, _ = gmm.regress(X[:, :1].numpy(), [0], [1, 2])
    assert torch.equal(m_np, gmm.regress(X[:, :1], [0], [1, 2])[0])
    model, Xt, fr, _ = tp
    fr_np = tg.Frames(fr.A.numpy(), fr.b.numpy())
    assert torch.equal(fr_np.A, fr.A)
    assert torch.equal(model.regress(Xt[:40, :1].numpy(), fr[0], [0], [1, 2])[0], model.regress(Xt[:40, :1], fr[0], [0], [1, 2])[0])
    # Python lists are not tensors: their dtype would be a guess
    raises(lambda: gmm.log_prob(X.tolist()), "X: expected a tensor")


# ---------------------------------------------------------------------- a small sweep: no raw errors, no NaN
def _entry_points(gmm, tp):
    model, Xt, fr, lengths = tp
    X = _data()
    return {
        "GMM.fit": lambda x: tg.GMM(3, 3, max_iter=3).fit(x),
        "GMM.log_prob": lambda x: gmm.log_prob(x),
        "GMM.score": lambda x: gmm.score(x),
        "GMM.predict_proba": lambda x: gmm.predict_proba(x),
        "GMM.regress": lambda x: gmm.regress(x[:, :1], [0], [1, 2]),
        "GMM.refine": lambda x: tg.GMM.from_parameters(gmm.weights.detach(), gmm.means.detach(),
                                                         gmm.covariances.detach()).refine(x, steps=1),
        "gmr.regress": lambda x: gmr.regress(gmm.weights.detach(), gmm.means.detach(), gmm.covariances.detach(),
                                             x[:, :1], [0], [1, 2]),
        "TPGMM.fit": lambda x: tg.TPGMM(3, 2, 3, max_iter=3).fit(x, fr.repeat_interleave(lengths).to(x.dtype)
                                                     if x.is_floating_point() else fr.repeat_interleave(lengths)),
        "TPGMM.score": lambda x: model.score(x, fr.repeat_interleave(lengths)),
        "TPGMM.regress": lambda x: model.regress(x[:40, :1], fr[0], [0], [1, 2]),
        "TPGMM.frame_importance": lambda x: model.frame_importance(x[:40, :1], fr[0], [0], [1, 2]),
        "Frames": lambda x: tg.Frames(x[:6, None, :].expand(6, 3, 3).reshape(2, 3, 3, 3), x[:6].reshape(2, 3, 3)),
        "DMP.fit": lambda x: tg.DMP(3, 4).fit(x, dt=0.01),
        "MultiStreamGMR.fit": lambda x: MultiStreamGMR(2, 2, 3).fit(x, fr.repeat_interleave(lengths), lengths=lengths),
        "HMM.fit": lambda x: tg.baselines.HMM(3, 3).fit(x, lengths=[60, 60]),
        "X": lambda x: X,  # placeholder so that the dict is never empty
    }


@pytest.mark.parametrize("kind", ["float16", "bfloat16", "int64", "complex64", "nan", "inf", "overflow"])
def test_sweep_bad_data_never_raw_error_or_nan(gmm, tp, kind):
    X = _data()
    model, Xt, fr, lengths = tp
    data = {"float16": X.half(), "bfloat16": X.bfloat16(), "int64": (X * 10).long(), "complex64": X.to(torch.complex64),
            "nan": X.clone().index_put_((torch.tensor([5]), torch.tensor([0])), torch.tensor(math.nan, dtype=F64)),
            "inf": X.clone().index_put_((torch.tensor([5]), torch.tensor([0])), torch.tensor(math.inf, dtype=F64)),
            "overflow": X * 1e160}[kind]
    failures = []
    for name, fn in _entry_points(gmm, tp).items():
        if name == "X":
            continue
        try:
            out = fn(data)
        except (ValueError, TypeError):
            continue
        except Exception as exc:  # noqa: BLE001 - this is what the test looks for
            failures.append(f"{name}: raw {type(exc).__name__}: {exc}")
            continue
        failures.append(f"{name}: accepted {kind} input and returned {type(out).__name__}")
    assert not failures, "\n".join(failures)
