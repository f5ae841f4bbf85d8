"""PPO: numbers against hand-computed answers, truncation vs termination, and a small learning run."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import unn  # noqa: F401
from unn.algorithm.ppo import PPO, CorrelatedNoise, PPOConfig, clipped_surrogate, gae
from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.envs.double_catcher import beam_potential
from unn.envs.physics import VX, VY, X, Y
from unn.evaluation import RandomPolicy, evaluate
from unn.experiments.train import TrainConfig
from unn.policy.agents import Critic, ModularPolicy
from unn.policy.notice import Notice, NoticeSignature
from unn.robots import preset_arm


def test_gae_matches_hand_computation():
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    last = torch.tensor([2.0])
    # delta_2 = 3 + .9 * 2 - 1.5 = 3.3; delta_1 = 2 + .9 * 1.5 - 1 = 2.35; delta_0 = 1 + .9 * 1 - .5 = 1.4
    # A_1 = 2.35 + .72 * 3.3 = 4.726; A_0 = 1.4 + .72 * 4.726 = 4.80272
    adv = gae(rewards, values, torch.zeros(3, 1), last, gamma=0.9, lam=0.8)
    assert torch.allclose(adv[:, 0], torch.tensor([4.80272, 4.726, 3.3]))
    # An episode ending at step 1: nothing flows back across it, and step 1 is not bootstrapped.
    adv = gae(rewards, values, torch.tensor([[0.0], [1.0], [0.0]]), last, gamma=0.9, lam=0.8)
    assert torch.allclose(adv[:, 0], torch.tensor([1.4 + 0.72 * 1.0, 1.0, 3.3]))


def test_gae_is_the_torch_recursion_to_the_bit():
    # gae runs in numpy; the docstring promises torch's float32 numbers (training is reproduced bitwise).
    def torch_gae(rewards, values, dones, last_value, gamma, lam):
        advantages, next_advantage, next_value = torch.zeros_like(rewards), torch.zeros_like(last_value), last_value
        for t in reversed(range(rewards.shape[0])):
            alive = 1.0 - dones[t]
            next_advantage = rewards[t] + gamma * next_value * alive - values[t] + gamma * lam * alive * next_advantage
            advantages[t] = next_advantage
            next_value = values[t]
        return advantages

    g = torch.Generator().manual_seed(0)
    for steps, envs, gamma, lam in ((64, 64, 0.99, 0.95), (7, 3, 0.9, 0.8), (1, 5, 1.0, 1.0), (33, 17, 0.5, 0.0)):
        r, v = torch.randn(steps, envs, generator=g) * 30, torch.randn(steps, envs, generator=g) * 30
        d, last = (torch.rand(steps, envs, generator=g) < 0.1).float(), torch.randn(envs, generator=g)
        assert torch.equal(gae(r, v, d, last, gamma, lam), torch_gae(r, v, d, last, gamma, lam))


def test_clipped_surrogate_by_hand():
    ratio = torch.tensor([0.5, 1.0, 1.5], requires_grad=True)
    # advantages +1: max(-r, -clip(r)) = (-0.5, -1, -1.2) -> mean -0.9
    loss = clipped_surrogate(ratio, torch.ones(3), 0.2)
    assert loss.item() == pytest.approx(-0.9)
    loss.backward()
    # The sample whose ratio is beyond 1 + eps with a positive advantage gets no gradient.
    assert ratio.grad.tolist() == pytest.approx([-1 / 3, -1 / 3, 0.0])
    # advantages -1: max(r, clip(r)) = (0.8, 1, 1.5) -> mean 1.1
    assert clipped_surrogate(ratio, -torch.ones(3), 0.2).item() == pytest.approx(1.1)


def _constant_critic_agent(arm, value: float) -> ModularPolicy:
    signature = NoticeSignature("unn/Catcher-v1", 0, 1, ("ball_x", "ball_y", "ball_vx", "ball_vy", "contact"))
    agent = ModularPolicy(
        Notice(signature), [AnalyticalInputBase(arm)], [AnalyticalOutputBase(arm)], Critic(2 * arm.n_joints + 5)
    )
    last = agent.critic.net[-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.constant_(last.bias, value)
    return agent


def test_truncation_bootstraps_and_termination_does_not():
    arm = preset_arm("arm3")
    env = gym.make_vec(
        "unn/Catcher-v1",
        num_envs=4,
        vectorization_mode="vector_entry_point",
        robot=arm,
        autoreset_mode="SameStep",
        max_episode_steps=5,
    )
    agent = _constant_critic_agent(arm, 7.0)
    config = PPOConfig(num_steps=5, scale_rewards=False)
    ppo = PPO(agent, env, config, total_steps=20, seed=0)
    batch, _ = ppo.collect()
    # The ball starts 2.2 m up or higher: no contact (reward 0) and no fall within 5 steps; step 5 is the time limit.
    assert batch.dones[:4].sum() == 0 and batch.dones[4].tolist() == [1.0] * 4
    assert torch.allclose(batch.rewards[:4], torch.zeros(4, 4))
    assert torch.allclose(batch.rewards[4], torch.full((4,), 0.99 * 7.0))

    # Now drop every ball below the fall height: the first step terminates, with no bootstrap.
    task = env.unwrapped.task
    worlds = np.arange(4)
    task.worlds.set_bodies(worlds, task.ball, np.tile([0.0, 0.1], (4, 1)), np.zeros((4, 2)))
    task._update(task.worlds.read())
    ppo.obs = task.observe()
    batch, _ = ppo.collect()
    assert batch.dones[0].tolist() == [1.0] * 4
    assert torch.allclose(batch.rewards[0], torch.zeros(4))
    assert (task.state[:, task.ball, Y] > 1.0).all()  # the autoreset restarted them
    assert np.isfinite(task.state[:, task.ball, [X, VX, VY]]).all()


@pytest.mark.parametrize("num_envs", [5, 32])
def test_rollout_logprobs_and_values_are_those_of_each_step(num_envs):
    # collect computes them after the rollout; they must be, to the bit, what the policy and the
    # critic give for each step's rows (a matmul over another batch size may differ in the last bits).
    _, ppo = _train_notice(num_envs * 32 * 2, seed=1, num_envs=num_envs)  # two iterations: statistics moved
    batch, _ = ppo.collect()
    with torch.no_grad():
        for t in range(ppo.config.num_steps):
            rows = slice(t * num_envs, (t + 1) * num_envs)
            logprob, _ = ppo.agent.evaluate(batch.actor_x[rows], batch.actions[rows])
            assert torch.equal(batch.logprobs[rows], logprob)
            assert torch.equal(batch.values[t], ppo.agent.critic(batch.critic_x[rows]))
    torch.testing.assert_close(batch.returns, (batch.advantages + batch.values.reshape(-1)))


def test_ppo_config_validation():
    with pytest.raises(ValueError, match="gamma"):
        PPOConfig(gamma=1.5)
    with pytest.raises(ValueError, match="num_minibatches"):
        PPOConfig(num_minibatches=0)


def _train_notice(
    steps: int, seed: int, num_envs: int = 32, config: PPOConfig | None = None, iterations: int = 4
) -> tuple[ModularPolicy, PPO]:
    """A notice trained on the catcher for ``steps`` env steps (negative: ``iterations`` iterations)."""
    generator = torch.Generator().manual_seed(seed)
    arm = preset_arm("arm3")
    env = gym.make_vec(
        "unn/Catcher-v1",
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        robot=arm,
        autoreset_mode="SameStep",
    )
    signature = NoticeSignature("unn/Catcher-v1", 0, 1, env.unwrapped.task.task_obs)
    notice, critic = Notice(signature, generator=generator), Critic(2 * arm.n_joints + 5, generator=generator)
    agent = ModularPolicy(notice, [AnalyticalInputBase(arm)], [AnalyticalOutputBase(arm)], critic)
    config = config or PPOConfig(num_steps=32)
    ppo = PPO(agent, env, config, steps if steps > 0 else 4 * num_envs * config.num_steps, seed)
    while ppo.iteration < iterations if steps < 0 else ppo.iteration < ppo.iterations:
        ppo.iterate()
    return agent, ppo


def test_training_is_deterministic_for_a_seed():
    a, _ = _train_notice(32 * 32 * 3, seed=3)
    b, _ = _train_notice(32 * 32 * 3, seed=3)
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), name


def test_critic_warmup_trains_the_critic_alone_for_its_env_steps():
    batch = 32 * 32  # num_envs x num_steps: one iteration
    untrained, _ = _train_notice(-1, seed=3, iterations=0)
    for warmup, frozen in ((2 * batch, True), (batch, False)):
        agent, ppo = _train_notice(-1, seed=3, config=PPOConfig(num_steps=32, critic_warmup=warmup), iterations=2)
        assert ppo.global_step == 2 * batch
        start, now = untrained.notice.state_dict(), agent.notice.state_dict()
        # The notice's weights move only once the warm-up's env steps are behind; the critic's from the first update.
        moved = [name for name in start if "norm" not in name and not torch.equal(start[name], now[name])]
        assert (moved == []) is frozen, moved
        assert not torch.equal(untrained.critic.state_dict()["net.0.weight"], agent.critic.state_dict()["net.0.weight"])
    with pytest.raises(ValueError, match="PPOConfig.critic_warmup must be a whole number of env steps >= 0, got -1"):
        PPOConfig(critic_warmup=-1)


def test_with_update_statistics_off_the_policys_input_statistics_stay_and_the_critics_learn():
    untrained, _ = _train_notice(-1, seed=3, iterations=0)
    for update, moved in ((False, False), (True, True)):
        agent, _ = _train_notice(-1, seed=3, config=PPOConfig(num_steps=32, update_statistics=update), iterations=2)
        assert torch.equal(untrained.notice.norm.mean, agent.notice.norm.mean) is not moved
        assert not torch.equal(untrained.critic.norm.mean, agent.critic.norm.mean)


@pytest.mark.slow
def test_notice_learns_to_beat_random():
    agent, _ = _train_notice(300_000, seed=0)
    trained = evaluate("unn/Catcher-v1", agent, 128, robot="arm3")
    random = evaluate("unn/Catcher-v1", RandomPolicy(0), 128, robot="arm3")
    # Measured: trained mean return ~7-30 after 300k steps, random ~0.5.
    assert trained.returns.mean() > 4 * random.returns.mean() + 2.0


# ------------------------------------------------------------- correlated exploration noise
def test_correlated_noise_by_hand_and_fresh_at_each_episode():
    noise = CorrelatedNoise(num_envs=2, rho=0.6)
    first = noise(torch.tensor([[1.0], [2.0]]))
    assert first.tolist() == [[1.0], [2.0]]  # the first draw of an episode is the draw itself
    noise.restart(np.array([False, True]))  # env 1's episode ended
    second = noise(torch.tensor([[0.5], [-1.0]]))
    assert second[0, 0].item() == pytest.approx(0.6 * 1.0 + 0.8 * 0.5)  # sqrt(1 - 0.36) = 0.8
    assert second[1, 0].item() == -1.0


def test_correlated_noise_is_standard_normal_with_lag_one_correlation_rho():
    generator, noise = torch.Generator().manual_seed(0), CorrelatedNoise(num_envs=256, rho=0.8)
    draws = []
    for _ in range(400):
        draws.append(noise(torch.randn(256, 2, generator=generator)))
        noise.restart(np.zeros(256, dtype=bool))
    e = torch.stack(draws)  # (T, N, 2)
    assert e.mean().abs() < 0.03 and (e.var() - 1).abs() < 0.03
    lag1 = (e[1:] * e[:-1]).mean() / e.var()
    assert lag1 == pytest.approx(0.8, abs=0.02)


def test_correlated_noise_draws_for_every_env_at_once_and_is_refused_on_halves():
    with pytest.raises(ValueError, match="draws for all 4 envs at once, got 2"):
        CorrelatedNoise(4, 0.5)(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="noise_correlation follows each env's episodes step by step"):
        TrainConfig(env={"stepping": "halves"}, ppo={"noise_correlation": 0.5})


def test_correlated_noise_changes_training_and_white_noise_is_the_default():
    correlated, _ = _train_notice(-1, seed=2, num_envs=4, config=PPOConfig(num_steps=8, noise_correlation=0.9))
    white, ppo = _train_notice(-1, seed=2, num_envs=4, config=PPOConfig(num_steps=8))
    assert ppo.noise is None
    assert not torch.equal(white.state_dict()["notice.log_std"], correlated.state_dict()["notice.log_std"])


def test_noise_correlation_must_be_below_one():
    with pytest.raises(ValueError, match=r"noise_correlation must be in \[0, 1\), got 1.0"):
        PPOConfig(noise_correlation=1.0)


# ------------------------------------------------------------- potential-based reward shaping
def test_the_beam_potential_by_hand():
    def obs(beam, target, held=(1, 1)):
        (bx, by, ba), (tx, ty, ta) = beam, target
        task = [bx, by, np.cos(ba), np.sin(ba), 0, 0, 0, tx, ty, np.cos(ta), np.sin(ta), *held]
        return {"task": np.array([task])}

    at_target = obs((0.1, 0.8, 0.2), (0.1, 0.8, 0.2))
    assert beam_potential(at_target)[0] == pytest.approx(1.1)  # MASK_POSITION + MASK_ANGLE
    assert beam_potential(obs((0.4, 1.2, 0.4), (0.1, 0.8, 0.2)))[0] == pytest.approx(1.1 - 0.5 - 0.2)
    assert beam_potential(obs((0.1, 0.8, 3.0), (0.1, 0.8, -3.0)))[0] == pytest.approx(1.1 - (2 * np.pi - 6.0))
    assert beam_potential(obs((0.1, 2.0, 0.2), (0.1, 0.8, 0.2)))[0] == 0.0  # held, but too far
    assert beam_potential(obs((0.1, 0.8, 0.2), (0.1, 0.8, 0.2), held=(1, 0)))[0] == 0.0  # one bar only


def test_shaping_by_hand_after_a_step_a_termination_and_a_truncation():
    def phi(obs):
        return obs["phi"][:, 0]

    ppo = PPO.__new__(PPO)  # only the shaping arithmetic: no env or agent is needed
    ppo.config, ppo.potential = PPOConfig(gamma=0.5, shaping=2.0), phi
    before, after = {"phi": np.array([[-1.0], [-1.0], [-1.0]])}, {"phi": np.array([[-0.5], [-9.0], [-9.0]])}
    final = {"phi": np.array([[-9.0], [-9.0], [-0.2]])}  # env 2's truncated episode's last state
    terminated, truncated = np.array([False, True, False]), np.array([False, False, True])
    got = ppo._shaping(before, after, terminated, truncated, {"final_obs": final})
    assert got.tolist() == pytest.approx([2 * (0.5 * -0.5 + 1), 2 * (0 + 1), 2 * (0.5 * -0.2 + 1)])


def test_shaping_changes_what_ppo_learns_from_not_the_returns_it_reports():
    def collect(shaping):
        generator = torch.Generator().manual_seed(0)
        robots = (preset_arm("arm3"), preset_arm("arm3"))
        env = gym.make_vec(
            "unn/DoubleCatcher-v1", num_envs=4, vectorization_mode="vector_entry_point", robots=robots,
            autoreset_mode="SameStep",
        )  # fmt: skip
        signature = NoticeSignature("unn/DoubleCatcher-v1", 1, 2, env.unwrapped.task.task_obs)
        critic = Critic(2 * 6 + 13, generator=generator)
        bases = [AnalyticalInputBase(a) for a in robots], [AnalyticalOutputBase(a) for a in robots]
        agent = ModularPolicy(Notice(signature, generator=generator), *bases, critic)
        config = PPOConfig(num_steps=200, scale_rewards=False, shaping=shaping)
        return PPO(agent, env, config, 800, 0, lambda obs: -obs["task"][:, 1]).collect()  # the beam's height

    (plain, plain_log), (shaped, shaped_log) = collect(0.0), collect(5.0)
    assert plain_log.returns and plain_log.returns == shaped_log.returns  # the same episodes, the task's reward
    assert not torch.equal(plain.rewards, shaped.rewards)


def test_shaping_needs_a_task_potential():
    with pytest.raises(ValueError, match="the catcher has no potential for reward shaping"):
        TrainConfig(ppo={"shaping": 1.0})
    assert TrainConfig(env={"task": "double-catcher"}, ppo={"shaping": 1.0}).ppo.shaping == 1.0
