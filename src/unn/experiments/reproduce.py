"""``unn reproduce TARGET``: the paper's tables and figures as a graph of hashed, resumable jobs.

A target (``table1`` ... ``table4``, ``fig5``, ``fig6``, ``fig8``, or ``all``) is defined by a
TOML file in ``experiments/`` (or any TOML file given by path): its rows, and per preset
(``quick``, ``full``) its budgets, seeds and number of evaluation presets. Nothing about an
experiment is a code constant.

A target is planned into independent jobs:

* ``train``: one `unn.experiments.train.train` run (a notice, a baseline, or C/D bases under the
  frozen notice of another train job);
* ``evaluate``: a finished run's policy on presets 0 .. N-1, per-preset outcomes saved;
* ``transfer``: a notice zero-shot through new A or B bases on other robot(s), evaluated;
* ``oracle``: the scripted catcher oracle on the same presets.

Each job is identified by the hash of its fully resolved config (`Job.hash`); a job that depends
on another one names it by that hash, so changing a notice's budget changes the hash of every
transfer built on it. A job runs in ``<out>/jobs/<kind>-<hash>/`` and ends by writing
``result.json`` atomically; a job whose ``result.json`` exists for its hash is skipped, and an
interrupted training run resumes from its last checkpoint. Jobs run in dependency order, in a
local process pool (``workers``) or as Ray tasks on a cluster (``ray_address``).

Every table and figure is written from the job results only, with a provenance file naming the
exact command and git commit: nothing is edited by hand. Output, in ``--out`` (default
``results/<preset>/``): ``<target>.md`` and ``<target>.csv`` (mean ± std over seeds, ddof=1),
``<target>.json`` (per-seed values), ``<fig>.png`` and ``<fig>.csv`` (the curves plotted),
``provenance.json`` and ``jobs/``. Targets run into the same ``--out`` share their common jobs
(fig5's runs are table1's, fig8's are table4's, table2 reuses table1's baselines).

The TOML schema (validated on load; an unknown field or a bad value is a ValueError naming the
file and the field)::

    target = "table1"            # the name of the outputs
    kind = "versus"              # versus | transfer | rewards | curves
    task = "catcher"             # catcher | double-catcher
    title = "..."                # heading of the table or figure
    note = "..."                 # printed above the table (the honest reading of the numbers)
    bases = "A"                  # versus only: the notice's base type (A or B)
    columns = ["baseline", "notice"]       # names of the two compared policies (versus, transfer)
    notice_robots = ["arm3", "arm3"]       # rewards/curves: the notice the rows run (default: own)
    notice_bases = ["A", "A"]
    native_seed_offset = 0       # transfer only: seed offset of the native R_j^A run

    [presets.quick]              # and [presets.full]
    seeds = [0, 1, 2]            # training seeds
    total_steps = 20480          # notices and baselines
    bases_steps = 8192           # C/D bases under a frozen notice (default total_steps)
    num_envs = 32                # training and evaluation batch
    eval_presets = 200           # tables: evaluate on presets 0 .. N-1
    estimated_runtime = "..."    # documentation only
    ppo = { num_steps = 64 }     # the [ppo], [network] and [bases] tables of a train config
    network = { hidden = [64, 64] }  #   (unn train --config; see unn train --help), checked alike;
    bases = { fit_steps = 4000 }     #   bases.types comes from the rows
    hyperparameters = { notice = "tuned/notice.toml", baseline = "tuned/baseline.toml" }
                                 # optional, per role: a train config file (unn tune's tuned.toml,
                                 #   path relative to this file) whose [ppo], [network] and [bases]
                                 #   that role's runs use instead (C/D bases runs: the preset's)

    [[rows]]                     # versus: name, robot
    name = "3 joints"            # transfer: name, source, target, bases (source notice with A bases)
    robot = "arm3"               # rewards, curves: name, robots, bases ("baseline" or a list),
                                 #   optional notice_robots, notice_bases
    paper = [521, 441, 362, 676] # optional: the paper's row (4 counts, or max and mean reward),
                                 #   printed beside ours; no job depends on it

A policy ``(robots, bases)`` under a notice ``(notice_robots, notice_bases)`` is the notice's
own run when both match, a zero-shot transfer (``transfer`` job) when its bases are all A/B, and
C/D bases trained under the frozen notice otherwise (``bases`` may mix, e.g. ["A", "C"]).

Runtimes on the 2-core reference machine (shared, load average 3-5), ``--workers 2``. Quick
(measured): ``all`` 15 min; table1 2 min, table2 7 min (fitting B bases dominates), table3 4
min, table4 5 min, each figure about 1 min. The quick budgets are smoke tests of the pipeline,
far too short to learn the task (expect zero successes). Full (estimated from ~7k env-steps/s
per catcher worker, ~2.3k per double-catcher worker, ~2 min per 2000-preset evaluation):
table1 2 h, table2 2 h (1 h after table1), table3 1.5 h, table4 3 h, fig5 45 min (nothing after
table1), fig6 45 min (25 min after table1), fig8 2 h (nothing after table4); ``all`` about 7 h.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import platform
import shlex
import subprocess
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, fields, replace
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from unn.algorithm.ppo import PPOConfig
from unn.bases.files import BasesConfig, check_base_type
from unn.config import from_table, read_toml
from unn.envs.tasks import get_task
from unn.evaluation import EvalResult, compare
from unn.experiments.train import EnvConfig, TrainConfig
from unn.files import FolderBusy, atomic_write, folder_lock
from unn.policy.networks import NetworkConfig
from unn.robots.spec import resolve_arm

TARGETS = ("table1", "table2", "table3", "table4", "fig5", "fig6", "fig8")
"""The paper's tables and figures, in the order ``all`` runs them."""
KINDS = ("versus", "transfer", "rewards", "curves")
PRESETS = ("quick", "full")
JOB_FORMAT = "unn-job/1"
"""Part of every job hash: bump it when a job's meaning changes, so old results are not reused."""
JOB_KINDS = ("train", "evaluate", "transfer", "oracle")
REPO_ROOT = Path(__file__).resolve().parents[3]


