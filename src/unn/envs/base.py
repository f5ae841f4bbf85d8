"""The two Gymnasium faces of a batched task: a single env and a native vector env.

A task is written once, as a `BatchedTask` that simulates ``n_worlds`` episodes in lock step
(one pymunk space, numpy over the batch). `TaskEnv` is that task with one world, `TaskVectorEnv`
with many; both run the same code, which is why the vector env agrees with the single env.
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from unn.envs.changes import ArmChanges
from unn.envs.physics import BatchedWorlds
from unn.robots.changes import ChangeSource
from unn.robots.spec import ArmSpec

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
    worlds: BatchedWorlds
    version: int
    """The env id's version (``-v1``)."""
    task_obs: tuple[str, ...]
    """The names of the task observation's entries."""
    max_episode_steps: int | None
    """Truncate after this many steps; None leaves the time limit to a `TimeLimit` wrapper."""
    arms: tuple[ArmSpec, ...]
    """The robots as modelled, in slot order (presets are drawn from them; changes act on them)."""
    changes: ArmChanges
    """The robots' changes (`unn.robots.changes`), one per arm."""

    @abstractmethod
    def reset_worlds(self, worlds: np.ndarray, presets: list[int | None], rng: np.random.Generator) -> None:
        """Start new episodes in ``worlds``: preset ``presets[k]``, or drawn from ``rng`` where None."""

    curriculum_level: float = 1.0
    """How much of the real task the drawn episodes are, 0 (the task's easiest) to 1 (the task itself), for
    tasks that have a curriculum (`set_curriculum`). Presets are never changed by it."""

    def set_curriculum(self, level: float) -> None:
        """Draw the next training episodes at ``level`` of the task's curriculum (0 .. 1): a task with a
        curriculum overrides `has_curriculum`; the others refuse any level but 1."""
        if not 0.0 <= level <= 1.0:
            raise ValueError(f"curriculum level must be in [0, 1], got {level}")
        if level != 1.0 and not self.has_curriculum:
            raise ValueError(f"{type(self).__name__} has no curriculum")
        self.curriculum_level = float(level)

    has_curriculum: bool = False
    """Whether `set_curriculum` changes the drawn episodes."""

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

    def check_actions(self, actions: Any, single: bool = False) -> np.ndarray:
        """Validate a batch of actions (one action when ``single``) and clip it into the action space.

        The shape must be exactly ``(n_worlds, *action_shape)`` (``action_shape`` when ``single``):
        an array of the right size but another shape, e.g. ``(3, 4)`` for 4 envs of 3 joints, is
        refused rather than reshaped into something nobody meant. The numbers must be real (bool,
        integer or float, as Gymnasium's ``Box`` accepts) and finite. Returns ``(n_worlds, *action_shape)``.
        """
        shape = self.action_space.shape if single else (self.n_worlds, *self.action_space.shape)
        per_env = "" if single else f" ({self.n_worlds} envs x {self.action_space.shape})"
        try:
            array = np.asarray(actions)
        except (TypeError, ValueError):  # ragged nested lists
            raise ValueError(f"action must be an array of numbers of shape {shape}{per_env}") from None
        if array.dtype.kind not in "biuf":
            raise ValueError(f"action must be an array of numbers (int or float) of shape {shape}, got {array.dtype}")
        if array.shape != shape:
            raise ValueError(f"action has the wrong shape: expected {shape}{per_env}, got {array.shape}")
        array = array.astype(np.float64).reshape(self.n_worlds, *self.action_space.shape)
        finite = np.isfinite(array).reshape(self.n_worlds, -1).all(axis=1)
        if not finite.all():
            k = int(np.flatnonzero(~finite)[0])
            where = "" if single else f" in env {k} of {self.n_worlds}"
            raise ValueError(f"action contains NaN or inf{where}: {array[k].tolist()}")
        return np.clip(array, self.action_space.low, self.action_space.high)

    def change_robots(self, changes: Sequence[ChangeSource] | None) -> None:
        """The robots change now, in every world, in the middle of their episodes: one change (or None:
        the robot as built) per arm in `arms`. Motors, friction, payload, locked joints (seized at the
        angle they have now) and encoder offsets become those of the new changes and stay so in the
        episodes that follow.

        What a robot's life does to it, for online adaptation (`unn.bases.online`). Links do not
        change length mid-episode and a delay has no commands in flight to start from, so a change
        with `link_drift` or `delay`, before or after, is refused (ValueError). The bodies keep
        their states; the solver's contact cache starts anew, as at a full reset. Not part of
        `get_state`: a saved state restores onto the robots of the task it is given to.
        """
        new = ArmChanges(self.arms, changes, self.n_worlds, self.max_episode_steps or MAX_EPISODE_STEPS)
        for c in (*self.changes.changes, *new.changes):
            if c is not None and (c.link_drift or c.delay):
                raise ValueError(f"a robot cannot start or stop a link drift or a delay mid-episode ({c.label()})")
        state = self.worlds.read()
        self.changes = new
        self.worlds.set_changes(new.changes)
        self.worlds.restore(state)
        self._update(self.worlds.read())

    # ------------------------------------------------------------------ saving the episodes in flight
    episode_arrays: tuple[str, ...] = ()
    """Names of the task's own per-world arrays (beyond the counters) that an episode depends on."""

    def get_state(self) -> dict[str, np.ndarray]:
        """Everything the episodes in flight depend on, as arrays (copies): every body's state
        ``(W, B, 6)``, the episode counters and the task's `episode_arrays`."""
        state = {
            "bodies": self.worlds.read(),
            "steps": self.steps.copy(),
            "held": self.held.copy(),
            "physics_error": self.physics_error.copy(),
        }
        state.update({name: getattr(self, name).copy() for name in self.episode_arrays})
        return state

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Restart the physics from a `get_state` of a task of the same config.

        The space(s) are built anew and every body placed, so the solver's warm-starting impulses
        start from zero: what a task computes after ``set_state(get_state())`` is what a fresh
        task given the same state computes, to the bit, but not what it would have computed
        without the restart (the impulses of the last step are lost; see the README's Reliability).
        """
        current = self.get_state()
        for key, ref in current.items():
            value = np.asarray(state[key]) if key in state else None
            if value is None or value.shape != ref.shape or value.dtype != ref.dtype:
                got = "nothing" if value is None else f"{value.dtype} {value.shape}"
                raise ValueError(f"env state {key!r} must be {ref.dtype} {ref.shape} for this task, got {got}")
        self.worlds.restore(np.asarray(state["bodies"]))
        for key in ("steps", "held", "physics_error", *self.episode_arrays):
            getattr(self, key)[:] = state[key]
        self._update(self.worlds.read())

    @abstractmethod
    def _update(self, state: np.ndarray) -> None:
        """Derive the task's per-step quantities (joint states, contacts) from body states ``(W, B, 6)``."""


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
        reward, terminated, truncated, info = self.task.step(self.task.check_actions(action, single=True))
        obs = world_entries(self.task.observe(), 0)
        return obs, float(reward[0]), bool(terminated[0]), bool(truncated[0]), world_entries(info, 0)

    def render(self):
        if self.render_mode == "rgb_array":
            return self.task.frame(0, self.render_size)
        return None


class NativeVectorEnv(VectorEnv):
    """What unn's own vector envs (`TaskVectorEnv`, `unn.envs.workers.SplitVectorEnv`) offer beyond
    Gymnasium's interface: the task behind them, the current observation, and the episodes in
    flight as a state to save and restore."""

    task: BatchedTask

    def observe(self) -> dict[str, np.ndarray]:
        """The current observation of every sub-env (what the last `step` or `reset` returned)."""
        raise NotImplementedError

    def get_state(self) -> dict[str, Any]:
        """The episodes in flight and the env's random generators, for `set_state`."""
        raise NotImplementedError

    def set_curriculum(self, level: float) -> None:
        """`BatchedTask.set_curriculum` on every sub-env: the episodes drawn from now on."""
        raise NotImplementedError

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from a `get_state` of an env of the same config."""
        raise NotImplementedError


def native_env(env: VectorEnv) -> NativeVectorEnv:
    """``env`` without its wrappers, which must be one of unn's own vector envs."""
    native = env.unwrapped
    if not isinstance(native, NativeVectorEnv):
        raise TypeError(
            "expected a unn native vector env (gym.make_vec(..., vectorization_mode='vector_entry_point')), "
            f"got {type(native).__name__}"
        )
    return native


class TaskVectorEnv(NativeVectorEnv):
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

    def observe(self) -> dict[str, np.ndarray]:
        """The current observation of every sub-env (what the last `step` or `reset` returned)."""
        return self.task.observe()

    def set_curriculum(self, level: float) -> None:
        self.task.set_curriculum(level)

    def get_state(self) -> dict[str, Any]:
        """The episodes in flight and the env's random generator: with `set_state`, a vector env
        of the same config continues exactly as this one does after ``set_state(get_state())``."""
        return {
            "task": self.task.get_state(),
            "np_random": json.dumps(self.np_random.bit_generator.state),
            "done": self._done.copy(),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from a `get_state` (the physics restarts: see `BatchedTask.set_state`)."""
        generator = json.loads(state["np_random"])
        if generator.get("bit_generator") != type(self.np_random.bit_generator).__name__:
            raise ValueError(f"env state: a {generator.get('bit_generator')} generator, not this env's")
        done = np.asarray(state["done"], dtype=bool)
        if done.shape != (self.num_envs,):
            raise ValueError(f"env state 'done' must be {self.num_envs} booleans, got shape {done.shape}")
        self.task.set_state(state["task"])
        self.np_random.bit_generator.state = generator
        self._done = done.copy()

    def render(self):
        if self.render_mode == "rgb_array":
            return tuple(self.task.frame(w, self.render_size) for w in range(self.num_envs))
        return None

    def _with_masks(self, info: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        everyone = np.ones(self.num_envs, dtype=bool)
        out = {key: value.copy() for key, value in info.items()}
        out.update({f"_{key}": everyone for key in info})
        return out
