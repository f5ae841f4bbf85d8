"""Planar serial arms: the `ArmSpec` description, its validation, presets and TOML files.

An arm is a chain of ``n >= 1`` revolute joints on a fixed base. Joint ``i`` rotates link ``i``
relative to link ``i - 1`` (joint 1 relative to the world's x axis). A bar is fixed on the tip of
the last link, perpendicular to it; the bar's pose (x, y, theta) is what the tasks are about.
"""

from __future__ import annotations

import math
import tomllib
import warnings
import zlib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

from unn.files import read_toml

PRESET_NAMES = ("arm3", "arm4", "arm5", "arm6")


@dataclass(frozen=True)
class ArmSpec:
    """A planar serial arm with revolute joints, in SI units (m, kg, rad, s, N·m)."""

    link_lengths: tuple[float, ...]
    """Length of each link, from its joint to the next joint (m)."""
    link_masses: tuple[float, ...]
    """Mass of each link (kg)."""
    joint_lower: tuple[float, ...]
    """Lower joint limits (rad). Joint 1 is measured from the x axis, the others relative."""
    joint_upper: tuple[float, ...]
    """Upper joint limits (rad)."""
    max_joint_speed: float = 3.0
    """Largest joint speed a motor can be asked for (rad/s); actions in [-1, 1] are scaled by it."""
    max_torque: float = 40.0
    """Torque limit of every joint motor (N·m)."""
    base: tuple[float, float] = (0.0, 0.0)
    """Position of joint 1 in the task frame (m)."""
    name: str = "arm"
    """A label used in file names, tables and for drawing start configurations."""

    def __post_init__(self) -> None:
        for key in ("link_lengths", "link_masses", "joint_lower", "joint_upper", "base"):
            value = getattr(self, key)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
                raise ValueError(f"ArmSpec.{key} must be a sequence of numbers, got {value!r}")
            object.__setattr__(self, key, tuple(_number(key, v) for v in value))
        n = len(self.link_lengths)
        if n == 0:
            raise ValueError("ArmSpec.link_lengths is empty: an arm needs at least one link")
        for key in ("link_masses", "joint_lower", "joint_upper"):
            if len(getattr(self, key)) != n:
                raise ValueError(
                    f"ArmSpec.{key} has {len(getattr(self, key))} entries, but link_lengths has {n}: give one per joint"
                )
        if len(self.base) != 2:
            raise ValueError(f"ArmSpec.base must be (x, y), got {self.base!r}")
        for key in ("link_lengths", "link_masses"):
            for i, v in enumerate(getattr(self, key)):
                if not (math.isfinite(v) and v > 0):
                    raise ValueError(f"ArmSpec.{key}[{i}] must be a positive finite number, got {v}")
        for i, (lo, hi) in enumerate(zip(self.joint_lower, self.joint_upper, strict=True)):
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"ArmSpec.joint_lower/joint_upper[{i}] must be finite, got ({lo}, {hi})")
            if lo >= hi:
                raise ValueError(f"ArmSpec.joint_lower[{i}] = {lo} must be below joint_upper[{i}] = {hi}")
        for key in ("max_joint_speed", "max_torque"):
            v = _number(key, getattr(self, key))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ArmSpec.{key} must be a positive finite number, got {v}")
            object.__setattr__(self, key, v)
        if not all(math.isfinite(v) for v in self.base):
            raise ValueError(f"ArmSpec.base must be finite, got {self.base}")
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"ArmSpec.name must be a non-empty string, got {self.name!r}")
        if n < 3:
            warnings.warn(
                f"arm {self.name!r} has {n} joint(s): the bar pose (x, y, theta) has 3 degrees of "
                "freedom, so this arm cannot follow every instruction",
                stacklevel=3,
            )

    @property
    def n_joints(self) -> int:
        return len(self.link_lengths)

    @property
    def reach(self) -> float:
        """Distance from the base to the bar when the arm is stretched (m)."""
        return float(sum(self.link_lengths))

    def fingerprint(self) -> int:
        """A stable 32-bit hash of every field; seeds this arm's start configurations."""
        text = repr(tuple((f.name, getattr(self, f.name)) for f in fields(self)))
        return zlib.crc32(text.encode())


def _number(key: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"ArmSpec.{key} must hold numbers, got {value!r}")
    return float(value)


def equal_link_arm(n: int, reach: float = 1.2, total_mass: float = 1.2, name: str | None = None) -> ArmSpec:
    """An arm of ``n`` equal links sharing a total reach and mass, like the paper's R_n.

    Joint 1 keeps link 1 above the ground; the other joints bend up to 2.6 rad either way.
    """
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    return ArmSpec(
        link_lengths=(reach / n,) * n,
        link_masses=(total_mass / n,) * n,
        joint_lower=(0.0,) + (-2.6,) * (n - 1),
        joint_upper=(math.pi,) + (2.6,) * (n - 1),
        name=name or f"arm{n}",
    )


def arm_from_dict(data: dict, name: str = "arm") -> ArmSpec:
    """Build an `ArmSpec` from a mapping with the field names of `ArmSpec` (as read from TOML)."""
    known = {f.name for f in fields(ArmSpec)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown arm field(s) {unknown}; known fields are {sorted(known)}")
    missing = [k for k in ("link_lengths", "link_masses", "joint_lower", "joint_upper") if k not in data]
    if missing:
        raise ValueError(f"arm description is missing field(s) {missing}")
    return ArmSpec(**{"name": name, **data})


def load_arm(path: str | Path) -> ArmSpec:
    """Read an arm from a TOML file whose keys are `ArmSpec` fields (name defaults to the file stem)."""
    path = Path(path)
    data = read_toml(path, "arm")
    try:
        return arm_from_dict(data, name=path.stem)
    except ValueError as e:
        raise ValueError(f"arm file {path}: {e}") from None


def preset_arm(name: str) -> ArmSpec:
    """One of the shipped presets ``arm3`` ... ``arm6`` (files in ``unn/robots/presets``)."""
    if name not in PRESET_NAMES:
        raise ValueError(
            f"unknown robot preset {name!r}; presets are {list(PRESET_NAMES)}, or give an arm file's path (my_arm.toml)"
        )
    text = resources.files("unn.robots.presets").joinpath(f"{name}.toml").read_text()
    return arm_from_dict(tomllib.loads(text), name=name)


def resolve_arm(robot: str | Path | ArmSpec) -> ArmSpec:
    """Accept an `ArmSpec`, a preset name or a path to a TOML file."""
    if isinstance(robot, ArmSpec):
        return robot
    if isinstance(robot, Path) or (isinstance(robot, str) and robot.endswith(".toml")):
        return load_arm(robot)
    if isinstance(robot, str):
        return preset_arm(robot)
    raise TypeError(f"robot must be an ArmSpec, a preset name or a .toml path, got {type(robot).__name__}")
