"""The committed pretrained notices load (checksummed, interface 2) and drive other arms from the CLI."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest

from unn.cli import main
from unn.envs.tasks import get_task
from unn.experiments.reproduce import TARGETS, Planner, load_target, plan_target
from unn.experiments.reproduce.runner import is_done
from unn.policy.notice import Notice

PRETRAINED = sorted((Path(__file__).parent.parent / "pretrained").glob("*.pt"))


def test_there_are_pretrained_notices():
    # five untuned, five of the second study, one double-catcher notice (pretrained/README.md)
    assert len(PRETRAINED) == 11


@pytest.mark.parametrize("path", PRETRAINED, ids=lambda p: p.stem)
def test_a_pretrained_notice_loads_with_its_checksum(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "has no checksum" warning
        notice = Notice.load(path)
    task = "unn/DoubleCatcher-v1" if path.stem.startswith("double_catcher") else "unn/Catcher-v1"
    assert notice.signature.task_id == task
    assert notice.signature.instruction_scale == (8.0, 8.0, 10.0)


def test_a_pretrained_notice_transfers_from_the_cli(capsys):
    assert main(["transfer", str(PRETRAINED[0]), "--robot", "arm5", "--bases", "A", "--presets", "4"]) == 0
    assert "/4 successes" in capsys.readouterr().out.replace("\n", " ")


def test_the_pretrained_double_catcher_notice_transfers_from_the_cli(capsys):
    notice = str(next(p for p in PRETRAINED if p.stem.startswith("double_catcher")))
    argv = ["transfer", notice, "--robot", "arm3", "arm4", "--presets", "2"]  # the task: the notice's own
    assert main(argv) == 0
    assert "/2 successes" in capsys.readouterr().out.replace("\n", " ")


ROOT = Path(__file__).parent.parent
FULL_ROWS = [
    line.split("|")[1:-1]
    for line in (ROOT / "pretrained" / "README.md").read_text().splitlines()
    if line.startswith("| `results/full/jobs/")
]


def _robots(cells):
    return [robot.strip() for robot in cells[2].split("+")]


def test_the_results_full_notices_are_listed():
    # Every notice a paper target trains from scratch (Table I's, II's, III's native ones, IV's) is listed
    # once its job has finished, and nothing else is.
    planner = Planner()
    for name in TARGETS:
        if name != "adapt":  # its notices are the pretrained files above
            plan_target(planner, load_target(name), "full")
    trained = {
        job.folder
        for job in planner.jobs.values()
        if job.kind == "train"
        and job.spec["config"]["agent"] == "notice"
        and not job.spec["config"].get("notice_path")
        and is_done(ROOT / "results" / "full" / "jobs", job)
    }
    listed = [cells[0].strip().strip("`").split("/")[3] for cells in FULL_ROWS]
    assert sorted(listed) == sorted(trained)
    assert len(trained) == 60  # Table I's 20, Table II's 20, Table III's 15 native, Table IV's 5


@pytest.mark.parametrize(
    "cells", FULL_ROWS, ids=lambda cells: f"{cells[1].strip()}_{'_'.join(_robots(cells))}_s{cells[4].strip()}"
)
def test_a_results_full_notice_row_matches_its_jobs(cells):
    path = ROOT / cells[0].strip().strip("`")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        notice = Notice.load(path)
    task = get_task(cells[1].strip())
    assert notice.signature.task_id == task.env_id
    train_dir = path.parent.parent
    train_job = json.loads((train_dir / "job.json").read_text())
    config = train_job["spec"]["config"]
    listed = ("notice", task.name, _robots(cells), cells[3].strip().split("/"), int(cells[4]))
    found = (config["agent"], config["env"]["task"], config["env"]["robots"], config["bases"]["types"], config["seed"])
    assert found == listed
    evaluations = [
        json.loads((d / "result.json").read_text())["eval"]["successes"]
        for d in train_dir.parent.glob("evaluate-*")
        if (d / "result.json").is_file()  # not one running in this checkout
        and json.loads((d / "job.json").read_text())["spec"].get("train_job") == train_job["hash"]
    ]
    assert evaluations == [int(cells[5])]
    commit, cpu = (part.strip() for part in cells[6].split(","))
    ran_on = json.loads((train_dir / "result.json").read_text())["ran_on"]
    assert (ran_on["git_commit"][:7], ran_on["cpu_capability"]) == (commit, cpu)
