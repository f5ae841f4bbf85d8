"""The modular policy: input base(s) -> notice -> output base(s), plus a separate critic for training.

`ModularPolicy` is the paper's eq. (6), ``a = B_out(UNN(concat[B_in(s_i), s_t]), s_i)`` for every
robot. Its deterministic `act` is what evaluation and deployment run. In training it is stochastic,
and where its Gaussian sits follows from its parts, not from a choice of class:

* when an output base says it is ``trainable`` (types C and D), the Gaussian is on those bases'
  joint actions, under the notice, which is then frozen; robots with fixed bases follow the
  notice's instructions;
* a notice trained *together* with its output bases (``notice_trained=True`` over bases that are all
  trainable): the Gaussian is on the bases' joint actions too, and the notice's mean instruction is
  their input, so PPO's gradient reaches the notice through them (fine-tuning a robot's whole skill:
  issue 13's row (c));
* when no output base is trainable (types A and B), the Gaussian is on the notice's output: the
  instructions, which the fixed output bases turn into joint commands;
* the paper's baseline R_j is the same composition (`baseline`): a plain network on the raw
  observations in the notice's place, with bases that pass observations and actions through
  (`unn.bases.identity`), so its Gaussian is on the joint actions.

The parts that carry the Gaussian (the notice, or the trainable output bases) are its *trained
parts*: each has its input statistics, a network to the Gaussian's mean and a log-std. PPO sees
`sample` (a rollout step), `evaluate` (log-probabilities and entropies for the update) and
`update_statistics`; the frozen parts run once per step. The critic sees the whole observation,
has its own statistics and is never part of the notice.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch
from torch import nn

from unn.bases.analytical import commanded_instruction
from unn.bases.identity import DirectOutput, RawObservation
from unn.bases.interface import (
    INSTRUCTION_SCALE,
    EpisodeMemory,
    InputBase,
    OutputBase,
    TrainableOutputBase,
    episode_memory,
    is_trainable,
    observations_for_inputs,
)
from unn.nets import RunningNorm, mlp
from unn.policy.gaussian import DiagonalGaussian
from unn.policy.notice import PolicyNetwork
from unn.robots.spec import ArmSpec


def robot_keys(obs: dict[str, np.ndarray]) -> list[str]:
    """The robot entries of an observation in order: ``robot`` or ``robot_0, robot_1, ...``."""
    return sorted(k for k in obs if k.startswith("robot"))


def flat_obs(obs: dict[str, np.ndarray]) -> np.ndarray:
    """The whole observation as one vector per env: robots in order, then the task."""
    return np.concatenate([obs[k] for k in robot_keys(obs)] + [obs["task"]], axis=-1)


class Critic(nn.Module):
    """V(s) on the whole observation, with its own running statistics."""

    def __init__(
        self, n_obs: int, hidden: tuple[int, ...] = (64, 64), generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        self.norm = RunningNorm(n_obs)
        self.net = mlp(n_obs, hidden, 1, out_gain=1.0, generator=generator)

    def inputs(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        return torch.as_tensor(flat_obs(obs), dtype=torch.float32)

    def forward(self, x_normalized: torch.Tensor) -> torch.Tensor:
        return self.net(x_normalized).squeeze(-1)


@dataclass
class Decision:
    """One stochastic step of the policy for a batch of envs: what a PPO rollout keeps of it."""

    raw: torch.Tensor
    """The trained parts' input, unnormalized (for `ModularPolicy.update_statistics`); for a notice trained
    with its bases, the notice's input followed by every robot's observation."""
    x: torch.Tensor
    """That input normalized (trained together: the notice's part only): where the update evaluates the action
    (`ModularPolicy.evaluate`)."""
    dist: DiagonalGaussian
    action: torch.Tensor
    """The Gaussian's sample, as stored (unclipped)."""
    env_action: np.ndarray
    """The joint velocity commands for the env, in [-1, 1]."""

    def log_prob(self) -> torch.Tensor:
        """The sample's log-probability (summed over its dimensions), one per env."""
        return self.dist.log_prob(self.action).sum(-1)


class ModularPolicy(nn.Module):
    """``inputs`` (one input base per robot) -> ``notice`` -> ``outputs`` (one output base per robot).

    ``critic`` is given for training (PPO needs it) and left out for a deployed policy. Fixed bases
    are not parameters of the policy (so no optimizer can reach them); the trainable output bases
    are, as ``trained``. See the module docstring for where the Gaussian sits.
    """

    def __init__(
        self,
        notice: PolicyNetwork,
        inputs: Sequence[InputBase],
        outputs: Sequence[OutputBase],
        critic: Critic | None = None,
        notice_trained: bool | None = None,
    ) -> None:
        super().__init__()
        n_robots = len(notice.output_widths)
        if not (len(inputs) == len(outputs) == n_robots):
            raise ValueError(
                f"the notice drives {n_robots} robot(s): give one input and output base each "
                f"(got {len(inputs)} input and {len(outputs)} output bases)"
            )
        self.notice = notice
        self.inputs, self.outputs = tuple(inputs), tuple(outputs)
        trained = [b for b in outputs if is_trainable(b)]
        self.trained = nn.ModuleList(cast(list[nn.Module], trained))  # ModuleList refuses a base that is no module
        notice_trained = not trained if notice_trained is None else notice_trained
        if not (trained or notice_trained):
            raise ValueError("a policy with a frozen notice needs a trainable output base (C or D) to train")
        if trained and notice_trained and len(trained) != len(outputs):
            raise ValueError(
                "a notice trained together with its output bases needs every output base trainable (C or D): "
                "a fixed base passes no gradient back to it"
            )
        self.together = bool(trained) and notice_trained
        """The notice is trained with the trainable output bases, through them (module docstring)."""
        notice.requires_grad_(notice_trained)  # also a notice another policy froze: what trains is said here
        if self.together:
            notice.log_std.requires_grad_(False)  # the Gaussian is the bases': the notice's own is not sampled
        self.gaussian_on: tuple[PolicyNetwork | TrainableOutputBase, ...] = tuple(trained) or (notice,)
        """The trained parts, where the Gaussian sits: the trainable output bases, or else the notice."""
        self.critic = critic

    # ------------------------------------------------------------------ episodes
    def memories(self) -> dict[str, EpisodeMemory]:
        """The bases that remember something across steps (`unn.bases.interface.episode_memory`), by name."""
        bases = {f"input_{k}": b for k, b in enumerate(self.inputs)} | {
            f"output_{k}": b for k, b in enumerate(self.outputs)
        }
        return {name: memory for name, base in bases.items() if (memory := episode_memory(base)) is not None}

    @property
    def stateful(self) -> bool:
        """Whether a base keeps per-world state: the caller must then `reset` the worlds whose episodes start."""
        return bool(self.memories())

    def reset(self, worlds: np.ndarray) -> None:
        """Episodes start in ``worlds`` (indices into the batch acted on): the bases that
        remember (an S output base's commands in flight) forget them. A no-op for stateless bases."""
        for memory in self.memories().values():
            memory.reset(worlds)

    def memory_state(self) -> dict[str, dict[str, torch.Tensor]]:
        """The bases' memories (empty for stateless bases): a training checkpoint's episodes in flight."""
        return {name: memory.state_dict() for name, memory in self.memories().items()}

    def load_memory_state(self, state: Mapping[str, dict[str, torch.Tensor]]) -> None:
        memories = self.memories()
        if set(state) != set(memories):
            raise ValueError(f"the saved base memories {sorted(state)} are not this policy's {sorted(memories)}")
        for name, memory in memories.items():
            memory.load_state_dict(state[name])

    # ------------------------------------------------------------------ deterministic
    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The deterministic policy (every Gaussian at its mean): joint actions for the env."""
        instructions = self._instructions(self._notice_inputs(obs))
        return self._env_actions(obs, instructions)

    # ------------------------------------------------------------------ stochastic, for PPO
    @torch.no_grad()
    def sample(
        self,
        obs: dict[str, np.ndarray],
        generator: torch.Generator | None = None,
        noise: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> Decision:
        """One rollout step: the frozen parts run once, the Gaussian is sampled (from ``generator``,
        its standard normal draw shaped by ``noise``: `DiagonalGaussian.sample`), the env action follows."""
        raw, instructions = self._trained_inputs(obs)
        x = self.normalize(raw)
        dist = self.distribution(x)
        action = dist.sample(generator, noise)
        if self.together:  # every base is trained: the sample is all the robots' joint actions
            env_action = np.clip(action.numpy(), -1.0, 1.0).astype(np.float32)
        elif instructions is not None:  # under the frozen notice: the sample is the trained bases' joint actions
            env_action = self._env_actions(obs, instructions, trained_actions=action.numpy())
        else:  # the sample is the instructions
            env_action = self._env_actions(obs, self._split(action.numpy()))
        return Decision(raw, x, dist, action, env_action)

    @torch.no_grad()
    def trained_inputs(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        """The trained parts' raw (unnormalized) input for a batch of observations, as `sample` sees it."""
        return self._trained_inputs(obs)[0]

    @torch.no_grad()
    def executed(self, obs: dict[str, np.ndarray], mean: torch.Tensor) -> torch.Tensor:
        """What the robots carry out of the trained parts' output ``mean`` at ``obs``, in its units: for a
        notice, the instructions that its output bases' joint commands really make (an instruction the arm
        cannot follow, past its reach or its joint speeds, comes back shorter: `commanded_instruction`);
        for joint actions (the baseline, C/D bases), ``mean`` clipped to [-1, 1]. Calls the output bases
        once more, so a base that remembers its commands is refused."""
        if self.stateful:
            raise ValueError("executed() would send a second set of commands through bases that remember them")
        if self.trained:
            return mean.clamp(-1.0, 1.0)
        scale = np.asarray(INSTRUCTION_SCALE)
        executed = []
        for base, u, key in zip(self.outputs, self._split(mean.numpy()), robot_keys(obs), strict=True):
            commands = base.joint_actions(u, obs[key])
            q = obs[key][:, : commands.shape[-1]].astype(np.float64)
            executed.append(commanded_instruction(base.arm, base, commands, q, scale))
        return torch.as_tensor(np.concatenate(executed, axis=-1), dtype=torch.float32)

    def evaluate(self, x: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-probabilities of ``actions`` and the entropies (each summed over the action's dimensions)
        at the trained parts' normalized inputs ``x`` (`Decision.x`), with gradients."""
        dist = self.distribution(x)
        return dist.log_prob(actions).sum(-1), dist.entropy().sum(-1)

    def normalize(self, raw: torch.Tensor) -> torch.Tensor:
        """The trained parts' raw input normalized, each part by its own statistics. Trained together, the
        notice's input is normalized here and the robots' observations are kept raw: the bases' inputs are
        built from the notice's output in `distribution`."""
        if self.together:
            n = self._notice_width()
            return torch.cat([self.notice.norm(raw[..., :n]), raw[..., n:]], -1)
        segments = raw.split(self._input_widths(), dim=-1)
        return torch.cat([part.norm(segment) for part, segment in zip(self.gaussian_on, segments, strict=True)], -1)

    def distribution(self, x: torch.Tensor) -> DiagonalGaussian:
        if self.together:
            x = self._bases_inputs(x)
        segments = x.split(self._input_widths(), dim=-1)
        mean = torch.cat([part.mean(segment) for part, segment in zip(self.gaussian_on, segments, strict=True)], -1)
        return DiagonalGaussian(mean, torch.cat([part.log_std for part in self.gaussian_on]))

    def update_statistics(self, raw: torch.Tensor) -> None:
        """The trained parts' input statistics absorb a rollout's raw inputs (frozen parts keep theirs).
        Trained together, the bases keep the statistics they were built with: `distribution` normalizes their
        inputs again in the update, which must see the rollout's normalization for PPO's ratio to start at 1."""
        if self.together:
            self.notice.norm.update(raw[..., : self._notice_width()])
            return
        for part, segment in zip(self.gaussian_on, raw.split(self._input_widths(), dim=-1), strict=True):
            part.norm.update(segment)

    # ------------------------------------------------------------------ the pipeline
    def _notice_inputs(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        """``s' = concat[B_in(s_i) for every robot, s_t]``, ``s_i`` as its output base predicts it across a delay."""
        views = observations_for_inputs(self.outputs, [obs[key] for key in robot_keys(obs)])
        features = [base.features(view) for base, view in zip(self.inputs, views, strict=True)]
        return torch.as_tensor(np.concatenate([*features, obs["task"]], axis=-1), dtype=torch.float32)

    def _trained_inputs(self, obs: dict[str, np.ndarray]) -> tuple[torch.Tensor, list[np.ndarray] | None]:
        """The trained parts' raw input (`Decision.raw`) and, under a frozen notice, its instructions (the
        trained bases' inputs)."""
        s_prime = self._notice_inputs(obs)
        if not self.trained:
            return self.notice.inputs(s_prime), None
        if self.together:  # the notice's input, then every robot's observation (for its base: `_bases_inputs`)
            robots = [torch.as_tensor(obs[key], dtype=torch.float32) for key in robot_keys(obs)]
            return torch.cat([self.notice.inputs(s_prime), *robots], -1), None
        instructions = self._instructions(s_prime)
        raw = torch.cat([base.inputs(u, obs[key]) for base, u, key in self._trained_robots(obs, instructions)], -1)
        return raw, instructions

    def _instructions(self, s_prime: torch.Tensor) -> list[np.ndarray]:
        return self._split(self.notice(s_prime).numpy())

    def _bases_inputs(self, x: torch.Tensor) -> torch.Tensor:
        """Trained together: the bases' normalized inputs from `normalize`'s output, each built on the notice's
        mean instruction and its robot's observation. A notice trained through A bases often asks for more
        than the range; the bases scale it down as a whole, as A does, so the gradient keeps every entry's
        share of the direction (a per-entry clip gave the clipped entries none)."""
        n = self._notice_width()
        mean = self.notice.mean(x[..., :n])
        instructions = mean.split(list(self.notice.output_widths), -1)
        bases = cast(tuple[TrainableOutputBase, ...], self.gaussian_on)  # all the output bases, in robot order
        observations = x[..., n:].split([2 * base.arm.n_joints for base in bases], -1)
        parts = zip(bases, instructions, observations, strict=True)
        return torch.cat([base.norm(base.inputs(u, o)) for base, u, o in parts], -1)

    def _notice_width(self) -> int:
        return self.notice.norm.mean.shape[0]

    def _split(self, flat: np.ndarray) -> list[np.ndarray]:
        """The notice's output, one robot's share each."""
        return np.split(flat, np.cumsum(self.notice.output_widths)[:-1], axis=-1)

    def _trained_robots(self, obs: dict[str, np.ndarray], instructions: list[np.ndarray]) -> list[tuple]:
        """``(base, instruction, robot key)`` of every robot whose output base is trained."""
        robots = zip(self.outputs, instructions, robot_keys(obs), strict=True)
        return [(base, u, key) for base, u, key in robots if is_trainable(base)]

    def _env_actions(
        self, obs: dict[str, np.ndarray], instructions: list[np.ndarray], trained_actions: np.ndarray | None = None
    ) -> np.ndarray:
        """Every robot's output base on its instruction, concatenated in robot order; with
        ``trained_actions`` (a sample), the trainable bases' joint actions are its entries instead, clipped."""
        parts, start = [], 0
        for base, u, key in zip(self.outputs, instructions, robot_keys(obs), strict=True):
            if is_trainable(base) and trained_actions is not None:
                n = base.log_std.shape[0]
                parts.append(np.clip(trained_actions[:, start : start + n], -1.0, 1.0))
                start += n
            else:
                parts.append(base.joint_actions(u, obs[key]))
        return np.concatenate(parts, axis=-1).astype(np.float32)

    def _input_widths(self) -> list[int]:
        return [part.norm.mean.shape[0] for part in self.gaussian_on]

    # ------------------------------------------------------------------ files
    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False):
        """torch's, also reading the layout of baselines saved before they were modular policies."""
        return super().load_state_dict(baseline_state_of_layout_1(state_dict), strict, assign)


def baseline(
    arms: Sequence[ArmSpec],
    n_obs: int,
    hidden: tuple[int, ...] = (64, 64),
    critic_hidden: tuple[int, ...] = (64, 64),
    log_std: float = -0.5,
    generator: torch.Generator | None = None,
) -> ModularPolicy:
    """The paper's R_j, with its critic: a network from the whole observation to every robot's joint
    velocities (initial std e^-0.5 of the joint speed) in the notice's place, on the raw observations
    (`RawObservation`), its output the joint actions (`DirectOutput`). Both networks are initialized
    from ``generator``."""
    network = PolicyNetwork(n_obs, hidden, tuple(arm.n_joints for arm in arms), log_std, generator)
    inputs, outputs = [RawObservation(arm) for arm in arms], [DirectOutput(arm) for arm in arms]
    return ModularPolicy(network, inputs, outputs, Critic(n_obs, critic_hidden, generator))


def baseline_state_of_layout_1(state: Mapping[str, Any]) -> Mapping[str, Any]:
    """A state dict in today's layout. Baselines saved before they were modular policies (files
    ``unn-baseline/1`` and their checkpoints) held their network's entries at the top (``norm.*``,
    ``net.*``, ``log_std``), which are now the notice's (``notice.*``); other states are returned as they are."""
    if "log_std" not in state:
        return state
    return {key if key.startswith("critic.") else f"notice.{key}": value for key, value in state.items()}
