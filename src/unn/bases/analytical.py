"""Type A bases: the arm's own kinematics (forward model in, inverse kinematics out)."""

from __future__ import annotations

import numpy as np

from unn.bases.interface import INSTRUCTION_SCALE, split_robot_obs
from unn.robots.kinematics import bar_pose, bar_twist, inverse_kinematics
from unn.robots.spec import ArmSpec


class AnalyticalInputBase:
    """Forward kinematics: ``[q, qdot]`` -> bar ``(x, y, cos theta, sin theta, vx, vy, omega)``."""

    kind = "A"

    def __init__(self, arm: ArmSpec) -> None:
        self.arm = arm

    def features(self, robot_obs: np.ndarray) -> np.ndarray:
        q, qdot = split_robot_obs(robot_obs, self.arm.n_joints)
        pose = bar_pose(self.arm, q)
        twist = bar_twist(self.arm, q, qdot)
        features = [pose[..., :2], np.cos(pose[..., 2:]), np.sin(pose[..., 2:]), twist]
        return np.concatenate(features, axis=-1)


class AnalyticalOutputBase:
    """Damped-least-squares inverse kinematics of the instructed bar twist, within joint limits."""

    kind = "A"

    def __init__(self, arm: ArmSpec, damping: float = 0.05) -> None:
        self.arm = arm
        self.damping = damping
        self.scale = np.asarray(INSTRUCTION_SCALE)

    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        q, _ = split_robot_obs(robot_obs, self.arm.n_joints)
        twist = np.clip(instruction, -1.0, 1.0) * self.scale
        qdot = inverse_kinematics(self.arm, q, twist, damping=self.damping)
        return qdot / self.arm.max_joint_speed
