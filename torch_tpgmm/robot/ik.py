"""Batched damped-least-squares inverse kinematics on the pytorch-kinematics Jacobian.

:func:`inverse_kinematics` solves for a :class:`~torch_tpgmm.robot.kinematics.Robot` through its
public methods (limits, Jacobians, reach); ``Robot.inverse_kinematics`` calls it. :class:`IKResult`
is what it returns; :func:`orientation_error` is the one orientation error of the robot layer
(IK, impedance).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ..core.validation import ArgumentTypeError, check_int, torch_generator

__all__ = ["IKResult", "inverse_kinematics", "orientation_error"]


def orientation_error(R, R_des):
    """Orientation error ``e_o = 0.5 vee(R* R^T - R R*^T) = 0.5 sum_i r_i x r*_i``.

    The rotation vector of ``R* R^T`` for small errors (Siciliano et al., *Robotics*, (3.84)).

    Parameters
    ----------
    R : Tensor or numpy.ndarray (..., 3, 3)
        Current rotations.
    R_des : Tensor or numpy.ndarray (..., 3, 3)
        Desired rotations (the same kind as ``R``).

    Returns
    -------
    Tensor or numpy.ndarray (..., 3)
        The error (rad).
    """
    S = R_des @ R.swapaxes(-1, -2)
    A = S - S.swapaxes(-1, -2)
    return 0.5 * A[..., [2, 0, 1], [1, 2, 0]]


def _check_q(q, n: int, name: str = "q") -> torch.Tensor:
    if not isinstance(q, torch.Tensor):
        try:
            q = torch.as_tensor(q, dtype=torch.get_default_dtype())
        except (TypeError, ValueError, RuntimeError) as err:
            raise ArgumentTypeError(f"{name}: expected joint angles (..., {n}) as a tensor or array of numbers, "
                                    f"got {type(q).__name__}") from err
    if q.is_complex():
        raise ArgumentTypeError(f"{name}: expected real joint angles, got {q.dtype}")
    if not q.is_floating_point():
        q = q.to(torch.get_default_dtype())
    if q.ndim == 0 or q.shape[-1] != n:
        raise ValueError(f"{name}: expected shape (..., {n}), got {tuple(q.shape)}")
    if not bool(torch.isfinite(q).all()):
        raise ValueError(f"{name}: contains NaN or Inf")
    return q


class IKResult(NamedTuple):
    """Result of :func:`inverse_kinematics` (and :meth:`Robot.inverse_kinematics`).

    Attributes
    ----------
    q : Tensor (..., n)
        Joint angles, within the limits.
    converged : Tensor (...) of bool
        Whether each target was reached to the tolerances.
    position_error : Tensor (..., E)
        Remaining position error of each end link (m).
    orientation_error : Tensor (..., E)
        Remaining orientation error (rad; zeros for position-only targets).
    n_iter : int
        Iterations run.
    """
    q: torch.Tensor
    converged: torch.Tensor
    position_error: torch.Tensor
    orientation_error: torch.Tensor
    n_iter: int


def inverse_kinematics(robot, target: torch.Tensor, q0: torch.Tensor | None = None, damping: float = 0.05,
                   max_iter: int = 200, tol: float | None = None, rot_tol: float | None = None,
                   orientation_weight: float = 1.0, max_step: float = 0.3, n_restarts: int = 10,
                   random_state: int | torch.Generator | None = 0, on_failure: str = "raise") -> IKResult:
    """Batched damped-least-squares IK of ``robot`` (a :class:`~torch_tpgmm.robot.kinematics.Robot`),
    joint limits enforced by clamping every iteration.

    target: positions (..., 3) / (..., E, 3), or poses (..., 4, 4) / (..., E, 4, 4) for all
    end links (E > 1 for COMAN). Update (Wampler / Nakamura): dq = J^T (J J^T + damping^2 I)^{-1} e,
    with e = [p* - p; w (R*, R)] (w: half the vee of R* R^T - R R*^T), step norm capped at max_step.
    q0 (..., n) start (default: mid-range of the limits, 0 where continuous); targets not reached
    after ``max_iter`` iterations are restarted (up to ``n_restarts`` times) from configurations
    drawn uniformly within the limits with ``random_state`` (None, an int: the same restarts at every
    call, or a ``torch.Generator``; :func:`~torch_tpgmm.core.validation.check_random_state`).
    tol / rot_tol: convergence thresholds on every end link's position (m) / orientation (rad)
    error; default 1e-6 / 1e-5 in float64, 1e-4 / 1e-3 in float32 (dtype of ``target``).
    on_failure: "raise" -> ValueError if a target is out of reach (beyond :meth:`max_reach`) or
    did not converge; "return" -> return the best (limit-respecting) q with ``converged`` False.
    """
    if on_failure not in ("raise", "return"):
        raise ValueError(f"on_failure: expected 'raise' or 'return', got {on_failure!r}")
    max_iter = check_int(max_iter, "max_iter", minimum=0)  # 0: the start is evaluated (finite error), no step
    n_restarts = check_int(n_restarts, "n_restarts", minimum=0)
    if not isinstance(target, torch.Tensor):
        target = torch.as_tensor(target, dtype=torch.float64)
    if not bool(torch.isfinite(target).all()):
        raise ValueError("target: contains NaN or Inf")
    E = robot.n_end_effectors
    pose = target.shape[-2:] == (4, 4)
    if pose:
        tgt = target if E > 1 else target.unsqueeze(-3)
        if E > 1 and (target.ndim < 3 or target.shape[-3] != E):
            raise ValueError(f"target: expected (..., {E}, 4, 4), got {tuple(target.shape)}")
        p_t, R_t = tgt[..., :3, 3], tgt[..., :3, :3]
    else:
        if target.shape[-1] != 3:
            raise ValueError(f"target: expected positions (..., 3) or poses (..., 4, 4), got {tuple(target.shape)}")
        tgt = target if E > 1 else target.unsqueeze(-2)
        if E > 1 and (target.ndim < 2 or target.shape[-2] != E):
            raise ValueError(f"target: expected (..., {E}, 3), got {tuple(target.shape)}")
        p_t, R_t = tgt, None
    batch = p_t.shape[:-2]
    dtype, device = target.dtype if target.is_floating_point() else torch.float64, target.device
    single = dtype in (torch.float32, torch.float16, torch.bfloat16)
    tol = (1e-4 if single else 1e-6) if tol is None else tol
    rot_tol = (1e-3 if single else 1e-5) if rot_tol is None else rot_tol
    p_t = p_t.to(dtype)
    # reach check (clear error instead of a silent non-converged answer)
    far = torch.zeros(batch, dtype=torch.bool, device=device)
    for e, l in enumerate(robot.end_links):
        base_pt = robot.reach_origin(l, dtype, device)
        far |= (p_t[..., e, :] - base_pt).norm(dim=-1) > robot.max_reach(l) + 1e-9
    if bool(far.any()) and on_failure == "raise":
        raise ValueError(f"target: {int(far.sum())} of {far.numel()} target(s) are out of reach of "
                         f"{robot.name} (max reach {[round(robot.max_reach(l), 4) for l in robot.end_links]} m)")
    lo, hi = robot.joint_limits(dtype, device)
    finite = torch.isfinite(lo) & torch.isfinite(hi)
    if q0 is None:
        mid = torch.where(finite, (lo + hi) / 2, torch.zeros_like(lo))
        q = mid.expand(batch + (robot.n_joints,)).clone()
    else:
        q = robot.clamp(_check_q(q0, robot.n_joints, "q0").to(dtype)).expand(batch + (robot.n_joints,)).clone()
    gen = torch_generator(random_state)
    span_lo = torch.where(finite, lo, torch.full_like(lo, -math.pi))
    span_hi = torch.where(finite, hi, torch.full_like(hi, math.pi))
    n_iter = 0
    # flatten the batch; iterate in blocks and keep only the unconverged targets active
    B, E_, n = int(math.prod(batch)), robot.n_end_effectors, robot.n_joints
    qf = q.reshape(B, n).clone()
    ptf = p_t.reshape(B, E_, 3)
    Rtf = None if R_t is None else R_t.reshape(B, E_, 3, 3)
    done = torch.zeros(B, dtype=torch.bool, device=device)
    pos_err = torch.full((B, E_), float("inf"), dtype=dtype, device=device)
    rot_err = torch.zeros((B, E_), dtype=dtype, device=device)
    active = torch.arange(B, device=device)
    pmask = _path_mask(robot, dtype, device)
    block = 25
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 0:
        raise ValueError(f"max_iter: expected an int >= 0, got {max_iter!r}")
    with torch.no_grad():
        if max_iter == 0:   # evaluate the start only: real errors, no step, no restart
            qa, da, pa, ra, _ = _dls(robot, qf, ptf, Rtf, lo, hi, damping, 0, tol, rot_tol,
                                          orientation_weight, max_step)
            done, pos_err, rot_err = da, pa, ra
            n_restarts = -1
        for attempt in range(n_restarts + 1):
            if attempt > 0:  # restart the joints of unconverged end links from seeded random configurations
                u = torch.rand((active.numel(), n), generator=gen, dtype=dtype).to(device)
                ee_bad = ~((pos_err[active] < tol) & (rot_err[active] < rot_tol))        # (A, E)
                reset = (ee_bad.to(dtype) @ pmask) > 0                                  # (A, n)
                qf[active] = torch.where(reset, span_lo + (span_hi - span_lo) * u, qf[active])
            left = max_iter
            while left > 0 and active.numel() > 0:
                it_blk = min(block, left)
                qa, da, pa, ra, it = _dls(robot, qf[active], ptf[active], None if Rtf is None else Rtf[active],
                                               lo, hi, damping, it_blk, tol, rot_tol, orientation_weight,
                                               max_step)
                qf[active], done[active], pos_err[active], rot_err[active] = qa, da, pa, ra
                active = active[~da]
                left -= it_blk
                n_iter += it
            if active.numel() == 0:
                break
    q = qf.reshape(batch + (n,))
    done = done.reshape(batch)
    pos_err, rot_err = pos_err.reshape(batch + (E_,)), rot_err.reshape(batch + (E_,))
    converged = done & ~far
    if on_failure == "raise" and not bool(converged.all()):
        raise ValueError(f"target: IK did not converge for {int((~converged).sum())} of {converged.numel()} "
                         f"target(s) within joint limits after {n_iter} iterations (max position error "
                         f"{float(pos_err.max()):.3g} m); pass on_failure='return' to get the best q")
    return IKResult(q, converged, pos_err, rot_err, n_iter)


def _dls_step(J, e, lam2, eye):
    """dq = J^T (J J^T + lam2 I)^{-1} e; J (..., m, n), e (..., m) -> (..., n)."""
    A = J @ J.transpose(-1, -2) + lam2 * eye
    return (J.transpose(-1, -2) @ torch.linalg.solve(A, e.unsqueeze(-1))).squeeze(-1)


def _path_mask(robot, dtype, device) -> torch.Tensor:
    """(E, n) 1 where joint j moves end link e."""
    return torch.tensor([[1.0 if n in robot.path_joint_names(l) else 0.0 for n in robot.joint_names]
                         for l in robot.end_links], dtype=dtype, device=device)


def _dls(robot, q, p_t, R_t, lo, hi, damping, max_iter, tol, rot_tol, orientation_weight, max_step):
    """max_iter damped-least-squares steps from q (errors evaluated before each step and after
    the last; max_iter = 0 only evaluates); returns (q, done, pos_err, rot_err, steps)."""
    E, pose = robot.n_end_effectors, R_t is not None
    batch = q.shape[:-1]
    rows = 6 if pose else 3
    eye = torch.eye(rows * E, dtype=q.dtype, device=q.device)
    it = 0
    for it in range(max_iter + 1):
        J, P = robot.jacobian(q, limits="ignore", return_pose=True)
        if E == 1:
            J, P = J.unsqueeze(-3), P.unsqueeze(-3)
        ep = p_t - P[..., :3, 3]
        if pose:
            R = P[..., :3, :3]
            eo = orientation_error(R, R_t)
            err = torch.cat([ep, orientation_weight * eo], -1)
            Jt = torch.cat([J[..., :3, :], orientation_weight * J[..., 3:, :]], -2)
            pos_err, rot_err = ep.norm(dim=-1), _rot_angle(R, R_t)
        else:
            err, Jt = ep, J[..., :3, :]
            pos_err, rot_err = ep.norm(dim=-1), torch.zeros_like(ep[..., 0])
        done = (pos_err < tol).all(-1) & (rot_err < rot_tol).all(-1)
        if bool(done.all()) or it == max_iter:
            break
        Jf = Jt.reshape(batch + (rows * E, robot.n_joints))
        ef = err.reshape(batch + (rows * E,))
        # damping shrinks near the target (Levenberg-Marquardt-like): lam^2 = damping^2 min(1, |e| / 5 cm)
        lam2 = (damping ** 2 * torch.clamp(ef.norm(dim=-1) / 0.05, max=1.0))[..., None, None] + 1e-12
        dq = _dls_step(Jf, ef, lam2, eye)
        # joints at a limit that the step pushes further out are removed (active set), one re-solve
        blocked = ((q <= lo) & (dq < 0)) | ((q >= hi) & (dq > 0))
        if bool(blocked.any()):
            dq = _dls_step(Jf * (~blocked).unsqueeze(-2).to(Jf.dtype), ef, lam2, eye)
        nrm = dq.norm(dim=-1, keepdim=True)
        dq = dq * torch.clamp(max_step / nrm.clamp_min(1e-300), max=1.0)
        dq = torch.where(done.unsqueeze(-1), torch.zeros_like(dq), dq)
        q = torch.maximum(torch.minimum(q + dq, hi), lo)
    return q, done, pos_err, rot_err, it


def _rot_angle(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Angle (rad) of R1^T R2, robust for small angles (..., 3, 3) -> (...)."""
    D = R1.transpose(-1, -2) @ R2
    s = 0.5 * torch.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0],
                           D[..., 1, 0] - D[..., 0, 1]], -1).norm(dim=-1)
    c = 0.5 * (D.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0)
    return torch.atan2(s, c)
