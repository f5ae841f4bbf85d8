"""No bases: what makes the paper's baseline R_j a degenerate modular policy.

The baseline is plain PPO from the whole observation to joint velocities. As a composition, its
"notice" is a plain network on the raw observations, behind `RawObservation` input bases (the
robot observation as it is) and in front of `DirectOutput` output bases (the network's output for
the robot's joints, clipped to the action range). So the baseline is trained, evaluated, saved
and exported by the same code as a notice. These bases are not a base type (A-D) and are never
saved: a baseline run saves its whole policy (``agent.pt``).
"""

from __future__ import annotations

import numpy as np

from unn.bases.interface import check_robot_obs
from unn.robots.spec import ArmSpec


class RawObservation:
    """The robot observation ``[q, qdot]`` as the features, in its own dtype."""

    kind = "raw"

    def __init__(self, arm: ArmSpec) -> None:
        self.arm = arm

    def features(self, robot_obs: np.ndarray) -> np.ndarray:
        check_robot_obs(robot_obs, self.arm.n_joints)
        return robot_obs


class DirectOutput:
    """The "instruction" is the joint action itself (one entry per joint), clipped to [-1, 1]."""

    kind = "direct"
    trainable = False

    def __init__(self, arm: ArmSpec) -> None:
        self.arm = arm

    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        check_robot_obs(robot_obs, self.arm.n_joints)
        return np.clip(instruction, -1.0, 1.0)
