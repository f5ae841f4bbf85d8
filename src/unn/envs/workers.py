"""A native vector env stepped in two halves, optionally by a worker process on another core.

`SplitVectorEnv` holds ``num_envs`` worlds as two smaller native vector envs (the "parts":
worlds ``0 .. n0-1`` and ``n0 .. num_envs-1``). With ``worker=True`` a second process steps
them while the learner works: `rollout` sends half A's actions, computes half B's while the
worker steps A, sends B, takes A's results and computes its next actions while the worker steps
B, and so on. Actions, observations, rewards and infos go through shared memory; the hot path
pickles nothing (a two-byte message per half and step says "step part k" and "done").

With ``worker=False`` the same halves are stepped in the learner's process, one after the
other, at the same points of the same loop: every env gets the same actions in the same order
and the same random draws, so a training run gives the same numbers to the bit with and without
the worker (tested on `unn train`'s metrics.csv). They differ from those of one unsplit vector
env (`gym.make_vec`): each half draws its autoreset episodes from its own generator, and the
policy runs on batches of half the size.

The worker ignores Ctrl-C (the learner gets it and closes the env) and exits as soon as its
pipe to the learner breaks, so it does not outlive a learner that is killed.
"""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from multiprocessing import resource_tracker
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from unn.envs.base import NativeVectorEnv, native_env

Record = dict[str, np.ndarray]
"""One part's step (or reset) as flat arrays: ``obs/<key>``, ``final_obs/<key>``, ``info/<key>``,
``reward``, ``terminated``, ``truncated``, each with the part's worlds as first dimension."""

StepResult = tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]

Layout = list[tuple[str, tuple[int, ...], np.dtype]]
"""The fields of a `Record` as ``(name, shape, dtype)``, in their order in shared memory."""

_STEP, _CALL, _CLOSE = b"s", b"m", b"c"
_OK, _ERROR = b"k", b"e"


def _make_part(env_id: str, num_envs: int, kwargs: dict[str, Any]) -> VectorEnv:
    return gym.make_vec(
        env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode="SameStep", **kwargs
    )


def _layout(env: VectorEnv, n: int) -> Layout:
    """The fields of a part's `Record` (and of its actions) for ``n`` worlds of ``env``'s task."""
    task = native_env(env).task  # its spaces are the env's single spaces, typed as Box and Dict
    fields: Layout = [("actions", (n, *task.action_space.shape), np.dtype(np.float64))]
    for key, space in task.observation_space.items():
        if not isinstance(space, gym.spaces.Box):  # a field of shared memory needs a fixed shape and dtype
            raise TypeError(f"a split env shares Box observations only; {key!r} is a {type(space).__name__}")
        fields += [(f"{kind}/{key}", (n, *space.shape), space.dtype) for kind in ("obs", "final_obs")]
    fields += [(f"info/{key}", (n, *value.shape[1:]), value.dtype) for key, value in task.last_info().items()]
    fields += [("reward", (n,), np.dtype(np.float64)), ("terminated", (n,), np.dtype(bool))]
    fields += [("truncated", (n,), np.dtype(bool))]
    return fields


