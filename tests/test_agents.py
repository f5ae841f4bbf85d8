"""The modular policy: the contract it keeps for every kind of agent on both tasks, where its Gaussian
sits (which parameters PPO may train), its frozen notice run once per step, and old files."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from unn.algorithm.ppo import PPO, PPOConfig, ppo_update
from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.bases.identity import DirectOutput, RawObservation
from unn.bases.interface import FEATURES
from unn.bases.learned import JacobianOutputBase, LearnedInputBase, LearnedOutputBase, RLOutputBase
from unn.cli import main
from unn.envs import CATCHER_ID, DOUBLE_CATCHER_ID
from unn.evaluation import evaluate
from unn.experiments.artifacts import load_policy, run_config
from unn.experiments.run_folder import CHECKPOINT, load_checkpoint, read_checkpoint, read_metrics
from unn.experiments.train import build_agent, make_train_env, signature_for, train
from unn.policy.agents import Critic, ModularPolicy, baseline, baseline_state_of_layout_1
from unn.policy.notice import Notice
from unn.robots import ArmSpec, preset_arm

TASKS = {"catcher": (CATCHER_ID, ("arm3",)), "double-catcher": (DOUBLE_CATCHER_ID, ("arm3", "arm4"))}
LAYOUT_1 = Path(__file__).parent / "data" / "baseline_layout1"
"""A baseline run saved before the baseline was a modular policy (see tests/data/README.md)."""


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
        forward, inverse = LearnedInputBase(arm), JacobianOutputBase(arm)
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
    Case("catcher", "together", ("C",)),
    Case("catcher", "baseline", ()),
    Case("double-catcher", "notice", ("A", "A")),
    Case("double-catcher", "notice", ("A", "B")),
    Case("double-catcher", "bases", ("A", "C")),
    Case("double-catcher", "bases", ("C", "D")),
    Case("double-catcher", "together", ("C", "D")),
    Case("double-catcher", "baseline", ()),
]


def n_obs_of(env: gym.vector.VectorEnv) -> int:
    return sum(int(np.prod(space.shape)) for space in env.single_observation_space.values())


def build(case: Case, env: gym.vector.VectorEnv) -> ModularPolicy:
    env_id, robots = TASKS[case.task]
    arms = [preset_arm(r) for r in robots]
    if case.agent == "baseline":
        return baseline(arms, n_obs_of(env))
    pairs = [make_bases(arm, kind, seed=k) for k, (arm, kind) in enumerate(zip(arms, case.bases, strict=True))]
    inputs, outputs = [p[0] for p in pairs], [p[1] for p in pairs]
    torch.manual_seed(0)
    notice = Notice(signature_for(env, env_id))
    return ModularPolicy(notice, inputs, outputs, Critic(n_obs_of(env)), notice_trained=case.agent != "bases")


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

    step = agent.sample(obs)
    if case.agent == "notice":
        width, dims = len(joints) * len(FEATURES) + n_task, 3 * len(joints)
    elif case.agent == "bases":
        trained = [n for n, kind in zip(joints, case.bases, strict=True) if kind in "CD"]
        width, dims = sum(3 + 2 * n for n in trained), sum(trained)
    elif case.agent == "together":  # the notice's input, then every robot's observation for its base
        width, dims = len(joints) * len(FEATURES) + n_task + sum(2 * n for n in joints), sum(joints)
    else:
        width, dims = sum(2 * n for n in joints) + n_task, n_actions
    assert step.raw.shape == step.x.shape == (batch, width) and step.raw.dtype == torch.float32
    assert torch.isfinite(step.raw).all() and step.x.abs().max() <= 10.0
    assert step.dist.mean.shape == step.action.shape == (batch, dims)
    # The initial spread: e^-2 of the instruction range for a notice, e^-0.5 of the joint range otherwise.
    initial = -2.0 if case.agent == "notice" else -0.5
    torch.testing.assert_close(step.dist.std, torch.full((batch, dims), float(np.exp(initial))))
    assert step.env_action.shape == (batch, n_actions) == (batch, sum(joints))
    assert step.env_action.dtype == np.float32 and env.single_action_space.contains(step.env_action[0])
    # The update re-evaluates the stored sample at the stored input: the rollout's log-probability.
    logprob, entropy = agent.evaluate(step.x, step.action)
    assert torch.equal(logprob, step.log_prob()) and logprob.shape == entropy.shape == (batch,)
    # Sampling left the statistics alone.
    assert torch.equal(agent.normalize(step.raw), step.x)

    # act is the deterministic policy, the same every call, and the stochastic one at zero spread.
    a1, a2 = agent.act(obs), agent.act(obs)
    np.testing.assert_array_equal(a1, a2)
    assert a1.shape == (batch, n_actions) and a1.dtype == np.float32
    with torch.no_grad():
        for part in agent.gaussian_on:
            part.log_std.fill_(-float("inf"))
    np.testing.assert_array_equal(agent.sample(obs).env_action, a1)

    # Even far-out samples become valid env actions.
    with torch.no_grad():
        for part in agent.gaussian_on:
            part.log_std.fill_(3.0)
    far = agent.sample(obs)
    assert far.action.abs().max() > 5.0
    assert np.abs(far.env_action).max() <= 1.0 and np.isfinite(far.env_action).all()


def test_trainable_parameters_are_exactly_the_learning_part(setup):
    case, env, agent, obs = setup
    trainable = {id(p) for p in agent.parameters() if p.requires_grad}
    expected = {id(p) for p in agent.critic.parameters()}
    if case.agent == "bases":  # the Gaussian on the C/D bases, under a frozen notice
        expected |= {id(p) for b in agent.outputs if b.kind in "CD" for p in b.parameters()}
        assert not any(p.requires_grad for p in agent.notice.parameters())
        assert agent.gaussian_on == tuple(b for b in agent.outputs if b.kind in "CD")
    elif case.agent == "together":  # the Gaussian on the bases, the notice trained through them (not its log-std)
        expected |= {id(p) for b in agent.outputs for p in b.parameters()}
        expected |= {id(p) for p in agent.notice.net.parameters()}
        assert not agent.notice.log_std.requires_grad
        assert agent.gaussian_on == tuple(agent.outputs)
    else:  # the Gaussian on the notice (the baseline's network is in its place)
        expected |= {id(p) for p in agent.notice.parameters()}
        assert agent.gaussian_on == (agent.notice,)
    assert trainable == expected
    # Fixed (type B) bases are not parameters of the agent at all, so PPO cannot reach them.
    for base in agent.inputs + agent.outputs:
        if isinstance(base, (LearnedInputBase, LearnedOutputBase, JacobianOutputBase)):
            assert not {id(p) for p in base.parameters()} & {id(p) for p in agent.parameters()}
    # PPO's optimizer holds exactly those.
    ppo = PPO(agent, env, PPOConfig(num_steps=2), total_steps=100, seed=0)
    held = {id(p) for group in ppo.optimizer.param_groups for p in group["params"]}
    assert held == expected

    # A gradient step of the actor's log-likelihood reaches the trainable actor and nothing frozen.
    step = agent.sample(obs)
    logprob, _ = agent.evaluate(step.x, step.dist.mean + 0.1)
    logprob.sum().backward()
    actor = expected - {id(p) for p in agent.critic.parameters()}
    for p in agent.parameters():
        if id(p) in actor:
            assert p.grad is not None and torch.isfinite(p.grad).all()
        elif not p.requires_grad:
            assert p.grad is None
    if case.agent == "bases":
        assert all(p.grad is None for p in agent.notice.parameters())


def test_the_notice_runs_once_per_rollout_step_and_a_frozen_one_not_in_the_update(setup):
    case, env, agent, obs = setup
    calls = []
    agent.notice.net.register_forward_hook(lambda module, args, output: calls.append(args[0].shape[0]))
    ppo = PPO(agent, env, PPOConfig(num_steps=4, num_minibatches=2, update_epochs=3), total_steps=48, seed=0)
    batch, _ = ppo.collect()
    assert calls == [env.num_envs] * 4  # one forward of the whole batch per step
    calls.clear()
    ppo_update(agent, ppo.optimizer, batch, ppo.config, ppo.generator)
    # A trained notice is evaluated on each of the 2 x 3 minibatches; a frozen one is not needed there.
    assert len(calls) == (0 if case.agent == "bases" else 6)
    calls.clear()
    agent.act(obs)
    assert calls == [env.num_envs]


def test_output_bases_say_whether_they_are_trainable():
    arm = preset_arm("arm3")
    fixed = [AnalyticalOutputBase(arm), JacobianOutputBase(arm), LearnedOutputBase(arm), DirectOutput(arm)]
    assert [b.trainable for b in fixed] == [False, False, False, False]
    assert [RLOutputBase(arm, kind).trainable for kind in "CD"] == [True, True]


@pytest.mark.parametrize("task", TASKS)
def test_act_is_the_pipeline_of_eq_6(task):
    env = make_env(task, num_envs=8)
    obs, _ = env.reset(seed=1)
    agent = build(Case(task, "notice", ("A",) * len(TASKS[task][1])), env)
    with torch.no_grad():  # a notice that has moved away from its near-zero initial output
        agent.notice.net[-1].weight.mul_(100.0)
    agent.update_statistics(agent.sample(obs).raw)
    actions = agent.act(obs)
    assert np.abs(actions).max() > 0.05  # not trivially zero
    # A deployed policy (no critic) of the same parts acts the same.
    np.testing.assert_array_equal(ModularPolicy(agent.notice, agent.inputs, agent.outputs).act(obs), actions)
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


def test_the_baseline_is_its_network_on_the_whole_observation():
    env = make_env("double-catcher", num_envs=5)
    obs, _ = env.reset(seed=2)
    agent = build(Case("double-catcher", "baseline", ()), env)
    assert [type(b) for b in agent.inputs + agent.outputs] == [RawObservation] * 2 + [DirectOutput] * 2
    assert agent.notice.output_widths == (3, 4)
    with torch.no_grad():
        agent.notice.net[-1].weight.mul_(300.0)  # outputs beyond [-1, 1]: some clipped
        flat = np.concatenate([obs["robot_0"], obs["robot_1"], obs["task"]], -1)
        by_hand = agent.notice.net(agent.notice.norm(torch.as_tensor(flat))).numpy()
    assert np.abs(by_hand).max() > 1.0
    np.testing.assert_array_equal(agent.act(obs), np.clip(by_hand, -1.0, 1.0))
    env.close()


def test_a_policy_refuses_the_wrong_number_of_bases():
    env = make_env("double-catcher", num_envs=2)
    arm = preset_arm("arm3")
    notice = Notice(signature_for(env, DOUBLE_CATCHER_ID))
    a_in, a_out = AnalyticalInputBase(arm), AnalyticalOutputBase(arm)
    with pytest.raises(ValueError, match="drives 2 robot"):
        ModularPolicy(notice, [a_in], [a_out], Critic(40))
    with pytest.raises(ValueError, match="drives 2 robot"):
        ModularPolicy(notice, [a_in], [a_out])
    with pytest.raises(ValueError, match="PPO trains a policy with a critic"):
        PPO(ModularPolicy(notice, [a_in] * 2, [a_out] * 2), env, PPOConfig(num_steps=2), total_steps=8, seed=0)
    env.close()


# ---------------------------------------------------------------------- files of the old layout
def test_a_baseline_file_of_layout_1_loads_and_wins_what_it_won():
    policy, config = load_policy(LAYOUT_1)
    assert torch.load(LAYOUT_1 / "agent.pt", weights_only=True)["format"] == "unn-baseline/1"
    result = evaluate(config.env_id, policy, 3, num_envs=8, **config.env_kwargs())
    recorded = np.load(LAYOUT_1 / "eval_presets.npz")
    # Returns agree to 1e-10 across kinds of CPU (the file was recorded on an earlier session's machine).
    np.testing.assert_allclose(result.returns, recorded["returns"], rtol=1e-8, atol=0)
    np.testing.assert_array_equal(result.success, recorded["success"])


def test_a_baseline_checkpoint_of_layout_1_resumes(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("config.toml", "metrics.csv"):
        shutil.copy(LAYOUT_1 / name, run)
    shutil.copy(LAYOUT_1 / "checkpoint_512.pt", run / CHECKPOINT)
    config = run_config(run)
    # The checkpoint's networks and optimizer state land where they belong.
    env = make_train_env(config)
    agent = build_agent(config, env, run, None)
    ppo = PPO(agent, env, config.ppo, config.total_steps, config.seed)
    saved = read_checkpoint(run / CHECKPOINT)
    load_checkpoint(saved, ppo, config.seed, run / CHECKPOINT)
    old = baseline_state_of_layout_1(saved["ppo"]["agent"])
    assert "log_std" in saved["ppo"]["agent"] and set(old) == set(agent.state_dict())
    assert all(torch.equal(agent.state_dict()[k], v) for k, v in old.items())
    assert ppo.optimizer.state_dict()["state"][0]["step"] == 5 * 4  # 5 epochs x 4 minibatches of iteration 1
    env.close()
    # And the run continues from it to its end, its new agent file readable.
    train(config, run, resume=True)
    assert [row["step"] for row in read_metrics(run / "metrics.csv")] == [512.0, 1024.0, 1536.0]
    assert torch.load(run / "agent.pt", weights_only=True)["format"] == "unn-baseline/2"
    load_policy(run)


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


# ---------------------------------------------------------------------- a notice trained with its bases
def test_trained_together_the_update_starts_at_the_rollouts_probabilities():
    # The bases' inputs are rebuilt from the notice in the update, so their statistics must stay those of
    # the rollout: PPO's ratio is exactly 1 before the first gradient step, after the statistics moved.
    env = make_env("catcher", num_envs=8)
    agent = build(Case("catcher", "together", ("C",)), env)
    ppo = PPO(agent, env, PPOConfig(num_steps=8), total_steps=64, seed=0)
    norm_before = agent.notice.norm.mean.clone()
    batch, _ = ppo.collect()
    assert not torch.equal(agent.notice.norm.mean, norm_before)  # the notice's statistics did absorb the rollout
    logprob, _ = agent.evaluate(batch.actor_x, batch.actions)
    assert torch.equal(logprob, batch.logprobs)
    env.close()


def test_trained_together_a_gradient_step_moves_the_notices_instructions():
    env = make_env("catcher", num_envs=8)
    obs, _ = env.reset(seed=4)
    agent = build(Case("catcher", "together", ("C",)), env)
    s_prime = agent._notice_inputs(obs)
    before = agent.notice(s_prime)
    step = agent.sample(obs)
    ppo = PPO(agent, env, PPOConfig(num_steps=2), total_steps=16, seed=0)
    logprob, _ = agent.evaluate(step.x, step.dist.mean + 0.5)  # pull every joint action up
    ppo.optimizer.zero_grad()
    (-logprob.sum()).backward()
    ppo.optimizer.step()
    with torch.no_grad():
        assert (agent.notice(s_prime) - before).abs().max() > 1e-4
    env.close()


def test_a_notice_trained_with_its_bases_needs_every_robots_trainable():
    env = make_env("double-catcher", num_envs=2)
    notice = Notice(signature_for(env, DOUBLE_CATCHER_ID))
    (a_in, a_out), (c_in, c_out) = make_bases(preset_arm("arm3"), "A", 0), make_bases(preset_arm("arm4"), "C", 0)
    with pytest.raises(ValueError, match="every output base trainable"):
        ModularPolicy(notice, [a_in, c_in], [a_out, c_out], Critic(40), notice_trained=True)
    with pytest.raises(ValueError, match="needs a trainable output base"):
        ModularPolicy(notice, [a_in, a_in], [a_out, a_out], Critic(40), notice_trained=False)
    env.close()


def test_unn_train_fine_tunes_a_notice_together_with_c_bases(tmp_path):
    given = Path(__file__).parent.parent / "pretrained" / "catcher_arm3_A_study2_s0.pt"
    run = tmp_path / "run"
    result = main(
        ["train", "--agent", "notice", "--notice", str(given), "--bases", "C", "--steps", "4096", "--num-envs", "16"]
        + ["--eval-presets", "4", "--run-dir", str(run)]
    )
    assert result == 0
    trained, start = Notice.load(run / "notice.pt"), Notice.load(given)
    moved = [not torch.equal(a, b) for a, b in zip(trained.net.parameters(), start.net.parameters(), strict=True)]
    assert all(moved) and torch.equal(trained.log_std, start.log_std)  # the notice's own Gaussian is unused
    # The run folder is a deployable policy: the notice through the trained C base.
    policy, config = load_policy(run)
    assert [b.kind for b in policy.outputs] == ["C"] and config.agent == "notice"
    env = make_env("catcher", num_envs=4)
    obs, _ = env.reset(seed=0)
    assert np.isfinite(policy.act(obs)).all()
    env.close()


def test_trained_together_the_gradient_passes_the_bases_saturation_of_an_instruction():
    # A notice trained through A bases asks for more than 1 in some entries (A scales the whole twist down),
    # and so does the C base: the gradient must still reach every entry of the notice's output on those rows.
    env = make_env("catcher", num_envs=16)
    obs, _ = env.reset(seed=0)
    notice = Notice.load(Path(__file__).parent.parent / "pretrained" / "catcher_arm3_A_study2_s0.pt")
    arm = preset_arm("arm3")
    forward, inverse = make_bases(arm, "C", seed=0)
    agent = ModularPolicy(notice, [forward], [inverse], Critic(n_obs_of(env)), notice_trained=True)
    for _ in range(30):
        obs, *_ = env.step(agent.act(obs))
    step = agent.sample(obs)
    with torch.no_grad():
        u = agent.notice(agent._notice_inputs(obs))
    saturated = u.abs().amax(-1) > 1.0
    assert saturated.any()
    logprob, _ = agent.evaluate(step.x[saturated], step.dist.mean[saturated] + 0.3)
    logprob.sum().backward()
    last = agent.notice.net[-1].weight.grad  # one row per instruction entry
    assert (last.abs().sum(-1) > 0).all()
    # The sample's mean is the deterministic action.
    np.testing.assert_array_equal(np.clip(step.dist.mean.numpy(), -1, 1), agent.act(obs))
    env.close()


def test_a_frozen_notice_wrapped_to_train_with_its_bases_trains():
    env = make_env("catcher", num_envs=2)
    notice = Notice(signature_for(env, CATCHER_ID))
    forward, inverse = make_bases(preset_arm("arm3"), "C", seed=0)
    ModularPolicy(notice, [forward], [inverse])  # deployed: the notice frozen under its trainable base
    assert not any(p.requires_grad for p in notice.parameters())
    ModularPolicy(notice, [forward], [inverse], Critic(n_obs_of(env)), notice_trained=True)
    assert all(p.requires_grad for p in notice.net.parameters()) and not notice.log_std.requires_grad
    env.close()
