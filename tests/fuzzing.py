"""Fuzzing the public entry points with bad input (issue 21, item 6).

Every entry point of the catalogue below is called once with valid arguments (which must
succeed) and then once per (argument, bad value) pair, the other arguments valid. Each call is
classified:

* ``clear``: a ``ValueError`` or ``TypeError`` (or a subclass, e.g. ``NotFittedError``) whose
  message names the argument;
* ``accepted``: no exception and every floating-point output finite (a NumPy array or a list
  where a tensor is expected is converted, an optional argument may be ``None``);
* ``unclear``: any other exception, or a ``ValueError``/``TypeError`` that does not name the
  argument;
* ``nan``: no exception but a non-finite number in the result (a returned tensor, a tuple of
  them, or a returned module's parameters and buffers): NaN returned silently.

Target: at most 2 % ``unclear`` and no ``nan``. ``python tests/fuzzing.py`` prints the counts
and every unclear or NaN call; ``tests/test_fuzzing.py`` enforces the target.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import sys
import warnings
from typing import Any, Callable

import numpy as np
import torch

import torch_tpgmm as tg
from torch_tpgmm import control, dynamics, manifolds
from torch_tpgmm.core import gaussian
from torch_tpgmm.mixtures import Frames

DT = torch.float64


# ----------------------------------------------------------------------------------- bad values
def _tensor_bad(good) -> list:
    """Bad values for a tensor argument, derived from its valid value ``good``."""
    g = torch.as_tensor(good)
    out = [("None", None), ("str", "abc"), ("list_of_str", ["a", "b"]), ("dict", {"a": 1})]
    if g.is_floating_point():
        out += [("nan", torch.full_like(g, math.nan)), ("inf", torch.full_like(g, math.inf)),
                ("float32", g.float() if g.dtype == torch.float64 else g.double()),
                ("complex", g.to(torch.complex128))]
    out += [("empty", g.reshape(-1)[:0]), ("extra_dim", g.unsqueeze(0).expand(2, *g.shape).clone())]
    if g.dim() >= 1:
        out += [("missing_dim", g.reshape(-1)[0].clone() if g.dim() == 1 else g[0].clone()),
                ("wrong_last_size", torch.cat([g, g[..., :1]], dim=-1)), ("numpy_wrong_shape", np.zeros(3))]
    return out


def _int_bad(good) -> list:
    return [("None", None), ("negative", -1), ("zero", 0), ("float", 2.5), ("str", "3"), ("bool", True)]


def _float_bad(good) -> list:
    return [("None", None), ("negative", -1.0), ("zero", 0.0), ("nan", math.nan), ("inf", math.inf), ("huge", 1e30), ("str", "x")]


def _str_bad(good) -> list:
    return [("None", None), ("bogus", "bogus"), ("int", 3)]


def _dims_bad(good) -> list:
    return [("None", None), ("out_of_range", [99]), ("negative_out_of_range", [-99]), ("str", "a"),
            ("repeated", [good[0], good[0]] if len(good) else [0, 0]), ("empty", []), ("float", [0.5])]


def _frames_bad(good: Frames) -> list:
    A, b = good.A, good.b
    return [("None", None), ("tensor", b), ("str", "frames"),
            ("wrong_n_frames", Frames(A[..., :1, :, :], b[..., :1, :])),
            ("wrong_dim", Frames(A[..., 1:, 1:], b[..., 1:])),
            ("nan", Frames(A, torch.full_like(b, math.nan), validate=False)),
            ("float32", Frames(A.float(), b.float()))]


def _model_bad(good) -> list:
    return [("None", None), ("str", "model"), ("tensor", torch.zeros(3))]


KINDS = {"tensor": _tensor_bad, "int": _int_bad, "float": _float_bad, "str": _str_bad, "dims": _dims_bad,
         "frames": _frames_bad, "model": _model_bad}


# ----------------------------------------------------------------------------------- fixtures
def _gmm_data(N=60, D=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, N, dtype=DT)
    X = torch.stack([t, torch.sin(3 * t), torch.cos(2 * t)], -1)[:, :D]
    return X + 0.01 * torch.randn(N, D, generator=g, dtype=DT)


def _tp_data(n_demos=3, T=30):
    """Three demonstrations of ``[t, x, y]`` reaching a frame's origin; two frames per point."""
    t = torch.linspace(0, 1, T, dtype=DT)
    Xs, As, bs = [], [], []
    for m in range(n_demos):
        goal = torch.tensor([0.5 + 0.2 * m, -0.3 * m], dtype=DT)
        start = torch.tensor([0.0, 0.1 * m], dtype=DT)
        xy = start + (goal - start) * (3 * t ** 2 - 2 * t ** 3)[:, None]
        Xs.append(torch.cat([t[:, None], xy], -1))
        ang = 0.3 * m
        R = torch.tensor([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]], dtype=DT)
        A = torch.eye(3, dtype=DT).repeat(2, 1, 1)
        A[1, 1:, 1:] = R
        b = torch.zeros(2, 3, dtype=DT)
        b[0, 1:], b[1, 1:] = start, goal
        As.append(A.expand(T, 2, 3, 3))
        bs.append(b.expand(T, 2, 3))
    return torch.cat(Xs), Frames(torch.cat(As), torch.cat(bs)), [T] * n_demos


