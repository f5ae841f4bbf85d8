"""A scripted controller's commands re-expressed as instructions and sent through output bases.

This is how `benchmarks/base_ceiling.py` (and its test) measures what an output base costs a
policy known to succeed: the oracle's joint-speed commands become the bar twists they would
produce, ``J(q) qdot``, divided by `INSTRUCTION_SCALE`, and the output base turns those back
into joint speeds. With ``phases="hold"`` only the oracle's holding phase (after the catch, a
bar-twist controller) is routed, and its joint-space approach to the ball goes straight to the
env: on redundant arms that approach has a null-space part that no twist carries.
"""

from __future__ import annotations

import numpy as np

from unn.bases.interface import INSTRUCTION_SCALE, OutputBase
from unn.robots.kinematics import bar_jacobian
from unn.robots.spec import ArmSpec


class ThroughOutputBases:
    """An oracle (``reset(worlds)``, ``act(obs)``) whose commands go through ``bases``, one per arm."""

    def __init__(self, oracle, arms: list[ArmSpec], bases: list[OutputBase], phases: str = "all") -> None:
        if phases not in ("all", "hold"):
            raise ValueError(f"phases must be 'all' or 'hold', got {phases!r}")
        if phases == "hold" and not hasattr(type(oracle), "caught"):
            name = type(oracle).__name__
            raise ValueError(f"phases='hold' needs an oracle that tells its holding phase; {name} does not")
        if len(arms) != len(bases):
            raise ValueError(f"one output base per arm: {len(arms)} arms, {len(bases)} bases")
        self.oracle = oracle
        self.arms = arms
        self.bases = bases
        self.phases = phases
        self.scale = np.asarray(INSTRUCTION_SCALE)

    def reset(self, worlds: np.ndarray) -> None:
        self.oracle.reset(worlds)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        commands = self.oracle.act(obs).astype(np.float64)
        keys = ["robot"] if len(self.arms) == 1 else [f"robot_{k}" for k in range(len(self.arms))]
        actions, start = [], 0
        for arm, base, key in zip(self.arms, self.bases, keys, strict=True):
            n = arm.n_joints
            own = commands[:, start : start + n]
            q = obs[key][:, :n].astype(np.float64)
            twist = np.einsum("bij,bj->bi", bar_jacobian(arm, q), own * arm.max_joint_speed)
            routed = base.joint_actions(twist / self.scale, obs[key])
            if self.phases == "hold":
                routed = np.where(self.oracle.caught[:, None], routed, own)
            actions.append(routed)
            start += n
        return np.concatenate(actions, axis=-1).astype(np.float32)
