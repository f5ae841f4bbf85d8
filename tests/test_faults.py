"""Training runs that survive faults: SIGKILL at any moment, Ctrl-C, a second process, a full disk.

The faults are real: the CLI runs as a subprocess and gets real signals; the full disk is a real
tmpfs of 300 kB in a user namespace (skipped where the system does not allow one). After every
fault, resuming must give the numbers of an uninterrupted run, to the bit.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from unn.algorithm.ppo import PPOConfig
from unn.cli import main
from unn.experiments.run_folder import read_checkpoint, run_lock
from unn.experiments.train import TrainConfig, TrainingInterrupted, train
from unn.files import FolderBusy, atomic_torch_save, read_torch_file
from unn.policy.notice import Notice

ARGS = ["--steps", "3072", "--num-envs", "8", "--rollout", "16", "--eval-presets", "0"]
"""24 iterations of 8 envs x 16 steps (128 steps each), checkpoints after iterations 10, 20 and 24."""
BATCH, ITERATIONS = 128, 24
UNN = Path(sys.executable).with_name("unn")


def metrics_steps(run: Path) -> list[float]:
    lines = (run / "metrics.csv").read_text().splitlines()
    return [float(line.split(",")[0]) for line in lines[1:]]


def temp_files(run: Path) -> list[Path]:
    return sorted(run.rglob("*.tmp"))


def assert_same_run(run: Path, reference: Path) -> None:
    """The same metrics, byte for byte, and the same trained networks and statistics."""
    assert (run / "metrics.csv").read_text() == (reference / "metrics.csv").read_text()
    a, b = Notice.load(run / "notice.pt"), Notice.load(reference / "notice.pt")
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), name
    ca, cb = read_checkpoint(run / "checkpoint.pt")["ppo"], read_checkpoint(reference / "checkpoint.pt")["ppo"]
    for key in ("agent", "optimizer"):
        assert torch.equal(torch.tensor(list(_flat(ca[key]))), torch.tensor(list(_flat(cb[key])))), key
    assert temp_files(run) == []


def _flat(state) -> list[float]:
    if isinstance(state, torch.Tensor):
        return state.double().reshape(-1).tolist()
    if isinstance(state, dict):
        return [x for v in state.values() for x in _flat(v)]
    if isinstance(state, list | tuple):
        return [x for v in state for x in _flat(v)]
    return [float(state)] if isinstance(state, int | float) else []


def start(run: Path, *extra: str, args: list[str] = ARGS) -> subprocess.Popen:
    """``unn train`` as a child with the default SIGINT handling (a background shell may ignore it)."""
    return subprocess.Popen(
        [UNN, "train", *args, "--run-dir", str(run), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def wait_for_rows(run: Path, rows: int, child: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        path = run / "metrics.csv"
        if path.is_file() and len(path.read_text().splitlines()) - 1 >= rows:
            return
        assert child.poll() is None, child.communicate()
        time.sleep(0.005)
    raise AssertionError(f"no {rows} metrics rows within {timeout} s")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The uninterrupted run of `ARGS`."""
    run = tmp_path_factory.mktemp("reference") / "run"
    assert main(["train", *ARGS, "--run-dir", str(run)]) == 0
    assert metrics_steps(run) == [BATCH * k for k in range(1, ITERATIONS + 1)]
    return run


# ---------------------------------------------------------------------- SIGKILL
def test_sigkill_at_any_moment_then_resume_equals_the_uninterrupted_run(reference, tmp_path):
    run = tmp_path / "run"
    rng = np.random.default_rng(11)
    # Kills during start-up (imports, folder creation, bases), before the first checkpoint, and
    # later at random points of an iteration; every restart is a --resume of what is left.
    for rows in (None, 3, 14):
        child = start(run, "--resume")
        if rows is None:
            time.sleep(rng.uniform(0.5, 3.0))
        else:
            wait_for_rows(run, rows, child)
            time.sleep(rng.uniform(0.0, 0.03))
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
        assert child.returncode == -signal.SIGKILL
        if (run / "metrics.csv").exists():
            steps = metrics_steps(run)
            assert steps == sorted(set(steps))  # never a row twice or out of order
    assert main(["train", *ARGS, "--run-dir", str(run), "--resume"]) == 0
    assert metrics_steps(run) == [BATCH * k for k in range(1, ITERATIONS + 1)]
    assert_same_run(run, reference)


def test_a_resume_without_checkpoint_starts_over_cleanly(reference, tmp_path):
    """Killed before its first checkpoint, a run left 3 rows; resuming appended the same steps again."""
    run = tmp_path / "run"
    child = start(run)
    wait_for_rows(run, 3, child)
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=30)
    assert not (run / "checkpoint.pt").exists() and len(metrics_steps(run)) >= 3
    assert main(["train", *ARGS, "--run-dir", str(run), "--resume"]) == 0
    assert_same_run(run, reference)


