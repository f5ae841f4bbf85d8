"""A target's outputs, written from its jobs' results only: tables (Markdown, CSV, JSON) and figures.

``<target>.md`` and ``<target>.csv`` hold mean ± std over seeds (ddof=1), ``<target>.json`` the
per-seed values; a curves target is drawn by `unn.experiments.figures` (``<target>.png`` and the
plotted numbers as ``<target>.csv``).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from unn.evaluation import compare
from unn.experiments import figures
from unn.experiments.reproduce.jobs import Job, Plan
from unn.experiments.reproduce.runner import load_eval
from unn.experiments.reproduce.targets import Target
from unn.files import atomic_write

COMPARISON_KEYS = ("common_success", "common_fail", "only_first", "only_second")


def table_rows(plan: Plan, jobs: dict[str, Job], jobs_root: Path) -> list[dict[str, Any]]:
    """The target's rows, each with per-seed values and their mean and std (ddof=1) over seeds."""
    rows = []
    for row in plan.target.rows:
        per_seed: dict[str, list[float]] = {}
        for seed in plan.budget.seeds:
            if plan.target.kind == "rewards":
                result = load_eval(jobs_root, jobs[plan.cells[(row.name, seed, "policy")]])
                values = {
                    "max_reward": float(result.returns.max()),
                    "mean_reward": float(result.returns.mean()),
                    "success_rate": result.success_rate,
                }
            else:
                first = load_eval(jobs_root, jobs[plan.cells[(row.name, seed, "first")]])
                second = load_eval(jobs_root, jobs[plan.cells[(row.name, seed, "second")]])
                values = {
                    **compare(first, second),
                    "first_successes": int(first.success.sum()),
                    "second_successes": int(second.success.sum()),
                }
            for key, value in values.items():
                per_seed.setdefault(key, []).append(value)
        entry: dict[str, Any] = {"row": row.name, "seeds": len(plan.budget.seeds), "presets": plan.budget.eval_presets}
        for key, samples in per_seed.items():
            entry[f"{key}_mean"] = float(np.mean(samples))
            entry[f"{key}_std"] = float(np.std(samples, ddof=1)) if len(samples) > 1 else 0.0
            entry[f"{key}_per_seed"] = samples
        if row.name in plan.oracle:
            oracle = load_eval(jobs_root, jobs[plan.oracle[row.name]])
            entry["oracle_successes"] = int(oracle.success.sum())
        if row.paper:
            entry["paper"] = " / ".join(f"{v:g}" for v in row.paper)
        rows.append(entry)
    return rows


def _headers(target: Target) -> list[tuple[str, str]]:
    """(CSV key, Markdown header) of the table's columns, in the paper's order."""
    first, second = target.columns
    if target.kind == "rewards":
        return [("max_reward", "max reward"), ("mean_reward", "mean reward"), ("success_rate", "success rate")]
    columns = [
        ("common_success", "common success"),
        ("common_fail", "common fail"),
        ("only_first", f"success {first} only"),
        ("only_second", f"success {second} only"),
        ("first_successes", f"{first} successes"),
        ("second_successes", f"{second} successes"),
    ]
    return columns


def write_table(plan: Plan, rows: list[dict[str, Any]], out: Path, provenance: dict[str, Any]) -> list[Path]:
    """``<target>.md`` and ``<target>.csv`` (and ``<target>.json`` with per-seed values)."""
    target, budget = plan.target, plan.budget
    out.mkdir(parents=True, exist_ok=True)
    headers = _headers(target)
    has_oracle = any("oracle_successes" in r for r in rows)
    has_paper = any("paper" in r for r in rows)
    keys = ["row", *(f"{k}_{s}" for k, _ in headers for s in ("mean", "std"))]
    keys += ["oracle_successes"] * has_oracle + ["paper"] * has_paper + ["seeds", "presets"]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    csv_path, md_path, json_path = out / f"{target.name}.csv", out / f"{target.name}.md", out / f"{target.name}.json"
    atomic_write(csv_path, buffer.getvalue())

    digits = 3 if target.kind == "rewards" else 1
    lines = [f"# {target.title}", ""]
    if target.note:
        lines += [target.note.strip(), ""]
    lines += [
        f"Mean ± std (ddof=1) over {len(budget.seeds)} seeds {list(budget.seeds)}; "
        f"{budget.eval_presets} evaluation presets; preset `{plan.preset}`: {budget.total_steps} training steps"
        + (f", {budget.bases_steps} for C/D bases" if budget.bases_steps else "")
        + ".",
        "",
    ]
    names = ["config", *(h for _, h in headers)] + ["oracle successes"] * has_oracle
    paper_values = max((len(row.paper) for row in target.rows), default=0)  # the row type's count (checked)
    names += [f"paper ({', '.join(h for _, h in headers[:paper_values])})"] * has_paper
    lines += ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    for r in rows:
        cells = [r["row"], *(f"{r[k + '_mean']:.{digits}f} ± {r[k + '_std']:.{digits}f}" for k, _ in headers)]
        if has_oracle:
            cells.append(str(r.get("oracle_successes", "")))
        if has_paper:
            cells.append(r.get("paper", ""))
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Generated by `{provenance['command']}` at git commit `{provenance['git_commit']}` "
        f"({provenance['finished']}); per-seed values in `{json_path.name}`, job folders in `jobs/`.",
        "",
    ]
    atomic_write(md_path, "\n".join(lines))
    atomic_write(json_path, json.dumps({"target": target.name, "preset": plan.preset, "rows": rows}, indent=2))
    return [md_path, csv_path, json_path]


def write_outputs(
    plan: Plan, jobs: dict[str, Job], jobs_root: Path, out: Path, provenance: dict[str, Any]
) -> tuple[list[dict[str, Any]], list[Path]]:
    """The target's table (or figure, for curves): its rows as written to the CSV, and the files written."""
    if plan.target.kind == "curves":
        runs = {
            row.name: [
                jobs_root / jobs[plan.cells[(row.name, seed, "policy")]].folder / "run" for seed in plan.budget.seeds
            ]
            for row in plan.target.rows
        }
        return figures.write_figure(plan.target.name, plan.target.title, runs, out)
    rows = table_rows(plan, jobs, jobs_root)
    return rows, write_table(plan, rows, out, provenance)
