"""Controllers from learned models: linear quadratic tracking (LQT) of a time-varying
reference by a double integrator, batched and differentiable, and the reference ``(mu, Q)``
built from a GMR / TP-GMR (means and precisions).

    import torch_tpgmm as tg
    mu, Q = tg.control.reference_from_regression(tp, t, [0], [1, 2], frames=frames, dt=dt)
    x, u = tg.control.lqt(mu[1:], Q[1:], x0, dt=dt, r=1e-2)        # x (T, 2d), u (T-1, d)
    gains = tg.control.lqt_gains(mu[1:], Q[1:], dt=dt, r=1e-2)      # u_t = k_t - K_t x_t

Methods beyond the thesis (whose controller maps precisions to stiffness, (3.14)-(3.19)):
Calinon's PbDlib minimal-intervention LQT; see :mod:`torch_tpgmm.control.tracking`.
"""
from .reference import reference_from_regression, tracking_reference
from .tracking import LQTGains, double_integrator, lqt, lqt_cost, lqt_gains, rollout

__all__ = ["lqt", "lqt_gains", "lqt_cost", "rollout", "LQTGains", "double_integrator", "tracking_reference",
           "reference_from_regression"]
