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

from unn.bases.analytical import commanded_instruction
from unn.bases.interface import INSTRUCTION_SCALE, OutputBase, episode_memory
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
        """New episodes in ``worlds``: the oracle's plans and any base's memory (an S base's commands in flight)."""
        self.oracle.reset(worlds)
        for base in self.bases:
            if (memory := episode_memory(base)) is not None:
                memory.reset(worlds)

    def commands_and_instructions(self, obs: dict[str, np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The oracle's joint commands and, per arm, the instruction its base needs to send them
        (`commanded_instruction`): what `act` routes, and what a policy imitating the oracle is fitted to."""
        commands = self.oracle.act(obs).astype(np.float64)
        own = np.split(commands, np.cumsum([arm.n_joints for arm in self.arms])[:-1], axis=-1)
        keys = robot_keys(len(self.arms))
        instructions = [
            commanded_instruction(arm, base, c, obs[key][:, : arm.n_joints].astype(np.float64), self.scale)
            for arm, base, c, key in zip(self.arms, self.bases, own, keys, strict=True)
        ]
        return own, instructions

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.route(obs, *self.commands_and_instructions(obs))

    def route(self, obs: dict[str, np.ndarray], own: list[np.ndarray], instructions: list[np.ndarray]) -> np.ndarray:
        """The env actions for `commands_and_instructions`' output at ``obs`` (the oracle, which keeps
        state from step to step, is asked once per step)."""
        actions, keys = [], robot_keys(len(self.arms))
        for base, key, command, instruction in zip(self.bases, keys, own, instructions, strict=True):
            routed = base.joint_actions(instruction, obs[key])
            if self.phases == "hold":
                routed = np.where(self.oracle.caught[:, None], routed, command)
            actions.append(routed)
        return np.concatenate(actions, axis=-1).astype(np.float32)


def robot_keys(n_robots: int) -> list[str]:
    """The observation's robot entries of a task with ``n_robots`` arms."""
    return ["robot"] if n_robots == 1 else [f"robot_{k}" for k in range(n_robots)]
