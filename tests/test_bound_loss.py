"""The bound loss (`PPOConfig.bound_coef`): what the robots carry out of a mean, by hand, and PPO pulling
the mean back to it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import unn  # noqa: F401  (registers the envs)
from unn.algorithm.ppo import PPO, Batch, PPOConfig, ppo_update
from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.bases.interface import INSTRUCTION_SCALE
from unn.bases.self_supervised import SelfSupervisedOutputBase
from unn.policy.agents import Critic, ModularPolicy, baseline
from unn.policy.notice import Notice, NoticeSignature
from unn.robots import preset_arm
from unn.robots.kinematics import bar_jacobian

SIGNATURE = NoticeSignature("unn/Catcher-v1", 0, 1, ("ball_x", "ball_y", "ball_vx", "ball_vy", "contact"))


def notice_agent() -> ModularPolicy:
    arm = preset_arm("arm3")
    return ModularPolicy(Notice(SIGNATURE), [AnalyticalInputBase(arm)], [AnalyticalOutputBase(arm)], Critic(11))


def obs_at(q: list[float]) -> dict[str, np.ndarray]:
    return {"robot": np.array([[*q, 0.0, 0.0, 0.0]], np.float32), "task": np.zeros((1, 5), np.float32)}


def test_a_feasible_instruction_is_carried_out_whole_and_one_past_the_reach_is_cut():
    agent, scale = notice_agent(), np.asarray(INSTRUCTION_SCALE)
    # A regular configuration and a slow twist: arm3's exact inverse gives it back.
    asked = torch.tensor([[0.02, -0.03, 0.05]])
    torch.testing.assert_close(agent.executed(obs_at([0.6, 0.9, -0.7]), asked), asked, atol=1e-5, rtol=0)
    # Stretched straight up (joint 1 at pi/2, the others 0): upwards is past the reach, no joint speed
    # moves the bar there; the bar twist the joint commands make has no upward part.
    q = [np.pi / 2, 0.0, 0.0]
    up = torch.tensor([[0.0, 0.2, 0.0]])
    done = agent.executed(obs_at(q), up)
    assert abs(float(done[0, 1])) < 1e-6
    # ... and it is the twist J(q) qdot of the commands the output base sends, in instruction units.
    commands = agent.outputs[0].joint_actions(up.numpy(), obs_at(q)["robot"])
    twist = bar_jacobian(agent.outputs[0].arm, np.array([q])) @ (commands[0] * agent.outputs[0].arm.max_joint_speed)
    np.testing.assert_allclose(done.numpy()[0], twist[0] / scale, atol=1e-6)


def test_joint_actions_are_carried_out_within_their_range():
    arm = preset_arm("arm3")
    agent = baseline([arm], 11)
    mean = torch.tensor([[1.5, -0.3, -2.0]])
    assert torch.equal(agent.executed(obs_at([0.3, 0.2, 0.1]), mean), torch.tensor([[1.0, -0.3, -1.0]]))


def test_the_bound_loss_alone_pulls_the_mean_to_what_is_carried_out():
    agent = notice_agent()
    x = torch.randn(64, 12)
    with torch.no_grad():
        mean = agent.distribution(x).mean
    executed = mean - 0.3  # as if the arm carried out 0.3 less of every entry
    zeros = torch.zeros(64)
    batch = Batch(x, torch.zeros(64, 11), mean.clone(), zeros, zeros, zeros, zeros[:, None], zeros[:, None],
                  zeros[:, None], executed)  # fmt: skip
    config = PPOConfig(bound_coef=1.0, ent_coef=0.0, update_epochs=5, num_minibatches=1)
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-2)
    stats = ppo_update(agent, optimizer, batch, config, torch.Generator().manual_seed(0))
    with torch.no_grad():
        after = agent.distribution(x).mean
    # zero advantages: the surrogate gives no gradient, only the bound loss moves the mean; it starts at
    # 3 x 0.3^2 = 0.27 (the first step's) and falls over the epochs
    assert 0 < stats["bound_loss"] < 0.27
    assert (after - executed).pow(2).sum(-1).mean() < 0.5 * (mean - executed).pow(2).sum(-1).mean()


def test_bad_bound_coefs_and_bases_that_remember_are_refused():
    with pytest.raises(ValueError, match="PPOConfig.bound_coef must be >= 0"):
        PPOConfig(bound_coef=-1.0)
    arm = preset_arm("arm3")
    delayed = SelfSupervisedOutputBase(arm)
    delayed.latency.fill_(2)
    agent = ModularPolicy(Notice(SIGNATURE), [AnalyticalInputBase(arm)], [delayed], Critic(11))
    env = gym.make_vec("unn/Catcher-v1", num_envs=2, vectorization_mode="vector_entry_point", autoreset_mode="SameStep")
    with pytest.raises(ValueError, match="bound_coef needs stateless output bases"):
        PPO(agent, env, PPOConfig(bound_coef=1.0), 1024, 0)
    with pytest.raises(ValueError, match="would send a second set of commands"):
        agent.executed(obs_at([0.1, 0.2, 0.3]), torch.zeros(1, 3))


def test_ppo_records_the_bound_loss_only_when_it_is_on():
    env = gym.make_vec("unn/Catcher-v1", num_envs=4, vectorization_mode="vector_entry_point", autoreset_mode="SameStep")
    runs = {}
    for coef in (0.0, 1.0):
        torch.manual_seed(0)
        agent = ModularPolicy(
            Notice(SIGNATURE, generator=torch.Generator().manual_seed(1)),
            [AnalyticalInputBase(preset_arm("arm3"))],
            [AnalyticalOutputBase(preset_arm("arm3"))],
            Critic(11, generator=torch.Generator().manual_seed(2)),
        )
        ppo = PPO(agent, env, PPOConfig(num_steps=16, bound_coef=coef), 128, seed=0)
        runs[coef] = ppo.iterate()[0]
    assert "bound_loss" not in runs[0.0] and runs[1.0]["bound_loss"] >= 0


def test_the_bound_loss_on_samples_shrinks_the_spread_only_where_the_noise_is_not_carried_out():
    # Entry 0 of each sample is carried out whole, entries 1 and 2 not at all (as past the arm's reach,
    # where the arm holds still): the loss pulls their spread in, and leaves entry 0's alone.
    agent = notice_agent()
    x = torch.randn(256, 12)
    generator = torch.Generator().manual_seed(3)
    with torch.no_grad():
        dist = agent.distribution(x)
        draws = torch.randn(dist.mean.shape, generator=generator)
        samples = dist.mean + dist.std * draws
    executed = torch.cat([samples[:, :1], dist.mean[:, 1:]], -1)
    zeros = torch.zeros(256)
    batch = Batch(x, torch.zeros(256, 11), samples, zeros, zeros, zeros, zeros[:, None], zeros[:, None],
                  zeros[:, None], executed, draws)  # fmt: skip
    before = agent.notice.log_std.detach().clone()
    config = PPOConfig(bound_coef=1.0, bound_samples=True, ent_coef=0.0, update_epochs=10, num_minibatches=1)
    stats = ppo_update(agent, torch.optim.Adam(agent.parameters(), lr=1e-2), batch, config, torch.Generator())
    change = agent.notice.log_std.detach() - before
    assert stats["bound_loss"] > 0
    # (entry 0's gradient is rounding alone, ~1e-7, which Adam's normalization still turns into tiny steps)
    assert change[1] < -0.05 and change[2] < -0.05 and abs(float(change[0])) < 0.01
    with pytest.raises(ValueError, match="bound_samples bounds the samples with the bound loss: give bound_coef > 0"):
        PPOConfig(bound_samples=True)


def test_a_rollout_keeps_each_samples_draw_and_what_was_carried_out_of_it():
    env = gym.make_vec("unn/Catcher-v1", num_envs=4, vectorization_mode="vector_entry_point", autoreset_mode="SameStep")
    ppo = PPO(notice_agent(), env, PPOConfig(num_steps=8, bound_coef=1.0, bound_samples=True), 64, seed=0)
    batch, _ = ppo.collect()
    samples = batch.actions
    with torch.no_grad():
        dist = ppo.agent.distribution(batch.actor_x)
    torch.testing.assert_close(dist.mean + dist.std * batch.draws, samples, atol=1e-5, rtol=0)
    # Carried out: the samples themselves where feasible, never more than asked past the range.
    assert batch.executed.shape == samples.shape and torch.isfinite(batch.executed).all()
    assert not torch.equal(batch.executed, dist.mean)
