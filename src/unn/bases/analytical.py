"""Type A bases: the arm's own kinematics (forward model in, inverse kinematics out)."""

from __future__ import annotations

import numpy as np

from unn.bases.interface import INSTRUCTION_SCALE, split_robot_obs
from unn.envs.physics import PhysicsConfig
from unn.robots.kinematics import bar_state, inverse_kinematics
from unn.robots.spec import ArmSpec

CONTROL_DT = PhysicsConfig().dt


class AnalyticalInputBase:
    """Forward kinematics: ``[q, qdot]`` -> bar ``(x, y, cos theta, sin theta, vx, vy, omega)``."""

    kind = "A"

    def __init__(self, arm: ArmSpec) -> None:
        self.arm = arm

    def features(self, robot_obs: np.ndarray) -> np.ndarray:
        q, qdot = split_robot_obs(robot_obs, self.arm.n_joints)
        pose, twist = bar_state(self.arm, q, qdot)
        features = [pose[..., :2], np.cos(pose[..., 2:]), np.sin(pose[..., 2:]), twist]
        return np.concatenate(features, axis=-1)


IK_DAMPING = 0.3
"""Damping of the least-squares IK (m). The notice lifts the ball as high as the arm goes, next
to the stretched singularity; with 0.05 the IK answered there with full-speed joint jerks that
kicked the ball off the bars of arm5 and arm6 (measured with the env's v0 physics: 1 % vs 48 %
success of a notice moved from arm3 to arm5)."""
MAX_JOINT_ACCELERATION = 60.0
"""The output base's commands change joint speeds by at most this (rad/s^2): long chains track a
sudden jump of all their joints badly (each motor's reaction loads the joints below it)."""


class AnalyticalOutputBase:
    """Damped-least-squares inverse kinematics of the instructed bar twist, within joint limits,
    joint speeds and joint accelerations (relative to the measured joint speeds)."""

    kind = "A"

    def __init__(
        self,
        arm: ArmSpec,
        damping: float = IK_DAMPING,
        max_acceleration: float = MAX_JOINT_ACCELERATION,
        scale: tuple[float, float, float] = INSTRUCTION_SCALE,
    ) -> None:
        self.arm = arm
        self.damping = damping
        self.max_acceleration = max_acceleration
        self.scale = np.asarray(scale)
        """The twist an instruction of 1 asks for (m/s, m/s, rad/s); the notice interface's by default."""

    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        q, qdot_now = split_robot_obs(robot_obs, self.arm.n_joints)
        twist = np.clip(instruction, -1.0, 1.0) * self.scale
        qdot = inverse_kinematics(self.arm, q, twist, damping=self.damping)
        return limit_acceleration(self.arm, qdot, qdot_now, self.max_acceleration) / self.arm.max_joint_speed


def limit_acceleration(arm: ArmSpec, qdot: np.ndarray, qdot_now: np.ndarray, max_acceleration: float) -> np.ndarray:
    """Clip commanded joint speeds to within one control step of acceleration of the current ones."""
    step = max_acceleration * CONTROL_DT
    return np.clip(qdot, qdot_now - step, qdot_now + step)
