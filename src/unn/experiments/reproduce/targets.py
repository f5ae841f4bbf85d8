"""Experiment definitions: the TOML files of ``experiments/`` and what they mean.

A file's schema is the dataclasses below, read by `unn.config.from_table` like a train config:
an unknown key, a missing one, a wrong type or a bad value is a one-line ValueError naming the
file and the key. The top level is one of `VersusFile`, `TransferFile`, `RewardsFile`,
`CurvesFile` or `AdaptFile`, chosen by its ``kind``; each ``[presets.NAME]`` table is a `Budget`; each
``[[rows]]`` table is the kind's row. ``experiments/table1.toml`` is an example of each part: the
top level (``target``, ``kind``, ``task``, ``bases``, ``title``, ``note``), ``[presets.quick]``
(``seeds``, ``total_steps``, ``num_envs``, ``eval_presets``, and optionally the ``ppo``,
``network`` and ``bases`` tables of a train config) and its rows (``name``, ``robot``, and the
paper's numbers as ``paper``, printed beside ours).

Reading a file gives a `Target`: its rows as the policies they compare, each a `PolicySpec` in
the paper's notation R_j^X. A policy ``(robots, bases)`` under a notice ``(notice_robots,
notice_bases)`` is the notice's own run when both match, a zero-shot transfer when its bases are
all A/B, and C/D bases trained under the frozen notice otherwise (``bases`` may mix, e.g.
["A", "C"]). An adapt row (`AdaptFile`) is a deployed notice and a robot change (`unn adapt`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

from unn.algorithm.ppo import PPOConfig
from unn.bases.files import BasesConfig, check_base_type
from unn.config import from_table
from unn.envs.tasks import TaskSpec, get_task
from unn.experiments.reproduce.provenance import REPO_ROOT
from unn.experiments.train import TrainConfig
from unn.files import read_toml
from unn.nets import NetworkConfig

PAPER_TARGETS = ("table1", "table2", "table3", "table4", "fig5", "fig6", "fig8")
"""The paper's tables and figures, in the order ``all`` runs them."""
TARGETS = (*PAPER_TARGETS, "adapt")
"""Every target with a definition in ``experiments/``: the paper's, and lifelong adaptation (issue 13)."""
PRESETS = ("quick", "full")
FIXED_BASES = frozenset({"A", "B"})
"""The base types a notice is trained through (and a zero-shot transfer uses)."""


# ---------------------------------------------------------------------- budgets
@dataclass(frozen=True)
class Hyperparameters:
    """Per role, a train config file (such as ``unn tune``'s tuned.toml; its path relative to the experiment
    file) whose [ppo], [network] and [bases] tables that role's runs use instead of the preset's; the target
    gives everything else (budget, seeds, robots). C/D bases runs keep the preset's."""

    notice: str | None = None
    baseline: str | None = None


@dataclass(frozen=True)
class Budget:
    """One preset of a target (``[presets.quick]``, ``[presets.full]``): how much compute and how many seeds."""

    seeds: tuple[int, ...]
    """Independent training seeds; tables report mean ± std over them."""
    total_steps: int
    """Training budget (env steps) of notices and baselines."""
    eval_presets: int = 0
    """Evaluate every policy on presets 0 .. N-1 (tables; figures need no evaluation)."""
    bases_steps: int | None = None
    """Training budget of C/D bases under a frozen notice (default total_steps)."""
    finetune_steps: int | None = None
    """Adapt targets: budget of the notice's fine-tuning on the changed robot (default bases_steps). Their
    baseline and notice from scratch take total_steps, their C bases bases_steps."""
    evaluations: int = 20
    """Adapt targets: evaluations on the presets during each recovery run (steps to 95 %)."""
    stop_at_target: bool = False
    """Adapt targets: stop the runs from scratch, (d) and (e), at their first evaluation at 95 %
    (`unn.experiments.adapt.AdaptConfig.stop_at_target`)."""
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
    hyperparameters: Hyperparameters = field(default_factory=Hyperparameters)
    """Train config files whose hyperparameters a role's runs use instead (`Hyperparameters`)."""
    tuned: dict[str, TrainConfig] = field(default_factory=dict, init=False, compare=False, repr=False)
    """Those files, read and checked by `load_target` (not a key of the file)."""

    def __post_init__(self) -> None:
        if not self.seeds or len(set(self.seeds)) < len(self.seeds):
            raise ValueError(f"seeds must be distinct integers, got {list(self.seeds)}")
        for name in ("total_steps", "bases_steps", "finetune_steps", "num_envs", "evaluations"):
            if (value := getattr(self, name)) is not None and value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
        if self.eval_presets < 0:
            raise ValueError(f"eval_presets must be at least 0, got {self.eval_presets}")
        # The file's [bases] is read as a BasesConfig; types other than its default can only come from the file.
        if self.bases.types != BasesConfig().types:
            raise ValueError("bases.types: the rows give each policy's base types")

    def sections(self, role: str) -> dict[str, Any]:
        """The [ppo], [network] and [bases] of a role's training runs."""
        source = self.tuned.get(role, self)
        return {name: getattr(source, name) for name in ("ppo", "network", "bases")}


