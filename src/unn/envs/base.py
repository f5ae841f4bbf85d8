"""The two Gymnasium faces of a batched task: a single env and a native vector env.

A task is written once, as a `BatchedTask` that simulates ``n_worlds`` episodes in lock step
(one pymunk space, numpy over the batch). `TaskEnv` is that task with one world, `TaskVectorEnv`
with many; both run the same code, which is why the vector env agrees with the single env.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

MAX_EPISODE_STEPS = 500
"""Both tasks' episode length (the paper's): 500 control steps of 0.02 s. Registered as the env
specs' ``max_episode_steps``: `gym.make` applies it as a `TimeLimit` and `gym.make_vec` passes it to
the native vector env."""


class BatchedTask(ABC):
    """``n_worlds`` episodes of one task, stepped together.

    Subclasses define the single-episode ``observation_space`` and ``action_space``, the number
    of evaluation presets, and the four methods below. Observations are dicts of arrays with a
    leading batch dimension.
    """

    observation_space: gym.spaces.Dict
    action_space: gym.spaces.Box
    n_presets: int
    n_worlds: int
    max_episode_steps: int | None
    """Truncate after this many steps; None leaves the time limit to a `TimeLimit` wrapper."""

    @abstractmethod
    def reset_worlds(self, worlds: np.ndarray, presets: list[int | None], rng: np.random.Generator) -> None:
        """Start new episodes in ``worlds``: preset ``presets[k]``, or drawn from ``rng`` where None."""

    @abstractmethod
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Advance all worlds: ``(reward, terminated, truncated, info)``, each with a batch dimension."""

    @abstractmethod
    def observe(self) -> dict[str, np.ndarray]:
        """The current observation of every world."""

    @abstractmethod
    def last_info(self) -> dict[str, np.ndarray]:
        """The per-world info of the current state (what `reset` returns as info)."""

    @abstractmethod
    def frame(self, world: int, size: int) -> np.ndarray:
        """An RGB picture of one world, ``(size, size, 3)`` uint8."""

    # ------------------------------------------------------------------ shared bookkeeping
    def init_episodes(self) -> None:
        """Per-world episode counters: steps taken, steps held, physics blow-ups."""
        self.steps = np.zeros(self.n_worlds, dtype=np.int64)
        self.held = np.zeros(self.n_worlds, dtype=np.int64)
        self.physics_error = np.zeros(self.n_worlds, dtype=bool)

    def start_episodes(self, worlds: np.ndarray) -> None:
        self.steps[worlds] = 0
        self.held[worlds] = 0
        self.physics_error[worlds] = False

    def end_step(
        self, reward: np.ndarray, held: np.ndarray, fallen: np.ndarray, blown_up: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Count the step; a blown-up world earns nothing and terminates, as does a fallen object;
        the time limit truncates the rest. Returns ``(reward, terminated, truncated)``."""
        self.steps += 1
        self.held += held
        self.physics_error |= blown_up
        reward = np.where(self.physics_error, 0.0, reward)
        terminated = fallen | self.physics_error
        if self.max_episode_steps is None:
            truncated = np.zeros_like(terminated)
        else:
            truncated = (self.steps >= self.max_episode_steps) & ~terminated
        return reward, terminated, truncated

    def check_actions(self, actions: Any) -> np.ndarray:
        """Validate a batch of actions and clip it into the action space."""
        shape = (self.n_worlds, *self.action_space.shape)
        try:
            actions = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be an array of numbers of shape {shape[1:]}") from None
        if actions.shape != shape:
            actions = actions.reshape(shape) if actions.size == np.prod(shape) else None
            if actions is None:
                raise ValueError(f"action has the wrong shape: expected {shape[1:]} per env")
        if not np.isfinite(actions).all():
            raise ValueError(f"action contains NaN or inf: {actions.tolist()}")
        return np.clip(actions, self.action_space.low, self.action_space.high)


def _preset_list(options: dict | None, n: int, n_presets: int) -> list[int | None]:
    preset = None if options is None else options.get("preset")
    if preset is None:
        return [None] * n
    presets = [preset] if np.ndim(preset) == 0 else list(preset)
    if len(presets) != n:
        raise ValueError(f"options['preset'] needs one preset index per env ({n}), got {len(presets)}")
    return presets


def world_entries(info: dict[str, np.ndarray], k: int) -> dict[str, Any]:
    """World ``k``'s entries of batched arrays (an observation or an info): scalars as Python numbers."""
    return {key: value[k].item() if value.ndim == 1 else value[k] for key, value in info.items()}


def check_max_episode_steps(value: int | None) -> int | None:
    """A task's time limit: None (no limit of its own) or a positive integer."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
        raise ValueError(f"max_episode_steps must be a positive integer or None, got {value!r}")
    return None if value is None else int(value)


class TaskEnv(gym.Env):
    """A `BatchedTask` with one world, as an ordinary `gymnasium.Env`.

    Like Gymnasium's own envs, the single env has no time limit of its own by default: `gym.make`
    wraps it in a `TimeLimit` of the registered ``max_episode_steps`` (500), or of the
    ``max_episode_steps`` given to `gym.make`, so the limit is truncated once, in one place.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, task: BatchedTask, render_mode: str | None = None, render_size: int = 400) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task = task
        self.observation_space = task.observation_space
        self.action_space = task.action_space
        self.render_mode = render_mode
        self.render_size = render_size

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        presets = _preset_list(options, 1, self.task.n_presets)
        self.task.reset_worlds(np.arange(1), presets, self.np_random)
        info = world_entries(self.task.last_info(), 0)
        return world_entries(self.task.observe(), 0), info

    def step(self, action):
        reward, terminated, truncated, info = self.task.step(self.task.check_actions(action))
        obs = world_entries(self.task.observe(), 0)
        return obs, float(reward[0]), bool(terminated[0]), bool(truncated[0]), world_entries(info, 0)

    def render(self):
        if self.render_mode == "rgb_array":
            return self.task.frame(0, self.render_size)
        return None