def test_stale_temp_files_are_removed_on_start_and_resume(reference, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    # What writers killed mid-write leave: a 150 kB checkpoint, a metrics file, TensorBoard events.
    stale = [run / ".checkpoint.pt.k3j2l1.tmp", run / ".metrics.csv.a1b2c3.tmp"]
    for path in stale:
        path.write_bytes(os.urandom(150_000))
    assert main(["train", *ARGS, "--run-dir", str(run), "--resume"]) == 0  # finished: nothing left to train
    assert not any(path.exists() for path in stale)
    assert_same_run(run, reference)
    # A folder holding only what a run killed at its very start left counts as empty: a new run starts there.
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / ".lock").write_text("pid 1 on elsewhere\n")
    (fresh / ".config.toml.zz.tmp").write_text("[")
    assert main(["train", *ARGS, "--run-dir", str(fresh)]) == 0
    assert not (fresh / ".config.toml.zz.tmp").exists()
    assert_same_run(fresh, reference)


# ---------------------------------------------------------------------- one writer per folder
def test_a_second_training_of_the_same_folder_is_refused(tmp_path):
    run = tmp_path / "run"
    endless = ["--steps", "1e9", *ARGS[2:]]  # the first one may not finish while the second starts
    first = start(run, "--resume", args=endless)
    try:
        wait_for_rows(run, 1, first)
        argv = [UNN, "train", *endless, "--run-dir", str(run), "--resume"]
        second = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second.stderr
        assert second.stderr.count("\n") == 1 and "Traceback" not in second.stderr
        assert f"run folder {run} is in use by another training (pid {first.pid} on " in second.stderr
        assert first.poll() is None  # the first one trains on, untouched
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
    # The kernel dropped the killed process's lock: the folder can be taken again.
    with run_lock(run) as locked:
        assert locked
    with run_lock(run), pytest.raises(FolderBusy, match="is in use by another training"):  # noqa: SIM117
        with run_lock(run):
            pass


# ---------------------------------------------------------------------- Ctrl-C
def test_ctrl_c_prints_one_line_exits_130_and_keeps_the_checkpoint(reference, tmp_path):
    run = tmp_path / "run"
    child = start(run)
    wait_for_rows(run, 13, child)  # past the first checkpoint
    child.send_signal(signal.SIGINT)
    out, err = child.communicate(timeout=60)
    assert child.returncode == 130, err
    assert "Traceback" not in err and err.count("\n") == 1, err
    checkpoint_step = read_torch_file(run / "checkpoint.pt", "checkpoint")["ppo"]["global_step"]
    assert checkpoint_step % (10 * BATCH) == 0 and checkpoint_step >= 1280
    line = err.strip()
    assert line.startswith("interrupted at step ") and "; continue with --resume" in line
    step = int(line.split()[3].rstrip(";"))
    if step != checkpoint_step:
        assert line.endswith(f"(from its checkpoint at step {checkpoint_step})")
    assert step >= checkpoint_step and temp_files(run) == []
    assert main(["train", *ARGS, "--run-dir", str(run), "--resume"]) == 0
    assert_same_run(run, reference)


def test_interrupted_train_raises_training_interrupted(tmp_path):
    config = TrainConfig(total_steps=768, eval_presets=0, env={"num_envs": 8}, ppo=PPOConfig(num_steps=16))

    def stop(step: int, total: int) -> None:
        if step == 3 * 128:
            raise KeyboardInterrupt

    with pytest.raises(TrainingInterrupted) as e:
        train(config, tmp_path / "run", progress=stop)
    assert (
        str(e.value) == "interrupted at step 384; continue with --resume (from the start: there is no checkpoint yet)"
    )
    assert isinstance(e.value, KeyboardInterrupt)  # code that catches Ctrl-C still does


# ---------------------------------------------------------------------- a full disk
def test_a_full_disk_gives_one_line_keeps_the_checkpoint_and_resumes(reference, tmp_path):
    if shutil.which("unshare") is None:
        pytest.skip("no unshare here to mount a small tmpfs")
    probe = subprocess.run(
        ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", f"mount -t tmpfs -o size=64k tmpfs {tmp_path}"],
        capture_output=True,
    )
    if probe.returncode != 0:
        pytest.skip(f"no user namespace with a tmpfs here: {probe.stderr.decode().strip()}")
    mnt, copy = tmp_path / "mnt", tmp_path / "after"
    mnt.mkdir()
    train_args = " ".join([str(UNN), "train", *ARGS, "--run-dir", str(mnt / "run")])
    # 300 kB hold the run and its first checkpoint (155 kB) but not a second one beside it (the
    # atomic write needs both): the second checkpoint's write meets a really full disk.
    script = f"""
        set -u
        mount -t tmpfs -o size=300k tmpfs {mnt}
        {train_args} > {tmp_path}/out1 2> {tmp_path}/err1; echo $? > {tmp_path}/rc1
        cp -r {mnt}/run {tmp_path}/full
        mount -o remount,size=8m {mnt}
        {train_args} --resume > {tmp_path}/out2 2> {tmp_path}/err2; echo $? > {tmp_path}/rc2
        cp -r {mnt}/run {copy}
    """
    subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script], check=True, timeout=600)
    err = (tmp_path / "err1").read_text()
    assert (tmp_path / "rc1").read_text().strip() == "1", err
    assert re.fullmatch(
        f"error: cannot write {mnt}/run/(checkpoint.pt|metrics.csv): No space left on device; "
        "the run folder keeps its last checkpoint: continue with --resume\n",
        err,
    ), err
    full = tmp_path / "full"
    assert read_checkpoint(full / "checkpoint.pt")["ppo"]["global_step"] == 10 * BATCH  # the first one, intact
    assert temp_files(full) == []
    assert (tmp_path / "rc2").read_text().strip() == "0", (tmp_path / "err2").read_text()
    assert_same_run(copy, reference)


