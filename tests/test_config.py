"""Train configs as TOML files and command-line options: round trips, overrides, help text, and bad files."""

from __future__ import annotations

import contextlib
import io
import json
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pytest

from unn.algorithm.ppo import PPOConfig
from unn.bases.files import BasesConfig
from unn.cli import main
from unn.config import field_docs, from_table, leaf_paths, set_path, to_toml
from unn.experiments.artifacts import load_policy
from unn.experiments.reproduce import Planner, load_target, plan_target
from unn.experiments.run_folder import read_run_config
from unn.experiments.train import EnvConfig, TrainConfig
from unn.files import read_toml
from unn.nets import NetworkConfig


def run_cli(argv: list) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main([str(a) for a in argv])
    return code, out.getvalue()


def printed_config(argv: list) -> dict:
    code, out = run_cli(["train", *argv, "--print-config"])
    assert code == 0, out
    return tomllib.loads(out)


def test_field_docstrings_are_read_from_the_source():
    docs = field_docs(PPOConfig)
    assert docs["gamma"] == "Discount factor."
    assert docs["num_minibatches"].startswith("Minibatches per epoch: the minibatch size is num_envs * num_steps")
    assert field_docs(NetworkConfig)["critic_hidden"] == "Hidden layer widths of the critic (used in training only)."


def test_leaf_paths_are_what_set_path_takes():
    table = {"seed": 0, "ppo": {"gamma": 0.99, "inner": {"x": 1}}, "empty": {}}
    assert leaf_paths(table) == {"seed", "ppo.gamma", "ppo.inner.x"}
    rebuilt: dict[str, Any] = {}
    for path, value in (("seed", 0), ("ppo.gamma", 0.99), ("ppo.inner.x", 1)):
        set_path(rebuilt, path, value)
    assert rebuilt == {k: v for k, v in table.items() if v != {}}


def test_a_config_survives_toml_and_back():
    config = TrainConfig(
        agent="bases",
        notice_path="some/notice.pt",
        total_steps=123_456,
        env=EnvConfig("double-catcher", ("arm3", "arm4"), 7),
        bases=BasesConfig(types=("A", "C"), init_steps=17),
        network=NetworkConfig(hidden=(128, 32, 8), log_std=-1.25),
        ppo=PPOConfig(learning_rate=1e-5, gamma=0.999, anneal_lr=False, ent_coef=3.3e-7),
    )
    text = config.to_toml()
    again = TrainConfig.from_dict(tomllib.loads(text))
    assert again == config
    assert to_toml(again) == to_toml(config)
    assert "learning_rate = 1e-05" in text and 'robots = ["arm3", "arm4"]' in text
    assert "# Discount factor.\ngamma = 0.999" in text  # the docstrings travel as comments
    # None is absent in TOML: the default config has no notice_path line and reads back as None.
    assert "notice_path" not in TrainConfig().to_toml()
    assert TrainConfig.from_dict(tomllib.loads(TrainConfig().to_toml())) == TrainConfig()