# ---------------------------------------------------------------------- experiment definitions
@dataclass(frozen=True)
class Budget:
    """One preset of a target: how much compute and how many seeds."""

    seeds: tuple[int, ...]
    """Independent training seeds; tables report mean ± std over them."""
    total_steps: int
    """Training budget (env steps) of notices and baselines."""
    eval_presets: int = 0
    """Evaluate every policy on presets 0 .. N-1 (tables; figures need no evaluation)."""
    bases_steps: int | None = None
    """Training budget of C/D bases under a frozen notice (default total_steps)."""
    num_envs: int = 64
    """Envs stepped together, in training and evaluation."""
    estimated_runtime: str = ""
    """Documentation only: the measured or estimated wall time on the reference machine."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO hyperparameters: the ``[ppo]`` table of a train config (``unn train --config``)."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Network sizes: the ``[network]`` table of a train config."""
    bases: BasesConfig = field(default_factory=BasesConfig)
    """Bases' fitting budgets: the ``[bases]`` table of a train config, without ``types`` (the rows give them)."""
    hyperparameters: dict[str, str] = field(default_factory=dict)
    """Per role (``notice``, ``baseline``), a train config file (such as ``unn tune``'s tuned.toml), relative
    to the experiment file, whose [ppo], [network] and [bases] tables that role's runs use instead of the
    preset's; the target gives everything else (budget, seeds, robots)."""
    tuned: dict[str, TrainConfig] = field(default_factory=dict, compare=False, repr=False)
    """Those files, read and checked."""

    def sections(self, role: str) -> dict[str, Any]:
        """The [ppo], [network] and [bases] of a role's training runs."""
        source = self.tuned.get(role, self)
        return {name: getattr(source, name) for name in SECTIONS}


@dataclass(frozen=True)
class PolicySpec:
    """Which policy a table cell is about, in the paper's notation R_j^X.

    ``bases=None`` is the baseline R_j. Otherwise the notice is the one trained on
    ``notice_robots`` through ``notice_bases`` (A/B); the policy runs it on ``robots`` through
    ``bases``: the notice run itself when both match, a zero-shot transfer when the bases are A/B,
    otherwise C/D bases trained under the frozen notice.
    """

    robots: tuple[str, ...]
    bases: tuple[str, ...] | None
    notice_robots: tuple[str, ...] = ()
    notice_bases: tuple[str, ...] = ()
    seed_offset: int = 0
    """Added to the row's seed (an independent training session of the same agent)."""

    @property
    def role(self) -> str:
        if self.bases is None:
            return "baseline"
        if (self.robots, self.bases) == (self.notice_robots, self.notice_bases):
            return "notice"
        if set(self.bases) <= {"A", "B"}:
            return "transfer"
        return "bases"


@dataclass(frozen=True)
class Row:
    name: str
    policies: dict[str, PolicySpec]
    """Named policies of the row: first/second of a comparison, or one policy/curve."""
    oracle: tuple[str, ...] | None = None
    """Robots to evaluate the scripted oracle on beside the row (catcher comparisons)."""
    paper: tuple[float, ...] = ()
    """The paper's numbers for this row (one run), printed beside ours; not part of any job."""


@dataclass(frozen=True)
class Target:
    """One experiment definition, read from a TOML file."""

    name: str
    kind: str
    task: str
    title: str
    note: str
    columns: tuple[str, str]
    """Names of the two compared policies (comparisons) in the paper's column headers."""
    rows: tuple[Row, ...]
    presets: dict[str, Budget]
    path: Path


_TOP_FIELDS = {
    "target": str,
    "kind": str,
    "task": str,
    "title": str,
    "note": str,
    "bases": str,
    "notice_robots": list,
    "notice_bases": list,
    "native_seed_offset": int,
    "columns": list,
    "presets": dict,
    "rows": list,
}
_ROW_FIELDS = {
    "versus": {"name": str, "robot": str, "paper": list},
    "transfer": {"name": str, "source": str, "target": str, "bases": str, "paper": list},
    "rewards": {"name": str, "robots": list, "bases": (str, list), "paper": list},
    "curves": {"name": str, "robots": list, "bases": (str, list), "notice_robots": list, "notice_bases": list},
}
_REQUIRED_ROW = {
    "versus": ("name", "robot"),
    "transfer": ("name", "source", "target", "bases"),
    "rewards": ("name", "robots", "bases"),
    "curves": ("name", "robots", "bases"),
}
_DEFAULT_COLUMNS = {"versus": ("baseline", "notice"), "transfer": ("R_j^A", "UNN")}


