"""Torch mirrors of the numpy base pieces that ONNX export traces.

The A input base is numpy (`unn.bases.analytical`, `unn.robots.kinematics`). Here each of its
pieces is one torch function, in float64, with the numpy code's operations in their order:
forward kinematics (`link_terms`, `bar_state`) and the bar Jacobian (`bar_jacobian`); and the two
pieces the B output base shares with the A output base: an instruction scaled down as a whole
into [-1, 1] (`unn.bases.learned.saturate_tensor`, which the C/D bases use too) and the first-order
smoothing with the measured joint speeds (`smooth`). ``tests/test_export.py`` compares every piece
with its numpy original, so a change to the numpy code makes that test fail and say which piece now
differs: update the mirror.

The A output base itself has no mirror: its inverse kinematics
(`unn.robots.kinematics.saturated_inverse_kinematics`) takes an SVD of the Jacobian per solve and
holds joints at full speed one at a time in a loop whose length depends on the data. ONNX has no
SVD (nor eigen) operator, and the closed forms of a 3 x 3 symmetric eigenproblem (the
trigonometric solution of its characteristic cubic, then eigenvectors) are fragile exactly where
this IK needs them, at repeated and zero singular values of the masked Jacobian. `unn export`
refuses such policies (`unn.export.graph.check_exportable`).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from unn.bases.analytical import AnalyticalInputBase
from unn.robots.kinematics import BAR_ANGLE_OFFSET
from unn.robots.spec import ArmSpec


def _f64(values) -> torch.Tensor:
    return torch.as_tensor(np.array(values, dtype=np.float64))  # a copy: arm fields are tuples or read-only


# ---------------------------------------------------------------------- the pieces
def link_terms(lengths: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Absolute link angles ``phi`` and the links' ``l cos(phi)``, ``l sin(phi)`` (kinematics._link_terms)."""
    phi = torch.cumsum(q, dim=-1)
    return phi, lengths * torch.cos(phi), lengths * torch.sin(phi)


def bar_jacobian(lc: torch.Tensor, ls: torch.Tensor) -> torch.Tensor:
    """The bar pose's 3 x n Jacobian from the links' terms (kinematics._jacobian): suffix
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


def smooth(arm: ArmSpec, action: torch.Tensor, qdot_now: torch.Tensor, smoothing: float) -> torch.Tensor:
    """Joint actions keeping a fraction ``smoothing`` of the measured joint speeds (analytical.smooth), float64."""
    now = torch.clamp(qdot_now / arm.max_joint_speed, -1.0, 1.0)
    return action + smoothing * (now - action)


# ---------------------------------------------------------------------- the bases
class TorchAnalyticalInputBase(nn.Module):
    """`AnalyticalInputBase` in torch: float32 ``[q, qdot]`` -> float64 bar features."""

    lengths: torch.Tensor
    base: torch.Tensor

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
