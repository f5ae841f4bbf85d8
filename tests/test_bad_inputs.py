"""A corpus of bad inputs over the command line, the files and the env API.

Every case must give one clear line (no traceback), exit code 2 on the command line, and leave
nothing written: the working folder stays empty and the input files are unchanged, byte for
byte. The command-line cases run in-process on tiny budgets and are refused before any training
or simulation, so each takes milliseconds; a few also run as real subprocesses.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from unn.bases.files import load_bases, make_bases, save_bases
from unn.cli import main
from unn.evaluation import ZeroPolicy, evaluate
from unn.experiments.run_folder import read_checkpoint
from unn.experiments.train import TrainConfig, signature_for, train
from unn.files import atomic_torch_save, read_torch_file
from unn.policy.notice import Notice
from unn.robots import preset_arm

RESUMABLE = ["--steps", "256", "--num-envs", "4", "--rollout", "16", "--eval-presets", "0"]
"""The arguments of the small run the resume cases point at (4 iterations of 4 envs x 16 steps)."""
TINY = ["--steps", "4096", "--num-envs", "4", "--rollout", "16", "--eval-presets", "2"]


# ---------------------------------------------------------------------- damaged files
def flip_tensor_bytes(path: Path, out: Path, n: int = 64) -> Path:
    """Copy ``path`` with ``n`` bytes flipped inside its largest tensor record: the zip stays readable
    (torch does not check its CRCs), only the numbers change."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        info = max((i for i in archive.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    # A stored record's data follows its 30-byte local header, its name and its extra field.
    name_length = int.from_bytes(data[info.header_offset + 26 : info.header_offset + 28], "little")
    extra_length = int.from_bytes(data[info.header_offset + 28 : info.header_offset + 30], "little")
    start = info.header_offset + 30 + name_length + extra_length
    for k in np.random.default_rng(0).choice(info.file_size, size=min(n, info.file_size), replace=False):
        data[start + int(k)] ^= 0xFF
    out.write_bytes(bytes(data))
    return out


def catcher_notice(robot: str = "arm3") -> Notice:
    env = gym.make_vec("unn/Catcher-v1", num_envs=1, vectorization_mode="vector_entry_point", robot=robot)
    return Notice(signature_for(env, "unn/Catcher-v1"))