def test_command_line_options_override_the_file_field_by_field(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text("total_steps = 2e5\n[ppo]\ngamma = 0.9\nclip_coef = 0.3\n[network]\nhidden = [32]\n")
    config = printed_config(["--config", path, "--ppo.gamma", "0.8", "--no-ppo.anneal-lr", "--robot", "arm5"])
    assert config["total_steps"] == 200_000  # 2e5 is accepted for an integer
    assert config["ppo"]["gamma"] == 0.8 and config["ppo"]["clip_coef"] == 0.3 and config["ppo"]["anneal_lr"] is False
    assert config["network"]["hidden"] == [32] and config["env"]["robots"] == ["arm5"]
    assert config["ppo"]["learning_rate"] == 3e-4  # untouched fields keep their defaults
    # The printed file is itself a config file that resolves to the same config.
    again = tmp_path / "again.toml"
    again.write_text(run_cli(["train", "--config", path, "--no-ppo.anneal-lr", "--robot", "arm5", "--print-config"])[1])
    assert printed_config(["--config", again, "--ppo.gamma", "0.8"]) == config


def test_double_catcher_defaults_to_two_arm3(tmp_path):
    config = printed_config(["--task", "double-catcher"])
    assert config["env"]["robots"] == ["arm3", "arm3"] and config["bases"]["types"] == ["A", "A"]


def test_help_is_generated_from_the_docstrings():
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(out.getvalue().split())
    assert "--ppo.gae-lambda FLOAT GAE's lambda: the bias-variance trade-off of the advantage estimates." in text
    assert "--network.log-std FLOAT Initial log standard deviation" in text
    assert "--env.num-envs INT, --num-envs INT Episodes simulated together" in text
    assert "--ppo.anneal-lr, --no-ppo.anneal-lr" in text


BAD_FILES = [
    ("colour = 'red'\n", "unknown field(s) ['colour'] in the top level"),
    ("[ppo]\nlearning_rat = 0.1\n", "unknown field(s) ['learning_rat'] in [ppo]"),
    ("[optimizer]\nlr = 0.1\n", "unknown field(s) ['optimizer'] in the top level"),
    ("ppo = 3\n", "ppo: expected a table, got 3"),
    ("total_steps = 'many'\n", "total_steps: expected an integer, got 'many'"),
    ("total_steps = 1.5\n", "total_steps: expected an integer, got 1.5"),
    ("seed = true\n", "seed: expected an integer, got True"),
    ("[ppo]\nanneal_lr = 1\n", "ppo.anneal_lr: expected true or false, got 1"),
    ("[ppo]\nlearning_rate = nan\n", "ppo.learning_rate: expected a finite number, got nan"),
    ("[ppo]\nent_coef = inf\n", "ppo.ent_coef: expected a finite number, got inf"),
    ("[ppo]\ngamma = 2.0\n", "[ppo]: PPOConfig.gamma must be in [0, 1], got 2.0"),
    ("[ppo]\nvf_coef = -1\n", "[ppo]: PPOConfig.vf_coef must be >= 0, got -1.0"),
    ("[network]\nhidden = [64, 0]\n", "[network]: NetworkConfig.hidden must be layer widths in 1 .. 4096"),
    ("[network]\nhidden = 64\n", "network.hidden: expected an array, got 64"),
    ("[network]\nhidden = ['wide']\n", "network.hidden[0]: expected an integer, got 'wide'"),
    ("[network]\nlog_std = 9\n", "[network]: NetworkConfig.log_std must be in [-5, 2], got 9.0"),
    ("[bases]\nfit_steps = 0\n", "[bases]: BasesConfig.fit_steps must be in 1 .. 10,000,000, got 0"),
    ("[bases]\njacobian_fit_steps = 0\n", "[bases]: BasesConfig.jacobian_fit_steps must be in 1 .. 10,000,000, got 0"),
    ("[bases]\ntypes = ['E']\n", "[bases]: unknown base type 'E'"),
    ("[env]\ntask = 'ping-pong'\n", "[env]: unknown task 'ping-pong'; tasks are ['catcher', 'double-catcher']"),
    ("[env]\nrobots = ['arm3', 'arm4']\n", "the catcher takes 1 robot(s), got ['arm3', 'arm4']"),
    ("[env]\nnum_envs = 0\n", "[env]: EnvConfig.num_envs must be in 1 .. 6400, got 0"),
    ("agent = 'bases'\n[bases]\ntypes = ['C']\n", "agent=bases needs notice_path"),
    ("eval_every = 1000\neval_presets = 0\n", "eval_every needs eval_presets >= 1"),
    ("[ppo\nnum_steps = 8\n", "not valid TOML"),
    ("total_steps = \n", "not valid TOML"),
]


@pytest.mark.parametrize(("text", "message"), BAD_FILES)
def test_a_bad_config_file_is_refused_naming_file_and_field_and_nothing_is_written(text, message, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    run = tmp_path / "run"
    assert main(["train", "--config", str(path), "--run-dir", str(run)]) == 2
    out = " ".join(capsys.readouterr().err.split())  # rich wraps long lines
    assert "error:" in out and str(path) in out and message in out, out
    assert not run.exists()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (bytes(range(256)), "is not a TOML file: it is not UTF-8 text"),
        (b"\x00\x01binary\x02" * 10, "not valid TOML"),
        (b"\x89PNG\r\n\x1a\n" + bytes(40), "is not a TOML file: it is not UTF-8 text"),
    ],
)
def test_a_binary_config_file_is_refused_naming_it(content, message, tmp_path, capsys):
    path = tmp_path / "binary.toml"
    path.write_bytes(content)
    assert main(["train", "--config", str(path), "--run-dir", str(tmp_path / "run")]) == 2
    out = " ".join(capsys.readouterr().err.split())
    assert str(path) in out and message in out and "Traceback" not in out
    assert not (tmp_path / "run").exists()


