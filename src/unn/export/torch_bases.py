"""Torch mirrors of the type A bases, so that ONNX export can trace them.

The A bases are numpy (`unn.bases.analytical`, `unn.robots.kinematics`). Here each of their
pieces is one torch function, in float64, with the numpy code's operations in its order:
forward kinematics (`link_terms`, `bar_state`), the bar Jacobian (`bar_jacobian`), the damped
least-squares step (`damped_least_squares`), joint-limit blocking (`block_joints_at_limits`),
speed scaling (`limit_joint_speed`) and acceleration clipping (`limit_acceleration`).
``tests/test_export.py`` compares every piece with its numpy original, so a change to the numpy
bases makes that test fail and say which piece now differs: update the mirror to match.

Where an op has no ONNX form, a closed form stands in:

* ``np.linalg.solve`` of the 3 x 3 damped Gram matrix: ONNX has no linear solve or matrix
  inverse, so `inverse_3x3` is the adjugate over the determinant (the Gram matrix is symmetric
  positive definite, its determinant at least damping^6, so the division is safe);
* should the IK ever need eigen- or singular values (a damping scheduled on the smallest
  singular value of J), the symmetric 3 x 3 ``J J^T`` has closed-form eigenvalues
  (the trigonometric solution of its characteristic cubic); ONNX has no eigen solver either.
"""

from __future__ import annotations

import inspect

import numpy as np
import torch
from torch import nn

from unn.bases.analytical import CONTROL_DT, AnalyticalInputBase, AnalyticalOutputBase
from unn.robots.kinematics import BAR_ANGLE_OFFSET, inverse_kinematics, joint_limits

LIMIT_MARGIN = inspect.signature(inverse_kinematics).parameters["limit_margin"].default
"""The margin (rad) the A output base's IK keeps from the joint limits: `inverse_kinematics`'s
default, which `AnalyticalOutputBase` uses."""


def _f64(values) -> torch.Tensor:
    return torch.as_tensor(np.array(values, dtype=np.float64))  # a copy: joint_limits are read-only


