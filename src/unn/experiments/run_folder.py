"""A training run's folder on disk: who may write it, its metrics log and its checkpoints.

One process writes a run folder at a time (`run_lock`). A run killed at any moment (SIGKILL,
Ctrl-C, a full disk) leaves its last checkpoint intact; resuming removes the temporary files
the killed writer left, drops the metrics rows past the checkpoint and continues from it.

A checkpoint holds everything the rest of the run depends on: PPO's state (networks,
optimizer, reward scaler, random generators, episode counters) and the env's episodes in flight
with its random generator. Writing one restarts the physics from the saved state (see
`unn.envs.base.BatchedTask.set_state`), exactly as a resumed run restarts it, so a resumed run
computes the same numbers as an uninterrupted one, to the bit.
"""

from __future__ import annotations

import contextlib
import csv
import json
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from unn.algorithm.ppo import PPO
from unn.envs.base import native_env
from unn.files import (
    TEMP_SUFFIX,
    FolderBusy,
    atomic_torch_save,
    atomic_write,
    check_writable_folder,
    folder_lock,
    read_torch_file,
)

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

    from unn.experiments.train import TrainConfig

CONFIG, CHECKPOINT, METRICS = "config.toml", "checkpoint.pt", "metrics.csv"
LEGACY_CONFIG = "config.json"
"""The config file of run folders written before config files were TOML (flat: no [env] and [bases] tables)."""


@dataclass
class Continuation:
    """What a resumed run continues from: its checkpoint (None: it starts over) and its metrics up to it."""

    checkpoint: dict[str, Any] | None
    rows: list[dict[str, float]]

    @property
    def step(self) -> int:
        return int(self.checkpoint["ppo"]["global_step"]) if self.checkpoint is not None else 0


def check_run_folder(run_dir: Path, config: TrainConfig, resume: bool) -> Continuation | None:
    """Refuse (ValueError) a run folder this job may not use, reading it but writing nothing.

    A new job needs an empty or missing folder (None is returned); ``resume`` continues the run
    of the same config found there: its checkpoint and metrics rows are read and checked here,
    so that a damaged one is refused before anything is written. A run folder without a
    checkpoint (killed before its first) starts over, its metrics rows dropped.
    """
    check_writable_folder(run_dir, "run folder")
    content = [p for p in run_dir.iterdir() if not _leftover(p.name)] if run_dir.is_dir() else []
    if not content:
        return None
    if not resume:
        raise ValueError(f"run folder {run_dir} is not empty: pass resume=True (--resume) or pick another folder")
    saved = read_run_config(run_dir)
    if saved is None:
        raise ValueError(f"{run_dir} holds files but no {CONFIG}: it is not a run folder, refusing to write into it")
    if saved != config:
        diff = "; ".join(config_differences(saved.to_dict(), config.to_dict())[:4])
        raise ValueError(f"{run_dir} holds a run with another config ({diff}); resume with the same arguments")
    checkpoint = read_checkpoint(run_dir / CHECKPOINT) if (run_dir / CHECKPOINT).exists() else None
    previous = Continuation(checkpoint, [])
    previous.rows = [row for row in read_metrics(run_dir / METRICS) if row["step"] <= previous.step]
    return previous


def _leftover(name: str) -> bool:
    """The lock, or a temporary file of a killed writer: neither makes a run folder non-empty."""
    return name == ".lock" or (name.startswith(".") and name.endswith(TEMP_SUFFIX))


def read_run_config(run_dir: str | Path) -> TrainConfig | None:
    """The config a run folder was made with (None when it has none), checked as ``unn train --config`` checks
    a file; a ValueError names the file and the field."""
    from unn.experiments.train import TrainConfig  # train imports this module

    path, legacy = Path(run_dir) / CONFIG, Path(run_dir) / LEGACY_CONFIG
    if path.is_file():
        return TrainConfig.from_dict(read_config(path), str(path))
    if legacy.is_file():
        return TrainConfig.from_dict(_from_flat_layout(read_config(legacy)), str(legacy))
    return None


def read_config(path: Path) -> dict[str, Any]:
    """A run's config table (``config.toml``, or an older folder's ``config.json``), or a ValueError naming the file."""
    try:
        text = path.read_bytes().decode("utf-8")
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{path} is not a readable run config (damaged?): {type(e).__name__}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a run config: it holds a {type(data).__name__}, not a table of fields")
    return data


def _from_flat_layout(data: dict[str, Any]) -> dict[str, Any]:
    """The layout of run folders written before the [env] and [bases] sections (task, robots and
    num_envs at the top, ``bases`` a list of types), in today's layout."""
    out = {k: v for k, v in data.items() if k not in ("task", "robots", "num_envs", "bases")}
    out["env"] = {k: data[k] for k in ("task", "robots", "num_envs") if k in data}
    if "bases" in data:
        out["bases"] = {"types": data["bases"]}
    return out