def experiments_dir() -> Path:
    """The folder of target TOML files: ``./experiments`` if present, else the source checkout's."""
    local = Path("experiments")
    return local if (local / "table1.toml").is_file() else REPO_ROOT / "experiments"


def target_path(target: str | Path, directory: str | Path | None = None) -> Path:
    """The TOML file of a target name, or ``target`` itself when it is a path to a .toml file."""
    if str(target).endswith(".toml"):
        path = Path(target)
        if not path.is_file():
            raise ValueError(f"no experiment file {path}")
        return path
    if target not in TARGETS:
        raise ValueError(f"unknown target {target!r}; targets are {[*TARGETS, 'all']} or a path to a .toml file")
    path = Path(directory or experiments_dir()) / f"{target}.toml"
    if not path.is_file():
        raise ValueError(f"target {target!r} has no definition file {path}")
    return path


def load_target(target: str | Path, directory: str | Path | None = None) -> Target:
    """Read and validate one target's TOML file (by name or path); errors name the file and field."""
    path = target_path(target, directory)
    return parse_target(read_toml(path, "experiment"), path)


def parse_target(data: dict[str, Any], path: Path) -> Target:
    where = str(path)
    _check_fields(data, _TOP_FIELDS, where)
    for key in ("target", "kind", "task", "presets", "rows"):
        if key not in data:
            raise ValueError(f"{where}: missing field {key!r}")
    name, kind, task = data["target"], data["kind"], data["task"]
    if kind not in KINDS:
        raise ValueError(f"{where}: unknown kind {kind!r}; kinds are {list(KINDS)}")
    try:
        n_robots = get_task(task).n_robots
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    presets = {
        key: _parse_budget(value, f"{where} [presets.{key}]", kind, path.parent)
        for key, value in data["presets"].items()
    }
    if not presets:
        raise ValueError(f"{where}: [presets] defines no preset")
    notice = (
        _robots(data.get("notice_robots", []), f"{where} notice_robots", n_robots, allow_empty=True),
        _bases(data.get("notice_bases", []), f"{where} notice_bases", n_robots, allow_empty=True),
    )
    if bool(notice[0]) != bool(notice[1]):
        raise ValueError(f"{where}: give both notice_robots and notice_bases, or neither")
    if notice[1] and not set(notice[1]) <= {"A", "B"}:
        raise ValueError(f"{where}: notice_bases: a notice is trained through A or B bases, got {list(notice[1])}")
    if not isinstance(data["rows"], list) or not data["rows"]:
        raise ValueError(f"{where}: rows must be a non-empty array of tables ([[rows]])")
    rows = tuple(_parse_row(kind, task, data, r, notice, f"{where} rows[{i}]") for i, r in enumerate(data["rows"]))
    names = [row.name for row in rows]
    if len(set(names)) != len(names):
        raise ValueError(f"{where}: row names must be unique, got {names}")
    columns = tuple(data.get("columns", _DEFAULT_COLUMNS.get(kind, ("first", "second"))))
    if len(columns) != 2:
        raise ValueError(f"{where}: columns must name the two compared policies, got {list(columns)}")
    return Target(
        name=name,
        kind=kind,
        task=task,
        title=data.get("title", name),
        note=data.get("note", ""),
        columns=columns,
        rows=rows,
        presets=presets,
        path=path,
    )


def _check_fields(data: Any, spec: dict[str, Any], where: str) -> None:
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a table, got {data!r}")
    unknown = sorted(set(data) - set(spec))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; known fields are {sorted(spec)}")
    for key, value in data.items():
        if isinstance(value, bool) and spec[key] is not bool or not isinstance(value, spec[key]):
            raise ValueError(f"{where}: field {key!r} has the wrong type ({type(value).__name__}): {value!r}")


SECTIONS = {"ppo": PPOConfig, "network": NetworkConfig, "bases": BasesConfig}
"""The train-config tables a preset may hold (``[presets.full.ppo]`` ...), in the schema of ``unn train --config``."""


def _parse_budget(data: Any, where: str, kind: str, folder: Path) -> Budget:
    types = {"seeds": list, "total_steps": int, "eval_presets": int, "bases_steps": int, "num_envs": int}
    types |= {"estimated_runtime": str, "hyperparameters": dict, **dict.fromkeys(SECTIONS, dict)}
    _check_fields(data, types, where)
    for key in ("seeds", "total_steps") + (("eval_presets",) if kind != "curves" else ()):
        if key not in data:
            raise ValueError(f"{where}: missing field {key!r}")
    seeds = tuple(data["seeds"])
    if (
        not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
        or len(set(seeds)) < len(seeds)
    ):
        raise ValueError(f"{where}: seeds must be distinct integers, got {list(seeds)}")
    for key in ("total_steps", "eval_presets", "bases_steps", "num_envs"):
        if key in data and data[key] < 1:
            raise ValueError(f"{where}: {key} must be at least 1, got {data[key]}")
    if "types" in data.get("bases", {}):
        raise ValueError(f"{where}: bases.types: the rows give each policy's base types")
    # The sections of a train config, read and checked by the same code as `unn train --config`.
    sections = {name: from_table(cls, data.get(name, {}), where, name) for name, cls in SECTIONS.items()}
    tuned = _tuned_configs(data.get("hyperparameters", {}), data.get("num_envs", 64), where, folder)
    return Budget(**{**data, "seeds": seeds, **sections, "tuned": tuned})


