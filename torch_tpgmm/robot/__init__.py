"""Robots as float64 pytorch-kinematics chains (3.2, 4.2): URDFs, FK, Jacobians, IK, skills.

- :mod:`.urdf`: the project's URDFs (:func:`robot_path`, :func:`robots_dir`) and the float64
  chain builder :func:`build_chain`;
- :mod:`.kinematics`: :class:`Robot` and :func:`load_robot`;
- :mod:`.ik`: batched damped-least-squares inverse kinematics (:class:`IKResult`);
- :mod:`.skills`: skills composed with forward kinematics (GMR / DMP / TP-GMR through FK, fine-tuning).
"""
from . import skills
from .ik import IKResult, orientation_error
from .kinematics import Robot, load_robot
from .urdf import ROBOTS, build_chain, robot_path, robots_dir

__all__ = ["Robot", "load_robot", "IKResult", "orientation_error", "ROBOTS", "build_chain", "robot_path",
           "robots_dir", "skills"]
