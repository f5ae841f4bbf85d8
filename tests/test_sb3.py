"""The Stable-Baselines3 adapter: a DummyVecEnv's contract, bit for bit, and SB3 PPO learning on it."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecMonitor, VecNormalize

from unn.envs import CATCHER_ID, DOUBLE_CATCHER_ID
from unn.evaluation import evaluate
from unn.integrations.sb3 import SB3VecEnv, make_sb3_vec_env

TASKS = [(CATCHER_ID, {"robot": "arm3"}), (DOUBLE_CATCHER_ID, {"robots": ("arm3", "arm4")})]


def pair(env_id: str, kwargs: dict, num: int, **extra) -> tuple[SB3VecEnv, DummyVecEnv]:
    """The adapter and a DummyVecEnv of ``gym.make`` envs, as an SB3 user builds them."""
    adapter = make_sb3_vec_env(env_id, num, **kwargs, **extra)
    dummy = DummyVecEnv([lambda: gym.make(env_id, **kwargs, **extra) for _ in range(num)])
    return adapter, dummy


def assert_obs_equal(a: dict, b: dict, i: int | None = None) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key] if i is None else a[key][i], b[key] if i is None else b[key][i])


def compare_rollouts(adapter: VecEnv, dummy: VecEnv, steps: int, seed: int = 0) -> dict[str, int]:
    """Step both with the same random actions. Every sub-env must agree bit for bit (observations,
    rewards, dones, infos with terminal_observation) up to and including its first episode end and
    the restart's first observation. Returns counts of what was compared."""
    first = adapter.reset(), dummy.reset()
    assert_obs_equal(*first)
    assert adapter.reset_infos == dummy.reset_infos
    num, width = adapter.num_envs, adapter.action_space.shape[0]
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, num, width)).astype(np.float32)
    comparing = np.ones(num, dtype=bool)
    counts = {"steps": 0, "terminated": 0, "truncated": 0}
    for t in range(steps):
        obs_a, reward_a, done_a, infos_a = adapter.step(actions[t])
        obs_d, reward_d, done_d, infos_d = dummy.step(actions[t])
        assert reward_a.dtype == reward_d.dtype == np.float32 and done_a.dtype == done_d.dtype == bool
        for i in np.flatnonzero(comparing):
            assert_obs_equal(obs_a, obs_d, i)  # after an episode end: the restart's first observation
            assert (reward_a[i], done_a[i]) == (reward_d[i], done_d[i])
            info_a, info_d = dict(infos_a[i]), dict(infos_d[i])
            if done_a[i]:
                assert_obs_equal(info_a.pop("terminal_observation"), info_d.pop("terminal_observation"))
                counts["truncated" if info_a["TimeLimit.truncated"] else "terminated"] += 1
                comparing[i] = False  # restarted worlds keep warm-starting impulses: see the adapter's docs
            assert info_a == info_d
            counts["steps"] += 1
        if not comparing.any():
            return counts
    raise AssertionError(f"sub-envs {np.flatnonzero(comparing).tolist()} did not finish in {steps} steps")


@pytest.mark.parametrize(("env_id", "kwargs"), TASKS)
def test_adapter_equals_dummy_vec_env_on_the_same_seeds(env_id, kwargs):
    adapter, dummy = pair(env_id, kwargs, 6)
    assert adapter.seed(11) == dummy.seed(11) == list(range(11, 17))
    counts = compare_rollouts(adapter, dummy, 500)
    assert counts["terminated"] == 6 and counts["steps"] > 6 * 20


def test_truncation_flags_agree_with_dummy_vec_env():
    # 33 steps: some balls fall first (terminated), the others reach the limit (truncated).
    adapter, dummy = pair(CATCHER_ID, {"robot": "arm3"}, 16, max_episode_steps=33)
    adapter.seed(0), dummy.seed(0)
    counts = compare_rollouts(adapter, dummy, 40)
    assert counts["terminated"] > 0 and counts["truncated"] > 0


@pytest.mark.parametrize(("env_id", "kwargs"), TASKS)
def test_presets_through_set_options_agree_with_dummy_vec_env(env_id, kwargs):
    adapter, dummy = pair(env_id, kwargs, 3)
    options = [{"preset": p} for p in (4, 0, 17)]
    adapter.set_options(options), dummy.set_options(options)
    adapter.seed(5), dummy.seed(5)  # the restarts after the preset episodes draw from the seeds
    compare_rollouts(adapter, dummy, 500, seed=1)
    # Options and seeds are used once, by the next reset only (SB3's rule).
    assert adapter._options == [{}, {}, {}] and adapter._seeds == [None, None, None]


