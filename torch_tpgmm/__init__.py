"""torch_tpgmm: task-parameterized Gaussian mixture models as differentiable PyTorch modules.

Implements the methods of T. Alizadeh, *Statistical Learning of Task Modulated Human
Movements Through Demonstration* (2014): TP-GMM with moving and partially observable
frames (Ch. 3-4), statistical dynamical systems (3.3), DMPs learned by GMR (Ch. 5), the
baselines it compares against (Ch. 2, 3.2), and robots with differentiable kinematics;
beyond the thesis, mixtures on Riemannian manifolds for orientations (``manifolds``) and
linear quadratic tracking (``control``).

One subpackage per layer, each importing only from the layers below it: :mod:`.core`,
:mod:`.mixtures`, :mod:`.dmp`, :mod:`.dynamics`, :mod:`.baselines`, :mod:`.robot`, :mod:`.sim`,
:mod:`.tasks`, :mod:`.experiments`; beside them :mod:`.plotting` and :mod:`.datasets`.
Everything is imported on first access, so ``import torch_tpgmm`` is fast and needs neither
PyBullet nor matplotlib.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> module that defines it (imported on first access)
_LAZY_ATTRS = {
    "GMM": "torch_tpgmm.mixtures.gmm",
    "Frames": "torch_tpgmm.mixtures.frames",
    "TPGMM": "torch_tpgmm.mixtures.tpgmm",
    "PatternTPGMM": "torch_tpgmm.mixtures.observation_patterns",
    "WrappedGMM": "torch_tpgmm.mixtures.wrapped",
    "DMP": "torch_tpgmm.dmp.model",
    "RiemannianGMM": "torch_tpgmm.manifolds.gmm",
    "RiemannianTPGMM": "torch_tpgmm.manifolds.tpgmm",
    "SpringDamperSystem": "torch_tpgmm.dynamics.spring_damper",
    "BimanualSystem": "torch_tpgmm.dynamics.bimanual",
    "ConvergenceWarning": "torch_tpgmm.exceptions",
    "NotFittedError": "torch_tpgmm.exceptions",
    "set_max_memory": "torch_tpgmm.core.linalg",
    "get_max_memory": "torch_tpgmm.core.linalg",
}
_SUBPACKAGES = ("core", "mixtures", "manifolds", "control", "dmp", "dynamics", "baselines", "robot", "sim", "tasks", "experiments",
                "plotting", "datasets")

__all__ = sorted(_LAZY_ATTRS) + list(_SUBPACKAGES)


def __getattr__(name: str):
    if name in _SUBPACKAGES:
        value = importlib.import_module(f"torch_tpgmm.{name}")
    elif name in _LAZY_ATTRS:
        value = getattr(importlib.import_module(_LAZY_ATTRS[name]), name)
    else:
        raise AttributeError(f"module 'torch_tpgmm' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(__all__) | {"__version__"})
