"""End-to-end runs of the ``unn`` command line on tiny budgets: run folders, their numbers, and errors."""

from __future__ import annotations

import contextlib
import io
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from unn.algorithm.ppo import PPOConfig
from unn.bases.files import load_bases
from unn.cli import main
from unn.evaluation import evaluate
from unn.experiments.artifacts import load_policy, transfer_policy
from unn.experiments.train import EnvConfig, TrainConfig, train
from unn.files import read_torch_file
from unn.policy.notice import Notice
from unn.robots import preset_arm

TINY = ["--num-envs", "16", "--rollout", "32"]


@pytest.fixture(scope="module", autouse=True)
def wide_console():
    """Rich wraps at the terminal width; a wide one keeps each printed result on one line."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("COLUMNS", "200")
        yield


def run_cli(argv: list[str]) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main([str(a) for a in argv])
    return code, out.getvalue()


def csv_steps(run: Path) -> list[float]:
    lines = (run / "metrics.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[0] == "step"
    return [float(line.split(",")[0]) for line in lines[1:]]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="module")
def notice_run(runs) -> tuple[Path, str]:
    run = runs / "notice"
    code, out = run_cli(
        ["train", "--robot", "arm3", "--steps", "8192", *TINY, "--eval-presets", "32", "--run-dir", run]
    )
    assert code == 0, out
    return run, out


@pytest.fixture(scope="module")
def baseline_run(runs) -> tuple[Path, str]:
    run = runs / "baseline"
    argv = ["train", "--agent", "baseline", "--steps", "1024", *TINY, "--eval-presets", "32", "--run-dir", run]
    code, out = run_cli(argv)
    assert code == 0, out
    return run, out


# ---------------------------------------------------------------------- train / evaluate / compare
def test_train_notice_writes_a_complete_run_folder(notice_run):
    run, out = notice_run
    for name in ("config.toml", "metrics.csv", "checkpoint.pt", "notice.pt", "bases_0.pt", "eval.json"):
        assert (run / name).is_file(), name
    assert not list(run.glob(".*.tmp")) and not list(run.glob("*.tmp"))
    config = tomllib.loads((run / "config.toml").read_text())
    assert config["agent"] == "notice" and config["env"]["robots"] == ["arm3"] and config["bases"]["types"] == ["A"]
    assert config["total_steps"] == 8192 and config["env"]["num_envs"] == 16 and config["ppo"]["num_steps"] == 32
    # 16 iterations of 16 envs x 32 steps.
    assert csv_steps(run) == [512.0 * k for k in range(1, 17)]
    assert read_torch_file(run / "checkpoint.pt", "checkpoint")["ppo"]["global_step"] == 8192
    summary = json.loads((run / "eval.json").read_text())
    assert summary["episodes"] == 32 and summary["train_steps"] == 8192
    assert 0 <= summary["successes"] <= 32 and np.isfinite(summary["mean_return"])
    assert "trained 8192 steps" in out
    rate, mean = summary["success_rate"], summary["mean_return"]
    assert f"presets: {summary['successes']}/32 successes ({rate:.1%}), mean return {mean:.1f}" in out
    per_preset = np.load(run / "eval_presets.npz")
    assert per_preset["presets"].tolist() == list(range(32))
    assert int(per_preset["success"].sum()) == summary["successes"]
    assert per_preset["returns"].mean() == pytest.approx(mean)
    notice = Notice.load(run / "notice.pt")
    assert notice.signature.task_id == "unn/Catcher-v1" and notice.signature.n_robots == 1
    assert float(notice.norm.count) > 8192  # the statistics of every training input travel with the notice
    arm, forward, inverse = load_bases(run / "bases_0.pt", preset_arm("arm3"))
    assert forward.kind == inverse.kind == "A"


def test_evaluate_json_equals_a_direct_evaluation(notice_run, capsys):
    run, _ = notice_run
    assert main(["evaluate", str(run), "--presets", "32", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    policy, config = load_policy(run)
    direct = evaluate(config.env_id, policy, 32, **config.env_kwargs()).summary()
    assert printed == direct
    # The files reproduce the agent evaluated at the end of training.
    at_training = json.loads((run / "eval.json").read_text())
    assert printed["successes"] == at_training["successes"]
    assert printed["mean_return"] == pytest.approx(at_training["mean_return"], abs=1e-9)


def test_train_baseline_and_compare(notice_run, baseline_run, capsys):
    run, out = baseline_run
    assert (run / "agent.pt").is_file() and not (run / "notice.pt").exists()
    assert csv_steps(run) == [512.0, 1024.0]
    assert "trained 1024 steps" in out
    assert main(["compare", str(notice_run[0]), str(run), "--presets", "32"]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if "32 presets" in line)
    counts = [int(c) for c in re.findall(r"\d+", row.replace("32 presets", ""))]
    assert len(counts) == 4 and sum(counts) == 32
    first = np.load(notice_run[0] / "eval_presets.npz")["success"]
    second = np.load(run / "eval_presets.npz")["success"]
    assert counts == [
        int((first & second).sum()),
        int((~first & ~second).sum()),
        int((first & ~second).sum()),
        int((~first & second).sum()),
    ]


def test_transfer_to_arm5(notice_run, capsys):
    notice = notice_run[0] / "notice.pt"
    assert main(["transfer", str(notice), "--robot", "arm5", "--bases", "A", "--presets", "32"]) == 0
    out = capsys.readouterr().out
    policy = transfer_policy(notice, "catcher", [preset_arm("arm5")], ["A"])
    assert [b.arm.name for b in policy.outputs] == ["arm5"]
    s = evaluate("unn/Catcher-v1", policy, 32, robot="arm5").summary()
    expected = f"(A bases, zero-shot): {s['successes']}/32 successes ({s['success_rate']:.1%}), "
    assert expected + f"mean return {s['mean_return']:.1f}" in out


def test_transfer_online_on_a_robot_whose_joint_is_locked(capsys):
    """`--online` wraps the A output bases in the online ones (unn.bases.online), as `transfer_policy(online=True)`."""
    notice, locked = "pretrained/catcher_arm3_A_study2_s0.pt", "experiments/changes/locked_joint.toml"
    argv = ["transfer", notice, "--robot", "arm5", "--change", locked, "--presets", "16"]
    assert main([*argv, "--online"]) == 0
    out = capsys.readouterr().out
    policy = transfer_policy(notice, "catcher", [preset_arm("arm5")], ["A"], changes=[locked], online=True)
    assert [b.kind for b in policy.outputs] == ["online"]
    s = evaluate("unn/Catcher-v1", policy, 16, robot="arm5", change=locked).summary()
    assert f"(A online bases, predict auto, zero-shot): {s['successes']}/16 successes" in out


def test_train_c_bases_under_the_frozen_notice(notice_run, runs):
    notice = notice_run[0] / "notice.pt"
    run = runs / "bases_c"
    argv = ["train", "--agent", "bases", "--bases", "C", "--notice", notice, "--robot", "arm5", "--steps", "1024"]
    code, out = run_cli([*argv, *TINY, "--eval-presets", "16", "--run-dir", run])
    assert code == 0, out
    assert "trained 1024 steps" in out
    arm, forward, inverse = load_bases(run / "bases_0.pt", preset_arm("arm5"))
    assert (forward.kind, inverse.kind) == ("A", "C") and arm.name == "arm5"
    assert json.loads((run / "eval.json").read_text())["episodes"] == 16
    # The notice stayed frozen: weights and statistics are those of the file it was given.
    before, after = Notice.load(notice), Notice.load(run / "notice.pt")
    for (name, x), (_, y) in zip(before.state_dict().items(), after.state_dict().items(), strict=True):
        assert torch.equal(x, y), name
    # ... while the C base trained: its statistics, primed on 100k samples, saw every rollout input.
    assert float(inverse.norm.count) == pytest.approx(100_000 + 1024, abs=1e-3)


def test_render_writes_a_gif(notice_run, runs, capsys):
    out_path = runs / "gifs" / "x.gif"
    assert main(["render", "--agent", str(notice_run[0]), "--out", str(out_path)]) == 0
    steps = int(re.search(r"preset 0, (\d+) steps", capsys.readouterr().out).group(1))
    with Image.open(out_path) as gif:
        assert gif.format == "GIF"
        assert gif.size == (320, 320)
        # One frame at the start and one every second step (identical frames may be merged).
        assert 1 < gif.n_frames <= 1 + (steps + 1) // 2


def test_double_catcher_notice(runs):
    run = runs / "double"
    argv = ["train", "--task", "double-catcher", "--robot", "arm3", "arm4", "--steps", "1024", *TINY]
    code, out = run_cli([*argv, "--eval-presets", "16", "--run-dir", run])
    assert code == 0, out
    assert "trained 1024 steps" in out
    for k, name in enumerate(("arm3", "arm4")):
        assert load_bases(run / f"bases_{k}.pt", preset_arm(name))[0].name == name
    notice = Notice.load(run / "notice.pt")
    assert notice.signature.task_id == "unn/DoubleCatcher-v1"
    assert notice.signature.n_robots == 2 and notice.signature.n_outputs == 6
    assert json.loads((run / "eval.json").read_text())["episodes"] == 16


# ---------------------------------------------------------------------- resume
def test_interrupted_run_resumes_to_the_budget(tmp_path, capsys):
    run = tmp_path / "run"
    # Exactly what `unn train --steps 1536 --num-envs 8 --rollout 16 --eval-presets 0` builds: 12 iterations,
    # a checkpoint after iteration 10.
    config = TrainConfig(total_steps=1536, eval_presets=0, env=EnvConfig(num_envs=8), ppo=PPOConfig(num_steps=16))

    def interrupt(step: int, total: int) -> None:
        if step == 11 * 128:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(config, run, progress=interrupt)
    assert read_torch_file(run / "checkpoint.pt", "checkpoint")["ppo"]["global_step"] == 1280
    assert csv_steps(run)[-1] == 1408  # one iteration past the checkpoint, to be redone

    argv = ["train", "--steps", "1536", "--num-envs", "8", "--rollout", "16", "--eval-presets", "0", "--run-dir", run]
    # Without --resume the folder is refused, and nothing in it changes.
    assert main([str(a) for a in argv]) == 2
    assert "is not empty: pass resume=True (--resume)" in capsys.readouterr().err
    assert csv_steps(run)[-1] == 1408
    # Resuming with other arguments is refused too.
    assert main([str(a) for a in argv[:2]] + ["2048"] + [str(a) for a in argv[3:]] + ["--resume"]) == 2
    assert "another config (total_steps: 1536 in the folder, 2048 given)" in capsys.readouterr().err

    assert main([str(a) for a in argv] + ["--resume"]) == 0
    assert "trained 1536 steps" in capsys.readouterr().out
    steps = csv_steps(run)
    assert steps == [128.0 * k for k in range(1, 13)]  # the budget, each step once
    assert read_torch_file(run / "checkpoint.pt", "checkpoint")["ppo"]["global_step"] == 1536
    assert Notice.load(run / "notice.pt").signature.task_id == "unn/Catcher-v1"


# ---------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--bogus"], "unrecognized arguments: --bogus"),
        (["train", "--num-envs", "0"], "must be a positive integer"),
        (["train", "--steps", "many"], "must be a number of env steps, got 'many'"),
        (["train", "--ppo.gamma", "x"], "invalid float value: 'x'"),
        (["train", "--task", "ping-pong"], "unknown task 'ping-pong'; tasks are ['catcher', 'double-catcher']"),
        (["train", "--agent", "nobody"], "invalid choice: 'nobody'"),
        (["evaluate", "run", "--presets", "0"], "must be a positive integer"),
        (["train", "--steps", "-5"], "must be a whole number of env steps, 1 .. 1e+10, got -5"),
        ([], "the following arguments are required: command"),
    ],
)
def test_bad_arguments_give_a_usage_message(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: unn") and message in err
    assert "Traceback" not in err


def test_transfer_online_with_the_prediction_for_the_inverse_kinematics_only(capsys, monkeypatch):
    """`--predict ik` reaches the online bases (`unn.bases.online.PREDICT`) that the CLI evaluates."""
    import unn.experiments.artifacts as artifacts

    built, build = [], artifacts.transfer_policy

    def recording(*args, **kwargs):
        built.append(build(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(artifacts, "transfer_policy", recording)
    notice, delay = "pretrained/catcher_arm3_A_study2_s0.pt", "experiments/changes/delay.toml"
    argv = ["transfer", notice, "--robot", "arm3", "--change", delay, "--presets", "8", "--online", "--predict", "ik"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    (policy,) = built
    assert [b.predict for b in policy.outputs] == ["ik"] and set(policy.outputs[0].memory.latency) == {2}  # found
    again = build(notice, "catcher", [preset_arm("arm3")], ["A"], changes=[delay], online=True, predict="ik")
    s = evaluate("unn/Catcher-v1", again, 8, robot="arm3", change=delay).summary()
    assert f"(A online bases, predict ik, zero-shot): {s['successes']}/8 successes" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--num-envs", "100000", "--steps", "1e7"], "EnvConfig.num_envs must be in 1 .. 6400, got 100000"),
        (["train", "--robot", "arm9"], "unknown robot preset 'arm9'"),
        (["train", "--agent", "bases"], "agent=bases needs notice_path"),
        (
            ["train", "--task", "double-catcher", "--robot", "arm3", "arm3", "--bases", "A", "C"],
            "a notice is trained through fixed bases (A, B or S) or together with trained ones",
        ),
        (["train", "--task", "double-catcher", "--robot", "arm3"], "takes 2 robot(s)"),
        (["transfer", "missing.pt", "--robot", "arm5"], "notice file missing.pt does not exist"),
        (["transfer", "n.pt", "--robot", "arm5", "--bases", "B", "--online"], "online adaptation wraps A output bases"),
        (["transfer", "n.pt", "--robot", "arm5", "--predict", "ik"], "give --online too"),
        (["render", "--agent", "nowhere"], "nowhere is not a run folder"),
    ],
)
def test_bad_values_give_a_clear_error(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written outside
    assert main(argv) == 2
    out = capsys.readouterr()
    assert out.err.startswith("error:") and message in out.err and out.err.count("\n") == 1
    assert "Traceback" not in out.out + out.err
    assert list(tmp_path.iterdir()) == []


def test_a_notice_into_another_task_is_refused(notice_run, capsys):
    notice = notice_run[0] / "notice.pt"
    assert main(["transfer", str(notice), "--task", "double-catcher", "--robot", "arm3", "arm4"]) == 2
    out = capsys.readouterr().err
    assert "does not fit this task/robot" in out and "task_id" in out and "n_robots" in out


def test_console_script_help_and_usage_error():
    unn = Path(sys.executable).with_name("unn")
    done = subprocess.run([unn, "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0
    for command in ("train", "evaluate", "compare", "transfer", "render", "oracle", "demo"):
        assert command in done.stdout
    done = subprocess.run([unn, "train", "--steps"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "expected one argument" in done.stderr and "Traceback" not in done.stderr


def test_demo_end_to_end_on_a_tiny_budget(tmp_path):
    out = tmp_path / "demo"
    code, text = run_cli(["demo", "--out", out, "--steps", 8192, "--presets", 16])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    names = {"oracle arm3", "baseline R3", "notice R3A", "notice R3A -> arm5 A", "notice R3A -> arm6 A"}
    assert names | {"notice R3A -> arm5 C", "table1_arm3"} == set(summary)
    assert all(summary[name]["episodes"] == 16 for name in names)
    assert sum(summary["table1_arm3"].values()) == 16
    assert summary["oracle arm3"]["successes"] >= 12  # the oracle does not need training
    frames = Image.open(out / "notice_arm3_on_arm5_C.gif").n_frames
    assert frames > 1
    # A second run in the same folder skips the finished trainings.
    code, text = run_cli(["demo", "--out", out, "--steps", 8192, "--presets", 16])
    assert code == 0 and text.count("is done, skipped") == 3


def test_threads_sets_the_processs_torch_threads_and_its_runs_repeat(tmp_path):
    """`--threads 2`: the run records it, the same seed and count give the same numbers, and the CLI
    leaves its own process's setting as it sets it (library calls never change it)."""
    before = torch.get_num_threads()
    try:
        for name in ("a", "b"):
            argv = ["train", *TINY, "--steps", "1024", "--eval-presets", "0", "--threads", "2"]
            assert run_cli([*argv, "--run-dir", tmp_path / name])[0] == 0
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert json.loads((tmp_path / "a" / "train.json").read_text())["threads"] == 2
    assert (tmp_path / "a" / "metrics.csv").read_text() == (tmp_path / "b" / "metrics.csv").read_text()


def test_oracle_of_the_double_catcher_from_the_command_line(tmp_path):
    gif = tmp_path / "dc.gif"
    code, out = run_cli(["oracle", "--task", "double-catcher", "--presets", 4, "--num-envs", 4, "--gif", gif])
    assert code == 0
    assert "double-catcher: successes on 4 presets" in out and "arm3+arm3" in out
    assert f"wrote {gif} (oracle, arm3+arm3, preset 0" in out and Image.open(gif).n_frames > 1
