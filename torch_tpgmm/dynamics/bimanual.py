"""Two arms coupled through the other-hand frame (thesis 3.3, (3.16)-(3.19)).

:class:`BimanualSystem`: two hands, each with its own :class:`~torch_tpgmm.dynamics.SpringDamperSystem`
and TP-GMM whose last candidate frame is the *other hand*, ``A = blockdiag(I_in, R_other)``,
``b = (0, x_other)`` (3.17)/(3.19), built at every step from the other hand's current state;
both hands are integrated jointly (semi-implicit Euler, as :mod:`torch_tpgmm.dynamics`), so
pushing one hand moves the other where the demonstrations coupled them.

Shapes: ``d`` output (position) dimensions, ``Di`` input dimensions, ``D = Di + d``; ``T``
steps; ``...`` leading dims of independent rollouts.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..core.persistence import PersistentModel
from .spring_damper import Rollout, SpringDamperSystem
from ..mixtures.frames import Frames
from ..core.validation import check_positive_int, check_tensor

__all__ = ["BimanualSystem"]


class BimanualSystem(PersistentModel, nn.Module):
    """Two spring-damper systems coupled through the other-hand frame (3.16)-(3.19).

    Each hand's TP-GMM has, among its P candidate frames, one attached to the other hand,
    ``A = blockdiag(I_Di, R_other)``, ``b = (0, x_other)``, updated at every step of
    :meth:`rollout`; the remaining P - 1 frames (box, torso, ...) are given to :meth:`rollout`.

    Parameters
    ----------
    left : SpringDamperSystem
        The left hand's system.
    right : SpringDamperSystem
        The right hand's system (same inputs and output dimension ``d`` as ``left``).
    other_frame : int, default -1
        Index of the other-hand frame among the P candidate frames.

    Raises
    ------
    ValueError
        If the two systems do not match or ``other_frame`` is out of range.
    """

    # saving / loading (PersistentModel): both hands' configurations and the coupling frame,
    # the hands' calibrations and TP-GMMs in the state_dict
    @property
    def _fitted(self) -> bool:
        return self.left.is_fitted and self.right.is_fitted

    @_fitted.setter
    def _fitted(self, value) -> None:
        pass

    def _config(self) -> dict:
        return dict(left=self.left._config(), right=self.right._config(), other_frame=self.other_frame)

    @classmethod
    def _from_config(cls, config: dict, dtype):
        return cls(SpringDamperSystem._from_config(config["left"], dtype),
                   SpringDamperSystem._from_config(config["right"], dtype), other_frame=config["other_frame"])

    def __init__(self, left: SpringDamperSystem, right: SpringDamperSystem, other_frame: int = -1):
        super().__init__()
        for name, s in (("left", left), ("right", right)):
            if not isinstance(s, SpringDamperSystem):
                raise ValueError(f"{name}: expected a SpringDamperSystem, got {type(s).__name__}")
        if left.n_inputs != right.n_inputs or left.n_outputs != right.n_outputs:
            raise ValueError("right: must have the same inputs and outputs as left")
        if left.model.n_frames != right.model.n_frames:
            raise ValueError("right: must have as many candidate frames as left")
        P = left.model.n_frames
        if isinstance(other_frame, bool) or not isinstance(other_frame, int) or not -P <= other_frame < P:
            raise ValueError(f"other_frame: expected a frame index in [-{P}, {P}), got {other_frame!r}")
        self.left, self.right = left, right
        self.other_frame = other_frame % P

    @property
    def n_frames(self) -> int:
        """Number P of candidate frames of each hand (the other-hand frame included)."""
        return self.left.model.n_frames

    @classmethod
    def from_demonstrations(cls, inputs: Tensor, x_left: Tensor, x_right: Tensor, frames: Frames | None,
                            lengths: Sequence[int], dt: float, n_components: int,
                            rotation_left: Tensor | None = None, rotation_right: Tensor | None = None,
                            **options) -> "BimanualSystem":
        """Fit both hands from bimanual demonstrations.

        The other-hand frame (3.17)/(3.19), ``A = blockdiag(I_Di, R_other)``, ``b = (0, x_other)``,
        is appended as the last frame of each hand.

        Parameters
        ----------
        inputs : Tensor (N, Di) or (N,)
            Driving inputs of every datapoint (time stamps, or an object's position).
        x_left : Tensor (N, d)
            Left-hand positions.
        x_right : Tensor (N, d)
            Right-hand positions.
        frames : Frames or None
            The P - 1 shared candidate frames per datapoint (batch ``(N,)``), or None when the other
            hand is the only frame.
        lengths : sequence of int
            Samples per demonstration.
        dt : float
            Sampling step (s).
        n_components : int or (int, int)
            K of each hand's TP-GMM (a pair: left, right).
        rotation_left : Tensor (N, d, d) or None, default None
            The left hand's rotation, the ``R_other`` of the right hand's other-hand frame
            (default identity: positions only).
        rotation_right : Tensor (N, d, d) or None, default None
            The right hand's rotation, the ``R_other`` of the left hand's other-hand frame.
        **options
            Passed on to :meth:`SpringDamperSystem.from_demonstrations`.

        Returns
        -------
        BimanualSystem

        Raises
        ------
        ValueError
            Naming the argument, on bad shapes or values.
        """
        inputs = check_tensor(inputs, "inputs")
        if inputs.dim() == 1:
            inputs = inputs.unsqueeze(-1)
        rots = {}
        for name, r in (("rotation_left", rotation_left), ("rotation_right", rotation_right)):
            if r is not None:
                r = check_tensor(r, name)
                d = x_left.shape[-1]
                if r.shape != (inputs.shape[0], d, d):
                    raise ValueError(f"{name}: expected ({inputs.shape[0]}, {d}, {d}), got {tuple(r.shape)}")
            rots[name] = r
        Ks = n_components if isinstance(n_components, (tuple, list)) else (n_components, n_components)
        systems = []
        for x, other, rot, K in ((x_left, x_right, rots["rotation_right"], Ks[0]),
                                 (x_right, x_left, rots["rotation_left"], Ks[1])):
            oth = cls.other_hand_frames(check_tensor(other, "x_right" if other is x_right else "x_left"), inputs.shape[1],
                                        rot)
            fr = oth if frames is None else Frames.cat([frames, oth], dim="frames")
            systems.append(SpringDamperSystem.from_demonstrations(inputs, x, fr, lengths, dt, K, **options))
        return cls(*systems)

    @staticmethod
    def other_hand_frames(x_other: Tensor, n_inputs: int = 1, rotation: Tensor | None = None) -> Frames:
        """The other hand as a frame (3.17)/(3.19): ``A = blockdiag(I_Di, R)``, ``b = (0, x_other)``.

        Parameters
        ----------
        x_other : Tensor (..., d)
            The other hand's position.
        n_inputs : int, default 1
            ``Di``, the number of input dimensions the frame passes through.
        rotation : Tensor (..., d, d) or None, default None
            The other hand's orientation ``R`` (identity when None).

        Returns
        -------
        Frames
            Batch ``(...)``, one frame.
        """
        return Frames(*BimanualSystem._other_hand_Ab(x_other, n_inputs, rotation), validate=False)

    @staticmethod
    def _other_hand_Ab(x_other: Tensor, n_inputs: int, rotation: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """A (..., 1, D, D), b (..., 1, D) of the other-hand frame (3.17)/(3.19)."""
        d = x_other.shape[-1]
        kw = dict(dtype=x_other.dtype, device=x_other.device)
        D = n_inputs + d
        batch = x_other.shape[:-1]
        A = torch.eye(D, **kw).expand(*batch, 1, D, D)
        if rotation is not None:
            batch = torch.broadcast_shapes(batch, rotation.shape[:-2])
            A = A.expand(*batch, 1, D, D).clone()
            A[..., 0, n_inputs:, n_inputs:] = rotation
        b = torch.cat([torch.zeros(*x_other.shape[:-1], n_inputs, **kw), x_other], -1).unsqueeze(-2)
        return A, b

    def _frames_at(self, fixed: Frames | None, n: int, x_other: Tensor, rotation: Tensor | None, n_inputs: int):
        oA, ob = self._other_hand_Ab(x_other, n_inputs, rotation)
        if fixed is None:
            return Frames(oA, ob, validate=False)
        A, b, m = fixed.A, fixed.b, fixed.mask
        if fixed.batch_shape:  # (..., T): the step's frames
            A, b, m = A[..., n, :, :, :], b[..., n, :, :], m[..., n, :]
        batch = torch.broadcast_shapes(A.shape[:-3], oA.shape[:-3], ob.shape[:-2])
        P1 = A.shape[-3]
        parts_A = [A.expand(*batch, *A.shape[-3:]), oA.expand(*batch, *oA.shape[-3:])]
        parts_b = [b.expand(*batch, *b.shape[-2:]), ob.expand(*batch, *ob.shape[-2:])]
        parts_m = [m.expand(*batch, P1), torch.ones(*batch, 1, dtype=torch.bool, device=m.device)]
        j = self.other_frame
        if j != self.n_frames - 1:  # put the other hand at its index
            order = list(range(P1))
            order.insert(j, P1)
            idx = torch.tensor(order, device=A.device)
            cat = lambda xs, dim: torch.cat(xs, dim).index_select(dim, idx)  # noqa: E731
        else:
            cat = torch.cat
        return Frames(cat(parts_A, -3), cat(parts_b, -2), cat(parts_m, -1), validate=False)

    def rollout(self, n_steps: int, dt: float, frames: Frames | None = None, inputs: Tensor | None = None,
                x0_left: Tensor | None = None, x0_right: Tensor | None = None,
                perturbation_left: Tensor | None = None, perturbation_right: Tensor | None = None,
                rotation_left: Tensor | None = None, rotation_right: Tensor | None = None,
                substeps: int = 1) -> tuple[Rollout, Rollout]:
        """Integrate both hands jointly.

        At every step each hand's frames are completed with the other hand's *current* position;
        TP-GMR of both hands, stiffness, and one semi-implicit Euler step of both.

        Parameters
        ----------
        n_steps : int
            Number of steps ``T``.
        dt : float
            Time step (s).
        frames : Frames or None, default None
            The P - 1 shared candidate frames, batch ``(T,)``, ``(..., T)`` or ``()``; None when the
            other hand is the only frame.
        inputs : Tensor (..., T, Di) or None, default None
            Driving input per step (default: time ``n dt``).
        x0_left : Tensor (..., d) or None, default None
            Start of the left hand. Default (both None): at rest, at the midpoint of the two hands'
            attractors at step 0 from the shared frames, offset by the other-hand frames; one start
            given: the other hand's attractor relative to it.
        x0_right : Tensor (..., d) or None, default None
            Start of the right hand (as ``x0_left``).
        perturbation_left : Tensor (..., T, d) or None, default None
            Extra acceleration of the left hand per step (e.g. :func:`push`).
        perturbation_right : Tensor (..., T, d) or None, default None
            Extra acceleration of the right hand per step.
        rotation_left : Tensor (..., T, d, d) or None, default None
            Orientation of the left hand (its frame's ``R``; default identity).
        rotation_right : Tensor (..., T, d, d) or None, default None
            Orientation of the right hand.
        substeps : int, default 1
            Integration substeps per step.

        Returns
        -------
        left, right : Rollout
            Each hand's trajectory.

        Raises
        ------
        ValueError
            Naming the argument, on bad shapes or values.
        """
        L, R = self.left, self.right
        n_steps = check_positive_int(n_steps, "n_steps")
        substeps = check_positive_int(substeps, "substeps")
        dt = L._check_dt(dt, substeps)
        R._check_dt(dt, substeps)
        kw = dict(dtype=L.dtype, device=L.model.means.device)
        t, inputs = L._step_inputs(n_steps, dt, inputs)
        if frames is not None:
            if not isinstance(frames, Frames):
                raise ValueError(f"frames: expected a torch_tpgmm.Frames, got {type(frames).__name__}")
            if frames.n_frames != self.n_frames - 1:
                raise ValueError(f"frames: expected {self.n_frames - 1} shared frames (the other hand is added), "
                                 f"got {frames.n_frames}")
            if frames.batch_shape and frames.batch_shape[-1] != n_steps:
                raise ValueError(f"frames: leading shape {tuple(frames.batch_shape)} must end with n_steps={n_steps}")
        elif self.n_frames != 1:
            raise ValueError(f"frames: the models have {self.n_frames} frames; give the {self.n_frames - 1} shared ones")
        d, Di = L.n_outputs, L.n_inputs
        us = []
        for name, u in (("perturbation_left", perturbation_left), ("perturbation_right", perturbation_right)):
            if u is not None:
                u = check_tensor(u, name, L.dtype)
                if u.dim() < 2 or u.shape[-2:] != (n_steps, d):
                    raise ValueError(f"{name}: expected (..., {n_steps}, {d}), got {tuple(u.shape)}")
            us.append(u)
        rots = []
        for name, r in (("rotation_left", rotation_left), ("rotation_right", rotation_right)):
            if r is not None:
                r = check_tensor(r, name, L.dtype)
                if r.dim() < 3 or r.shape[-3:] != (n_steps, d, d):
                    raise ValueError(f"{name}: expected (..., {n_steps}, {d}, {d}), got {tuple(r.shape)}")
            rots.append(r)

        def regress(system, n, x_other, rot_other, other_observed=True):
            fr = self._frames_at(frames, n, x_other, None if rot_other is None else rot_other[..., n, :, :], Di)
            if not other_observed:
                if self.n_frames == 1:
                    raise ValueError("x0_left, x0_right: give the starts when the other hand is the only frame")
                keep = torch.ones(self.n_frames, dtype=torch.bool, device=fr.A.device)
                keep[self.other_frame] = False
                fr = Frames(fr.A, fr.b, fr.mask & keep, validate=False)
            xi = inputs[..., n, :]
            B = torch.broadcast_shapes(fr.batch_shape, xi.shape[:-1])
            if not B:  # a single rollout: regress one query
                mean, cov = system.model.regress(xi.reshape(1, Di), fr.expand(1), system.input_dims, system.output_dims)
                return mean[0], cov[0]
            return system.model.regress(xi.expand(*B, Di), fr.expand(*B), system.input_dims, system.output_dims)

        # starts (default): each hand's attractor at step 0, at rest
        xl = None if x0_left is None else check_tensor(x0_left, "x0_left", L.dtype)
        xr = None if x0_right is None else check_tensor(x0_right, "x0_right", L.dtype)
        if xl is None or xr is None:
            # without the other-hand frame (mask False: the product over the remaining frames,
            # which anchor the absolute position). Iterating with the other-hand frame would
            # let the pair drift: the common mode of two mutually coupled hands is only
            # weakly restored.
            # Where both are free, the absolute placement (their midpoint) comes from those
            # frames and the relative placement from the other-hand frames (the mean of the
            # two hands' predictions of their offset).
            gl = xl if xl is not None else regress(L, 0, torch.zeros(d, **kw), rots[1], other_observed=False)[0]
            gr = xr if xr is not None else regress(R, 0, torch.zeros(d, **kw), rots[0], other_observed=False)[0]
            if xl is None and xr is None:
                rel = 0.5 * ((gr - regress(L, 0, gr, rots[1])[0]) + (regress(R, 0, gl, rots[0])[0] - gl))
                mid = 0.5 * (gl + gr)
                gl, gr = mid - 0.5 * rel, mid + 0.5 * rel
            elif xl is None:
                gl = regress(L, 0, xr, rots[1])[0]  # the given hand anchors the other one
            elif xr is None:
                gr = regress(R, 0, xl, rots[0])[0]
            xl, xr = gl, gr
        for name, v in (("x0_left", xl), ("x0_right", xr)):
            if v.shape[-1] != d:
                raise ValueError(f"{name}: expected (..., {d}), got {tuple(v.shape)}")
        vl, vr = torch.zeros_like(xl), torch.zeros_like(xr)
        h = dt / substeps
        rec = {k: [] for k in ("xl", "vl", "al", "yl", "cl", "Kl", "xr", "vr", "ar", "yr", "cr", "Kr")}
        for n in range(n_steps):  # closed loop: each hand's frames depend on the other's state
            yl, cl = regress(L, n, xr, rots[1])
            yr, cr = regress(R, n, xl, rots[0])
            Kl, Kr = L.stiffness(cl), R.stiffness(cr)
            ul = None if us[0] is None else us[0][..., n, :]
            ur = None if us[1] is None else us[1][..., n, :]
            al = L.acceleration(xl, vl, yl, Kl, ul)
            ar = R.acceleration(xr, vr, yr, Kr, ur)
            for k, v in (("xl", xl), ("vl", vl), ("al", al), ("yl", yl), ("cl", cl), ("Kl", Kl),
                         ("xr", xr), ("vr", vr), ("ar", ar), ("yr", yr), ("cr", cr), ("Kr", Kr)):
                rec[k].append(v)
            for s in range(substeps):
                if s:
                    al = L.acceleration(xl, vl, yl, Kl, ul)
                    ar = R.acceleration(xr, vr, yr, Kr, ur)
                vl, vr = vl + h * al, vr + h * ar
                xl, xr = xl + h * vl, xr + h * vr

        def stack(key, matrix=False):
            vals = torch.broadcast_tensors(*rec[key])
            return torch.stack(vals, -3 if matrix else -2)

        out = []
        for side in ("l", "r"):
            out.append(Rollout(x=stack("x" + side), xd=stack("v" + side), xdd=stack("a" + side),
                               attractor=stack("y" + side), covariance=stack("c" + side, True),
                               stiffness=stack("K" + side, True), t=t))
        return out[0], out[1]

    def frames_along(self, rollout_other: Rollout, frames: Frames | None, n_inputs: int = 1,
                     rotation_other: Tensor | None = None) -> Frames:
        """The P candidate frames of one hand along a reproduction, from the *other* hand's path.

        Parameters
        ----------
        rollout_other : Rollout
            The other hand's rollout; its ``x (..., T, d)`` places the other-hand frame.
        frames : Frames or None
            The P - 1 shared candidate frames (None: the other hand is the only frame).
        n_inputs : int, default 1
            ``Di``.
        rotation_other : Tensor (..., T, d, d) or None, default None
            The other hand's rotation along the path (default identity).

        Returns
        -------
        Frames
            Batch ``(..., T)``, P frames (e.g. for ``TPGMM.frame_importance``).
        """
        oth = self.other_hand_frames(rollout_other.x, n_inputs, rotation_other)
        if frames is None:
            return oth
        batch = torch.broadcast_shapes(frames.batch_shape, oth.batch_shape)
        A = torch.cat([frames.A.expand(*batch, *frames.A.shape[-3:]), oth.A.expand(*batch, *oth.A.shape[-3:])], -3)
        b = torch.cat([frames.b.expand(*batch, *frames.b.shape[-2:]), oth.b.expand(*batch, *oth.b.shape[-2:])], -2)
        return Frames(A, b, validate=False)