def _arrays(buffer: memoryview | None, layout: Layout) -> dict[str, np.ndarray]:
    """Numpy views of ``layout``'s fields laid out one after the other (8-byte aligned) in ``buffer``."""
    if buffer is None:  # what SharedMemory.buf is once the block is closed
        raise RuntimeError("the shared memory block is closed")
    arrays, offset = {}, 0
    for name, shape, dtype in layout:
        count = int(np.prod(shape))
        arrays[name] = np.ndarray(shape, dtype, buffer=buffer, offset=offset)
        offset += -(-count * np.dtype(dtype).itemsize // 8) * 8
    return arrays


def _nbytes(layout: Layout) -> int:
    return sum(-(-int(np.prod(shape)) * np.dtype(dtype).itemsize // 8) * 8 for _, shape, dtype in layout)


def _step_record(env: VectorEnv, actions: np.ndarray) -> Record:
    """Step one part; its outcome as a `Record` (``final_obs`` repeats ``obs`` where no episode ended)."""
    obs, reward, terminated, truncated, info = env.step(actions)
    final = info.get("final_obs", obs)
    record = {f"obs/{k}": v for k, v in obs.items()} | {f"final_obs/{k}": v for k, v in final.items()}
    record.update({f"info/{k}": v for k, v in info.items() if not k.startswith("_") and not k.startswith("final_")})
    record.update(reward=np.asarray(reward, dtype=np.float64), terminated=terminated, truncated=truncated)
    return record


def _reset_record(env: VectorEnv, seed: int | None, options: dict | None) -> Record:
    obs, info = env.reset(seed=seed, options=options)
    record = {f"obs/{k}": v for k, v in obs.items()}
    record.update({f"info/{k}": v for k, v in info.items() if not k.startswith("_")})
    return record


def _call(env: VectorEnv, method: str, args: tuple) -> Any:
    """What a part does besides stepping: reset it, or get, set or observe its state."""
    if method == "reset":
        return _reset_record(env, *args)
    return getattr(env.unwrapped, method)(*args)


def _worker(conn: Connection) -> None:
    """The worker process: build the parts, then step or reset one on each request until told to close."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the learner's to handle; it closes us
    env_id, sizes, kwargs, shm_names = conn.recv()
    # Attached, not owned: the learner unlinks them, so this process's resource tracker must not.
    # (They stay mapped until the process exits.)
    blocks = [SharedMemory(name=name) for name in shm_names]
    for block in blocks:
        # The tracker knows the block by its private name ("/psm_..."), which typeshed does not list.
        resource_tracker.unregister(block._name, "shared_memory")  # type: ignore[attr-defined]
    parts = [_make_part(env_id, n, kwargs) for n in sizes]
    shared = [_arrays(block.buf, _layout(part, n)) for block, part, n in zip(blocks, parts, sizes, strict=True)]
    conn.send_bytes(_OK)
    while True:
        try:
            message = conn.recv_bytes()
        except (EOFError, OSError):  # the learner is gone
            return
        op, k = message[:1], message[1]
        if op == _CLOSE:
            return
        try:
            if op == _STEP:
                for name, value in _step_record(parts[k], shared[k]["actions"]).items():
                    shared[k][name][...] = value
                conn.send_bytes(_OK + bytes([k]))
            else:  # reset, checkpoints: rare, so their arguments and results are pickled
                result = _call(parts[k], *conn.recv())
                conn.send_bytes(_OK + bytes([k]))
                conn.send(result)
        except Exception as error:  # noqa: BLE001  (sent to the learner, which raises it)
            conn.send_bytes(_ERROR + bytes([k]))
            conn.send((type(error).__name__, str(error)))


class SplitVectorEnv(NativeVectorEnv):
    """``num_envs`` worlds of ``env_id`` (``autoreset_mode="SameStep"``) as two halves: see the module docstring.

    ``worker``: step the halves in a worker process (a second core) instead of this one; the
    numbers are the same either way. ``step`` steps both halves (in parallel with the learner only
    through `rollout`). ``reset(seed=s)`` seeds half k from ``SeedSequence(s)``'s k-th child;
    ``options`` may hold ``preset`` or ``reset_mask`` lists of ``num_envs`` entries.
    ``task`` is a one-world copy of the task, for its description (spaces, version, arms); its
    world is never stepped.
    """

    def __init__(self, env_id: str, num_envs: int, worker: bool = False, **kwargs: Any) -> None:
        if num_envs < 2:
            raise ValueError(f"a split vector env needs at least 2 envs (one per half), got {num_envs}")
        sizes = [num_envs - num_envs // 2, num_envs // 2]
        bounds = np.cumsum([0, *sizes])
        self.parts = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        """The worlds of each half."""
        probe = _make_part(env_id, 1, kwargs)
        self.task = native_env(probe).task
        self.num_envs = num_envs
        self.single_observation_space = probe.single_observation_space
        self.single_action_space = probe.single_action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}
        self.worker = worker
        self._layouts = [_layout(probe, n) for n in sizes]
        self._obs_keys = list(self.task.observation_space.keys())
        self._info_keys = [name[5:] for name, _, _ in self._layouts[0] if name.startswith("info/")]
        self._local: list[VectorEnv] = []
        self._records: list[Record | None] = [None, None]
        self._process: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._blocks: list[SharedMemory] = []
        self._pending: set[int] = set()
        """Halves sent to the worker whose replies are not taken yet."""
        if not worker:
            self._local = [_make_part(env_id, n, kwargs) for n in sizes]
            return
        self._blocks = [SharedMemory(create=True, size=_nbytes(layout)) for layout in self._layouts]
        self._shared = [_arrays(b.buf, layout) for b, layout in zip(self._blocks, self._layouts, strict=True)]
        try:
            self._start_worker(env_id, sizes, kwargs)
        except BaseException:
            self.close_extras()
            raise

    def _start_worker(self, env_id: str, sizes: list[int], kwargs: dict[str, Any]) -> None:
        # A fresh interpreter (`python -m unn.envs.workers`), not multiprocessing's spawn, which
        # re-imports the caller's main module (a script without a __main__ guard would start
        # workers recursively), nor fork, which copies the learner's threads and locks.
        ours, theirs = socket.socketpair()
        with ours, theirs:
            command = [sys.executable, "-m", "unn.envs.workers", str(theirs.fileno())]
            self._process = subprocess.Popen(command, pass_fds=[theirs.fileno()])
            self._conn = Connection(ours.detach())
        # Only the worker holds the other end now: if either process dies, the other's read fails.
        self._conn.send((env_id, sizes, kwargs, [b.name for b in self._blocks]))
        self._expect(_OK)

    # ------------------------------------------------------------------ one half at a time
    @property
    def worker_pid(self) -> int | None:
        """The worker process's id (None without a worker, or once closed)."""
        return None if self._process is None else self._process.pid

    def send(self, k: int, actions: np.ndarray) -> None:
        """Start stepping half ``k`` with ``actions`` (its worlds' rows); `receive` gives the outcome."""
        self._check_finite(actions, self.parts[k].start)
        if self._process is None:
            self._records[k] = _step_record(self._local[k], actions)
            return
        self._shared[k]["actions"][...] = actions
        self._pipe.send_bytes(_STEP + bytes([k]))
        self._pending.add(k)

    def receive(self, k: int) -> Record:
        """The outcome of half ``k``'s last `send`, as arrays of its own (the shared buffers are reused)."""
        if self._process is None:
            record, self._records[k] = self._records[k], None
            if record is None:
                raise RuntimeError(f"receive({k}) without a send({k}) before it")
            return record
        self._pending.discard(k)
        self._expect(_OK + bytes([k]))
        return {name: value.copy() for name, value in self._shared[k].items() if name != "actions"}

    def part_obs(self, record: Record) -> dict[str, np.ndarray]:
        """The observation in a half's `Record`."""
        return {key: record[f"obs/{key}"] for key in self._obs_keys}

    def assemble(self, records: list[Record]) -> StepResult:
        """Both halves' records as one vector-env step, in Gymnasium's SameStep form."""
        cat = {name: np.concatenate([r[name] for r in records]) for name in records[0]}
        obs = {key: cat[f"obs/{key}"] for key in self._obs_keys}
        info = self._info(cat)
        done = cat["terminated"] | cat["truncated"]
        if done.any():
            info["final_info"] = dict(info)
            info["final_obs"] = {key: cat[f"final_obs/{key}"] for key in self._obs_keys}
            info["_final_obs"] = info["_final_info"] = done
        return obs, cat["reward"], cat["terminated"], cat["truncated"], info

    # ------------------------------------------------------------------ the VectorEnv interface
    def step(self, actions: np.ndarray) -> StepResult:
        actions = np.asarray(actions)
        shape = self.action_space.shape
        if actions.shape != shape or actions.dtype.kind not in "biuf":
            raise ValueError(f"action must be numbers of shape {shape} ({self.num_envs} envs), got {actions.shape}")
        self._check_finite(actions, 0)  # before anything is sent
        self._drain()
        for k, part in enumerate(self.parts):
            self.send(k, actions[part])
        return self.assemble([self.receive(k) for k in range(len(self.parts))])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seeds: list[int | None] = [None] * len(self.parts)
        if seed is not None:
            seeds = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(len(self.parts))]
        records = []
        for k, part in enumerate(self.parts):
            part_options = None if options is None else {key: self._part_option(v, part) for key, v in options.items()}
            records.append(self._on_part(k, "reset", seeds[k], part_options))
        cat = {name: np.concatenate([r[name] for r in records]) for name in records[0]}
        return {key: cat[f"obs/{key}"] for key in self._obs_keys}, self._info(cat)

    def observe(self) -> dict[str, np.ndarray]:
        """The current observation of every sub-env (what the last `step` or `reset` returned)."""
        parts = [self._on_part(k, "observe") for k in range(len(self.parts))]
        return {key: np.concatenate([p[key] for p in parts]) for key in self._obs_keys}

    def get_state(self) -> dict[str, Any]:
        """Both halves' `TaskVectorEnv.get_state`: with `set_state`, a run continues as it would have."""
        return {f"part{k}": self._on_part(k, "get_state") for k in range(len(self.parts))}

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from a `get_state` (the physics restarts: see `BatchedTask.set_state`)."""
        missing = [f"part{k}" for k in range(len(self.parts)) if f"part{k}" not in state]
        if missing:
            raise ValueError(f"env state: no {missing[0]!r}; it is not a state of a split env (env.stepping)")
        for k in range(len(self.parts)):
            self._on_part(k, "set_state", state[f"part{k}"])

    def set_curriculum(self, level: float) -> None:
        for k in range(len(self.parts)):
            self._on_part(k, "set_curriculum", level)

    def close_extras(self, **kwargs: Any) -> None:
        for env in self._local:
            env.close()
        if self._conn is not None:
            with contextlib.suppress(OSError):  # the worker may be gone already
                self._conn.send_bytes(_CLOSE + b"\x00")
        if self._process is not None:
            try:
                self._process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        if self._conn is not None:
            self._conn.close()
        self._shared = []  # the views must go before their blocks close
        for block in self._blocks:
            block.close()
            block.unlink()
        self._process, self._conn, self._blocks = None, None, []

    # ------------------------------------------------------------------ helpers
    @property
    def _pipe(self) -> Connection:
        """The connection to the worker (there is one while `_process` is set)."""
        if self._conn is None:
            raise RuntimeError("the env worker is closed")
        return self._conn

    def _on_part(self, k: int, method: str, *args: Any) -> Any:
        """`_call` on half ``k``, here or in the worker (pickled: never in the hot path)."""
        if self._process is None:
            return _call(self._local[k], method, args)
        self._drain()
        self._pipe.send_bytes(_CALL + bytes([k]))
        self._pipe.send((method, args))
        self._expect(_OK + bytes([k]))
        return self._pipe.recv()

    def _part_option(self, value: Any, part: slice) -> Any:
        """A reset option's entries for one half: per-env lists are sliced, scalars kept."""
        return value if np.ndim(value) == 0 else list(value)[part]

    def _info(self, cat: dict[str, np.ndarray]) -> dict[str, Any]:
        everyone = np.ones(self.num_envs, dtype=bool)
        info: dict[str, Any] = {key: cat[f"info/{key}"] for key in self._info_keys}
        info.update({f"_{key}": everyone for key in self._info_keys})
        return info

    def _check_finite(self, actions: np.ndarray, first: int) -> None:
        """NaN or inf actions are refused here, naming the env by its index in the whole batch."""
        finite = np.isfinite(actions).reshape(len(actions), -1).all(axis=1)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise ValueError(f"action contains NaN or inf in env {first + i} of {self.num_envs}: {actions[i].tolist()}")

    def _drain(self) -> None:
        """Take the replies of steps sent but never received (a `rollout` that an exception left)."""
        for k in sorted(self._pending):
            self.receive(k)

    def _expect(self, reply: bytes) -> None:
        """Wait for the worker's ``reply``; raise what it raised (a ValueError stays a ValueError)."""
        try:
            message = self._pipe.recv_bytes()
        except (EOFError, OSError):
            raise RuntimeError("the env worker process died (see its output above)") from None
        if message[:1] == _ERROR:
            name, text = self._pipe.recv()
            if name == "ValueError":  # a bad action or option: the caller's error, as the unsplit env raises it
                raise ValueError(text)
            raise RuntimeError(f"the env worker raised {name}: {text}")
        if message != reply:
            raise RuntimeError(f"the env worker answered {message!r}, expected {reply!r}")


def rollout(
    env: VectorEnv, obs: dict[str, np.ndarray], n_steps: int, act: Callable[[dict[str, np.ndarray]], np.ndarray]
) -> Iterator[tuple[dict[str, np.ndarray], StepResult]]:
    """``n_steps`` steps of ``env`` from ``obs``, the actions from ``act``; yields ``(obs, env.step(...))`` per step.

    On a `SplitVectorEnv`, ``act`` sees one half's observation at a time (half 0, half 1, half 0,
    ...) and is called as soon as that half's observation is in, so that it runs while the worker
    steps the other half; each step is yielded once both halves' outcomes are in, after the next
    step's first half is sent (the caller's bookkeeping overlaps the worker too). On any other vector
    env, ``act`` sees the whole batch and the steps are plain ``env.step`` calls.
    """
    if not isinstance(env, SplitVectorEnv):
        for _ in range(n_steps):
            result = env.step(act(obs))
            yield obs, result
            obs = result[0]
        return
    env._drain()  # replies a rollout that an exception interrupted left behind
    halves = range(len(env.parts))
    part_obs = [{key: value[part] for key, value in obs.items()} for part in env.parts]
    for t in range(n_steps + 1):
        records = []
        for k in halves:
            if t:
                records.append(env.receive(k))
                part_obs[k] = env.part_obs(records[k])
            if t < n_steps:
                env.send(k, act(part_obs[k]))
        if t:
            result = env.assemble(records)
            yield obs, result
            obs = result[0]


if __name__ == "__main__":  # the worker process that `SplitVectorEnv(worker=True)` starts
    _worker(Connection(int(sys.argv[1])))
