"""``unn tune`` on tiny budgets: a real Optuna study, killed mid-trial and resumed, pruning, parallel trials."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import optuna
import pytest
import torch
from optuna.trial import TrialState

from unn.algorithm.ppo import PPOConfig
from unn.cli import main
from unn.envs.tasks import get_task
from unn.evaluation import evaluate
from unn.experiments import tune as tune_module
from unn.experiments.artifacts import transfer_policy
from unn.experiments.train import EnvConfig, TrainConfig, train
from unn.experiments.tune import SEARCH_SPACE, StudySpec, TuneConfig, tune
from unn.policy.notice import Notice

# 2 trials of 1024 steps (4 iterations of 8 envs x 32 steps), evaluated on 2 presets at 512 steps and at the end.
TINY = ["--trials", 2, "--trial-steps", 1024, "--eval-presets", 2, "--eval-every", 512]
TINY += ["--num-envs", 8, "--rollout", 32, "--checkpoint-every", 1]


def run_cli(argv: list) -> tuple[int, str]:
    """Exit code, and what the command printed (stdout, then its errors on stderr) as one line."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, " ".join((out.getvalue() + err.getvalue()).split())


def load_study(run: Path) -> optuna.Study:
    return optuna.load_study(study_name=run.name, storage=f"sqlite:///{run / 'study.db'}")


def csv_steps(run: Path) -> list[float]:
    with (run / "metrics.csv").open() as f:
        return [float(row["step"]) for row in csv.DictReader(f)]


