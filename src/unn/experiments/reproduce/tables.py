"""A target's outputs, written from its jobs' results only: tables (Markdown, CSV, JSON) and figures.

``<target>.md`` and ``<target>.csv`` hold mean ± std over seeds (ddof=1) and the mean's 95 %
confidence interval (Student's t), ``<target>.json`` the per-seed values; a curves target is drawn
by `unn.experiments.figures` (``<target>.png`` and the plotted numbers as ``<target>.csv``). An
adapt target's table has one line per changed robot and recovery, its steps to 95 % of the successes
before the change, and its recovery curves are drawn as ``<target>_recovery.png`` (and ``.csv``).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from unn.evaluation import compare
from unn.experiments import adapt, figures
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
            entry.update(_over_seeds(key, samples))
        if row.name in plan.oracle:
            oracle = load_eval(jobs_root, jobs[plan.oracle[row.name]])
            entry["oracle_successes"] = int(oracle.success.sum())
        if row.paper:
            entry["paper"] = " / ".join(f"{v:g}" for v in row.paper)
        rows.append(entry)
    return rows


T_975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)
"""Student's t, 0.975 quantile, for 1 .. 10 degrees of freedom (seeds - 1)."""


def t_975(df: int) -> float:
    """Student's t 0.975 quantile for ``df`` >= 1 degrees of freedom: tabulated to 10, then the
    Cornish-Fisher expansion about the normal's 1.96 to its third term (within 2e-4 from 11 on)."""
    if df < 1:
        raise ValueError(f"a t quantile needs at least 1 degree of freedom, got {df}")
    if df <= len(T_975):
        return T_975[df - 1]
    z = 1.959964
    return (
        z
        + (z**3 + z) / (4 * df)
        + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
        + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * df**3)
    )


STATISTICS = ("mean", "std", "ci_low", "ci_high")
"""What `_over_seeds` gives per key, beside the per-seed values (the tables' CSV columns)."""


def _over_seeds(key: str, values: list[float]) -> dict[str, Any]:
    """``<key>_mean``, ``<key>_std`` (ddof=1; 0 for one value, None for none), the mean's 95 % interval
    ``<key>_ci_low`` .. ``<key>_ci_high`` (Student's t; None below two values) and ``<key>_per_seed``."""
    mean = float(np.mean(values)) if values else None
    std = (float(np.std(values, ddof=1)) if len(values) > 1 else 0.0) if values else None
    low = high = None
    if mean is not None and std is not None and len(values) > 1:
        half = t_975(len(values) - 1) * std / np.sqrt(len(values))
        low, high = mean - half, mean + half
    return {
        f"{key}_mean": mean,
        f"{key}_std": std,
        f"{key}_ci_low": low,
        f"{key}_ci_high": high,
        f"{key}_per_seed": values,
    }