def _tuned_configs(files: dict[str, Any], num_envs: int, where: str, folder: Path) -> dict[str, TrainConfig]:
    _check_fields(files, {"notice": str, "baseline": str}, f"{where} hyperparameters")
    tuned = {}
    for role, name in files.items():
        path = folder / name
        config = TrainConfig.from_dict(read_toml(path, f"{where} hyperparameters.{role}"), str(path))
        if config.agent != role:
            raise ValueError(f"{where} hyperparameters.{role}: {path} is a config of agent {config.agent!r}")
        if config.env.num_envs != num_envs:  # the minibatch size, tuned, is a share of num_envs * num_steps
            raise ValueError(
                f"{where} hyperparameters.{role}: {path} was made for env.num_envs = {config.env.num_envs}, "
                f"the preset runs {num_envs}"
            )
        tuned[role] = config
    return tuned


def _robots(value: Any, where: str, n: int, allow_empty: bool = False) -> tuple[str, ...]:
    robots = (value,) if isinstance(value, str) else tuple(value)
    if allow_empty and not robots:
        return ()
    if len(robots) != n:
        raise ValueError(f"{where}: this task takes {n} robot(s), got {list(robots)}")
    for robot in robots:
        try:
            resolve_arm(robot)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{where}: {e}") from None
    return robots


def _bases(value: Any, where: str, n: int, allow_empty: bool = False) -> tuple[str, ...]:
    bases = (value,) if isinstance(value, str) else tuple(value)
    if allow_empty and not bases:
        return ()
    if len(bases) == 1 and n > 1:
        bases = bases * n
    if len(bases) != n:
        raise ValueError(f"{where}: give one base type per robot ({n}), got {list(bases)}")
    for kind in bases:
        try:
            check_base_type(kind)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
    return bases


def _parse_row(kind: str, task: str, top: dict[str, Any], data: Any, notice: tuple[tuple, tuple], where: str) -> Row:
    _check_fields(data, _ROW_FIELDS[kind], where)
    for key in _REQUIRED_ROW[kind]:
        if key not in data:
            raise ValueError(f"{where}: missing field {key!r}")
    spec = get_task(task)
    n = spec.n_robots
    name = data["name"]
    paper = _paper(data.get("paper", []), kind, f"{where} paper")
    if kind == "versus":
        if "bases" not in top:
            raise ValueError(f"{top.get('target')}: a versus target needs the notice's base type: bases = 'A' or 'B'")
        robots = _robots(data["robot"], f"{where} robot", n)
        bases = _bases(top["bases"], f"{where} bases", n)
        if not set(bases) <= {"A", "B"}:
            raise ValueError(f"{where}: bases: the notice is trained through A or B bases, got {list(bases)}")
        return Row(
            name,
            {"first": PolicySpec(robots, None), "second": PolicySpec(robots, bases, robots, bases)},
            oracle=robots if spec.has_oracle else None,
            paper=paper,
        )
    if kind == "transfer":
        source, target = _robots(data["source"], f"{where} source", n), _robots(data["target"], f"{where} target", n)
        bases = _bases(data["bases"], f"{where} bases", n)
        native_a = ("A",) * n
        offset = top.get("native_seed_offset", 0)
        return Row(
            name,
            {
                "first": PolicySpec(target, native_a, target, native_a, seed_offset=offset),
                "second": PolicySpec(target, bases, source, native_a),
            },
            paper=paper,
        )
    robots = _robots(data["robots"], f"{where} robots", n)
    baseline = data["bases"] == "baseline"
    bases = None if baseline else _bases(data["bases"], f"{where} bases", n)
    own = (
        _robots(data.get("notice_robots", []), f"{where} notice_robots", n, allow_empty=True),
        _bases(data.get("notice_bases", []), f"{where} notice_bases", n, allow_empty=True),
    )
    notice_robots, notice_bases = own if own[0] else notice
    if bases is not None and not notice_robots:
        if not set(bases) <= {"A", "B"}:
            raise ValueError(f"{where}: C/D bases are trained under a notice: give notice_robots and notice_bases")
        notice_robots, notice_bases = robots, bases
    spec = PolicySpec(robots, bases, notice_robots, notice_bases) if bases else PolicySpec(robots, None)
    if kind == "curves" and spec.role == "transfer":
        raise ValueError(f"{where}: a zero-shot transfer has no training curve; curves are of trained runs")
    return Row(name, {"policy": spec}, paper=paper)


