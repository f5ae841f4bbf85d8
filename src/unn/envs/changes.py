"""The env-side parts of robot changes (`unn.robots.changes`): what the physics does not simulate.

The physics (`unn.envs.physics.BatchedWorlds`) holds the weaker motors, friction, payload, locked
joints and drifted links. What is left happens between the agent and the physics: an encoder
offset changes what the agent observes, an actuation delay when its commands arrive. A task
keeps one `ArmChanges` for its arms.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from unn.robots.changes import ChangeSource, RobotChange, resolve_change
from unn.robots.spec import ArmSpec


class ArmChanges:
    """The changes of a task's arms (one `RobotChange` or None each), over ``n_worlds`` episodes.

    ``body_arms`` are the arms the physics simulates (link drift applied); the nominal arms stay
    what the task reports and what its presets are drawn from.
    """

    def __init__(
        self, arms: Sequence[ArmSpec], changes: Sequence[ChangeSource] | None, n_worlds: int, episode_steps: int
    ) -> None:
        changes = [None] * len(arms) if changes is None else list(changes)
        if len(changes) != len(arms):
            raise ValueError(f"give one change (or None) per robot: {len(arms)} robot(s), {len(changes)} change(s)")
        resolved = [resolve_change(c) for c in changes]
        self.changes: tuple[RobotChange | None, ...] = tuple(
            None if c is None else c.check(arm, episode_steps) for c, arm in zip(resolved, arms, strict=True)
        )
        self.body_arms = tuple(
            arm if c is None else c.physical_arm(arm) for c, arm in zip(self.changes, arms, strict=True)
        )
        self.offsets = [
            np.zeros(a.n_joints) if c is None else c.angle_offsets(a) for c, a in zip(self.changes, arms, strict=True)
        ]
        delays = [np.full(a.n_joints, 0 if c is None else c.delay) for c, a in zip(self.changes, arms, strict=True)]
        self.delays = np.concatenate(delays)
        depth = int(self.delays.max())
        # The commands of the last ``depth`` steps and this one, oldest first; 0 = hold still.
        self.history = np.zeros((n_worlds, depth + 1, self.delays.size)) if depth else None
        self._columns = depth - self.delays  # the entry each joint receives now

    @property
    def any(self) -> bool:
        return any(c is not None for c in self.changes)

    def start(self, worlds: np.ndarray) -> None:
        """New episodes in ``worlds``: nothing sent yet."""
        if self.history is not None:
            self.history[worlds] = 0.0

    def arriving(self, actions: np.ndarray) -> np.ndarray:
        """Send ``actions`` ``(W, n_joints of every arm)``; returns what reaches the motors now."""
        if self.history is None:
            return actions
        self.history[:, :-1] = self.history[:, 1:]
        self.history[:, -1] = actions
        return self.history[:, self._columns, np.arange(self.delays.size)]

    def observed_angles(self, slot: int, q: np.ndarray) -> np.ndarray:
        """What arm ``slot``'s encoders read for the true joint angles ``q`` ``(W, n)``."""
        offsets = self.offsets[slot]
        return q + offsets if offsets.any() else q