@dataclasses.dataclass
class Fixtures:
    X: torch.Tensor
    gmm: Any
    Xtp: torch.Tensor
    frames: Frames
    lengths: list
    tpgmm: Any
    wrapped: Any
    Xw: torch.Tensor
    dmp: Any
    y_dmp: torch.Tensor
    sds: Any
    hmm: Any
    quats: torch.Tensor
    rgmm: Any
    Xr: torch.Tensor
    gp: Any
    wam: Any


def make_fixtures() -> Fixtures:
    X = _gmm_data()
    gmm = tg.GMM(2, 3, max_iter=30).fit(X)
    Xtp, frames, lengths = _tp_data()
    tpgmm = tg.TPGMM(3, 2, 3, max_iter=30).fit(Xtp, frames, lengths=lengths)
    th = torch.linspace(0, 2 * math.pi, 60, dtype=DT)
    Xw = torch.stack([th % (2 * math.pi), torch.sin(th)], -1)
    wrapped = tg.WrappedGMM(3, 2, periods=[2 * math.pi, 0.0], max_iter=30).fit(Xw)
    t = torch.linspace(0, 1, 50, dtype=DT)
    y_dmp = torch.stack([torch.sin(2 * t), t ** 2], -1)
    dmp = tg.DMP(2, 8).fit(y_dmp, dt=0.02)
    sds = tg.SpringDamperSystem(tpgmm, n_inputs=1, kP=100.0)
    hmm = tg.baselines.HMM(3, 3, max_iter=20).fit(X, lengths=[30, 30])
    q = torch.randn(20, 4, generator=torch.Generator().manual_seed(1), dtype=DT) * 0.1 + torch.tensor([1.0, 0, 0, 0], dtype=DT)
    quats = q / q.norm(dim=-1, keepdim=True)
    Xr = torch.cat([torch.linspace(0, 1, 20, dtype=DT)[:, None], quats], -1)
    rgmm = tg.RiemannianGMM(2, manifolds.Product(manifolds.Euclidean(1), manifolds.Sphere3()), max_iter=10).fit(Xr)
    gp = tg.baselines.GaussianProcess(1).fit(X[:20, :1], X[:20, 1:], steps=5)
    wam = tg.robot.load_robot("wam")
    return Fixtures(X, gmm, Xtp, frames, lengths, tpgmm, wrapped, Xw, dmp, y_dmp, sds, hmm, quats, rgmm, Xr, gp, wam)


