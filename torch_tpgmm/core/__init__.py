"""The bottom layer: pure tensor functions every model builds on.

- :mod:`.gaussian`: Gaussian algebra in Cholesky form (log-density, product, linear
  transform, conditioning), App. B and (3.2)-(3.3);
- :mod:`.linalg`: the small-matrix kernels of TP-GMM and TP-GMR, chunking under a memory bound
  (:func:`set_max_memory`, :func:`get_max_memory`);
- :mod:`.validation`: the input checks of every public entry point;
- :mod:`.persistence`: fitted state, hyperparameters with the weights, ``save`` / ``load``.
"""
from . import gaussian, linalg, persistence, validation
from .linalg import get_max_memory, set_max_memory
from .persistence import PersistentModel
from .validation import ArgumentTypeError

__all__ = ["gaussian", "linalg", "validation", "persistence", "set_max_memory", "get_max_memory",
           "PersistentModel", "ArgumentTypeError"]