def test_a_missing_or_folder_config_file_is_refused(tmp_path, capsys):
    assert main(["train", "--config", str(tmp_path / "none.toml")]) == 2
    assert f"config file {tmp_path / 'none.toml'} does not exist" in " ".join(capsys.readouterr().err.split())
    assert main(["train", "--config", str(tmp_path)]) == 2
    assert f"config file {tmp_path} is a folder, not a TOML file" in " ".join(capsys.readouterr().err.split())


def test_a_bad_override_names_the_command_line(tmp_path, capsys):
    path = tmp_path / "ok.toml"
    path.write_text("[ppo]\ngamma = 0.9\n")
    assert main(["train", "--config", str(path), "--ppo.clip-coef", "-1", "--run-dir", str(tmp_path / "r")]) == 2
    out = " ".join(capsys.readouterr().err.split())
    assert f"{path} with command-line options: [ppo]: PPOConfig.clip_coef must be positive, got -1.0" in out
    assert not (tmp_path / "r").exists()


def test_a_run_folder_of_the_older_flat_config_json_still_loads(tmp_path):
    run = tmp_path / "old"
    code, _ = run_cli(
        ["train", "--steps", 512, "--num-envs", 8, "--rollout", 16, "--eval-presets", 4, "--run-dir", run]
    )
    assert code == 0
    new = read_run_config(run)
    # What the previous version wrote: task, robots and num_envs at the top, bases a list of types.
    flat = {
        "task": "catcher",
        "robots": ["arm3"],
        "agent": "notice",
        "bases": ["A"],
        "notice_path": None,
        "total_steps": 512,
        "num_envs": 8,
        "seed": 0,
        "eval_presets": 4,
        "checkpoint_every": 10,
        "ppo": {**json.loads(json.dumps(new.ppo.__dict__))},
    }
    (run / "config.toml").unlink()
    (run / "config.json").write_text(json.dumps(flat))
    assert read_run_config(run) == new
    _, config = load_policy(run)
    assert config == new
    code, out = run_cli(["evaluate", run, "--presets", 4, "--json"])
    at_training = json.loads((run / "eval.json").read_text())
    # Another evaluation batch size rounds torch's matrix products differently in the last bits (README).
    assert code == 0 and json.loads(out.splitlines()[-1]) == pytest.approx(
        {k: v for k, v in at_training.items() if k not in ("train_seconds", "train_steps")}, rel=1e-6
    )
    (run / "config.json").write_text("{broken")
    with pytest.raises(ValueError, match=r"config.json is not a readable run config \(damaged\?\): JSONDecodeError"):
        read_run_config(run)


@dataclass(frozen=True)
class _Leg:
    name: str
    length: float = 1.0


@dataclass(frozen=True)
class _Trip:
    legs: tuple[_Leg, ...]
    stops: dict[str, _Leg] = field(default_factory=dict)
    label: str | tuple[str, ...] = ""
    extra: Any = None


