"""``unn reproduce TARGET``: the paper's tables and figures as a graph of hashed, resumable jobs.

A target (``table1`` ... ``table4``, ``fig5``, ``fig6``, ``fig8``, or ``all`` of those seven; and
``adapt``, lifelong adaptation, issue 13) is defined by a TOML file in ``experiments/`` (or any TOML
file given by path): its rows, and per preset
(``quick``, ``full``) its budgets, seeds and number of evaluation presets. Nothing about an
experiment is a code constant. One module per job:

* `targets`: the files' schema (dataclasses, read like train configs) and what a file means;
* `jobs`: the planner, which turns targets into a deduplicated graph of hashed jobs;
* `runner`: running one job in its locked folder, and the graph in a local pool or on Ray;
* `tables`: the tables (and, through `unn.experiments.figures`, the figures), from job results only;
* `provenance`: the git commit, versions and command behind every output.

Output, in ``--out`` (default ``results/<preset>/``): ``<target>.md`` and ``<target>.csv`` (mean
± std over seeds, ddof=1), ``<target>.json`` (per-seed values), ``<fig>.png`` and ``<fig>.csv``
(the curves plotted), ``provenance.json`` and ``jobs/``. ``--finished`` (`report_finished`) writes them
from the rows whose jobs have all finished, running nothing: a long reproduction's tables row by row.
Targets run into the same ``--out`` share their common jobs (fig5's runs are table1's, fig8's are
table4's, table2 reuses table1's baselines).

Runtimes on the 2-core reference machine (shared, load average 3-5), ``--workers 2``. Quick
(measured): ``all`` 15 min; table1 2 min, table2 7 min (fitting B bases dominates), table3 4
min, table4 5 min, each figure about 1 min. The quick budgets are smoke tests of the pipeline,
far too short to learn the task (expect zero successes). Full (estimated from ~7k env-steps/s
per catcher worker, ~2.3k per double-catcher worker, ~2 min per 2000-preset evaluation):
table1 2 h, table3 1.5 h, fig5 45 min (nothing after table1), fig6 45 min (25 min after table1);
measured with the tuned files: table2 4 h after table1 (7.8 worker-hours of its own), table4 2.2 h
(4.3 worker-hours), fig8 1.4 h (nothing after table4). ``--dry-run`` lists what is left to run in ``--out``.
``adapt``: quick 5.4 min of CPU (18 min of wall time at load average 8-10); full 0.43-0.97 h of
job time per arm3 row (measured on 4 of its 14 rows), 5-7 h for all 14 with 2 workers (estimated).
"""

from __future__ import annotations

import hashlib
import json
import shlex
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from unn.experiments.reproduce.jobs import Job, Plan, Planner, config_hash, plan_target, with_dependencies
from unn.experiments.reproduce.provenance import git_commit, git_dirty, run_entry, write_provenance
from unn.experiments.reproduce.runner import JobFailed, execute, is_done
from unn.experiments.reproduce.tables import write_outputs
from unn.experiments.reproduce.targets import PAPER_TARGETS, PRESETS, TARGETS, Budget, Target, load_target


@dataclass
class RunReport:
    out: Path
    ran: list[str] = field(default_factory=list)
    """Hashes of the jobs run this time."""
    skipped: list[str] = field(default_factory=list)
    """Hashes of the jobs whose result existed already."""
    files: list[Path] = field(default_factory=list)
    tables: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    """Per target, its rows as written to the CSV."""


