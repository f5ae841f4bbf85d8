"""Robot changes: how a real arm has drifted from its model (wear, damage, miscalibration).

A `RobotChange` is a validated, frozen description of what changed on one arm; the envs apply it
in the physically honest place (`unn.envs.catcher.CatcherTask`'s ``change`` argument):

| field            | what changed                             | where it acts                              |
|------------------|------------------------------------------|--------------------------------------------|
| `torque_loss`    | a motor lost a fraction of its torque    | the joint motor's torque limit             |
| `locked_joints`  | a joint seized at the angle it starts at | a rigid limit (min = max) in the physics   |
| `friction`       | dry (Coulomb) friction in a joint (N·m)  | a second, zero-speed motor of that torque  |
| `payload`        | a mass carried on the bar (kg)           | the bar's mass                             |
| `link_drift`     | link lengths differ from the model (m)   | the physics (the model keeps nominal ones) |
| `encoder_offset` | an encoder reads off by a constant (rad) | the observation only                       |
| `delay`          | commands reach the motors k steps late   | the env's command queue (zero speed first) |

Joints are numbered from 0 (the joint on the base) to n - 1, as the observation orders them.
The episode presets are unchanged: the ball and the start configuration of preset ``i`` are those
of the nominal arm, so a changed robot plays the same episodes as the unchanged one.

In a TOML file the change is a ``[change]`` table, joints as string keys (TOML's only kind)::

    [change]
    torque_loss = { 1 = 0.6 }      # joint 1 keeps 40 % of its torque
    locked_joints = [2]
    friction = { 0 = 2.0 }         # N·m
    payload = 0.2                  # kg
    link_drift = { 0 = 0.03 }      # m
    encoder_offset = { 1 = 0.05 }  # rad
    delay = 2                      # control steps
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np

from unn.config import toml_value
from unn.files import read_toml
from unn.robots.spec import ArmSpec

_PER_JOINT = ("torque_loss", "friction", "link_drift", "encoder_offset")
"""Fields that map a joint (or link) index to a number."""


@dataclass(frozen=True)
class RobotChange:
    """What changed on one arm; every field defaults to "unchanged". Units: m, kg, rad, N·m, steps."""

    torque_loss: tuple[tuple[int, float], ...] = ()
    """(joint, fraction of the motor's torque lost, in [0, 1]): 0.6 leaves 40 % of `ArmSpec.max_torque`."""
    locked_joints: tuple[int, ...] = ()
    """Joints seized at the angle they start each episode at; their commands have no effect."""
    friction: tuple[tuple[int, float], ...] = ()
    """(joint, dry friction torque in N·m, >= 0): the joint resists motion with up to this torque."""
    payload: float = 0.0
    """Mass carried at the bar's centre (kg, >= 0)."""
    link_drift: tuple[tuple[int, float], ...] = ()
    """(link, metres added to its length): the physics uses the drifted arm, the model the nominal one."""
    encoder_offset: tuple[tuple[int, float], ...] = ()
    """(joint, rad added to the observed angle): the observation is off, the physics is not."""
    delay: int = 0
    """Control steps between a command and the motors receiving it (>= 0); before the first command
    arrives the motors are commanded zero speed."""

    def __post_init__(self) -> None:
        for key in _PER_JOINT:
            object.__setattr__(self, key, _joint_numbers(key, getattr(self, key)))
        locked = self.locked_joints
        if isinstance(locked, (str, bytes, Mapping)) or not hasattr(locked, "__iter__"):
            raise ValueError(f"RobotChange.locked_joints must be a list of joint indices, got {locked!r}")
        locked = tuple(_index("locked_joints", j) for j in locked)
        if len(set(locked)) != len(locked):
            raise ValueError(f"RobotChange.locked_joints names a joint twice: {list(locked)}")
        object.__setattr__(self, "locked_joints", tuple(sorted(locked)))
        for joint, value in self.torque_loss:
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"RobotChange.torque_loss[{joint}] must be a fraction in [0, 1], got {value}")
        for joint, value in self.friction:
            if value < 0.0:
                raise ValueError(f"RobotChange.friction[{joint}] must be a torque >= 0 (N·m), got {value}")
        payload = _finite("payload", self.payload)
        if payload < 0.0:
            raise ValueError(f"RobotChange.payload must be a mass >= 0 (kg), got {payload}")
        object.__setattr__(self, "payload", payload)
        if isinstance(self.delay, bool) or not isinstance(self.delay, (int, np.integer)) or self.delay < 0:
            raise ValueError(f"RobotChange.delay must be a whole number of control steps >= 0, got {self.delay!r}")
        object.__setattr__(self, "delay", int(self.delay))

    # ------------------------------------------------------------------ checks against an arm
    def check(self, arm: ArmSpec, episode_steps: int | None = None) -> RobotChange:
        """This change, refused (ValueError naming the field) where it does not fit ``arm``: a joint
        it names does not exist, a drifted link would not be longer than 0, or the delay is not
        shorter than an episode of ``episode_steps``."""
        n = arm.n_joints
        named = [(key, j) for key in _PER_JOINT for j, _ in getattr(self, key)]
        named += [("locked_joints", j) for j in self.locked_joints]
        for key, j in named:
            if j >= n:
                raise ValueError(f"RobotChange.{key}: joint {j} does not exist on {arm.name!r} (joints 0 .. {n - 1})")
        for j, drift in self.link_drift:
            if arm.link_lengths[j] + drift <= 0.0:
                raise ValueError(
                    f"RobotChange.link_drift[{j}] = {drift} m leaves link {j} of {arm.name!r} "
                    f"({arm.link_lengths[j]} m) no length"
                )
        if episode_steps is not None and self.delay >= episode_steps:
            raise ValueError(
                f"RobotChange.delay = {self.delay} steps is not shorter than an episode ({episode_steps} steps)"
            )
        return self

    # ------------------------------------------------------------------ what the physics and the env use
    @property
    def is_null(self) -> bool:
        """True when nothing changed."""
        return self == RobotChange()

    def physical_arm(self, arm: ArmSpec) -> ArmSpec:
        """The arm the physics simulates: the nominal one with its links drifted (same name)."""
        if not self.link_drift:
            return arm
        lengths = list(arm.link_lengths)
        for j, drift in self.link_drift:
            lengths[j] += drift
        return dataclasses.replace(arm, link_lengths=tuple(lengths))

    def torque_limits(self, arm: ArmSpec) -> np.ndarray:
        """Each joint motor's torque limit (N·m): ``(n,)``."""
        return _per_joint(arm, self.torque_loss, arm.max_torque, lambda loss: arm.max_torque * (1.0 - loss))

    def friction_torques(self, arm: ArmSpec) -> np.ndarray:
        """Each joint's dry friction torque (N·m): ``(n,)``."""
        return _per_joint(arm, self.friction, 0.0, float)

    def angle_offsets(self, arm: ArmSpec) -> np.ndarray:
        """What each joint's encoder adds to its angle (rad): ``(n,)``."""
        return _per_joint(arm, self.encoder_offset, 0.0, float)

    def locked_mask(self, arm: ArmSpec) -> np.ndarray:
        """Which joints are locked: ``(n,)`` booleans."""
        mask = np.zeros(arm.n_joints, dtype=bool)
        mask[list(self.locked_joints)] = True
        return mask

    # ------------------------------------------------------------------ files and labels
    def to_dict(self) -> dict[str, Any]:
        """The fields that differ from "unchanged", as a ``[change]`` table (string joint keys)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value == f.default:
                continue
            out[f.name] = {str(j): v for j, v in value} if f.name in _PER_JOINT else value
            if f.name == "locked_joints":
                out[f.name] = list(value)
        return out

    def to_toml(self) -> str:
        """The change as a change file (`load_change` reads it back to an equal change)."""
        lines = ["[change]"]
        for key, value in self.to_dict().items():
            if isinstance(value, dict):
                value = "{ " + ", ".join(f'"{j}" = {toml_value(v)}' for j, v in value.items()) + " }"
            else:
                value = toml_value(value)
            lines.append(f"{key} = {value}")
        return "\n".join(lines) + "\n"

    def label(self) -> str:
        """A short description for tables, e.g. ``torque_loss 1:0.6, delay 2`` (``unchanged`` when null)."""
        parts = []
        for key, value in self.to_dict().items():
            if isinstance(value, dict):
                value = " ".join(f"{j}:{v:g}" for j, v in value.items())
            elif isinstance(value, list):
                value = " ".join(str(j) for j in value)
            parts.append(f"{key} {value}")
        return ", ".join(parts) or "unchanged"


def change_from_dict(data: Mapping[str, Any], where: str = "change") -> RobotChange:
    """A `RobotChange` from a table (a TOML ``[change]`` table's): unknown keys are refused by name."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{where} must be a table of RobotChange fields, got {data!r}")
    known = [f.name for f in fields(RobotChange)]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; RobotChange fields are {known}")
    return RobotChange(**data)


def load_change(path: str | Path) -> RobotChange:
    """Read the ``[change]`` table of a TOML file (nothing else may be in the file)."""
    path = Path(path)
    data = read_toml(path, "change")
    if set(data) != {"change"}:
        extra = sorted(set(data) - {"change"})
        what = f"unknown table(s) or key(s) {extra}" if extra else "no [change] table"
        raise ValueError(f"change file {path}: {what}; the file holds one [change] table")
    return change_from_dict(data["change"], f"change file {path}")


ChangeSource: TypeAlias = RobotChange | Mapping | str | Path | None
"""What `resolve_change` accepts in place of a `RobotChange`."""


def resolve_change(change: ChangeSource) -> RobotChange | None:
    """Accept a `RobotChange`, a table of its fields, a path to a TOML file, or None (unchanged)."""
    if change is None or isinstance(change, RobotChange):
        return None if change is None or change.is_null else change
    if isinstance(change, Mapping):
        resolved = change_from_dict(change)
    elif isinstance(change, (str, Path)):
        resolved = load_change(change)
    else:
        raise ValueError(f"change must be a RobotChange, a table or a .toml path, got {type(change).__name__}")
    return None if resolved.is_null else resolved


# ---------------------------------------------------------------------- validation helpers
def _index(key: str, value: object) -> int:
    """A joint index from an int or a TOML key string (``"1"``)."""
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"RobotChange.{key}: {value!r} is not a joint index (0, 1, ...)")
    return int(value)


def _finite(key: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"RobotChange.{key} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"RobotChange.{key} must be finite, got {value}")
    return float(value)


def _joint_numbers(key: str, value: object) -> tuple[tuple[int, float], ...]:
    """``{joint: number}`` or ``[(joint, number), ...]`` -> sorted pairs, each checked."""
    if isinstance(value, Mapping):
        items = list(value.items())
    elif isinstance(value, (list, tuple)) and all(isinstance(v, (list, tuple)) and len(v) == 2 for v in value):
        items = [tuple(v) for v in value]
    else:
        raise ValueError(f"RobotChange.{key} must map joint indices to numbers, e.g. {{1: 0.5}}, got {value!r}")
    pairs = [(_index(key, j), _finite(f"{key}[{j}]", v)) for j, v in items]
    joints = [j for j, _ in pairs]
    if len(set(joints)) != len(joints):
        raise ValueError(f"RobotChange.{key} names a joint twice: {joints}")
    return tuple(sorted(pairs))


def _per_joint(arm: ArmSpec, pairs: tuple[tuple[int, float], ...], default: float, value) -> np.ndarray:
    out = np.full(arm.n_joints, default, dtype=np.float64)
    for j, v in pairs:
        out[j] = value(v)
    return out
