"""The S output base's delay compensation (issue 13): commands in flight, their prediction, episode starts.

By hand: pymunk moves a body with the velocity it had before the substep's constraints are solved,
so a joint whose motor reaches each commanded speed within one substep (arm3's wrist, which carries
only the bar) moves over a control step of m substeps by ``dt/m qdot_before + dt (m-1)/m s u``,
with ``u`` the command arriving and ``s`` the top speed. The predictor assumes ideal motors,
``dt s u`` per step (`datasheet_gains`); over the k steps in flight, ``qdot_before`` of each step
after the first is ``s`` times the previous command, so its error telescopes to exactly
``-(dt/m) (qdot(t) - s u_last)``, with ``u_last`` the newest command in flight.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from unn.algorithm.ppo import PPO, PPOConfig
from unn.bases.files import load_bases, save_bases
from unn.bases.interface import observations_for_inputs
from unn.bases.prediction import CommandsInFlight, datasheet_gains, fit_joint_gains, predicted_joint_state
from unn.bases.self_supervised import (
    BabblingConfig,
    SelfSupervisedInputBase,
    SelfSupervisedOutputBase,
    _joint_steps,
    _worlds_split,
    babble,
    fit_self_supervised_bases,
)
from unn.envs.catcher import CatcherTask
from unn.envs.tasks import CATCHER
from unn.envs.workers import SplitVectorEnv
from unn.experiments.train import (
    TrainConfig,
    TrainingInterrupted,
    _evaluation_during_training,
    observation_size,
    signature_for,
    train,
)
from unn.export.graph import check_exportable
from unn.files import atomic_torch_save, read_torch_file
from unn.policy.agents import Critic, ModularPolicy
from unn.policy.notice import Notice
from unn.robots.changes import RobotChange
from unn.robots.spec import preset_arm

ARM3 = preset_arm("arm3")
DT, TOP = 0.02, ARM3.max_joint_speed
WRIST = 2


def delayed_base(k: int) -> SelfSupervisedOutputBase:
    """An S output base told a latency of k steps, with the datasheet's gains (its network unfitted)."""
    base = SelfSupervisedOutputBase(ARM3)
    base.latency.fill_(k)
    return base


def smooth_commands(steps: int) -> np.ndarray:
    """Joint commands starting from rest, at most 0.3 of the top speed, changing by <= 0.04 per step."""
    t = np.arange(steps)[:, None]
    return (0.3 * np.sin(2 * np.pi * t / 50) * np.array([1.0, -0.8, 0.6])).astype(np.float32)


# ---------------------------------------------------------------------- the prediction, by hand
@pytest.mark.parametrize("k", [1, 2, 3])
def test_the_predicted_joint_state_after_k_steps_is_the_true_one_by_hand(k):
    """On a robot delayed by k steps, the base's prediction of the joint angles k steps ahead (made from the
    observation and its own memory of the commands in flight) misses the wrist's true angle by exactly the
    hand-derived first-substep term (module docstring), within float32 rounding of the two observed angles
    (2 x pi x 2^-24 = 4e-7 rad, 1e-6 allowed); the whole arm's prediction misses by under a fifth of the
    motion in flight (the shoulder and elbow motors, loaded by the links above them, lag their commands by
    up to 0.2 rad/s)."""
    task = CatcherTask("arm3", 1, None, change=RobotChange(delay=k))
    task.reset_worlds(np.arange(1), [5], np.random.default_rng(0))
    m = task.physics.substeps
    base = delayed_base(k)
    base.memory.reset(np.arange(1))
    commands = smooth_commands(60)
    observed, predicted, last_sent = [], [], []
    for u in commands:
        obs = task.observe()["robot"]
        observed.append(obs[0].astype(np.float64))
        predicted.append(base.predicted_observation(obs)[0])
        last_sent.append(base.memory.commands[0, -1].copy())
        base.memory.send(u[None])  # what joint_actions does with the commands it returns
        task.step(u[None].astype(np.float64))
        np.testing.assert_array_equal(base.memory.commands, task.command_history[:, 1:])  # exactly what is in flight
    observed, predicted, last_sent = np.array(observed), np.array(predicted), np.array(last_sent)
    q, qdot, q_predicted = observed[:, :3], observed[:, 3:], predicted[:, :3]
    error = q_predicted[:-k] - q[k:]
    hand = -(DT / m) * (qdot[:-k] - TOP * last_sent[:-k])
    np.testing.assert_allclose(error[:, WRIST], hand[:, WRIST], rtol=0, atol=1e-6)
    assert np.abs(hand[:, WRIST]).max() > 1e-4  # the term is there, and the test would see it missed
    in_flight = np.abs(q[k:] - q[:-k])  # what not predicting at all would miss
    late = slice(10, None)  # after the start from rest, where every joint's motion is a few steps old
    assert np.abs(error[late]).max() < 0.2 * in_flight[late].max()
    # The predicted speed is the newest command's, at the datasheet's top speed.
    np.testing.assert_allclose(predicted[:, 3:], TOP * last_sent, rtol=0, atol=1e-12)


