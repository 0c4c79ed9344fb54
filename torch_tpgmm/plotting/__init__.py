"""Figures (matplotlib is an optional dependency, imported inside each function).

- :mod:`.axes`: axes-level helpers (covariance ellipses, GMR tubes, trajectories, frames,
  frame importance);
- :mod:`.task_parameterized`: the thesis's TP-GMM figures of Ch. 3-4 built from them.
"""
from .axes import ellipse_parameters, plot_frame_importance, plot_frames, plot_gmm_ellipses, plot_gmr, plot_trajectories
from .task_parameterized import (plot_demos_in_frames, plot_importance_timelines, plot_precision, plot_reproductions,
                                 plot_tpgmm_overview)

__all__ = ["plot_gmm_ellipses", "plot_gmr", "plot_trajectories", "plot_frames", "plot_frame_importance",
           "ellipse_parameters", "plot_demos_in_frames", "plot_reproductions", "plot_importance_timelines",
           "plot_precision", "plot_tpgmm_overview"]
