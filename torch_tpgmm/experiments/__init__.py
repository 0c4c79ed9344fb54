"""The thesis's experiments as command-line programs (``python -m torch_tpgmm.experiments.<name>``).

- :mod:`.sweeping`: dust sweeping with missing frames on the WAM (4.2), the main job
  (``python -m torch_tpgmm demo``); :mod:`.sweeping_check`: its success test on the attractor only;
- :mod:`.pizza`: rolling out a pizza dough, with the Fig. 3.6 comparison (3.2);
- :mod:`.humanoid`: the COMAN's bimanual skills (3.3);
- :mod:`.reaching_demo`: the 2-D reaching demo with moving, occluded frames;
- :mod:`.comparison`: TP-GMM against the baselines on PbDlib's Data02 (Fig. 3.6; ``--data``);
- :mod:`.dmp_basis`: the DMP basis-function study (5.4).

Each module is imported on its own; this package imports none of them.
"""

__all__: list[str] = []