PAPER_VALUES = {"versus": 4, "transfer": 4, "rewards": 2}
"""How many of the paper's numbers a row gives: the four comparison counts, or max and mean reward."""


def _paper(value: list, kind: str, where: str) -> tuple[float, ...]:
    if not value:
        return ()
    wanted = PAPER_VALUES[kind]
    if len(value) != wanted or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        raise ValueError(f"{where}: expected {wanted} numbers (the paper's row), got {value!r}")
    return tuple(float(v) for v in value)


# ---------------------------------------------------------------------- jobs
@dataclass(frozen=True)
class Job:
    """One independent unit of work; ``spec`` is its fully resolved config (JSON values only)."""

    kind: str
    spec: dict[str, Any]
    label: str = ""
    deps: tuple[str, ...] = ()
    """Hashes of the jobs whose output this one reads; they are also inside ``spec``."""

    @property
    def hash(self) -> str:
        return config_hash({"format": JOB_FORMAT, "kind": self.kind, "spec": self.spec})

    @property
    def folder(self) -> str:
        return f"{self.kind}-{self.hash}"


def config_hash(config: Any) -> str:
    """A stable hash of a JSON-able config: key order does not matter, every value does."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class Planner:
    """Turns targets' rows into a deduplicated graph of jobs, for one preset."""

    def __init__(self) -> None:
        self.jobs: dict[str, Job] = {}

    def add(self, job: Job) -> str:
        self.jobs.setdefault(job.hash, job)
        return job.hash

    def train_job(self, target: Target, budget: Budget, spec: PolicySpec, seed: int) -> str:
        """The training run behind ``spec`` (the notice's, the baseline's or the C/D bases')."""
        seed = seed + spec.seed_offset

        def config(agent: str, robots: tuple[str, ...], types: tuple[str, ...], **kwargs: Any) -> TrainConfig:
            sections = budget.sections(agent)
            return TrainConfig(
                agent=agent,
                seed=seed,
                eval_presets=0,
                env=EnvConfig(target.task, robots, budget.num_envs),
                **{**sections, "bases": replace(sections["bases"], types=types)},
                **kwargs,
            )

        if spec.role == "baseline":
            baseline = config("baseline", spec.robots, budget.bases.types, total_steps=budget.total_steps)
            return self._train(baseline, None, f"baseline {_short(spec.robots)} s{seed}")
        notice_config = config("notice", spec.notice_robots, spec.notice_bases, total_steps=budget.total_steps)
        notice = self._train(notice_config, None, f"notice {_short(spec.notice_robots, spec.notice_bases)} s{seed}")
        if spec.role == "notice":
            return notice
        if spec.role == "transfer":
            raise ValueError(f"a zero-shot transfer ({_name(spec)}) has no training run")
        steps = budget.bases_steps or budget.total_steps
        bases = config("bases", spec.robots, spec.bases, notice_path=f"job:{notice}", total_steps=steps)
        return self._train(bases, notice, f"bases {_name(spec)} s{seed}")

    def _train(self, config: TrainConfig, notice: str | None, label: str) -> str:
        return self.add(Job("train", {"config": config.to_dict()}, label, (notice,) if notice else ()))

    def eval_job(self, target: Target, budget: Budget, spec: PolicySpec, seed: int) -> str:
        """The evaluation of ``spec`` on the budget's presets: of a trained run, or a zero-shot transfer."""
        presets = {"presets": budget.eval_presets, "num_envs": budget.num_envs}
        if spec.role == "transfer":
            notice = self.train_job(
                target,
                budget,
                PolicySpec(spec.notice_robots, spec.notice_bases, spec.notice_robots, spec.notice_bases),
                seed,
            )
            job = Job(
                "transfer",
                {
                    "notice_job": notice,
                    "task": target.task,
                    "robots": list(spec.robots),
                    "bases": list(spec.bases),
                    "seed": seed,
                    **presets,
                },
                f"transfer {_name(spec)} s{seed}",
                (notice,),
            )
            return self.add(job)
        run = self.train_job(target, budget, spec, seed)
        return self.add(Job("evaluate", {"train_job": run, **presets}, f"evaluate {_name(spec)} s{seed}", (run,)))

    def oracle_job(self, target: Target, budget: Budget, robots: tuple[str, ...]) -> str:
        spec = {
            "task": target.task,
            "robots": list(robots),
            "presets": budget.eval_presets,
            "num_envs": budget.num_envs,
        }
        return self.add(Job("oracle", spec, f"oracle {_short(robots)}"))


@dataclass
class Plan:
    """A target's cells: (row, seed, policy name) -> job hash, plus the oracle's per row."""

    target: Target
    budget: Budget
    preset: str
    cells: dict[tuple[str, int, str], str]
    oracle: dict[str, str]