def test_a_k_step_memory_sends_oldest_first_and_forgets_worlds_that_restart():
    memory = CommandsInFlight(2, 3)
    for value in (1.0, 2.0, 3.0):
        memory.send(np.full((2, 3), value))
    np.testing.assert_array_equal(memory.pending(2)[:, :, 0], [[2.0, 3.0], [2.0, 3.0]])
    memory.reset(np.array([1]))
    np.testing.assert_array_equal(memory.pending(2)[:, :, 0], [[2.0, 3.0], [0.0, 0.0]])
    memory.reset(np.array([0]))  # world 0 alone restarts; world 1 keeps its commands
    memory.send(np.full((2, 3), 4.0))
    np.testing.assert_array_equal(memory.pending(2)[:, :, 0], [[0.0, 4.0], [0.0, 4.0]])
    np.testing.assert_array_equal(memory.pending(1), np.zeros((1, 2, 3)))  # another batch: a new one, empty
    memory.send(np.ones((1, 3)))
    memory.reset(np.arange(5))  # a larger batch comes
    np.testing.assert_array_equal(memory.pending(5), np.zeros((5, 2, 3)))
    memory.send(np.ones((5, 3)))
    other = CommandsInFlight(2, 3)
    other.load_state_dict(memory.state_dict())
    np.testing.assert_array_equal(other.commands, memory.commands)
    with pytest.raises(ValueError, match="do not fit a memory of 3 step"):
        CommandsInFlight(3, 3).load_state_dict(memory.state_dict())
    idle = CommandsInFlight(0, 3)  # no delay: nothing to remember
    idle.reset(np.arange(4))
    idle.send(np.ones((4, 3)))
    assert not idle.active and idle.commands is None


def test_the_fitted_gains_of_the_wrist_are_the_hand_derived_ones():
    """Regressed on babbling, the wrist's angle gain is ``dt s ((m-1)/m + rho/m)``: its first substep moves at
    the previous command's speed, which correlates with the new one by rho = exp(-dt / 0.3 s) = 0.936 (the
    Ornstein-Uhlenbeck commands' time constant), so b / (dt s) = 0.984; its speed gain is s (it reaches the
    command within the step). The mirroring at the joint limits and the clipping at full speed decorrelate a
    little: 0.02 allowed."""
    log = babble(ARM3, RobotChange(delay=2), BabblingConfig(samples=4096, num_envs=32))
    train_worlds, _ = _worlds_split(log)
    b, d = fit_joint_gains(*_joint_steps(log, 2, train_worlds))
    m = 4  # arm3's substeps
    rho = np.exp(-DT / 0.3)
    assert b[WRIST] / (DT * TOP) == pytest.approx((m - 1) / m + rho / m, abs=0.02)
    assert d[WRIST] / TOP == pytest.approx(1.0, abs=0.02)


# ---------------------------------------------------------------------- no delay: as before, bit for bit
@pytest.fixture(scope="module")
def unchanged_bases():
    forward, inverse, _ = fit_self_supervised_bases(ARM3, None, BabblingConfig(samples=2048, num_envs=32), 200)
    return forward, inverse