def test_a_study_killed_mid_trial_resumes_and_writes_a_train_config(tmp_path):
    run = tmp_path / "study"
    argv = ["tune", "--agent", "notice", *TINY, "--run-dir", run]
    unn = Path(sys.executable).with_name("unn")
    proc = subprocess.Popen([str(unn), *map(str, argv)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    checkpoint = run / "trials" / "1" / "seed0" / "checkpoint.pt"
    deadline = time.monotonic() + 300
    while not checkpoint.exists():  # trial 0 finished, trial 1 under way
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "the study did not reach its second trial"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stderr.close()
    study = load_study(run)
    assert [t.state for t in study.trials] == [TrialState.COMPLETE, TrialState.RUNNING]
    killed_params = study.trials[1].params
    assert set(killed_params) == {p.name for p in SEARCH_SPACE}

    # The same command again: the dead trial is failed and rerun with its parameters, from its checkpoint.
    code, out = run_cli(argv)
    assert code == 0, out
    study = load_study(run)
    assert [t.state for t in study.trials] == [TrialState.COMPLETE, TrialState.FAIL, TrialState.COMPLETE]
    retry = study.trials[2]
    assert retry.user_attrs == {"folder": "1", "resumes": 1} and retry.params == killed_params
    assert sorted(retry.intermediate_values) == [512, 1024]
    assert sorted(p.name for p in (run / "trials").iterdir() if p.is_dir()) == ["0", "1"]
    # The resumed run has every step once, as an uninterrupted one.
    for folder in ("0", "1"):
        assert csv_steps(run / "trials" / folder / "seed0") == [256.0 * k for k in range(1, 5)]
    assert "2 trials finished, 0 pruned" in out

    # tuned.toml: the best trial's parameters in the schema of `unn train --config`.
    tuned = run / "tuned.toml"
    assert f"tuned config: {tuned}" in out
    best = study.best_trial
    code, printed = run_cli(["train", "--config", tuned, "--print-config"])
    assert code == 0
    config = tomllib.loads(tuned.read_text())
    width = best.params["network.width"]
    assert config["network"]["hidden"] == config["network"]["critic_hidden"] == [width, width]
    assert config["network"]["log_std"] == best.params["network.log_std"]
    names = ("learning_rate", "update_epochs", "num_minibatches", "clip_coef", "ent_coef", "gae_lambda", "gamma")
    for name in (*names, "smooth_coef", "bound_coef"):
        assert config["ppo"][name] == best.params[f"ppo.{name}"]
    assert config["ppo"]["num_steps"] == 32 and config["env"]["num_envs"] == 8  # the options the study was given
    assert config["total_steps"] == 3_000_000 and config["eval_every"] == 0  # the train budget, not a trial's
    code, out = run_cli(["train", "--config", tuned, "--steps", 512, "--eval-presets", 0, "--run-dir", tmp_path / "t"])
    assert code == 0 and "trained 512 steps" in out
    state = torch.load(tmp_path / "t" / "notice.pt", weights_only=True)["state"]
    assert state["net.0.weight"].shape[0] == width

    # A third run has nothing left to do; another trial budget in the same folder is refused.
    assert run_cli(argv)[0] == 0 and len(load_study(run).trials) == 3
    code, out = run_cli([a if a != 1024 else 2048 for a in argv])
    assert code == 2 and "holds a study with another config" in out and len(load_study(run).trials) == 3


def test_an_interrupted_study_draws_the_trials_an_uninterrupted_one_draws(tmp_path, monkeypatch):
    # A dead trial is rerun under a new number; the trials after it must not shift their random draws,
    # or a notice's and a baseline's studies interrupted at different moments would search different points.
    argv = ["tune", "--agent", "baseline", *TINY, "--trials", 3, "--eval-every", 0]
    assert run_cli([*argv, "--run-dir", tmp_path / "whole"])[0] == 0
    real, calls = tune_module.run_trial, []

    def dies_in_its_second_trial(trial, *args, **kwargs):  # as a killed process: no tell, the folder lock let go
        calls.append(1)
        if len(calls) == 2:
            for param in SEARCH_SPACE:  # run_trial draws them first
                param.suggest(trial)
            raise KeyboardInterrupt
        return real(trial, *args, **kwargs)

    monkeypatch.setattr(tune_module, "run_trial", dies_in_its_second_trial)
    assert run_cli([*argv, "--run-dir", tmp_path / "cut"])[0] == 130
    monkeypatch.setattr(tune_module, "run_trial", real)
    assert run_cli([*argv, "--run-dir", tmp_path / "cut"])[0] == 0
    whole, cut = load_study(tmp_path / "whole").trials, load_study(tmp_path / "cut").trials
    assert [t.state for t in cut] == [TrialState.COMPLETE, TrialState.FAIL, TrialState.COMPLETE, TrialState.COMPLETE]
    assert [t.params for t in cut if t.state != TrialState.FAIL] == [t.params for t in whole]
    assert len({str(t.params) for t in whole}) == 3


def test_notice_and_baseline_search_the_same_space_and_trials_run_in_parallel(tmp_path):
    notice, baseline = tmp_path / "notice", tmp_path / "baseline"
    moved = ["--transfer-robots", "arm4", "arm5"]
    assert run_cli(["tune", "--agent", "notice", *TINY[:1], 1, *TINY[2:], *moved, "--run-dir", notice])[0] == 0
    code, out = run_cli(["tune", "--agent", "baseline", *TINY[:1], 2, *TINY[2:], "--jobs", 2, "--run-dir", baseline])
    assert code == 0, out
    trials = load_study(notice).trials + load_study(baseline).trials
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 3
    assert all(t.distributions == trials[0].distributions for t in trials)
    assert set(trials[0].distributions) == {p.name for p in SEARCH_SPACE}
    spec = tomllib.loads((baseline / "tune.toml").read_text())
    assert spec["train"]["agent"] == "baseline" and spec["tune"]["trial_steps"] == 1024
    assert tomllib.loads((baseline / "tuned.toml").read_text())["agent"] == "baseline"
    # The notice's trial is judged on arm3 and zero-shot on arm4 and arm5: its value is their mean.
    judged = trials[0].user_attrs["seed0"]
    assert list(judged) == ["own", "arm4", "arm5"] and trials[0].value == pytest.approx(sum(judged.values()) / 3)
    assert "(averaged with zero-shot on ['arm4', 'arm5'] through A bases)" in (notice / "tuned.toml").read_text()
    # Judging inside training's callback leaves training alone: the same run without it trains the same notice.
    assert tomllib.loads((notice / "tune.toml").read_text())["tune"]["transfer_robots"] == ["arm4", "arm5"]
    config = TrainConfig.from_dict(tomllib.loads((notice / "trials" / "0" / "seed0" / "config.toml").read_text()))
    train(config, tmp_path / "plain")
    judged_state = Notice.load(notice / "trials" / "0" / "seed0" / "notice.pt").state_dict()
    plain_state = Notice.load(tmp_path / "plain" / "notice.pt").state_dict()
    assert all(torch.equal(judged_state[k], plain_state[k]) for k in plain_state)


def test_a_notice_trial_is_judged_on_its_own_and_the_transfer_robots_successes(tmp_path, monkeypatch):
    # Zero-shot counts made distinct, so that a wrong mean shows, at the evaluation mid-trial and at the end.
    monkeypatch.setattr(
        tune_module, "zero_shot_successes", lambda notice, train, robot, presets: {"arm4": 1.0, "arm5": 2.0}[robot]
    )
    run = tmp_path / "study"
    code, out = run_cli(
        ["tune", "--agent", "notice", *TINY[:1], 1, *TINY[2:], "--transfer-robots", "arm4", "arm5", "--run-dir", run]
    )
    assert code == 0, out
    trial = load_study(run).trials[0]
    with (run / "trials" / "0" / "seed0" / "metrics.csv").open() as f:
        own_mid = next(float(r["eval_successes"]) for r in csv.DictReader(f) if r["eval_successes"] != "nan")
    own_end = json.loads((run / "trials" / "0" / "seed0" / "eval.json").read_text())["successes"]
    assert trial.intermediate_values == {512: (own_mid + 3) / 3, 1024: (own_end + 3) / 3}
    assert trial.value == (own_end + 3) / 3 and trial.user_attrs["seed0"] == {"own": own_end, "arm4": 1.0, "arm5": 2.0}


def test_a_study_of_another_search_space_is_not_continued(tmp_path):
    run, url = tmp_path / "study", f"sqlite:///{tmp_path / 'elsewhere.db'}"
    study = optuna.create_study(storage=url, study_name=run.name, direction="maximize")
    rate = optuna.distributions.FloatDistribution(1e-4, 3e-3, log=True)
    study.add_trial(
        optuna.trial.create_trial(
            params={"ppo.learning_rate": 1e-3}, distributions={"ppo.learning_rate": rate}, value=1.0
        )
    )
    with pytest.raises(ValueError, match=r"searched \['ppo.learning_rate'\], this version searches"):
        tune(StudySpec(TuneConfig(trials=2)), run, storage=url)
    assert not run.exists()


def test_a_trial_is_judged_zero_shot_as_unn_transfer_evaluates():
    # A trained notice (pretrained/): the study's zero-shot count on arm5 is what `transfer_policy` gets.
    notice_file = "pretrained/catcher_arm3_A_s0.pt"
    spec = StudySpec(TuneConfig(eval_presets=40, transfer_robots=("arm5",)), TrainConfig(env=EnvConfig(num_envs=40)))
    judged = spec.judge(Notice.load(notice_file), 7.0)
    policy = transfer_policy(notice_file, "catcher", ["arm5"], ["A"])
    expected = evaluate("unn/Catcher-v1", policy, 40, num_envs=16, **get_task("catcher").env_kwargs(["arm5"]))
    assert judged == {"own": 7.0, "arm5": float(expected.summary()["successes"])}
    assert 30 <= judged["arm5"] <= 40  # the notice holds most of these balls on arm5 (97-105 % of arm3's)


def test_a_trial_worse_than_the_median_is_pruned_at_its_first_evaluation(tmp_path):
    # Two earlier trials that held both presets at 2048 steps: a fresh tiny notice holds none, so
    # the MedianPruner stops it at its first evaluation, through train()'s callback.
    run, url = tmp_path / "study", f"sqlite:///{tmp_path / 'elsewhere.db'}"
    study = optuna.create_study(storage=url, study_name=run.name, direction="maximize")
    for _ in range(2):
        study.add_trial(optuna.trial.create_trial(value=2.0, intermediate_values={2048: 2.0, 4096: 2.0}))
    spec = StudySpec(
        TuneConfig(
            trials=3, trial_steps=4096, eval_presets=2, eval_every=2048, prune_after_trials=1, prune_warmup_steps=0
        ),
        TrainConfig(env=EnvConfig(num_envs=8), ppo=PPOConfig(num_steps=32)),
    )
    lines: list[str] = []
    result = tune(spec, run, storage=url, log=lines.append)
    trial = optuna.load_study(study_name=run.name, storage=url).trials[2]
    assert trial.state == TrialState.PRUNED and trial.intermediate_values == {2048: 0.0}
    assert lines == [f"trial 2: pruned (0 successes at step 2048): {lines[0].split(': ', 2)[2]}"]
    seed_run = run / "trials" / "2" / "seed0"
    assert csv_steps(seed_run)[-1] == 2048 and not (seed_run / "train.json").exists()  # stopped there
    assert (result.finished, result.pruned, result.best_value) == (2, 1, 2.0)
    assert not (run / "study.db").exists()  # the study lives in the storage given


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--agent", "bases", "--bases", "C", "--notice", "n.pt"], "unn tune tunes agent notice or baseline"),
        (["--eval-presets", 5000], "TuneConfig.eval_presets 5000 > the catcher's 2000 presets"),
        (["--task", "double-catcher", "--eval-presets", 1600], "the double-catcher's 1500 presets"),
        (["--seeds", 0, 0], "TuneConfig.seeds must be distinct integers >= 0, got [0, 0]"),
        (["--trials", 0], "TuneConfig.trials must be at least 1, got 0"),
        (["--ppo.gamma", 3], "[ppo]: PPOConfig.gamma must be in [0, 1], got 3.0"),
        (["--network.hidden", 0], "NetworkConfig.hidden must be layer widths"),
        (["--config", "missing.toml"], "config file missing.toml does not exist"),
        (["--storage", "nosuchdb://x"], "cannot open the study storage nosuchdb://x"),
        (["--agent", "baseline", "--transfer-robots", "arm6"], "judges how a notice moves: agent baseline has none"),
        (["--transfer-robots", "arm99"], "unknown robot preset 'arm99'"),
        (["--transfer-robots", "arm4", "arm4"], "TuneConfig.transfer_robots must be distinct, got ['arm4', 'arm4']"),
        (["--transfer-robots", "arm3"], "TuneConfig.transfer_robots: arm3 is a training robot"),
    ],
)
def test_bad_tune_arguments_are_refused_and_nothing_is_written(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["tune", *map(str, argv)]) == 2
    out = " ".join(capsys.readouterr().err.split())
    assert "error:" in out and message in out, out
    assert list(tmp_path.iterdir()) == []


