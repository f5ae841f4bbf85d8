"""Provenance: which code produced a reproduction's tables and figures (git commit, versions, command).

Every table and figure is written from the job results only, with ``provenance.json`` beside it
naming the exact command and git commit: nothing is edited by hand.
"""

from __future__ import annotations

import json
import platform
import subprocess
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from unn.files import atomic_write

REPO_ROOT = Path(__file__).resolve().parents[4]
"""The source checkout this package runs from (its git repository, when there is one)."""
CODE_PATHS = ("src", "experiments", "pyproject.toml")
"""What `git_dirty` looks at: the code and the experiment definitions, not results/ (which a
reproduction itself rewrites)."""


def git_commit(cwd: Path = REPO_ROOT) -> str:
    """The checkout's commit, or 'unknown' outside a git checkout (or without git)."""
    try:
        done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return done.stdout.strip() if done.returncode == 0 and done.stdout.strip() else "unknown"


def git_dirty(cwd: Path = REPO_ROOT) -> bool | None:
    """Whether the code differs from the commit, new untracked files included (None when unknown)."""
    command = ["git", "--no-optional-locks", "status", "--porcelain", "--untracked-files=all", "--", *CODE_PATHS]
    try:
        done = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return bool(done.stdout.strip()) if done.returncode == 0 else None


def package_version(package: str) -> str:
    try:
        return version(package)
    except PackageNotFoundError:
        return "unknown"


def machine() -> dict[str, str]:
    """What a job ran on. Long trainings are bit-identical on one kind of CPU but not across kinds: torch
    picks its kernels by the CPU's instruction sets (``cpu_capability``), and the rounding differences
    grow over millions of steps. The torch thread count changes the sums as well (`unn --threads`)."""
    import torch

    return {
        "cpu": _cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": str(torch.get_num_threads()),
        "torch": package_version("torch"),
        "git_commit": git_commit(),
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def note_moved_checkout(entry: dict[str, Any], commit: str) -> None:
    """``entry["git_commit_at_end"]``, when the checkout moved from ``commit`` while the work ran."""
    if (end_commit := git_commit()) != commit:
        entry["git_commit_at_end"] = end_commit


def run_entry(command: str, preset: str, commit: str, dirty: bool | None) -> dict[str, Any]:
    """What one reproduction ran: the command, the code it started with (``commit``, ``dirty``), and
    whether the checkout moved or changed while its jobs ran."""
    entry: dict[str, Any] = {
        "command": command,
        "git_commit": commit,
        "git_dirty": dirty,
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        "preset": preset,
        "python": platform.python_version(),
        "torch": package_version("torch"),
        "unn": package_version("unn"),
    }
    note_moved_checkout(entry, commit)
    if git_dirty() and not dirty:
        entry["git_dirty_at_end"] = True  # code changed while the jobs ran
    return entry


def write_provenance(out: Path, entry: dict[str, Any]) -> Path:
    """``provenance.json``: one entry per target, the latest command that wrote its files."""
    path = out / "provenance.json"
    data = json.loads(path.read_text()) if path.is_file() else {}
    for name, target in entry.get("targets", {}).items():
        data[name] = {**{k: v for k, v in entry.items() if k != "targets"}, **target}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(data, indent=2, sort_keys=True))
    return path