# ---------------------------------------------------------------------- what a file means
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
        if set(self.bases) <= FIXED_BASES:
            return "transfer"
        return "bases"


@dataclass(frozen=True)
class Row:
    name: str
    policies: dict[str, PolicySpec]
    """Named policies of the row: first/second of a comparison, or one policy/curve."""
    oracle: tuple[str, ...] | None = None
    """Robots to evaluate the task's scripted oracle on beside the row (comparisons of a task that has one)."""
    paper: tuple[float, ...] = ()
    """The paper's numbers for this row (one run), printed beside ours; not part of any job."""
    changes: tuple[str, ...] = ()
    """Adapt rows: each robot's [change] file (its path, 'none' for an unchanged robot)."""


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
    notice_file: str = ""
    """Adapt targets: the deployed notice file's path, ``{seed}`` in it replaced by the seed ('': a notice is
    trained per seed on the row's robots through A bases)."""


# ---------------------------------------------------------------------- the files' rows
@dataclass(frozen=True, kw_only=True)
class _TableRow:
    paper_values: ClassVar[int] = 4
    """How many numbers the paper gives per row: its four comparison counts (max and mean reward: 2)."""
    name: str
    """The row's label (unique in the file)."""
    paper: tuple[float, ...] = ()
    """Optional: the paper's row (one run), printed beside ours; no job depends on it."""

    def __post_init__(self) -> None:
        if self.paper and len(self.paper) != self.paper_values:
            raise ValueError(f"paper: expected {self.paper_values} numbers (the paper's row), got {list(self.paper)}")


@dataclass(frozen=True, kw_only=True)
class VersusRow(_TableRow):
    """A row of a versus table: the baseline and the notice on one robot (one per arm of the task)."""

    robot: str | tuple[str, ...]


@dataclass(frozen=True, kw_only=True)
class TransferRow(_TableRow):
    """A row of a transfer table: the notice trained on ``source`` (A bases), on ``target`` through ``bases``."""

    source: str | tuple[str, ...]
    target: str | tuple[str, ...]
    bases: str | tuple[str, ...]
    """A or B (zero-shot), C or D (trained under the frozen notice), one for all robots or one per robot."""


@dataclass(frozen=True, kw_only=True)
class RewardsRow(_TableRow):
    """A row of a rewards table: one policy, ``bases = "baseline"`` or its base types."""

    paper_values: ClassVar[int] = 2
    robots: str | tuple[str, ...]
    bases: str | tuple[str, ...]


@dataclass(frozen=True, kw_only=True)
class AdaptRow:
    """A row of an adapt table: a deployed notice on ``robot``, changed by ``change``."""

    name: str
    robot: str | tuple[str, ...]
    change: str | tuple[str, ...]
    """The [change] file of each robot (one for all robots), relative to the experiment file ('none': unchanged)."""


@dataclass(frozen=True, kw_only=True)
class CurvesRow:
    """A curve of a figure: one trained policy (``bases = "baseline"`` or its base types), optionally under its
    own notice."""

    name: str
    robots: str | tuple[str, ...]
    bases: str | tuple[str, ...]
    notice_robots: tuple[str, ...] = ()
    notice_bases: tuple[str, ...] = ()


