"""Differentiable skill rollouts through the robot: GMR (and DMP) in joint space -> FK -> task loss.

A time-driven joint-space skill is a GMM over ``[t, q]`` (``D = 1 + n``); GMR (2.29)-(2.31)
gives the joint trajectory ``q(t) = E[q | t]`` (T, n), the robot's float64-exact FK
(:mod:`torch_tpgmm.kinematics`) maps it to end-link poses, and any task-space loss
(via-points, targets, the distance between two hands, ...) back-propagates to the GMM's
parameters (``logits``, ``means``, ``raw_scale_tril``: the covariances stay valid by
construction). :func:`finetune` runs Adam on ``task + reg_weight * deviation`` so the skill
keeps its shape while meeting the new constraint.

Shapes: ``t (T,)``; batched models carry leading dims ``*b`` (GMM ``batch_shape``), giving
``q (*b, T, n)`` and poses ``(*b, T, 4, 4)`` or ``(*b, T, E, 4, 4)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence

import torch
from torch import Tensor, nn

from .kinematics import Robot

__all__ = ["JointSkill", "gmr_mean", "gmr_fk_rollout", "fit_joint_skill", "via_point_loss", "hand_distance_loss",
           "joint_limit_penalty", "finetune", "FinetuneResult", "dmp_fk_rollout"]


def gmr_mean(weights: Tensor, means: Tensor, covariances: Tensor, x_in: Tensor, input_dims, output_dims,
             log_weights: Optional[Tensor] = None) -> Tensor:
    """GMR mean only (2.30): ``sum_i h_i(x_I) (mu_i^O + Sigma_i^OI (Sigma_i^I)^-1 (x_I - mu_i^I))``.

    Same shapes as :func:`torch_tpgmm.gmr.regress` (built from its
    :func:`~torch_tpgmm.gmr.conditional_mixture`), without the output covariance, whose
    (*S, K, Do, Do) moment-matching sum dominates the cost of a long batched rollout.
    """
    from .gmr import conditional_mixture
    cm = conditional_mixture(weights, means, covariances, input_dims, output_dims, log_weights=log_weights)
    h = torch.softmax(cm.responsibilities(x_in), dim=-1)                       # (*S, K)
    diff = (x_in.unsqueeze(-2) - cm.mean_in).unsqueeze(-1)                     # (*S, K, Di, 1)
    mu_k = cm.mean_out + (cm.gain @ diff).squeeze(-1)                          # (*S, K, Do)
    return (h.unsqueeze(-1) * mu_k).sum(-2)


def gmr_fk_rollout(weights: Tensor, means: Tensor, covariances: Tensor, t: Tensor, robot: Robot,
                   limits: str = "ignore"):
    """Functional rollout (for gradcheck and batching): GMR of q given t, then FK.

    weights (*b, K), means (*b, K, 1 + n), covariances (*b, K, 1 + n, 1 + n), t (T,) ->
    (q (*b, T, n), poses (*b, T, 4, 4) or (*b, T, E, 4, 4)). GMR (2.30) mean only; input dim 0.
    """
    n = robot.n_joints
    if means.shape[-1] != n + 1:
        raise ValueError(f"means: last dimension must be 1 + n_joints = {n + 1}, got {means.shape[-1]}")
    b = weights.shape[:-1]
    if t.dim() != 1:
        raise ValueError(f"t: expected (T,), got {tuple(t.shape)}")
    # insert a unit dim so *b broadcasts with the T queries: S = (*b, T)
    w, m, c = weights.unsqueeze(-2), means.unsqueeze(-3), covariances.unsqueeze(-4)
    q = gmr_mean(w, m, c, t.to(means.dtype).unsqueeze(-1), [0], list(range(1, n + 1)))
    return q, robot.forward_kinematics(q, limits=limits)


class JointSkill(nn.Module):
    """Time-driven joint-space GMR skill of a robot.

    gmm: a fitted :class:`torch_tpgmm.GMM` over ``[t, q]`` (its parameters are this module's);
    robot: the :class:`~torch_tpgmm.kinematics.Robot`; t: the reproduction time grid (T,).
    """

    def __init__(self, gmm: nn.Module, robot: Robot, t: Tensor):
        super().__init__()
        if gmm.n_features != robot.n_joints + 1:
            raise ValueError(f"gmm: expected n_features = 1 + {robot.n_joints}, got {gmm.n_features}")
        self.gmm = gmm
        self.robot = robot
        self.register_buffer("t", torch.as_tensor(t, dtype=gmm.dtype))

    def joint_trajectory(self, t: Optional[Tensor] = None, return_covariance: bool = False):
        """q(t) (*b, T, n) by GMR (2.30) [and its covariance (*b, T, n, n)]."""
        t = self.t if t is None else torch.as_tensor(t, dtype=self.gmm.dtype)
        out = list(range(1, self.robot.n_joints + 1))
        if return_covariance:
            return self.gmm.regress(t.unsqueeze(-1), [0], out)
        g = self.gmm
        return gmr_mean(None, g.means.unsqueeze(-3), g.covariances.unsqueeze(-4), t.unsqueeze(-1), [0], out,
                        log_weights=g.log_weights.unsqueeze(-2))

    def forward(self, t: Optional[Tensor] = None, limits: str = "ignore"):
        """(q (*b, T, n), end-link poses (*b, T, [E,] 4, 4))."""
        q = self.joint_trajectory(t)
        return q, self.robot.forward_kinematics(q, limits=limits)


def fit_joint_skill(robot: Robot, demos: Sequence[Tensor], t: Tensor, n_components: int = 6,
                    reg_covar: float = 1e-5, seed: int = 0) -> JointSkill:
    """Fit a GMM on ``[t, q]`` of demonstrations ``demos`` (each (T_m, n), sampled at t[:T_m])
    with k-bins init and EM, and wrap it as a :class:`JointSkill` on the grid ``t``."""
    from .gmm import GMM
    t = torch.as_tensor(t, dtype=torch.float64)
    rows, lengths = [], []
    for d in demos:
        d = torch.as_tensor(d, dtype=torch.float64)
        if d.dim() != 2 or d.shape[1] != robot.n_joints:
            raise ValueError(f"demos: each demo must be (T, {robot.n_joints}), got {tuple(d.shape)}")
        rows.append(torch.cat([t[: len(d), None], d], 1))
        lengths.append(len(d))
    X = torch.cat(rows)
    gmm = GMM(n_components, robot.n_joints + 1, dtype=torch.float64).fit(
        X, init="kbins", lengths=lengths, reg_covar=reg_covar, seed=seed)
    return JointSkill(gmm, robot, t)


# ----------------------------------------------------------------------------------------
# task-space losses
# ----------------------------------------------------------------------------------------
def via_point_loss(poses: Tensor, t_index: int, target: Tensor) -> Tensor:
    """Squared distance (m^2) of the end-link position at step ``t_index`` to ``target (3,)``.
    poses (*b, T, 4, 4) -> (*b,)."""
    return ((poses[..., t_index, :3, 3] - target) ** 2).sum(-1)


def hand_distance_loss(poses: Tensor, distance: float) -> Tensor:
    """Mean over time of (||p_0 - p_1|| - distance)^2 (m^2) for two end links.
    poses (*b, T, 2, 4, 4) -> (*b,)."""
    d = (poses[..., 0, :3, 3] - poses[..., 1, :3, 3]).norm(dim=-1)
    return ((d - distance) ** 2).mean(-1)


def joint_limit_penalty(q: Tensor, robot: Robot) -> Tensor:
    """Sum of squared excursions beyond the joint limits (rad^2), mean over time: (*b, T, n) -> (*b,)."""
    lo, hi = robot.joint_limits(q.dtype, q.device)
    return (torch.relu(q - hi) ** 2 + torch.relu(lo - q) ** 2).sum(-1).mean(-1)


@dataclass
class FinetuneResult:
    task_loss: List[float] = field(default_factory=list)
    total_loss: List[float] = field(default_factory=list)

    @property
    def reduction(self) -> float:
        """1 - final / initial task loss (0 when the initial loss is already 0)."""
        return 1.0 - self.task_loss[-1] / self.task_loss[0] if self.task_loss[0] != 0 else 0.0


def finetune(skill: JointSkill, task_loss: Callable[[Tensor, Tensor], Tensor], steps: int = 300,
             lr: float = 1e-2, reg_weight: float = 1.0, reg: Optional[Callable[[Tensor, Tensor], Tensor]] = None,
             limit_weight: float = 100.0, tol: float = 0.0, final_lr_fraction: float = 0.05) -> FinetuneResult:
    """Gradient descent (Adam) on the skill's GMM parameters, through GMR and FK.

    task_loss(q (T, n), poses) -> scalar; the objective is
    ``task + reg_weight * reg + limit_weight * joint_limit_penalty`` with ``reg`` defaulting to
    the mean squared joint deviation from the skill's initial trajectory (rad^2). Stops early
    when the task loss falls below ``tol``. Returns the loss histories (task loss recorded
    before each step and once at the end; a non-finite objective raises ``ValueError``
    instead of stepping the parameters to NaN). The learning rate follows a cosine schedule from
    ``lr`` to ``final_lr_fraction * lr`` (settles the last Adam steps)."""
    from ._validation import check_positive_int

    steps = check_positive_int(steps, "steps", allow_zero=True)
    if not (lr > 0):
        raise ValueError(f"lr: must be > 0, got {lr!r}")
    with torch.no_grad():
        q_ref = skill.joint_trajectory().detach().clone()
    if reg is None:
        def reg(q, poses):
            return ((q - q_ref) ** 2).sum(-1).mean()
    opt = torch.optim.Adam([p for p in skill.parameters() if p.requires_grad], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps), eta_min=final_lr_fraction * lr)
    out = FinetuneResult()
    for _ in range(steps):
        opt.zero_grad()
        q, poses = skill()
        lt = task_loss(q, poses)
        total = lt + reg_weight * reg(q, poses) + limit_weight * joint_limit_penalty(q, skill.robot)
        out.task_loss.append(float(lt.detach()))
        out.total_loss.append(float(total.detach()))
        if not math.isfinite(out.total_loss[-1]):  # an Adam step on it would make every parameter NaN
            raise ValueError(f"task_loss: the objective is not finite ({out.total_loss[-1]}) at step {len(out.total_loss) - 1}"
                             " (task loss, reg or the joint-limit penalty)")
        if out.task_loss[-1] < tol:
            break
        total.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        q, poses = skill()
        out.task_loss.append(float(task_loss(q, poses)))
    return out


def dmp_fk_rollout(dmp: nn.Module, robot: Robot, n_steps: int, dt: float, y0=None, goal=None,
                   limits: str = "ignore"):
    """DMP rollout in joint space (5.1)-(5.3), then FK: (q (..., T, n), poses (..., T, [E,] 4, 4))."""
    y, _, _ = dmp.rollout(n_steps, dt, y0=y0, goal=goal)
    return y, robot.forward_kinematics(y, limits=limits)
