"""Statistical dynamical systems (thesis 3.3, (3.14)-(3.19)).

- :mod:`.spring_damper`: :class:`SpringDamperSystem`, a virtual spring-damper system (3.15)
  driven by TP-GMR, learned from demonstrations through their attractor paths;
- :mod:`.bimanual`: :class:`BimanualSystem`, two coupled hands (3.16)-(3.19);
- :mod:`.stiffness`: the one map from a precision to a stiffness (and damping from a stiffness),
  also used by the robot tasks' impedance control.
"""
from .bimanual import BimanualSystem
from .spring_damper import Rollout, SpringDamperSystem, attractor_path, demonstration_attractors, push
from .stiffness import BlockStiffness, damping_from_stiffness, precision_eigen, precision_range_of, stiffness_from_covariance

__all__ = ["SpringDamperSystem", "BimanualSystem", "Rollout", "attractor_path", "demonstration_attractors", "push",
           "stiffness_from_covariance", "damping_from_stiffness", "precision_eigen", "precision_range_of",
           "BlockStiffness"]
