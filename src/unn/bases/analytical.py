"""Type A bases: the arm's own kinematics (forward model in, inverse kinematics out)."""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from unn.bases.interface import INSTRUCTION_SCALE, split_robot_obs
from unn.robots.kinematics import bar_jacobian, bar_state, saturated_inverse_kinematics
from unn.robots.spec import ArmSpec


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


def default_smoothing(arm: ArmSpec) -> float:
    """The fraction of the measured joint speeds an output base keeps in its commands: ``1 - 3/n``.

    0 for three joints, 0.25, 0.4, 0.5 for four to six. Long chains track sudden changes of their
    joint speeds badly (each motor's reaction loads the joints below it; the oracle's command
    ramps are gentler for them for the same reason), and a notice trained on arm3 shook the ball
    off arm6's bar without it (README: 0 successes of 2000, 1802 with it).
    """
    return max(0.0, 1.0 - 3.0 / arm.n_joints)


class AnalyticalOutputBase:
    """Inverse kinematics of the instructed bar twist (`saturated_inverse_kinematics`), smoothed.

    An instruction is first brought into [-1, 1]^3 by scaling it as a whole (`saturate`), so a
    too large one still asks for a twist in its own direction, then multiplied by ``scale`` (the
    twist an instruction of 1 asks for). Every twist the arm can produce within its joint speeds
    and limits is produced exactly; for one it cannot, the joints that can help run at full speed.
    The command then keeps a fraction ``smoothing`` of the measured joint speeds (a first-order
    filter; `default_smoothing` by default: none for three joints, more for longer chains). No damping:
    measured with the oracle's own commands routed through the base (benchmarks/base_ceiling.py),
    a damping of 0.3 m kept 19 % of its successes.

    ``jacobian`` (joint angles ``(..., n)`` -> bar twist per rad/s of each joint, ``(..., 3, n)``)
    replaces the arm's analytical Jacobian: the S output base inverts a Jacobian measured on the robot.
    """

    kind = "A"
    trainable = False

    def __init__(
        self,
        arm: ArmSpec,
        scale: tuple[float, float, float] = INSTRUCTION_SCALE,
        smoothing: float | None = None,
        jacobian: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        smoothing = default_smoothing(arm) if smoothing is None else smoothing
        if not 0.0 <= smoothing < 1.0:
            raise ValueError(f"smoothing must be in [0, 1), got {smoothing}")
        self.arm = arm
        self.scale = np.asarray(scale, dtype=np.float64)
        """The twist an instruction of 1 asks for (m/s, m/s, rad/s); the notice interface's by default."""
        self.smoothing = smoothing
        self.jacobian = jacobian or functools.partial(bar_jacobian, arm)

    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        q, qdot_now = split_robot_obs(robot_obs, self.arm.n_joints)
        twist = saturate(np.asarray(instruction, dtype=np.float64)) * self.scale
        jac = self.jacobian(q)
        action = saturated_inverse_kinematics(self.arm, q, twist, jac=jac) / self.arm.max_joint_speed
        return smooth(self.arm, action, qdot_now, self.smoothing)


def smooth(arm: ArmSpec, action: np.ndarray, qdot_now: np.ndarray, smoothing: float | None = None) -> np.ndarray:
    """Joint actions that keep a fraction ``smoothing`` (`default_smoothing` by default) of the
    measured joint speeds ``qdot_now``."""
    smoothing = default_smoothing(arm) if smoothing is None else smoothing
    now = np.clip(qdot_now / arm.max_joint_speed, -1.0, 1.0)
    return action + smoothing * (now - action)


def saturate(instruction: np.ndarray) -> np.ndarray:
    """Instructions scaled down as a whole (direction kept) until every entry is within [-1, 1]."""
    peak = np.abs(instruction).max(axis=-1, keepdims=True)
    return instruction / np.maximum(peak, 1.0)


def commanded_instruction(
    arm: ArmSpec, base: object, commands: np.ndarray, q: np.ndarray, scale: np.ndarray
) -> np.ndarray:
    """The instruction ``base`` needs to send joint ``commands`` (in [-1, 1]) at joint angles ``q``:
    the bar twist they make, ``J(q) qdot``, in instruction units, or the commands themselves for
    the baseline's pass-through base, whose "instruction" is the joint action."""
    if getattr(base, "kind", None) == "direct":
        return commands
    twist = np.einsum("bij,bj->bi", bar_jacobian(arm, q), commands * arm.max_joint_speed)
    return twist / scale
