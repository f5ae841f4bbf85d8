"""The training curriculum: the double-catcher's lifted targets, set through the vector envs and ramped by train()."""

from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch

import unn  # noqa: F401  (registers the envs)
from unn.algorithm.ppo import PPOConfig
from unn.envs.double_catcher import CURRICULUM_LIFT
from unn.envs.tasks import get_task, task_names
from unn.envs.workers import SplitVectorEnv
from unn.experiments.train import EnvConfig, TrainConfig, curriculum_level, train

DC = "unn/DoubleCatcher-v1"


def targets(env: gym.vector.VectorEnv, seed: int, options: dict | None = None) -> np.ndarray:
    env.reset(seed=seed, options=options)
    if isinstance(env.unwrapped, SplitVectorEnv):
        return np.concatenate([s["task"]["target"] for s in env.unwrapped.get_state().values()])
    return env.unwrapped.task.target.copy()


def make(n: int = 6) -> gym.vector.VectorEnv:
    return gym.make_vec(DC, num_envs=n, vectorization_mode="vector_entry_point", robots=("arm3", "arm3"))


def test_level_lifts_drawn_targets_by_its_share_of_the_lift_and_never_presets():
    env = make()
    real = targets(env, seed=3)
    for level in (0.0, 0.5):
        env.unwrapped.set_curriculum(level)
        lifted = targets(env, seed=3)
        np.testing.assert_array_equal(lifted[:, [0, 2]], real[:, [0, 2]])  # same draws, only y moves
        np.testing.assert_allclose(lifted[:, 1] - real[:, 1], (1 - level) * CURRICULUM_LIFT, atol=1e-12)
        presets = {"preset": list(range(6))}
        env.unwrapped.set_curriculum(1.0)
        at_one = targets(env, seed=3, options=presets)
        env.unwrapped.set_curriculum(level)
        np.testing.assert_array_equal(targets(env, seed=3, options=presets), at_one)
    env.unwrapped.set_curriculum(1.0)
    np.testing.assert_array_equal(targets(env, seed=3), real)  # level 1 is the task itself, to the bit


def test_a_split_env_sets_the_level_in_its_worker():
    kwargs = {"robots": ("arm3", "arm3")}
    env = SplitVectorEnv(DC, 4, worker=True, **kwargs)
    try:
        real = targets(env, seed=1)
        env.set_curriculum(0.0)
        np.testing.assert_allclose(targets(env, seed=1)[:, 1] - real[:, 1], CURRICULUM_LIFT, atol=1e-12)
    finally:
        env.close()


def test_bad_levels_and_tasks_without_a_curriculum_are_refused():
    env = make(2)
    for level in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"curriculum level must be in \[0, 1\]"):
            env.unwrapped.set_curriculum(level)
    catcher = gym.make_vec("unn/Catcher-v1", num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError, match="CatcherTask has no curriculum"):
        catcher.unwrapped.set_curriculum(0.5)
    catcher.unwrapped.set_curriculum(1.0)  # the real task is every task's level 1
    with pytest.raises(ValueError, match="the catcher has no curriculum"):
        TrainConfig(curriculum_steps=1000)
    dc = EnvConfig(task="double-catcher")
    with pytest.raises(ValueError, match="curriculum_steps must be"):
        TrainConfig(env=dc, total_steps=100_000, curriculum_steps=200_000)
    with pytest.raises(ValueError, match="curriculum_steps must be"):
        TrainConfig(env=dc, curriculum_steps=-1)


def test_the_level_ramps_linearly_by_hand():
    config = TrainConfig(env=EnvConfig(task="double-catcher"), total_steps=10_000, curriculum_steps=4000)
    assert [curriculum_level(config, s) for s in (0, 1000, 2000, 4000, 9000)] == [0.0, 0.25, 0.5, 1.0, 1.0]
    assert curriculum_level(TrainConfig(), 0) == 1.0


def test_train_ramps_the_level_and_a_resumed_run_draws_the_same_episodes(tmp_path):
    # 4 envs x 32 steps: 128 env steps per iteration, 6 iterations; the level reaches 1 at step 512.
    config = TrainConfig(
        env=EnvConfig(task="double-catcher", num_envs=4),
        ppo=PPOConfig(num_steps=32),
        total_steps=768,
        eval_presets=0,
        curriculum_steps=512,
        checkpoint_every=2,
    )
    train(config, tmp_path / "whole")
    with (tmp_path / "whole" / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [float(r["curriculum"]) for r in rows] == [0.0, 0.25, 0.5, 0.75, 1.0, 1.0]

    def stop_at_256(step, agent, metrics) -> bool:
        return step == 256

    train(config, tmp_path / "cut", callback=stop_at_256)
    train(config, tmp_path / "cut", resume=True)
    assert (tmp_path / "cut" / "metrics.csv").read_bytes() == (tmp_path / "whole" / "metrics.csv").read_bytes()
    whole = torch.load(tmp_path / "whole" / "notice.pt", weights_only=True)["state"]
    cut = torch.load(tmp_path / "cut" / "notice.pt", weights_only=True)["state"]
    assert all(torch.equal(whole[k], cut[k]) for k in whole)


@pytest.mark.parametrize("name", task_names())
def test_every_registered_task_declares_the_curriculum_its_env_has(name):
    # TaskSpec.curriculum lets a config be refused before any env is built; it must say what the env does.
    spec = get_task(name)
    env = gym.make_vec(spec.env_id, num_envs=2, vectorization_mode="vector_entry_point", **spec.env_kwargs())
    assert env.unwrapped.task.has_curriculum == spec.curriculum
    if not spec.curriculum:
        with pytest.raises(ValueError, match="has no curriculum"):
            env.unwrapped.set_curriculum(0.5)