# ---------------------------------------------------------------------- the pieces
def link_terms(lengths: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Absolute link angles ``phi`` and the links' ``l cos(phi)``, ``l sin(phi)`` (kinematics._link_terms)."""
    phi = torch.cumsum(q, dim=-1)
    return phi, lengths * torch.cos(phi), lengths * torch.sin(phi)


def bar_jacobian(lc: torch.Tensor, ls: torch.Tensor) -> torch.Tensor:
    """The bar pose's 3 x n Jacobian from the links' terms (kinematics._remember_jacobian): suffix
    sums over the links from each joint on."""
    dx = -torch.flip(torch.cumsum(torch.flip(ls, [-1]), dim=-1), [-1])
    dy = torch.flip(torch.cumsum(torch.flip(lc, [-1]), dim=-1), [-1])
    return torch.stack([dx, dy, torch.ones_like(dx)], dim=-2)


def bar_state(
    lengths: torch.Tensor, base: torch.Tensor, q: torch.Tensor, qdot: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bar pose ``(x, y, theta)`` and twist ``J qdot`` (kinematics.bar_state)."""
    _, lc, ls = link_terms(lengths, q)
    x = base[0] + torch.cumsum(lc, dim=-1)[..., -1]
    y = base[1] + torch.cumsum(ls, dim=-1)[..., -1]
    pose = torch.stack([x, y, q.sum(dim=-1) + BAR_ANGLE_OFFSET], dim=-1)
    twist = (bar_jacobian(lc, ls) @ qdot.unsqueeze(-1)).squeeze(-1)
    return pose, twist


def inverse_3x3(m: torch.Tensor) -> torch.Tensor:
    """Inverses of 3 x 3 matrices ``(..., 3, 3)`` as adjugate / determinant (no ONNX op solves or
    inverts a matrix)."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    cofactors = [e * i - f * h, c * h - b * i, b * f - c * e]
    cofactors += [f * g - d * i, a * i - c * g, c * d - a * f]
    cofactors += [d * h - e * g, b * g - a * h, a * e - b * d]
    adjugate = torch.stack(cofactors, dim=-1).reshape(m.shape)
    det = a * cofactors[0] + b * cofactors[3] + c * cofactors[6]
    return adjugate / det[..., None, None]


def damped_least_squares(jac: torch.Tensor, twist: torch.Tensor, damping: float) -> torch.Tensor:
    """``qdot = J^T (J J^T + damping^2 I)^-1 twist`` (kinematics._dls)."""
    gram = jac @ jac.transpose(-1, -2) + damping**2 * torch.eye(3, dtype=jac.dtype)
    return (jac.transpose(-1, -2) @ (inverse_3x3(gram) @ twist.unsqueeze(-1))).squeeze(-1)


def block_joints_at_limits(
    jac: torch.Tensor,
    twist: torch.Tensor,
    q: torch.Tensor,
    qdot: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    margin: float,
    damping: float,
) -> torch.Tensor:
    """Joints within ``margin`` of a limit and driven into it stop; the others solve again without
    them (kinematics.inverse_kinematics). Rows with nothing blocked solve with their own Jacobian
    again, which gives their first solution back exactly, so both cases run branch-free."""
    blocked = ((q < lower + margin) & (qdot < 0)) | ((q > upper - margin) & (qdot > 0))
    again = damped_least_squares(jac * (~blocked).unsqueeze(-2), twist, damping)
    return torch.where(blocked, torch.zeros_like(again), again)


def limit_joint_speed(qdot: torch.Tensor, max_speed: float) -> torch.Tensor:
    """Scale each vector down, keeping its direction, so no joint exceeds ``max_speed`` (kinematics)."""
    peak = qdot.abs().amax(dim=-1, keepdim=True)
    # A tensor numerator: torch computes ``float / tensor`` as ``float * reciprocal(tensor)``, which rounds otherwise.
    top = torch.full_like(peak, max_speed)
    return qdot * torch.clamp(top / torch.clamp(peak, min=1e-12), max=1.0)


def limit_acceleration(qdot: torch.Tensor, qdot_now: torch.Tensor, max_acceleration: float) -> torch.Tensor:
    """Commands within one control step of acceleration of the current joint speeds (analytical)."""
    step = max_acceleration * CONTROL_DT
    return torch.minimum(torch.maximum(qdot, qdot_now - step), qdot_now + step)


# ---------------------------------------------------------------------- the bases
class TorchAnalyticalInputBase(nn.Module):
    """`AnalyticalInputBase` in torch: float32 ``[q, qdot]`` -> float64 bar features."""

    def __init__(self, base: AnalyticalInputBase) -> None:
        super().__init__()
        self.n = base.arm.n_joints
        self.register_buffer("lengths", _f64(base.arm.link_lengths))
        self.register_buffer("base", _f64(base.arm.base))

    def forward(self, robot_obs: torch.Tensor) -> torch.Tensor:
        x = robot_obs.to(torch.float64)
        pose, twist = bar_state(self.lengths, self.base, x[..., : self.n], x[..., self.n :])
        theta = pose[..., 2:]
        return torch.cat([pose[..., :2], torch.cos(theta), torch.sin(theta), twist], dim=-1)


class TorchAnalyticalOutputBase(nn.Module):
    """`AnalyticalOutputBase` in torch: (float32 instruction, float32 ``[q, qdot]``) -> float64 joint actions."""

    def __init__(self, base: AnalyticalOutputBase) -> None:
        super().__init__()
        arm = base.arm
        self.n = arm.n_joints
        self.damping = float(base.damping)
        self.max_acceleration = float(base.max_acceleration)
        self.max_speed = float(arm.max_joint_speed)
        lower, upper = joint_limits(arm)
        self.register_buffer("lengths", _f64(arm.link_lengths))
        self.register_buffer("lower", _f64(lower))
        self.register_buffer("upper", _f64(upper))
        self.register_buffer("scale", _f64(base.scale))

    def forward(self, instruction: torch.Tensor, robot_obs: torch.Tensor) -> torch.Tensor:
        x = robot_obs.to(torch.float64)
        q, qdot_now = x[..., : self.n], x[..., self.n :]
        twist = torch.clamp(instruction, -1.0, 1.0).to(torch.float64) * self.scale
        _, lc, ls = link_terms(self.lengths, q)
        jac = bar_jacobian(lc, ls)
        qdot = damped_least_squares(jac, twist, self.damping)
        qdot = block_joints_at_limits(jac, twist, q, qdot, self.lower, self.upper, LIMIT_MARGIN, self.damping)
        qdot = limit_joint_speed(qdot, self.max_speed)
        return limit_acceleration(qdot, qdot_now, self.max_acceleration) / self.max_speed