class TaskVectorEnv(VectorEnv):
    """A `BatchedTask` with ``num_envs`` worlds, as a native `gymnasium.vector.VectorEnv`.

    Autoreset follows ``autoreset_mode``: ``NEXT_STEP`` (Gymnasium's default) resets a finished
    sub-env on the following `step`, returning its first observation with reward 0;
    ``SAME_STEP`` resets it at once and puts its last observation in ``info["final_obs"]``;
    ``DISABLED`` leaves resets to ``reset(options={"reset_mask": mask})``. Autoreset episodes
    draw their start from the env's seed; evaluation picks presets through `reset` options:
    ``options={"preset": [i_0, ..., i_{n-1}]}``.
    """

    def __init__(
        self,
        task: BatchedTask,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        render_size: int = 400,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task = task
        self.num_envs = task.n_worlds
        self.single_observation_space = task.observation_space
        self.single_action_space = task.action_space
        self.observation_space = batch_space(task.observation_space, self.num_envs)
        self.action_space = batch_space(task.action_space, self.num_envs)
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {
            "render_modes": ["rgb_array"],
            "render_fps": 50,
            "autoreset_mode": self.autoreset_mode,
        }
        self.render_mode = render_mode
        self.render_size = render_size
        self._done = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mask = None if options is None else options.get("reset_mask")
        if mask is None:
            worlds = np.arange(self.num_envs)
        else:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"options['reset_mask'] must be {self.num_envs} booleans, got shape {mask.shape}")
            worlds = np.flatnonzero(mask)
        presets = _preset_list(options, self.num_envs, self.task.n_presets)
        self.task.reset_worlds(worlds, [presets[w] for w in worlds], self.np_random)
        self._done[worlds] = False
        return self.task.observe(), self._with_masks(self.task.last_info())

    def step(self, actions):
        actions = self.task.check_actions(actions)
        reward, terminated, truncated, info = self.task.step(actions)
        info = self._with_masks(info)
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            # Sub-envs that ended on the previous step start over; this step's outcome for them
            # is their first observation (the physics step they took is overwritten).
            restart = np.flatnonzero(self._done)
            if restart.size:
                self.task.reset_worlds(restart, [None] * restart.size, self.np_random)
                reward[restart] = 0.0
                terminated[restart] = False
                truncated[restart] = False
                fresh = self.task.last_info()
                for key, value in fresh.items():
                    info[key][restart] = value[restart]
            self._done = terminated | truncated
            return self.task.observe(), reward, terminated, truncated, info
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            done = np.flatnonzero(terminated | truncated)
            if done.size:
                final_obs = self.task.observe()
                info["final_obs"] = final_obs
                info["final_info"] = {k: v for k, v in info.items() if k != "final_obs"}
                info["_final_obs"] = info["_final_info"] = terminated | truncated
                self.task.reset_worlds(done, [None] * done.size, self.np_random)
            return self.task.observe(), reward, terminated, truncated, info
        return self.task.observe(), reward, terminated, truncated, info

    def render(self):
        if self.render_mode == "rgb_array":
            return tuple(self.task.frame(w, self.render_size) for w in range(self.num_envs))
        return None

    def _with_masks(self, info: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        everyone = np.ones(self.num_envs, dtype=bool)
        out = {key: value.copy() for key, value in info.items()}
        out.update({f"_{key}": everyone for key in info})
        return out
