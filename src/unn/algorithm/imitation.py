"""Behaviour cloning from the task's scripted oracle, as the start of a PPO run.

The oracle's joint commands are sent through the policy's own output bases
(`unn.control.routing.ThroughOutputBases`), so the demonstrations visit the states the policy would
visit if it imitated them exactly, and each step is labelled with what the policy's Gaussian should
output there: the instruction for a notice (the bar twist the commands make), the joint commands
for the baseline. The Gaussian's mean is then fitted to those labels by least squares, on the
policy's own normalized inputs, and PPO continues from it. Pretraining an RL policy on
demonstrations is the usual cure for an exploration problem (DAPG, Rajeswaran et al. 2018; the
pretraining of AlphaStar and of OpenAI's Dactyl baselines); here it is offered to the notice and
the baseline alike, from the same episodes.

The demonstration episodes are drawn like training episodes (not the evaluation presets), from
their own seed, and their env steps are reported (`Imitation.env_steps`): they are robot time the
comparison must count on both sides.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import gymnasium as gym
import numpy as np
import torch

from unn.control.routing import ThroughOutputBases
from unn.policy.agents import ModularPolicy
from unn.robots.spec import ArmSpec


@dataclass
class ImitationConfig:
    """Behaviour cloning from the task's oracle before PPO (``imitation`` in a ``unn train --config`` file)."""

    episodes: int = 0
    """Oracle episodes to clone per round, through the policy's own output bases; 0: none (PPO from a random
    start)."""
    rounds: int = 1
    """Rounds of DAgger (Ross et al. 2011): the first clones episodes the oracle drives, each further one
    adds episodes the policy drives, labelled by the oracle watching them, and fits again on all of them.
    1: behaviour cloning alone."""
    epochs: int = 20
    """Passes of the least-squares fit over the demonstrations."""
    minibatch_size: int = 512
    """Transitions per gradient step of the fit."""
    learning_rate: float = 1e-3
    """Adam's learning rate for the fit."""
    fit_spread: bool = False
    """Set the Gaussian's log-std to the fit's residuals (per dimension, the maximum-likelihood spread of
    the clone) instead of the configured initial log-std. Off by default: on the double-catcher it made
    the notice's PPO slower (pilots in the README)."""
    keep_weight: float = 0.0
    """Keep the cloning loss in PPO's (DAPG, Rajeswaran et al. 2018): each minibatch step adds this weight
    times the mean's squared error on a minibatch of the demonstrations, in units of the labels' variance;
    0: the fit only at the start."""
    keep_steps: int = 0
    """Env steps over which that weight falls linearly to 0 (needed with keep_weight)."""

    def __post_init__(self) -> None:
        for name, low in (("episodes", 0), ("rounds", 1), ("epochs", 1), ("minibatch_size", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not float(value).is_integer() or value < low:
                raise ValueError(f"ImitationConfig.{name} must be a whole number >= {low}, got {value!r}")
            setattr(self, name, int(value))
        if not self.learning_rate > 0:
            raise ValueError(f"ImitationConfig.learning_rate must be positive, got {self.learning_rate}")
        if not self.keep_weight >= 0:
            raise ValueError(f"ImitationConfig.keep_weight must be >= 0, got {self.keep_weight}")
        if isinstance(self.keep_steps, bool) or not float(self.keep_steps).is_integer() or self.keep_steps < 0:
            raise ValueError(f"ImitationConfig.keep_steps must be a whole number >= 0, got {self.keep_steps!r}")
        self.keep_steps = int(self.keep_steps)
        if self.keep_weight and not self.keep_steps:
            raise ValueError("ImitationConfig.keep_weight needs keep_steps >= 1: the env steps it lasts")
        if self.keep_weight and not self.episodes:
            raise ValueError("ImitationConfig.keep_weight needs episodes >= 1: the demonstrations it keeps")


class KeptCloning:
    """The cloning loss kept during PPO: the demonstrations' raw inputs and labels, and a weight that
    falls linearly from ``weight`` at step 0 to 0 at ``steps`` (`ImitationConfig.keep_weight`)."""

    def __init__(self, raw: torch.Tensor, target: torch.Tensor, weight: float, steps: int) -> None:
        self.raw, self.target = raw, target
        self.scale = target.var(0).clamp_min(1e-8)  # per dimension: the loss is in units of the labels' spread
        self.weight, self.steps = float(weight), int(steps)

    def weight_at(self, step: int) -> float:
        return self.weight * max(0.0, 1.0 - step / self.steps)

    def loss(self, agent: ModularPolicy, size: int, generator: torch.Generator) -> torch.Tensor:
        """The mean's squared error on ``size`` demonstrations drawn from ``generator``, normalized by
        the agent's current input statistics, in units of the labels' variance (with gradients)."""
        pick = torch.randint(self.raw.shape[0], (size,), generator=generator)
        mean = agent.distribution(agent.normalize(self.raw[pick])).mean
        return ((mean - self.target[pick]).pow(2) / self.scale).mean()

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"raw": self.raw, "target": self.target}


@dataclass
class Imitation:
    """What a behaviour-cloning start did: written to the run folder as ``imitation.json``."""

    episodes: int
    """Episodes of every round."""
    env_steps: int
    """Env steps of every round (robot time, not part of PPO's budget)."""
    success_rates: list[float] = field(default_factory=list)
    """Successes of each round's driver: the routed oracle, then the policy as fitted so far."""
    losses: list[float] = field(default_factory=list)
    """Mean squared error of the Gaussian's mean to the labels, after each epoch of each round."""
    log_std: list[float] = field(default_factory=list)
    """The Gaussian's log-std PPO starts from."""

    def to_dict(self) -> dict:
        return asdict(self)


def demonstrations(
    vec: gym.vector.VectorEnv, router: ThroughOutputBases, agent: ModularPolicy, episodes: int, driver: str
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """``episodes`` episodes of ``vec`` (reset from its own random stream), the ``driver`` (``"oracle"``,
    through the agent's output bases, or ``"policy"``, the agent's deterministic actions) at the wheel and
    the oracle labelling every step: the trained parts' raw inputs (N, inputs), the labels (N, outputs)
    and the driver's success rate."""
    inputs, labels, successes = [], [], []
    num_envs = vec.num_envs
    for start in range(0, episodes, num_envs):
        obs, _ = vec.reset()
        router.reset(np.arange(num_envs))
        agent.reset(np.arange(num_envs))
        live = np.arange(num_envs) < episodes - start  # the last batch's extra worlds are not kept
        success = np.zeros(num_envs, dtype=bool)
        while live.any():
            own, instructions = router.commands_and_instructions(obs)  # the oracle watches every step, once
            inputs.append(agent.trained_inputs(obs)[torch.from_numpy(live)])
            labels.append(torch.as_tensor(np.concatenate(instructions, axis=-1)[live], dtype=torch.float32))
            action = router.route(obs, own, instructions) if driver == "oracle" else agent.act(obs)
            obs, _, terminated, truncated, info = vec.step(action)
            success = np.where(live, info["success"], success)
            live &= ~(terminated | truncated)
        successes.append(success[: min(num_envs, episodes - start)])
    return torch.cat(inputs), torch.cat(labels), float(np.concatenate(successes).mean())


def clone(
    agent: ModularPolicy, raw: torch.Tensor, target: torch.Tensor, config: ImitationConfig, generator: torch.Generator
) -> list[float]:
    """Fit the Gaussian's mean to ``target`` at the normalized ``raw`` inputs; the log-std and the
    critic are left as they are. The epoch losses."""
    x = agent.normalize(raw)
    parameters = [p for p in agent.notice.parameters() if p.requires_grad]  # imitate refuses trained bases
    optimizer = torch.optim.Adam(parameters, lr=config.learning_rate)
    losses = []
    for _ in range(config.epochs):
        order = torch.randperm(x.shape[0], generator=generator)
        total = 0.0
        for batch in order.split(config.minibatch_size):
            loss = (agent.distribution(x[batch]).mean - target[batch]).pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += loss.item() * batch.numel()
        losses.append(total / x.shape[0])
    return losses


def imitate(
    env_id: str,
    agent: ModularPolicy,
    oracle,
    arms: list[ArmSpec],
    config: ImitationConfig,
    num_envs: int,
    seed: int,
    **env_kwargs,
) -> tuple[Imitation, KeptCloning]:
    """``config.rounds`` rounds of demonstrations and fits (episodes drawn from ``seed``): the agent starts
    from them. Each round's inputs join the trained parts' statistics before its fit. Also returns every
    round's demonstrations, as the loss PPO keeps (`KeptCloning`, weight 0 unless ``config.keep_weight``)."""
    if agent.trained:
        raise ValueError("imitation fits a notice or a baseline; C/D bases under a frozen notice are not supported")
    if agent.stateful:
        raise ValueError("imitation needs stateless output bases (an S base with a delay remembers its commands)")
    router = ThroughOutputBases(oracle, arms, list(agent.outputs))
    vec = gym.make_vec(
        env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode="Disabled", **env_kwargs
    )
    generator = torch.Generator().manual_seed(seed)
    raws: list[torch.Tensor] = []
    targets: list[torch.Tensor] = []
    done = Imitation(config.episodes, 0)
    try:
        vec.reset(seed=seed)
        for round_ in range(config.rounds):
            raw, target, rate = demonstrations(vec, router, agent, config.episodes, "policy" if round_ else "oracle")
            agent.update_statistics(raw)
            raws.append(raw)
            targets.append(target)
            done.env_steps += int(raw.shape[0])
            done.success_rates.append(rate)
            done.losses += clone(agent, torch.cat(raws), torch.cat(targets), config, generator)
    finally:
        vec.close()
    if config.fit_spread:
        fit_spread(agent, torch.cat(raws), torch.cat(targets))
    done.log_std = torch.cat([part.log_std for part in agent.gaussian_on]).tolist()
    return done, KeptCloning(torch.cat(raws), torch.cat(targets), config.keep_weight, max(1, config.keep_steps))


@torch.no_grad()
def fit_spread(agent: ModularPolicy, raw: torch.Tensor, target: torch.Tensor) -> None:
    """Each trained part's log-std set to the log of the root-mean-square residual of its mean to ``target``."""
    residual = (agent.distribution(agent.normalize(raw)).mean - target).pow(2).mean(0).sqrt()
    widths = [part.log_std.shape[0] for part in agent.gaussian_on]
    for part, spread in zip(agent.gaussian_on, residual.split(widths), strict=True):
        part.log_std.copy_(spread.clamp_min(1e-3).log())
