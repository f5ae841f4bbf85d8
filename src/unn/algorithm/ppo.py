"""Proximal Policy Optimization (Schulman et al. 2017) for a `unn.policy.agents.ModularPolicy`.

One rollout of ``num_steps`` steps in a native vector env, GAE(lambda), then `ppo_update`: the
clipped surrogate over shuffled minibatches, read top to bottom. The details that matter for
continuous control (Huang et al., "The 37 implementation details of PPO") are here: orthogonal
init (in the networks), Adam eps 1e-5, linear learning-rate annealing, per-minibatch advantage
normalization, global gradient clipping, entropy bonus, running observation normalization owned
by the modules, reward scaling by the running std of the discounted return, actions clipped for
the env but stored unclipped, and bootstrapping from V(s_T) when an episode is truncated by the
time limit, never when it terminates.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv

from unn.envs.workers import SplitVectorEnv, rollout
from unn.nets import RunningReturnScale
from unn.policy.agents import Critic, Decision, ModularPolicy

if TYPE_CHECKING:
    from unn.algorithm.imitation import KeptCloning


@dataclass
class PPOConfig:
    """PPO hyperparameters."""

    num_steps: int = 64
    """Rollout length per env; a batch is num_envs * num_steps transitions."""
    learning_rate: float = 3e-4
    """Adam's learning rate (at the start, when annealed)."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over the training budget."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE's lambda: the bias-variance trade-off of the advantage estimates."""
    num_minibatches: int = 4
    """Minibatches per epoch: the minibatch size is num_envs * num_steps / num_minibatches."""
    update_epochs: int = 5
    """Passes over each batch."""
    clip_coef: float = 0.2
    """The surrogate's clipping range: ratios outside 1 +- clip_coef give no gradient."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clipping."""
    scale_rewards: bool = True
    """Divide rewards by the running std of the discounted return."""
    noise_correlation: float = 0.0
    """Correlation from one step to the next of each env's exploration noise, in [0, 1): an AR(1)
    (Ornstein-Uhlenbeck) process of unit variance, restarted with each episode, so that exploration
    moves coherently for about 1 / (1 - rho) steps (colored noise in PPO: Hollenstein et al. 2024).
    0: independent draws every step (white noise)."""
    bound_coef: float = 0.0
    """Weight of the bound loss: the squared distance of the Gaussian's mean to what the robots carry out of it
    (`ModularPolicy.executed`: a notice's instructions as its output bases execute them, joint actions clipped to
    [-1, 1]). Where the mean asks for more than the arm can do (past its reach), changing it changes nothing and
    PPO's gradient vanishes; this pulls it back (rl_games' bounds loss, with the arm's own bounds). 0: off. For a
    notice trained with its bases the Gaussian is the bases' (joint actions): the notice's instructions get no
    bound; the bases scale them into range as a whole (`ModularPolicy`)."""
    bound_samples: bool = False
    """The bound loss on the sampled actions instead of the mean: the squared part of each rollout sample the
    robots do not carry out, with the sample reparameterized as mean + std x its standard normal draw, so that
    the loss shrinks the spread too where the noise is not carried out (a notice's instruction noise past the
    arm's reach: nothing there charges the entropy bonus for growing it). Needs ``bound_coef``."""
    smooth_coef: float = 0.0
    """Weight of the temporal smoothness loss (CAPS: Mysore et al. 2021): the squared distance between the
    Gaussian's means at consecutive states of an episode. PPO alone may settle on bang-bang outputs that flip
    each step, which the training robot tolerates and another does not (a notice's instructions through
    another arm's base); this keeps the means that do the same job the smoothest. 0: off."""
    shaping: float = 0.0
    """Weight k of potential-based reward shaping (Ng, Harada & Russell 1999): each transition's reward gains
    ``k * (gamma * phi(s') - phi(s))`` with the task's potential phi (`TaskSpec.potential`; phi = 0 after a
    termination), which leaves the optimal policies unchanged. Training only: episode returns, evaluations and
    metrics are the task's reward. 0: none."""
    critic_warmup: int = 0
    """Env steps at the start during which only the critic learns (the policy's losses are left out). A run that
    starts from a trained policy with a new critic (fine-tuning a notice, C bases fitted to a deployed base)
    otherwise takes its first policy steps on that critic's noise. 0: none."""
    update_statistics: bool = True
    """The policy's input statistics absorb each rollout (the critic's always do). False: they stay as the run
    starts, for a policy whose weights were fitted or trained on them: moving them moves what a warm-started
    output base computes without any gradient step (README, the adapt study)."""

    def __post_init__(self) -> None:
        for name in ("num_steps", "num_minibatches", "update_epochs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PPOConfig.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"PPOConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("learning_rate", "clip_coef", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PPOConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("ent_coef", "vf_coef", "bound_coef", "smooth_coef", "shaping"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PPOConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not (isinstance(self.critic_warmup, int) and self.critic_warmup >= 0):
            raise ValueError(
                f"PPOConfig.critic_warmup must be a whole number of env steps >= 0, got {self.critic_warmup!r}"
            )
        if not 0.0 <= self.noise_correlation < 1.0:
            raise ValueError(f"PPOConfig.noise_correlation must be in [0, 1), got {self.noise_correlation}")
        if self.bound_samples and not self.bound_coef:
            raise ValueError("PPOConfig.bound_samples bounds the samples with the bound loss: give bound_coef > 0")


class CorrelatedNoise:
    """Each env's exploration noise as an AR(1) process: ``e_t = rho * e_(t-1) + sqrt(1 - rho^2) * x_t``
    with ``x_t`` the policy's standard normal draw, so every ``e_t`` is still standard normal (the
    Gaussian's log-probabilities stay those of the sampled actions' marginals) but consecutive ones
    agree. A new episode starts from a fresh draw. It is called once per env step with every env's
    draw (so not on an env stepped in halves, whose episode starts arrive a step late: refused)."""

    def __init__(self, num_envs: int, rho: float) -> None:
        self.num_envs, self.rho = num_envs, rho
        self.previous: torch.Tensor | None = None  # (num_envs, action size), known at the first draw
        self.fresh = torch.ones(num_envs, dtype=torch.bool)

    def __call__(self, draw: torch.Tensor) -> torch.Tensor:
        if draw.shape[0] != self.num_envs:
            raise ValueError(f"correlated noise draws for all {self.num_envs} envs at once, got {draw.shape[0]}")
        if self.previous is None:
            self.previous = torch.zeros_like(draw)
        mixed = self.rho * self.previous + math.sqrt(1.0 - self.rho**2) * draw
        self.previous = torch.where(self.fresh[:, None], draw, mixed)
        return self.previous.clone()

    def restart(self, done: np.ndarray) -> None:
        """After an env step: the envs whose episode ended start their next one from a fresh draw."""
        self.fresh = torch.as_tensor(done, dtype=torch.bool).clone()

    def state_dict(self) -> dict[str, Any]:
        previous = None if self.previous is None else self.previous.clone()
        return {"previous": previous, "fresh": self.fresh.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.previous = None if state["previous"] is None else state["previous"].clone()
        self.fresh = state["fresh"].clone()


def gae(
    rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, last_value: torch.Tensor, gamma: float, lam: float
) -> torch.Tensor:
    """Generalized advantage estimates, ``(T, N)``.

    ``dones[t]`` is 1 where the episode ended at step t (terminated or truncated): nothing flows
    back across it. A truncated episode's bootstrap ``gamma * V(s_T)`` is already in its reward.
    The recursion runs in numpy on the tensors' memory (T steps of a few operations on N numbers,
    where torch's per-call overhead would dominate), with torch's float32 numbers (tested).
    """
    r, v, d, v_last = (t.detach().numpy() for t in (rewards, values, dones, last_value))
    advantages = np.zeros_like(r)
    next_advantage = np.zeros_like(v_last)
    next_value = v_last
    for t in reversed(range(r.shape[0])):
        alive = 1.0 - d[t]
        delta = r[t] + gamma * next_value * alive - v[t]
        next_advantage = delta + gamma * lam * alive * next_advantage
        advantages[t] = next_advantage
        next_value = v[t]
    return torch.from_numpy(advantages)


def clipped_surrogate(ratio: torch.Tensor, advantages: torch.Tensor, clip_coef: float) -> torch.Tensor:
    """PPO's policy loss: the mean of ``max(-A r, -A clip(r, 1 - eps, 1 + eps))``."""
    return torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip_coef, 1 + clip_coef)).mean()


@dataclass
class Batch:
    """One rollout, flattened over (step, env)."""

    actor_x: torch.Tensor
    critic_x: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    values: torch.Tensor
    """(T, N) the critic's values of the rollout's states."""
    rewards: torch.Tensor
    """(T, N) scaled rewards, truncation bootstraps included (kept for diagnostics and tests)."""
    dones: torch.Tensor
    """(T, N) 1 where an episode ended."""
    executed: torch.Tensor | None = None
    """What the robots carried out of the Gaussian's mean at each state (`PPOConfig.bound_coef`), or of its
    sample (`PPOConfig.bound_samples`), or None."""
    draws: torch.Tensor | None = None
    """Each sample's standard normal draw, ``(action - mean) / std`` (`PPOConfig.bound_samples`), or None."""


def ppo_update(
    agent: ModularPolicy,
    optimizer: torch.optim.Optimizer,
    b: Batch,
    config: PPOConfig,
    generator: torch.Generator,
    cloning: tuple[KeptCloning, float] | None = None,
    policy: bool = True,
) -> dict[str, float]:
    """Several epochs of clipped-surrogate minibatch updates on one batch; returns diagnostics.
    ``cloning``: a kept cloning loss and its weight, added to every minibatch's loss (`KeptCloning`).
    ``policy`` False: the value loss alone (`PPOConfig.critic_warmup`); the policy's losses are still reported."""
    critic = _critic(agent)
    size = b.actions.shape[0]
    # Row i's next state in its episode is row i + num_envs (rows are (step, env) flattened), unless it ended.
    num_envs = b.dones.shape[1]
    has_next = torch.arange(size) < size - num_envs
    has_next &= b.dones.reshape(-1) == 0
    minibatch = max(1, size // config.num_minibatches)
    params = [p for p in agent.parameters() if p.requires_grad]
    stats: dict[str, list[float]] = {
        "policy_loss": [],
        "value_loss": [],
        "entropy": [],
        "approx_kl": [],
        "clipfrac": [],
    }
    for _ in range(config.update_epochs):
        # Shuffle the rollout once per epoch; the minibatches are then contiguous slices of it.
        order = torch.randperm(size, generator=generator)
        actor_x, critic_x, actions, old_logprobs, advantages, returns = (
            t[order] for t in (b.actor_x, b.critic_x, b.actions, b.logprobs, b.advantages, b.returns)
        )
        executed = b.executed[order] if b.executed is not None else None
        draws = b.draws[order] if b.draws is not None else None
        for start in range(0, size, minibatch):
            mb = slice(start, start + minibatch)
            rows = order[mb]
            dist = agent.distribution(actor_x[mb])  # once: the bound and smoothness losses read its mean
            new_logprob, entropy = dist.log_prob(actions[mb]).sum(-1), dist.entropy().sum(-1)
            with torch.set_grad_enabled(config.ent_coef != 0):  # no gradient for a term weighted 0
                entropy = entropy.mean()
            log_ratio = new_logprob - old_logprobs[mb]
            ratio = log_ratio.exp()

            # Policy: the clipped surrogate, on advantages normalized within the minibatch.
            mb_adv = advantages[mb]
            mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
            policy_loss = clipped_surrogate(ratio, mb_adv, config.clip_coef)

            # Value: plain regression on the GAE returns.
            value_loss = 0.5 * ((critic(critic_x[mb]) - returns[mb]) ** 2).mean()

            loss = config.vf_coef * value_loss
            if policy:  # the sum in this order, as before the warm-up existed: the same bits, the same runs
                loss = policy_loss - config.ent_coef * entropy + loss
            if executed is not None:
                # On the sample, mean + std x draw: the same action as in the rollout, differentiable in both.
                bounded = dist.mean if draws is None else dist.mean + dist.std * draws[mb]
                gap = bounded - executed[mb]
                bound_loss = gap.pow(2).sum(-1).mean()
                loss = loss + config.bound_coef * bound_loss * policy
                stats.setdefault("bound_loss", []).append(bound_loss.item())
            paired = has_next[rows] if config.smooth_coef else None
            if paired is not None and paired.any():
                pairs = rows[paired]
                now = dist.mean[paired]
                step_change = now - agent.distribution(b.actor_x[pairs + num_envs]).mean
                smooth_loss = step_change.pow(2).sum(-1).mean()
                loss = loss + config.smooth_coef * smooth_loss * policy
                stats.setdefault("smooth_loss", []).append(smooth_loss.item())
            if cloning is not None and policy:
                kept, weight = cloning
                cloning_loss = kept.loss(agent, minibatch, generator)
                loss = loss + weight * cloning_loss
                stats.setdefault("cloning_loss", []).append(cloning_loss.item())
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
            optimizer.step()

            with torch.no_grad():
                stats["policy_loss"].append(float(policy_loss))
                stats["value_loss"].append(float(value_loss))
                stats["entropy"].append(float(entropy))
                stats["approx_kl"].append(float(((ratio - 1) - log_ratio).mean()))
                stats["clipfrac"].append(float(((ratio - 1).abs() > config.clip_coef).float().mean()))
    return {k: float(np.mean(v)) for k, v in stats.items()}


@dataclass
class EpisodeLog:
    """Episodes finished during a rollout (raw, unscaled returns)."""

    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)


def _critic(agent: ModularPolicy) -> Critic:
    """The agent's critic: PPO trains only a policy that has one."""
    if agent.critic is None:
        raise ValueError("PPO trains a policy with a critic: give ModularPolicy a Critic")
    return agent.critic


class PPO:
    """PPO on a native vector env (``autoreset_mode="SameStep"``): rollouts and updates.

    The algorithm owns the optimizer and the reward scaler; the agent owns its networks and
    observation statistics. `state_dict` / `load_state_dict` cover everything a checkpoint needs.
    """

    def __init__(
        self,
        agent: ModularPolicy,
        env: VectorEnv,
        config: PPOConfig,
        total_steps: int,
        seed: int,
        potential: Callable[[dict[str, np.ndarray]], np.ndarray] | None = None,
    ) -> None:
        if config.shaping and potential is None:
            raise ValueError("PPOConfig.shaping needs the task's potential (TaskSpec.potential)")
        self.potential = potential if config.shaping else None
        if env.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ValueError("PPO needs a vector env with autoreset_mode='SameStep' (it reads info['final_obs'])")
        self.critic = _critic(agent)
        if config.noise_correlation and isinstance(env, SplitVectorEnv):  # the same: episode starts come late
            raise ValueError("PPOConfig.noise_correlation needs an env stepped as one batch, not in halves")
        if agent.stateful and isinstance(env, SplitVectorEnv):  # its halves' episode starts reach act too late
            raise ValueError(
                "a base of this policy remembers each world's commands in flight (an S output base on a delayed "
                "robot): train it with env.stepping = batch, not an env stepped in halves"
            )
        if config.bound_coef and agent.stateful:
            raise ValueError("PPOConfig.bound_coef needs stateless output bases (an S base with a delay remembers)")
        self.agent, self.env, self.config = agent, env, config
        self.num_envs = env.num_envs
        self.batch_size = self.num_envs * config.num_steps
        self.iterations = max(1, total_steps // self.batch_size)
        # fused: one kernel for the whole step (measured 2-3x faster than foreach here; README, Measurement notes).
        trainable = [p for p in agent.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(trainable, lr=config.learning_rate, eps=1e-5, fused=True)
        self.reward_scale = RunningReturnScale(self.num_envs, config.gamma)
        self.generator = torch.Generator().manual_seed(seed)  # every draw: sampled actions, minibatch order
        self.iteration = 0
        self.global_step = 0
        self.obs, _ = env.reset(seed=seed)
        agent.reset(np.arange(self.num_envs))
        self._episode_return = np.zeros(self.num_envs)
        self._episode_length = np.zeros(self.num_envs, dtype=np.int64)
        self.noise = CorrelatedNoise(self.num_envs, config.noise_correlation) if config.noise_correlation else None
        self.cloning: KeptCloning | None = None
        """A cloning loss kept in every update while its weight is above 0 (`unn.algorithm.imitation`)."""

    def _critic_x(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        return self.critic.norm(self.critic.inputs(obs))

    @torch.no_grad()
    def collect(self) -> tuple[Batch, EpisodeLog]:
        """One rollout: ``num_steps`` steps of every env, then GAE."""
        cfg, agent, critic = self.config, self.agent, self.critic
        steps: list[Decision] = []
        raw_critic: list[torch.Tensor] = []
        rewards: list[np.ndarray] = []
        dones: list[np.ndarray] = []
        executed: list[torch.Tensor] = []
        log = EpisodeLog()

        def act(obs: dict[str, np.ndarray]) -> np.ndarray:
            # One decision per call: per half of a split env (`unn.envs.workers`), whose halves are
            # consecutive envs, so the decisions still concatenate in (step, env) order.
            steps.append(agent.sample(obs, self.generator, self.noise))
            if cfg.bound_coef:
                step = steps[-1]
                executed.append(agent.executed(obs, step.action if cfg.bound_samples else step.dist.mean))
            return steps[-1].env_action

        # Observation statistics stay fixed during a rollout (so every stored input is normalized
        # alike) and absorb the rollout's raw inputs at its end.
        for obs, (next_obs, reward, terminated, truncated, info) in rollout(self.env, self.obs, cfg.num_steps, act):
            self.obs = next_obs
            raw_critic.append(critic.inputs(obs))
            done = terminated | truncated
            if self.noise is not None:
                self.noise.restart(done)
            r = np.array(reward, dtype=np.float32)  # a copy: the bootstrap below writes into it
            if self.potential is not None:
                r += self._shaping(obs, next_obs, terminated, truncated, info)
            if cfg.scale_rewards:
                r = self.reward_scale(r, done)
            if truncated.any():  # the time limit is not part of the task: bootstrap from V(s_T)
                final = {k: v[truncated] for k, v in info["final_obs"].items()}
                r[truncated] += cfg.gamma * critic(self._critic_x(final)).numpy()
            rewards.append(r)
            dones.append(done)
            if done.any():  # the next obs of these envs starts an episode (SameStep autoreset): bases forget theirs
                agent.reset(np.flatnonzero(done))

            self._episode_return += reward
            self._episode_length += 1
            for k in np.flatnonzero(done):
                log.returns.append(float(self._episode_return[k]))
                log.lengths.append(int(self._episode_length[k]))
                log.successes.append(bool(info["success"][k]))
            self._episode_return[done] = 0.0
            self._episode_length[done] = 0
        self.global_step += self.batch_size
        # The policy and the critic are fixed during the rollout, so the log-probabilities and values
        # only the update needs are computed here, one step's rows at a time (a matmul's batch size
        # can change its last bits: these are the numbers a step-by-step rollout computes).
        logprobs = torch.cat([step.log_prob() for step in steps])
        critic_raw = torch.cat(raw_critic)
        critic_x = critic.norm(critic_raw)  # elementwise: the same as per step
        values = torch.stack([critic(c) for c in critic_x.split(self.num_envs)])
        if cfg.update_statistics:
            agent.update_statistics(torch.cat([step.raw for step in steps]))
        critic.norm.update(critic_raw)

        last_value = critic(self._critic_x(self.obs))
        reward_t = torch.as_tensor(np.stack(rewards))
        done_t = torch.as_tensor(np.stack(dones), dtype=torch.float32)
        advantages = gae(reward_t, values, done_t, last_value, cfg.gamma, cfg.gae_lambda)
        batch = Batch(
            actor_x=torch.cat([step.x for step in steps]),
            critic_x=critic_x,
            actions=torch.cat([step.action for step in steps]),
            logprobs=logprobs,
            advantages=advantages.reshape(-1),
            returns=(advantages + values).reshape(-1),
            values=values,
            rewards=reward_t,
            dones=done_t,
            executed=torch.cat(executed) if executed else None,
            draws=torch.cat([(step.action - step.dist.mean) / step.dist.std for step in steps])
            if cfg.bound_coef and cfg.bound_samples
            else None,
        )
        return batch, log

    def _shaping(
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        terminated: np.ndarray,
        truncated: np.ndarray,
        info: dict[str, Any],
    ) -> np.ndarray:
        """``k * (gamma * phi(s') - phi(s))`` per env; s' is the episode's last state where it ended (the
        autoreset put the next episode's first in ``next_obs``), with phi = 0 after a termination."""
        assert self.potential is not None
        after = np.asarray(self.potential(next_obs), dtype=np.float64)
        if truncated.any():
            final = {k: v[truncated] for k, v in info["final_obs"].items()}
            after[truncated] = self.potential(final)
        after[terminated] = 0.0
        before = np.asarray(self.potential(obs), dtype=np.float64)
        return (self.config.shaping * (self.config.gamma * after - before)).astype(np.float32)

    def iterate(self) -> tuple[dict[str, float], EpisodeLog]:
        """One PPO iteration: anneal, collect, update."""
        if self.config.anneal_lr:
            frac = 1.0 - self.iteration / self.iterations
            self.optimizer.param_groups[0]["lr"] = frac * self.config.learning_rate
        batch, log = self.collect()
        weight = self.cloning.weight_at(self.global_step - self.batch_size) if self.cloning is not None else 0.0
        cloning = (self.cloning, weight) if self.cloning is not None and weight > 0 else None
        policy = self.global_step > self.config.critic_warmup  # global_step: the env steps up to this batch's end
        stats = ppo_update(self.agent, self.optimizer, batch, self.config, self.generator, cloning, policy)
        if self.cloning is not None:  # the same columns in every row of the metrics, after the weight is 0 too
            stats["cloning_weight"] = weight
            stats.setdefault("cloning_loss", math.nan)
        self.iteration += 1
        stats["learning_rate"] = self.optimizer.param_groups[0]["lr"]
        return stats, log

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "agent": self.agent.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "reward_scale": self.reward_scale.state_dict(),
            "generator": self.generator.get_state(),
            "iteration": self.iteration,
            "global_step": self.global_step,
            "episode_return": torch.from_numpy(self._episode_return.copy()),
            "episode_length": torch.from_numpy(self._episode_length.copy()),
            **({"noise": self.noise.state_dict()} if self.noise is not None else {}),
            "base_memory": self.agent.memory_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.agent.load_state_dict(state["agent"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.reward_scale.load_state_dict(state["reward_scale"])
        self.generator.set_state(state["generator"])  # an older checkpoint's "torch_rng" is unused: nothing reads it
        self.iteration = int(state["iteration"])
        self.global_step = int(state["global_step"])
        if "episode_return" in state:  # absent from checkpoints written before episodes were resumable
            self._episode_return = state["episode_return"].numpy().copy()
            self._episode_length = state["episode_length"].numpy().copy()
        if self.noise is not None and "noise" in state:
            self.noise.load_state_dict(state["noise"])
        if "base_memory" in state:  # absent from checkpoints written before bases could remember
            self.agent.load_memory_state(state["base_memory"])
