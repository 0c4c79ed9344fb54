"""Demonstration data: generators of the project's own tasks and loaders of external data sets.

- :mod:`.synthetic`: the 2-D reaching task with moving, occluded frames (the README's main job);
- :mod:`.via_points`: a via-point task with missing frames (Ch. 4);
- :mod:`.observation_patterns`: a task whose behaviour depends on which frames are seen (Ch. 6);
- :mod:`.bimanual`: the clapping task of the bimanual dynamical system (3.16)-(3.19);
- :mod:`.dmp`: LASA handwriting, the periodic walking / clapping signals (Table 5.1) and the
  Chapter-5 release's demonstration (:func:`~.dmp.load_dmp_gmr_fixture`);
- :mod:`.pbdlib`: PbDlib's ``Data02`` demonstrations and frame sets (:func:`~.pbdlib.load_pbdlib`).

External data sets are not shipped (their licences differ from the package's): their loaders read
the folder the caller names, e.g. a clone's ``tests/data``.
"""
from . import bimanual, dmp, observation_patterns, pbdlib, synthetic, via_points
from .bimanual import BimanualDemos, clapping_task
from .dmp import lasa_shapes, load_dmp_gmr_fixture, load_lasa, periodic_dataset
from .observation_patterns import (observation_pattern_ground_truth, observation_pattern_task,
                                   sample_observation_pattern_situations)
from .pbdlib import load_pbdlib
from .synthetic import TaskDemos, reaching_ground_truth, reaching_task, sample_reaching_situations
from .via_points import sample_via_point_situations, via_point_ground_truth, via_point_task

__all__ = ["TaskDemos", "reaching_task", "reaching_ground_truth", "sample_reaching_situations", "via_point_task",
           "via_point_ground_truth", "sample_via_point_situations", "BimanualDemos", "clapping_task", "lasa_shapes",
           "load_lasa", "periodic_dataset", "load_dmp_gmr_fixture", "load_pbdlib", "synthetic", "via_points", "bimanual",
           "dmp", "pbdlib", "observation_patterns", "observation_pattern_task", "observation_pattern_ground_truth",
           "sample_observation_pattern_situations"]
