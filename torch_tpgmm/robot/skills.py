"""Every rollout composed with the robot's FK, differentiable end to end (3.2, 3.3, 4.2, 5.4).

Batched torch functions from model parameters (and frames) to robot-space trajectories:

* joint-space GMR skill (GMM over ``[t, q]``): :func:`gmr_fk_rollout`, :class:`JointSkill` —
  GMR (2.29)-(2.30) by the library's :class:`~torch_tpgmm.mixtures.gmr.ConditionalMixture`, then FK;
* TP-GMR skill (3.8)-(3.9): :func:`tpgmr_fk_rollout` — the product of the local Gaussians in
  the frames (3.1)-(3.3), GMR, then FK (joint-space skill) or differential IK + FK
  (task-space skill), differentiable w.r.t. the local means, Cholesky factors, priors and the
  frames' ``A``, ``b``;
* spring-damper systems (3.15) of :mod:`torch_tpgmm.dynamics`: :func:`ds_fk_rollout`;
* DMPs (5.1)-(5.3): :func:`dmp_fk_rollout` (joint-space DMP -> FK).

A task-space trajectory becomes a robot trajectory by :func:`task_to_joint`, resolved-rate
damped least squares on the pytorch-kinematics Jacobian (differentiable, one step per sample:
the loop over time is inherent). FK is :meth:`Robot.forward_kinematics` (the float64
pytorch-kinematics chain). Any task-space loss (via-points, targets, obstacle clearance, the
distance between two hands, ...) back-propagates to the parameters; :func:`finetune` (a
:class:`JointSkill`) and :func:`finetune_parameters` (anything) run Adam on
``task + regularisers``.

Shapes: ``t (T,)``; batched models carry leading dims ``*b`` (GMM ``batch_shape``), giving
``q (*b, T, n)`` and poses ``(*b, T, 4, 4)`` or ``(*b, T, E, 4, 4)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Sequence

import torch
from torch import Tensor, nn

from .kinematics import Robot
from ..mixtures.gmr import conditional_mixture
from ..mixtures.gmm import GMM
from ..core.validation import check_positive_int

__all__ = ["JointSkill", "gmr_mean", "gmr_fk_rollout", "fit_joint_skill", "via_point_loss", "hand_distance_loss",
           "joint_limit_penalty", "finetune", "FinetuneResult", "dmp_fk_rollout", "tpgmr_fk_rollout",
           "task_to_joint", "ds_fk_rollout", "finetune_parameters", "sphere_clearance", "task_covariance",
           "call_with"]


def gmr_mean(weights: Tensor, means: Tensor, covariances: Tensor, x_in: Tensor, input_dims, output_dims,
             log_weights: Tensor | None = None) -> Tensor:
    """GMR mean only (2.30): ``sum_i h_i(x_I) (mu_i^O + Sigma_i^OI (Sigma_i^I)^-1 (x_I - mu_i^I))``.

    The library's :class:`~torch_tpgmm.mixtures.gmr.ConditionalMixture` without the output
    covariance, whose moment-matching sum dominates the cost of a long batched rollout.

    Parameters
    ----------
    weights : Tensor (*S, K) or None
        Mixture weights (None with ``log_weights``).
    means : Tensor (*S, K, D)
        Component means.
    covariances : Tensor (*S, K, D, D)
        Component covariances.
    x_in : Tensor (*S, Di)
        Inputs.
    input_dims : sequence of int
        The ``Di`` input dimensions.
    output_dims : sequence of int
        The ``Do`` output dimensions.
    log_weights : Tensor (*S, K) or None, default None
        Log-weights instead of ``weights``.

    Returns
    -------
    Tensor (*S, Do)
    """
    return conditional_mixture(weights, means, covariances, input_dims, output_dims, log_weights=log_weights).mean(x_in)


def gmr_fk_rollout(weights: Tensor, means: Tensor, covariances: Tensor, t: Tensor, robot: Robot,
                   limits: str = "ignore"):
    """Functional rollout (for gradcheck and batching): GMR (2.30) of ``q`` given ``t``, then FK.

    Parameters
    ----------
    weights : Tensor (*b, K)
        Mixture weights of a GMM on ``[t, q]``.
    means : Tensor (*b, K, 1 + n)
    covariances : Tensor (*b, K, 1 + n, 1 + n)
    t : Tensor (T,)
        Time grid (input dimension 0).
    robot : Robot
        The robot (``n`` joints).
    limits : {"ignore", "clamp", "raise"}, default "ignore"
        Joint-limit handling of :meth:`Robot.forward_kinematics`.

    Returns
    -------
    q : Tensor (*b, T, n)
    poses : Tensor (*b, T, 4, 4) or (*b, T, E, 4, 4)

    Raises
    ------
    ValueError
        If ``means`` does not have ``1 + n`` features or ``t`` is not 1-D.
    """
    n = robot.n_joints
    if means.shape[-1] != n + 1:
        raise ValueError(f"means: last dimension must be 1 + n_joints = {n + 1}, got {means.shape[-1]}")
    if t.dim() != 1:
        raise ValueError(f"t: expected (T,), got {tuple(t.shape)}")
    # insert a unit dim so *b broadcasts with the T queries: S = (*b, T)
    w, m, c = weights.unsqueeze(-2), means.unsqueeze(-3), covariances.unsqueeze(-4)
    q = gmr_mean(w, m, c, t.to(means.dtype).unsqueeze(-1), [0], list(range(1, n + 1)))
    return q, robot.forward_kinematics(q, limits=limits)


class JointSkill(nn.Module):
    """Time-driven joint-space GMR skill of a robot: ``t -> q(t)`` by GMR, then FK.

    Parameters
    ----------
    gmm : GMM
        A fitted GMM over ``[t, q]`` (its parameters are this module's).
    robot : Robot
        The robot.
    t : Tensor (T,)
        The reproduction time grid.

    Raises
    ------
    ValueError
        If the GMM does not have ``1 + n_joints`` features.
    """

    def __init__(self, gmm: nn.Module, robot: Robot, t: Tensor):
        super().__init__()
        if gmm.n_features != robot.n_joints + 1:
            raise ValueError(f"gmm: expected n_features = 1 + {robot.n_joints}, got {gmm.n_features}")
        self.gmm = gmm
        self.robot = robot
        self.register_buffer("t", torch.as_tensor(t, dtype=gmm.dtype))

    def joint_trajectory(self, t: Tensor | None = None, return_covariance: bool = False):
        """``q(t)`` by GMR (2.30), optionally with its covariance.

        Parameters
        ----------
        t : Tensor (T,) or None, default None
            Time grid (default the skill's).
        return_covariance : bool, default False
            Also return the GMR covariance.

        Returns
        -------
        q : Tensor (*b, T, n)
        covariance : Tensor (*b, T, n, n)
            Only with ``return_covariance``.
        """
        t = self.t if t is None else torch.as_tensor(t, dtype=self.gmm.dtype)
        out = list(range(1, self.robot.n_joints + 1))
        if return_covariance:
            return self.gmm.regress(t.unsqueeze(-1), [0], out)
        g = self.gmm
        return gmr_mean(None, g.means.unsqueeze(-3), g.covariances.unsqueeze(-4), t.unsqueeze(-1), [0], out,
                        log_weights=g.log_weights.unsqueeze(-2))

    def forward(self, t: Tensor | None = None, limits: str = "ignore"):
        """The joint trajectory and the end-link poses.

        Parameters
        ----------
        t : Tensor (T,) or None, default None
            Time grid (default the skill's).
        limits : {"ignore", "clamp", "raise"}, default "ignore"
            Joint-limit handling of :meth:`Robot.forward_kinematics`.

        Returns
        -------
        q : Tensor (*b, T, n)
        poses : Tensor (*b, T, 4, 4) or (*b, T, E, 4, 4)
        """
        q = self.joint_trajectory(t)
        return q, self.robot.forward_kinematics(q, limits=limits)


def fit_joint_skill(robot: Robot, demos: Sequence[Tensor], t: Tensor, n_components: int = 6,
                    reg_covar: float = 1e-5,
                    random_state: int | torch.Generator | None = 0) -> JointSkill:
    """Fit a GMM on ``[t, q]`` of joint-space demonstrations (k-bins, EM) and wrap it as a skill.

    Parameters
    ----------
    robot : Robot
        The robot (``n`` joints).
    demos : sequence of Tensor (T_m, n)
        Demonstrations, each sampled at ``t[:T_m]``.
    t : Tensor (T,)
        Time grid of the demonstrations and of the skill.
    n_components : int, default 6
        K.
    reg_covar : float, default 1e-5
        Regularisation added to every covariance after each M-step.
    random_state : None, int or torch.Generator, default 0
        The fit's randomness (:func:`~torch_tpgmm.core.validation.check_random_state`: an int draws the
        same numbers at every call, a generator advances, None is torch's global generator).

    Returns
    -------
    JointSkill

    Raises
    ------
    ValueError
        If a demonstration is not ``(T_m, n)``.
    """
    t = torch.as_tensor(t, dtype=torch.float64)
    rows, lengths = [], []
    for d in demos:
        d = torch.as_tensor(d, dtype=torch.float64)
        if d.dim() != 2 or d.shape[1] != robot.n_joints:
            raise ValueError(f"demos: each demo must be (T, {robot.n_joints}), got {tuple(d.shape)}")
        rows.append(torch.cat([t[: len(d), None], d], 1))
        lengths.append(len(d))
    X = torch.cat(rows)
    gmm = GMM(n_components, robot.n_joints + 1, init="kbins", reg_covar=reg_covar, random_state=random_state,
              dtype=torch.float64).fit(X, lengths=lengths)
    return JointSkill(gmm, robot, t)


# ----------------------------------------------------------------------------------------
# task-space losses
# ----------------------------------------------------------------------------------------
def via_point_loss(poses: Tensor, t_index: int, target: Tensor) -> Tensor:
    """Squared distance (m^2) of the end-link position at step ``t_index`` to ``target``.

    Parameters
    ----------
    poses : Tensor (*b, T, 4, 4)
        End-link poses.
    t_index : int
        The step.
    target : Tensor (3,)
        The via-point.

    Returns
    -------
    Tensor (*b,)
    """
    return ((poses[..., t_index, :3, 3] - target) ** 2).sum(-1)


def hand_distance_loss(poses: Tensor, distance: float) -> Tensor:
    """Mean over time of ``(||p_0 - p_1|| - distance)^2`` (m^2) for two end links.

    Parameters
    ----------
    poses : Tensor (*b, T, 2, 4, 4)
        Poses of the two end links.
    distance : float
        Desired distance (m).

    Returns
    -------
    Tensor (*b,)
    """
    d = (poses[..., 0, :3, 3] - poses[..., 1, :3, 3]).norm(dim=-1)
    return ((d - distance) ** 2).mean(-1)


def joint_limit_penalty(q: Tensor, robot: Robot) -> Tensor:
    """Sum of squared excursions beyond the joint limits (rad^2), mean over time.

    Parameters
    ----------
    q : Tensor (*b, T, n)
        Joint trajectory.
    robot : Robot
        The robot whose limits apply.

    Returns
    -------
    Tensor (*b,)
    """
    lo, hi = robot.joint_limits(q.dtype, q.device)
    return (torch.relu(q - hi) ** 2 + torch.relu(lo - q) ** 2).sum(-1).mean(-1)


@dataclass
class FinetuneResult:
    """Loss histories of a fine-tuning run.

    Attributes
    ----------
    task_loss : list of float
        The task loss before each step and once at the end.
    total_loss : list of float
        The whole objective, at the same points.
    """
    task_loss: List[float] = field(default_factory=list)
    total_loss: List[float] = field(default_factory=list)

    @property
    def reduction(self) -> float:
        """``1 - final / initial`` task loss (0 when the initial loss is already 0)."""
        return 1.0 - self.task_loss[-1] / self.task_loss[0] if self.task_loss[0] != 0 else 0.0


def finetune(skill: JointSkill, task_loss: Callable[[Tensor, Tensor], Tensor], steps: int = 300,
             lr: float = 1e-2, reg_weight: float = 1.0, reg: Callable[[Tensor, Tensor], Tensor] | None = None,
             limit_weight: float = 100.0, tol: float = 0.0, final_lr_fraction: float = 0.05) -> FinetuneResult:
    """Gradient descent (Adam) on a skill's GMM parameters, through GMR and FK.

    The objective is ``task + reg_weight * reg + limit_weight * joint_limit_penalty``; the
    learning rate follows a cosine schedule from ``lr`` to ``final_lr_fraction * lr``.

    Parameters
    ----------
    skill : JointSkill
        The skill (changed in place).
    task_loss : callable
        ``task_loss(q (T, n), poses) -> scalar Tensor``.
    steps : int, default 300
        Adam steps.
    lr : float, default 1e-2
        Initial learning rate.
    reg_weight : float, default 1.0
        Weight of the regulariser.
    reg : callable or None, default None
        ``reg(q, poses) -> scalar``; default the mean squared joint deviation from the skill's
        initial trajectory (rad^2).
    limit_weight : float, default 100.0
        Weight of :func:`joint_limit_penalty`.
    tol : float, default 0.0
        Stop once the task loss falls below it.
    final_lr_fraction : float, default 0.05
        Final learning rate as a fraction of ``lr``.

    Returns
    -------
    FinetuneResult

    Raises
    ------
    ValueError
        If the objective becomes non-finite (instead of stepping the parameters to NaN), or
        ``steps`` / ``lr`` are invalid.
    """
    with torch.no_grad():
        q_ref = skill.joint_trajectory().detach().clone()
    if reg is None:
        def reg(q, poses):
            return ((q - q_ref) ** 2).sum(-1).mean()

    def objective():
        q, poses = skill()
        lt = task_loss(q, poses)
        return lt + reg_weight * reg(q, poses) + limit_weight * joint_limit_penalty(q, skill.robot), lt

    try:
        return finetune_parameters([p for p in skill.parameters() if p.requires_grad], objective, steps=steps,
                                   lr=lr, final_lr_fraction=final_lr_fraction, tol=tol)
    except ValueError as err:
        if str(err).startswith("objective"):
            raise ValueError(f"task_loss: {err} (task loss, reg or the joint-limit penalty)") from None
        raise


def dmp_fk_rollout(dmp: nn.Module, robot: Robot, n_steps: int, dt: float, y0=None, goal=None,
                   limits: str = "ignore", parameters: Dict[str, Tensor] | None = None):
    """DMP rollout in joint space (5.1)-(5.3), then FK.

    Parameters
    ----------
    dmp : DMP
        A joint-space DMP (``n`` dimensions).
    robot : Robot
        The robot.
    n_steps : int
        Number of steps ``T``.
    dt : float
        Time step (s).
    y0 : Tensor (..., n) or None, default None
        Start (default the DMP's).
    goal : Tensor (..., n) or None, default None
        Goal (default the DMP's).
    limits : {"ignore", "clamp", "raise"}, default "ignore"
        Joint-limit handling of :meth:`Robot.forward_kinematics`.
    parameters : dict of str to Tensor, or None, default None
        Replaces some of the DMP's tensors (e.g. ``{"forcing_weights": w}``; :func:`call_with`).

    Returns
    -------
    q : Tensor (..., T, n)
    poses : Tensor (..., T, 4, 4) or (..., T, E, 4, 4)
    """
    y, _, _ = call_with(dmp, parameters, "rollout", n_steps, dt, y0=y0, goal=goal)
    return y, robot.forward_kinematics(y, limits=limits)


# ----------------------------------------------------------------------------------------
# task space -> robot: differentiable resolved-rate IK
# ----------------------------------------------------------------------------------------
def task_to_joint(robot: Robot, x: Tensor, q0: Tensor, damping: float = 1e-2, iterations: int = 1) -> Tensor:
    """Joint trajectory realising an end-link position trajectory, differentiably.

    Resolved-rate damped least squares on the pytorch-kinematics Jacobian, ``iterations`` steps
    per sample (Wampler 1986): ``q <- q + J^T (J J^T + damping^2 I)^{-1} (x_t - p(q))``, from
    ``q0``; positions only (the orientation is left to the redundancy). Joint limits are not
    imposed (penalise them with :func:`joint_limit_penalty`); the loop over time is inherent.

    Parameters
    ----------
    robot : Robot
        The robot.
    x : Tensor (*b, T, 3) or (*b, T, E, 3)
        End-link positions.
    q0 : Tensor (*b, n) or (n,)
        Start configuration.
    damping : float, default 1e-2
        Damping of the least squares.
    iterations : int, default 1
        Steps per sample.

    Returns
    -------
    Tensor (*b, T, n)

    Raises
    ------
    ValueError
        If ``x`` or ``q0`` has the wrong shape.
    """
    E = robot.n_end_effectors
    if x.shape[-1] != 3 or (E > 1 and (x.dim() < 3 or x.shape[-2] != E)):
        raise ValueError(f"x: expected (*b, T, 3) or (*b, T, {E}, 3), got {tuple(x.shape)}")
    xe = x if E > 1 else x.unsqueeze(-2)                                     # (*b, T, E, 3)
    T = xe.shape[-3]
    batch = xe.shape[:-3]
    q = torch.as_tensor(q0, dtype=x.dtype, device=x.device)
    if q.shape[-1] != robot.n_joints:
        raise ValueError(f"q0: expected (..., {robot.n_joints}), got {tuple(q.shape)}")
    q = q.expand(batch + (robot.n_joints,))
    eye = torch.eye(3 * E, dtype=x.dtype, device=x.device)
    qs = []
    for k in range(T):
        for _ in range(iterations):
            J, P = robot.jacobian(q, limits="ignore", return_pose=True)
            Jp = (J[..., :3, :] if E == 1 else J[..., :3, :].reshape(batch + (3 * E, robot.n_joints)))
            p = P[..., :3, 3].reshape(batch + (3 * E,))
            e = xe[..., k, :, :].reshape(batch + (3 * E,)) - p
            A = Jp @ Jp.transpose(-1, -2) + damping ** 2 * eye
            q = q + (Jp.transpose(-1, -2) @ torch.linalg.solve(A, e.unsqueeze(-1))).squeeze(-1)
        qs.append(q)
    return torch.stack(qs, -2)


def task_covariance(robot: Robot, q: Tensor, joint_covariance: Tensor) -> Tensor:
    """Task-space covariance of a joint-space GMR output, linearised through the Jacobian.

    ``Sigma_x = J_p Sigma_q J_p^T`` per end link (for a stiffness from the precision, e.g.
    :func:`torch_tpgmm.dynamics.stiffness_from_covariance`).

    Parameters
    ----------
    robot : Robot
        The robot.
    q : Tensor (..., n)
        Joint angles.
    joint_covariance : Tensor (..., n, n)
        Their covariance.

    Returns
    -------
    Tensor (..., 3, 3) or (..., E, 3, 3)
    """
    J = robot.jacobian(q, limits="ignore")[..., :3, :]                     # (..., [E,] 3, n)
    S = joint_covariance if J.dim() == q.dim() + 1 else joint_covariance.unsqueeze(-3)
    return J @ S @ J.transpose(-1, -2)


# ----------------------------------------------------------------------------------------
# TP-GMR, dynamical systems, DMPs -> FK
# ----------------------------------------------------------------------------------------
def tpgmr_fk_rollout(model: nn.Module, x_in: Tensor, frames, robot: Robot, input_dims, output_dims,
                     space: str = "task", q0: Tensor | None = None, parameters: Dict[str, Tensor] | None = None,
                     ik_damping: float = 1e-2, limits: str = "ignore"):
    """TP-GMR (3.1)-(3.3), (3.8)-(3.9) composed with the robot.

    Parameters
    ----------
    model : TPGMM
        The model.
    x_in : Tensor (*T, Di)
        Queries (e.g. time).
    frames : Frames
        Leading dimensions broadcasting with ``*T`` (``A``, ``b`` may require grad).
    robot : Robot
        The robot.
    input_dims : sequence of int
        The model's input dimensions.
    output_dims : sequence of int
        Its output dimensions: ``n`` joint angles (``space="joint"``) or ``3E`` end-link
        positions (``space="task"``).
    space : {"task", "joint"}, default "task"
        "joint": the outputs are joint angles, the poses FK of the mean; "task": the outputs are
        positions made a joint trajectory by :func:`task_to_joint` from ``q0``.
    q0 : Tensor (n,) or None, default None
        Start of the differential IK (required for ``space="task"``).
    parameters : dict of str to Tensor, or None, default None
        Replaces some of the model's tensors (``{"logits": (K,), "means": (P, K, Dj),
        "raw_scale_tril": (P, K, Dj, Dj)}``, any subset; :func:`call_with`), so gradients w.r.t.
        explicit tensors can be taken.
    ik_damping : float, default 1e-2
        Damping of :func:`task_to_joint`.
    limits : {"ignore", "clamp", "raise"}, default "ignore"
        Joint-limit handling of :meth:`Robot.forward_kinematics`.

    Returns
    -------
    mean : Tensor (*T, Do)
    covariance : Tensor (*T, Do, Do)
    q : Tensor (*T, n)
    poses : Tensor (*T, 4, 4) or (*T, E, 4, 4)

    Raises
    ------
    ValueError
        If ``space`` is unknown, the outputs do not fit the space, or ``q0`` is missing.
    """
    if space not in ("joint", "task"):
        raise ValueError(f"space: expected 'joint' or 'task', got {space!r}")
    if parameters:
        mean, cov = call_with(model, parameters, "regress", x_in, frames, list(input_dims), list(output_dims))
    else:
        mean, cov = model.regress(x_in, frames, input_dims, output_dims)
    if space == "joint":
        if mean.shape[-1] != robot.n_joints:
            raise ValueError(f"output_dims: a joint-space skill needs {robot.n_joints} outputs, got {mean.shape[-1]}")
        q = mean
    else:
        E = robot.n_end_effectors
        if mean.shape[-1] != 3 * E:
            raise ValueError(f"output_dims: a task-space skill needs {3 * E} outputs (positions), got {mean.shape[-1]}")
        if q0 is None:
            raise ValueError("q0: required for a task-space skill (start of the differential IK)")
        x = mean if E == 1 else mean.reshape(mean.shape[:-1] + (E, 3))
        q = task_to_joint(robot, x, q0, damping=ik_damping)
    return mean, cov, q, robot.forward_kinematics(q, limits=limits)


class _Method(nn.Module):
    """``forward = module.<name>`` (so ``torch.func.functional_call`` can swap the module's tensors)."""

    def __init__(self, module: nn.Module, name: str):
        super().__init__()
        self.module, self.name = module, name

    def forward(self, *args, **kwargs):
        return getattr(self.module, self.name)(*args, **kwargs)


def call_with(module: nn.Module, parameters: Dict[str, Tensor] | None, method: str, *args, **kwargs):
    """``module.<method>(*args, **kwargs)`` with some of its tensors replaced.

    Through ``torch.func.functional_call`` (the module is left unchanged): gradients w.r.t.
    explicit tensors, e.g. for ``gradcheck`` or a batch of parameter sets.

    Parameters
    ----------
    module : torch.nn.Module
        The module.
    parameters : dict of str to Tensor, or None
        Replacement tensors, named as in ``module.named_parameters()`` / buffers; None or empty
        calls the method as is.
    method : str
        The method's name.
    *args
        Positional arguments of the method.
    **kwargs
        Keyword arguments of the method.

    Returns
    -------
    object
        What the method returns.
    """
    if not parameters:
        return getattr(module, method)(*args, **kwargs)
    return torch.func.functional_call(_Method(module, method), {f"module.{k}": v for k, v in parameters.items()},
                                      args, kwargs, strict=False)


def ds_fk_rollout(system: nn.Module, robot: Robot, n_steps: int, dt: float, frames, q0: Tensor,
                  inputs: Tensor | None = None, x0: Tensor | None = None, perturbation: Tensor | None = None,
                  substeps: int = 1, ik_damping: float = 1e-2, limits: str = "ignore",
                  parameters: Dict[str, Tensor] | None = None):
    """A spring-damper system (3.15), then the robot: the end link follows the integrated path.

    Differentiable w.r.t. the TP-GMM's parameters (or ``parameters``), the frames, ``x0`` and ``q0``.

    Parameters
    ----------
    system : SpringDamperSystem
        The system (outputs: end-link positions).
    robot : Robot
        The robot.
    n_steps : int
        Number of steps ``T``.
    dt : float
        Time step (s).
    frames : Frames
        As :meth:`SpringDamperSystem.rollout`.
    q0 : Tensor (..., n)
        Start of the differential IK (:func:`task_to_joint`).
    inputs : Tensor (..., T, Di) or None, default None
        Driving inputs (default time).
    x0 : Tensor (..., 3) or None, default None
        Start position of the system.
    perturbation : Tensor (..., T, 3) or None, default None
        Extra acceleration per step.
    substeps : int, default 1
        Integration substeps.
    ik_damping : float, default 1e-2
        Damping of :func:`task_to_joint`.
    limits : {"ignore", "clamp", "raise"}, default "ignore"
        Joint-limit handling of :meth:`Robot.forward_kinematics`.
    parameters : dict of str to Tensor, or None, default None
        Replaces some of the system's tensors (names as in ``system.named_parameters()``, e.g.
        ``"model.means"``; :func:`call_with`).

    Returns
    -------
    rollout : Rollout
    q : Tensor (..., T, n)
    poses : Tensor (..., T, 4, 4)
    """
    r = call_with(system, parameters, "rollout", n_steps, dt, frames, inputs=inputs, x0=x0,
                  perturbation=perturbation, substeps=substeps)
    q = task_to_joint(robot, r.x, q0, damping=ik_damping)
    return r, q, robot.forward_kinematics(q, limits=limits)


def sphere_clearance(x: Tensor, centre: Tensor, radius: float) -> Tensor:
    """Signed distance (m) of points to a sphere (negative inside).

    Parameters
    ----------
    x : Tensor (..., 3)
        Points.
    centre : Tensor (3,)
        The sphere's centre.
    radius : float
        Its radius (m).

    Returns
    -------
    Tensor (...)
    """
    return (x - centre).norm(dim=-1) - radius


def finetune_parameters(parameters: Sequence[Tensor], objective: Callable[[], tuple], steps: int = 200,
                        lr: float = 1e-2, final_lr_fraction: float = 0.05, tol: float = 0.0) -> FinetuneResult:
    """Adam on ``parameters`` minimising ``objective() -> (total, task)``.

    Cosine learning-rate schedule from ``lr`` to ``final_lr_fraction * lr``.

    Parameters
    ----------
    parameters : sequence of Tensor
        Leaf tensors requiring grad.
    objective : callable
        ``objective() -> (total, task)``, two scalar tensors; ``task`` is recorded.
    steps : int, default 200
        Adam steps (0 allowed).
    lr : float, default 1e-2
        Initial learning rate.
    final_lr_fraction : float, default 0.05
        Final learning rate as a fraction of ``lr``.
    tol : float, default 0.0
        Stop once the task loss is below it.

    Returns
    -------
    FinetuneResult

    Raises
    ------
    ValueError
        If the objective becomes non-finite (instead of stepping the parameters to NaN), or
        ``steps`` / ``lr`` are invalid.
    """

    steps = check_positive_int(steps, "steps", allow_zero=True)
    if not (lr > 0):
        raise ValueError(f"lr: must be > 0, got {lr!r}")
    opt = torch.optim.Adam(list(parameters), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps), eta_min=final_lr_fraction * lr)
    out = FinetuneResult()
    for _ in range(steps):
        opt.zero_grad()
        total, task = objective()
        out.task_loss.append(float(task.detach()))
        out.total_loss.append(float(total.detach()))
        if not math.isfinite(out.total_loss[-1]):
            raise ValueError(f"objective: not finite ({out.total_loss[-1]}) at step {len(out.total_loss) - 1}")
        if out.task_loss[-1] < tol:
            break
        total.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        out.task_loss.append(float(objective()[1]))
    return out
