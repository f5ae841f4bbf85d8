"""Agents: the contract every agent kind keeps on both tasks, and which parameters PPO may train."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
import torch

from unn.algorithm.ppo import PPO, PPOConfig
from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.bases.interface import FEATURES
from unn.bases.learned import LearnedInputBase, LearnedOutputBase, RLOutputBase
from unn.envs import CATCHER_ID, DOUBLE_CATCHER_ID
from unn.experiments.train import signature_for
from unn.policy.agents import BaseAgent, BaselineAgent, ModularPolicy, NoticeAgent
from unn.policy.notice import Notice
from unn.robots import ArmSpec, preset_arm

TASKS = {"catcher": (CATCHER_ID, ("arm3",)), "double-catcher": (DOUBLE_CATCHER_ID, ("arm3", "arm4"))}


def make_env(task: str, num_envs: int = 6) -> gym.vector.VectorEnv:
    env_id, robots = TASKS[task]
    kwargs = {"robot": robots[0]} if task == "catcher" else {"robots": robots}
    return gym.make_vec(
        env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode="SameStep", **kwargs
    )


def make_bases(arm: ArmSpec, kind: str, seed: int) -> tuple:
    """Bases of each type, cheaply (B and C barely fitted: the contract does not depend on fit quality)."""
    if kind == "A":
        return AnalyticalInputBase(arm), AnalyticalOutputBase(arm)
    if kind == "B":
        forward, inverse = LearnedInputBase(arm), LearnedOutputBase(arm)
        forward.fit(samples=1000, steps=10, seed=seed)
        inverse.fit(samples=1000, steps=10, seed=seed)
        return forward, inverse
    forward, inverse = AnalyticalInputBase(arm), RLOutputBase(arm, kind)
    if kind == "C":
        inverse.initialize_from_forward_model(forward.features, samples=2000, steps=20, seed=seed)
    return forward, inverse


@dataclass
class Case:
    task: str
    agent: str
    bases: tuple[str, ...]

    @property
    def id(self) -> str:
        return f"{self.task}-{self.agent}-{''.join(self.bases)}"


CASES = [
    Case("catcher", "notice", ("A",)),
    Case("catcher", "notice", ("B",)),
    Case("catcher", "bases", ("C",)),
    Case("catcher", "bases", ("D",)),
    Case("catcher", "baseline", ()),
    Case("double-catcher", "notice", ("A", "A")),
    Case("double-catcher", "notice", ("A", "B")),
    Case("double-catcher", "bases", ("A", "C")),
    Case("double-catcher", "bases", ("C", "D")),
    Case("double-catcher", "baseline", ()),
]


def build(case: Case, env: gym.vector.VectorEnv):
    env_id, robots = TASKS[case.task]
    n_obs = sum(int(np.prod(space.shape)) for space in env.single_observation_space.values())
    if case.agent == "baseline":
        return BaselineAgent(n_obs, env.single_action_space.shape[0])
    arms = [preset_arm(r) for r in robots]
    pairs = [make_bases(arm, kind, seed=k) for k, (arm, kind) in enumerate(zip(arms, case.bases, strict=True))]
    inputs, outputs = [p[0] for p in pairs], [p[1] for p in pairs]
    torch.manual_seed(0)
    notice = Notice(signature_for(env, env_id))
    cls = NoticeAgent if case.agent == "notice" else BaseAgent
    return cls(notice, inputs, outputs, n_obs)


@pytest.fixture(params=CASES, ids=lambda c: c.id)
def setup(request):
    case = request.param
    env = make_env(case.task)
    obs, _ = env.reset(seed=3)
    # A few random steps so that joint speeds and the task state are not all at their start values.
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, *_ = env.step(rng.uniform(-1, 1, (env.num_envs, env.single_action_space.shape[0])).astype(np.float32))
    agent = build(case, env)
    yield case, env, agent, obs
    env.close()


def test_agent_contract(setup):
    case, env, agent, obs = setup
    batch = env.num_envs
    n_actions = env.single_action_space.shape[0]
    joints = [preset_arm(r).n_joints for r in TASKS[case.task][1]]
    n_task = obs["task"].shape[1]

    x = agent.actor_inputs(obs)
    if case.agent == "notice":
        width, dims = len(joints) * len(FEATURES) + n_task, 3 * len(joints)
    elif case.agent == "bases":
        trained = [n for n, kind in zip(joints, case.bases, strict=True) if kind in "CD"]
        width, dims = sum(3 + 2 * n for n in trained), sum(trained)
    else:
        width, dims = sum(2 * n for n in joints) + n_task, n_actions
    assert x.shape == (batch, width) and x.dtype == torch.float32
    assert torch.isfinite(x).all()

    z = agent.normalize(x)
    assert z.shape == x.shape and z.abs().max() <= 10.0
    dist = agent.distribution(z)
    assert dist.mean.shape == (batch, dims) and dist.std.shape == (batch, dims)
    # The initial spread: e^-2 of the instruction range for a notice, e^-0.5 of the joint range otherwise.
    initial = -2.0 if case.agent == "notice" else -0.5
    torch.testing.assert_close(dist.std, torch.full((batch, dims), float(np.exp(initial))))

    # Even far-out samples become valid env actions.
    sample = (5.0 * dist.sample()).numpy()
    actions = agent.env_actions(sample, obs)
    assert actions.shape == (batch, n_actions) == (batch, sum(joints))
    assert actions.dtype == np.float32
    assert env.single_action_space.contains(actions[0])
    assert np.abs(actions).max() <= 1.0 and np.isfinite(actions).all()

    # act is the deterministic policy: the mean through the rest of the pipeline, the same every call.
    a1, a2 = agent.act(obs), agent.act(obs)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(a1, agent.env_actions(dist.mean.detach().numpy(), obs))
    assert a1.shape == (batch, n_actions)
    # normalize(update=False) left the statistics alone.
    torch.testing.assert_close(agent.normalize(x), z)


def test_trainable_parameters_are_exactly_the_learning_part(setup):
    case, env, agent, obs = setup
    trainable = {id(p) for p in agent.parameters() if p.requires_grad}
    expected = {id(p) for p in agent.critic.parameters()}
    if case.agent == "notice":
        expected |= {id(p) for p in agent.notice.parameters()}
    elif case.agent == "bases":
        expected |= {id(p) for b in agent.outputs if isinstance(b, RLOutputBase) for p in b.parameters()}
        assert not any(p.requires_grad for p in agent.notice.parameters())
    else:
        expected |= {id(agent.log_std)} | {id(p) for p in agent.net.parameters()}
    assert trainable == expected
    # Fixed (type B) bases are not parameters of the agent at all, so PPO cannot reach them.
    if case.agent != "baseline":
        for base in agent.inputs + agent.outputs:
            if isinstance(base, (LearnedInputBase, LearnedOutputBase)):
                assert not {id(p) for p in base.parameters()} & {id(p) for p in agent.parameters()}
    # PPO's optimizer holds exactly those.
    ppo = PPO(agent, env, PPOConfig(num_steps=2), total_steps=100, seed=0)
    held = {id(p) for group in ppo.optimizer.param_groups for p in group["params"]}
    assert held == expected

    # A gradient step of the actor's log-likelihood reaches the trainable actor and nothing frozen.
    x = agent.normalize(agent.actor_inputs(obs))
    dist = agent.distribution(x)
    dist.log_prob(dist.mean.detach() + 0.1).sum().backward()
    actor = expected - {id(p) for p in agent.critic.parameters()}
    for p in agent.parameters():
        if id(p) in actor:
            assert p.grad is not None and torch.isfinite(p.grad).all()
        elif not p.requires_grad:
            assert p.grad is None
    if case.agent == "bases":
        assert all(p.grad is None for p in agent.notice.parameters())


@pytest.mark.parametrize("task", TASKS)
def test_modular_policy_on_a_bases_equals_the_notice_agent(task):
    env = make_env(task, num_envs=8)
    obs, _ = env.reset(seed=1)
    agent = build(Case(task, "notice", ("A",) * len(TASKS[task][1])), env)
    with torch.no_grad():  # a notice that has moved away from its near-zero initial output
        agent.notice.net[-1].weight.mul_(100.0)
    agent.notice.norm.update(agent.actor_inputs(obs))
    policy = ModularPolicy(agent.notice, agent.inputs, agent.outputs)
    actions = policy.act(obs)
    np.testing.assert_array_equal(actions, agent.act(obs))
    assert np.abs(actions).max() > 0.05  # not trivially zero
    # The pipeline by hand: the instruction of each robot through its own inverse kinematics.
    s_prime = np.concatenate([b.features(obs[k]) for b, k in zip(agent.inputs, sorted(obs)[:-1], strict=True)], -1)
    s_prime = np.concatenate([s_prime, obs["task"]], -1)
    with torch.no_grad():
        instruction = agent.notice(torch.as_tensor(s_prime, dtype=torch.float32)).numpy()
    by_hand = np.concatenate(
        [
            base.joint_actions(instruction[:, 3 * k : 3 * k + 3], obs[key])
            for k, (base, key) in enumerate(zip(agent.outputs, sorted(obs)[:-1], strict=True))
        ],
        -1,
    )
    np.testing.assert_allclose(actions, by_hand, atol=1e-6)
    env.close()


def test_agents_refuse_the_wrong_number_of_bases():
    env = make_env("double-catcher", num_envs=2)
    arm = preset_arm("arm3")
    notice = Notice(signature_for(env, DOUBLE_CATCHER_ID))
    a_in, a_out = AnalyticalInputBase(arm), AnalyticalOutputBase(arm)
    with pytest.raises(ValueError, match="drives 2 robot"):
        NoticeAgent(notice, [a_in], [a_out], 40)
    with pytest.raises(ValueError, match="drives 2 robot"):
        ModularPolicy(notice, [a_in], [a_out])
    with pytest.raises(ValueError, match="no output base of type C or D"):
        BaseAgent(notice, [a_in, a_in], [a_out, a_out], 40)
    env.close()


@pytest.mark.parametrize("shape", [(256, 4), (64, 3), (32, 6), (7, 5), (1, 3)])
def test_diagonal_gaussian_is_torch_normal_bit_for_bit(shape):
    from torch.distributions import Normal

    from unn.policy.gaussian import DiagonalGaussian

    g = torch.Generator().manual_seed(3)
    mean, log_std = torch.randn(*shape, generator=g), torch.randn(shape[1], generator=g)
    ours, torchs = DiagonalGaussian(mean, log_std), Normal(mean, log_std.exp().expand_as(mean))
    value = torch.randn(*shape, generator=g)
    assert torch.equal(ours.log_prob(value), torchs.log_prob(value))
    assert torch.equal(ours.entropy(), torchs.entropy())
    torch.manual_seed(5)
    drawn = ours.sample()
    torch.manual_seed(5)
    assert torch.equal(drawn, torchs.sample())
    assert torch.equal(
        ours.sample(torch.Generator().manual_seed(6)),
        torch.normal(mean, ours.std, generator=torch.Generator().manual_seed(6)),
    )
    # By hand, one dimension: N(0.5; mean 0, std 1) has log density -0.125 - log(sqrt(2 pi)) = -1.0439385.
    one = DiagonalGaussian(torch.zeros(1, 1), torch.zeros(1))
    assert float(one.log_prob(torch.full((1, 1), 0.5))) == pytest.approx(-1.0439385, abs=1e-6)
    assert float(one.entropy()) == pytest.approx(1.4189385, abs=1e-6)  # 0.5 + 0.5 log(2 pi)
