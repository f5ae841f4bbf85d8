"""Policies composed of parts: input base(s) -> notice -> output base(s), plus a separate critic.

PPO trains an `Agent`: a composition whose trainable part carries the Gaussian. Where learning
happens decides where the Gaussian sits:

* `NoticeAgent` trains the notice through fixed bases (type A or B): the Gaussian is on the
  instruction, and the output bases turn the sampled instruction into joint commands.
* `BaseAgent` trains the output base(s) of type C/D under a frozen notice: the Gaussian is on
  the joint velocities of those robots; robots with fixed bases follow the notice directly.
* `BaselineAgent` is the paper's R_j: plain PPO from the whole observation to joint velocities.

The critic sees the whole observation, has its own statistics and is never part of the notice.
Every agent's `act` is its deterministic policy (the Gaussian's mean), as used in evaluation.
The Gaussian is a `DiagonalGaussian` (torch's Normal arithmetic without its distribution
machinery, which cost several percent of a rollout).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from unn.bases.interface import INSTRUCTION, InputBase, OutputBase
from unn.bases.learned import RLOutputBase
from unn.policy.gaussian import DiagonalGaussian
from unn.policy.networks import mlp
from unn.policy.normalization import RunningNorm
from unn.policy.notice import Notice


def robot_keys(obs: dict[str, np.ndarray]) -> list[str]:
    """The robot entries of an observation in order: ``robot`` or ``robot_0, robot_1, ...``."""
    return sorted(k for k in obs if k.startswith("robot"))


def flat_obs(obs: dict[str, np.ndarray]) -> np.ndarray:
    """The whole observation as one vector per env: robots in order, then the task."""
    return np.concatenate([obs[k] for k in robot_keys(obs)] + [obs["task"]], axis=-1)


class Critic(nn.Module):
    """V(s) on the whole observation, with its own running statistics."""

    def __init__(self, n_obs: int, hidden: tuple[int, ...] = (64, 64)) -> None:
        super().__init__()
        self.norm = RunningNorm(n_obs)
        self.net = mlp(n_obs, hidden, 1, out_gain=1.0)

    def inputs(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        return torch.as_tensor(flat_obs(obs), dtype=torch.float32)

    def forward(self, x_normalized: torch.Tensor) -> torch.Tensor:
        return self.net(x_normalized).squeeze(-1)


class Agent(nn.Module):
    """What PPO trains. Subclasses define the actor's input, its Gaussian and the env action."""

    critic: Critic

    def actor_inputs(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        """Raw input of the trainable part, computed through the frozen parts (no gradient)."""
        raise NotImplementedError

    def normalize(self, x: torch.Tensor, update: bool = False) -> torch.Tensor:
        raise NotImplementedError

    def distribution(self, x_normalized: torch.Tensor) -> DiagonalGaussian:
        raise NotImplementedError

    def env_actions(self, sample: np.ndarray, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Joint velocity commands for the env from a (possibly sampled) actor output."""
        raise NotImplementedError

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The deterministic policy: the Gaussian's mean through the rest of the pipeline."""
        mean = self.distribution(self.normalize(self.actor_inputs(obs))).mean
        return self.env_actions(mean.numpy(), obs)


class NoticeAgent(Agent):
    """Trains a notice through fixed input and output bases (one pair per robot)."""

    def __init__(
        self,
        notice: Notice,
        inputs: list[InputBase],
        outputs: list[OutputBase],
        n_obs: int,
        critic_hidden: tuple[int, ...] = (64, 64),
    ) -> None:
        super().__init__()
        check_bases(notice, inputs, outputs)
        self.notice = notice
        self.inputs = inputs
        self.outputs = outputs
        self.critic = Critic(n_obs, critic_hidden)

    def actor_inputs(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        return torch.as_tensor(notice_inputs(self.inputs, obs), dtype=torch.float32)

    def normalize(self, x: torch.Tensor, update: bool = False) -> torch.Tensor:
        if update:
            self.notice.norm.update(x)
        return self.notice.norm(x)

    def distribution(self, x_normalized: torch.Tensor) -> DiagonalGaussian:
        return DiagonalGaussian(self.notice.mean(x_normalized), self.notice.log_std)

    def env_actions(self, sample: np.ndarray, obs: dict[str, np.ndarray]) -> np.ndarray:
        return joint_actions(self.outputs, instructions(sample, len(self.outputs)), obs)


class BaseAgent(Agent):
    """Trains type C/D output bases under a frozen notice; other robots keep their fixed bases."""

    def __init__(
        self,
        notice: Notice,
        inputs: list[InputBase],
        outputs: list[OutputBase],
        n_obs: int,
        critic_hidden: tuple[int, ...] = (64, 64),
    ) -> None:
        super().__init__()
        check_bases(notice, inputs, outputs)
        self.notice = notice.requires_grad_(False)
        self.inputs = inputs
        self.outputs = outputs
        self.trained = nn.ModuleList([b for b in outputs if isinstance(b, RLOutputBase)])
        if not len(self.trained):
            raise ValueError("no output base of type C or D to train")
        self.critic = Critic(n_obs, critic_hidden)

    @torch.no_grad()
    def instructions(self, obs: dict[str, np.ndarray]) -> list[np.ndarray]:
        s_prime = torch.as_tensor(notice_inputs(self.inputs, obs), dtype=torch.float32)
        return instructions(self.notice(s_prime).numpy(), len(self.outputs))

    def actor_inputs(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        keys = robot_keys(obs)
        parts = [
            base.inputs(u, obs[key])
            for base, u, key in zip(self.outputs, self.instructions(obs), keys, strict=True)
            if isinstance(base, RLOutputBase)
        ]
        return torch.cat(parts, dim=-1)

    def _segments(self, x: torch.Tensor) -> list[torch.Tensor]:
        return list(torch.split(x, [b.norm.mean.shape[0] for b in self.trained], dim=-1))

    def normalize(self, x: torch.Tensor, update: bool = False) -> torch.Tensor:
        parts = []
        for base, segment in zip(self.trained, self._segments(x), strict=True):
            if update:
                base.norm.update(segment)
            parts.append(base.norm(segment))
        return torch.cat(parts, dim=-1)

    def distribution(self, x_normalized: torch.Tensor) -> DiagonalGaussian:
        widths = [b.norm.mean.shape[0] for b in self.trained]
        segments = torch.split(x_normalized, widths, dim=-1)
        mean = torch.cat([b.mean(s) for b, s in zip(self.trained, segments, strict=True)], dim=-1)
        return DiagonalGaussian(mean, torch.cat([b.log_std for b in self.trained]))

    def env_actions(self, sample: np.ndarray, obs: dict[str, np.ndarray]) -> np.ndarray:
        keys = robot_keys(obs)
        actions, start = [], 0
        for base, u, key in zip(self.outputs, self.instructions(obs), keys, strict=True):
            if isinstance(base, RLOutputBase):
                n = base.arm.n_joints
                actions.append(np.clip(sample[:, start : start + n], -1.0, 1.0))
                start += n
            else:
                actions.append(base.joint_actions(u, obs[key]))
        return np.concatenate(actions, axis=-1).astype(np.float32)


class BaselineAgent(Agent):
    """The paper's R_j: an MLP from the whole observation to joint velocities, no bases."""

    def __init__(
        self,
        n_obs: int,
        n_actions: int,
        hidden: tuple[int, ...] = (64, 64),
        log_std: float = -0.5,
        critic_hidden: tuple[int, ...] = (64, 64),
    ) -> None:
        super().__init__()
        self.norm = RunningNorm(n_obs)
        self.net = mlp(n_obs, hidden, n_actions, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((n_actions,), log_std))
        self.critic = Critic(n_obs, critic_hidden)

    def actor_inputs(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        return torch.as_tensor(flat_obs(obs), dtype=torch.float32)

    def normalize(self, x: torch.Tensor, update: bool = False) -> torch.Tensor:
        if update:
            self.norm.update(x)
        return self.norm(x)

    def distribution(self, x_normalized: torch.Tensor) -> DiagonalGaussian:
        return DiagonalGaussian(self.net(x_normalized), self.log_std)

    def env_actions(self, sample: np.ndarray, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.clip(sample, -1.0, 1.0).astype(np.float32)


def check_bases(notice: Notice, inputs: list[InputBase], outputs: list[OutputBase]) -> None:
    """A notice drives ``n_robots`` robots: it needs one input and one output base for each."""
    if not (len(inputs) == len(outputs) == notice.signature.n_robots):
        raise ValueError(
            f"the notice drives {notice.signature.n_robots} robot(s): give one input and output base each "
            f"(got {len(inputs)} input and {len(outputs)} output bases)"
        )


def notice_inputs(inputs: list[InputBase], obs: dict[str, np.ndarray]) -> np.ndarray:
    """``s' = concat[B_in(s_i) for every robot, s_t]``."""
    features = [base.features(obs[key]) for base, key in zip(inputs, robot_keys(obs), strict=True)]
    return np.concatenate([*features, obs["task"]], axis=-1)


def instructions(flat: np.ndarray, n_robots: int) -> list[np.ndarray]:
    """Split the notice's output into one instruction per robot."""
    width = len(INSTRUCTION)
    return [flat[:, k * width : (k + 1) * width] for k in range(n_robots)]


def joint_actions(outputs: list[OutputBase], per_robot: list[np.ndarray], obs: dict[str, np.ndarray]) -> np.ndarray:
    """Every robot's output base applied to its instruction, concatenated in robot order."""
    keys = robot_keys(obs)
    parts = [base.joint_actions(u, obs[key]) for base, u, key in zip(outputs, per_robot, keys, strict=True)]
    return np.concatenate(parts, axis=-1).astype(np.float32)


class ModularPolicy:
    """The deployed pipeline of the paper's eq. (6), deterministic:
    ``a = B_out(UNN(concat[B_in(s_i), s_t]), s_i)`` for every robot.
    """

    def __init__(self, notice: Notice, inputs: list[InputBase], outputs: list[OutputBase]) -> None:
        check_bases(notice, inputs, outputs)
        self.notice = notice
        self.inputs = inputs
        self.outputs = outputs

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        s_prime = torch.as_tensor(notice_inputs(self.inputs, obs), dtype=torch.float32)
        instruction = self.notice(s_prime).numpy()
        return joint_actions(self.outputs, instructions(instruction, len(self.outputs)), obs)