def test_with_no_delay_the_s_policy_acts_exactly_as_the_stateless_pipeline(unchanged_bases):
    """Latency 0: the base keeps no memory, the input base sees the observation itself, and every action of a
    rollout is, bit for bit, what the stateless pipeline (features -> notice -> inverse kinematics) computes."""
    forward, inverse = unchanged_bases
    assert int(inverse.latency) == 0 and not inverse.memory.active
    notice = Notice.load("pretrained/catcher_arm3_A_s0.pt")
    policy = ModularPolicy(notice, [forward], [inverse])
    assert not policy.stateful and policy.memory_state() == {}
    env = gym.make_vec(CATCHER.env_id, num_envs=8, vectorization_mode="vector_entry_point", robot=ARM3)
    obs, _ = env.reset(seed=3)
    policy.reset(np.arange(8))
    for t in range(60):
        assert inverse.predicted_observation(obs["robot"]) is obs["robot"]
        with torch.no_grad():
            s_prime = np.concatenate([forward.features(obs["robot"]), obs["task"]], axis=-1)
            u = notice(torch.as_tensor(s_prime, dtype=torch.float32)).numpy()
        stateless = inverse.inverse.joint_actions(u, obs["robot"]).astype(np.float32)
        action = policy.act(obs)
        np.testing.assert_array_equal(action, stateless)
        if t % 7 == 0:
            policy.reset(np.array([t % 8]))  # a no-op without memory
        obs, *_ = env.step(action)
    env.close()


# ---------------------------------------------------------------------- episodes, files, checkpoints, export
def delayed_policy(k: int, env: gym.vector.VectorEnv) -> ModularPolicy:
    notice = Notice(signature_for(env, CATCHER.env_id), generator=torch.Generator().manual_seed(0))
    critic = Critic(observation_size(env), generator=torch.Generator().manual_seed(1))
    return ModularPolicy(notice, [SelfSupervisedInputBase(ARM3)], [delayed_base(k)], critic)


def test_ppo_rollouts_keep_the_memory_equal_to_the_commands_in_flight_across_episode_starts():
    """Episodes of 5 steps in a rollout of 11: the base forgets a world's commands when its episode restarts,
    as the env does, so its memory is the env's commands in flight after every step."""
    env = gym.make_vec(
        CATCHER.env_id, num_envs=4, vectorization_mode="vector_entry_point", autoreset_mode="SameStep",
        robot=ARM3, change=RobotChange(delay=2), max_episode_steps=5,
    )  # fmt: skip
    agent = delayed_policy(2, env)
    ppo = PPO(agent, env, PPOConfig(num_steps=11), 11 * 4, seed=0)
    memory, task = agent.outputs[0].memory, env.unwrapped.task
    batch, log = ppo.collect()
    assert len(log.lengths) == 8 and batch.dones.sum() == 8  # two restarts per world
    np.testing.assert_array_equal(memory.commands, task.command_history[:, 1:])
    # 11 = 2 x 5 + 1: one command since the last restart; the older slot is empty, not the last episode's.
    np.testing.assert_array_equal(memory.commands[:, 0], 0.0)
    assert (memory.commands[:, 1] != 0).any()
    env.close()


def test_a_stateful_policy_refuses_an_env_stepped_in_halves():
    env = SplitVectorEnv(CATCHER.env_id, 4, robot=ARM3, change=RobotChange(delay=2))
    try:
        with pytest.raises(ValueError, match="train it with env.stepping = batch"):
            PPO(delayed_policy(2, env), env, PPOConfig(num_steps=8), 32, seed=0)
    finally:
        env.close()


def test_a_resumed_training_through_delayed_s_bases_equals_the_uninterrupted_one(tmp_path):
    """The commands in flight are episode state: a checkpoint keeps them, so a resumed run computes the same
    numbers (the env's own in-flight commands are in its state already)."""
    change = tmp_path / "delay.toml"
    change.write_text("[change]\ndelay = 2\n")
    config = TrainConfig(
        agent="notice", total_steps=9 * 64, eval_presets=0, checkpoint_every=3,
        env={"robots": ("arm3",), "num_envs": 4, "change": (str(change),)},
        bases={"types": ("S",), "babble_samples": 4096, "babble_fit_steps": 50},
        ppo={"num_steps": 16},
    )  # fmt: skip
    train(config, tmp_path / "a")
    _, _, output = load_bases(tmp_path / "a" / "bases_0.pt", ARM3)
    assert int(output.latency) == 2 and output.memory.active  # the file's base remembers its delay

    def stop(step: int, total: int) -> None:
        if step == 5 * 64:
            raise KeyboardInterrupt

    with pytest.raises(TrainingInterrupted):
        train(config, tmp_path / "b", progress=stop)
    train(config, tmp_path / "b", resume=True)
    assert (tmp_path / "a" / "metrics.csv").read_text() == (tmp_path / "b" / "metrics.csv").read_text()


