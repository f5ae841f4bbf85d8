"""The reference controllers of a task side by side: its scripted oracle, zero and random actions."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from unn.envs.tasks import CATCHER, TaskSpec
from unn.evaluation import Policy, RandomPolicy, ZeroPolicy, evaluate
from unn.robots.changes import RobotChange


def robot_groups(task: TaskSpec, robots: Sequence[str]) -> list[tuple[str, ...]]:
    """``robots`` cut into the task's robot count per episode (one each for the catcher, pairs for the
    double-catcher); a count that does not divide is a ValueError."""
    n = task.n_robots
    if not robots or len(robots) % n:
        raise ValueError(f"give the {task.name}'s robots in groups of {n}, got {list(robots)}")
    return [tuple(robots[i : i + n]) for i in range(0, len(robots), n)]


def oracle_table(
    robots: Sequence[str] = ("arm3", "arm4", "arm5", "arm6"),
    presets: Sequence[int] | int | None = None,
    num_envs: int = 64,
    change: RobotChange | str | Path | None = None,
    task: TaskSpec = CATCHER,
) -> list[dict]:
    """Success counts of the task's oracle, `ZeroPolicy` and `RandomPolicy` on its presets.

    One row per group of robots (`robot_groups`): ``robot`` (the group's names joined by ``+``),
    ``episodes``, ``oracle``, ``zero``, ``random`` (successes) and ``oracle_mean_return``. ``presets``
    is as in `unn.evaluation.evaluate` (all by default). With a ``change`` (a `RobotChange` or a
    [change] file, applied to every robot) ``oracle`` is on the unchanged robots, zero and random on
    the changed ones, and the row also has ``untold`` and ``told``: the oracle on the changed robots,
    not told of the change and told of it (issue 13's feasibility reference).
    """
    rows = []
    for group in robot_groups(task, robots):
        changes = [change] * len(group) if change is not None else []
        unchanged, changed = task.env_kwargs(group), task.env_kwargs(group, changes)
        runs: list[tuple[str, Policy, dict[str, Any]]] = [("oracle", task.make_oracle(group), unchanged)]
        if "change" in changed:
            runs += [("untold", task.make_oracle(group), changed), ("told", task.make_oracle(group, changes), changed)]
        runs += [("zero", ZeroPolicy(), changed), ("random", RandomPolicy(seed=0), changed)]
        results = {name: evaluate(task.env_id, policy, presets, num_envs=num_envs, **kw) for name, policy, kw in runs}
        row: dict[str, Any] = {"robot": "+".join(group), "episodes": int(results["oracle"].presets.size)}
        row.update({name: int(result.success.sum()) for name, result in results.items()})
        row["oracle_mean_return"] = float(results["oracle"].returns.mean())
        rows.append(row)
    return rows
