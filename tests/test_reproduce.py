"""`unn reproduce`: job hashing, target definitions, and small end-to-end runs (local pool and Ray)."""

from __future__ import annotations

import csv
import json
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from unn.algorithm.imitation import ImitationConfig
from unn.bases.learned import B_OUTPUT_VERSION, RL_BASE_VERSION
from unn.cli import main
from unn.config import leaf_paths
from unn.experiments.reproduce import (
    TARGETS,
    Job,
    JobFailed,
    Planner,
    config_hash,
    finished_part,
    load_target,
    pending,
    plan_target,
    provenance,
    reproduce,
    runner,
    tables,
)
from unn.experiments.reproduce.jobs import FIRST_FIELDS, train_job_spec, train_spec
from unn.experiments.train import TrainConfig

TINY_BUDGET = """
[presets.quick]
seeds = [0, 1, 2]
total_steps = 256
num_envs = 8
eval_presets = 12
ppo = { num_steps = 16, update_epochs = 1 }
"""
TABLE = (
    """
target = "tiny-table1"
kind = "versus"
task = "catcher"
bases = "A"
title = "Table I on one arm"
note = "test-only"
"""
    + TINY_BUDGET
    + """
[[rows]]
name = "3 joints"
robot = "arm3"
"""
)


def write(tmp_path: Path, text: str, name: str = "target.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------- hashing
def test_config_hash_is_stable_and_sensitive_to_every_value():
    config = {"task": "catcher", "seed": 0, "ppo": {"learning_rate": 3e-4, "num_steps": 64}, "robots": ["arm3"]}
    reordered = {"robots": ["arm3"], "ppo": {"num_steps": 64, "learning_rate": 3e-4}, "seed": 0, "task": "catcher"}
    assert config_hash(config) == config_hash(reordered) == config_hash(json.loads(json.dumps(config)))
    changes = [
        {**config, "seed": 1},
        {**config, "task": "double-catcher"},
        {**config, "robots": ["arm4"]},
        {**config, "ppo": {**config["ppo"], "learning_rate": 3.0001e-4}},
        {**config, "extra": None},
    ]
    hashes = {config_hash(c) for c in changes}
    assert len(hashes) == len(changes) and config_hash(config) not in hashes
    job = Job("train", {"config": config})
    assert job.hash == Job("train", {"config": reordered}).hash
    assert job.hash != Job("evaluate", {"config": config}).hash  # the kind is part of the identity


def test_options_added_since_the_first_full_jobs_keep_their_hashes_until_used():
    """The results/full jobs trained at commit ed33fc7, before imitation, curricula, shaping, correlated noise,
    task frames and the smoothness loss existed: their hashes (the job folders' names) are planned again, so
    they are reused. The notice's config has changed since (the second study's file, smooth_coef set), so its
    jobs are new ones."""
    planner = Planner()
    plan = plan_target(planner, load_target("table1"), "full")
    labels = {job.label: h for h, job in planner.jobs.items()}
    assert labels["baseline arm3 s0"] == "0d5cf2974c0e18de" and labels["baseline arm6 s4"] == "337767257a2219b0"
    notice = planner.jobs[labels["notice arm3 A s0"]].spec["config"]
    assert notice["ppo"]["smooth_coef"] > 0 and labels["notice arm3 A s0"] == "2bb58c157ecca25b"
    assert labels["evaluate notice arm3 A s0"] == "efbdc7e1cf761504"  # the first jobs': 4d65…, 9560…
    config = TrainConfig.from_dict(planner.jobs["0d5cf2974c0e18de"].spec["config"])
    assert config == TrainConfig.from_dict(train_spec(config))  # nothing is lost: the omitted are the defaults
    spec = train_spec(config)  # and at their defaults, only the first jobs' fields are written
    assert leaf_paths(spec) == FIRST_FIELDS
    # Set, an option is part of the hash as every other field is.
    config = TrainConfig.from_dict(notice)
    for changed in (
        replace(config, curriculum_steps=0, imitation=ImitationConfig(episodes=4)),
        replace(config, network=replace(config.network, task_frame=True)),
        replace(config, ppo=replace(config.ppo, noise_correlation=0.5)),
        replace(config, ppo=replace(config.ppo, bound_coef=1.0)),
        replace(config, ppo=replace(config.ppo, smooth_coef=0.0)),
    ):
        assert config_hash(train_spec(changed)) != config_hash(train_spec(config))
    assert plan.cells


def test_runs_of_c_and_d_bases_name_their_version_and_the_others_do_not():
    """C/D output bases changed meaning (`RL_BASE_VERSION`: the instruction scaled into range as a whole, no
    longer clipped per entry): their runs get new hashes; every other job keeps its own (Table I's above)."""
    planner = Planner()
    plan_target(planner, load_target("table3"), "full")
    plan_target(planner, load_target("fig6"), "full")
    trains = [job for job in planner.jobs.values() if job.kind == "train"]
    for job in trains:
        rl = set(job.spec["config"]["bases"]["types"]) & {"C", "D"} and job.spec["config"]["agent"] != "baseline"
        assert job.spec.get("rl_bases") == (RL_BASE_VERSION if rl else None), job.label
    assert any("rl_bases" in job.spec for job in trains) and RL_BASE_VERSION == 2
    config = TrainConfig.from_dict(next(job for job in trains if "rl_bases" in job.spec).spec["config"])
    assert config_hash(train_job_spec(config)) != config_hash({"config": train_spec(config)})


def test_jobs_with_b_bases_name_their_version_and_the_others_do_not():
    """B output bases changed meaning (`B_OUTPUT_VERSION` 2: a learned Jacobian; 3: a larger one): the training
    and transfer jobs with B bases get new hashes; every other job keeps its own."""
    planner = Planner()
    for target in ("table2", "table3"):
        plan_target(planner, load_target(target), "full")
    b_jobs = []
    for job in planner.jobs.values():
        if job.kind == "train" and job.spec["config"]["agent"] != "baseline":
            uses_b = "B" in job.spec["config"]["bases"]["types"]
        elif job.kind == "transfer":
            uses_b = "B" in job.spec["bases"]
        else:
            uses_b = False
        assert job.spec.get("b_bases") == (B_OUTPUT_VERSION if uses_b else None), job.label
        b_jobs += [job] if uses_b else []
    assert {job.kind for job in b_jobs} == {"train", "transfer"} and B_OUTPUT_VERSION == 3


def test_a_dependent_job_hash_follows_its_dependency(tmp_path):
    """A transfer's hash names its notice's hash: a new notice budget means a new transfer job."""
    text = TINY_BUDGET + '[[rows]]\nname = "R4A -> R3A"\nsource = "arm4"\ntarget = "arm3"\nbases = "A"\n'
    head = 'target = "t"\nkind = "transfer"\ntask = "catcher"\n'
    hashes = []
    for steps in (256, 512):
        planner = Planner()
        plan = plan_target(planner, load_target(write(tmp_path, head + text.replace("256", str(steps)))), "quick")
        transfer = planner.jobs[plan.cells[("R4A -> R3A", 0, "second")]]
        assert transfer.kind == "transfer" and transfer.deps == (transfer.spec["notice_job"],)
        assert planner.jobs[transfer.deps[0]].spec["config"]["total_steps"] == steps
        hashes.append(transfer.hash)
    assert hashes[0] != hashes[1]


# ---------------------------------------------------------------------- definitions
@pytest.mark.parametrize("name", TARGETS)
def test_shipped_targets_load_and_plan(name):
    target = load_target(name)
    assert target.name == name
    assert set(target.presets) == {"quick", "full"}
    for preset, budget in target.presets.items():
        assert len(budget.seeds) >= 3, f"{name} {preset}: at least 3 seeds"
        assert budget.estimated_runtime, f"{name} {preset}: state the estimated runtime"
        planner = Planner()
        plan = plan_target(planner, target, preset)
        assert {row for row, _, _ in plan.cells} == {row.name for row in target.rows}
    assert target.presets["quick"].total_steps < target.presets["full"].total_steps


def test_all_targets_share_jobs_with_each_other():
    planner, separate = Planner(), 0
    for name in TARGETS:
        plan_target(planner, load_target(name), "full")
        own = Planner()
        plan_target(own, load_target(name), "full")
        separate += len(own.jobs)
    assert len(planner.jobs) < separate  # e.g. fig5's runs are table1's


def test_table3_and_table4_readings():
    t3 = load_target("table3")
    row = next(r for r in t3.rows if r.name == "R4A -> R3C")
    assert row.policies["second"].role == "bases" and row.policies["second"].notice_robots == ("arm4",)
    assert row.policies["first"].role == "notice" and row.policies["first"].robots == ("arm3",)
    assert next(r for r in t3.rows if r.name == "R5A -> R5B").policies["second"].role == "transfer"
    t4 = {r.name: r.policies["policy"] for r in load_target("table4").rows}
    assert [t4[k].role for k in t4] == ["baseline", "notice", "transfer", "bases", "bases"]
    assert t4["(4,4) A/C"].bases == ("A", "C") and t4["(4,4) A/C"].notice_robots == ("arm3", "arm3")


def test_over_seeds_gives_the_mean_std_and_a_students_t_interval_by_hand():
    """Five seeds 1 .. 5: mean 3, std sqrt(2.5) = 1.5811, t(4) = 2.776, half-width 2.776 x 1.5811 / sqrt(5)."""
    row = tables._over_seeds("x", [1.0, 2.0, 3.0, 4.0, 5.0])
    assert row["x_mean"] == 3.0 and row["x_std"] == pytest.approx(1.58114, abs=1e-5)
    assert (row["x_ci_low"], row["x_ci_high"]) == pytest.approx((3 - 1.96297, 3 + 1.96297), abs=1e-4)
    assert tables._cell(row, "x", 1) == "3.0 ± 1.6 [1.0 .. 5.0]"
    one = tables._over_seeds("x", [7.0])
    assert one["x_std"] == 0.0 and one["x_ci_low"] is None and tables._cell(one, "x", 0) == "7 ± 0"
    assert tables.t_975(10) == 2.228 and tables.t_975(30) == pytest.approx(2.042, abs=1e-3)
    assert tables.t_975(11) == pytest.approx(2.20099, abs=2e-4)  # the first df past the table
    assert tables.t_975(1000) == pytest.approx(1.962, abs=1e-3)


def test_unknown_target_is_a_value_error_naming_it():
    with pytest.raises(ValueError, match="unknown target 'table9'"):
        load_target("table9")
    with pytest.raises(ValueError, match="no experiment file"):
        load_target("missing/file.toml")
    assert main(["reproduce", "table9"]) == 2


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('kind = "versus"', 'kind = "versus"\ncolour = "red"', r"unknown field\(s\) \['colour'\]"),
        ('robot = "arm3"', 'robot = "arm3"\njoints = 3', r"unknown field\(s\) \['joints'\]"),
        ("num_envs = 8", "num_envs = 8\nepochs = 2", r"unknown field\(s\) \['epochs'\]"),
        ("update_epochs = 1", "update_epoch = 1", r"unknown field\(s\) \['update_epoch'\] in \[presets.quick.ppo\]"),
        (
            "update_epochs = 1",
            "update_epochs = 0",
            r"\[presets.quick.ppo\]: PPOConfig.update_epochs must be at least 1",
        ),
        ("num_envs = 8", "num_envs = 8\nnetwork = { hidden = [0] }", "NetworkConfig.hidden must be layer widths"),
        ("num_envs = 8", "num_envs = 8\nbases = { types = ['B'] }", "bases.types: the rows give"),
        ("num_envs = 8", "num_envs = 8\nbases = { fit_steps = 1.5 }", "bases.fit_steps: expected an integer"),
        ('robot = "arm3"', 'robot = "arm9"', "robot"),
        ('kind = "versus"', 'kind = "bar-chart"', "unknown kind 'bar-chart'"),
        ('bases = "A"', 'bases = "E"', "unknown base type 'E'"),
        ('bases = "A"', 'bases = "C"', "bases: the notice is trained through A or B"),
        ("total_steps = 256", 'total_steps = "many"', "presets.quick.total_steps: expected an integer, got 'many'"),
        ("seeds = [0, 1, 2]", "seeds = [0, 0]", "seeds must be distinct"),
        ("eval_presets = 12", "eval_presets = 5000", "eval_presets 5000"),
        ('task = "catcher"\n', "", "missing field 'task'"),
        ('robot = "arm3"', 'robot = "arm3"\npaper = [1, 2, 3]', "expected 4 numbers"),
        (
            'robot = "arm3"',
            'robot = "arm3"\npaper = [1, 2, 3, "4"]',
            r"rows\[0\].paper\[3\]: expected a number, got '4'",
        ),
        # keys of another kind's schema, and what the schema's types and defaults require
        ('kind = "versus"', 'kind = "versus"\nnative_seed_offset = 1', r"unknown field\(s\) \['native_seed_offset'\]"),
        ('robot = "arm3"', 'robot = "arm3"\nbases = "A"', r"unknown field\(s\) \['bases'\] in rows\[0\]"),
        ('bases = "A"\n', "", "missing field 'bases' in the top level"),
        ('task = "catcher"', 'task = "juggler"', r"unknown task 'juggler'; tasks are \['catcher', 'double-catcher'\]"),
        ("seeds = [0, 1, 2]\n", "", r"missing field 'seeds' in \[presets.quick\]"),
        ("eval_presets = 12\n", "", r"\[presets.quick\]: a versus target needs eval_presets >= 1"),
        ('kind = "versus"', 'kind = "versus"\ncolumns = ["baseline"]', "columns must name the two compared policies"),
        ('robot = "arm3"', 'robot = ["arm3", "arm4"]', r"rows\[0\].robot: the catcher takes 1 robot\(s\)"),
        ('name = "3 joints"', "name = 3", r"rows\[0\].name: expected a string, got 3"),
        ('[[rows]]\nname = "3 joints"\nrobot = "arm3"\n', "", "missing field 'rows' in the top level"),
        ("seeds = [0, 1, 2]", "seeds = [0, true]", r"presets.quick.seeds\[1\]: expected an integer, got True"),
    ],
)
def test_bad_definition_is_a_value_error_naming_the_field(tmp_path, old, new, message):
    """Every mistake is one line that starts with the file and names the key."""
    assert old in TABLE
    path = write(tmp_path, TABLE.replace(old, new, 1))
    with pytest.raises(ValueError, match=message) as error:
        plan_target(Planner(), load_target(path), "quick")
    assert str(error.value).startswith(str(path)) and "\n" not in str(error.value)


