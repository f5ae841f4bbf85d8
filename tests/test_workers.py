"""The split vector env (unn.envs.workers): the same numbers with and without the worker process,
checkpoints, errors, and a worker that never outlives its learner."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest

from unn.algorithm.ppo import PPOConfig
from unn.envs import CATCHER_ID, DOUBLE_CATCHER_ID
from unn.envs.workers import SplitVectorEnv
from unn.experiments.train import EnvConfig, TrainConfig, train


def random_actions(n: int, width: int, steps: int) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    return [rng.uniform(-1, 1, (n, width)).astype(np.float32) for _ in range(steps)]


def assert_same_steps(a: tuple, b: tuple) -> None:
    """Two vector-env step results, equal to the bit (observations, rewards, flags, infos, final obs)."""
    (obs_a, *arrays_a, info_a), (obs_b, *arrays_b, info_b) = a, b
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
    for x, y in zip(arrays_a, arrays_b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert sorted(info_a) == sorted(info_b)
    for key, value in info_a.items():
        if isinstance(value, dict):
            for k in value:
                np.testing.assert_array_equal(value[k], info_b[key][k])
        else:
            np.testing.assert_array_equal(value, info_b[key])


def test_each_half_is_the_native_vector_env_of_its_worlds_seeded_by_its_child_seed():
    # The halves are plain native vector envs: 5 envs split 3 + 2, each seeded from SeedSequence(11).
    split = SplitVectorEnv(CATCHER_ID, 5, robot="arm3")
    halves = [
        gym.make_vec(CATCHER_ID, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode="SameStep")
        for n in (3, 2)
    ]
    assert split.parts == [slice(0, 3), slice(3, 5)]
    seeds = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(11).spawn(2)]
    obs, _ = split.reset(seed=11)
    ref = [h.reset(seed=s)[0] for h, s in zip(halves, seeds, strict=True)]
    np.testing.assert_array_equal(obs["robot"], np.concatenate([r["robot"] for r in ref]))
    ended = 0
    for actions in random_actions(5, 3, 150):  # balls fall within 150 steps: autoresets and final_obs
        got = split.step(actions)
        parts = [h.step(actions[p]) for h, p in zip(halves, split.parts, strict=True)]
        np.testing.assert_array_equal(got[0]["task"], np.concatenate([p[0]["task"] for p in parts]))
        np.testing.assert_array_equal(got[1], np.concatenate([p[1] for p in parts]))
        done = got[2] | got[3]
        if done.any():
            ended += int(done.sum())
            final = np.concatenate([p[4].get("final_obs", p[0])["task"] for p in parts])
            np.testing.assert_array_equal(got[4]["final_obs"]["task"][done], final[done])
            np.testing.assert_array_equal(got[4]["_final_obs"], done)
    assert ended >= 5
    split.close()


def test_the_worker_steps_and_restores_exactly_what_the_learners_process_does():
    local = SplitVectorEnv(DOUBLE_CATCHER_ID, 4)
    worker = SplitVectorEnv(DOUBLE_CATCHER_ID, 4, worker=True)
    try:
        width = local.single_action_space.shape[0]
        assert_same_steps(local.reset(seed=3), worker.reset(seed=3))
        for k, actions in enumerate(random_actions(4, width, 30)):
            assert_same_steps(local.step(actions), worker.step(actions))
            if k == 15:  # a checkpoint round trip in the middle
                state = worker.get_state()
                local.set_state(state)
                worker.set_state(state)
                np.testing.assert_array_equal(local.observe()["task"], worker.observe()["task"])
        # Presets per env, split between the halves.
        obs_l, _ = local.reset(options={"preset": [0, 1, 2, 3]})
        obs_w, _ = worker.reset(options={"preset": [0, 1, 2, 3]})
        np.testing.assert_array_equal(obs_l["task"], obs_w["task"])
        # A bad action is the caller's ValueError, raised by the worker and passed on; the worker goes on.
        bad = np.zeros((4, width), np.float32)
        bad[3, 0] = np.nan
        with pytest.raises(ValueError, match="NaN or inf in env 3 of 4"):
            worker.step(bad)
        worker.step(np.zeros((4, width), np.float32))
    finally:
        local.close()
        worker.close()
    assert worker.worker_pid is None


def test_a_split_env_needs_two_envs_and_a_state_of_its_own():
    with pytest.raises(ValueError, match="at least 2 envs"):
        SplitVectorEnv(CATCHER_ID, 1)
    with pytest.raises(ValueError, match="num_envs must be >= 2"):
        EnvConfig(num_envs=1, stepping="worker")
    with pytest.raises(ValueError, match="EnvConfig.stepping must be one of"):
        EnvConfig(stepping="threads")
    env = SplitVectorEnv(CATCHER_ID, 2)
    plain = gym.make_vec(CATCHER_ID, num_envs=2, vectorization_mode="vector_entry_point", autoreset_mode="SameStep")
    with pytest.raises(ValueError, match="not a state of a split env"):
        env.set_state(plain.unwrapped.get_state())
    env.close()


def test_unn_train_writes_the_same_metrics_with_and_without_the_worker(tmp_path):
    # 8 envs x 16 steps, 3 iterations, a checkpoint (physics restart) after each: byte-identical files.
    csv = {}
    for stepping in ("halves", "worker"):
        config = TrainConfig(
            agent="notice",
            total_steps=384,
            eval_presets=0,
            checkpoint_every=1,
            env=EnvConfig(num_envs=8, stepping=stepping),
            ppo=PPOConfig(num_steps=16, num_minibatches=2),
        )
        train(config, tmp_path / stepping)
        csv[stepping] = (tmp_path / stepping / "metrics.csv").read_bytes()
    assert csv["halves"] == csv["worker"]
    assert csv["halves"].count(b"\n") == 4  # the header and 3 iterations


PARENT = """
import signal
from unn.envs.workers import SplitVectorEnv
# As in a terminal: a shell's background job (CI, nohup ... &) starts with SIGINT ignored.
signal.signal(signal.SIGINT, signal.default_int_handler)
env = SplitVectorEnv("unn/Catcher-v1", 4, worker=True)
env.reset(seed=0)
print(env.worker_pid, flush=True)
try:
    while True:
        env.step(env.action_space.sample())
finally:
    env.close()
    print("closed", flush=True)
"""


def _gone(pid: int, within: float) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        # A zombie still answers kill 0: the worker's parent (killed below) was the one to reap it.
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().split(") ")[1].startswith("Z"):
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("how", ["SIGKILL", "Ctrl-C"])
def test_the_worker_does_not_outlive_its_learner(how):
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        worker = int(parent.stdout.readline())
        time.sleep(0.2)  # stepping
        if how == "SIGKILL":
            parent.kill()
        else:  # what a terminal's Ctrl-C does: SIGINT to the whole foreground process group
            os.killpg(parent.pid, signal.SIGINT)
            out, _ = parent.communicate(timeout=60)
            assert "closed" in out
        parent.wait(timeout=10)
        assert _gone(worker, within=10), f"the env worker {worker} outlived its learner ({how})"
    finally:
        if parent.poll() is None:
            parent.kill()
