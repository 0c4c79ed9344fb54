"""PyBullet harness for the thesis's robots (3.2, 4.2).

- :mod:`.harness`: :class:`RobotSim`, a robot in its own PyBullet client (torque control,
  computed torque, task-space impedance, scripted demonstrations, replay);
- :mod:`.impedance`: task-space impedance control (3.15) by operational-space inertia shaping;
- :mod:`.records`: what a run records (:class:`Demonstration`, :class:`Execution`, :class:`Push`).

PyBullet itself is imported when a simulation is created, not by this import.
"""
from .harness import RobotSim
from .records import Demonstration, Execution, Push, resample

__all__ = ["RobotSim", "Demonstration", "Execution", "Push", "resample"]