def test_tune_sets_the_trial_budget_itself(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["tune", "--steps", "100"])
    assert exit_info.value.code == 2 and "unrecognized arguments: --steps" in capsys.readouterr().err


def test_a_study_folder_that_is_a_file_or_holds_something_else_is_refused(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert main(["tune", "--run-dir", str(tmp_path / "file")]) == 2
    assert "is a file" in capsys.readouterr().err
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert main(["tune", "--run-dir", str(tmp_path / "other")]) == 2
    assert "holds no study" in " ".join(capsys.readouterr().err.split())
    assert sorted(p.name for p in (tmp_path / "other").iterdir()) == ["notes.txt"]


def test_a_parameter_added_last_leaves_the_draws_of_the_others_alone():
    # A study of the current space draws the same points for the earlier parameters as one of the space
    # before `ppo.bound_samples` was added, trial for trial: its old trials are the new one's controls.
    def draws(space, k):
        study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=k, n_startup_trials=8))
        trial = study.ask()
        return {param.name: param.suggest(trial) for param in space}

    assert SEARCH_SPACE[-1].name == "ppo.bound_samples"
    for k in range(4):
        old, new = draws(SEARCH_SPACE[:-1], k), draws(SEARCH_SPACE, k)
        assert {name: new[name] for name in old} == old and isinstance(new["ppo.bound_samples"], bool)