# ---------------------------------------------------------------------- the files' top level
@dataclass(frozen=True, kw_only=True)
class TargetFile(ABC):
    """What every experiment file holds at its top level."""

    evaluates: ClassVar[bool] = True
    """Whether the kind evaluates policies on presets (tables) rather than drawing training curves."""
    target: str
    """The name of the outputs (``<target>.md``, ``.csv``, ``.json``, ``.png``)."""
    kind: str
    """versus | transfer | rewards | curves | adapt: which of these classes reads the file."""
    task: str
    """A task of the registry (`unn.envs.tasks`): catcher, double-catcher."""
    title: str | None = None
    """Heading of the table or figure (default: the target's name)."""
    note: str = ""
    """Printed above the table: the honest reading of the numbers."""
    presets: dict[str, Budget]
    """Budgets by preset name: ``[presets.quick]``, ``[presets.full]``."""
    rows: tuple[Any, ...]
    """The ``[[rows]]`` tables, of the kind's row type."""

    def __post_init__(self) -> None:
        get_task(self.task)
        if not self.presets:
            raise ValueError("[presets] defines no preset")
        for key, budget in self.presets.items():
            if self.evaluates and budget.eval_presets < 1:
                raise ValueError(
                    f"[presets.{key}]: a {self.kind} target needs eval_presets >= 1 "
                    "(it evaluates every policy on presets 0 .. N-1)"
                )
        if not self.rows:
            raise ValueError("rows must be a non-empty array of tables ([[rows]])")
        names = [row.name for row in self.rows]
        if len(set(names)) != len(names):
            raise ValueError(f"row names must be unique, got {names}")

    def column_names(self) -> tuple[str, str]:
        """The two compared policies' names in the table's headers."""
        return ("first", "second")

    @abstractmethod
    def read_rows(self, task: TaskSpec, folder: Path) -> tuple[Row, ...]:
        """The rows as the policies they show (errors name the row and its key); files they name are
        relative to ``folder``, the experiment file's."""


@dataclass(frozen=True, kw_only=True)
class _ComparisonFile(TargetFile):
    columns: tuple[str, ...] = ("first", "second")
    """Names of the two compared policies in the paper's column headers."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.columns) != 2:
            raise ValueError(f"columns must name the two compared policies, got {list(self.columns)}")

    def column_names(self) -> tuple[str, str]:
        return (self.columns[0], self.columns[1])


@dataclass(frozen=True, kw_only=True)
class VersusFile(_ComparisonFile):
    """``kind = "versus"`` (Tables I, II): the baseline R_j against the notice R_j^X, episode by episode."""

    bases: str | tuple[str, ...]
    """The notice's base type, A or B (one for all robots, or one per robot)."""
    columns: tuple[str, ...] = ("baseline", "notice")
    rows: tuple[VersusRow, ...]

    def read_rows(self, task: TaskSpec, folder: Path) -> tuple[Row, ...]:
        bases = _bases(self.bases, "bases", task)
        if not set(bases) <= FIXED_BASES:
            raise ValueError(f"bases: the notice is trained through A or B bases, got {list(bases)}")
        rows = []
        for i, row in enumerate(self.rows):
            robots = _robots(row.robot, f"rows[{i}].robot", task)
            policies = {"first": PolicySpec(robots, None), "second": PolicySpec(robots, bases, robots, bases)}
            rows.append(Row(row.name, policies, oracle=robots if task.has_oracle else None, paper=row.paper))
        return tuple(rows)


@dataclass(frozen=True, kw_only=True)
class TransferFile(_ComparisonFile):
    """``kind = "transfer"`` (Table III): a notice moved to another robot or base type, against the native R_j^A."""

    columns: tuple[str, ...] = ("R_j^A", "UNN")
    native_seed_offset: int = 0
    """Seed offset of the native R_j^A run (0: the same run as the source notice when source = target)."""
    rows: tuple[TransferRow, ...]

    def read_rows(self, task: TaskSpec, folder: Path) -> tuple[Row, ...]:
        native = ("A",) * task.n_robots
        rows = []
        for i, row in enumerate(self.rows):
            source = _robots(row.source, f"rows[{i}].source", task)
            target = _robots(row.target, f"rows[{i}].target", task)
            bases = _bases(row.bases, f"rows[{i}].bases", task)
            policies = {
                "first": PolicySpec(target, native, target, native, seed_offset=self.native_seed_offset),
                "second": PolicySpec(target, bases, source, native),
            }
            rows.append(Row(row.name, policies, paper=row.paper))
        return tuple(rows)


