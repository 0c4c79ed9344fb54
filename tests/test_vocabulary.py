"""One vocabulary (docs/DEVELOPING.md): keyword-only ``lengths`` (and what follows it), ``return_cov``,
``rollout``, ``forcing_weights``, ``n_features`` in Frames; no second spelling of any of them."""
from __future__ import annotations

import inspect

import pytest
import torch

import torch_tpgmm as tg
from torch_tpgmm.baselines import DMPGPR, GPRTrajectoryDatabase, MultiStreamGMR, ParametricDMP

from helpers import two_frame_demos

pytestmark = [pytest.mark.usefixtures("single_thread"),
              pytest.mark.filterwarnings("ignore::torch_tpgmm.exceptions.ConvergenceWarning")]


@pytest.mark.parametrize("cls", [MultiStreamGMR, GPRTrajectoryDatabase, ParametricDMP, DMPGPR])
def test_lengths_is_keyword_only(cls):
    p = inspect.signature(cls.fit).parameters["lengths"]
    assert p.kind is inspect.Parameter.KEYWORD_ONLY


def test_positional_lengths_is_a_type_error():
    X, frames, lengths, t = two_frame_demos(M=3, T=30)
    with pytest.raises(TypeError, match="positional"):
        MultiStreamGMR(3, 2, 3).fit(X, frames, lengths)
    with pytest.raises(TypeError, match="positional"):
        DMPGPR(2, 3, gp_steps=0).fit(X, frames, lengths, float(t[1] - t[0]))
    with pytest.raises(TypeError, match="return_var"):
        DMPGPR(2, 3, gp_steps=0).fit(X, frames, lengths=lengths, dt=float(t[1] - t[0])).predict_parameters(
            frames[0], return_var=True)


def test_frames_n_features():
    fr = tg.Frames(torch.eye(3, 2, dtype=torch.float64).expand(2, 3, 2), torch.zeros(2, 3, dtype=torch.float64))
    assert (fr.n_features, fr.local_features) == (3, 2)
    assert not hasattr(fr, "dim") and not hasattr(fr, "local_dim")


# ---------------------------------------------------------------------- lengths, keyword-only everywhere
#: public functions whose subject is the lengths themselves (the first argument); OWNED_ELSEWHERE
#: lists public functions of modules still being aligned: the two classmethods below take
#: ``lengths`` positionally (found when this test began to cover classmethods; package code
#: outside this branch's remit). Remove them from the set once their ``lengths`` is keyword-only.
LENGTHS_AS_SUBJECT = {"torch_tpgmm.core.validation.check_lengths", "torch_tpgmm.mixtures.initialisation.demo_index",
                      "torch_tpgmm.mixtures.frames.Frames.repeat_interleave"}
OWNED_ELSEWHERE: set = {"torch_tpgmm.dynamics.spring_damper.SpringDamperSystem.from_demonstrations",
                        "torch_tpgmm.dynamics.bimanual.BimanualSystem.from_demonstrations"}


def _public_callables():
    import importlib
    import pkgutil

    for info in pkgutil.walk_packages(tg.__path__, "torch_tpgmm."):
        if any(part.startswith("_") for part in info.name.split(".")[1:]) and not info.name.endswith("_validation"):
            continue  # private modules (their callers check lengths), except the validation module
        mod = importlib.import_module(info.name)
        for name, obj in vars(mod).items():
            if name.startswith("_") or getattr(obj, "__module__", None) != mod.__name__:
                continue
            if inspect.isfunction(obj):
                yield f"{mod.__name__}.{name}", obj
            elif inspect.isclass(obj):
                for an, a in vars(obj).items():
                    if isinstance(a, (classmethod, staticmethod)):  # e.g. SpringDamperSystem.from_demonstrations
                        a = a.__func__
                    if not an.startswith("_") and inspect.isfunction(a):
                        yield f"{mod.__name__}.{name}.{an}", a


