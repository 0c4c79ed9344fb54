"""Independent NumPy transcriptions of the thesis's equations, the references of the tests.

Written for clarity, not speed: float64 NumPy, loops over components, frames and (where it
reads better) datapoints, every step citing the equation it transcribes. They share no code
with ``torch_tpgmm`` (they import nothing from it), so a test comparing the library with
them compares two independent readings of the same equations.

- :mod:`reference.em`: EM of the mixtures (GMM building blocks, TP-GMM with both E-steps
  and missing frames, the wrapped GMM, the standard PGMM), k-bins initialisation.
- :mod:`reference.hmm`: forward-backward and Baum-Welch (HMM), the parametric HMM, the
  style machine's training stages.
- :mod:`reference.tpgmr`: the product of linearly transformed Gaussians, GMR, TP-GMR and
  frame importance.
- :mod:`reference.manifolds`: quaternion algebra, parallel transport on S^3, linear
  quadratic tracking as one KKT system.
"""
