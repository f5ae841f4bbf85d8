"""The native batched envs as a Stable-Baselines3 ``VecEnv``: all worlds stepped in one call.

    pip install "unn[sb3]"

    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor
    from unn.integrations.sb3 import make_sb3_vec_env

    venv = VecMonitor(make_sb3_vec_env("unn/Catcher-v1", num_envs=64, seed=0, robot="arm3"))
    PPO("MultiInputPolicy", venv, seed=0).learn(100_000)

SB3 vectorizes a Gymnasium env with a ``DummyVecEnv`` of single envs, stepped one after the
other in Python. `SB3VecEnv` instead drives the `BatchedTask` behind the registered vector
entry point (``gym.make_vec(..., vectorization_mode="vector_entry_point")``), and keeps the
contract of a ``DummyVecEnv`` of ``gym.make`` envs:

* ``step`` returns ``(obs, rewards, dones, infos)``; a finished sub-env restarts at once, its
  last observation in ``infos[i]["terminal_observation"]``; ``infos[i]["TimeLimit.truncated"]``
  is true when the episode hit the time limit without terminating (SB3 then bootstraps from
  the terminal observation's value);
* observations are dicts of arrays (``Dict`` space: use ``MultiInputPolicy``);
* ``seed(s)`` seeds sub-env ``i`` with ``s + i`` at the next ``reset``, each sub-env drawing its
  starts from its own generator, exactly as a single env does; ``set_options`` passes per-env
  reset options (``{"preset": i}``, the evaluation presets) to the next ``reset``;
* ``get_attr``, ``set_attr``, ``env_method`` and ``env_is_wrapped`` as SB3 calls them (the
  sub-envs are worlds of one batched env: see each method).

Same seeds, same actions: the same observations, rewards, dones and infos as the
``DummyVecEnv``, bit for bit, up to each sub-env's first automatic restart, and the restart's
first observation too (tested). After it they differ: a restarted world keeps its joints'
warm-starting impulses of the previous episode for one substep (as the native vector env's own
autoreset does, see `CatcherVectorEnv`), which moved the joints of arm3 by up to 0.5 rad/s in the
restart's first step (measured), where a fresh single env starts with none. Episode statistics
come from SB3's ``VecMonitor``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding

from unn.envs.base import TaskVectorEnv, world_entries
from unn.envs.presets import check_preset

try:
    from stable_baselines3.common.vec_env import VecEnv
    from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn
except ImportError:  # SB3 is an optional extra; say how to get it instead of a bare ModuleNotFoundError
    raise ImportError('unn.integrations.sb3 needs Stable-Baselines3: pip install "unn[sb3]"') from None

_SINGLE_SPACES = {"observation_space": "single_observation_space", "action_space": "single_action_space"}
"""SB3 asks sub-envs for their own spaces; the vector env keeps those under these names."""


class SB3VecEnv(VecEnv):
    """A native `TaskVectorEnv` (``gym.make_vec(..., vectorization_mode="vector_entry_point")``)
    as a Stable-Baselines3 ``VecEnv``; see the module docstring for the contract."""

    def __init__(self, vec_env: gym.vector.VectorEnv) -> None:
        native = vec_env.unwrapped
        if not isinstance(native, TaskVectorEnv):
            raise TypeError(
                "SB3VecEnv wraps a unn native vector env (gym.make_vec(..., vectorization_mode='vector_entry_point')), "
                f"got {type(native).__name__}"
            )
        self.vec_env = native
        self.task = native.task
        self._rngs: list[np.random.Generator | None] = [None] * native.num_envs
        self._actions: np.ndarray | None = None
        super().__init__(native.num_envs, native.single_observation_space, native.single_action_space)

    # ------------------------------------------------------------------ episodes
    def reset(self) -> dict[str, np.ndarray]:
        # A full reset rebuilds the space (a clean solver cache, as a fresh single env has); each
        # world then draws its start from its own generator.
        self.task.worlds.build()
        for i in range(self.num_envs):
            self.reset_infos[i] = self._reset_world(i, self._seeds[i], self._options[i])
        self._reset_seeds()
        self._reset_options()
        return self.task.observe()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async(actions)")
        actions, self._actions = self.task.check_actions(self._actions), None
        reward, terminated, truncated, info = self.task.step(actions)
        done = terminated | truncated
        obs = self.task.observe()
        infos = [world_entries(info, i) for i in range(self.num_envs)]
        for i, entry in enumerate(infos):
            entry["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        finished = np.flatnonzero(done)
        for w in finished:
            infos[w]["terminal_observation"] = {key: value[w].copy() for key, value in obs.items()}
            self.reset_infos[w] = self._reset_world(int(w), None, {})
        if finished.size:
            obs = self.task.observe()
        return obs, reward.astype(np.float32), done, infos

    def set_options(self, options: list[dict] | dict | None = None) -> None:
        """Reset options for the next ``reset``: ``{"preset": i}`` (one dict for all, or one per env).

        Checked here, so that a refused option is not kept for the next reset."""
        super().set_options(options)
        try:
            if len(self._options) != self.num_envs:
                raise ValueError(f"set_options needs one dict per env ({self.num_envs}), got {len(self._options)}")
            for entry in self._options:
                unknown = sorted(set(entry) - {"preset"})
                if unknown:
                    raise ValueError(f"unknown reset option(s) {unknown}; the envs take 'preset'")
                if entry.get("preset") is not None:
                    check_preset(entry["preset"], self.task.n_presets)
        except ValueError:
            self._reset_options()
            raise

    def _reset_world(self, i: int, seed: int | None, options: dict[str, Any]) -> dict[str, Any]:
        """Start a new episode in world ``i``, as ``gym.Env.reset(seed=seed, options=options)`` would."""
        rng = self._rngs[i]
        if seed is not None or rng is None:
            rng, _ = seeding.np_random(seed)
            self._rngs[i] = rng
        self.task.reset_worlds(np.array([i]), [options.get("preset")], rng)
        return world_entries(self.task.last_info(), i)

    def close(self) -> None:
        self.vec_env.close()

    # ------------------------------------------------------------------ rendering
    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            return [None] * self.num_envs
        return [self.task.frame(i, self.vec_env.render_size) for i in range(self.num_envs)]

    # ------------------------------------------------------------------ attributes and methods
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Each sub-env's ``np_random``, or an attribute of the batched env (shared by every sub-env;
        ``observation_space`` and ``action_space`` are a sub-env's own, as in a ``DummyVecEnv``)."""
        targets = list(self._get_indices(indices))
        if attr_name == "np_random":
            return [self._rngs[i] for i in targets]
        value = getattr(self.vec_env, _SINGLE_SPACES.get(attr_name, attr_name))
        return [value for _ in targets]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the batched env: every sub-env shares it, so all must be named."""
        self._require_all(indices, "set_attr")
        setattr(self.vec_env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        """``render`` returns each named sub-env's frame; another method is one of the batched env,
        called once for all sub-envs (so all must be named), its result given for each."""
        targets = list(self._get_indices(indices))
        if method_name == "render":
            if self.render_mode != "rgb_array":
                return [None for _ in targets]
            return [self.task.frame(i, self.vec_env.render_size) for i in targets]
        self._require_all(indices, "env_method")
        result = getattr(self.vec_env, method_name)(*method_args, **method_kwargs)
        return [result for _ in targets]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """The worlds are no gym envs and wear no wrappers (use SB3's VecEnv wrappers, e.g. VecMonitor)."""
        return [False for _ in self._get_indices(indices)]

    def _require_all(self, indices: VecEnvIndices, what: str) -> None:
        if indices is not None and sorted(set(self._get_indices(indices))) != list(range(self.num_envs)):
            raise ValueError(
                f"{what}: the {self.num_envs} sub-envs are worlds of one batched env and share its attributes; "
                "name all of them (indices=None)"
            )


def make_sb3_vec_env(env_id: str, num_envs: int, seed: int | None = None, **env_kwargs: Any) -> SB3VecEnv:
    """``num_envs`` worlds of a registered unn env as an SB3 ``VecEnv``; ``seed`` as ``VecEnv.seed``.

    ``env_kwargs`` go to the env (``robot=...``, ``robots=(...)``, ``max_episode_steps=...``).
    """
    vec = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **env_kwargs)
    venv = SB3VecEnv(vec)
    if seed is not None:
        venv.seed(seed)
    return venv