def test_the_papers_numbers_are_printed_beside_ours_and_change_no_job(tmp_path):
    with_paper = TABLE.replace('robot = "arm3"', 'robot = "arm3"\npaper = [521, 441, 362, 676]')
    plain = plan_target(planner := Planner(), load_target(write(tmp_path, TABLE)), "quick")
    annotated = plan_target(Planner(), load_target(write(tmp_path, with_paper, "paper.toml")), "quick")
    assert annotated.target.rows[0].paper == (521, 441, 362, 676) and plain.target.rows[0].paper == ()
    assert annotated.cells == plain.cells  # same job hashes: the paper's numbers are not a config
    lines = tables.write_table(annotated, [fake_row(paper="521 / 441 / 362 / 676")], tmp_path, FAKE_PROVENANCE)
    markdown = lines[0].read_text()
    assert "paper (common success, common fail, success baseline only, success notice only)" in markdown
    assert markdown.splitlines()[-3].endswith("| 521 / 441 / 362 / 676 |")
    assert read_csv(tmp_path / "tiny-table1.csv")[0]["paper"] == "521 / 441 / 362 / 676"
    assert len(planner.jobs) == 13


FAKE_PROVENANCE = {"command": "unn reproduce test", "git_commit": "0" * 40, "finished": "now"}


