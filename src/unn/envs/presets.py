"""Versioned evaluation presets: fixed initial conditions shared by every agent and robot.

Episode ``i`` of a task always starts from the same ball (catcher) or bar and target
(double-catcher), whatever the robot; the robot's start configuration is drawn from ``i`` and
the robot's fingerprint, so it is fixed too. Bump `PRESET_VERSION` whenever a distribution
below changes: results computed on another version are not comparable.
"""

from __future__ import annotations

import functools

import numpy as np

from unn.robots.kinematics import joint_limits
from unn.robots.spec import ArmSpec

PRESET_VERSION = 3
CATCHER_PRESETS = 2000
DOUBLE_CATCHER_PRESETS = 1500

_CATCHER_KEY = 1
_DOUBLE_CATCHER_KEY = 2
_ARM_KEY = 3


def preset_rng(*keys: int) -> np.random.Generator:
    """A generator that depends only on the preset version and ``keys``."""
    return np.random.default_rng([PRESET_VERSION, *keys])


def check_preset(index: object, count: int) -> int:
    """Validate a preset index, returning it as an int."""
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
        raise ValueError(f"preset must be an integer in [0, {count}), got {index!r}")
    if not 0 <= index < count:
        raise ValueError(f"preset {index} is out of range: there are {count} presets, 0 to {count - 1}")
    return int(index)


BALL_LOW = np.array([-0.35, 2.2, -0.5, -0.5])
BALL_HIGH = np.array([0.35, 2.6, 0.5, 0.5])
"""Catcher ball starts: x, y (m), vx, vy (m/s) are uniform between these bounds."""


def draw_ball(rng: np.random.Generator, count: int | None = None) -> np.ndarray:
    """Catcher ball starts ``(x, y, vx, vy)`` in the task frame: ``(4,)`` or ``(count, 4)``."""
    return rng.uniform(BALL_LOW, BALL_HIGH, None if count is None else (count, 4))


def draw_arm_start(arm: ArmSpec, rng: np.random.Generator, count: int | None = None) -> np.ndarray:
    """Random start configurations: link 1 well above the ground, the others bent so that the
    whole arm bends by up to 2 rad: each of the n - 1 other joints within 2 / (n - 1) rad.

    Sharing the total bend (rather than a per-joint range) gives every arm the same spread of
    start bar orientations; a per-joint range would start a 6-joint arm's bar upside down.
    Shape ``(n,)``, or ``(count, n)`` when ``count`` is given.
    """
    low, high, lowest, highest = _start_bounds(arm)
    q = rng.uniform(low, high, None if count is None else (count, arm.n_joints))
    return np.clip(q, lowest, highest)


@functools.lru_cache(maxsize=64)
def _start_bounds(arm: ArmSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`draw_arm_start`'s sampling box, and the arm's limits shrunk by a margin of 5 % of each
    range (the start is clipped into them); computed once per arm, resets are frequent."""
    n = arm.n_joints
    bend = 2.0 / max(n - 1, 1)
    low = np.array([0.5] + [-bend] * (n - 1))
    high = np.array([np.pi - 0.5] + [bend] * (n - 1))
    lower, upper = joint_limits(arm)
    margin = 0.05 * (upper - lower)
    bounds = (low, high, lower + margin, upper - margin)
    for array in bounds:
        array.flags.writeable = False  # shared by every call
    return bounds


def catcher_ball(index: int) -> np.ndarray:
    """Ball start of catcher preset ``index``."""
    return draw_ball(preset_rng(_CATCHER_KEY, check_preset(index, CATCHER_PRESETS)))


def arm_start(arm: ArmSpec, task_key: int, index: int, slot: int = 0) -> np.ndarray:
    """Start configuration of ``arm`` in preset ``index`` of a task, for robot ``slot``."""
    return draw_arm_start(arm, preset_rng(_ARM_KEY, task_key, index, arm.fingerprint(), slot))


def catcher_arm_start(arm: ArmSpec, index: int) -> np.ndarray:
    return arm_start(arm, _CATCHER_KEY, check_preset(index, CATCHER_PRESETS))


BEAM_LOW = np.array([-0.1, 2.4, -0.15, -0.3, -0.3, -0.3])
BEAM_HIGH = np.array([0.1, 2.7, 0.15, 0.3, 0.3, 0.3])
"""Double-catcher beam starts: x, y (m), theta (rad), vx, vy (m/s), omega (rad/s), uniform."""
TARGET_LOW = np.array([-0.2, 0.6, -0.35])
TARGET_HIGH = np.array([0.2, 1.0, 0.35])
"""Double-catcher targets: beam centre x, y (m) and orientation theta (rad), uniform."""


def draw_beam(rng: np.random.Generator, count: int | None = None) -> np.ndarray:
    """Double-catcher beam starts ``(x, y, theta, vx, vy, omega)``: ``(6,)`` or ``(count, 6)``."""
    return rng.uniform(BEAM_LOW, BEAM_HIGH, None if count is None else (count, 6))


def draw_target(rng: np.random.Generator, count: int | None = None) -> np.ndarray:
    """Double-catcher target poses ``(x, y, theta)``: ``(3,)`` or ``(count, 3)``."""
    return rng.uniform(TARGET_LOW, TARGET_HIGH, None if count is None else (count, 3))


def double_catcher_start(index: int) -> tuple[np.ndarray, np.ndarray]:
    """Beam start and target of double-catcher preset ``index``, the same for every pair of robots."""
    rng = preset_rng(_DOUBLE_CATCHER_KEY, check_preset(index, DOUBLE_CATCHER_PRESETS))
    beam = draw_beam(rng)
    return beam, draw_target(rng)


def double_catcher_arm_start(arm: ArmSpec, index: int, slot: int) -> np.ndarray:
    """Start configuration of the arm in ``slot`` (0 left, 1 right) of double-catcher preset ``index``."""
    return arm_start(arm, _DOUBLE_CATCHER_KEY, check_preset(index, DOUBLE_CATCHER_PRESETS), slot)