def test_tables_of_sections_arrays_of_tables_unions_and_required_fields():
    """What experiment files use: read from the dataclass, every error naming the file and the key."""
    data = {"legs": [{"name": "a"}, {"name": "b", "length": 2}], "stops": {"x": {"name": "c"}}, "label": ["p", "q"]}
    trip = from_table(_Trip, {**data, "extra": {"any": [1]}}, "f.toml")
    assert trip == _Trip((_Leg("a"), _Leg("b", 2.0)), {"x": _Leg("c")}, ("p", "q"), {"any": [1]})
    assert from_table(_Trip, {**data, "label": "p"}, "f.toml").label == "p"
    for bad, message in [
        ({}, "f.toml: missing field 'legs' in the top level"),
        ({"legs": [{"length": 2}]}, "f.toml: missing field 'name' in legs[0]"),
        ({"legs": [{"name": "a", "colour": 1}]}, "f.toml: unknown field(s) ['colour'] in legs[0]; known fields are"),
        ({"legs": {"name": "a"}}, "f.toml: legs: expected an array of tables"),
        ({**data, "stops": {"x": {"name": 3}}}, "f.toml: stops.x.name: expected a string, got 3"),
        ({**data, "stops": 3}, "f.toml: stops: expected a table, got 3"),
        ({**data, "label": 3}, "f.toml: label: expected a string or an array, got 3"),
    ]:
        with pytest.raises(ValueError) as error:
            from_table(_Trip, bad, "f.toml")
        assert str(error.value).startswith(message), str(error.value)


def test_experiment_presets_take_the_train_config_sections(tmp_path: Path):
    text = """
target = "t"
kind = "versus"
task = "catcher"
bases = "B"
[presets.quick]
seeds = [0]
total_steps = 256
num_envs = 8
eval_presets = 4
ppo = { num_steps = 16, gamma = 0.95 }
network = { hidden = [32], log_std = -1.0 }
bases = { fit_steps = 10 }
[[rows]]
name = "3 joints"
robot = "arm3"
"""
    (tmp_path / "t.toml").write_text(text)
    planner = Planner()
    plan = plan_target(planner, load_target(tmp_path / "t.toml"), "quick")
    configs = {
        c["agent"]: c for c in (planner.jobs[h].spec["config"] for h in planner.jobs if planner.jobs[h].kind == "train")
    }
    notice, baseline = (from_table(TrainConfig, configs[a], "job") for a in ("notice", "baseline"))
    assert notice.network == baseline.network == NetworkConfig(hidden=(32,), log_std=-1.0)
    assert notice.ppo == baseline.ppo == PPOConfig(num_steps=16, gamma=0.95)
    assert notice.bases == BasesConfig(types=("B",), fit_steps=10)
    assert plan.budget.network.hidden == (32,)


def _train_jobs(planner: Planner) -> dict[str, TrainConfig]:
    specs = [job.spec["config"] for job in planner.jobs.values() if job.kind == "train"]
    return {spec["agent"]: from_table(TrainConfig, spec, "job") for spec in specs}


def test_experiment_presets_can_take_each_roles_hyperparameters_from_a_train_config_file(tmp_path: Path):
    tuned = tmp_path / "tuned"
    tuned.mkdir()
    notice = run_cli(["train", "--num-envs", 8, "--ppo.gamma", 0.97, "--network.hidden", 32, "--print-config"])[1]
    (tuned / "notice.toml").write_text(notice)
    baseline = run_cli(["train", "--agent", "baseline", "--num-envs", 8, "--ppo.update-epochs", 7, "--print-config"])
    (tuned / "baseline.toml").write_text(baseline[1])
    text = """
target = "t"
kind = "versus"
task = "catcher"
bases = "A"
[presets.quick]
seeds = [0]
total_steps = 512
num_envs = 8
eval_presets = 4
ppo = { num_steps = 16 }
hyperparameters = { notice = "tuned/notice.toml", baseline = "tuned/baseline.toml" }
[[rows]]
name = "3 joints"
robot = "arm3"
"""
    (tmp_path / "t.toml").write_text(text)
    plan_target(planner := Planner(), load_target(tmp_path / "t.toml"), "quick")
    jobs = _train_jobs(planner)
    assert jobs["notice"].ppo == PPOConfig(gamma=0.97) and jobs["notice"].network.hidden == (32,)
    assert jobs["baseline"].ppo == PPOConfig(update_epochs=7) and jobs["baseline"].network == NetworkConfig()
    # the target's budget (one batch of the files' 8 envs x 64 steps), not the files'
    assert jobs["notice"].total_steps == jobs["baseline"].total_steps == 512
    for old, new, message in [
        ("baseline.toml", "notice.toml", "is a config of agent 'notice'"),
        ("num_envs = 8", "num_envs = 16", "was made for env.num_envs = 8, the preset runs 16"),
        ('"tuned/notice.toml"', '"tuned/none.toml"', "hyperparameters.notice file"),
        ("notice = ", "bases = ", "unknown field(s) ['bases']"),
    ]:
        (tmp_path / "bad.toml").write_text(text.replace(old, new, 1))
        with pytest.raises(ValueError, match=re.escape(message)) as error:
            load_target(tmp_path / "bad.toml")
        assert "presets.quick" in str(error.value)  # names the preset too