def plan_target(planner: Planner, target: Target, preset: str) -> Plan:
    if preset not in target.presets:
        raise ValueError(f"{target.path}: no preset {preset!r}; presets are {sorted(target.presets)}")
    budget = target.presets[preset]
    if budget.eval_presets > (n := get_task(target.task).n_presets):
        raise ValueError(f"{target.path} [presets.{preset}]: eval_presets {budget.eval_presets} > the task's {n}")
    cells, oracle = {}, {}
    for row in target.rows:
        for seed in budget.seeds:
            for key, spec in row.policies.items():
                make = planner.train_job if target.kind == "curves" else planner.eval_job
                cells[(row.name, seed, key)] = make(target, budget, spec, seed)
        if row.oracle:
            oracle[row.name] = planner.oracle_job(target, budget, row.oracle)
    return Plan(target, budget, preset, cells, oracle)


def _short(robots: Iterable[str], bases: Iterable[str] | None = None) -> str:
    text = ",".join(Path(r).stem for r in robots)
    return f"{text} {'/'.join(bases)}" if bases else text


def _name(spec: PolicySpec) -> str:
    if spec.bases is None:
        return f"baseline {_short(spec.robots)}"
    if spec.role == "notice":
        return f"notice {_short(spec.robots, spec.bases)}"
    return f"notice {_short(spec.notice_robots, spec.notice_bases)} -> {_short(spec.robots, spec.bases)}"


# ---------------------------------------------------------------------- running one job
def run_job(kind: str, spec: dict[str, Any], job_hash: str, jobs_root: str) -> dict[str, Any]:
    """Run one job in ``<jobs_root>/<kind>-<hash>/`` and write its ``result.json`` atomically.

    A pure function of its arguments and the dependency folders it reads, so it runs the same
    in this process, in a process pool worker or as a Ray task (given a shared file system).
    """
    import torch

    torch.set_num_threads(1)  # one core per job: parallelism comes from running jobs side by side
    if kind not in JOB_KINDS:
        raise ValueError(f"unknown job kind {kind!r}; kinds are {list(JOB_KINDS)}")
    root = Path(jobs_root)
    folder = root / f"{kind}-{job_hash}"
    with job_lock(folder):
        done = _finished_result(folder, job_hash)
        if done is not None:  # another reproduction finished it while this one waited to start it
            return done
        atomic_write(folder / "job.json", json.dumps({"hash": job_hash, "kind": kind, "spec": spec}, indent=2))
        start = time.perf_counter()
        output = _run_train(spec, folder, root) if kind == "train" else _run_evaluation(kind, spec, folder, root)
        result = {"hash": job_hash, "kind": kind, "seconds": time.perf_counter() - start, **output}
        atomic_write(folder / "result.json", json.dumps(result, indent=2))
    return result


class JobBusy(FolderBusy):
    """Another process is running this job (in the same jobs folder) right now."""


def job_lock(folder: Path, wait: bool = False) -> contextlib.AbstractContextManager[bool]:
    """Hold an exclusive lock on a job folder while its job runs (`unn.files.folder_lock`; ``wait``:
    until the holder lets go, instead of raising `JobBusy`).

    Two reproductions writing into the same ``--out`` (or a pool worker that outlived a killed
    parent) would otherwise run one job twice into one folder, mixing its checkpoints.
    """

    def busy(holder: str) -> JobBusy:
        return JobBusy(
            f"{folder.name} is being run by another process ({holder}): another `unn reproduce` into the "
            "same --out? Let it finish (or stop it), then rerun; finished jobs are skipped."
        )

    return folder_lock(folder, busy, wait)


def _finished_result(folder: Path, job_hash: str) -> dict[str, Any] | None:
    path = folder / "result.json"
    try:
        result = json.loads(path.read_text()) if path.is_file() else None
    except (json.JSONDecodeError, OSError):
        return None
    return result if isinstance(result, dict) and result.get("hash") == job_hash else None


def _run_train(spec: dict[str, Any], folder: Path, root: Path) -> dict[str, Any]:
    from unn.experiments.train import train

    config = dict(spec["config"])
    if config.get("notice_path", "") and config["notice_path"].startswith("job:"):
        config["notice_path"] = str((root / f"train-{config['notice_path'][4:]}" / "run" / "notice.pt").resolve())
    run_dir = folder / "run"
    resume = run_dir.exists() and any(run_dir.iterdir())  # an interrupted run continues from its checkpoint
    result = train(TrainConfig.from_dict(config), run_dir, resume=resume)
    return {"run_dir": "run", "global_step": result.global_step, "train_seconds": result.seconds}


def _run_evaluation(kind: str, spec: dict[str, Any], folder: Path, root: Path) -> dict[str, Any]:
    from unn.evaluation import evaluate

    if kind == "evaluate":
        from unn.experiments.artifacts import load_policy

        policy, config = load_policy(root / f"train-{spec['train_job']}" / "run")
        env_id, env_kwargs = config.env_id, config.env_kwargs()
    else:
        task = get_task(spec["task"])
        arms = task.arms(spec["robots"])
        env_id, env_kwargs = task.env_id, task.env_kwargs(arms)
        if kind == "transfer":
            from unn.experiments.artifacts import transfer_policy

            notice = root / f"train-{spec['notice_job']}" / "run" / "notice.pt"
            policy = transfer_policy(notice, task.name, arms, spec["bases"], seed=spec["seed"])
        else:
            policy = task.make_oracle(arms)
    result = evaluate(env_id, policy, spec["presets"], num_envs=spec["num_envs"], **env_kwargs)
    buffer = io.BytesIO()
    np.savez(
        buffer,
        presets=result.presets,
        returns=result.returns,
        held=result.held,
        success=result.success,
        steps=result.steps,
    )
    atomic_write(folder / "eval.npz", buffer.getvalue())
    return {"eval": result.summary()}