# ---------------------------------------------------------------------- resumed == uninterrupted
@pytest.mark.parametrize(
    "kwargs",
    [
        {"agent": "baseline", "env": {"task": "catcher", "robots": ("arm4",), "num_envs": 4}},
        {"agent": "notice", "env": {"task": "double-catcher", "robots": ("arm3", "arm4"), "num_envs": 4}},
        {"agent": "notice", "env": {"num_envs": 4}, "noise_correlation": 0.9},  # the noise process is resumed too
    ],
    ids=["catcher-baseline", "double-catcher-notice", "catcher-notice-correlated-noise"],
)
def test_a_resumed_run_equals_the_uninterrupted_one(tmp_path, kwargs):
    kwargs = dict(kwargs)
    ppo = PPOConfig(num_steps=16, noise_correlation=kwargs.pop("noise_correlation", 0.0))
    config = TrainConfig(**kwargs, total_steps=9 * 64, eval_presets=4, checkpoint_every=3, ppo=ppo)
    train(config, tmp_path / "a")

    def stop(step: int, total: int) -> None:
        if step == 5 * 64:
            raise KeyboardInterrupt

    with pytest.raises(TrainingInterrupted, match="interrupted at step 320; .*checkpoint at step 192"):
        train(config, tmp_path / "b", progress=stop)
    train(config, tmp_path / "b", resume=True)
    a, b = tmp_path / "a", tmp_path / "b"
    assert (a / "metrics.csv").read_text() == (b / "metrics.csv").read_text()
    for key in ("presets", "returns", "success"):
        assert np.array_equal(np.load(a / "eval_presets.npz")[key], np.load(b / "eval_presets.npz")[key]), key
    ca, cb = read_checkpoint(a / "checkpoint.pt"), read_checkpoint(b / "checkpoint.pt")
    assert _flat(ca["ppo"]) == _flat(cb["ppo"]) and _flat(ca["env"]) == _flat(cb["env"])


def test_a_checkpoint_without_env_state_still_resumes(tmp_path):
    """Checkpoints written before the env state was saved resume as they did: new episodes, each step once."""
    config = TrainConfig(
        total_steps=12 * 64, eval_presets=0, checkpoint_every=5, env={"num_envs": 4}, ppo={"num_steps": 16}
    )

    def stop(step: int, total: int) -> None:
        if step == 7 * 64:
            raise KeyboardInterrupt

    run = tmp_path / "run"
    with pytest.raises(TrainingInterrupted):
        train(config, run, progress=stop)
    old = read_checkpoint(run / "checkpoint.pt")
    del old["env"], old["ppo"]["episode_return"], old["ppo"]["episode_length"]
    atomic_torch_save(old, run / "checkpoint.pt")
    train(config, run, resume=True)
    assert metrics_steps(run) == [64.0 * k for k in range(1, 13)]


def test_a_resume_with_another_thread_count_says_its_numbers_differ(tmp_path):
    """The torch thread count is part of the arithmetic (`unn --threads`): the checkpoint and train.json
    record it, and a resume with another count warns that it no longer equals an uninterrupted run."""
    config = TrainConfig(
        total_steps=6 * 64, eval_presets=0, checkpoint_every=2, env={"num_envs": 4}, ppo={"num_steps": 16}
    )

    def stop(step: int, total: int) -> None:
        if step == 3 * 64:
            raise KeyboardInterrupt

    run, before = tmp_path / "run", torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with pytest.raises(TrainingInterrupted):
            train(config, run, progress=stop)
        assert read_checkpoint(run / "checkpoint.pt")["threads"] == 2
        torch.set_num_threads(1)
        with pytest.warns(UserWarning, match=r"resuming with 1 torch thread\(s\) a run trained with 2 so far"):
            train(config, run, resume=True)
    finally:
        torch.set_num_threads(before)
    assert json.loads((run / "train.json").read_text())["threads"] == 1
    assert metrics_steps(run) == [64.0 * k for k in range(1, 7)]
