"""The thesis's comparison methods (Ch. 2, 3.2), behind one interface with ``TPGMM``.

Frame-based models (Tables 3.2-3.4)::

    model = Cls(n_components, n_frames, n_features, **options)
    model.fit(X (N, D), frames, *, lengths=None)
    mean, cov = model.regress(x_in (T, Di), frames, input_dims, output_dims)

- ``MultiStreamGMR``: a GMM per frame, GMR in each frame, product of the projections (Table 3.2).
- ``PGMM``: standard parametric GMM, centres linear in the task parameters (Table 3.3, (3.10)).
- ``GPRTrajectoryDatabase``: a GMM per demonstration and GPR from task parameters to the
  GMM parameters (Table 3.4, (3.11)-(3.13)).
- ``ParametricHMM``: parametric HMM (Wilson and Bobick 1999, Krüger et al. 2010), means linear in
  the task parameters and transitions in the likelihood ((2.36), 2.2.5); PGMM is its
  transition-free case.
- ``StyleHMM``: style machine (Brand and Hertzmann 2000), output densities
  ``N(mu_i + U_i v, Sigma_i + W_i v)`` with a learned style ``v`` ((2.11)-(2.13), 2.2.1), the
  style of a new situation by a linear map from the task parameters.
- ``HMM(n_states, n_features)``: Baum-Welch in log space and GMR weighted by the forward
  variable ((2.1)-(2.10), (2.28)-(2.33)); ``.fit(X, lengths=...)``, ``.regress(x_in, input_dims, output_dims)``.
- ``GaussianProcess``: SE-kernel GP regression with marginal-likelihood hyper-parameters
  ((2.23)-(2.27)), shared with the DMP-GPR baseline.
- ``ParametricDMP``, ``DMPGPR``: DMP-based baselines ((2.20)-(2.27)), ``.fit(X, frames, *, lengths, dt)``
  and ``.rollout(frames, n_steps, dt)``.
"""
from .dmp_gpr import DMPGPR
from .gpr import GaussianProcess
from .gpr_database import GPRTrajectoryDatabase
from .hmm import HMM
from .multistream import MultiStreamGMR
from .parametric_dmp import ParametricDMP
from .parametric_hmm import ParametricHMM
from .pgmm import PGMM
from .style_hmm import StyleHMM

__all__ = ["MultiStreamGMR", "PGMM", "GPRTrajectoryDatabase", "ParametricHMM", "StyleHMM", "HMM", "GaussianProcess",
           "ParametricDMP", "DMPGPR"]