def double_notice() -> Notice:
    env = gym.make_vec(
        "unn/DoubleCatcher-v1", num_envs=1, vectorization_mode="vector_entry_point", robots=("arm3", "arm3")
    )
    return Notice(signature_for(env, "unn/DoubleCatcher-v1"))


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every file's bytes and every folder (None) under ``root``."""
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """Bad (and a few good) input files, made once: arm files, notices, bases, run folders."""
    root = tmp_path_factory.mktemp("inputs")
    (root / "folder.toml").mkdir()
    (root / "afile").write_text("not a folder\n")
    (root / "binary.toml").write_bytes(bytes(range(256)) * 4)
    (root / "broken.toml").write_text("link_lengths = [0.4, \n")
    (root / "nan.toml").write_text(
        "link_lengths = [nan, nan, nan]\nlink_masses = [0.4, 0.4, 0.4]\n"
        "joint_lower = [0.0, -2.6, -2.6]\njoint_upper = [3.1, 2.6, 2.6]\n"
    )
    notice = catcher_notice().save(root / "notice.pt")
    double_notice().save(root / "double_notice.pt")
    Notice(dataclasses.replace(catcher_notice().signature, task_id="me/Other-v0")).save(root / "other_env.pt")
    flip_tensor_bytes(notice, root / "flipped.pt")
    data = notice.read_bytes()
    (root / "truncated.pt").write_bytes(data[: len(data) // 2])
    broken = catcher_notice()
    with torch.no_grad():
        broken.net[0].weight[0, 0] = float("nan")
    broken.save(root / "nan_notice.pt")
    arm4 = preset_arm("arm4")
    save_bases(root / "bases_arm4.pt", arm4, *make_bases(arm4, "A"))

    # A small finished run, and damaged copies of it.
    run = root / "run"
    assert main(["train", *RESUMABLE, "--run-dir", str(run)]) == 0
    config_text = (run / "config.toml").read_text()
    assert "\ntotal_steps = 256\n" in config_text
    for name, damage in {
        "run_broken_config": lambda r: (r / "config.toml").write_text("[ppo\n"),
        "run_binary_config": lambda r: (r / "config.toml").write_bytes(b"\xff\xfe\x00" * 50),
        "run_wrong_type": lambda r: (r / "config.toml").write_text(
            config_text.replace("\ntotal_steps = 256\n", '\ntotal_steps = "many"\n')
        ),
        "run_unknown_field": lambda r: (r / "config.toml").write_text('colour = "red"\n' + config_text),
        "run_other_config": lambda r: (r / "config.toml").write_text(
            config_text.replace("\ntotal_steps = 256\n", "\ntotal_steps = 8192\n")
        ),
        # A folder of an older version: config.json, flat (task, robots, num_envs at the top).
        "run_broken_legacy_config": lambda r: ((r / "config.toml").unlink(), (r / "config.json").write_text("{no")),
        "run_list_legacy_config": lambda r: ((r / "config.toml").unlink(), (r / "config.json").write_text("[1, 2]")),
        "run_flipped_checkpoint": lambda r: flip_tensor_bytes(run / "checkpoint.pt", r / "checkpoint.pt"),
        "run_bad_metrics": lambda r: (r / "metrics.csv").write_text("step,return_mean\n64,abc\n"),
        "run_flipped_notice": lambda r: flip_tensor_bytes(run / "notice.pt", r / "notice.pt"),
        "run_nan_notice": lambda r: shutil.copy(root / "nan_notice.pt", r / "notice.pt"),
        "run_no_config": lambda r: (r / "config.toml").unlink(),
    }.items():
        shutil.copytree(run, root / name)
        damage(root / name)
    (root / "not_a_run").mkdir()
    (root / "not_a_run" / "notes.txt").write_text("my notes\n")

    # A double-catcher run folder (1500 presets), made without training.
    double = root / "run_double"
    double.mkdir()
    config = TrainConfig(env={"task": "double-catcher", "num_envs": 4}, ppo={"num_steps": 16})
    (double / "config.toml").write_text(config.to_toml())
    double_notice().save(double / "notice.pt")
    for k in range(2):
        save_bases(double / f"bases_{k}.pt", preset_arm("arm3"), *make_bases(preset_arm("arm3"), "A"))
    return root


@pytest.fixture
def workdir(tmp_path, monkeypatch) -> Path:
    """An empty current folder: a refused command may not write anything in it."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COLUMNS", "80")  # narrow: a long error must still be one line
    return tmp_path


# ---------------------------------------------------------------------- the command line
CLI_CASES = [
    # train: robots
    ("robot-folder", ["train", "--robot", "{I}/folder.toml"], "arm file {I}/folder.toml is a folder, not a TOML file"),
    ("robot-binary", ["train", "--robot", "{I}/binary.toml"], "arm file {I}/binary.toml is not a TOML file"),
    ("robot-broken-toml", ["train", "--robot", "{I}/broken.toml"], "arm file {I}/broken.toml is not valid TOML"),
    ("robot-nan", ["train", "--robot", "{I}/nan.toml"], "link_lengths[0] must be a positive finite number, got nan"),
    ("robot-markup", ["train", "--robot", "[nan, nan]"], "unknown robot preset '[nan, nan]'"),
    ("robot-missing", ["train", "--robot", "{I}/missing.toml"], "arm file {I}/missing.toml does not exist"),
    ("robot-preset", ["train", "--robot", "arm9"], "unknown robot preset 'arm9'"),
    ("double-one-robot", ["train", "--task", "double-catcher", "--robot", "arm3"], "takes 2 robot(s)"),
    ("catcher-two-robots", ["train", "--robot", "arm3", "arm4"], "takes 1 robot(s)"),
    # train: budgets and seeds
    (
        "steps-inf",
        ["train", "--steps", "inf"],
        "argument --total-steps/--steps: must be a whole number of env steps, 1 .. 1e+10",
    ),
    ("steps-nan", ["train", "--steps", "nan"], "got nan"),
    ("steps-1e30", ["train", "--steps", "1e30"], "1 .. 1e+10, got 1e30"),
    ("steps-zero", ["train", "--steps", "0"], "1 .. 1e+10, got 0"),
    ("steps-negative", ["train", "--steps", "-4096"], "got -4096"),
    ("steps-fraction", ["train", "--steps", "4096.5"], "got 4096.5"),
    ("steps-word", ["train", "--steps", "lots"], "must be a number of env steps, got 'lots'"),
    ("steps-below-batch", ["train", "--steps", "32", "--num-envs", "4", "--rollout", "16"], "less than one rollout"),
    ("seed-negative", ["train", "--seed", "-1"], "argument --seed: must be in 0 .. 4294967295, got -1"),
    ("seed-2**70", ["train", "--seed", str(2**70)], f"got {2**70}"),
    ("seed-fraction", ["train", "--seed", "1.5"], "must be a whole number, got '1.5'"),
    ("threads-zero", ["train", "--threads", "0"], "argument --threads: must be in 1 .. 256, got 0"),
    ("threads-word", ["evaluate", "runs/x", "--threads", "two"], "argument --threads: must be a whole number"),
    ("num-envs-huge", ["train", *TINY[:2], "--num-envs", "100000"], "EnvConfig.num_envs must be in 1 .. 6400"),
    ("num-envs-zero", ["train", "--num-envs", "0"], "must be a positive integer"),
    (
        "num-envs-inf",
        ["train", "--num-envs", "inf"],
        "argument --env.num-envs/--num-envs: must be a positive integer, got inf",
    ),
    ("num-envs-fraction", ["train", "--num-envs", "2.7"], "must be a positive integer, got 2.7"),
    ("jobs-nan", ["tune", "--jobs", "nan"], "argument --jobs: must be a positive integer, got nan"),
    ("rollout-huge", ["train", "--num-envs", "4", "--rollout", "1000000"], "is more than 1048576 transitions"),
    # train: evaluation presets
    ("eval-presets-5000", ["train", *TINY[:6], "--eval-presets", "5000"], "in 0 .. 2000 (the catcher's presets)"),
    (
        "eval-presets-double",
        ["train", "--task", "double-catcher", *TINY[:6], "--eval-presets", "2000"],
        "in 0 .. 1500 (the double-catcher's presets), got 2000",
    ),
    ("eval-presets-negative", ["train", "--eval-presets", "-1"], "must be a whole number >= 0"),
    # train: run folders
    ("run-dir-file", ["train", *TINY, "--run-dir", "{I}/afile"], "run folder {I}/afile is a file, not a folder"),
    ("run-dir-below-file", ["train", *TINY, "--run-dir", "{I}/afile/run"], "{I}/afile is a file, not a folder"),
    ("run-dir-not-empty", ["train", *RESUMABLE, "--run-dir", "{I}/run"], "is not empty: pass resume=True (--resume)"),
    ("resume-not-a-run", ["train", *TINY, "--resume", "--run-dir", "{I}/not_a_run"], "holds files but no config.toml"),
    ("resume-no-config", ["train", *RESUMABLE, "--resume", "--run-dir", "{I}/run_no_config"], "no config.toml"),
    (
        "resume-broken-config",
        ["train", *RESUMABLE, "--resume", "--run-dir", "{I}/run_broken_config"],
        "{I}/run_broken_config/config.toml is not a readable run config (damaged?): TOMLDecodeError",
    ),
    (
        "resume-binary-config",
        ["train", *RESUMABLE, "--resume", "--run-dir", "{I}/run_binary_config"],
        "{I}/run_binary_config/config.toml is not a readable run config (damaged?): UnicodeDecodeError",
    ),
    (
        "resume-wrong-type",
        ["train", *RESUMABLE, "--resume", "--run-dir", "{I}/run_wrong_type"],
        "{I}/run_wrong_type/config.toml: total_steps: expected an integer, got 'many'",
    ),
    (
        "resume-broken-legacy-config",
        ["train", *RESUMABLE, "--resume", "--run-dir", "{I}/run_broken_legacy_config"],
        "{I}/run_broken_legacy_config/config.json is not a readable run config (damaged?): JSONDecodeError",
    ),
    (
        "resume-list-legacy-config",
        ["train", *RESUMABLE, "--resume", "--run-dir", "{I}/run_list_legacy_config"],
        "config.json is not a run config: it holds a list",
    ),
    (
        "resume-other-config",
        ["train", *RESUMABLE, "--resume", "--run-dir", "{I}/run_other_config"],
        "holds a run with another config (total_steps: 8192 in the folder, 256 given)",
    ),
    (
        "resume-flipped-checkpoint",
        ["train", *RESUMABLE, "--resume", "--run-dir", "{I}/run_flipped_checkpoint"],
        "checkpoint.pt is a damaged checkpoint file: its contents do not match its checksum",
    ),
    (
        "resume-bad-metrics",
        ["train", *RESUMABLE, "--resume", "--run-dir", "{I}/run_bad_metrics"],
        "{I}/run_bad_metrics/metrics.csv is not a readable metrics log (damaged?): ValueError",
    ),
    # train: agents, bases and the frozen notice
    ("bases-no-notice", ["train", "--agent", "bases", "--bases", "C"], "agent=bases needs notice_path"),
    (
        "bases-missing-notice",
        ["train", *TINY, "--agent", "bases", "--bases", "C", "--notice", "{I}/none.pt"],
        "none.pt does not exist",
    ),  # noqa: E501
    (
        "bases-flipped-notice",
        ["train", *TINY, "--agent", "bases", "--bases", "C", "--notice", "{I}/flipped.pt"],
        "{I}/flipped.pt is a damaged notice file: its contents do not match its checksum",
    ),
    (
        "bases-nan-notice",
        ["train", *TINY, "--agent", "bases", "--bases", "C", "--notice", "{I}/nan_notice.pt"],
        "nan_notice.pt is a broken notice file: state.net.0.weight holds NaN or infinite values",
    ),
    (
        "bases-truncated-notice",
        ["train", *TINY, "--agent", "bases", "--bases", "C", "--notice", "{I}/truncated.pt"],
        "truncated.pt is not a readable notice file (truncated or corrupt?)",
    ),
    (
        "bases-foreign-notice",
        ["train", *TINY, "--agent", "bases", "--bases", "C", "--notice", "{I}/double_notice.pt"],
        "does not fit this task/robot: task_id: notice has 'unn/DoubleCatcher-v1'",
    ),
    (
        "bases-file-as-notice",
        ["train", *TINY, "--agent", "bases", "--bases", "C", "--notice", "{I}/bases_arm4.pt"],
        "is not a notice file (format 'unn-bases/1', expected unn-notice/3)",
    ),
    ("bases-not-c-or-d", ["train", "--agent", "bases", "--bases", "A", "--notice", "{I}/notice.pt"], "trains C or D"),
    ("notice-with-d", ["train", "--agent", "notice", "--bases", "D"], "trained together with C bases, not D"),
    (
        "notice-through-a-and-c",
        ["train", "--task", "double-catcher", "--robot", "arm3", "arm3", "--bases", "A", "C"],
        "fixed bases (A, B or S) or together with trained ones (C or D) on every robot, not a mix",
    ),
    ("bases-unknown", ["train", "--bases", "X"], "unknown base type 'X'"),
    ("bases-too-many", ["train", "--bases", "A", "A"], "give one base type per robot (1)"),
    ("agent-unknown", ["train", "--agent", "nobody"], "invalid choice: 'nobody'"),
    ("option-unknown", ["train", "--bogus"], "unrecognized arguments: --bogus"),
    ("task-unknown", ["train", "--task", "juggler"], "unknown task 'juggler'; tasks are"),
    # evaluate / compare
    ("evaluate-nowhere", ["evaluate", "{I}/nowhere"], "{I}/nowhere is not a run folder (no config.toml"),
    ("evaluate-broken-config", ["evaluate", "{I}/run_broken_config"], "config.toml is not a readable run config"),
    ("evaluate-unknown-field", ["evaluate", "{I}/run_unknown_field"], "unknown field(s) ['colour'] in the top level"),
    ("evaluate-flipped-notice", ["evaluate", "{I}/run_flipped_notice"], "do not match its checksum"),
    ("evaluate-nan-notice", ["evaluate", "{I}/run_nan_notice"], "holds NaN or infinite values"),
    (
        "evaluate-double-presets",
        ["evaluate", "{I}/run_double", "--presets", "1800"],
        "there are at most 1500 presets on the double-catcher, got 1800",
    ),
    ("evaluate-presets-5000", ["evaluate", "{I}/run", "--presets", "5000"], "there are at most 2000 presets"),
    ("compare-nowhere", ["compare", "{I}/run", "{I}/nowhere"], "{I}/nowhere is not a run folder"),
    ("compare-two-tasks", ["compare", "{I}/run", "{I}/run_double"], "a double-catcher run: compare runs of one task"),
    # transfer
    (
        "transfer-two-bases-one-robot",
        ["transfer", "{I}/notice.pt", "--bases", "A", "B"],
        "1 robot(s), bases ['A', 'B']",
    ),
    (
        "transfer-three-bases",
        ["transfer", "{I}/double_notice.pt", "--task", "double-catcher", "--bases", "A", "A", "B"],
        "2 robot(s), bases ['A', 'A', 'B']",
    ),
    (
        "transfer-c-bases",
        ["transfer", "{I}/notice.pt", "--bases", "C"],
        "zero-shot transfer uses bases of type A, B or S",
    ),
    (  # without --task: the notice's own (the double-catcher's two robots)
        "transfer-three-bases-task-of-the-notice",
        ["transfer", "{I}/double_notice.pt", "--bases", "A", "A", "B"],
        "2 robot(s), bases ['A', 'A', 'B']",
    ),
    ("transfer-env-of-no-task", ["transfer", "{I}/other_env.pt"], "no registered task has the env 'me/Other-v0'"),
    ("transfer-flipped", ["transfer", "{I}/flipped.pt"], "flipped.pt is a damaged notice file"),
    ("transfer-nan", ["transfer", "{I}/nan_notice.pt"], "holds NaN or infinite values"),
    ("transfer-truncated", ["transfer", "{I}/truncated.pt"], "is not a readable notice file"),
    (
        "transfer-other-task",
        ["transfer", "{I}/notice.pt", "--task", "double-catcher", "--robot", "arm3", "arm4"],
        "does not fit this task/robot",
    ),
    ("transfer-bases-of-arm4", ["transfer", "{I}/notice.pt", "--bases", "{I}/bases_arm4.pt"], "made for arm 'arm4'"),
    ("transfer-robot-folder", ["transfer", "{I}/notice.pt", "--robot", "{I}/folder.toml"], "is a folder"),
    ("transfer-presets-0", ["transfer", "{I}/notice.pt", "--presets", "0"], "must be a positive integer"),
    # render / oracle / demo
    ("render-below-file", ["render", "--out", "{I}/afile/x.gif"], "GIF file {I}/afile/x.gif cannot be written"),
    ("render-out-folder", ["render", "--out", "{I}/folder.toml"], "GIF file {I}/folder.toml is a folder, not a file"),
    ("render-preset-5000", ["render", "--preset", "5000"], "preset 5000 is out of range: there are 2000 presets"),
    ("render-preset-negative", ["render", "--preset", "-1"], "preset -1 is out of range"),
    ("render-agent-nowhere", ["render", "--agent", "{I}/nowhere"], "is not a run folder"),
    ("render-robot", ["render", "--robot", "arm9"], "unknown robot preset 'arm9'"),
    ("render-double-one-robot", ["render", "--task", "double-catcher", "--robot", "arm3"], "takes 2 robot(s)"),
    ("oracle-gif-below-file", ["oracle", "--gif", "{I}/afile/x.gif"], "cannot be written: folder {I}/afile is a file"),
    ("oracle-robot-folder", ["oracle", "--robots", "{I}/folder.toml"], "is a folder, not a TOML file"),
    ("oracle-presets-0", ["oracle", "--presets", "0"], "must be a positive integer"),
    ("oracle-presets-2001", ["oracle", "--presets", "2001"], "there are at most 2000 presets on the catcher, got 2001"),
    (
        "oracle-double-odd-robots",
        ["oracle", "--task", "double-catcher", "--robots", "arm3"],
        "give the double-catcher's robots in groups of 2, got ['arm3']",
    ),
    ("demo-steps-inf", ["demo", "--steps", "inf"], "1 .. 1e+10, got inf"),
    ("demo-seed-negative", ["demo", "--seed", "-1"], "must be in 0 .. 4294967295"),
    ("demo-out-file", ["demo", "--steps", "8192", "--out", "{I}/afile"], "demo folder {I}/afile is a file"),
    # reproduce
    ("reproduce-target", ["reproduce", "table9", "--dry-run"], "unknown target 'table9'; targets are ['table1'"),
    ("reproduce-workers-0", ["reproduce", "table1", "--workers", "0"], "must be a positive integer, got 0"),
    ("reproduce-experiments", ["reproduce", "table1", "--experiments", "{I}/nowhere"], "has no definition file"),
    ("reproduce-nothing-finished", ["reproduce", "table1", "--finished"], "no row has all its jobs finished in"),
    ("reproduce-finished-dry-run", ["reproduce", "table1", "--finished", "--dry-run"], "not allowed with argument"),
    ("no-command", [], "the following arguments are required: command"),
]


@pytest.mark.parametrize(("argv", "message"), [c[1:] for c in CLI_CASES], ids=[c[0] for c in CLI_CASES])
def test_refused_command(argv, message, inputs, workdir, capsys):
    before = snapshot(inputs)
    argv = [a.replace("{I}", str(inputs)) for a in argv]
    try:
        code = main(argv)
    except SystemExit as e:  # argparse: a usage message
        code = e.code
    out = capsys.readouterr()
    assert code == 2, out
    assert "Traceback" not in out.err + out.out
    last = out.err.splitlines()[-1]
    if out.err.startswith("usage: unn"):
        assert "error: argument" in last or "error: " in last
    else:
        assert out.err.count("\n") == 1 and last.startswith("error: "), out.err  # one line
        assert out.out == ""  # refused before anything else was printed
    assert message.replace("{I}", str(inputs)) in last
    assert list(workdir.iterdir()) == []
    assert snapshot(inputs) == before


def test_rich_does_not_eat_brackets_in_a_real_terminal(inputs, workdir, capsys, monkeypatch):
    """What the user sees when rich thinks it writes to a terminal (colour codes on): `[nan, nan]` survives."""
    monkeypatch.setenv("FORCE_COLOR", "1")
    monkeypatch.setenv("TTY_COMPATIBLE", "1")
    assert main(["train", "--robot", "[nan, nan]"]) == 2
    assert "unknown robot preset '[nan, nan]'" in capsys.readouterr().err


def test_double_catcher_default_eval_presets_follow_the_task():
    """`unn train --task double-catcher` used to evaluate 2000 of its 1500 presets after training."""
    assert TrainConfig(env={"task": "double-catcher"}).eval_presets == 1500
    assert TrainConfig().eval_presets == 2000
    from unn.cli import build_parser
    from unn.config import option_values

    args = build_parser().parse_args(["train", "--task", "double-catcher"])
    assert "eval_presets" not in option_values(args, "train")  # resolved by TrainConfig, per task


def console_script() -> Path:
    return Path(sys.executable).with_name("unn")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--steps", "1e30"], "1 .. 1e+10, got 1e30"),
        (
            ["train", "--robot", "[nan, nan]", "--steps", "4096"],
            "error: command line: [env]: unknown robot preset '[nan, nan]'",
        ),
        (["render", "--out", "{I}/afile/x.gif"], "cannot be written: folder {I}/afile is a file, not a folder"),
        (["train", *TINY, "--agent", "bases", "--bases", "D", "--notice", "{I}/flipped.pt"], "its checksum"),
    ],
)
def test_refused_command_in_a_subprocess(argv, message, inputs, tmp_path):
    before = snapshot(inputs)
    argv = [a.replace("{I}", str(inputs)) for a in argv]
    done = subprocess.run([console_script(), *argv], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr and message.replace("{I}", str(inputs)) in done.stderr
    assert done.stderr.startswith("usage: unn") or done.stderr.count("\n") == 1
    assert list(tmp_path.iterdir()) == [] and snapshot(inputs) == before


# ---------------------------------------------------------------------- files
def test_a_notice_with_flipped_bytes_is_refused(inputs):
    # torch itself loads the damaged file without complaint: only the numbers changed.
    torch.load(inputs / "flipped.pt", weights_only=True)
    with pytest.raises(ValueError, match="flipped.pt is a damaged notice file: its contents do not match its checksum"):
        Notice.load(inputs / "flipped.pt")


@pytest.mark.parametrize("seed", range(8))
def test_a_notice_with_64_random_flipped_bytes_is_refused(inputs, tmp_path, seed):
    data = bytearray((inputs / "notice.pt").read_bytes())
    for k in np.random.default_rng(seed).choice(len(data), size=64, replace=False):
        data[int(k)] ^= 0xFF
    (tmp_path / "n.pt").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"n.pt is (not a readable notice file|a damaged notice file)") as e:
        Notice.load(tmp_path / "n.pt")
    assert "\n" not in str(e.value)


def test_damaged_bases_and_checkpoint_are_refused(inputs, tmp_path):
    arm = preset_arm("arm3")
    save_bases(tmp_path / "d.pt", arm, *make_bases(arm, "D"))
    flip_tensor_bytes(tmp_path / "d.pt", tmp_path / "bases.pt")
    with pytest.raises(ValueError, match="bases.pt is a damaged bases file: its contents do not match its checksum"):
        load_bases(tmp_path / "bases.pt", arm)
    with pytest.raises(ValueError, match="checkpoint.pt is a damaged checkpoint file: its contents do not match"):
        read_checkpoint(inputs / "run_flipped_checkpoint" / "checkpoint.pt")
    # A checkpoint-looking file without PPO state.
    atomic_torch_save({"seconds": 1.0}, tmp_path / "empty.pt")
    with pytest.raises(ValueError, match="empty.pt is a damaged checkpoint file: it holds no PPO state"):
        read_checkpoint(tmp_path / "empty.pt")


def test_non_finite_weights_are_refused_at_load(inputs, tmp_path):
    with pytest.raises(ValueError, match=r"nan_notice.pt is a broken notice file: state.net.0.weight holds NaN"):
        Notice.load(inputs / "nan_notice.pt")
    arm = preset_arm("arm3")
    forward, inverse = make_bases(arm, "D")
    with torch.no_grad():
        inverse.log_std.fill_(float("inf"))
    save_bases(tmp_path / "inf.pt", arm, forward, inverse)
    with pytest.raises(ValueError, match=r"inf.pt is a broken bases file: output.state.log_std holds NaN or inf"):
        load_bases(tmp_path / "inf.pt", arm)


def test_the_checksum_survives_a_round_trip_and_covers_every_value(tmp_path):
    payload = {"format": "x/1", "w": torch.arange(6.0).reshape(2, 3).t(), "n": 3, "f": 0.1, "t": (1, "a"), "z": None}
    atomic_torch_save(payload, tmp_path / "x.pt")
    back = read_torch_file(tmp_path / "x.pt", "test")
    assert set(back) == set(payload) and torch.equal(back["w"], payload["w"])
    stored = torch.load(tmp_path / "x.pt", weights_only=True)
    for key, value in (("n", 4), ("f", 0.1000001), ("t", (1, "b")), ("z", 0), ("w", torch.zeros(3, 2))):
        atomic_write_raw = {**stored, key: value}
        torch.save(atomic_write_raw, tmp_path / "y.pt")
        with pytest.raises(ValueError, match="do not match its checksum"):
            read_torch_file(tmp_path / "y.pt", "test")


def test_a_file_without_a_checksum_loads_with_a_warning_naming_its_format(tmp_path):
    notice = catcher_notice()
    payload = {
        k: v for k, v in torch.load(notice.save(tmp_path / "n.pt"), weights_only=True).items() if k != "checksum"
    }
    torch.save(payload, tmp_path / "old.pt")
    with pytest.warns(UserWarning, match=r"old.pt \(notice file, format 'unn-notice/3'\) has no checksum"):
        old = Notice.load(tmp_path / "old.pt")
    for (name, a), (_, b) in zip(old.state_dict().items(), notice.state_dict().items(), strict=True):
        assert torch.equal(a, b), name


# ---------------------------------------------------------------------- the Python API
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"seed": -1}, r"TrainConfig.seed must be in 0 .. 4294967295, got -1"),
        ({"seed": 2**70}, r"TrainConfig.seed must be in 0 .. 4294967295"),
        ({"total_steps": math.inf}, r"TrainConfig.total_steps must be a whole number, got inf"),
        ({"total_steps": math.nan}, r"TrainConfig.total_steps must be a whole number, got nan"),
        ({"total_steps": 1e30}, r"TrainConfig.total_steps must be in 1 .. 10000000000"),
        ({"total_steps": 4096.5}, r"must be a whole number, got 4096.5"),
        ({"total_steps": "4096"}, r"TrainConfig.total_steps must be a whole number, got '4096'"),
        ({"env": {"num_envs": True}}, r"env.num_envs: expected an integer, got True"),
        ({"env": {"task": "double-catcher"}, "eval_presets": 1600}, r"in 0 .. 1500"),
        ({"checkpoint_every": 0}, r"TrainConfig.checkpoint_every must be at least 1, got 0"),
    ],
)
def test_train_config_refuses(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**kwargs)


def test_train_refuses_before_creating_the_folder(tmp_path):
    missing = str(tmp_path / "missing.pt")
    config = TrainConfig(
        agent="bases",
        notice_path=missing,
        total_steps=256,
        env={"num_envs": 4},
        bases={"types": ("C",)},
        ppo={"num_steps": 16},
    )
    with pytest.raises(ValueError, match="missing.pt does not exist"):
        train(config, tmp_path / "run")
    assert list(tmp_path.iterdir()) == []


def test_evaluate_refuses_presets_the_task_does_not_have():
    with pytest.raises(ValueError, match=r"unn/Catcher-v1 has 2000 presets \(0 .. 1999\), asked for presets 0 .. 2000"):
        evaluate("unn/Catcher-v1", ZeroPolicy(), 2001)
    with pytest.raises(ValueError, match="asked for presets -1 .. 3"):
        evaluate("unn/Catcher-v1", ZeroPolicy(), [3, -1])
    # Not whole numbers: refused, not truncated to other presets.
    with pytest.raises(ValueError, match=r"presets are whole numbers, got \[1.5, 2\]"):
        evaluate("unn/Catcher-v1", ZeroPolicy(), [1.5, 2])
    with pytest.raises(ValueError, match="presets are whole numbers, got 2.5"):
        evaluate("unn/Catcher-v1", ZeroPolicy(), 2.5)


# ---------------------------------------------------------------------- the env API
def single(env_id: str = "unn/Catcher-v1", **kwargs):
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    return env


def vector(env_id: str = "unn/Catcher-v1", num_envs: int = 4, **kwargs):
    env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)
    env.reset(seed=0)
    return env


ENV_CASES = [
    ("single-too-long", "single", np.zeros(4), r"wrong shape: expected \(3,\), got \(4,\)"),
    ("single-batched", "single", np.zeros((1, 3)), r"wrong shape: expected \(3,\), got \(1, 3\)"),
    ("single-scalar", "single", 0.5, r"wrong shape: expected \(3,\), got \(\)"),
    ("single-complex", "single", np.zeros(3, dtype=complex), "array of numbers .* got complex128"),
    ("single-strings", "single", ["a", "b", "c"], "array of numbers .* got <U1"),
    ("single-objects", "single", [0.1, None, 0.2], "array of numbers .* got object"),
    ("single-ragged", "single", [[0.1], [0.2, 0.3]], "array of numbers of shape"),
    ("single-nan", "single", np.array([0.0, np.nan, 0.0]), r"NaN or inf: \[0.0, nan, 0.0\]"),
    ("single-inf", "single", np.array([np.inf, 0.0, 0.0]), "NaN or inf"),
    ("vector-transposed", "vector", np.zeros((3, 4)), r"expected \(4, 3\) \(4 envs x \(3,\)\), got \(3, 4\)"),
    ("vector-flat", "vector", np.zeros(12), r"wrong shape: expected \(4, 3\)"),
    ("vector-extra-axis", "vector", np.zeros((4, 3, 1)), r"got \(4, 3, 1\)"),
    ("vector-one-env", "vector", np.zeros(3), r"got \(3,\)"),
    ("vector-complex", "vector", np.zeros((4, 3), dtype=np.complex64), "got complex64"),
    ("vector-nan", "vector", np.array([[0.0] * 3, [0.0] * 3, [0.0, 0.0, np.nan], [0.0] * 3]), "in env 2 of 4"),
    ("double-single-complex", "double-single", np.zeros(6, dtype=complex), "got complex128"),
    ("double-single-short", "double-single", np.zeros(3), r"expected \(6,\)"),
    ("double-vector-transposed", "double-vector", np.zeros((6, 4)), r"expected \(4, 6\)"),
    ("double-vector-complex", "double-vector", np.zeros((4, 6), dtype=complex), "got complex128"),
]


@pytest.mark.parametrize(("kind", "action", "message"), [c[1:] for c in ENV_CASES], ids=[c[0] for c in ENV_CASES])
def test_env_refuses_bad_actions(kind, action, message):
    if kind.startswith("double"):
        make, env_id = (single if kind.endswith("single") else vector), "unn/DoubleCatcher-v1"
        env = make(env_id, robots=("arm3", "arm3"))
    else:
        env = single() if kind == "single" else vector()
    before = {k: v.copy() for k, v in env.unwrapped.task.get_state().items()}
    with pytest.raises(ValueError, match=message) as e:
        env.step(action)
    assert "\n" not in str(e.value)
    after = env.unwrapped.task.get_state()  # a refused action did not step the physics
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_env_refuses_bad_resets_and_states():
    env = vector()
    with pytest.raises(ValueError, match="preset 2000 is out of range"):
        env.reset(options={"preset": [0, 1, 2, 2000]})
    with pytest.raises(ValueError, match=r"options\['reset_mask'\] must be 4 booleans"):
        env.reset(options={"reset_mask": [True, False]})
    state = env.unwrapped.get_state()
    bad = {**state, "task": {**state["task"], "bodies": state["task"]["bodies"][:2]}}
    with pytest.raises(ValueError, match=r"env state 'bodies' must be float64 \(4, 4, 6\) for this task"):
        env.unwrapped.set_state(bad)
    missing = {**state, "task": {k: v for k, v in state["task"].items() if k != "held"}}
    with pytest.raises(ValueError, match="env state 'held' must be int64 .* got nothing"):
        env.unwrapped.set_state(missing)
    other = vector(num_envs=2).unwrapped.get_state()
    with pytest.raises(ValueError, match="env state 'done' must be 4 booleans"):
        env.unwrapped.set_state({**state, "done": other["done"]})


def test_an_unwritable_run_folder_is_refused(tmp_path):
    """A folder the user may not write: by permissions, or (for root, whom permissions do not stop)
    a read-only tmpfs mounted in a user namespace."""
    target = tmp_path / "ro"
    target.mkdir()
    command = [str(console_script()), "train", *TINY, "--run-dir", str(target / "run")]
    if os.geteuid() != 0:
        target.chmod(0o555)
        done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    else:
        if shutil.which("unshare") is None:
            pytest.skip("running as root without unshare: no way to make an unwritable folder")
        script = f"mount -t tmpfs -o ro,size=64k tmpfs {target} && exec {' '.join(command)}"
        done = subprocess.run(
            ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script],
            capture_output=True,
            text=True,
            timeout=120,
        )
        if "mount" in done.stderr and done.returncode != 2:
            pytest.skip(f"no user namespace with a tmpfs here: {done.stderr.strip()}")
    assert done.returncode == 2, done.stderr
    assert done.stderr == f"error: run folder {target}/run cannot be written: no write permission in {target}\n"
    assert list(target.iterdir()) == []