def fake_row(**extra) -> dict:
    """A table row as `table_rows` makes it: every column's mean and std."""
    keys = [*tables.COMPARISON_KEYS, "first_successes", "second_successes"]
    values = {f"{k}_{s}": 1.0 for k in keys for s in ("mean", "std")}
    return {"row": "3 joints", "seeds": 3, "presets": 12, **values, **extra}


def test_unknown_preset_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="no preset 'full'"):
        plan_target(Planner(), load_target(write(tmp_path, TABLE)), "full")
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        reproduce(write(tmp_path, TABLE), "huge", tmp_path / "out")


def test_a_failed_job_is_reported_and_its_dependents_not_run(tmp_path, monkeypatch):
    real = runner.run_job

    def flaky(kind, spec, job_hash, jobs_root):
        if kind == "train" and spec["config"]["agent"] == "baseline":
            raise RuntimeError("simulated crash")
        return {"hash": job_hash} if kind != "train" else real(kind, spec, job_hash, jobs_root)

    monkeypatch.setattr(runner, "run_job", flaky)
    text = TABLE.replace("seeds = [0, 1, 2]", "seeds = [0]").replace("total_steps = 256", "total_steps = 128")
    with pytest.raises(JobFailed, match=r"2 job\(s\) failed(.|\n)*simulated crash(.|\n)*a job it depends on failed"):
        reproduce(write(tmp_path, text), out=tmp_path / "out", workers=1, log=lambda _: None)