def reproduce(
    target: str | Path,
    preset: str = "quick",
    out: str | Path | None = None,
    workers: int = 2,
    ray_address: str | None = None,
    command: str | None = None,
    directory: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> RunReport:
    """Plan, run (skipping finished jobs) and report one target, ``all``, or a TOML file's target."""
    plans, planner = plan_targets(target, preset, directory)
    out = out_folder(out, preset)
    log(f"{', '.join(p.target.name for p in plans)} ({preset}): {len(planner.jobs)} job(s) -> {out}")
    jobs_root = out / "jobs"
    commit, dirty = git_commit(), git_dirty()  # the code the jobs start with
    ran, skipped = execute(planner.jobs, jobs_root, workers, ray_address, log)
    report = RunReport(out, ran, skipped)
    command = command or shlex.join(["unn", "reproduce", str(target), "--preset", preset, "--out", str(out)])
    _write_tables([(plan, plan) for plan in plans], planner.jobs, report, run_entry(command, preset, commit, dirty))
    log(f"ran {len(ran)} job(s), skipped {len(skipped)}; wrote {', '.join(str(f) for f in report.files)}")
    return report


def report_finished(
    target: str | Path,
    preset: str = "quick",
    out: str | Path | None = None,
    command: str | None = None,
    directory: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> RunReport:
    """Write a target's tables from the rows whose jobs have all finished in ``out``, and run nothing: the
    tables of a reproduction that takes several sittings, row by row. A row with any job unfinished is left
    out whole; a table that leaves rows out says so in its title and in ``provenance.json`` (whose budget and
    definition are still the whole file's)."""
    plans, planner = plan_targets(target, preset, directory)
    out = out_folder(out, preset)
    jobs_root = out / "jobs"
    parts = [(plan, finished_part(plan, planner.jobs, jobs_root)) for plan in plans]
    if all(part is None for _, part in parts):  # checked before anything is written
        raise ValueError(f"{target} ({preset}): no row has all its jobs finished in {out}; nothing written")
    for plan, part in parts:
        done = len(part.target.rows) if part else 0
        log(
            f"{plan.target.name}: {done} of {len(plan.target.rows)} row(s) finished" + ("" if part else ", not written")
        )
    command = command or shlex.join(
        ["unn", "reproduce", str(target), "--preset", preset, "--out", str(out), "--finished"]
    )
    report = RunReport(out)
    written = [(plan, part) for plan, part in parts if part is not None]
    _write_tables(written, planner.jobs, report, run_entry(command, preset, git_commit(), git_dirty()))
    log(f"wrote {', '.join(str(f) for f in report.files)}")
    return report


def _write_tables(parts: list[tuple[Plan, Plan]], jobs: dict[str, Job], report: RunReport, provenance: dict) -> None:
    """Each (whole plan, the part of it to report)'s outputs in ``report.out``, then ``provenance.json``; a part
    with fewer rows than its plan names them (``finished_rows``)."""
    for whole, part in parts:
        rows, files = write_outputs(part, jobs, report.out / "jobs", report.out, provenance)
        report.tables[part.target.name] = rows
        report.files += files
        entry = _target_entry(part, jobs, files, report.out)
        if len(part.target.rows) < len(whole.target.rows):
            entry["finished_rows"] = [row.name for row in part.target.rows]
        provenance.setdefault("targets", {})[part.target.name] = entry
    report.files.append(write_provenance(report.out, provenance))


def finished_part(plan: Plan, jobs: dict[str, Job], jobs_root: Path) -> Plan | None:
    """The plan cut to its rows whose jobs (and what they read) have all finished in ``jobs_root``; None
    when no row has finished."""
    done = [
        row.name for row in plan.target.rows if all(is_done(jobs_root, jobs[h]) for h in row_jobs(plan, row.name, jobs))
    ]
    return cut_to_rows(plan, done) if done else None


def cut_to_rows(plan: Plan, names: list[str]) -> Plan:
    """The plan with only the named rows, its title saying how many it keeps when not all."""
    rows = tuple(row for row in plan.target.rows if row.name in names)
    title = plan.target.title
    if len(rows) < len(plan.target.rows):
        # on a line of its own: a figure's title is one line wide
        title += f"\n(partial: the {len(rows)} of {len(plan.target.rows)} rows whose jobs have finished)"
    return replace(
        plan,
        target=replace(plan.target, rows=rows, title=title),
        cells={key: h for key, h in plan.cells.items() if key[0] in names},
        oracle={name: h for name, h in plan.oracle.items() if name in names},
        told_oracle={name: h for name, h in plan.told_oracle.items() if name in names},
    )


def row_jobs(plan: Plan, row: str, jobs: dict[str, Job]) -> set[str]:
    """One row's jobs and, transitively, those they read."""
    own = [h for key, h in plan.cells.items() if key[0] == row]
    own += [found[row] for found in (plan.oracle, plan.told_oracle) if row in found]
    return with_dependencies(own, jobs)


def out_folder(out: str | Path | None, preset: str) -> Path:
    """The output folder: ``out``, or ``results/<preset>`` by default."""
    return Path(out or f"results/{preset}")


def plan_targets(target: str | Path, preset: str, directory: str | Path | None = None) -> tuple[list[Plan], Planner]:
    """The plans of one target, ``all``, or a TOML file's target, and the planner holding their jobs."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; presets are {list(PRESETS)}")
    names = PAPER_TARGETS if target == "all" else (target,)
    planner = Planner()
    plans = [plan_target(planner, load_target(name, directory), preset) for name in names]
    return plans, planner


def pending(
    target: str | Path, preset: str = "quick", out: str | Path | None = None, directory: str | Path | None = None
) -> tuple[dict[str, Job], list[Job]]:
    """Every job of a target and those not finished in ``out`` yet (in the plan's order); reads, writes nothing."""
    _, planner = plan_targets(target, preset, directory)
    jobs_root = out_folder(out, preset) / "jobs"
    return planner.jobs, [job for job in planner.jobs.values() if not is_done(jobs_root, job)]


def _target_entry(plan: Plan, jobs: dict[str, Job], files: list[Path], out: Path) -> dict[str, Any]:
    """A target's part of ``provenance.json``: its definition file, budget, jobs and outputs."""
    return {
        "definition": str(plan.target.path),
        "definition_sha256": hashlib.sha256(plan.target.path.read_bytes()).hexdigest(),
        "budget": _budget_dict(plan.budget),
        "jobs": sorted(
            with_dependencies([*plan.cells.values(), *plan.oracle.values(), *plan.told_oracle.values()], jobs)
        ),
        "files": [str(f.relative_to(out)) for f in files],
    }


def _budget_dict(budget: Budget) -> dict[str, Any]:
    data = {f.name: getattr(budget, f.name) for f in fields(budget) if f.init}  # the file's keys (tuned files by name)
    data["hyperparameters"] = {k: v for k, v in asdict(budget.hyperparameters).items() if v is not None}
    return json.loads(json.dumps(data, default=asdict))  # tuples as lists, sections as tables


__all__ = [
    "PRESETS",
    "TARGETS",
    "Job",
    "JobFailed",
    "Plan",
    "Planner",
    "RunReport",
    "Target",
    "config_hash",
    "cut_to_rows",
    "finished_part",
    "load_target",
    "out_folder",
    "pending",
    "plan_target",
    "plan_targets",
    "report_finished",
    "reproduce",
    "row_jobs",
]