def load_eval(jobs_root: Path, job: Job) -> EvalResult:
    with np.load(jobs_root / job.folder / "eval.npz") as data:
        return EvalResult(data["presets"], data["returns"], data["held"], data["success"], data["steps"])


# ---------------------------------------------------------------------- running the graph
class JobFailed(RuntimeError):
    """Some jobs raised; the others finished and are kept, so a rerun only retries these."""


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


def is_done(jobs_root: Path, job: Job) -> bool:
    return _finished_result(jobs_root / job.folder, job.hash) is not None


def execute(
    jobs: dict[str, Job],
    jobs_root: Path,
    workers: int = 2,
    ray_address: str | None = None,
    log: Callable[[str], None] = print,
) -> tuple[list[str], list[str]]:
    """Run the jobs not done yet, each after its dependencies; returns (ran, skipped) hashes."""
    jobs_root.mkdir(parents=True, exist_ok=True)
    skipped = [h for h, job in jobs.items() if is_done(jobs_root, job)]
    pending = {h: job for h, job in jobs.items() if h not in skipped}
    done, ran, failed = set(skipped), [], {}
    if skipped:
        log(f"{len(skipped)} job(s) already done, skipped")
    if not pending:
        return ran, skipped
    backend = _RayBackend(ray_address, workers) if ray_address else _LocalBackend(workers)
    total = len(pending)
    try:
        running: dict[Any, str] = {}
        while pending or running:
            for h in [h for h, job in pending.items() if all(d in done for d in job.deps)]:
                job = pending.pop(h)
                running[backend.submit(job, jobs_root)] = h
            for h in [h for h, job in pending.items() if any(d in failed for d in job.deps)]:
                failed[h] = f"a job it depends on failed ({pending.pop(h).label})"
            if not running:
                if pending:  # only possible with a dependency outside the graph
                    raise ValueError(f"jobs with unknown dependencies: {[pending[h].label for h in pending]}")
                break
            for future, error in backend.wait(list(running)):
                h = running.pop(future)
                if error is None:
                    done.add(h)
                    ran.append(h)
                    log(f"[{len(ran)}/{total}] done: {jobs[h].label} ({jobs[h].folder})")
                else:
                    failed[h] = error
                    log(f"failed: {jobs[h].label} ({jobs[h].folder}): {error}")
    finally:
        backend.close()
    if failed:
        lines = "\n".join(f"  {jobs[h].label} ({jobs[h].folder}): {e}" for h, e in failed.items())
        raise JobFailed(f"{len(failed)} job(s) failed; rerun the same command to retry them:\n{lines}")
    return ran, skipped


class _LocalBackend:
    """Jobs in this process (workers=1) or in a pool of fresh ``spawn`` processes."""

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        # spawn, not fork: a forked copy of a process that already ran torch can deadlock.
        self.pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn")) if workers > 1 else None

    def submit(self, job: Job, root: Path) -> Future:
        if self.pool is not None:
            return self.pool.submit(run_job, job.kind, job.spec, job.hash, str(root))
        future: Future = Future()
        try:
            future.set_result(run_job(job.kind, job.spec, job.hash, str(root)))
        except Exception as e:  # noqa: BLE001  (reported with the job's name, like a pool worker's)
            future.set_exception(e)
        return future

    def wait(self, futures: list[Future]) -> list[tuple[Future, str | None]]:
        finished, _ = wait(futures, return_when=FIRST_COMPLETED)
        return [(f, None if f.exception() is None else _describe(f.exception())) for f in finished]

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)


class _RayBackend:
    """The same `run_job` as a Ray remote task (one CPU each) on the cluster at ``address``.

    ``address`` is what `ray.init` takes ("auto" for the cluster this machine belongs to,
    "ray://host:10001" for a remote one), or "local" to start a private instance here with
    ``workers`` CPUs.

    The workers read and write the jobs folder, so on a multi-node cluster ``--out`` must be on
    a file system every node mounts at the same path.
    """

    def __init__(self, address: str, workers: int) -> None:
        self.ray = connect_ray(address, workers)
        self.remote = self.ray.remote(num_cpus=1, max_retries=0)(run_job)

    def submit(self, job: Job, root: Path) -> Any:
        return self.remote.remote(job.kind, job.spec, job.hash, str(root.resolve()))

    def wait(self, refs: list[Any]) -> list[tuple[Any, str | None]]:
        ready, _ = self.ray.wait(refs, num_returns=1)
        out = []
        for ref in ready:
            try:
                self.ray.get(ref)
                out.append((ref, None))
            except Exception as e:  # noqa: BLE001  (a task's error arrives wrapped by Ray)
                out.append((ref, _describe(getattr(e, "cause", None) or e)))
        return out

    def close(self) -> None:
        pass  # the cluster belongs to whoever started it