def test_ready_jobs_deepest_first_so_each_training_is_evaluated_before_the_next_starts(tmp_path, monkeypatch):
    started = []
    monkeypatch.setattr(runner, "run_job", lambda kind, spec, h, root: started.append(h) or {"hash": h})
    planner = Planner()
    plan_target(planner, load_target(write(tmp_path, TABLE)), "quick")
    jobs = planner.jobs  # 3 seeds x (baseline, notice) x (train, evaluate) + the oracle
    runner.execute(jobs, tmp_path / "jobs", workers=1, log=lambda _: None)
    assert sorted(started) == sorted(jobs)
    for i, h in enumerate(started):
        if jobs[h].deps:  # an evaluation runs right after the training it reads
            assert jobs[h].kind == "evaluate" and jobs[h].deps == (started[i - 1],)
    assert runner._depths(jobs) == {h: 1 if job.deps else 0 for h, job in jobs.items()}


def test_a_dry_run_lists_the_jobs_to_run_and_writes_nothing(tmp_path, capsys):
    path, out = write(tmp_path, TABLE), tmp_path / "out"
    assert main(["reproduce", str(path), "--out", str(out), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "13 job(s)" in text and "0 finished, 13 to run (6 train, 6 evaluate, 1 oracle)" in text
    assert "baseline arm3 s0 (train-" in text and not out.exists()
    jobs, todo = pending(path, out=out)
    oracle = next(job for job in todo if job.kind == "oracle")
    (out / "jobs" / oracle.folder).mkdir(parents=True)
    (out / "jobs" / oracle.folder / "result.json").write_text(json.dumps({"hash": oracle.hash}))  # as if it ran
    assert main(["reproduce", str(path), "--out", str(out), "--dry-run"]) == 0
    assert "1 finished, 12 to run (6 train, 6 evaluate)" in capsys.readouterr().out
    rest = [job.hash for job in pending(path, out=out)[1]]
    assert len(jobs) == 13 and rest == [job.hash for job in todo if job is not oracle]


def test_a_row_is_finished_only_when_every_job_it_reads_is(tmp_path):
    two_rows = load_target(write(tmp_path, TABLE + '[[rows]]\nname = "4 joints"\nrobot = "arm4"\n'))
    planner = Planner()
    plan = plan_target(planner, two_rows, "quick")
    jobs_root = tmp_path / "jobs"

    def finish(h: str) -> None:
        (jobs_root / planner.jobs[h].folder).mkdir(parents=True)
        (jobs_root / planner.jobs[h].folder / "result.json").write_text(json.dumps({"hash": h}))

    first = {h for key, h in plan.cells.items() if key[0] == "3 joints"}
    for h in first:  # the evaluations, not yet the trainings they read
        finish(h)
    assert finished_part(plan, planner.jobs, jobs_root) is None
    for h in first:
        for d in planner.jobs[h].deps:
            finish(d)
    assert finished_part(plan, planner.jobs, jobs_root) is None  # the oracle is missing
    finish(plan.oracle["3 joints"])
    part = finished_part(plan, planner.jobs, jobs_root)
    assert [row.name for row in part.target.rows] == ["3 joints"] and set(part.oracle) == {"3 joints"}
    assert set(part.cells.values()) == first and part.target.title.endswith(
        "(partial: the 1 of 2 rows whose jobs have finished)"
    )


def test_tables_of_finished_rows_with_none_finished_is_refused_and_writes_nothing(tmp_path, capsys):
    path, out = write(tmp_path, TABLE), tmp_path / "out"
    assert main(["reproduce", str(path), "--out", str(out), "--finished"]) == 2
    assert "no row has all its jobs finished in" in capsys.readouterr().err and not out.exists()
    with pytest.raises(SystemExit):  # one or the other
        main(["reproduce", str(path), "--out", str(out), "--finished", "--dry-run"])
    assert not out.exists()


def test_ray_without_ray_installed_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` raise ImportError
    with pytest.raises(ValueError, match=r"--ray needs the optional Ray dependency: pip install 'unn\[ray\]'"):
        reproduce(write(tmp_path, TABLE), out=tmp_path / "out", ray_address="auto", log=lambda _: None)


# ---------------------------------------------------------------------- end to end
def check_comparison_table(out: Path, name: str, presets: int, seeds: int) -> list[dict[str, str]]:
    rows = read_csv(out / f"{name}.csv")
    per_seed = json.loads((out / f"{name}.json").read_text())["rows"]
    assert rows and len(rows) == len(per_seed)
    for row, raw in zip(rows, per_seed, strict=True):
        means = [float(row[f"{k}_mean"]) for k in tables.COMPARISON_KEYS]
        assert sum(means) == pytest.approx(presets), row
        for s in range(seeds):
            assert sum(raw[f"{k}_per_seed"][s] for k in tables.COMPARISON_KEYS) == presets
        assert int(row["presets"]) == presets and int(row["seeds"]) == seeds
    return rows


@pytest.mark.slow
def test_table_end_to_end_in_a_process_pool_then_resumed(tmp_path):
    path, out = write(tmp_path, TABLE), tmp_path / "out"
    first = reproduce(path, "quick", out, workers=2, log=lambda _: None)
    # 3 seeds x (baseline, notice) x (train, evaluate) + the oracle
    assert len(first.ran) == 13 and first.skipped == []
    rows = check_comparison_table(out, "tiny-table1", presets=12, seeds=3)
    assert 0 <= int(rows[0]["oracle_successes"]) <= 12
    markdown = (out / "tiny-table1.md").read_text()
    assert "| 3 joints |" in markdown and "success baseline only" in markdown and " ± " in markdown
    provenance = json.loads((out / "provenance.json").read_text())["tiny-table1"]
    assert provenance["command"].startswith("unn reproduce") and provenance["git_commit"]
    assert provenance["git_dirty"] in (True, False)  # in a git checkout
    assert len(provenance["jobs"]) == 13

    second = reproduce(path, "quick", out, workers=2, log=lambda _: None)
    assert second.ran == [] and sorted(second.skipped) == sorted(first.ran)
    assert read_csv(out / "tiny-table1.csv") == rows  # same results, recomputed from the saved jobs

    # A job lost mid-way (no result.json) is the only one run again.
    evaluation = next(p for p in (out / "jobs").iterdir() if p.name.startswith("evaluate-"))
    (evaluation / "result.json").unlink()
    third = reproduce(path, "quick", out, workers=1, log=lambda _: None)
    assert third.ran == [evaluation.name.split("-", 1)[1]] and len(third.skipped) == 12
    # A training run that lost its result resumes from its checkpoint rather than refusing its folder.
    run = next(p for p in (out / "jobs").iterdir() if p.name.startswith("train-"))
    (run / "result.json").unlink()
    fourth = reproduce(path, "quick", out, workers=1, log=lambda _: None)
    assert fourth.ran == [run.name.split("-", 1)[1]]
    assert json.loads((run / "result.json").read_text())["global_step"] == 256
    assert read_csv(out / "tiny-table1.csv") == rows
    assert main(["reproduce", str(path), "--out", str(out), "--workers", "1"]) == 0

    # A second row, not run: --finished writes the first row's table, says it is partial, and runs nothing.
    two_rows = write(tmp_path, TABLE + '[[rows]]\nname = "4 joints"\nrobot = "arm4"\n', "two_rows.toml")
    before = sorted(p.name for p in (out / "jobs").iterdir())
    assert main(["reproduce", str(two_rows), "--out", str(out), "--finished"]) == 0
    assert sorted(p.name for p in (out / "jobs").iterdir()) == before
    assert read_csv(out / "tiny-table1.csv") == rows
    assert "\n(partial: the 1 of 2 rows whose jobs have finished)" in (out / "tiny-table1.md").read_text()
    entry = json.loads((out / "provenance.json").read_text())["tiny-table1"]
    assert entry["finished_rows"] == ["3 joints"] and entry["command"].endswith("--finished")
    assert len(entry["jobs"]) == 13


@pytest.mark.slow
def test_transfer_and_rewards_tables(tmp_path):
    one_seed = TINY_BUDGET.replace("seeds = [0, 1, 2]", "seeds = [0]")
    transfer = write(
        tmp_path,
        'target = "tiny-table3"\nkind = "transfer"\ntask = "catcher"\n'
        + one_seed
        + "".join(
            f'[[rows]]\nname = "{n}"\nsource = "{s}"\ntarget = "arm3"\nbases = "{b}"\n'
            for n, s, b in (("R4A -> R3A", "arm4", "A"), ("R3A -> R3A", "arm3", "A"), ("R3A -> R3C", "arm3", "C"))
        ),
        "t3.toml",
    )
    out = tmp_path / "out"
    report = reproduce(transfer, out=out, workers=1, log=lambda _: None)
    # notices on arm4 and arm3, C bases under the arm3 notice; 3 evaluations (R3A -> R3A is the native one)
    assert len(report.ran) == 6
    rows = {r["row"]: r for r in check_comparison_table(out, "tiny-table3", presets=12, seeds=1)}
    same = rows["R3A -> R3A"]  # the native agent against itself: identical outcomes
    assert float(same["only_first_mean"]) == float(same["only_second_mean"]) == 0

    rewards = write(
        tmp_path,
        'target = "tiny-table4"\nkind = "rewards"\ntask = "double-catcher"\n'
        'notice_robots = ["arm3", "arm3"]\nnotice_bases = ["A", "A"]\n'
        + one_seed
        + '[[rows]]\nname = "(3,3) baseline"\nrobots = ["arm3", "arm3"]\nbases = "baseline"\n'
        + '[[rows]]\nname = "(3,3) A/A"\nrobots = ["arm3", "arm3"]\nbases = ["A", "A"]\n',
        "t4.toml",
    )
    reproduce(rewards, out=out, workers=1, log=lambda _: None)
    table = read_csv(out / "tiny-table4.csv")
    assert [r["row"] for r in table] == ["(3,3) baseline", "(3,3) A/A"]
    for r in table:
        assert float(r["max_reward_mean"]) >= float(r["mean_reward_mean"]) >= 0
        assert 0 <= float(r["success_rate_mean"]) <= 1
    assert "max reward" in (out / "tiny-table4.md").read_text()


@pytest.mark.slow
def test_figure_png_is_written(tmp_path):
    text = (
        'target = "tiny-fig5"\nkind = "curves"\ntask = "catcher"\ntitle = "learning curves"\n'
        + TINY_BUDGET.replace("seeds = [0, 1, 2]", "seeds = [0, 1]").replace("256", "512")
        + '[[rows]]\nname = "R3A"\nrobots = ["arm3"]\nbases = ["A"]\n'
        + '[[rows]]\nname = "R3"\nrobots = ["arm3"]\nbases = "baseline"\n'
    )
    out = tmp_path / "out"
    report = reproduce(write(tmp_path, text), out=out, workers=1, log=lambda _: None)
    assert len(report.ran) == 4  # training runs only: a curve needs no evaluation
    png = out / "tiny-fig5.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    curves = read_csv(out / "tiny-fig5.csv")
    assert {r["curve"] for r in curves} == {"R3A", "R3"}
    for r in curves:
        assert float(r["min"]) <= float(r["mean"]) <= float(r["max"]) and r["seeds"] == "2"


@pytest.mark.slow
def test_table_on_a_real_local_ray_instance(tmp_path):
    ray = pytest.importorskip("ray")
    context = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "out"
        report = reproduce(write(tmp_path, TABLE), out=out, ray_address=context.address_info["address"])
        assert len(report.ran) == 13
        check_comparison_table(out, "tiny-table1", presets=12, seeds=3)
        again = reproduce(write(tmp_path, TABLE), out=out, ray_address=context.address_info["address"])
        assert again.ran == [] and len(again.skipped) == 13
        path = str(tmp_path / "target.toml")
        assert main(["reproduce", path, "--out", str(out), "--ray", context.address_info["address"]]) == 0
    finally:
        ray.shutdown()


def test_a_job_another_process_is_running_is_refused_until_that_process_exits(tmp_path):
    import subprocess
    import textwrap

    spec = {"task": "catcher", "robots": ["arm3"], "presets": 2, "num_envs": 2}
    folder = tmp_path / "jobs" / "oracle-abc"
    folder.mkdir(parents=True)
    holder = textwrap.dedent(
        f"""
        import fcntl, os, sys
        handle = open({str(folder / ".lock")!r}, "a+")
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        handle.write(f"pid {{os.getpid()}} on test"); handle.flush()
        print("locked", flush=True)
        sys.stdin.read()  # hold the lock until the test closes our stdin
        """
    )
    child = subprocess.Popen([sys.executable, "-c", holder], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "locked"
        with pytest.raises(
            runner.JobBusy, match=rf"oracle-abc is being run by another process \(pid {child.pid} on test\)"
        ):
            runner.run_job("oracle", spec, "abc", str(tmp_path / "jobs"))
        assert not (folder / "result.json").exists()
    finally:
        child.stdin.close()
        child.wait(timeout=30)
    # The holder is gone, and with it its lock: the job runs.
    result = runner.run_job("oracle", spec, "abc", str(tmp_path / "jobs"))
    assert result["hash"] == "abc" and (folder / "result.json").is_file()
    # What it ran on: across kinds of CPU, long trainings are not bit-identical.
    assert result["ran_on"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert result["ran_on"]["threads"] == str(torch.get_num_threads())
    assert result["ran_on"]["cpu"] and result["ran_on"]["git_commit"] == provenance.git_commit()


def test_a_job_finished_meanwhile_is_not_run_again(tmp_path, monkeypatch):
    spec = {"task": "catcher", "robots": ["arm3"], "presets": 2, "num_envs": 2}
    first = runner.run_job("oracle", spec, "abc", str(tmp_path))
    calls = []
    monkeypatch.setattr(runner, "_run_evaluation", lambda *args: calls.append(args) or {})
    # A second reproduction that planned the job before the first finished it gets its result.
    assert runner.run_job("oracle", spec, "abc", str(tmp_path)) == first and calls == []


def test_a_checkout_that_moved_while_work_ran_is_recorded():
    unmoved: dict = {}
    provenance.note_moved_checkout(unmoved, provenance.git_commit())
    moved: dict = {"git_commit": "0" * 40}
    provenance.note_moved_checkout(moved, "0" * 40)  # started at another commit than the one checked out now
    assert unmoved == {} and moved == {"git_commit": "0" * 40, "git_commit_at_end": provenance.git_commit()}


def test_git_dirty_looks_at_the_code_not_at_results(tmp_path):
    import shutil
    import subprocess

    if shutil.which("git") is None:
        pytest.skip("git is not installed")

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    (tmp_path / "src").mkdir()
    (tmp_path / "results").mkdir()
    (tmp_path / "src" / "code.py").write_text("x = 1\n")
    (tmp_path / "results" / "table.md").write_text("| a |\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    assert provenance.git_dirty(tmp_path) is False
    (tmp_path / "results" / "table.md").write_text("| b |\n")  # a reproduction rewrote its table
    assert provenance.git_dirty(tmp_path) is False
    (tmp_path / "src" / "new.py").write_text("y = 2\n")  # a new module is code too
    assert provenance.git_dirty(tmp_path) is True
    (tmp_path / "src" / "new.py").unlink()
    (tmp_path / "src" / "code.py").write_text("x = 2\n")
    assert provenance.git_dirty(tmp_path) is True
    assert provenance.git_dirty(tmp_path / "src" / "code.py") is None  # not a folder: unknown
