"""DS-GMR on the simulated COMAN (thesis 3.3, (3.14)-(3.19)): both arms at 1 kHz in PyBullet.

At every control step ``n`` (``dt = 1 ms``) and for each hand ``h``:

1. **TP-GMR of the attractor** (3.8)-(3.9): ``N(y_hat_h, Sigma_h)`` of the virtual attractor
   given the input (time, or the box position) under the product (3.1)-(3.3) of the hand's
   candidate frames: the torso (robot frame), the box (object frame, moving along its path)
   and the *other hand's current executed position* (3.16)-(3.19), ``A = blockdiag(I_Di, I)``,
   ``b = (0, x_other)``.
2. **Stiffness** from the TP-GMR precision (``dynamics.stiffness_from_covariance``, bounded,
   log-linear): ``K^P_h = V diag(k) V^T``, ``k in [kP_min, kP_max]``.
3. **Virtual spring-damper system** (3.15): ``x_v'' = K^P (y_hat - x_v) - kV x_v'``, one
   semi-implicit Euler step. Its state ``x_v`` is the *impedance attractor* of the arm.
4. **Task-space impedance of each arm** through its Jacobian, with gravity compensation
   (operational-space inertia shaping, as ``RobotSim.impedance``):
   ``x'' = x_v'' + K_r (x_v - x) + D_r (x_v' - x')``, ``K_r = kr_scale K^P`` (the robot is
   stiff where the demonstrations were consistent), ``D_r = 2 sqrtm(K_r)``,
   ``tau = J^T Lambda (x'' ) + N^T M (k_n (q_rest - q) - d_n q') + g(q) + c(q, q')``,
   ``Lambda = (J M^-1 J^T)^-1``, each 4-DOF arm on its own (the torso is fixed: the two
   arms' inertia blocks are decoupled).

The coupling goes through the robot: a push on one hand moves its executed position, hence
the other hand's frame, hence the other hand's attractor (Fig. 3.11).

**What is evaluated per step (the speed-up).** The other-hand frame has ``A`` constant
(identity rotation: positions only) and only ``b = (0, x_other)`` moves. The product
precision of each component therefore does not depend on ``x_other`` and its mean is affine
in it: ``mu_i(n, x_o) = m_i(n) + S_i(n) x_o`` (3.2)-(3.3). Everything else is known before
the run (the box path is given), so :class:`StepTPGMR` precomputes, for all steps at once in
one batched torch call, the conditional means, gains and covariances of every component, as
one affine map per step: ``A[n] @ [1, x_o]`` gives the scaled input residuals and every
component's conditional mean ``y_i`` of both hands (their covariances ``Sigma_c,i`` do not
depend on ``x_o``). The per-step work is that product, the GMR
weights ``h_i`` (a softmax over K on Python floats) and the moment matching (3.9), a dozen
NumPy calls (:meth:`StepTPGMR.regress_affine`); it equals ``TPGMM.regress`` to rounding
(tests check it). Without the other-hand
frame (tracking) nothing depends on the state and every step's moments are computed before
the loop.

**Per step in the loop** (``BimanualController.run``), PyBullet: one ``getJointStates``, one
``getLinkStates`` (both hands), two ``calculateJacobian``, one ``calculateMassMatrix``, one
``calculateInverseDynamics``, one ``RobotSim.step``; in between a fixed, short sequence of
small NumPy calls on preallocated buffers (the speed is Python call overhead, so the count
matters, not the flops):

- the state read-out is one array ``[q, q', x, x', 1, x_other]``; the affine map reads its tail;
- moment matching (3.9) of both hands at once with block weights (2-D products);
- the stiffness acts through its eigenvectors: with ``D = [y - x_v; x_v - x; x_v' - x'; x_v']``
  (4, 6) and ``V`` the block-diagonal eigenvectors of both hands' covariances,
  ``R = ((D V) * k) V^T`` gives ``K^P (y - x_v)``, ``K^P (x_v - x)``, ``sqrtm(K^P) (x_v' - x')``
  and ``kV x_v'`` (the damping ``kV I = V diag(kV) V^T``) in three products, and
  ``[x_v''; a] = C R`` in one;
- the operational-space solve ``F = (J M^-1 J^T + eps)^-1 (a - J u)`` with the posture
  acceleration ``u = k_n (q_rest - q) - d_n q'`` (two LAPACK ``dposv``), and the torque
  ``tau = ID(q, q', u + M^-1 J^T F) = J^T F + M u + g + c`` from one inverse-dynamics call;
- one copy of the step's outputs into the record (the stiffness is recorded as its spectrum
  and formed after the loop).

``bench/bench_humanoid.py`` measures the loop and its split, and
``tests/test_humanoid.py::test_control_law_equals_reference`` checks the torques against the
plain formulas with the general functions (``TPGMM.regress``,
``dynamics.stiffness_from_covariance``, ``RobotSim.end_effector`` / ``mass_matrix`` /
``inverse_dynamics``) to 1e-12.

Shapes: ``T`` steps, ``H = 2`` hands in ``robot.end_links`` order (``RHand``, ``LHand``),
``K`` components, ``Di`` input dims, ``d = 3`` output dims.
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import List, Sequence

import numpy as np
import torch

from ..dynamics.spring_damper import SpringDamperSystem
from ..mixtures.frames import Frames
from ..sim.impedance import _spd_solve
from ..dynamics.stiffness import BlockStiffness

_IDENTITY_QUAT = [0.0, 0.0, 0.0, 1.0]
_exp = math.exp

__all__ = ["StepTPGMR", "HumanoidRun", "BimanualController", "Broom", "BroomSpec", "add_floor",
           "SimulationError",
           "arm_dofs"]


class SimulationError(RuntimeError):
    """The simulation failed: a NaN state, or a lost broom constraint."""


def arm_dofs(joint_names: Sequence[str]) -> np.ndarray:
    """Indices of each arm's joints in ``q``: (2, 4), rows right arm, left arm (COMAN names
    start with ``R`` / ``L``)."""
    r = [i for i, n in enumerate(joint_names) if n.startswith("R")]
    l_ = [i for i, n in enumerate(joint_names) if n.startswith("L")]
    if len(r) != len(l_) or not r:
        raise ValueError(f"joint_names: expected two arms named R*/L*, got {list(joint_names)}")
    return np.array([r, l_])


# ----------------------------------------------------------------------------------------
# TP-GMR with a moving other-hand frame, per step
# ----------------------------------------------------------------------------------------
class StepTPGMR:
    """TP-GMR (3.8)-(3.9) of one or several hands along a known input / frame schedule, with
    the other hand's pose (position ``x_o``, rotation ``R_o``) as a frame (3.16)-(3.19)
    (module docstring).

    systems: a :class:`~torch_tpgmm.dynamics.SpringDamperSystem` per hand (same ``Di``,
        ``d`` and ``K``), each on the inputs first, outputs last.
    inputs: (T, Di) the input of every step (time stamps, or the box position).
    shared: the frames other than the other hand, a Frames with batch (T,) or () (or None
        when the other hand is the only frame), the same for every hand (square ``A``).
    other_frame: index of the other-hand frame among each model's P frames, or None (the
        hands are not coupled; the product is then independent of the other hand).
    rotation_every: the other hands' rotations :meth:`set_rotation` gives at step ``n`` hold
        for the steps ``n .. n + rotation_every - 1`` (until set: identity).

    ``regress(n, x_other (H, d)) -> mean (H, d), covariance (H, d, d)``; ``x_other[h]`` is the
    position of the hand that serves as hand ``h``'s frame, ``set_rotation(n, R (H, d, d))``
    its rotation.

    How (the information form of the product (3.2)-(3.3)): with the other-hand frame
    ``A_o = blockdiag(I_Di, R_o)``, ``b_o = (0, x_o)`` (orthogonal), component ``i``'s product
    precision is ``Lam_i = Lam_s,i(n) + A_o P_i A_o^T`` (``P_i`` the inverse of its local
    covariance in that frame, ``Lam_s,i(n)`` the sum over the shared frames) and its
    information vector ``eta_i(x_o) = eta_s,i(n) + A_o P_i mu_i + (A_o P_i A_o^T) b_o``, affine
    in ``x_o``. GMR (3.8)-(3.9) in this form: the conditional covariance of the outputs is
    ``Sigma_c,i = Lam_OO^-1``, their conditional mean ``Lam_OO^-1 (eta_O - Lam_OI x_I)``, the
    input marginal's precision the Schur complement ``S_I = Lam_II - Lam_IO Lam_OO^-1 Lam_OI``
    and its mean ``S_I^-1 (eta_I - Lam_IO Lam_OO^-1 eta_O)``: with ``R_o`` fixed, the weights'
    residuals and the conditional means are affine in ``x_o`` (one matrix per step,
    :meth:`regress_affine`), the covariances do not depend on it.
    """

    def __init__(self, systems: Sequence[SpringDamperSystem], inputs: torch.Tensor, shared: Frames | None,
                 other_frame: int | None = -1, rotation_every: int = 10):
        if len(systems) == 0:
            raise ValueError("systems: at least one hand")
        s0 = systems[0]
        Di, d, P, K = s0.n_inputs, s0.n_outputs, s0.model.n_frames, s0.model.n_components
        for s in systems:
            if (s.n_inputs, s.n_outputs, s.model.n_frames, s.model.n_components) != (Di, d, P, K):
                raise ValueError("systems: every hand needs the same inputs, outputs, frames and components")
        if isinstance(rotation_every, bool) or not isinstance(rotation_every, int) or rotation_every < 1:
            raise ValueError(f"rotation_every: expected a positive int, got {rotation_every!r}")
        inputs = torch.as_tensor(inputs, dtype=s0.dtype)
        if inputs.dim() != 2 or inputs.shape[1] != Di or not bool(torch.isfinite(inputs).all()):
            raise ValueError(f"inputs: expected finite (T, {Di}), got {tuple(inputs.shape)}")
        T = inputs.shape[0]
        n_shared = P - (0 if other_frame is None else 1)
        if shared is None:
            if n_shared:
                raise ValueError(f"shared: the models have {P} frames; give the {n_shared} shared ones")
        else:
            if not isinstance(shared, Frames):
                raise ValueError(f"shared: expected a torch_tpgmm.Frames, got {type(shared).__name__}")
            if shared.n_frames != n_shared:
                raise ValueError(f"shared: expected {n_shared} frames (the models have {P}"
                                 f"{', one is the other hand' if other_frame is not None else ''}), "
                                 f"got {shared.n_frames}")
            if shared.batch_shape not in ((), (T,)):
                raise ValueError(f"shared: batch shape {tuple(shared.batch_shape)} must be () or ({T},)")
            if shared.A.shape[-1] != shared.A.shape[-2]:
                raise ValueError("shared: expected square frames (A (..., D, D))")
            shared = shared.expand(T) if not shared.batch_shape else shared
        self.inputs = inputs.detach().cpu().numpy().astype(np.float64)
        self.n_hands, self.n_steps, self.n_inputs, self.n_outputs, self.n_components = len(systems), T, Di, d, K
        self.coupled = other_frame is not None
        self.rotation_every = rotation_every
        #: True once :meth:`set_rotations` gave the rotations of every step (the control loop then
        #: does not read the hands' rotations)
        self.rotations_given = False
        parts = [self._information(s, shared, other_frame, T) for s in systems]
        self._Ls, self._es = (np.ascontiguousarray(np.stack([q[i] for q in parts], 1)) for i in (0, 1))  # (T, H, K, ..)
        self._Po, self._co, self._logw = (np.stack([q[i] for q in parts]) for i in (2, 3, 4))            # (H, K, ..)
        # the shared frames' precision is the same at every step when their A do not move (the box
        # translating, not turning): then a rotation block's precisions, their inverses and Schur
        # complements are computed once, only the information vectors vary with the step
        self._const_precision = bool(np.all(self._Ls == self._Ls[:1]))
        H = self.n_hands
        self._n_e = H * K * Di
        self._dims = (H, K, Di, d, self._n_e)
        # One affine map per step, v = A[n] @ [1, x_o(0), ..., x_o(H-1)], gives every hand's
        # scaled input residuals e / sqrt(2) (rows (H, K, Di)) and every component's
        # conditional mean y (rows (H, K, d)); hand h's rows depend on x_o(h) only (block
        # structure). The conditional covariances Sigma_c (T, H K, d d) do not depend on x_o.
        self.A = np.zeros((T, H * K * (Di + d), 1 + H * d))
        self._Ae = self.A[:, :self._n_e].reshape(T, H, K, Di, 1 + H * d)                  # views
        self._Ay = self.A[:, self._n_e:].reshape(T, H, K, d, 1 + H * d)
        self.c = np.zeros((T, H, K))
        self.Sc = np.zeros((T, H * K, d * d))
        if self.coupled:
            self._fill(0, T, np.broadcast_to(np.eye(d), (H, d, d)))
            self._z = np.ones(1 + H * d)
            # block weights (H, H K) of one step (:meth:`_mix`), zero off the diagonal blocks,
            # and a writable view (H, K) of those blocks (row h: columns h K .. h K + K - 1)
            self._W = np.zeros((H, H * K))
            self._W_diag = np.lib.stride_tricks.as_strided(self._W, shape=(H, K), strides=(8 * (H * K + K), 8))
        else:   # nothing depends on the state: every step's moments at once, vectorised
            self._fill(0, T, None)
            self._mean, self._cov = self._moments(self.c, self.A[..., 0], self.Sc)
            self.A = None

    @staticmethod
    @torch.no_grad()
    def _information(system: SpringDamperSystem, shared: Frames | None, other_frame, T: int) -> tuple:
        """One hand's product in information form (3.2)-(3.3): the shared frames' precision
        ``Lam_s`` (T, K, D, D) and information vector ``eta_s`` (T, K, D) per step (observed
        frames only), the other-hand frame's local precision ``P`` (K, D, D) and ``P mu``
        (K, D) (zeros when uncoupled), and the log-weights (K,), as float64 NumPy."""
        model = system.model
        P, K, D = model.n_frames, model.n_components, model.n_features
        mu, cov = model.means.detach(), model.covariances.detach()                   # (P, K, D), (P, K, D, D)
        prec = torch.cholesky_inverse(torch.linalg.cholesky(cov))
        j = None if other_frame is None else other_frame % P
        idx = [q for q in range(P) if q != j]
        Ls = torch.zeros(T, K, D, D, dtype=mu.dtype)
        es = torch.zeros(T, K, D, dtype=mu.dtype)
        if shared is not None:
            A, b = shared.A.to(mu.dtype), shared.b.to(mu.dtype)                     # (T, Ps, D, D), (T, Ps, D)
            m = shared.mask.to(mu.dtype)[..., None, None]                           # (T, Ps, 1, 1)
            Ainv = torch.linalg.inv(A).unsqueeze(-3)                                # (T, Ps, 1, D, D)
            lam = Ainv.transpose(-1, -2) @ prec[idx] @ Ainv                         # (T, Ps, K, D, D)
            g = (A.unsqueeze(-3) @ mu[idx].unsqueeze(-1)).squeeze(-1) + b.unsqueeze(-2)   # global means
            eta = (lam @ g.unsqueeze(-1)).squeeze(-1)                               # (T, Ps, K, D)
            Ls = (lam * m[..., None]).sum(1)
            es = (eta * m).sum(1)
        if j is None:
            Po, co = torch.zeros(K, D, D, dtype=mu.dtype), torch.zeros(K, D, dtype=mu.dtype)
        else:
            Po, co = prec[j], (prec[j] @ mu[j].unsqueeze(-1)).squeeze(-1)
        out = (Ls, es, Po, co, model.weights.detach().log())
        return tuple(v.cpu().numpy().astype(np.float64) for v in out)

    def set_rotation(self, n: int, rotation_other: np.ndarray) -> None:
        """The other hands' rotations ``R (H, d, d)`` (row h: the hand serving as hand h's frame)
        from step ``n`` for the next ``rotation_every`` steps: recomputes their affine maps."""
        if self.coupled:
            self._fill(n, min(n + self.rotation_every, self.n_steps), np.asarray(rotation_other, dtype=np.float64))

    def set_rotations(self, rotations: np.ndarray) -> None:
        """The other hands' rotations at every step, known before the run: ``rotations (T, H, d, d)``
        (row h: the hand serving as hand h's frame); all affine maps at once, exact per step."""
        R = np.asarray(rotations, dtype=np.float64)
        H, d = self.n_hands, self.n_outputs
        if R.shape != (self.n_steps, H, d, d) or not np.all(np.isfinite(R)):
            raise ValueError(f"rotations: expected finite ({self.n_steps}, {H}, {d}, {d}), got {R.shape}")
        if self.coupled:
            for n0 in range(0, self.n_steps, 1000):                               # (bounded memory)
                n1 = min(n0 + 1000, self.n_steps)
                self._fill(n0, n1, R[n0:n1])
        self.rotations_given = True

    def _fill(self, n0: int, n1: int, R: np.ndarray | None) -> None:
        """The affine maps of steps ``n0 .. n1 - 1`` (rows of ``A``, ``c``, ``Sc``) with the
        other-hand frames' rotations ``R (H, d, d)`` (None: uncoupled), vectorised over the steps,
        hands and components (class docstring)."""
        H, K, Di, d, _ = self._dims
        I, O = slice(0, Di), slice(Di, Di + d)
        mm, tr = np.matmul, (lambda M: np.swapaxes(M, -1, -2))  # noqa: E731
        # (k, H, K, D, D) (or (1, ...) when the same at every step), (k, H, K, D)
        Lam, eta = (self._Ls[:1] if self._const_precision else self._Ls[n0:n1]), self._es[n0:n1]
        if R is not None:                                                              # R (H, d, d) or (k, H, d, d)
            Po, co = self._Po, self._co
            Rk = R[..., None, :, :]                                                    # (..., H, 1, d, d)
            RP = mm(Rk, Po[..., O, :])                                                 # [R P_OI | R P_OO] (.., H, K, d, D)
            Lo = np.empty(RP.shape[:-2] + Po.shape[-2:])                               # A_o P A_o^T
            Lo[..., I, I] = Po[..., I, I]
            Lo[..., O, I] = RP[..., :Di]
            Lo[..., I, O] = tr(RP[..., :Di])
            Lo[..., O, O] = mm(RP[..., Di:], tr(Rk))
            cr = np.empty(Lo.shape[:-1])                                               # A_o P mu
            cr[..., I] = co[..., I]
            cr[..., O] = mm(Rk, co[..., O, None])[..., 0]
            Lam, eta = Lam + Lo, eta + cr
        L_OO, L_OI, L_II = Lam[..., O, O], Lam[..., O, I], Lam[..., I, I]
        Sig = np.linalg.inv(L_OO)                                                      # Sigma_c (k|1, H, K, d, d)
        cols = [L_OI] if R is None else [L_OI, np.broadcast_to(Lo[..., O, O], L_OO.shape)]   # eta(x) = eta + Lo[:, O] x
        W = mm(Sig, np.concatenate(cols, -1))
        WI = W[..., :Di]
        Wet = mm(Sig, eta[..., O, None])[..., 0]                                       # (k, H, K, d)
        L_IO = tr(L_OI)
        S = L_II - mm(L_IO, WI)                                                        # input marginal precision
        xi = self.inputs[n0:n1, None, None, :, None]                                   # (k, 1, 1, Di, 1)
        r0 = eta[..., I] - mm(L_IO, Wet[..., None])[..., 0] - mm(S, xi)[..., 0]
        y0 = Wet - mm(WI, xi)[..., 0]
        if Di == 1:                                                                    # (a scalar Schur complement)
            Lc = np.sqrt(S)
            Linv = 1.0 / Lc
            e0, logdet = Linv[..., 0] * r0, np.log(Lc[..., 0, 0])
        else:
            Lc = np.linalg.cholesky(S)
            Linv = np.linalg.inv(Lc)
            e0, logdet = mm(Linv, r0[..., None])[..., 0], np.log(np.diagonal(Lc, axis1=-2, axis2=-1)).sum(-1)
        r2 = math.sqrt(0.5)
        self._Ae[n0:n1, ..., 0] = r2 * e0
        self._Ay[n0:n1, ..., 0] = y0
        self.c[n0:n1] = self._logw + logdet
        self.Sc[n0:n1] = (0.5 * (Sig + tr(Sig))).reshape(-1, H * K, d * d)
        if R is not None:
            G = W[..., Di:]                                                            # d y / d x_o (k|1, H, K, d, d)
            E = r2 * mm(Linv, Lo[..., I, O] - mm(L_IO, G))                              # d e / d x_o (k|1, H, K, Di, d)
            for h in range(H):
                cs = slice(1 + h * d, 1 + (h + 1) * d)
                self._Ae[n0:n1, h, :, :, cs] = E[:, h]
                self._Ay[n0:n1, h, :, :, cs] = G[:, h]

    def _moments(self, c: np.ndarray, v: np.ndarray, Sc: np.ndarray):
        """GMR moments (3.8)-(3.9) of N steps from ``c (N, H, K)``, the affine map's output
        ``v (N, R)`` and the components' conditional covariances ``Sc (N, H K, d d)``: weights
        ``h_i ∝ exp(c_i - |e_i|^2 / 2)`` (softmax over K), means ``sum_i h_i y_i`` (N, H, d),
        covariances ``sum_i h_i (Sigma_c,i + (y_i - mean)(y_i - mean)^T)`` (N, H, d, d)."""
        N, (H, K, Di, d, ne) = v.shape[0], self._dims
        ee = v[:, :ne] * v[:, :ne]
        lh = c - (ee.reshape(N, H, K) if Di == 1 else ee.reshape(N, H, K, Di).sum(-1))  # (N, H, K)
        h = np.exp(lh - lh.max(-1, keepdims=True))
        h /= h.sum(-1, keepdims=True)
        W = np.zeros((N, H, H, K))
        W[:, np.arange(H), np.arange(H)] = h
        mean, cov = self._mix(W.reshape(N, H, H * K), v[:, ne:].reshape(N, H * K, d), Sc)
        return mean, cov.reshape(N, H, d, d)

    @staticmethod
    def _mix(W: np.ndarray, y: np.ndarray, Sc: np.ndarray, out_mean=None, out_cov=None):
        """Moment matching (3.9) of H hands at once with block weights: ``W (..., H, H K)`` row h
        holds hand h's GMR weights on its own K components and zeros elsewhere, component means
        ``y (..., H K, d)`` and covariances ``Sc (..., H K, d d)`` -> mean ``W y`` (..., H, d) and
        covariance ``W (Sc + dy dy^T)`` (..., H, d d), ``dy = y - mean`` of the component's hand
        (2-D products; ``out_*`` optional outputs)."""
        H, d = W.shape[-2], y.shape[-1]
        mm = np.dot if W.ndim == 2 else np.matmul      # (np.dot: ~2x less call overhead on 2-D)
        mean = mm(W, y, out=out_mean)                                                   # (..., H, d)
        dy = y.reshape(y.shape[:-2] + (H, -1, d)) - mean[..., None, :]                  # (..., H, K, d)
        O = (dy[..., :, None] * dy[..., None, :]).reshape(Sc.shape)                     # (..., H K, d d)
        O += Sc
        return mean, mm(W, O, out=out_cov)

    def regress(self, n: int, x_other: np.ndarray | None):
        """Mean (H, d) and moment-matched covariance (H, d, d) (3.8)-(3.9) at step ``n``;
        ``x_other (H, d)``, row h the hand serving as hand h's frame (ignored when uncoupled)."""
        if self.A is None:
            return self._mean[n], self._cov[n]
        z = self._z
        z[1:] = np.asarray(x_other, dtype=np.float64).reshape(-1)
        return self.regress_affine(n, z)

    def regress_affine(self, n: int, z: np.ndarray, out_mean=None, out_cov=None):
        """:meth:`regress` from ``z = [1, x_other (H d,)]`` (1 + H d,) as a flat array (the
        control loop passes a view of its state array); the K-softmax on Python floats (fewer
        calls than NumPy on K = 4). Returns mean (H, d) and covariance (H, d, d) (written into
        ``out_mean (H, d)``, ``out_cov (H, d d)`` if given)."""
        H, K, Di, d, ne = self._dims
        if self.A is None:
            mean, cov = self._mean[n], self._cov[n]
            if out_mean is not None:
                out_mean[...] = mean
            if out_cov is not None:
                out_cov[...] = cov.reshape(H, d * d)
            return mean, cov
        v = self.A[n].dot(z)                                                            # (R,)
        e = v[:ne]
        e = e * e
        lh = (self.c[n] - (e.reshape(H, K) if Di == 1 else e.reshape(H, K, Di).sum(-1))).tolist()
        rows = []
        for row in lh:
            m = max(row)
            ex = [_exp(a - m) for a in row]
            tot = sum(ex)
            rows.append([b / tot for b in ex])
        self._W_diag[...] = rows                   # the diagonal blocks of the block weights W
        mean, cov = self._mix(self._W, v[ne:].reshape(H * K, d), self.Sc[n], out_mean, out_cov)
        return mean, cov.reshape(H, d, d)


# ----------------------------------------------------------------------------------------
# the floor and the broom: a PyBullet body held by both hands, its head in contact with the floor
# ----------------------------------------------------------------------------------------
#: collision groups: the broom's head and the floor collide with each other only (the robot is
#: loaded without collision shapes in the humanoid tasks; the handle collides with nothing)
_GROUP_FLOOR, _GROUP_HEAD = 4, 8


def add_floor(sim, z: float, friction: float = 0.4, size=(1.2, 1.2), centre=(0.4, 0.0),
              rgba=(0.75, 0.75, 0.7, 1.0)) -> int:
    """A static floor (a 2 cm thick box, collision and visual) whose top face is at height ``z``
    (m, the robot's torso frame), lateral friction ``friction``, ``size`` (x, y) m centred at
    ``centre``. It collides with a :class:`Broom`'s head only. Returns the body id."""
    p, cid = sim.p, sim.cid
    half = [0.5 * size[0], 0.5 * size[1], 0.01]
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=list(rgba), physicsClientId=cid)
    body = p.createMultiBody(0.0, col, vis, [centre[0], centre[1], z - 0.01], physicsClientId=cid)
    p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=cid)
    p.setCollisionFilterGroupMask(body, -1, _GROUP_FLOOR, _GROUP_HEAD, physicsClientId=cid)
    return body


