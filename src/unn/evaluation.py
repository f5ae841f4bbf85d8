"""Evaluating a policy on a task's fixed presets, episode by episode, in batches.

A policy here is anything with ``act(obs) -> actions`` working on a batch (a dict of arrays with
a leading batch dimension, as the vector envs return) and, optionally, ``reset(worlds)`` called
with the indices of the sub-envs that start a new episode. Each batch of presets starts from a
full reset of the vector env, so every preset's result is the same whatever batch size is used
and whatever ran before it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from unn.envs.base import BatchedTask, TaskEnv, native_env


class Policy(Protocol):
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


@dataclass(frozen=True)
class EvalResult:
    """Per-preset outcomes of one policy on one task."""

    presets: np.ndarray
    """Preset indices, in order."""
    returns: np.ndarray
    """Cumulative (undiscounted) reward of each episode."""
    held: np.ndarray
    """Steps with both contacts held (catcher: ball on bar)."""
    success: np.ndarray
    """The task's success flag at the episode's end."""
    steps: np.ndarray
    """Episode lengths."""

    @property
    def success_rate(self) -> float:
        return float(self.success.mean())

    def summary(self) -> dict[str, float]:
        return {
            "episodes": int(self.presets.size),
            "successes": int(self.success.sum()),
            "success_rate": self.success_rate,
            "mean_return": float(self.returns.mean()),
            "max_return": float(self.returns.max()),
        }


@dataclass(frozen=True)
class Step:
    """One step of a batch of preset episodes, as `evaluate` shows it to its ``watch``: after the
    policy acted and the env stepped (a policy with memory, such as bases that compensate a delay,
    has already taken this step's ``obs`` in)."""

    t: int
    """The step's index in the episodes (0 for the first action)."""
    presets: np.ndarray
    """The preset of each env of the batch; the last batch is padded with copies, which ``live`` leaves out."""
    obs: dict[str, np.ndarray]
    """The observations the actions were chosen from."""
    actions: np.ndarray
    info: dict[str, Any]
    """The step's info, of every env."""
    live: np.ndarray
    """The envs whose episode was running at this step (padding excluded)."""
    task: BatchedTask
    """The vector env's task, as the step left it."""


def evaluate(
    env_id: str,
    policy: Policy,
    presets: Sequence[int] | int | None = None,
    num_envs: int = 64,
    progress: Any = None,
    watch: Callable[[Step], None] | None = None,
    **env_kwargs: Any,
) -> EvalResult:
    """Run ``policy`` once on each preset (all of them by default) and collect the outcomes.

    ``progress`` is an optional callable receiving the number of episodes finished so far; ``watch``
    one called with every `Step`, for diagnostics that read more than the outcomes.
    """
    vec = gym.make_vec(
        env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode="Disabled", **env_kwargs
    )
    try:
        task = native_env(vec).task
        indices = _preset_indices(presets, task.n_presets, env_id)
        return _run_presets(vec, task, policy, indices, num_envs, progress, watch)
    finally:
        vec.close()


def _preset_indices(presets: Sequence[int] | int | None, n_presets: int, env_id: str) -> np.ndarray:
    """`evaluate`'s presets as indices: all, the first N, or the ones listed (whole numbers in range)."""
    if presets is None:
        return np.arange(n_presets)
    chosen = np.asarray(presets)
    if chosen.dtype.kind not in "iu" and chosen.size:  # a float or a string is not silently truncated
        raise ValueError(f"presets are whole numbers, got {presets!r}")
    indices = np.arange(int(chosen)) if chosen.ndim == 0 else chosen.astype(np.int64)
    if indices.size == 0:
        raise ValueError("no presets to evaluate")
    if indices.min() < 0 or indices.max() >= n_presets:
        raise ValueError(
            f"{env_id} has {n_presets} presets (0 .. {n_presets - 1}), "
            f"asked for presets {indices.min()} .. {indices.max()}"
        )
    return indices


def _run_presets(
    vec: Any,
    task: BatchedTask,
    policy: Policy,
    indices: np.ndarray,
    num_envs: int,
    progress: Any,
    watch: Callable[[Step], None] | None,
) -> EvalResult:
    returns = np.zeros(indices.size)
    held = np.zeros(indices.size, dtype=np.int64)
    success = np.zeros(indices.size, dtype=bool)
    steps = np.zeros(indices.size, dtype=np.int64)
    for start in range(0, indices.size, num_envs):
        chunk = indices[start : start + num_envs]
        # Pad the last batch with copies of its first preset; their results are dropped.
        batch = np.concatenate([chunk, np.full(num_envs - chunk.size, chunk[0])])
        obs, _ = vec.reset(options={"preset": batch.tolist()})
        if hasattr(policy, "reset"):
            policy.reset(np.arange(num_envs))
        live = np.arange(num_envs) < chunk.size
        total = np.zeros(num_envs)
        length = np.zeros(num_envs, dtype=np.int64)
        last_held = np.zeros(num_envs, dtype=np.int64)
        last_success = np.zeros(num_envs, dtype=bool)
        t = 0
        while live.any():
            actions = policy.act(obs)
            next_obs, reward, terminated, truncated, info = vec.step(actions)
            if watch is not None:
                watch(Step(t, batch, obs, actions, info, live.copy(), task))
            obs, t = next_obs, t + 1
            total += np.where(live, reward, 0.0)
            length += live
            last_held = np.where(live, info["held"], last_held)
            last_success = np.where(live, info["success"], last_success)
            live &= ~(terminated | truncated)
        k = chunk.size
        returns[start : start + k] = total[:k]
        held[start : start + k] = last_held[:k]
        success[start : start + k] = last_success[:k]
        steps[start : start + k] = length[:k]
        if progress is not None:
            progress(start + k)
    return EvalResult(indices, returns, held, success, steps)


class ZeroPolicy:
    """Commands zero joint velocity: the arm holds its start configuration."""

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        batch = next(iter(obs.values())).shape[0]
        return np.zeros((batch, self._n(obs)), dtype=np.float32)

    @staticmethod
    def _n(obs: dict[str, np.ndarray]) -> int:
        return sum(v.shape[1] // 2 for k, v in obs.items() if k.startswith("robot"))


class RandomPolicy(ZeroPolicy):
    """Uniform random actions in [-1, 1], from its own seeded generator."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        batch = next(iter(obs.values())).shape[0]
        return self.rng.uniform(-1.0, 1.0, (batch, self._n(obs))).astype(np.float32)


def record_episode(
    env_id: str,
    policy: Policy,
    path: str | Path,
    preset: int = 0,
    frame_every: int = 2,
    size: int = 320,
    **env_kwargs: Any,
) -> dict[str, Any]:
    """Play one preset episode with ``policy`` and write it as a GIF; returns the episode's outcome."""
    from unn.envs.render import write_gif
    from unn.files import check_writable_file

    check_writable_file(path, "GIF file")  # before the episode is simulated, not after
    env = gym.make(env_id, render_mode="rgb_array", **env_kwargs)
    native = env.unwrapped
    if not isinstance(native, TaskEnv):
        raise TypeError(f"{env_id} is not a unn task env (it has no render_size)")
    native.render_size = size
    obs, info = env.reset(options={"preset": preset})
    if hasattr(policy, "reset"):
        policy.reset(np.arange(1))
    # The frames are RGB arrays (render_mode="rgb_array"); asarray only tells the type checker so.
    frames, total, steps = [np.asarray(env.render())], 0.0, 0
    done = False
    while not done:
        batch = {key: value[None] for key, value in obs.items()}
        obs, reward, terminated, truncated, info = env.step(policy.act(batch)[0])
        total += float(reward)
        steps += 1
        done = terminated or truncated
        if steps % frame_every == 0 or done:
            frames.append(np.asarray(env.render()))
    env.close()
    write_gif(frames, path, fps=round(env.metadata["render_fps"] / frame_every))
    return {"path": str(path), "preset": preset, "return": total, "steps": steps, **info}


def compare(a: EvalResult, b: EvalResult) -> dict[str, int]:
    """Episode-by-episode comparison in the paper's layout (Tables I-III)."""
    if not np.array_equal(a.presets, b.presets):
        raise ValueError("the two evaluations ran on different presets")
    return {
        "common_success": int((a.success & b.success).sum()),
        "common_fail": int((~a.success & ~b.success).sum()),
        "only_first": int((a.success & ~b.success).sum()),
        "only_second": int((~a.success & b.success).sum()),
    }