def test_an_s_base_file_of_before_the_gains_loads_with_the_datasheet_s(tmp_path):
    base = delayed_base(2)
    base.joint_gains.mul_(0.5)
    path = save_bases(tmp_path / "bases.pt", ARM3, SelfSupervisedInputBase(ARM3), base)
    _, _, loaded = load_bases(path, ARM3)
    np.testing.assert_array_equal(loaded.joint_gains.numpy(), 0.5 * datasheet_gains(3, DT, TOP))
    assert int(loaded.latency) == 2
    payload = read_torch_file(path, "bases")
    del payload["output"]["state"]["joint_gains"]
    atomic_torch_save(payload, path)
    _, _, old = load_bases(path, ARM3)
    np.testing.assert_array_equal(old.joint_gains.numpy(), datasheet_gains(3, DT, TOP))


def test_onnx_export_refuses_a_base_that_remembers_its_commands():
    env = gym.make_vec(CATCHER.env_id, num_envs=1, vectorization_mode="vector_entry_point", robot=ARM3)
    with pytest.raises(ValueError, match="output base of arm3 remembers each world's commands in flight"):
        check_exportable(delayed_policy(2, env), ["arm3"])
    env.close()


def test_predicted_joint_state_by_hand():
    gains = np.array([[0.06, 0.03], [3.0, 1.5]])
    q, qdot = np.array([[0.1, -0.2]]), np.array([[9.0, 9.0]])
    pending = np.array([[[1.0, 0.5], [-0.5, 1.0]]])
    q_next, qdot_next = predicted_joint_state(gains, q, qdot, pending)
    np.testing.assert_allclose(q_next, [[0.1 + 0.06 * 0.5, -0.2 + 0.03 * 1.5]])
    np.testing.assert_allclose(qdot_next, [[-1.5, 1.5]])


def test_an_evaluation_during_training_leaves_training_s_commands_in_flight(tmp_path):
    """An evaluation runs its own episodes through the same bases: training's memory comes back after it."""
    env = gym.make_vec(
        CATCHER.env_id, num_envs=4, vectorization_mode="vector_entry_point", autoreset_mode="SameStep",
        robot=ARM3, change=RobotChange(delay=2),
    )  # fmt: skip
    agent = delayed_policy(2, env)
    ppo = PPO(agent, env, PPOConfig(num_steps=8), 4 * 8 * 4, seed=0)
    ppo.collect()
    ppo.global_step, ppo.iteration = 32, 1  # an eval_every of 32 is due here, before the last iteration
    before = agent.outputs[0].memory.commands.copy()
    assert (before != 0).any()
    change = tmp_path / "delay.toml"
    change.write_text("[change]\ndelay = 2\n")
    config = TrainConfig(
        total_steps=4 * 8 * 4, eval_presets=4, eval_every=32,
        env={"num_envs": 4, "change": (str(change),)}, ppo={"num_steps": 8},
    )  # fmt: skip
    row = _evaluation_during_training(config, agent, ppo)
    assert row["eval_successes"] == row["eval_successes"]  # an evaluation ran (not NaN)
    np.testing.assert_array_equal(agent.outputs[0].memory.commands, before)
    env.close()


def test_a_pair_of_s_bases_with_one_arm_delayed_shows_the_notice_both_arms_present():
    # The S base says how far its prediction looks (its latency), so a pair's views are kept in step
    # (`observations_for_inputs`): README, 26 -> 79 of 200 double-catcher presets with one arm delayed.
    delayed, prompt = delayed_base(2), delayed_base(0)
    np.testing.assert_array_equal(delayed.view_lags(3), [2, 2, 2])
    obs = np.tile(np.array([[0.1, -0.2, 0.3, 1.0, 2.0, 3.0]]), (3, 1))
    delayed.memory.reset(np.arange(3))
    delayed.memory.send(np.full((3, 3), 0.5))
    assert not np.array_equal(delayed.predicted_observation(obs), obs)
    views = observations_for_inputs([delayed, prompt], [obs, obs])
    assert all(np.array_equal(view, obs) for view in views)
    views = observations_for_inputs([delayed, delayed_base(2)], [obs, obs])
    np.testing.assert_array_equal(views[0], delayed.predicted_observation(obs))
