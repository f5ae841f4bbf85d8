"""The double-catcher env: Gymnasium contract, determinism, vector = single, reward, oracle."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import unn  # noqa: F401  (registers the envs)
from unn.control.double_oracle import DoubleCatcherOracle
from unn.envs import presets as P
from unn.envs.double_catcher import (
    BAR_RADIUS,
    BEAM_RADIUS,
    D_MIN,
    DoubleCatcherEnv,
    DoubleCatcherTask,
    double_catcher_reward,
    segment_distance,
    touches_beam,
)
from unn.evaluation import ZeroPolicy, evaluate

ENV_ID = "unn/DoubleCatcher-v1"


@pytest.mark.parametrize("robots", [("arm3", "arm3"), ("arm3", "arm4"), ("arm5", "arm6")])
def test_env_checker(robots):
    env = gym.make(ENV_ID, robots=robots)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    n0, n1 = (int(robot[-1]) for robot in robots)
    assert obs["robot_0"].shape == (2 * n0,) and obs["robot_1"].shape == (2 * n1,)
    assert obs["task"].shape == (13,)
    assert env.action_space.shape == (n0 + n1,)


@pytest.mark.parametrize(
    ("robots", "expected"), [(("arm3", "arm3"), (4, 10)), (("arm3", "arm4"), (6, 14)), (("arm6", "arm3"), (8, 20))]
)
def test_physics_follows_the_longer_arm(robots, expected):
    # Both arms share each world's space, so the space is stepped as the longer chain needs.
    task = gym.make(ENV_ID, robots=robots).unwrapped.task
    assert (task.physics.substeps, task.physics.iterations) == expected
    assert {space.iterations for space in task.worlds.spaces} == {expected[1]}


def test_render_is_an_image():
    env = gym.make(ENV_ID, robots=("arm3", "arm4"), render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8 and frame.std() > 0


def rollout(env, actions, **reset):
    obs, _ = env.reset(**reset)
    out = [obs]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, info["held"]))
        if terminated or truncated:
            break
    return out


def test_same_seed_same_rollout():
    actions = np.random.default_rng(1).uniform(-1, 1, (80, 7))
    a = rollout(gym.make(ENV_ID, robots=("arm3", "arm4")), actions, seed=3)
    b = rollout(gym.make(ENV_ID, robots=("arm3", "arm4")), actions, seed=3)
    assert len(a) == len(b)
    for x, y in zip(a[1:], b[1:], strict=True):
        for key in x[0]:
            np.testing.assert_array_equal(x[0][key], y[0][key])
        assert x[1:] == y[1:]


def test_presets_share_beam_and_target_across_robots():
    tasks = [DoubleCatcherTask(robots) for robots in [("arm3", "arm3"), ("arm5", "arm6")]]
    rng = np.random.default_rng(0)
    for task in tasks:
        task.reset_worlds(np.arange(1), [17], rng)
    obs = [task.observe()["task"] for task in tasks]
    np.testing.assert_array_equal(obs[0][:, :11], obs[1][:, :11])
    beam, target = P.double_catcher_start(17)
    np.testing.assert_allclose(tasks[0].target[0], target)
    np.testing.assert_allclose(obs[0][0, :2], beam[:2], atol=1e-6)


@pytest.mark.parametrize("presets", [[5, 0, 9], [0, 5, 9], [9, 5, 0]])
def test_vector_env_equals_single_env(presets):
    """Every sub-env of the vector env computes what a single env computes, bit for bit."""
    robots = ("arm3", "arm4")
    actions = np.random.default_rng(2).uniform(-1, 1, (60, len(presets), 7)).astype(np.float32)
    vec = gym.make_vec(
        ENV_ID, num_envs=len(presets), vectorization_mode="vector_entry_point", autoreset_mode="Disabled", robots=robots
    )
    vobs, _ = vec.reset(options={"preset": presets})
    vec_steps = [vec.step(a) for a in actions]
    for k, preset in enumerate(presets):
        same = np.testing.assert_array_equal
        env = gym.make(ENV_ID, robots=robots)
        obs, _ = env.reset(options={"preset": preset})
        for key in obs:
            same(obs[key], vobs[key][k])
        for t in range(len(actions)):
            obs, reward, terminated, _, _ = env.step(actions[t, k])
            v_obs, v_reward, v_terminated, _, _ = vec_steps[t]
            for key in obs:
                same(obs[key], v_obs[key][k])
            same(reward, v_reward[k])
            assert terminated == v_terminated[k]
            if terminated:
                break


def test_nan_action_raises():
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape)
    action[2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(action)


def test_bad_robots_raise():
    with pytest.raises(ValueError, match="pair"):
        DoubleCatcherEnv(robots="arm3")


def test_segment_distance_by_hand():
    z = np.zeros((1, 2))
    seg = lambda *p: np.array([p], dtype=float)  # noqa: E731
    # Parallel, 0.3 apart; crossing; end point to interior.
    assert segment_distance(seg(0, 0), seg(1, 0), seg(0, 0.3), seg(1, 0.3))[0] == pytest.approx(0.3)
    assert segment_distance(seg(-1, 0), seg(1, 0), seg(0, -1), seg(0, 1))[0] == 0.0
    assert segment_distance(z, seg(1, 0), seg(2, 0), seg(3, 1))[0] == pytest.approx(1.0)


def test_reward_formula_by_hand():
    beam = np.array([[0.1, 0.9, 0.2], [0.1, 0.9, 0.2], [0.0, 0.8, 0.0], [0.0, 0.0, 0.0]])
    target = np.array([[0.1, 0.6, 0.0], [0.1, 0.6, 0.0], [0.0, 0.8, 0.01], [0.0, 0.6, 0.0]])
    c0 = np.array([True, False, True, True])
    c1 = np.array([True, True, True, True])
    reward = double_catcher_reward(c0, c1, beam, target)
    # d_pos = 0.3, d_ori = 0.2 -> 1 / 0.5; one contact lost -> 0; at the target -> 1 / D_MIN;
    # 0.6 m away -> masked.
    np.testing.assert_allclose(reward, [2.0, 0.0, 1 / D_MIN, 0.0])
    assert np.isfinite(reward).all() and reward.max() <= 1 / D_MIN


def test_beam_resting_on_a_bar_counts_as_contact():
    bar = np.array([[-0.25, 0.9, 1.0, 0.0]])  # centre and direction of a level bar
    resting = np.array([[0.0, 0.9 + BAR_RADIUS + BEAM_RADIUS, 0.0]])  # surfaces touching
    above = np.array([[0.0, 0.9 + BAR_RADIUS + BEAM_RADIUS + 0.01, 0.0]])  # 1 cm gap > 5 mm tolerance
    assert touches_beam(bar, resting)[0] and not touches_beam(bar, above)[0]
    on_bar_end = np.array([[0.1 - 0.25 + 0.4, 0.9 + BEAM_RADIUS + 0.015, 0.0]])
    assert touches_beam(bar, on_bar_end)[0]


def test_rollout_reward_is_finite_and_consistent():
    env = gym.make(ENV_ID, robots=("arm3", "arm3"))
    oracle = DoubleCatcherOracle(("arm3", "arm3"))
    obs, _ = env.reset(options={"preset": 1})
    oracle.reset(np.arange(1))
    task = env.unwrapped.task
    for _ in range(150):
        action = oracle.act({k: v[None] for k, v in obs.items()})[0]
        obs, reward, terminated, truncated, info = env.step(action)
        expected = double_catcher_reward(task.contact[0], task.contact[1], task.beam_pose, task.target)[0]
        assert np.isfinite(reward) and reward == pytest.approx(expected)
        assert obs["task"][11] == info["contact_0"] and obs["task"][12] == info["contact_1"]
        if terminated:
            break


def test_oracle_beats_zero_policy():
    robots = ("arm3", "arm4")
    oracle = evaluate(ENV_ID, DoubleCatcherOracle(robots), presets=64, num_envs=64, robots=robots)
    zero = evaluate(ENV_ID, ZeroPolicy(), presets=64, num_envs=64, robots=robots)
    # Measured on these 64 presets: oracle 60/64 (0.94, mean return 8259), zero 0/64 (mean
    # return 62); on all 1500, oracle 0.884 and zero 0.
    assert zero.success_rate <= 0.05
    assert oracle.success_rate >= 0.8
    assert oracle.returns.mean() > 50 * max(zero.returns.mean(), 1.0)


def test_oracle_is_batch_independent():
    """The oracle's choices do not depend on the other sub-envs of its batch."""
    robots = ("arm3", "arm3")
    presets = [3, 11, 7]
    batched = evaluate(ENV_ID, DoubleCatcherOracle(robots), presets=presets, num_envs=3, robots=robots)
    single = evaluate(ENV_ID, DoubleCatcherOracle(robots), presets=presets, num_envs=1, robots=robots)
    np.testing.assert_array_equal(batched.success, single.success)
    np.testing.assert_allclose(batched.returns, single.returns)


@pytest.mark.slow
def test_oracle_succeeds_on_most_presets():
    robots = ("arm3", "arm3")
    result = evaluate(ENV_ID, DoubleCatcherOracle(robots), robots=robots)
    assert result.presets.size == P.DOUBLE_CATCHER_PRESETS
    # Measured: 1207 / 1500 = 0.805 (and 0.884 for arm3 + arm4); a small margin below it.
    assert result.success_rate > 0.78