@dataclass(frozen=True, kw_only=True)
class _PolicyRowsFile(TargetFile):
    """Rows of one policy each (``bases = "baseline"`` or a list), under a shared notice unless they name their own."""

    notice_robots: tuple[str, ...] = ()
    """The notice that rows with C/D bases (or a transfer) run under (default: the row's own robots)."""
    notice_bases: tuple[str, ...] = ()
    """Its base types (A or B)."""

    def read_rows(self, task: TaskSpec, folder: Path) -> tuple[Row, ...]:
        notice = (
            _robots(self.notice_robots, "notice_robots", task, allow_empty=True),
            _bases(self.notice_bases, "notice_bases", task, allow_empty=True),
        )
        if bool(notice[0]) != bool(notice[1]):
            raise ValueError("give both notice_robots and notice_bases, or neither")
        if notice[1] and not set(notice[1]) <= FIXED_BASES:
            raise ValueError(f"notice_bases: a notice is trained through A or B bases, got {list(notice[1])}")
        rows = []
        for i, row in enumerate(self.rows):
            where = f"rows[{i}]"
            robots = _robots(row.robots, f"{where}.robots", task)
            bases = None if row.bases == "baseline" else _bases(row.bases, f"{where}.bases", task)
            own = self._own_notice(row, where, task)
            notice_robots, notice_bases = own if own[0] else notice
            if bases is not None and not notice_robots:
                if not set(bases) <= FIXED_BASES:
                    raise ValueError(
                        f"{where}: C/D bases are trained under a notice: give notice_robots and notice_bases"
                    )
                notice_robots, notice_bases = robots, bases
            spec = PolicySpec(robots, bases, notice_robots, notice_bases) if bases else PolicySpec(robots, None)
            if not self.evaluates and spec.role == "transfer":
                raise ValueError(f"{where}: a zero-shot transfer has no training curve; curves are of trained runs")
            rows.append(Row(row.name, {"policy": spec}, paper=getattr(row, "paper", ())))
        return tuple(rows)

    def _own_notice(self, row: Any, where: str, task: TaskSpec) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return (), ()


@dataclass(frozen=True, kw_only=True)
class RewardsFile(_PolicyRowsFile):
    """``kind = "rewards"`` (Table IV): max and mean reward and success rate of one policy per row."""

    rows: tuple[RewardsRow, ...]


@dataclass(frozen=True, kw_only=True)
class CurvesFile(_PolicyRowsFile):
    """``kind = "curves"`` (Figs. 5, 6, 8): the learning curve of one trained policy per row."""

    evaluates: ClassVar[bool] = False
    rows: tuple[CurvesRow, ...]

    def _own_notice(self, row: Any, where: str, task: TaskSpec) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return (
            _robots(row.notice_robots, f"{where}.notice_robots", task, allow_empty=True),
            _bases(row.notice_bases, f"{where}.notice_bases", task, allow_empty=True),
        )


@dataclass(frozen=True, kw_only=True)
class AdaptFile(TargetFile):
    """``kind = "adapt"`` (issue 13): a deployed notice on a changed robot, its drop and the cost of each way
    to recover (`unn.experiments.adapt`). The budget's eval_presets are the presets of every row and
    evaluation; total_steps trains the baseline and the notice from scratch (and the deployed notice, when
    trained), bases_steps the C bases, finetune_steps the fine-tuning."""

    notice: str = "train"
    """The deployed notice: "train" (trained per seed on the row's robots through A bases, total_steps), or a
    notice file relative to the experiment file, ``{seed}`` in its name replaced by each seed (deployed
    through A bases on the row's robots)."""
    rows: tuple[AdaptRow, ...]

    def read_rows(self, task: TaskSpec, folder: Path) -> tuple[Row, ...]:
        if not task.takes_changes:
            raise ValueError(f"the {task.name} does not take robot changes: it has no adapt target")
        native = ("A",) * task.n_robots
        rows = []
        for i, row in enumerate(self.rows):
            where = f"rows[{i}]"
            robots = _robots(row.robot, f"{where}.robot", task)
            files = (row.change,) * task.n_robots if isinstance(row.change, str) else tuple(row.change)
            paths = tuple(c if c.lower() == "none" else str(folder / c) for c in files)
            try:
                if not any(task.robot_changes(paths, robots)):
                    raise ValueError(f"the change files {list(files)} change nothing")
            except ValueError as e:
                raise ValueError(f"{where}.change: {e}") from None
            deployed = PolicySpec(robots, native, robots, native)
            rows.append(Row(row.name, {"deployed": deployed}, robots if task.has_oracle else None, changes=paths))
        return tuple(rows)

    def notice_file(self, folder: Path) -> str:
        """`Target.notice_file`: the notice file's path template, or '' for notices trained per seed."""
        if self.notice == "train":
            return ""
        if set("{}") & set(self.notice.replace("{seed}", "")):
            raise ValueError(f"notice: 'train' or a file name whose only braces are {{seed}}, got {self.notice!r}")
        return str(folder / self.notice)