# ----------------------------------------------------------------------------------- catalogue
@dataclasses.dataclass
class Entry:
    """One public entry point: ``call(**kwargs)`` with the valid ``kwargs`` from ``valid(fx)`` and
    the kind of each fuzzed argument (a key of ``KINDS``)."""
    name: str
    call: Callable[..., Any]
    valid: Callable[[Fixtures], dict]
    kinds: dict


def _method(attr: str, method: str):
    """Call ``method`` on a deep copy of the fixture ``attr`` (a refused call must not leak
    into the next one)."""
    def call(fx, **kw):
        obj = copy.deepcopy(getattr(fx, attr))
        return getattr(obj, method)(**kw)
    return call


def _fn(f):
    def call(fx, **kw):
        return f(**kw)
    return call



def _catalogue() -> list:
    L = torch.linalg.cholesky
    eye3 = torch.eye(3, dtype=DT)
    cov = torch.tensor([[1.0, 0.2, 0.0], [0.2, 1.0, 0.1], [0.0, 0.1, 0.5]], dtype=DT)
    T = "tensor"
    E = [
        # --- core.gaussian
        Entry("gaussian.log_prob", _fn(gaussian.log_prob),
              lambda fx: dict(x=fx.X, mean=torch.zeros(3, dtype=DT), scale_tril=L(cov)),
              dict(x=T, mean=T, scale_tril=T)),
        Entry("gaussian.component_log_prob", _fn(gaussian.component_log_prob),
              lambda fx: dict(X=fx.X, means=torch.zeros(2, 3, dtype=DT), scale_tril=L(cov).expand(2, 3, 3)),
              dict(X=T, means=T, scale_tril=T)),
        Entry("gaussian.mahalanobis", _fn(gaussian.mahalanobis),
              lambda fx: dict(diff=fx.X, scale_tril=L(cov)), dict(diff=T, scale_tril=T)),
        Entry("gaussian.cholesky", _fn(gaussian.cholesky), lambda fx: dict(covariance=cov), dict(covariance=T)),
        Entry("gaussian.half_log_det", _fn(gaussian.half_log_det), lambda fx: dict(scale_tril=L(cov)),
              dict(scale_tril=T)),
        Entry("gaussian.product", _fn(gaussian.product),
              lambda fx: dict(means=torch.zeros(2, 3, dtype=DT), covariances=torch.stack([cov, eye3])),
              dict(means=T, covariances=T, mask=T)),
        Entry("gaussian.product_precision", _fn(gaussian.product_precision),
              lambda fx: dict(means=torch.zeros(2, 3, dtype=DT), precisions=torch.stack([cov, eye3])),
              dict(means=T, precisions=T)),
        Entry("gaussian.linear_transform", _fn(gaussian.linear_transform),
              lambda fx: dict(mean=torch.ones(3, dtype=DT), covariance=cov, A=2 * eye3, b=torch.ones(3, dtype=DT)),
              dict(mean=T, covariance=T, A=T, b=T)),
        Entry("gaussian.condition", _fn(gaussian.condition),
              lambda fx: dict(mean=torch.zeros(3, dtype=DT), covariance=cov, x_in=torch.zeros(5, 1, dtype=DT),
                              input_dims=[0], output_dims=[1, 2]),
              dict(mean=T, covariance=T, x_in=T, input_dims="dims", output_dims="dims")),
        Entry("gaussian.cholesky_from_unconstrained", _fn(gaussian.cholesky_from_unconstrained),
              lambda fx: dict(raw=torch.zeros(3, 3, dtype=DT)), dict(raw=T)),
        Entry("gaussian.logsumexp", _fn(gaussian.logsumexp), lambda fx: dict(x=fx.X, dim=-1), dict(x=T)),
        # --- frames
        Entry("Frames", _fn(Frames), lambda fx: dict(A=eye3.expand(4, 2, 3, 3), b=torch.zeros(4, 2, 3, dtype=DT)),
              dict(A=T, b=T, mask=T)),
        Entry("Frames.identity", _fn(Frames.identity), lambda fx: dict(dim=3, n_frames=2, batch_shape=(4,)),
              dict(dim="int", n_frames="int")),
        Entry("Frames.from_poses", _fn(Frames.from_poses),
              lambda fx: dict(position=torch.zeros(4, 2, 2, dtype=DT),
                              rotation=torch.eye(2, dtype=DT).expand(4, 2, 2, 2)),
              dict(position=T, rotation=T, n_leading="int")),
        # --- GMM
        Entry("GMM()", _fn(tg.GMM), lambda fx: dict(n_components=2, n_features=3),
              dict(n_components="int", n_features="int", covariance_type="str", init="str", max_iter="int",
                   tol="float", reg_covar="float", n_init="int", keep="str")),
        Entry("GMM.fit", lambda fx, **kw: tg.GMM(2, 3, max_iter=20).fit(**kw), lambda fx: dict(X=fx.X),
              dict(X=T)),
        Entry("GMM.regress", _method("gmm", "regress"),
              lambda fx: dict(x_in=fx.X[:5, :1], input_dims=[0], output_dims=[1, 2]),
              dict(x_in=T, input_dims="dims", output_dims="dims", covariance="str")),
        Entry("GMM.score", _method("gmm", "score"), lambda fx: dict(X=fx.X), dict(X=T)),
        Entry("GMM.log_prob", _method("gmm", "log_prob"), lambda fx: dict(X=fx.X), dict(X=T)),
        Entry("GMM.predict_proba", _method("gmm", "predict_proba"), lambda fx: dict(X=fx.X), dict(X=T)),
        Entry("GMM.bic", _method("gmm", "bic"), lambda fx: dict(X=fx.X), dict(X=T)),
        Entry("GMM.sample", _method("gmm", "sample"), lambda fx: dict(n=5), dict(n="int")),
        Entry("GMM.refine", _method("gmm", "refine"), lambda fx: dict(X=fx.X, steps=3, lr=0.01),
              dict(X=T, steps="int", lr="float", optimizer="str", sample_weight=T)),
        # --- TPGMM
        Entry("TPGMM()", _fn(tg.TPGMM), lambda fx: dict(n_components=3, n_frames=2, n_features=3),
              dict(n_components="int", n_frames="int", n_features="int", e_step="str", init="str",
                   max_iter="int", tol="float", reg_covar="float")),
        Entry("TPGMM.fit", lambda fx, **kw: tg.TPGMM(3, 2, 3, max_iter=15).fit(**kw),
              lambda fx: dict(X=fx.Xtp, frames=fx.frames, lengths=fx.lengths),
              dict(X=T, frames="frames", lengths="dims")),
        Entry("TPGMM.regress", _method("tpgmm", "regress"),
              lambda fx: dict(x_in=fx.Xtp[:30, :1], frames=fx.frames[:30] if False else Frames(fx.frames.A[:30], fx.frames.b[:30]),
                              input_dims=[0], output_dims=[1, 2]),
              dict(x_in=T, frames="frames", input_dims="dims", output_dims="dims", covariance="str", missing="str")),
        Entry("TPGMM.score", _method("tpgmm", "score"),
              lambda fx: dict(X=fx.Xtp, frames=fx.frames, lengths=fx.lengths),
              dict(X=T, frames="frames", lengths="dims")),
        Entry("TPGMM.refine", _method("tpgmm", "refine"),
              lambda fx: dict(X=fx.Xtp, frames=fx.frames, lengths=fx.lengths, steps=2, lr=0.01),
              dict(X=T, frames="frames", steps="int", lr="float")),
        # --- WrappedGMM
        Entry("WrappedGMM()", _fn(tg.WrappedGMM), lambda fx: dict(n_components=3, n_features=2,
                                                                  periods=[2 * math.pi, 0.0]),
              dict(n_components="int", n_features="int", periods=T, n_offsets="int")),
        Entry("WrappedGMM.fit", lambda fx, **kw: tg.WrappedGMM(3, 2, periods=[2 * math.pi, 0.0],
                                                               max_iter=15).fit(**kw),
              lambda fx: dict(X=fx.Xw), dict(X=T)),
        Entry("WrappedGMM.regress", _method("wrapped", "regress"),
              lambda fx: dict(x_in=fx.Xw[:5, :1], input_dims=[0], output_dims=[1]),
              dict(x_in=T, input_dims="dims", output_dims="dims")),
        # --- DMP
        Entry("DMP()", _fn(tg.DMP), lambda fx: dict(n_dims=2, n_basis=8),
              dict(n_dims="int", n_basis="int", forcing="str", alpha_z="float", width_factor="float")),
        Entry("DMP.fit", lambda fx, **kw: tg.DMP(2, 8).fit(**kw), lambda fx: dict(y=fx.y_dmp, dt=0.02),
              dict(y=T, dt="float")),
        Entry("DMP.rollout", _method("dmp", "rollout"), lambda fx: dict(n_steps=20, dt=0.02),
              dict(n_steps="int", dt="float", y0=T, goal=T, tau="float", substeps="int")),
        # --- dynamics
        Entry("SpringDamperSystem()", _fn(tg.SpringDamperSystem), lambda fx: dict(model=fx.tpgmm, n_inputs=1),
              dict(model="model", n_inputs="int", kP="float", stiffness="str", mapping="str")),
        Entry("SpringDamperSystem.rollout", _method("sds", "rollout"),
              lambda fx: dict(n_steps=10, dt=0.01, frames=Frames(fx.frames.A[0], fx.frames.b[0])),
              dict(n_steps="int", dt="float", frames="frames", x0=T, substeps="int")),
        Entry("stiffness_from_covariance", _fn(dynamics.stiffness_from_covariance),
              lambda fx: dict(covariance=cov.expand(4, 3, 3), k_min=10.0, k_max=100.0),
              dict(covariance=T, k_min="float", k_max="float", mapping="str")),
        Entry("damping_from_stiffness", _fn(dynamics.damping_from_stiffness),
              lambda fx: dict(K=100 * eye3, zeta=1.0), dict(K=T, zeta="float")),
        # --- control
        Entry("control.lqt", _fn(control.lqt),
              lambda fx: dict(mu=torch.zeros(10, 4, dtype=DT), Q=torch.eye(4, dtype=DT).expand(10, 4, 4),
                              x0=torch.ones(4, dtype=DT), dt=0.01, r=1e-3),
              dict(mu=T, Q=T, x0=T, dt="float", r="float", method="str")),
        Entry("control.lqt_gains", _fn(control.lqt_gains),
              lambda fx: dict(mu=torch.zeros(10, 4, dtype=DT), Q=torch.eye(4, dtype=DT).expand(10, 4, 4),
                              dt=0.01, r=1e-3),
              dict(mu=T, Q=T, dt="float", r="float")),
        # --- manifolds
        Entry("Sphere3.log", lambda fx, **kw: manifolds.Sphere3().log(**kw),
              lambda fx: dict(x=fx.quats, base=fx.quats[0]), dict(x=T, base=T)),
        Entry("Sphere3.exp", lambda fx, **kw: manifolds.Sphere3().exp(**kw),
              lambda fx: dict(u=torch.zeros(20, 3, dtype=DT), base=fx.quats[0]), dict(u=T, base=T)),
        Entry("Sphere3.mean", lambda fx, **kw: manifolds.Sphere3().mean(**kw),
              lambda fx: dict(x=fx.quats), dict(x=T, weights=T, max_iter="int")),
        Entry("RiemannianGMM.fit", lambda fx, **kw: tg.RiemannianGMM(2, manifolds.Sphere3(), max_iter=10).fit(**kw),
              lambda fx: dict(X=fx.quats), dict(X=T)),
        # --- baselines
        Entry("HMM.fit", lambda fx, **kw: tg.baselines.HMM(3, 3, max_iter=10).fit(**kw),
              lambda fx: dict(X=fx.X, lengths=[30, 30]), dict(X=T, lengths="dims")),
        Entry("HMM.regress", _method("hmm", "regress"),
              lambda fx: dict(x_in=fx.X[:5, :1], input_dims=[0], output_dims=[1, 2]),
              dict(x_in=T, input_dims="dims", output_dims="dims")),
        Entry("HMM.score", _method("hmm", "score"), lambda fx: dict(X=fx.X, lengths=[30, 30]),
              dict(X=T, lengths="dims")),
        # --- more of the mixtures layer
        Entry("GMM.forward", _method("gmm", "forward"), lambda fx: dict(X=fx.X), dict(X=T)),
        Entry("Frames.project", lambda fx, **kw: Frames(fx.frames.A[:5], fx.frames.b[:5]).project(**kw),
              lambda fx: dict(x=fx.Xtp[:5]), dict(x=T)),
        Entry("Frames.select", lambda fx, **kw: fx.frames.select(**kw), lambda fx: dict(frame_indices=[1]),
              dict(frame_indices="dims")),
        Entry("Frames.transform", lambda fx, **kw: fx.frames.transform(**kw),
              lambda fx: dict(C=2 * eye3, d=torch.ones(3, dtype=DT)), dict(C=T, d=T)),
        Entry("PatternTPGMM.fit", lambda fx, **kw: tg.PatternTPGMM(3, 2, 3, max_iter=10).fit(**kw),
              lambda fx: dict(X=fx.Xtp, frames=fx.frames, lengths=fx.lengths), dict(X=T, frames="frames", lengths="dims")),
        Entry("impute_frames", lambda fx, **kw: tg.mixtures.impute_frames(fx.tpgmm, **kw),
              lambda fx: dict(frames=Frames(fx.frames.A[:5], fx.frames.b[:5]), strategy="mean"),
              dict(frames="frames", strategy="str")),
        Entry("RiemannianGMM.regress", lambda fx, **kw: fx.rgmm.regress(**kw),
              lambda fx: dict(x_in=fx.Xr[:5, :1], input_dims=[0], output_dims=[1, 2, 3, 4]),
              dict(x_in=T, input_dims="dims", output_dims="dims", covariance="str")),
        # --- baselines
        Entry("MultiStreamGMR.fit", lambda fx, **kw: tg.baselines.MultiStreamGMR(3, 2, 3, max_iter=10).fit(**kw),
              lambda fx: dict(X=fx.Xtp, frames=fx.frames, lengths=fx.lengths), dict(X=T, frames="frames", lengths="dims")),
        Entry("PGMM.fit", lambda fx, **kw: tg.baselines.PGMM(3, 2, 3, max_iter=10).fit(**kw),
              lambda fx: dict(X=fx.Xtp, frames=fx.frames, lengths=fx.lengths), dict(X=T, frames="frames", lengths="dims")),
        Entry("GaussianProcess.fit", lambda fx, **kw: tg.baselines.GaussianProcess(1).fit(**kw, steps=5),
              lambda fx: dict(Q=fx.X[:20, :1], Y=fx.X[:20, 1:]), dict(Q=T, Y=T)),
        Entry("GaussianProcess.predict", lambda fx, **kw: fx.gp.predict(**kw), lambda fx: dict(Q_star=fx.X[:5, :1]),
              dict(Q_star=T)),
        # --- robot (pytorch-kinematics)
        Entry("Robot.forward_kinematics", lambda fx, **kw: fx.wam.forward_kinematics(**kw),
              lambda fx: dict(q=torch.zeros(4, 7, dtype=DT)), dict(q=T, limits="str")),
        Entry("Robot.jacobian", lambda fx, **kw: fx.wam.jacobian(**kw),
              lambda fx: dict(q=torch.zeros(4, 7, dtype=DT)), dict(q=T)),
        Entry("load_robot", lambda fx, **kw: tg.robot.load_robot(**kw), lambda fx: dict(name="wam"), dict(name="str")),
    ]
    return E


