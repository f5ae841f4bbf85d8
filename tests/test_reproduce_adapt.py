"""`unn reproduce adapt` (issue 13 item 3): the adapt target kind's jobs, their hashes, bad definitions,
and a tiny target end to end, then resumed."""

from __future__ import annotations

import csv
import json
import math
import tomllib
from pathlib import Path

import pytest

from unn.control.oracle import CatcherOracle
from unn.evaluation import evaluate
from unn.experiments.adapt import METHODS, TRAINED
from unn.experiments.reproduce import Planner, load_target, plan_target, reproduce
from unn.experiments.reproduce.jobs import ADAPT_BASES_FIELDS
from unn.robots.changes import RobotChange

ROOT = Path(__file__).parents[1]
PRETRAINED = ROOT / "pretrained" / "catcher_arm3_A_s{seed}.pt"
BUDGET = """
[presets.quick]
seeds = [0]
total_steps = 128
bases_steps = 128
num_envs = 4
eval_presets = 4
evaluations = 2
ppo = { num_steps = 16, update_epochs = 1 }
bases = { babble_samples = 256, babble_fit_steps = 50, init_samples = 1000, init_steps = 20 }
"""


def target_file(
    folder: Path, notice: str = str(PRETRAINED), change: str = "torque_loss = { 1 = 0.6 }", budget: str = BUDGET
) -> Path:
    """A one-row adapt target in ``folder``: arm3 with the change ``change`` (its file beside the target)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "weak.toml").write_text(f"[change]\n{change}\n")
    text = f'target = "tiny-adapt"\nkind = "adapt"\ntask = "catcher"\nnotice = "{notice}"\n' + budget
    path = folder / "adapt.toml"
    path.write_text(text + '\n[[rows]]\nname = "arm3 weak"\nrobot = "arm3"\nchange = "weak.toml"\n')
    return path


def planned(path: Path) -> tuple[Planner, dict]:
    planner = Planner()
    plan = plan_target(planner, load_target(path), "quick")
    cells = {key: planner.jobs[h] for (_, _, key), h in plan.cells.items()}
    return planner, cells | {"oracle": plan.oracle, "told_oracle": plan.told_oracle}


def test_an_adapt_target_end_to_end_on_a_tiny_budget_then_resumed(tmp_path):
    path = target_file(tmp_path / "def")
    out = tmp_path / "out"
    report = reproduce(path, "quick", out, workers=1, log=lambda m: None)
    assert len(report.ran) == 8 and report.skipped == []  # before/after/S, 5 recovery runs, the oracle untold/told
    assert {p.name for p in report.files} == {
        "tiny-adapt.md", "tiny-adapt.csv", "tiny-adapt.json", "tiny-adapt_recovery.png", "tiny-adapt_recovery.csv",
        "provenance.json",
    }  # fmt: skip
    with (out / "tiny-adapt.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == list(METHODS.values())
    assert [int(r["env_steps"]) for r in rows] == [0, 0, 256, 128, 128, 128, 128, 128]
    table = json.loads((out / "tiny-adapt.json").read_text())
    (seed,) = table["goals"][0]["per_seed"]
    # The table's numbers are the jobs' own: the adapt job's before, and each run folder's curve.
    _, jobs = planned(path)
    deployed = json.loads((out / "jobs" / jobs["deployed"].folder / "result.json").read_text())["rows"]
    assert float(rows[0]["successes_mean"]) == deployed[0]["successes"] > 0
    assert rows[0]["successes_ci_low"] == ""  # one seed: no interval
    assert seed["target"] == pytest.approx(0.95 * deployed[0]["successes"])
    for key in TRAINED:
        curve = seed["rows"][key]["curve"]
        assert [p["step"] for p in curve] == [64, 128]
        reached = [p["step"] for p in curve if p["successes"] >= seed["target"]]
        assert seed["rows"][key]["steps_to_target"] == (int(reached[0]) if reached else None)
    # The oracle on the changed robot, not told and told of the change: the numbers of a direct evaluation.
    weak = RobotChange(torque_loss={1: 0.6})
    for key, oracle in (
        ("oracle_successes", CatcherOracle("arm3")),
        ("told_oracle_successes", CatcherOracle("arm3", change=weak)),
    ):
        direct = evaluate("unn/Catcher-v1", oracle, 4, num_envs=4, robot="arm3", change=weak)
        assert table["goals"][0][key] == int(direct.success.sum())
    assert "| changed robot | oracle (not told) | oracle (told) | feasible |" in (out / "tiny-adapt.md").read_text()
    assert "| arm3 weak | (b) C bases, PPO |" in (out / "tiny-adapt.md").read_text()
    # The change travelled as its table: the job folder holds the file the runs read.
    assert (out / "jobs" / jobs["C"].folder / "change_0.toml").read_text() == '[change]\ntorque_loss = { "1" = 0.6 }\n'
    again = reproduce(path, "quick", out, workers=1, log=lambda m: None)
    assert again.ran == [] and sorted(again.skipped) == sorted(report.ran)


def test_runs_from_scratch_stop_at_the_target_the_deployed_job_measures(tmp_path):
    path = target_file(tmp_path / "def", budget=BUDGET + "stop_at_target = true\n")
    _, jobs = planned(path)
    _, plain = planned(target_file(tmp_path / "plain"))
    for key in ("baseline", "scratch"):  # they wait for the deployed job, whose before sets their stop
        assert jobs[key].spec["stop_at_target_of"] == jobs["deployed"].hash
        assert jobs[key].deps == (jobs["deployed"].hash,)
        assert jobs[key].hash != plain[key].hash
    assert all(jobs[k].hash == plain[k].hash for k in ("deployed", "C", "together", "finetune"))
    out = tmp_path / "out"
    reproduce(path, "quick", out, workers=1, log=lambda m: None)
    before = json.loads((out / "jobs" / jobs["deployed"].folder / "result.json").read_text())["rows"][0]["successes"]
    for key in TRAINED:
        config = tomllib.loads((out / "jobs" / jobs[key].folder / "run" / "config.toml").read_text())
        assert config["stop_successes"] == (math.ceil(0.95 * before) if key in ("baseline", "scratch") else 0)


def test_stop_at_target_is_refused_outside_adapt_targets(tmp_path):
    text = (ROOT / "experiments" / "table1.toml").read_text()
    text = text.replace("[presets.quick]\n", "[presets.quick]\nstop_at_target = true\n")
    (tmp_path / "t.toml").write_text(text)
    with pytest.raises(ValueError, match=r"\[presets.quick\]: stop_at_target is for adapt targets, not kind 'versus'"):
        load_target(tmp_path / "t.toml", tmp_path)


def test_adapt_jobs_are_named_by_content_not_by_where_the_files_are(tmp_path):
    # The checkout's notice is named repo:<path> (with its SHA-256), the change by its table.
    here = {key: job.hash for key, job in planned(target_file(tmp_path / "a"))[1].items() if "oracle" not in key}
    there = {key: job.hash for key, job in planned(target_file(tmp_path / "b"))[1].items() if "oracle" not in key}
    assert here == there  # the same change in another folder: the same jobs
    _, jobs = planned(target_file(tmp_path / "c", change="torque_loss = { 1 = 0.5 }"))
    assert all(jobs[key].hash != here[key] for key in here)  # every job runs on the changed robot
    assert jobs["deployed"].spec["run"] == "repo:pretrained/catcher_arm3_A_s0.pt"
    # Another notice file of the same name: the jobs that read it change, the runs from scratch do not.
    copy = tmp_path / "copy" / "n_s{seed}.pt"
    copy.parent.mkdir()
    data = bytearray(Path(str(PRETRAINED).format(seed=0)).read_bytes())
    (copy.parent / "n_s0.pt").write_bytes(bytes(data))
    first = planned(target_file(tmp_path / "d", str(copy)))[1]
    data[-30] ^= 0xFF
    (copy.parent / "n_s0.pt").write_bytes(bytes(data))
    second = planned(target_file(tmp_path / "d", str(copy)))[1]
    assert [first[k].hash != second[k].hash for k in ("deployed", *TRAINED)] == [True, True, True, True, False, False]


def test_a_notice_trained_per_seed_is_the_deployed_one(tmp_path):
    planner, jobs = planned(target_file(tmp_path, "train"))
    (notice,) = jobs["deployed"].deps
    trained = planner.jobs[notice].spec["config"]
    assert (trained["agent"], trained["bases"]["types"], trained["env"]["change"]) == ("notice", ("A",), ())
    assert trained["total_steps"] == 128 and jobs["deployed"].spec["run"] == f"job:{notice}"
    for key in ("C", "together", "finetune"):
        assert jobs[key].deps == (notice,) and jobs[key].spec["config"]["notice_path"] == f"job:{notice}"
    for key in ("baseline", "scratch"):
        assert jobs[key].deps == () and jobs[key].spec["config"].get("notice_path") is None
    assert all(jobs[key].spec["changes"] == [{"torque_loss": {"1": 0.6}}] for key in TRAINED)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"change": "torque_loss = { 7 = 0.6 }"}, r"rows\[0\]\.change: RobotChange\.torque_loss: joint 7 does not"),
        ({"change": ""}, r"rows\[0\]\.change: the change files \['weak.toml'\] change nothing"),
        ({"notice": "n_{seed}_{x}.pt"}, "notice: 'train' or a file name whose only braces are {seed}"),
    ],
)
def test_bad_adapt_definitions_are_refused_naming_the_key(tmp_path, edit, message):
    with pytest.raises(ValueError, match=message):
        load_target(target_file(tmp_path, **edit))


def test_a_missing_notice_file_is_refused_before_anything_is_written(tmp_path):
    path = target_file(tmp_path / "def", str(tmp_path / "none_s{seed}.pt"))
    with pytest.raises(ValueError, match="the notice of seed 0, .*none_s0.pt, does not exist"):
        reproduce(path, "quick", tmp_path / "out", workers=1, log=lambda m: None)
    assert not (tmp_path / "out").exists()


def test_a_field_added_to_bases_config_leaves_the_deployed_jobs_hash_alone(tmp_path):
    # The deployed job's spec holds the [bases] fields of the first adapt jobs; a later one (c_init) only when set,
    # so the committed results/full adapt jobs keep their folders. (b) and (c) name their C initialization.
    _, jobs = planned(target_file(tmp_path / "def"))
    assert set(jobs["deployed"].spec["bases"]) == ADAPT_BASES_FIELDS
    assert [jobs[k].spec["config"]["bases"].get("c_init") for k in TRAINED] == ["A", "A", None, None, None]
