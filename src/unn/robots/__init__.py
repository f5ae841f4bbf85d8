"""Robots: planar serial arms (`ArmSpec`), their presets and batched kinematics."""

from unn.robots.kinematics import (
    bar_jacobian,
    bar_pose,
    bar_twist,
    inverse_kinematics,
    joint_positions,
    saturated_inverse_kinematics,
)
from unn.robots.spec import (
    PRESET_NAMES,
    ArmSpec,
    arm_from_dict,
    equal_link_arm,
    load_arm,
    preset_arm,
    resolve_arm,
)

__all__ = [
    "PRESET_NAMES",
    "ArmSpec",
    "arm_from_dict",
    "bar_jacobian",
    "bar_pose",
    "bar_twist",
    "equal_link_arm",
    "inverse_kinematics",
    "saturated_inverse_kinematics",
    "joint_positions",
    "load_arm",
    "preset_arm",
    "resolve_arm",
]
