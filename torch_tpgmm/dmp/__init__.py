"""Dynamic movement primitives learned by WLS or GMR (thesis Ch. 5, (5.1)-(5.13)).

- :mod:`.canonical`: discrete (5.2) and periodic (5.5) phase, in closed form.
- :mod:`.forcing`: target force (5.7), RBF / von Mises bases, WLS (5.6); how each learner
  treats the phase factor ``x`` of (5.3) is documented there.
- :mod:`.integrate`: exact, batched, loop-free integration of the transformation system.
- :class:`DMP`: the module (``forcing="wls" | "gmr1" | "gmr2"``, ``periodic=...``).
- :mod:`.tp`: TP-GMM on the DMP phase (3.4), when :mod:`torch_tpgmm.mixtures.tpgmm` is available.
"""
from .canonical import discrete_phase, periodic_phase, time_grid
from .forcing import finite_differences, target_force
from .integrate import integrate, integrate_recurrence
from .model import DMP, n_parameters
from .tp import PhaseTPGMM, phase_frames

__all__ = [
    "DMP",
    "n_parameters",
    "discrete_phase",
    "periodic_phase",
    "time_grid",
    "finite_differences",
    "target_force",
    "integrate",
    "integrate_recurrence",
    "PhaseTPGMM",
    "phase_frames",
]