def _cell(entry: dict[str, Any], key: str, digits: int = 0, grouped: bool = False) -> str:
    """``mean ± std [low .. high]`` of `_over_seeds` (the interval where there is one; "-" without values);
    ``grouped``: thousands separated by commas."""
    mean, std, low, high = (entry.get(f"{key}_{s}") for s in STATISTICS)
    if mean is None:
        return "-"
    number = f"{{:{',' if grouped else ''}.{digits}f}}".format
    text = f"{number(mean)} ± {number(std)}"
    return text if low is None else f"{text} [{number(low)} .. {number(high)}]"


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
    keys = ["row", *(f"{k}_{s}" for k, _ in headers for s in STATISTICS)]
    keys += ["oracle_successes"] * has_oracle + ["paper"] * has_paper + ["seeds", "presets"]
    csv_path, md_path, json_path = out / f"{target.name}.csv", out / f"{target.name}.md", out / f"{target.name}.json"
    _write_csv(csv_path, keys, rows)

    digits = 3 if target.kind == "rewards" else 1
    lines = _heading(target)
    lines += [
        f"Mean ± std (ddof=1) [95 % interval of the mean, Student's t] over {len(budget.seeds)} seeds "
        f"{list(budget.seeds)}; "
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
        cells = [r["row"], *(_cell(r, k, digits) for k, _ in headers)]
        if has_oracle:
            cells.append(str(r.get("oracle_successes", "")))
        if has_paper:
            cells.append(r.get("paper", ""))
        lines.append("| " + " | ".join(cells) + " |")
    lines += _footer(provenance, f"per-seed values in `{json_path.name}`")
    atomic_write(md_path, "\n".join(lines))
    atomic_write(json_path, json.dumps({"target": target.name, "preset": plan.preset, "rows": rows}, indent=2))
    return [md_path, csv_path, json_path]


def _write_csv(path: Path, keys: list[str], rows: list[dict[str, Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(path, buffer.getvalue())


def _heading(target: Target) -> list[str]:
    """The first lines of a table: its title, and its note (the honest reading of the numbers)."""
    return [f"# {target.title}", ""] + ([target.note.strip(), ""] if target.note else [])


def _footer(provenance: dict[str, Any], where: str) -> list[str]:
    """The last lines of a table: the command and commit that wrote it, and ``where`` the rest is."""
    return [
        "",
        f"Generated by `{provenance['command']}` at git commit `{provenance['git_commit']}` "
        f"({provenance['finished']}); {where}, job folders in `jobs/`.",
        "",
    ]


def write_outputs(
    plan: Plan, jobs: dict[str, Job], jobs_root: Path, out: Path, provenance: dict[str, Any]
) -> tuple[list[dict[str, Any]], list[Path]]:
    """The target's table (or figure, for curves): its rows as written to the CSV, and the files written."""
    if plan.target.kind == "adapt":
        rows, goals, panels = adapt_rows(plan, jobs, jobs_root)
        files = write_adapt_table(plan, rows, goals, out, provenance)
        figure = f"{plan.target.name}_recovery"
        return rows, files + figures.write_recovery_figure(figure, plan.target.title, panels, out)[1]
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


# ---------------------------------------------------------------------- adapt targets
GOAL_SHARE = 0.1
"""Issue 13's goal: base-only recovery (a or b) within this share of the env steps that (d), the baseline
from scratch, needs to reach the same 95 %."""
ADAPT_KEYS = ("successes", "steps_to_target", "robot_seconds_to_target", "wall_seconds_to_target")


def adapt_rows(
    plan: Plan, jobs: dict[str, Job], jobs_root: Path
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[figures.RecoveryPanel]]:
    """Per changed robot and recovery, its successes and costs to 95 % over seeds (means over the seeds that
    reached it, and how many did); per changed robot, the goal of issue 13 item 4 and the oracle's
    successes on it; and the recovery figure's panels."""
    rows: list[dict[str, Any]] = []
    goals: list[dict[str, Any]] = []
    panels: list[figures.RecoveryPanel] = []
    for row in plan.target.rows:
        seeds: list[dict[str, Any]] = []  # per seed: its target and its rows by key (JSON values)
        for seed in plan.budget.seeds:
            deployed = jobs[plan.cells[(row.name, seed, "deployed")]]
            entries = json.loads((jobs_root / deployed.folder / "result.json").read_text())["rows"]
            target = adapt.target_of(entries[0]["successes"])
            for key in adapt.TRAINED:
                run = jobs_root / jobs[plan.cells[(row.name, seed, key)]].folder / "run"
                entries.append(adapt.recovery_row(key, run, target))
            seeds.append({"seed": seed, "target": target, "rows": {e["key"]: e for e in entries}})
        for key, method in adapt.METHODS.items():
            per_seed = [s["rows"][key] for s in seeds]
            entry: dict[str, Any] = {"row": row.name, "method": method, "key": key}
            for name in ADAPT_KEYS:
                values = [r[name] for r in per_seed if r[name] is not None]
                entry.update(_over_seeds(name, values))
            entry.update(
                reached=sum(r["steps_to_target"] is not None for r in per_seed),
                seeds=len(per_seed),
                env_steps=max(r["env_steps"] for r in per_seed),
                presets=plan.budget.eval_presets,
            )
            rows.append(entry)
        oracle = {
            key: int(load_eval(jobs_root, jobs[found[row.name]]).success.sum()) if row.name in found else None
            for key, found in (("oracle_successes", plan.oracle), ("told_oracle_successes", plan.told_oracle))
        }
        goals.append({"row": row.name, **oracle, **_goal(seeds), "per_seed": seeds})
        panels.append(_panel(row.name, seeds))
    return rows, goals, panels


def _goal(seeds: list[dict[str, Any]]) -> dict[str, int]:
    """Seeds where (d) reached 95 % (``goal_seeds``), and among them those where (a) or (b) reached it
    within `GOAL_SHARE` of (d)'s env steps (``goal_met``)."""
    met = counted = 0
    for seed in seeds:
        baseline = seed["rows"]["baseline"]["steps_to_target"]
        if baseline is None:
            continue
        counted += 1
        own = [seed["rows"][k]["steps_to_target"] for k in ("S", "C")]
        met += any(steps is not None and steps <= GOAL_SHARE * baseline for steps in own)
    return {"goal_seeds": counted, "goal_met": met}


def _panel(name: str, seeds: list[dict[str, Any]]) -> figures.RecoveryPanel:
    """One changed robot's recovery curves, every seed's, with the seeds' mean before / after / target lines."""
    targets = [s["target"] for s in seeds if s["target"] is not None]
    levels = {key: float(np.mean([s["rows"][key]["successes"] for s in seeds])) for key in ("before", "after")}
    curves = {
        adapt.METHODS[key]: [[(p["step"], p["successes"]) for p in s["rows"][key]["curve"]] for s in seeds]
        for key in ("S", *adapt.TRAINED)
    }
    return figures.RecoveryPanel(name, float(np.mean(targets)) if targets else None, levels, curves)


def write_adapt_table(
    plan: Plan, rows: list[dict[str, Any]], goals: list[dict[str, Any]], out: Path, provenance: dict[str, Any]
) -> list[Path]:
    """``<target>.md`` (the recoveries and the goal), ``<target>.csv`` (the recoveries) and ``<target>.json``
    (everything per seed, curves included)."""
    target, budget = plan.target, plan.budget
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path, json_path = out / f"{target.name}.csv", out / f"{target.name}.md", out / f"{target.name}.json"
    keys = ["row", "method", *(f"{k}_{s}" for k in ADAPT_KEYS for s in STATISTICS)]
    keys += ["reached", "seeds", "env_steps", "presets"]
    _write_csv(csv_path, keys, rows)

    share = f"{adapt.TARGET * 100:g} %"
    lines = _heading(target)
    lines += [
        f"{len(budget.seeds)} seeds {list(budget.seeds)}, {budget.eval_presets} presets, preset `{plan.preset}`, "
        f"{budget.evaluations} evaluations per training run. Steps, robot time (steps x {adapt.CONTROL_DT:g} s) and "
        f"wall time (the PPO loop's, evaluations left out) to reach {share} of the successes before the change: "
        "mean ± std (ddof=1) [the mean's 95 % interval] over the seeds that reached it, how many did under "
        "'reached'. Successes and env "
        "steps: at the end of each row's budget ((a): its babbling)"
        + ("; (d) and (e) end at their first evaluation at the target." if budget.stop_at_target else "."),
        "",
        f"| changed robot | row | successes | env steps | steps to {share} | robot time (s) | wall time (s) "
        "| reached |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = [r["row"], r["method"], _cell(r, "successes", 1, True), f"{r['env_steps']:,}"]
        cells += [_cell(r, "steps_to_target", 0, True), _cell(r, "robot_seconds_to_target", 1, True)]
        cells += [_cell(r, "wall_seconds_to_target", 1, True)]
        lines.append("| " + " | ".join([*cells, f"{r['reached']}/{r['seeds']}"]) + " |")
    lines += [
        "",
        f"Goal (issue 13 item 4): (a) or (b) reaches {share} within {GOAL_SHARE * 100:g} % of the env steps (d) needs; "
        "counted over the seeds where (d) reached it. The oracle on the changed robot, not told of the change and "
        f"told of it: where the told one succeeds on {adapt.FEASIBLE:.0%} of the {budget.eval_presets} presets, "
        "the changed task is feasible (the goal applies).",
        "",
        "| changed robot | oracle (not told) | oracle (told) | feasible | goal met / seeds where (d) reached |",
        "|---|---|---|---|---|",
    ]
    for g in goals:
        untold, told = ("-" if g[k] is None else str(g[k]) for k in ("oracle_successes", "told_oracle_successes"))
        feasible = "-" if told == "-" else ("yes" if int(told) >= adapt.FEASIBLE * budget.eval_presets else "no")
        goal = f"{g['goal_met']}/{g['goal_seeds']}" if g["goal_seeds"] else f"n/a: (d) did not reach {share}"
        lines.append(f"| {g['row']} | {untold} | {told} | {feasible} | {goal} |")
    lines += _footer(provenance, f"per-seed values and curves in `{json_path.name}`")
    atomic_write(md_path, "\n".join(lines))
    payload = {"target": target.name, "preset": plan.preset, "rows": rows, "goals": goals}
    atomic_write(json_path, json.dumps(payload, indent=2))
    return [md_path, csv_path, json_path]