def connect_ray(address: str, workers: int) -> Any:
    """The ``ray`` module connected to the cluster at ``address`` ("local": a private one with ``workers`` CPUs)."""
    try:
        import ray
    except ImportError:
        raise ValueError(
            "--ray needs the optional Ray dependency: pip install 'unn[ray]' (or pip install 'ray>=2.9')"
        ) from None
    if ray.is_initialized():  # a driver that connected already (e.g. a test) is reused
        pass
    elif address == "local":  # a throwaway single-node instance with `workers` CPUs
        ray.init(num_cpus=workers, include_dashboard=False)
    else:
        ray.init(address=address)
    return ray


def _describe(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}"


# ---------------------------------------------------------------------- the command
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
    from unn.experiments import figures

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; presets are {list(PRESETS)}")
    names = TARGETS if target == "all" else (target,)
    targets = [load_target(name, directory) for name in names]
    out = Path(out or f"results/{preset}")
    planner = Planner()
    plans = [plan_target(planner, t, preset) for t in targets]
    log(f"{', '.join(t.name for t in targets)} ({preset}): {len(planner.jobs)} job(s) -> {out}")
    jobs_root = out / "jobs"
    commit, dirty = git_commit(), git_dirty()  # the code the jobs start with
    ran, skipped = execute(planner.jobs, jobs_root, workers, ray_address, log)
    report = RunReport(out, ran, skipped)
    command = command or shlex.join(["unn", "reproduce", str(target), "--preset", preset, "--out", str(out)])
    provenance = {
        "command": command,
        "git_commit": commit,
        "git_dirty": dirty,
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        "preset": preset,
        "python": platform.python_version(),
        "torch": _version("torch"),
        "unn": _version("unn"),
    }
    end_commit = git_commit()
    if end_commit != commit:
        provenance["git_commit_at_end"] = end_commit  # the checkout moved while the jobs ran
    if git_dirty() and not dirty:
        provenance["git_dirty_at_end"] = True  # code changed while the jobs ran
    for plan in plans:
        if plan.target.kind == "curves":
            rows, files = figures.write_figure(plan, planner.jobs, jobs_root, out)
        else:
            rows = table_rows(plan, planner.jobs, jobs_root)
            files = write_table(plan, rows, out, provenance)
        report.tables[plan.target.name] = rows
        report.files += files
        provenance.setdefault("targets", {})[plan.target.name] = {
            "definition": str(plan.target.path),
            "definition_sha256": hashlib.sha256(plan.target.path.read_bytes()).hexdigest(),
            "budget": _budget_dict(plan.budget),
            "jobs": sorted(with_dependencies([*plan.cells.values(), *plan.oracle.values()], planner.jobs)),
            "files": [str(f.relative_to(out)) for f in files],
        }
    report.files.append(write_provenance(out, provenance))
    log(f"ran {len(ran)} job(s), skipped {len(skipped)}; wrote {', '.join(str(f) for f in report.files)}")
    return report


def with_dependencies(hashes: Iterable[str], jobs: dict[str, Job]) -> set[str]:
    """The jobs and, transitively, every job they depend on."""
    found, stack = set(), list(hashes)
    while stack:
        h = stack.pop()
        if h not in found:
            found.add(h)
            stack += jobs[h].deps
    return found


def _budget_dict(budget: Budget) -> dict[str, Any]:
    data = {f.name: getattr(budget, f.name) for f in fields(budget) if f.name != "tuned"}  # files by name
    return json.loads(json.dumps(data, default=asdict))  # tuples as lists, sections as tables


def git_commit(cwd: Path = REPO_ROOT) -> str:
    """The checkout's commit, or 'unknown' outside a git checkout (or without git)."""
    try:
        done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return done.stdout.strip() if done.returncode == 0 and done.stdout.strip() else "unknown"


CODE_PATHS = ("src", "experiments", "pyproject.toml")
"""What `git_dirty` looks at: the code and the experiment definitions, not results/ (which a
reproduction itself rewrites)."""


def git_dirty(cwd: Path = REPO_ROOT) -> bool | None:
    """Whether the code differs from the commit, new untracked files included (None when unknown)."""
    command = ["git", "--no-optional-locks", "status", "--porcelain", "--untracked-files=all", "--", *CODE_PATHS]
    try:
        done = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return bool(done.stdout.strip()) if done.returncode == 0 else None


def _version(package: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return "unknown"


def write_provenance(out: Path, entry: dict[str, Any]) -> Path:
    """``provenance.json``: one entry per target, the latest command that wrote its files."""
    path = out / "provenance.json"
    data = json.loads(path.read_text()) if path.is_file() else {}
    for name, target in entry.get("targets", {}).items():
        data[name] = {**{k: v for k, v in entry.items() if k != "targets"}, **target}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(data, indent=2, sort_keys=True))
    return path


# ---------------------------------------------------------------------- tables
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
        for key, values in per_seed.items():
            entry[f"{key}_mean"] = float(np.mean(values))
            entry[f"{key}_std"] = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
            entry[f"{key}_per_seed"] = values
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
    names += [f"paper ({', '.join(h for _, h in headers[: PAPER_VALUES[target.kind]])})"] * has_paper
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
