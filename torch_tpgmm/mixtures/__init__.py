"""Gaussian mixture models and their regressions (thesis Ch. 2-4, and beyond it for frames).

- :mod:`.em`: the one EM driver of every mixture (history, stopping, best iterate, restarts);
- :mod:`.initialisation`: initial responsibilities (k-bins, k-means++, random);
- :class:`GMM` (:mod:`.gmm`), :class:`WrappedGMM` (:mod:`.wrapped`);
- :class:`Frames` (:mod:`.frames`): task parameters as coordinate frames ``x = A z + b``;
- :class:`TPGMM` (:mod:`.tpgmm`) with TP-GMR and frame importance (:mod:`.tpgmr`), (3.1)-(3.9), (4.1)-(4.9);
- :mod:`.gmr`: Gaussian mixture regression (2.29)-(2.31).

Beyond the thesis (its Ch. 6 open questions on frames):

- :class:`PatternTPGMM` (:mod:`.observation_patterns`): behaviour that depends on which frames are seen;
- :func:`impute_frames` (:mod:`.missing_frames`): missing-frame strategies (mean, broad, inferred frames);
- :func:`infer_frames` (:mod:`.frame_inference`): frames estimated from an observed movement;
- :func:`repeat_role` (:mod:`.frame_roles`): more frames of a role at reproduction than demonstrated;
- :func:`select_frames`, :func:`frame_relevance` (:mod:`.frame_selection`): which candidate frames to keep.
"""
from . import (em, frame_inference, frame_roles, frame_selection, gmr, initialisation, missing_frames,
               observation_patterns)
from .frame_inference import FrameInference, frame_log_likelihood, impute_missing_demonstration_frames, infer_frames
from .frame_roles import RepeatedRole, repeat_role, role_components, role_instance_frames
from .frame_selection import FrameSelection, frame_relevance, select_frames
from .frames import Frames, block_diag_frames, rotation_2d
from .gmm import GMM
from .gmr import ConditionalMixture, conditional_mixture, regress
from .missing_frames import ReferenceFrames, broad_scale, impute_frames, mean_frames
from .observation_patterns import PatternTPGMM
from .tpgmm import TPGMM
from .wrapped import WrappedGMM, lattice, wrap

__all__ = ["GMM", "WrappedGMM", "Frames", "TPGMM", "PatternTPGMM", "rotation_2d", "block_diag_frames", "regress",
           "conditional_mixture", "ConditionalMixture", "lattice", "wrap",
           "impute_frames", "mean_frames", "broad_scale", "ReferenceFrames",
           "infer_frames", "frame_log_likelihood", "impute_missing_demonstration_frames", "FrameInference",
           "repeat_role", "role_components", "role_instance_frames", "RepeatedRole",
           "select_frames", "frame_relevance", "FrameSelection",
           "em", "gmr", "initialisation", "missing_frames", "frame_inference", "observation_patterns", "frame_roles",
           "frame_selection"]