def test_the_vec_env_contract_sb3_relies_on():
    venv = make_sb3_vec_env(CATCHER_ID, 4, seed=0, robot="arm4", render_mode="rgb_array")
    single = gym.make(CATCHER_ID, robot="arm4")
    check_env(single)  # SB3's own checker, on the env the adapter batches
    assert isinstance(venv, VecEnv) and venv.num_envs == 4
    assert venv.observation_space == single.observation_space and venv.action_space == single.action_space
    obs = venv.reset()
    assert all(venv.observation_space.contains({k: v[i] for k, v in obs.items()}) for i in range(4))
    obs, rewards, dones, infos = venv.step(np.zeros((4, 4), np.float32))
    assert rewards.shape == dones.shape == (4,) and len(infos) == 4
    assert {"contact", "held", "success", "physics_error", "TimeLimit.truncated"} <= infos[0].keys()
    # Attributes and methods as SB3 asks for them.
    assert venv.get_attr("render_mode") == ["rgb_array"] * 4 and venv.render_mode == "rgb_array"
    assert venv.get_attr("observation_space", indices=[1]) == [single.observation_space]
    rngs = venv.get_attr("np_random")
    assert len({id(r) for r in rngs}) == 4  # one generator per sub-env
    frames = venv.env_method("render", indices=[0, 2])
    assert len(frames) == 2 and frames[0].shape == (400, 400, 3) and frames[0].dtype == np.uint8
    assert venv.render().shape == (800, 800, 3)  # SB3 tiles the sub-envs' frames, 2 x 2
    assert venv.env_is_wrapped(gym.Wrapper) == [False] * 4
    venv.set_attr("render_size", 100)
    assert venv.get_images()[3].shape == (100, 100, 3)
    with pytest.raises(ValueError, match="share its attributes"):
        venv.set_attr("render_size", 50, indices=[0])
    with pytest.raises(AttributeError):
        venv.get_attr("no_such_attribute")
    assert not venv.has_attr("no_such_attribute")
    for bad, message in [
        ({"presets": 3}, "unknown reset option"),
        ({"preset": 2000}, "out of range"),
        ([{"preset": 1}] * 3, "one dict per env"),
    ]:
        with pytest.raises(ValueError, match=message):
            venv.set_options(bad)
        assert venv._options == [{}] * 4  # nothing kept for the next reset
    # SB3's wrappers stack on it.
    wrapped = VecNormalize(VecMonitor(venv))
    assert set(wrapped.reset()) == {"robot", "task"}
    venv.close()


def test_wrapping_something_else_is_refused():
    with pytest.raises(TypeError, match="vector_entry_point"):
        SB3VecEnv(gym.make_vec(CATCHER_ID, num_envs=2, vectorization_mode="sync"))


class DeterministicSB3:
    """An SB3 model's deterministic policy behind VecNormalize, for `unn.evaluation.evaluate`."""

    def __init__(self, model: PPO, venv: VecNormalize) -> None:
        self.model, self.venv = model, venv

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.model.predict(self.venv.normalize_obs(obs), deterministic=True)[0]


def test_sb3_ppo_learns_on_the_adapter():
    torch.set_num_threads(1)
    venv = VecNormalize(VecMonitor(make_sb3_vec_env(CATCHER_ID, 64, robot="arm3")))
    model = PPO(
        "MultiInputPolicy", venv, n_steps=64, batch_size=512, learning_rate=1e-3, seed=0, device="cpu", verbose=0
    )
    policy = DeterministicSB3(model, venv)
    before = evaluate(CATCHER_ID, policy, 128, robot="arm3").summary()
    model.learn(12 * 64 * 64)  # 49,152 steps, about 4 s here
    after = evaluate(CATCHER_ID, policy, 128, robot="arm3").summary()
    # Measured: mean return on presets 0..127 from 2.0 to 35.5 (seed 0, measured on the merged code); ask for 5x.
    assert after["mean_return"] > 5 * before["mean_return"] > 0
    assert len(model.ep_info_buffer) == 100  # VecMonitor saw whole episodes end


class RawRewards(BaseCallback):
    """What the adapter handed SB3 at each step (before SB3 adds its truncation bootstraps), and the
    critic's values of the truncated episodes' terminal observations, taken before the update."""

    def __init__(self) -> None:
        super().__init__()
        self.rewards: list[np.ndarray] = []
        self.terminal: list[dict[int, dict]] = []
        self.values: list[dict[int, float]] = []

    def _on_step(self) -> bool:
        self.rewards.append(self.locals["rewards"].copy())
        infos = self.locals["infos"]
        self.terminal.append({i: e["terminal_observation"] for i, e in enumerate(infos) if e["TimeLimit.truncated"]})
        return True

    def _on_rollout_end(self) -> None:
        policy = self.model.policy
        with torch.no_grad():
            self.values = [
                {i: policy.predict_values(policy.obs_to_tensor(obs)[0])[0, 0].item() for i, obs in step.items()}
                for step in self.terminal
            ]


def test_sb3_bootstraps_truncated_episodes_from_the_terminal_observation():
    venv = make_sb3_vec_env(CATCHER_ID, 8, seed=0, robot="arm3", max_episode_steps=10)
    model = PPO("MultiInputPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu", verbose=0)
    raw = RawRewards()
    model.learn(8 * 32, callback=raw)  # one rollout: every episode is truncated after 10 steps
    stored = model.rollout_buffer.rewards  # (32, 8), with gamma * V(terminal observation) added where truncated
    for t, values in enumerate(raw.values):
        for i in range(8):
            bootstrap = stored[t, i] - raw.rewards[t][i]
            expected = model.gamma * values[i] if i in values else 0.0
            assert bootstrap == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert [sorted(v) for v in raw.values if v] == [list(range(8))] * 3  # steps 10, 20, 30 of every env
    assert all(value != 0 for v in raw.values for value in v.values())


def test_import_unn_does_not_import_sb3_and_a_missing_sb3_is_named():
    code = (
        "import sys, unn, unn.integrations\n"
        "assert 'stable_baselines3' not in sys.modules\n"
        "sys.modules['stable_baselines3'] = None\n"
        "try:\n"
        "    import unn.integrations.sb3\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == 'unn.integrations.sb3 needs Stable-Baselines3: pip install "unn[sb3]"'
