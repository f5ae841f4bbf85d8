"""`unn adapt` (issue 13 item 3): steps to 95 % by hand, a run folder's recovery curve, the study end to
end on a tiny budget, fine-tuning a notice, and bad input refused before anything is written."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import pytest
import torch

from unn.algorithm.ppo import PPOConfig
from unn.bases.files import BasesConfig
from unn.cli import main
from unn.experiments.adapt import (
    METHODS,
    TRAINED,
    AdaptConfig,
    adapt,
    deployment_of,
    recovery_configs,
    recovery_curve,
    row_entry,
    steps_to_target,
    stopped_at,
    target_of,
)
from unn.experiments.artifacts import transfer_policy
from unn.experiments.run_folder import read_metrics
from unn.experiments.train import EnvConfig, TrainConfig, signature_for, train
from unn.policy.notice import Notice
from unn.robots.changes import RobotChange, load_change

ROOT = Path(__file__).parents[1]
NOTICE = ROOT / "pretrained" / "catcher_arm3_A_s0.pt"
BASELINE_RUN = ROOT / "tests" / "data" / "baseline_layout1"
TINY_BASES = BasesConfig(babble_samples=256, babble_fit_steps=50, init_samples=1000, init_steps=20)


def weak_motor(folder: Path) -> Path:
    path = folder / "weak.toml"
    path.write_text("[change]\ntorque_loss = { 1 = 0.6 }\n")
    return path


def tiny(change: Path, **kwargs) -> AdaptConfig:
    """Every budget two PPO iterations of 4 envs x 16 steps (64 steps each), one evaluation in between."""
    budgets = {f"{k}_steps": 128 for k in ("c", "finetune", "baseline", "scratch")}
    defaults = dict(run=str(NOTICE), robots=("arm3",), presets=4, num_envs=4, evaluations=2, bases=TINY_BASES)
    ppo = PPOConfig(num_steps=16, update_epochs=1)
    return AdaptConfig(change=(str(change),), ppo=ppo, **{**defaults, **budgets, **kwargs})


# ---------------------------------------------------------------------- steps to 95 %, by hand
def test_steps_to_95_percent_of_a_hand_made_curve():
    # 190 successes before the change: the target is 0.95 x 190 = 180.5, so 181 reach it and 180 do not.
    curve = [
        {"step": 10_000.0, "successes": 50.0, "seconds": 4.0},
        {"step": 20_000.0, "successes": 180.0, "seconds": 8.0},
        {"step": 30_000.0, "successes": 181.0, "seconds": 12.5},
        {"step": 40_000.0, "successes": 175.0, "seconds": 16.0},  # falls back: the first crossing counts
        {"step": 50_000.0, "successes": 190.0, "seconds": 20.0},
    ]
    target = target_of(190)
    assert target == pytest.approx(180.5)
    assert steps_to_target(curve, target) == curve[2]
    row = row_entry("C", 190, 200, 50_000, 20.0, curve, target)
    # 30,000 steps x 0.02 s = 600 s of robot time; the wall time is the point's.
    assert (row["steps_to_target"], row["robot_seconds_to_target"], row["wall_seconds_to_target"]) == (
        30_000,
        600.0,
        12.5,
    )
    assert row["robot_seconds"] == 1000.0 and row["method"] == METHODS["C"]
    # Reaching the target exactly counts: 20 before -> 19.0.
    assert steps_to_target([{"step": 5.0, "successes": 19.0}], target_of(20))["step"] == 5.0
    # Never reached within the budget, and no target at all (no successes before the change).
    late = row_entry("C", 180, 200, 50_000, 20.0, curve[:2], target)
    assert late["steps_to_target"] is None and late["robot_seconds_to_target"] is None
    assert target_of(0) is None and steps_to_target(curve, None) is None


def test_recovery_curve_of_a_hand_made_run_folder(tmp_path):
    # Evaluations at steps 256 and 512 (0.5 s and 0.4 s each), the final one at 640 after 4.5 s in all:
    # the wall times without the evaluations are 2.0 - 0.5, 3.5 - 0.9 and 4.5 - 0.9.
    (tmp_path / "metrics.csv").write_text(
        "step,eval_successes,eval_seconds,seconds\n128,nan,nan,1.0\n256,3,0.5,2.0\n384,nan,nan,2.6\n512,5,0.4,3.5\n"
    )
    (tmp_path / "train.json").write_text(json.dumps({"steps": 640, "seconds": 4.5, "stopped_early": False}))
    (tmp_path / "eval.json").write_text(json.dumps({"successes": 6, "episodes": 8}))
    curve = recovery_curve(tmp_path)
    assert [(p["step"], p["successes"]) for p in curve] == [(256, 3), (512, 5), (640, 6)]
    assert [p["seconds"] for p in curve] == pytest.approx([1.5, 2.6, 3.6])
    (tmp_path / "train.json").unlink()
    with pytest.raises(ValueError, match="is not a finished, evaluated run"):
        recovery_curve(tmp_path)


# ---------------------------------------------------------------------- end to end
def test_adapt_end_to_end_on_a_tiny_budget_gives_every_row(tmp_path):
    out = tmp_path / "out"
    config = tiny(weak_motor(tmp_path))
    result = adapt(config, out, log=lambda m: None)
    payload = json.loads(result.path.read_text())
    rows = payload["rows"]
    assert [r["key"] for r in rows] == list(METHODS) and [r["method"] for r in rows] == list(METHODS.values())
    assert all(r["episodes"] == 4 for r in rows)
    assert [r["env_steps"] for r in rows] == [0, 0, 256, 128, 128, 128, 128, 128]
    before = rows[0]["successes"]
    assert before > 0 and payload["target"] == pytest.approx(0.95 * before) == result.target
    for row in rows:
        # Every row's curve ends at its budget with its successes; the steps to 95 % are its first point there.
        assert row["curve"][-1]["step"] == row["env_steps"] and row["curve"][-1]["successes"] == row["successes"]
        reached = [p["step"] for p in row["curve"] if p["successes"] >= result.target]
        assert row["steps_to_target"] == (int(reached[0]) if reached else None)
        if reached:
            assert row["robot_seconds_to_target"] == pytest.approx(reached[0] * 0.02)
    for row in rows[3:]:  # trained: evaluated after its first iteration (64 steps) and at its end
        assert [p["step"] for p in row["curve"]] == [64, 128]
        assert 0 < row["curve"][0]["seconds"] < row["curve"][1]["seconds"] == row["wall_seconds"]
    # Each trained row is a run folder of the expected job, its metrics timed at its evaluations.
    agents = {key: json.loads((out / key / "train.json").read_text()) for key in TRAINED}
    assert all(done["steps"] == 128 for done in agents.values())
    metrics = read_metrics(out / "finetune" / "metrics.csv")
    assert metrics[0]["eval_seconds"] > 0 and math.isnan(metrics[1]["eval_seconds"])
    assert 0 < metrics[0]["seconds"] < metrics[1]["seconds"]
    assert (out / "s_bases_0.pt").is_file() and (out / "C" / "bases_0.pt").is_file()
    assert (out / "recovery.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" == result.figure.read_bytes()[:8]
    plotted = (out / "recovery.csv").read_text().splitlines()
    assert plotted[0] == "panel,curve,seed,step,successes" and len(plotted) == 1 + 1 + 5 * 2  # S: one point


def test_recovery_runs_start_where_each_row_says(tmp_path):
    deployment, _ = deployment_of(tiny(weak_motor(tmp_path)))
    configs = recovery_configs(deployment, tiny(weak_motor(tmp_path)))
    assert {k: (c.agent, c.notice_path, c.bases.types) for k, c in configs.items() if k != "baseline"} == {
        "C": ("bases", str(NOTICE), ("C",)),
        "together": ("notice", str(NOTICE), ("C",)),
        "finetune": ("notice", str(NOTICE), ("A",)),
        "scratch": ("notice", None, ("A",)),
    }
    assert configs["baseline"].agent == "baseline" and configs["baseline"].notice_path is None
    # (b) and (c) start from a fit to the deployed A output base; the rest build no C base.
    assert {k: c.bases.c_init for k, c in configs.items()} == {
        "C": "A", "together": "A", "finetune": "forward_model", "baseline": "forward_model", "scratch": "forward_model"
    }  # fmt: skip
    paper = recovery_configs(deployment, replace(tiny(weak_motor(tmp_path)), c_init="forward_model"))
    assert paper["C"].bases.c_init == paper["together"].bases.c_init == "forward_model"
    with pytest.raises(ValueError, match=r"AdaptConfig.c_init must be one of \['forward_model', 'A'\], got 'S'"):
        replace(tiny(weak_motor(tmp_path)), c_init="S")
    for config in configs.values():  # on the changed robot, evaluated twice on the same 4 presets
        assert config.env.change == (str(tmp_path / "weak.toml"),) and (config.eval_every, config.eval_presets) == (
            64,
            4,
        )
    tuned = {"baseline": {"ppo": PPOConfig(num_steps=16, learning_rate=1e-4)}}
    again = recovery_configs(deployment, tiny(weak_motor(tmp_path)), tuned)
    assert again["baseline"].ppo.learning_rate == 1e-4 and again["scratch"].ppo.learning_rate == 3e-4


def test_with_stop_at_target_only_the_runs_from_scratch_stop_and_at_the_rows_own_rule(tmp_path):
    deployment, _ = deployment_of(tiny(weak_motor(tmp_path)))
    configs = recovery_configs(deployment, tiny(weak_motor(tmp_path)))
    # successes >= target, as steps_to_target judges a row: 0.95 x 3 = 2.85 -> 3, 0.95 x 4 = 3.8 -> 4
    for before, stop in ((3, 3), (4, 4)):
        stops = {k: c.stop_successes for k, c in stopped_at(configs, target_of(before)).items()}
        assert stops == {"C": 0, "together": 0, "finetune": 0, "baseline": stop, "scratch": stop}
        curve = [{"step": 1, "successes": stop - 1}, {"step": 2, "successes": stop}]
        assert steps_to_target(curve, target_of(before))["step"] == 2
    assert stopped_at(configs, None) == configs  # nothing to recover: nothing stops


def test_a_notice_job_fine_tunes_the_notice_it_is_given(tmp_path):
    given = Notice.load(NOTICE)
    config = TrainConfig(
        agent="notice",
        notice_path=str(NOTICE),
        total_steps=64,
        eval_presets=0,
        env=EnvConfig(num_envs=4),
        ppo=PPOConfig(num_steps=16, update_epochs=1, learning_rate=1e-9),
    )
    train(config, tmp_path / "run")
    tuned = Notice.load(tmp_path / "run" / "notice.pt")
    # One update at lr 1e-9: the weights are the file's (a new notice's would be orthogonal-random ones).
    for name, value in given.state_dict().items():
        if "norm" not in name:  # the input statistics absorb the rollout, as a fine-tuned notice's should
            assert torch.allclose(tuned.state_dict()[name], value, atol=1e-6), name
    with pytest.raises(ValueError, match="agent=baseline has no notice"):
        TrainConfig(agent="baseline", notice_path=str(NOTICE))


def test_a_change_writes_back_to_an_equal_change_file(tmp_path):
    change = RobotChange(torque_loss={1: 0.6}, locked_joints=(2,), friction={0: 2.0}, payload=0.2, delay=2)
    path = tmp_path / "c.toml"
    path.write_text(change.to_toml())
    assert load_change(path) == change
    assert path.read_text().startswith('[change]\ntorque_loss = { "1" = 0.6 }\n')


def test_a_notice_file_is_deployed_on_its_own_task_unless_told(tmp_path):
    double = ROOT / "pretrained" / "double_catcher_arm3_arm3_A_bound_s1.pt"
    deployment, policy = deployment_of(tiny(weak_motor(tmp_path), run=str(double), robots=("arm3", "arm4")))
    assert (deployment.task, deployment.robots, deployment.types) == ("double-catcher", ("arm3", "arm4"), ("A", "A"))
    assert len(policy.outputs) == 2
    with pytest.raises(ValueError, match="does not fit this task/robot"):
        deployment_of(tiny(weak_motor(tmp_path), run=str(double), robots=("arm3",), task="catcher"))
    with pytest.raises(ValueError, match=r"notice \(in memory\) does not fit"):  # one in memory is checked too
        transfer_policy(Notice.load(double), "catcher", ["arm3"], ["A"])


# ---------------------------------------------------------------------- bad input, nothing written
def untrained_notice(path: Path) -> Path:
    env = gym.make_vec("unn/Catcher-v1", num_envs=1, vectorization_mode="vector_entry_point")
    Notice(signature_for(env, "unn/Catcher-v1"), generator=torch.Generator().manual_seed(0)).save(path)
    return path


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--robot", "arm3", "--change", "{bad}"], "joint 7 does not exist"),
        (["--change", "{weak}"], "give the robot(s)"),
        (["--robot", "arm3", "--change", "{none}"], "change nothing"),
        (["--robot", "arm3", "--change", "{weak}", "--c-steps", "100"], "less than one rollout batch"),
        (["--robot", "arm3", "--change", "{weak}", "--evaluations", "0"], "--evaluations"),
        (["--robot", "arm3", "--change", "{weak}", "--presets", "5000"], "at most 2000 presets"),
        (["--robot", "arm3", "arm4", "--change", "{weak}"], "takes 1 robot"),
        (["--robot", "arm3", "--change", "{weak}", "--c-init", "B"], "argument --c-init: invalid choice: 'B'"),
    ],
)
def test_adapt_refuses_bad_input_before_writing(tmp_path, capsys, argv, message):
    files = {"bad": tmp_path / "bad.toml", "weak": weak_motor(tmp_path), "none": tmp_path / "none.toml"}
    files["bad"].write_text("[change]\ntorque_loss = { 7 = 0.6 }\n")
    files["none"].write_text("[change]\n")
    out = tmp_path / "out"
    argv = [a.format(**{k: str(v) for k, v in files.items()}) for a in argv]
    try:
        code = main(["adapt", str(NOTICE), *argv, "--out", str(out)])
    except SystemExit as e:  # argparse: a usage message
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and message in err.splitlines()[-1]
    assert not out.exists()


def test_adapt_refuses_runs_it_cannot_start_from_and_a_used_folder(tmp_path):
    change = weak_motor(tmp_path)
    with pytest.raises(ValueError, match="is a run of agent=baseline: adapt starts from a notice"):
        adapt(tiny(change, run=str(BASELINE_RUN)), tmp_path / "a")
    used = tmp_path / "used"
    used.mkdir()
    (used / "x").write_text("")
    with pytest.raises(ValueError, match="is not empty"):
        adapt(tiny(change), used)
    # A notice without any success before the change has nothing to recover: refused after evaluating.
    with pytest.raises(ValueError, match="succeeds on none of the 4 presets before the change"):
        adapt(tiny(change, run=str(untrained_notice(tmp_path / "untrained.pt"))), tmp_path / "b")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["untrained.pt", "used", "weak.toml"]
    assert list(used.iterdir()) == [used / "x"]