def test_an_unset_network_log_std_keeps_each_modules_own_default(tmp_path):
    """The notice's instructions start at e^-2 of their range, joint actions at e^-0.5 of the joint speed."""
    from unn.bases.files import make_bases
    from unn.experiments.train import build_agent, make_train_env
    from unn.robots import preset_arm

    assert "log_std" not in TrainConfig().to_toml()  # unset: absent from the file, as printed
    env = make_train_env(TrainConfig(env=EnvConfig(num_envs=2)))

    def initial_log_std(run: str, **fields) -> set[float]:
        agent = build_agent(TrainConfig(env=EnvConfig(num_envs=2), **fields), env, tmp_path / run, None)
        return set(agent.notice.log_std.tolist())  # the baseline's network is in the notice's place

    assert initial_log_std("notice") == {-2.0}
    assert initial_log_std("baseline", agent="baseline") == {-0.5}
    assert initial_log_std("notice_set", network=NetworkConfig(log_std=-1.25)) == {-1.25}
    assert initial_log_std("baseline_set", agent="baseline", network=NetworkConfig(log_std=-1.25)) == {-1.25}
    env.close()
    arm = preset_arm("arm3")
    assert set(make_bases(arm, "D")[1].log_std.tolist()) == {-0.5}
    assert set(make_bases(arm, "D", **NetworkConfig(log_std=-1.25).log_std_kwargs())[1].log_std.tolist()) == {-1.25}


@pytest.mark.parametrize(
    "path",
    sorted(p for d in ("tuned", "pilots") for p in (Path(__file__).parents[1] / "experiments" / d).glob("*.toml")),
)
def test_every_committed_tuned_config_loads(path):
    # `unn train --config FILE` and the experiment files read these; a broken one must not wait for a long run.
    config = from_table(TrainConfig, read_toml(path), str(path))
    task = "double-catcher" if path.name.startswith("double_catcher_") else "catcher"
    assert config.env.task == task and config.agent in ("notice", "baseline")


@pytest.mark.parametrize(("side", "bound_coef"), [("notice", 1.0), ("baseline", 0.0)])
def test_the_double_catcher_files_are_the_second_study_s_with_the_task_and_the_bound_loss(side, bound_coef):
    tuned = Path(__file__).parents[1] / "experiments" / "tuned"
    study = from_table(TrainConfig, read_toml(tuned / f"catcher_arm3_{side}_study2.toml"), "study")
    double = from_table(TrainConfig, read_toml(tuned / f"double_catcher_arm3_{side}.toml"), "double")
    env = replace(study.env, task="double-catcher", robots=("arm3", "arm3"))
    bases = replace(study.bases, types=("A", "A") if side == "notice" else study.bases.types)  # none for the baseline
    ppo = replace(study.ppo, bound_coef=bound_coef)
    expected = replace(study, env=env, bases=bases, ppo=ppo, total_steps=5_000_000, eval_presets=1500)
    assert double == expected


def test_the_smooth_notice_config_is_the_study_s_with_two_fields_changed():
    tuned = Path(__file__).parents[1] / "experiments" / "tuned"
    study = from_table(TrainConfig, read_toml(tuned / "catcher_arm3_notice.toml"), "study")
    smooth = from_table(TrainConfig, read_toml(tuned / "catcher_arm3_notice_smooth.toml"), "smooth")
    baseline = from_table(TrainConfig, read_toml(tuned / "catcher_arm3_baseline.toml"), "baseline")
    expected = replace(study, ppo=replace(study.ppo, smooth_coef=1.0, ent_coef=baseline.ppo.ent_coef))
    assert smooth == expected