def config_differences(saved: dict[str, Any], given: dict[str, Any], prefix: str = "") -> list[str]:
    """``"field: <saved> in the folder, <given> given"`` for every field that differs (nested ones dotted)."""
    out = []
    for key in sorted(set(saved) | set(given)):
        a, b = saved.get(key), given.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} in the folder, {b!r} given")
    return out


def run_lock(run_dir: Path) -> contextlib.AbstractContextManager[bool]:
    """Hold the run folder's lock (creating the folder); a second process is refused with `FolderBusy`."""

    def busy(holder: str) -> FolderBusy:
        return FolderBusy(
            f"run folder {run_dir} is in use by another training ({holder}): wait for it to finish or stop it"
        )

    return folder_lock(run_dir, busy)


# ---------------------------------------------------------------------- checkpoints
def save_checkpoint(path: Path, ppo: PPO, seconds: float) -> None:
    """Restart the physics from its current state (as a resumed run will) and checkpoint everything."""
    env = native_env(ppo.env)
    state = env.get_state()
    env.set_state(state)
    ppo.obs = env.observe()
    # The thread count is part of the arithmetic: the update's sums split differently across threads.
    contents = {
        "ppo": ppo.state_dict(),
        "env": _to_torch(state),
        "seconds": seconds,
        "threads": torch.get_num_threads(),
    }
    atomic_torch_save(contents, path)


def read_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint's contents, checked (checksum, finite numbers, layout) but not applied."""
    checkpoint = read_torch_file(path, "checkpoint")
    ppo = checkpoint.get("ppo")
    if not (isinstance(ppo, dict) and isinstance(ppo.get("global_step"), int) and isinstance(ppo.get("agent"), dict)):
        raise ValueError(f"{path} is a damaged checkpoint file: it holds no PPO state")
    return checkpoint


def load_checkpoint(checkpoint: dict[str, Any], ppo: PPO, seed: int, path: Path) -> float:
    """Continue ``ppo`` and its env from `read_checkpoint`'s result; returns the training seconds it had taken."""
    env = native_env(ppo.env)
    try:
        ppo.load_state_dict(checkpoint["ppo"])
        if "env" in checkpoint:
            env.set_state(_to_numpy(checkpoint["env"]))
            ppo.obs = env.observe()
        else:  # a checkpoint from before the env state was saved: its episodes in flight are lost
            ppo.obs, _ = env.reset(seed=seed + ppo.iteration)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{path} is a damaged checkpoint file: {type(e).__name__}: {e}") from None
    threads = checkpoint.get("threads")
    if threads is not None and threads != torch.get_num_threads():
        warnings.warn(
            f"resuming with {torch.get_num_threads()} torch thread(s) a run trained with {threads} so far: "
            "from here its numbers differ in their last bits from an uninterrupted run's (--threads)",
            stacklevel=2,
        )
    return float(checkpoint.get("seconds", 0.0))


def _to_torch(value: Any) -> Any:
    """Arrays as tensors (what a weights-only torch file may hold), in nested dicts."""
    if isinstance(value, dict):
        return {k: _to_torch(v) for k, v in value.items()}
    return torch.from_numpy(np.ascontiguousarray(value)) if isinstance(value, np.ndarray) else value


def _to_numpy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _to_numpy(v) for k, v in value.items()}
    return value.numpy() if isinstance(value, torch.Tensor) else value


# ---------------------------------------------------------------------- metrics
def read_metrics(path: Path) -> list[dict[str, float]]:
    """The rows of a metrics.csv (none if there is no file), or a ValueError naming the file."""
    if not path.is_file():
        return []
    try:
        with path.open() as f:
            return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
    except (ValueError, TypeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not a readable metrics log (damaged?): {type(e).__name__}") from None


class MetricsLog:
    """metrics.csv, rewritten atomically each iteration, and TensorBoard events if available.

    A resumed run (``previous``) keeps its rows up to its checkpoint, and TensorBoard is told to
    hide the events the killed run logged past it.
    """

    def __init__(self, run_dir: Path, previous: Continuation | None = None) -> None:
        self.path = run_dir / METRICS
        self.rows: list[dict[str, float]] = list(previous.rows) if previous is not None else []
        self.writer: SummaryWriter | None
        try:
            from torch.utils.tensorboard import SummaryWriter

            purge_step = previous.step if previous is not None else None
            self.writer = SummaryWriter(str(run_dir / "tensorboard"), purge_step=purge_step)
        except ImportError:  # tensorboard is optional
            self.writer = None

    def write(self, row: dict[str, float]) -> None:
        self.rows.append(row)
        if self.writer is not None:
            for key, value in row.items():
                if key != "step":
                    self.writer.add_scalar(key, value, int(row["step"]))
        lines = [",".join(row.keys())] + [",".join(repr(float(r.get(k, float("nan")))) for k in row) for r in self.rows]
        atomic_write(self.path, "\n".join(lines) + "\n")

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
