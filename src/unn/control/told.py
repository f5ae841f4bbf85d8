"""What a scripted oracle that is told of a robot change (`unn.robots.changes`) plans with.

Issue 13 judges a change feasible when the oracle, *told* of it, still succeeds on most presets. The
oracles have a kinematic model and no dynamics, so each change enters that model in one place
(`ToldModel`), the same for the catcher and the double-catcher oracles:

| change           | what the told oracle does                                                    |
|------------------|------------------------------------------------------------------------------|
| `link_drift`     | plans on the drifted arm (it is told the true geometry)                      |
| `encoder_offset` | subtracts the offset from the measured angles                                |
| `locked_joints`  | leaves the joint out of every IK (its Jacobian column zeroed, its motion 0)  |
| `delay`          | keeps its last k commands, still in flight, and plans from the joint state   |
|                  | at which its new command will arrive (`ahead`)                               |
| `torque_loss`,   | nothing: the oracles' models have no torques or masses. Planning a weak joint |
| `friction`,      | at its torque's share of the top speed and acceleration was tried and lost   |
| `payload`        | to the untold oracle (README, "the told oracle").                            |

Without a change every method returns its input (the same array), so an untold oracle's commands
are bit for bit those of the oracle before this model existed (tested).
"""

from __future__ import annotations

import numpy as np

from unn.robots.changes import RobotChange
from unn.robots.kinematics import bar_jacobian
from unn.robots.spec import ArmSpec


class ToldModel:
    """One arm's model as a told oracle sees it: ``arm`` is the nominal arm, ``change`` what changed on it
    (None: nothing, or the oracle is not told). A change naming a joint the arm lacks is a ValueError
    naming the field (`RobotChange.check`)."""

    def __init__(self, arm: ArmSpec, change: RobotChange | None = None) -> None:
        change = None if change is None or change.is_null else change.check(arm)
        self.change = change
        self.arm = arm if change is None else change.physical_arm(arm)
        """The arm the oracle plans on: the nominal one with the drifted links."""
        n = arm.n_joints
        self.free = np.ones(n, dtype=bool) if change is None else ~change.locked_mask(arm)
        """Joints that can move, ``(n,)``."""
        self.locked = not self.free.all()
        self.offsets = None if change is None or not change.encoder_offset else change.angle_offsets(arm)
        self.delay = 0 if change is None else change.delay
        """Control steps between a command and the motors (the commands in flight)."""

    @property
    def underactuated(self) -> bool:
        """Fewer free joints than the bar's 3 degrees of freedom: a level bar reaches only a curve."""
        return int(self.free.sum()) < 3

    def angles(self, measured: np.ndarray) -> np.ndarray:
        """The true joint angles behind the encoders' ``measured`` ones ``(..., n)``."""
        return measured if self.offsets is None else measured - self.offsets

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """`bar_jacobian` of the planned arm at ``q``, locked joints' columns zeroed: ``(..., 3, n)``."""
        jac = bar_jacobian(self.arm, q)
        return jac * self.free if self.locked else jac

    def hold_locked(self, motion: np.ndarray) -> np.ndarray:
        """Joint motion ``(..., n)`` with the locked joints' part set to 0 (a null-space pull keeps it)."""
        return np.where(self.free, motion, 0.0) if self.locked else motion

    def ahead(self, q: np.ndarray, qdot: np.ndarray, sent: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The joint state ``(q, qdot)`` when a command sent now reaches the motors, from the present one and
        the commands still in flight, ``sent`` ``(B, delay, n)`` in rad/s, oldest first: each is assumed
        tracked for one control step ``dt``. Without a delay, the present state."""
        if not self.delay:
            return q, qdot
        return q + dt * sent.sum(axis=1), sent[:, -1]
