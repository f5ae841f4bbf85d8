"""The results/full jobs committed in git (so that its rerun goes on from any clone) are what their
names say, hold no checkpoints, and are still planned by a target: a job no target plans any more is
stale and must go."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from unn.experiments.reproduce import TARGETS, Job, Planner, cut_to_rows, load_target, plan_target, row_jobs
from unn.experiments.reproduce.tables import write_outputs

JOBS = Path(__file__).parents[1] / "results" / "full" / "jobs"


def committed_files() -> list[Path]:
    """The files of the job folders that git tracks: a reproduction running in this checkout meanwhile adds
    unfinished folders, locks and checkpoints that are not committed."""
    if not JOBS.is_dir():
        return []
    try:
        listed = subprocess.run(
            ["git", "ls-files", "-z", "."], cwd=JOBS, capture_output=True, check=True, text=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (an unpacked archive): all of them
        return sorted(p for p in JOBS.rglob("*") if p.is_file())
    return sorted(JOBS / name for name in listed.split("\0") if name)


FILES = committed_files()
FOLDERS = sorted({JOBS / f.relative_to(JOBS).parts[0] for f in FILES})
PROVENANCE = {"command": "unn reproduce (test)", "git_commit": "-", "finished": "-"}


def test_every_committed_job_is_named_by_its_spec_and_finished():
    if not FOLDERS:
        pytest.skip("no committed jobs")
    for folder in FOLDERS:
        job = json.loads((folder / "job.json").read_text())
        result = json.loads((folder / "result.json").read_text())
        assert folder.name == f"{job['kind']}-{job['hash']}"
        assert Job(job["kind"], job["spec"]).hash == job["hash"] == result["hash"], folder.name
        files = [f.relative_to(folder) for f in FILES if f.is_relative_to(folder)]
        assert not [f for f in files if f.name in ("checkpoint.pt", ".lock") or f.suffix == ".tmp"], folder.name
        assert not [f for f in files if "tensorboard" in f.parts], folder.name
        if job["kind"] == "train":
            config, done = job["spec"]["config"], json.loads((folder / "run" / "train.json").read_text())
            batch = config["env"]["num_envs"] * config["ppo"]["num_steps"]
            full = config["total_steps"] // batch * batch
            if done.get("stopped_early"):  # only a run told to stop at a target (issue 13's (d) and (e))
                assert "stop_at_target_of" in job["spec"], folder.name
                assert done["steps"] == result["global_step"] < full and done["steps"] % batch == 0, folder.name
            else:
                assert done["steps"] == result["global_step"] == full, folder.name
        elif (folder / "eval.npz").is_file():
            with np.load(folder / "eval.npz") as data:
                assert int(data["success"].sum()) == result["eval"]["successes"]
                assert len(data["presets"]) == result["eval"]["episodes"] == job["spec"]["presets"]


def test_every_committed_job_is_planned_by_a_target_at_the_full_preset():
    if not FOLDERS:
        pytest.skip("no committed jobs")
    planner = Planner()
    for name in TARGETS:
        plan_target(planner, load_target(name), "full")
    stale = [f.name for f in FOLDERS if f.name.split("-", 1)[1] not in planner.jobs]
    assert not stale, f"committed jobs that no target plans (delete them): {stale}"


@pytest.mark.parametrize("name", TARGETS)
def test_a_committed_targets_numbers_are_what_its_committed_jobs_give(name, tmp_path):
    # Every table or figure of results/full whose jobs are all committed is recomputed from them by this
    # code: its CSV (every number it shows) must be the committed one, byte for byte.
    # A partial table (`unn reproduce --finished`) is recomputed from the rows its provenance names.
    planner = Planner()
    plan = plan_target(planner, load_target(name), "full")
    provenance = json.loads((JOBS.parent / "provenance.json").read_text()).get(name, {})
    if "finished_rows" in provenance:
        plan = cut_to_rows(plan, provenance["finished_rows"])
    needed = set().union(*(row_jobs(plan, row.name, planner.jobs) for row in plan.target.rows))
    committed = {f.name for f in FOLDERS}
    missing = [h for h in needed if planner.jobs[h].folder not in committed]
    if missing:
        pytest.skip(f"{name}: {len(missing)} of its {len(needed)} jobs are not committed yet")
    _, files = write_outputs(plan, planner.jobs, JOBS, tmp_path, PROVENANCE)
    (csv,) = [f for f in files if f.suffix == ".csv" and not f.stem.endswith("_recovery")]
    assert csv.read_text() == (JOBS.parent / csv.name).read_text()
    for table in (f for f in files if f.suffix == ".json"):  # a table's per-seed values (no provenance in them)
        assert table.read_text() == (JOBS.parent / table.name).read_text()