def test_every_public_lengths_argument_is_keyword_only():
    seen, positional = [], []
    for qualname, fn in _public_callables():
        p = inspect.signature(fn).parameters.get("lengths")
        if p is None:
            continue
        seen.append(qualname)
        if p.kind is not inspect.Parameter.KEYWORD_ONLY and qualname not in LENGTHS_AS_SUBJECT:
            positional.append(qualname)
    assert not set(positional) - OWNED_ELSEWHERE, sorted(set(positional) - OWNED_ELSEWHERE)
    assert OWNED_ELSEWHERE <= set(positional), f"keyword-only now: drop {sorted(OWNED_ELSEWHERE - set(positional))}"
    for must in ("torch_tpgmm.mixtures.gmm.GMM.fit", "torch_tpgmm.mixtures.wrapped.WrappedGMM.fit", "torch_tpgmm.mixtures.tpgmm.TPGMM.fit",
                 "torch_tpgmm.baselines.hmm.HMM.fit", "torch_tpgmm.baselines.hmm.HMM.score",
                 "torch_tpgmm.baselines.pgmm.PGMM.fit", "torch_tpgmm.baselines.style_hmm.StyleHMM.fit",
                 "torch_tpgmm.baselines.parametric_hmm.ParametricHMM.fit", "torch_tpgmm.mixtures.initialisation.kbins"):
        assert must in seen, must


def _xy(T=40, M=3, D=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, T, dtype=torch.float64)
    X = torch.cat([torch.stack([t, *(torch.sin((3 + k) * t + m) for k in range(D - 1))], -1) for m in range(M)])
    return X + 0.01 * torch.randn(X.shape, generator=g, dtype=torch.float64), [T] * M


def test_em_fits_refuse_positional_lengths():
    from torch_tpgmm.baselines import HMM, PGMM, ParametricHMM, StyleHMM

    X, lengths = _xy(M=4)
    fr = _frames_for(X)
    calls = [lambda: tg.GMM(3, 3).fit(X, "kbins", 20, 1e-6, 1e-6, lengths),
             lambda: HMM(3, 3).fit(X, lengths, max_iter=10),
             lambda: PGMM(3, 1, 3).fit(X, fr, lengths, max_iter=10),
             lambda: tg.TPGMM(3, 1, 3).fit(X, fr, "kbins", 10, 1e-6, 1e-6, lengths),
             lambda: ParametricHMM(3, 1, 3).fit(X, fr, lengths, max_iter=10),
             lambda: StyleHMM(3, 1, 3).fit(X, fr, lengths, max_iter=10),
             lambda: tg.mixtures.initialisation.kbins(X.shape[0], 3, lengths)]
    for call in calls:
        with pytest.raises(TypeError, match="positional"):
            call()
    model = HMM(3, 3).fit(X, lengths=lengths, max_iter=10)
    with pytest.raises(TypeError, match="positional"):
        model.score(X, lengths)
    tp = tg.TPGMM(3, 1, 3).fit(X, fr, lengths=lengths, max_iter=200)
    with pytest.raises(TypeError, match="positional"):
        tp.score(X, fr, lengths)


def _frames_for(X):
    N = X.shape[0]
    A = torch.eye(3, dtype=X.dtype).expand(N, 1, 3, 3)
    b = torch.zeros(N, 1, 3, dtype=X.dtype) + torch.arange(N, dtype=X.dtype)[:, None, None] % 2
    return tg.Frames(A, b)


# ---------------------------------------------------------------------- rollout, forcing_weights
@pytest.mark.parametrize("cls", [ParametricDMP, DMPGPR])
def test_dmp_baselines_rollout(cls):
    X, frames, lengths, t = two_frame_demos(M=3, T=30)
    dt = float(t[1] - t[0])
    m = cls(2, 3).fit(X, frames, lengths=lengths, dt=dt)
    y = m.rollout(frames[0], 30, dt)
    assert y.shape == (30, 3) and bool(torch.isfinite(y).all())
    assert not hasattr(m, "reproduce")


def test_dmp_forcing_weights():
    from torch.func import functional_call

    y = torch.cumsum(torch.randn(60, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64), 0) * 0.05
    d = tg.DMP(2, 5, dtype=torch.float64).fit(y, 0.01)
    assert [n for n, _ in d.named_parameters()] == ["forcing_weights"]
    assert not hasattr(d, "weights")
    # functional_call swaps the forcing weights, and restores them
    w = d.forcing_weights.detach() + 0.1
    new = functional_call(d, {"forcing_weights": w}, (30,))[0]
    assert not torch.equal(new, d.rollout(30)[0])
    assert isinstance(d.forcing_weights, torch.nn.Parameter) and not torch.equal(d.forcing_weights, w)
    # a state_dict with another key is refused, naming it
    other = {("weights" if k == "forcing_weights" else k): v for k, v in d.state_dict().items()}
    with pytest.raises((ValueError, RuntimeError), match="forcing_weights|weights"):
        tg.DMP(2, 5, dtype=torch.float64).load_state_dict(other)