FILES: dict[str, type[TargetFile]] = {
    "versus": VersusFile,
    "transfer": TransferFile,
    "rewards": RewardsFile,
    "curves": CurvesFile,
    "adapt": AdaptFile,
}
"""The schema of each kind of experiment file."""
KINDS = tuple(FILES)


def _robots(value: str | tuple[str, ...], where: str, task: TaskSpec, allow_empty: bool = False) -> tuple[str, ...]:
    robots = (value,) if isinstance(value, str) else tuple(value)
    if allow_empty and not robots:
        return ()
    try:
        if len(robots) != task.n_robots:
            raise ValueError(f"the {task.name} takes {task.n_robots} robot(s), got {list(robots)}")
        task.arms(robots)  # every robot resolves
    except (ValueError, TypeError) as e:
        raise ValueError(f"{where}: {e}") from None
    return robots


def _bases(value: str | tuple[str, ...], where: str, task: TaskSpec, allow_empty: bool = False) -> tuple[str, ...]:
    bases = (value,) if isinstance(value, str) else tuple(value)
    if allow_empty and not bases:
        return ()
    if len(bases) == 1:
        bases = bases * task.n_robots
    if len(bases) != task.n_robots:
        raise ValueError(f"{where}: give one base type per robot ({task.n_robots}), got {list(bases)}")
    for kind in bases:
        try:
            check_base_type(kind)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
    return bases


# ---------------------------------------------------------------------- loading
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
    """Read and validate one target's TOML file (by name or path); errors name the file and the key."""
    path = target_path(target, directory)
    return parse_target(read_toml(path, "experiment"), path)


def parse_target(data: dict[str, Any], path: Path) -> Target:
    """A target from its file's table (``path``: the file, for messages and relative paths)."""
    where = str(path)
    kind = data.get("kind")
    if kind is None:
        raise ValueError(f"{where}: missing field 'kind' in the top level")
    if kind not in FILES:
        raise ValueError(f"{where}: unknown kind {kind!r}; kinds are {list(KINDS)}")
    table = from_table(FILES[kind], data, where)
    task = get_task(table.task)
    try:
        rows = table.read_rows(task, path.parent)
        notice_file = table.notice_file(path.parent) if isinstance(table, AdaptFile) else ""
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    for key, budget in table.presets.items():
        if budget.stop_at_target and kind != "adapt":
            raise ValueError(f"{where} [presets.{key}]: stop_at_target is for adapt targets, not kind {kind!r}")
        # Derived from the files it names, so set after construction (not a key of the TOML file).
        object.__setattr__(budget, "tuned", _tuned_configs(budget, f"{where} [presets.{key}]", path.parent))
    return Target(
        name=table.target,
        kind=kind,
        task=table.task,
        title=table.title or table.target,
        note=table.note,
        columns=table.column_names(),
        rows=rows,
        presets=table.presets,
        path=path,
        notice_file=notice_file,
    )


def _tuned_configs(budget: Budget, where: str, folder: Path) -> dict[str, TrainConfig]:
    tuned: dict[str, TrainConfig] = {}
    for role in (f.name for f in fields(Hyperparameters)):
        name = getattr(budget.hyperparameters, role)
        if name is None:
            continue
        path = folder / name
        config = TrainConfig.from_dict(read_toml(path, f"{where} hyperparameters.{role}"), str(path))
        if config.agent != role:
            raise ValueError(f"{where} hyperparameters.{role}: {path} is a config of agent {config.agent!r}")
        if config.env.num_envs != budget.num_envs:  # the minibatch size, tuned, is a share of num_envs * num_steps
            raise ValueError(
                f"{where} hyperparameters.{role}: {path} was made for env.num_envs = {config.env.num_envs}, "
                f"the preset runs {budget.num_envs}"
            )
        tuned[role] = config
    return tuned
