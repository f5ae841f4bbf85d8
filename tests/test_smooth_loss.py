"""The temporal smoothness loss (`PPOConfig.smooth_coef`, CAPS): which rows pair with their next state, the
loss by hand, and PPO smoothing the mean with it alone."""

from __future__ import annotations

import pytest
import torch

from unn.algorithm.ppo import Batch, PPOConfig, ppo_update
from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.policy.agents import Critic, ModularPolicy
from unn.policy.notice import Notice, NoticeSignature
from unn.robots import preset_arm

SIGNATURE = NoticeSignature("unn/Catcher-v1", 0, 1, ("ball_x", "ball_y", "ball_vx", "ball_vy", "contact"))
T, N = 4, 2  # a rollout of 4 steps in 2 envs


def agent() -> ModularPolicy:
    arm = preset_arm("arm3")
    generator = torch.Generator().manual_seed(3)
    return ModularPolicy(Notice(SIGNATURE, generator=generator), [AnalyticalInputBase(arm)],
                         [AnalyticalOutputBase(arm)], Critic(11, generator=generator))  # fmt: skip


def batch(x: torch.Tensor, dones: torch.Tensor, actions: torch.Tensor) -> Batch:
    zeros = torch.zeros(T * N)
    return Batch(x, torch.zeros(T * N, 11), actions, zeros, zeros, zeros, torch.zeros(T, N), torch.zeros(T, N), dones)


def one_step(policy: ModularPolicy, b: Batch, smooth: float) -> dict[str, float]:
    config = PPOConfig(smooth_coef=smooth, ent_coef=0.0, vf_coef=0.0, update_epochs=1, num_minibatches=1)
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.0)  # lr 0: the loss is read, nothing moves
    return ppo_update(policy, optimizer, b, config, torch.Generator().manual_seed(0))


def test_the_loss_pairs_each_state_with_the_next_of_its_episode_only():
    policy = agent()
    x = torch.randn(T * N, 12)
    dones = torch.zeros(T, N)
    dones[1, 0] = 1  # env 0's episode ends at step 1: its step 2 is another episode's first state
    with torch.no_grad():
        mean = policy.distribution(x).mean
    stats = one_step(policy, batch(x, dones, mean), 1.0)
    # rows are (step, env) flattened: row t * N + e pairs with row (t + 1) * N + e
    pairs = [(t * N + e, (t + 1) * N + e) for t in range(T - 1) for e in range(N) if not (t == 1 and e == 0)]
    by_hand = sum(float((mean[i] - mean[j]).pow(2).sum()) for i, j in pairs) / len(pairs)
    assert len(pairs) == 5 and stats["smooth_loss"] == pytest.approx(by_hand, rel=1e-5)


def test_the_loss_alone_makes_consecutive_means_closer_and_is_off_at_zero():
    policy = agent()
    x = torch.randn(T * N, 12) * 2
    with torch.no_grad():
        mean = policy.distribution(x).mean
    b = batch(x, torch.zeros(T, N), mean.clone())
    assert "smooth_loss" not in one_step(policy, b, 0.0)
    config = PPOConfig(smooth_coef=1.0, ent_coef=0.0, vf_coef=0.0, update_epochs=20, num_minibatches=1)
    stats = ppo_update(policy, torch.optim.SGD(policy.parameters(), lr=0.01), b, config, torch.Generator())
    with torch.no_grad():
        after = policy.distribution(x).mean.reshape(T, N, -1)
    before = mean.reshape(T, N, -1)
    change = lambda m: (m[1:] - m[:-1]).pow(2).sum(-1).mean()  # noqa: E731
    # zero advantages: only the smoothness loss moves the mean
    assert stats["smooth_loss"] > 0 and change(after) < 0.5 * change(before)


def test_a_negative_or_nan_weight_is_refused():
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="PPOConfig.smooth_coef must be >= 0"):
            PPOConfig(smooth_coef=bad)
