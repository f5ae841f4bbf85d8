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
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unn.algorithm.ppo import PPO
from unn.files import (
    TEMP_SUFFIX,
    FolderBusy,
    atomic_torch_save,
    atomic_write,
    check_writable_folder,
    folder_lock,
    read_torch_file,
)

CONFIG, CHECKPOINT, METRICS = "config.json", "checkpoint.pt", "metrics.csv"


def check_run_folder(run_dir: Path, config: dict[str, Any], resume: bool) -> bool:
    """Refuse (ValueError) a run folder this job may not use, writing nothing.

    A new job needs an empty or missing folder; ``resume`` continues the run of the same config.
    Returns whether the folder holds a run to continue.
    """
    check_writable_folder(run_dir, "run folder")
    content = [p for p in run_dir.iterdir() if not _leftover(p.name)] if run_dir.is_dir() else []
    if not content:
        return False
    if not resume:
        raise ValueError(f"run folder {run_dir} is not empty: pass resume=True (--resume) or pick another folder")
    path = run_dir / CONFIG
    if not path.is_file():
        raise ValueError(f"{run_dir} holds files but no {CONFIG}: it is not a run folder, refusing to write into it")
    saved = read_config(path)
    given = json.loads(json.dumps(config))
    if saved != given:
        diff = "; ".join(config_differences(saved, given)[:4])
        raise ValueError(f"{run_dir} holds a run with another config ({diff}); resume with the same arguments")
    return True


def _leftover(name: str) -> bool:
    """The lock, or a temporary file of a killed writer: neither makes a run folder non-empty."""
    return name == ".lock" or (name.startswith(".") and name.endswith(TEMP_SUFFIX))


def read_config(path: Path) -> dict[str, Any]:
    """A run's ``config.json``, or a ValueError naming the file."""
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is not a readable run config (damaged?): {type(e).__name__}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a run config: it holds a {type(data).__name__}, not a table of fields")
    return data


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
    env = ppo.env.unwrapped
    state = env.get_state()
    env.set_state(state)
    ppo.obs = env.observe()
    atomic_torch_save({"ppo": ppo.state_dict(), "env": _to_torch(state), "seconds": seconds}, path)


def load_checkpoint(path: Path, ppo: PPO, seed: int) -> float:
    """Continue ``ppo`` and its env from a checkpoint; returns the training seconds it had taken."""
    checkpoint = read_torch_file(path, "checkpoint")
    try:
        ppo.load_state_dict(checkpoint["ppo"])
        env = ppo.env.unwrapped
        if "env" in checkpoint:
            env.set_state(_to_numpy(checkpoint["env"]))
            ppo.obs = env.observe()
        else:  # a checkpoint from before the env state was saved: its episodes in flight are lost
            ppo.obs, _ = env.reset(seed=seed + ppo.iteration)
    except (KeyError, TypeError, RuntimeError) as e:
        raise ValueError(f"{path} is a damaged checkpoint file: {type(e).__name__}: {e}") from None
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
class MetricsLog:
    """metrics.csv, rewritten atomically each iteration, and TensorBoard events if available.

    ``keep_until`` is the step the run continues from: rows past it (logged after the last
    checkpoint by a run that was killed) are dropped, and TensorBoard is told to hide its events
    past it; None starts a new log.
    """

    def __init__(self, run_dir: Path, keep_until: int | None = None) -> None:
        self.path = run_dir / METRICS
        self.rows: list[dict[str, float]] = []
        if keep_until is not None and self.path.is_file():
            try:
                with self.path.open() as f:
                    self.rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
            except (ValueError, TypeError, UnicodeDecodeError) as e:
                raise ValueError(f"{self.path} is not a readable metrics log (damaged?): {type(e).__name__}") from None
            self.rows = [r for r in self.rows if r["step"] <= keep_until]
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(run_dir / "tensorboard"), purge_step=keep_until)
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
