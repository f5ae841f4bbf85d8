"""The env ids as Gymnasium users meet them: spec time limits, TimeLimit, make_vec, retired ids, RecordVideo."""

from __future__ import annotations

import gymnasium as gym
import imageio  # comes with moviepy (the video extra)
import numpy as np
import pytest
from gymnasium.error import DeprecatedEnv
from gymnasium.wrappers import RecordVideo, TimeLimit

from unn.envs import CATCHER_ID, DOUBLE_CATCHER_ID, MAX_EPISODE_STEPS, RETIRED_IDS, PhysicsConfig

IDS = [CATCHER_ID, DOUBLE_CATCHER_ID]


@pytest.mark.parametrize("env_id", IDS)
def test_spec_registers_the_500_step_limit(env_id):
    assert MAX_EPISODE_STEPS == 500
    assert gym.spec(env_id).max_episode_steps == 500
    env = gym.make(env_id)
    assert isinstance(env, TimeLimit) and env.spec.max_episode_steps == 500
    # The limit is applied once: by TimeLimit, not again inside the env.
    assert env.unwrapped.task.max_episode_steps is None
    vec = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
    assert vec.unwrapped.task.max_episode_steps == 500


@pytest.mark.parametrize("env_id", IDS)
def test_make_max_episode_steps_sets_the_time_limit(env_id):
    env = gym.make(env_id, max_episode_steps=1000)
    assert env.spec.max_episode_steps == 1000
    assert env.unwrapped.task.max_episode_steps is None
    unlimited = gym.make(env_id, max_episode_steps=-1)  # Gymnasium's way to drop the TimeLimit
    assert not isinstance(unlimited, TimeLimit) and unlimited.unwrapped.task.max_episode_steps is None
    vec = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", max_episode_steps=7)
    assert vec.unwrapped.task.max_episode_steps == 7


def floating_catcher(**make_kwargs) -> gym.Env:
    """A catcher without gravity whose ball rests out of the arm's reach: it never terminates."""
    env = gym.make(CATCHER_ID, physics=PhysicsConfig(gravity=0.0), **make_kwargs)
    env.reset(seed=0)
    task = env.unwrapped.task
    task.worlds.set_bodies(np.array([0]), task.ball, task.worlds.offsets[:1] + [[0.0, 2.4]], np.zeros((1, 2)))
    task._update(task.worlds.read())
    return env


def steps_until_done(env: gym.Env, cap: int) -> tuple[int, bool, bool]:
    zero = np.zeros(env.action_space.shape, np.float32)
    for t in range(1, cap + 1):
        _, _, terminated, truncated, _ = env.step(zero)
        if terminated or truncated:
            return t, terminated, truncated
    return cap, False, False


@pytest.mark.parametrize(("limit", "expected"), [(None, 500), (1000, 1000), (37, 37)])
def test_episode_truncates_exactly_at_the_limit(limit, expected):
    env = floating_catcher() if limit is None else floating_catcher(max_episode_steps=limit)
    assert steps_until_done(env, 1200) == (expected, False, True)


def test_no_limit_runs_past_500_steps():
    assert steps_until_done(floating_catcher(max_episode_steps=-1), 600) == (600, False, False)


def test_vector_env_truncates_at_make_vec_limit_once():
    vec = gym.make_vec(
        CATCHER_ID,
        num_envs=2,
        vectorization_mode="vector_entry_point",
        max_episode_steps=5,
        autoreset_mode="SameStep",
        physics=PhysicsConfig(gravity=0.0),
    )
    vec.reset(seed=0)
    flags = [vec.step(np.zeros((2, 3), np.float32))[2:4] for _ in range(10)]
    truncated = np.array([t for _, t in flags])
    terminated = np.array([t for t, _ in flags])
    assert not terminated.any()
    np.testing.assert_array_equal(truncated[:, 0], [False] * 4 + [True] + [False] * 4 + [True])


@pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning")
@pytest.mark.parametrize(("old", "new"), sorted(RETIRED_IDS.items()))
def test_retired_ids_fail_naming_the_new_one(old, new):
    with pytest.raises(DeprecatedEnv, match=f"Please use `{new}` instead"):
        gym.make(old)
    with pytest.raises(DeprecatedEnv, match=f"Please use `{new}` instead"):
        gym.make_vec(old, num_envs=2, vectorization_mode="vector_entry_point")


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "500"])
def test_bad_task_time_limit_is_refused(bad):
    with pytest.raises(ValueError, match="max_episode_steps must be a positive integer or None"):
        gym.make_vec(CATCHER_ID, num_envs=2, vectorization_mode="vector_entry_point", max_episode_steps=bad)


def test_record_video_writes_an_mp4_of_the_episode(tmp_path):
    """Gymnasium's RecordVideo needs moviepy (the ``video`` extra); it then writes every frame."""
    folder = tmp_path / "videos"
    env = RecordVideo(gym.make(CATCHER_ID, render_mode="rgb_array"), str(folder), episode_trigger=lambda _: True)
    env.reset(seed=0)
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.zeros(3, np.float32))
        steps, done = steps + 1, terminated or truncated
    env.close()
    (video,) = folder.glob("*.mp4")
    reader = imageio.get_reader(video)
    frames = [frame for frame in reader]
    assert reader.get_meta_data()["fps"] == 50 and frames[0].shape == (400, 400, 3)
    assert len(frames) == steps + 1  # the reset frame and one per step