def _frame_of_axis(u: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) whose z column is the unit vector ``u`` and whose x column is horizontal
    (``up x u``, normalised; ``u`` must not be vertical)."""
    x = np.cross([0.0, 0.0, 1.0], u)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(u, x), u], -1)


def _rotation_matrices(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) as (x, y, z, w), normalised here (PyBullet's are float32), -> rotation
    matrices (..., 3, 3), orthogonal to rounding."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _quat(R: np.ndarray) -> list:
    """Quaternion (x, y, z, w) of a rotation matrix (3, 3) (scipy's robust conversion; the
    sign-of-differences formula fails for half-turns)."""
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat().tolist()


@dataclass(frozen=True)
class BroomSpec:
    """One broom's fixed geometry, the same in every demonstration and reproduction.

    Broom frame: origin at the head's centre, z along the handle (towards the hands). The grips
    are at ``grips (2,)`` m along z (right hand, left hand); the head is a box of half extents
    ``head_half (3,)`` in its own frame, rotated by ``head_rotation (3, 3)`` from the broom frame
    (its bottom face horizontal when the handle has its nominal direction). Masses (kg), the
    head's friction and its contact stiffness (N/m) and damping (N s/m): the bristles' compliance
    as PyBullet's soft contact (``changeDynamics(contactStiffness, contactDamping)``).
    """

    grips: tuple
    head_half: tuple
    head_rotation: tuple
    length: float
    radius: float = 0.012
    handle_mass: float = 0.25
    head_mass: float = 0.15
    friction: float = 0.4
    contact_stiffness: float = 2.0e4
    contact_damping: float = 200.0

    @classmethod
    def for_grips(cls, grip_right, grip_left, floor_z: float, press: float = 0.0,
                  head_half=(0.12, 0.03, 0.025), extra: float = 0.12, **options) -> "BroomSpec":
        """The broom held at the two grip points (3,) (right hand, left hand; the handle axis
        points from the right grip to the left one) whose head's bottom face lies ``press`` m
        below the floor top ``floor_z`` (the bristles pressed) when the hands are at the grips.
        The head's long side (``head_half[0]``) is horizontal and perpendicular to the handle's
        lean. ValueError if the handle is too flat (left grip not above the right one) or the
        floor is not below the hands."""
        gr, gl = np.asarray(grip_right, dtype=np.float64), np.asarray(grip_left, dtype=np.float64)
        gap = float(np.linalg.norm(gl - gr))
        u = (gl - gr) / gap
        if u[2] <= 0.2:
            raise ValueError("grip_left: the broom needs the left hand above the right hand (handle axis too flat)")
        hz = float(head_half[2])
        lam = (gr[2] - (floor_z - press + hz)) / u[2]         # right grip -> head centre, along -u
        if lam <= hz:
            raise ValueError(f"floor_z: {floor_z} is not below the hands")
        Rb = _frame_of_axis(u)
        lean = np.array([u[0], u[1], 0.0]) / np.hypot(u[0], u[1])
        Rh = np.stack([np.cross(lean, [0.0, 0.0, 1.0]), lean, [0.0, 0.0, 1.0]], -1)   # head in the world
        R_hb = Rb.T @ Rh
        return cls(grips=(lam, lam + gap), head_half=tuple(float(v) for v in head_half),
                   head_rotation=tuple(map(tuple, R_hb)), length=lam + gap + extra, **options)

    @property
    def gap(self) -> float:
        """Distance between the grips (m)."""
        return self.grips[1] - self.grips[0]


@dataclass
class Broom:
    """A broom (:class:`BroomSpec`) held by both hands: one rigid PyBullet body (the handle and
    the head as a compound shape; its frame is the broom frame of the spec) whose grip points are pinned to the hands by two
    ``JOINT_POINT2POINT`` constraints (the hands hold it like two ball joints: COMAN has no wrists
    or hands, thesis 3.3.1.1); it collides with the floor only (the head touches it: friction,
    soft contact). Built by :meth:`attach` from the hands' current positions.

    ``check`` reads from PyBullet the grips, the head's bottom point and its contact with the
    floor (:meth:`state`), and raises :class:`SimulationError` when a grip drifts more than
    ``tolerance`` from its hand.
    """

    body: int
    constraints: List[int]
    spec: BroomSpec
    floor: int
    floor_z: float
    tolerance: float = 0.05

    @classmethod
    def attach(cls, sim, spec: BroomSpec, floor: int, floor_z: float, tolerance: float = 0.05,
               max_force: float = 500.0) -> "Broom":
        """Place the broom with its handle through the hands' current positions (the right grip at
        the right hand) and pin the grips to the hands. ``floor``: the body of :func:`add_floor`
        whose top face is at ``floor_z``."""
        p, cid = sim.p, sim.cid
        X = np.array([st[4] for st in p.getLinkStates(sim.body, sim.ee_indices, computeForwardKinematics=1,
                                                        physicsClientId=cid)])
        xr, xl = X[0], X[1]
        u = (xl - xr) / np.linalg.norm(xl - xr)
        if u[2] <= 0.2:
            raise ValueError("sim: the broom needs the left hand above the right hand (handle axis too flat)")
        Rb = _frame_of_axis(u)
        origin = xr - spec.grips[0] * u                          # the head's centre
        L, r = spec.length, spec.radius
        q_head = _quat(np.array(spec.head_rotation))
        kinds, frame = [p.GEOM_CYLINDER, p.GEOM_BOX], dict(radii=[r, 0.0], lengths=[L, 0.0],
                                                              halfExtents=[[0.0, 0.0, 0.0], list(spec.head_half)])
        frame_pos, frame_orn = [[0.0, 0.0, 0.5 * L], [0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0, 1.0], q_head]
        vis = p.createVisualShapeArray(kinds, **frame, visualFramePositions=frame_pos,
                                       visualFrameOrientations=frame_orn,
                                       rgbaColors=[[0.6, 0.4, 0.2, 1], [0.9, 0.8, 0.2, 1]], physicsClientId=cid)
        col = p.createCollisionShapeArray(kinds, **frame, collisionFramePositions=frame_pos,
                                          collisionFrameOrientations=frame_orn, physicsClientId=cid)
        # the centre of mass of a uniform handle and the head (PyBullet derives the inertia from the shapes)
        m = spec.handle_mass + spec.head_mass
        com = np.array([0.0, 0.0, spec.handle_mass * 0.5 * L / m])
        body = p.createMultiBody(baseMass=m, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                 basePosition=origin.tolist(), baseOrientation=_quat(Rb),
                                 baseInertialFramePosition=com.tolist(), physicsClientId=cid)
        p.setCollisionFilterGroupMask(body, -1, _GROUP_HEAD, _GROUP_FLOOR, physicsClientId=cid)  # the floor only
        p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.05, lateralFriction=spec.friction,
                         contactStiffness=spec.contact_stiffness, contactDamping=spec.contact_damping,
                         physicsClientId=cid)
        cons = []
        for e, li in enumerate(sim.ee_indices):
            cons.append(p.createConstraint(sim.body, li, body, -1, p.JOINT_POINT2POINT, [0, 0, 0], [0, 0, 0],
                                           [0.0, 0.0, spec.grips[e] - com[2]], physicsClientId=cid))  # (COM frame)
            p.changeConstraint(cons[-1], maxForce=max_force, physicsClientId=cid)
        return cls(body, cons, spec, floor, float(floor_z), tolerance)

    def __post_init__(self):
        hx, hy, hz = self.spec.head_half
        box = np.array([[sx * hx, sy * hy, -hz] for sx in (-1, 1) for sy in (-1, 1)])
        self._corners = box @ np.array(self.spec.head_rotation).T      # (4, 3) in the broom frame
        s = self.spec
        self._com = np.array([0.0, 0.0, s.handle_mass * 0.5 * s.length / (s.handle_mass + s.head_mass)])

    def detach(self, sim) -> None:
        """Remove the constraints and the broom from the simulation."""
        for c in self.constraints:
            sim.p.removeConstraint(c, physicsClientId=sim.cid)
        sim.p.removeBody(self.body, physicsClientId=sim.cid)
        self.constraints = []

    def state(self, sim) -> tuple:
        """Read from PyBullet: points (3, 3) = right grip, left grip, the head's lowest point
        (world); floor (3,) = [height of the head's lowest point above the floor top (m; negative:
        below it), penetration (m: the deepest of the head-floor contact points PyBullet reports
        after the last step, ``-contactDistance``, 0 without contact), total normal force (N)]."""
        p, cid = sim.p, sim.cid
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=cid)
        R = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        o = np.array(pos) - R @ self._com                  # PyBullet's base position is its centre of mass
        corners = o + self._corners @ R.T                  # the head's bottom corners (its centre is the origin)
        low = corners[np.argmin(corners[:, 2])]
        grips = o + np.outer(self.spec.grips, R[:, 2])
        cps = p.getContactPoints(self.body, self.floor, physicsClientId=cid)
        pen = max([0.0] + [-c[8] for c in cps])
        force = sum(c[9] for c in cps)
        return np.vstack([grips, low[None]]), np.array([low[2] - self.floor_z, pen, force])

    def check(self, sim, hands: np.ndarray, t: float) -> tuple:
        """:meth:`state`; raises :class:`SimulationError` if a grip is ``tolerance`` away from its hand."""
        pts, floor = self.state(sim)
        gap = np.linalg.norm(pts[:2] - hands, axis=-1)
        if not np.all(np.isfinite(pts)) or np.any(gap > self.tolerance):
            raise SimulationError(f"broom constraint lost at t = {t:.3f} s: grip-hand distances {gap} m "
                                  f"(tolerance {self.tolerance} m)")
        return pts, floor


# ----------------------------------------------------------------------------------------
# the closed loop
# ----------------------------------------------------------------------------------------
@dataclass
class HumanoidRun:
    """One reproduction, one row per 1 kHz step: t (T,); q, qd (T, n); x, xd (T, 2, 3) executed
    hands (RHand, LHand); x_ref, xd_ref (T, 2, 3) the virtual spring-damper state (3.15) (the
    impedance attractor); attractor (T, 2, 3) TP-GMR ``y_hat``; R (T, 2, 3, 3) the hands'
    rotations (PyBullet's link orientations); covariance, stiffness
    (T, 2, 3, 3) (``K^P`` of (3.15), 1/s^2); inputs (T, Di); broom (T, 3, 3) grips and the head's
    lowest point, broom_floor (T, 3) [head height above the floor, contact penetration, normal
    force] (:meth:`Broom.state`, read from PyBullet) or None; frame_rotation (T, 2, 3, 3) the
    rotations the other-hand frames used, if the caller records them; timing {part: seconds}."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    x: np.ndarray
    xd: np.ndarray
    R: np.ndarray
    x_ref: np.ndarray
    xd_ref: np.ndarray
    attractor: np.ndarray
    covariance: np.ndarray
    stiffness: np.ndarray
    inputs: np.ndarray
    broom: np.ndarray | None = None
    broom_floor: np.ndarray | None = None
    frame_rotation: np.ndarray | None = None
    timing: dict = field(default_factory=dict)

    def tracking_rms(self, hands: Sequence[int] = (0, 1), t_min: float = 0.0) -> float:
        """RMS distance between executed hands and their impedance attractors (m)."""
        m = self.t >= t_min
        e = np.linalg.norm(self.x[m][:, list(hands)] - self.x_ref[m][:, list(hands)], axis=-1)
        return float(np.sqrt(np.mean(e ** 2)))

    @property
    def joint_acceleration(self) -> np.ndarray:
        """(T, n) rad/s^2 by finite differences of the measured joint velocities."""
        return np.gradient(self.qd, self.t, axis=0)


class BimanualController:
    """Both arms of a :class:`~torch_tpgmm.sim.RobotSim` ("coman") driven by DS-GMR (module docstring).

    systems: (right, left) :class:`SpringDamperSystem` (``robot.end_links`` order).
    kr_scale: robot impedance stiffness ``K_r = kr_scale K^P``.
    k_null: null-space posture gain (1/s^2) towards ``q_rest``.
    """

    def __init__(self, sim, systems: Sequence[SpringDamperSystem], kr_scale: float = 9.0, k_null: float = 25.0):
        if len(systems) != 2 or len(sim.ee_indices) != 2:
            raise ValueError("systems: expected (right, left) for a two-handed robot")
        for s in systems:
            if not isinstance(s, SpringDamperSystem) or s.n_outputs != 3:
                raise ValueError("systems: expected SpringDamperSystem with 3 outputs per hand")
            if s.stiffness_mode == "precision" and s.precision_range is None:
                raise ValueError("systems: calibrate the precision range first")
        self.sim, self.systems = sim, list(systems)
        self.kr_scale, self.k_null = float(kr_scale), float(k_null)
        self.dofs = arm_dofs(sim.robot.joint_names)
        self._eps6 = 1e-8 * np.eye(6)
        self._d_null = 2.0 * math.sqrt(self.k_null)
        s = self.systems
        self.kV = np.array([x.kV for x in s])
        const = [x.stiffness_mode == "constant" for x in s]
        self.k_min = np.array([x.kP if c else x.kP_min for x, c in zip(s, const)])
        self.k_max = np.array([x.kP if c else x.kP_max for x, c in zip(s, const)])
        # (constant stiffness: k_min = k_max = kP, any range)
        self.lo = np.array([1.0 if c else x.precision_range[0] for x, c in zip(s, const)])
        self.hi = np.array([2.0 if c else max(x.precision_range[1], x.precision_range[0] * (1 + 1e-12))
                            for x, c in zip(s, const)])
        # the rows of D = [y - x_v; x_v - x; x_v' - x'] are multiplied by K, K, sqrtm(K)
        self._stiffness = BlockStiffness(self.k_min, self.k_max, self.lo, self.hi, powers=(1.0, 1.0, 0.5))
        self._kV6 = np.repeat(self.kV, 3)
        self._dr = 2.0 * math.sqrt(self.kr_scale)                  # K_r = kr K^P, D_r = 2 sqrtm(K_r)
        # [av; a6] = C2 R, R rows K (y - x_v), K (x_v - x), sqrtm(K) (x_v' - x'), kV x_v' (the
        # damping kV I = V diag(kV) V^T acts through the same eigenvectors)
        self._C2 = np.array([[1.0, 0.0, 0.0, -1.0], [1.0, self.kr_scale, self._dr, -1.0]])
        n = sim.n
        self._nq = n
        self._Cu = np.hstack([-self.k_null * np.eye(n), -self._d_null * np.eye(n)])   # u = Cu [q; q'] + k q_rest
        self._D = np.empty((4, 6))
        # the state array of a step: [q, q', x (6,), x' (6,), 1, x_other (6,)]
        self._xx = slice(2 * n, 2 * n + 12)
        self._z = slice(2 * n + 12, 2 * n + 19)

    def hands(self):
        """Executed hand positions (2, 3) and velocities (2, 3) from PyBullet."""
        sim = self.sim
        st = sim.p.getLinkStates(sim.body, sim.ee_indices, computeLinkVelocity=1, computeForwardKinematics=1,
                                 physicsClientId=sim.cid)
        return np.array([s[4] for s in st]), np.array([s[6] for s in st])

    def torques(self, q, qd, a_des, q_rest):
        """Impedance torques (n,) for desired hand accelerations ``a_des (2, 3)`` (module
        docstring, item 4); returns (tau (n,), J (6, n))."""
        q, qd = np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64)
        ql, qdl = q.tolist(), qd.tolist()
        J, M = self.sim.jacobians_and_inertia(ql)
        tau = self._impedance(ql, qdl, np.concatenate([q, qd]), J, M,
                              np.asarray(a_des, dtype=np.float64).reshape(6),
                              self.k_null * np.asarray(q_rest, dtype=np.float64))
        return np.array(tau), J

    def _impedance(self, ql: list, qdl: list, qqd: np.ndarray, J, M, a6, ku) -> list:
        """Operational-space impedance torques (a list, ``robot.joint_names`` order) of both arms
        at once, from the stacked (6, n) Jacobian ``J`` and ``M`` (n, n) (the arms' blocks are
        decoupled, so this equals two per-arm solves, with fewer calls): the posture
        acceleration ``u = k_n (q_rest - q) - d_n q'`` (``ku = k_n q_rest``, ``qqd = [q, q']``),
        ``F = (J M^-1 J^T + eps)^-1 (a6 - J u)``, ``tau = ID(q, q', u + M^-1 J^T F)``, which is
        ``J^T F + M u + g + c`` (module docstring, item 4) with one inverse-dynamics call."""
        u = self._Cu.dot(qqd)                     # (np.dot: ~2x less call overhead than @ on 2-D)
        u += ku
        X = _spd_solve(M, J.T)                                                    # M^-1 J^T (n, 6)
        L = J.dot(X)
        L += self._eps6
        F = _spd_solve(L, a6 - J.dot(u))
        return self.sim.inverse_dynamics_list(ql, qdl, (u + X.dot(F)).tolist())

    def _buffer(self):
        """One step's outputs in one array (96,), so that a record is one copy: views
        ``vb`` (3, 6) = [y, x_v, x_v'], ``cov`` (2, 9), ``V`` (6, 6) (off-diagonal blocks 0),
        ``k`` (4, 6) (the gains along the eigenvectors: rows k, k, sqrt k of the stiffness, and
        the constant damping kV); returns (buf, views)."""
        buf = np.zeros(96)
        vb, cov, V, k = buf[:18].reshape(3, 6), buf[18:36].reshape(2, 9), buf[36:72].reshape(6, 6), buf[72:].reshape(4, 6)
        k[3] = self._kV6
        return buf, (vb, vb[0].reshape(2, 3), cov, cov.reshape(2, 3, 3), V, k)

    def _law(self, regressor: StepTPGMR, n: int, ql: list, qdl: list, state: np.ndarray, views, ku):
        """The control law of step ``n`` on the step's state array ``state`` = [q, q', x (6,),
        x' (6,), 1, x_other (6,)] and the buffer views of :meth:`_buffer` (``vb[1:]``: the
        virtual systems; written: the attractor ``vb[0]``, ``cov``, ``V``, ``k``). Returns tau
        (list) and ``av (6,)`` of (3.15)."""
        vb, y23, cov9, cov, V, k = views
        regressor.regress_affine(n, state[self._z], y23, cov9)    # (3.8)-(3.9), other hand's frame
        self._stiffness.spectrum(cov, V, k[:3])                    # K^P = V diag(k[0]) V^T, sqrtm: k[2]
        D = self._D
        np.subtract(vb[0], vb[1], out=D[0])                        # y - x_v
        np.subtract(vb[1:], state[self._xx].reshape(2, 6), out=D[1:3])  # x_v - x, x_v' - x'
        D[3] = vb[2]                                               # x_v'
        R = D.dot(V)
        R *= k                                                     # k rows: k, k, sqrt k, kV
        R = R.dot(V.T)             # rows K (y - x_v), K (x_v - x), sqrtm(K) (x_v' - x'), kV x_v'
        av, a6 = self._C2.dot(R)   # (3.15); av + K_r (x_v - x) + D_r (x_v' - x')
        J, M = self.sim.jacobians_and_inertia(ql)
        return self._impedance(ql, qdl, state[:2 * self._nq], J, M, a6, ku), av

    def law(self, regressor: StepTPGMR, n: int, ql: list, qdl: list, q, qd, x, xd, xv, vv, q_rest, R=None):
        """The control law of step ``n`` (module docstring, items 1-4) at the measured state:
        joints ``ql, qdl`` (lists) and ``q, qd`` (n,) arrays (``robot.joint_names`` order), hands
        ``x, xd`` (6,) stacked (right, left), virtual systems ``xv, vv`` (6,), posture ``q_rest``,
        the hands' rotations ``R (2, 3, 3)`` (right, left; given: the regressor's other-hand
        frames take them from step ``n``, :meth:`StepTPGMR.set_rotation`).
        Returns torques ``tau (n,)``, the virtual acceleration ``av (6,)`` of (3.15), the
        attractor ``y (6,)``, covariance (2, 3, 3) and stiffness ``K^P`` (6, 6) (block-diagonal).
        A pure function of its arguments (PyBullet's dynamics calls take the state as input);
        :meth:`run` evaluates the same law step by step."""
        if R is not None:
            regressor.set_rotation(n, np.asarray(R, dtype=np.float64)[::-1])
        x = np.asarray(x, dtype=np.float64).reshape(6)
        state = np.concatenate([np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64), x,
                                np.asarray(xd, dtype=np.float64).reshape(6), [1.0], x[3:], x[:3]])
        buf, views = self._buffer()
        vb, _, _, cov, V, k = views
        vb[1], vb[2] = xv, vv
        tau, av = self._law(regressor, n, list(ql), list(qdl), state, views, self.k_null * np.asarray(q_rest, dtype=np.float64))
        return np.array(tau), av, vb[0].copy(), cov.copy(), (V * k[0]) @ V.T

    def run(self, regressor: StepTPGMR, q0, q_rest=None, box_path: np.ndarray | None = None,
            broom: BroomSpec | None = None, floor: tuple | None = None, record_every: int = 1) -> HumanoidRun:
        """Run ``regressor.n_steps`` steps from rest at ``q0`` (n,), the null-space posture towards
        ``q_rest`` (n,) or one posture per step (T, n) (default ``q0``). ``box_path (T, 3)`` moves
        the tracked object "box" (if the sim has one) for the pictures; ``broom`` attaches a
        :class:`Broom` of that spec at the start, in contact with ``floor = (body, top z)``
        (:func:`add_floor`), and removes it at the end. The other-hand frames take the hands'
        executed rotations, read from PyBullet every ``regressor.rotation_every`` steps, unless
        the regressor was given them for every step (:meth:`StepTPGMR.set_rotations`). Pushes registered with ``sim.add_push`` act during the run
        (``RobotSim.step`` applies them, with the torque noise). Raises
        :class:`SimulationError` on a NaN state or torque, or a lost constraint.

        Per step: one ``getJointStates`` and one ``getLinkStates`` (both hands) made into one
        state array (every ``regressor.rotation_every`` steps also the hands' rotations for the
        other-hand frames, :meth:`StepTPGMR.set_rotation`), the law (:meth:`law`: TP-GMR, the
        stiffness spectrum, the virtual systems,
        ``RobotSim.jacobians_and_inertia``, the operational-space solve and one inverse-dynamics
        call), ``RobotSim.step``; both hands' vectors are stacked (6,) and the stiffness and
        damping act through the eigenvectors of both hands at once (block-diagonal). The
        stiffness matrices are recorded as their spectra and formed after the loop. ``timing``
        holds the wall time (``time.perf_counter``) of the two parts: ``control_s`` (state
        read-out and the law) and ``record_and_step_s`` (records, box, ``RobotSim.step``)."""
        sim = self.sim
        if regressor.n_hands != 2 or regressor.n_outputs != 3:
            raise ValueError("regressor: expected two hands with 3 outputs")
        if record_every < 1:
            raise ValueError(f"record_every: expected >= 1, got {record_every}")
        T = regressor.n_steps
        if box_path is not None:
            box_path = np.asarray(box_path, dtype=np.float64)
            if box_path.shape != (T, 3):
                raise ValueError(f"box_path: expected ({T}, 3), got {box_path.shape}")
        sim.reset(q0)
        q_rest = np.asarray(q0 if q_rest is None else q_rest, dtype=np.float64)
        if q_rest.shape not in ((sim.n,), (T, sim.n)):
            raise ValueError(f"q_rest: expected ({sim.n},) or ({T}, {sim.n}) (a posture per step), got {q_rest.shape}")
        ku_all = self.k_null * q_rest
        ku = ku_all if ku_all.ndim == 1 else None
        if broom is not None and floor is None:
            raise ValueError("floor: the broom needs a floor (body, z) from add_floor")
        broom = Broom.attach(sim, broom, *floor) if broom is not None else None
        p, cid, body, jidx, ee = sim.p, sim.cid, sim.body, sim.joint_indices, sim.ee_indices
        x, _ = self.hands()
        buf, views = self._buffer()
        vb = views[0]                                              # [y, x_v, x_v'] (3.15), stacked hands
        vb[1] = x.reshape(6)
        xv, vv = vb[1], vb[2]
        dt = sim.dt
        n_rec, nq = (T + record_every - 1) // record_every, sim.n
        n_state = 2 * nq + 12
        r_state = np.empty((n_rec, n_state))                       # [q, qd, x, xd] per recorded step
        r_buf = np.empty((n_rec, buf.size))                        # the law's outputs (:meth:`_buffer`)
        tt = np.empty(n_rec)
        brooms = np.empty((n_rec, 3, 3)) if broom is not None else None
        broom_floor = np.empty((n_rec, 3)) if broom is not None else None
        fromiter, chain = np.fromiter, itertools.chain
        n_all = n_state + 7 + 8                                    # + the hands' quaternions (x, y, z, w)
        r_quat = np.empty((n_rec, 8))
        law, step, isfinite = self._law, sim.step, math.isfinite
        t_gmr = t_sim = 0.0
        clock = time.perf_counter                                  # (thread_time costs ~1 us a call)
        box_id = sim.objects.get("box") if box_path is not None else None
        box_list = box_path.tolist() if box_id is not None else None
        one = (1.0,)
        every = regressor.rotation_every if regressor.coupled and not regressor.rotations_given else T + 1
        set_rotation = regressor.set_rotation
        for n in range(T):
            c0 = clock()
            js = p.getJointStates(body, jidx, physicsClientId=cid)
            lr, ll = p.getLinkStates(body, ee, computeLinkVelocity=1, computeForwardKinematics=1,
                                     physicsClientId=cid)
            ql, qdl = [s[0] for s in js], [s[1] for s in js]
            hands = lr[4] + ll[4] + lr[6] + ll[6] + one + ll[4] + lr[4] + lr[5] + ll[5]  # x, x', 1, others, quats
            if not isfinite(sum(ql) + sum(qdl) + sum(hands)):                        # one scalar check
                raise SimulationError(f"simulation step failed at t = {sim.t:.3f} s: non-finite state")
            state = fromiter(chain(ql, qdl, hands), float, n_all)  # one array per step
            if n % every == 0:                                     # the other hands' rotations (3.17)/(3.19)
                set_rotation(n, _rotation_matrices(fromiter(chain(ll[5], lr[5]), float, 8).reshape(2, 4)))
            tau, av = law(regressor, n, ql, qdl, state, views, ku if ku is not None else ku_all[n])
            c1 = clock()
            if n % record_every == 0:
                i = n // record_every
                tt[i] = sim.t
                r_state[i], r_buf[i], r_quat[i] = state[:n_state], buf, state[n_state + 7:]
                if broom is not None:
                    brooms[i], broom_floor[i] = broom.check(sim, state[2 * nq:2 * nq + 6].reshape(2, 3), sim.t)
            if box_id is not None:
                p.resetBasePositionAndOrientation(box_id, box_list[n], _IDENTITY_QUAT, physicsClientId=cid)
            try:
                step(tau)                                          # + torque noise and pushes
            except ValueError as err:
                raise SimulationError(f"impedance: non-finite torque at t = {sim.t:.3f} s") from err
            av *= dt                                               # semi-implicit Euler of (3.15)
            vv += av
            xv += dt * vv
            c2 = clock()
            t_gmr += c1 - c0
            t_sim += c2 - c1
        r_vb, r_V, r_k = r_buf[:, :18].reshape(n_rec, 3, 6), r_buf[:, 36:72].reshape(n_rec, 6, 6), r_buf[:, 72:78]
        K = (r_V * r_k[:, None, :]) @ r_V.transpose(0, 2, 1)                         # (n_rec, 6, 6)
        rec = dict(q=r_state[:, :nq], qd=r_state[:, nq:2 * nq], x=r_state[:, 2 * nq:2 * nq + 6],
                   xd=r_state[:, 2 * nq + 6:], attractor=r_vb[:, 0], x_ref=r_vb[:, 1], xd_ref=r_vb[:, 2],
                   covariance=np.ascontiguousarray(r_buf[:, 18:36]).reshape(n_rec, 2, 3, 3),
                   stiffness=np.stack([K[:, :3, :3], K[:, 3:, 3:]], 1))
        for k_ in ("x", "xd", "x_ref", "xd_ref", "attractor"):
            rec[k_] = np.ascontiguousarray(rec[k_]).reshape(n_rec, 2, 3)
        rec["q"], rec["qd"] = np.ascontiguousarray(rec["q"]), np.ascontiguousarray(rec["qd"])
        if broom is not None:
            broom.detach(sim)
        rec["R"] = _rotation_matrices(r_quat.reshape(n_rec, 2, 4))           # the hands' rotations (PyBullet)
        return HumanoidRun(t=tt, inputs=regressor.inputs[::record_every], broom=brooms, broom_floor=broom_floor,
                           timing=dict(control_s=t_gmr, record_and_step_s=t_sim, steps=T), **rec)