# ----------------------------------------------------------------------------------- runner
def _non_finite(result, module: bool = False) -> bool:
    """NaN anywhere, or +Inf outside a module's state (a log-probability may be -Inf: log 0; a
    module's log-parameters too, e.g. a left-right HMM's forbidden transitions)."""
    if isinstance(result, torch.Tensor):
        if not (result.is_floating_point() or result.is_complex()):
            return False
        bad = torch.isnan(result) if module else (torch.isnan(result) | (result == math.inf))
        return bool(bad.any())
    if isinstance(result, float):
        return math.isnan(result) or (not module and result == math.inf)
    if isinstance(result, np.ndarray):
        return result.dtype.kind == "f" and bool(np.isnan(result).any() | (~module & (result == np.inf)).any())
    if isinstance(result, torch.nn.Module):
        return any(_non_finite(t, True) for t in list(result.parameters()) + list(result.buffers()))
    if isinstance(result, (tuple, list)):
        return any(_non_finite(r, module) for r in result)
    if dataclasses.is_dataclass(result) and not isinstance(result, type):
        return any(_non_finite(getattr(result, f.name), module) for f in dataclasses.fields(result))
    if isinstance(result, dict):
        return any(_non_finite(v, module) for v in result.values())
    return False


def classify(call, fx, kwargs, arg) -> tuple:
    """``(outcome, detail)`` of one call (see the module docstring)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = call(fx, **kwargs)
    except (ValueError, TypeError) as err:
        msg = str(err)
        return ("clear" if arg in msg else "unclear"), f"{type(err).__name__}: {msg[:160]}"
    except Exception as err:  # noqa: BLE001 - any other exception is what the fuzzer looks for
        return "unclear", f"{type(err).__name__}: {str(err)[:160]}"
    return ("nan", "non-finite result") if _non_finite(result) else ("accepted", "")


def run(entries=None, verbose: bool = False) -> dict:
    """Fuzz every entry; returns ``{"counts": {outcome: n}, "calls": [(entry, arg, bad, outcome,
    detail)], "baseline_failures": [...]}``."""
    torch.manual_seed(0)
    fx = make_fixtures()
    entries = _catalogue() if entries is None else entries
    calls, base_fail = [], []
    for e in entries:
        kw = e.valid(fx)
        outcome, detail = classify(e.call, fx, kw, "")
        if outcome != "accepted":
            base_fail.append((e.name, outcome, detail))
            continue
        for arg, kind in e.kinds.items():
            good = kw.get(arg)
            if good is None and kind == "tensor":
                # an optional tensor argument: fuzz it with bad values of a plausible shape
                good = torch.ones(3, dtype=DT)
            for label, bad in KINDS[kind](good):
                outcome, detail = classify(e.call, fx, {**kw, arg: bad}, arg)
                calls.append((e.name, arg, label, outcome, detail))
    counts = {k: sum(c[3] == k for c in calls) for k in ("clear", "accepted", "unclear", "nan")}
    return dict(counts=counts, calls=calls, baseline_failures=base_fail, n_entries=len(entries))


def main() -> int:
    res = run()
    n = len(res["calls"])
    c = res["counts"]
    print(f"{res['n_entries']} entry points, {n} fuzzed calls: " + ", ".join(f"{k} {v} ({100 * v / n:.1f} %)"
                                                                         for k, v in c.items()))
    for b in res["baseline_failures"]:
        print("BASELINE FAILED", *b)
    for name, arg, label, outcome, detail in res["calls"]:
        if outcome in ("unclear", "nan"):
            print(f"{outcome:8s} {name}({arg}={label}): {detail}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
