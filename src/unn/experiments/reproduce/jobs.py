"""The job graph of a target: which training runs, evaluations, transfers and oracle runs it needs.

Each job is identified by the hash of its fully resolved config (`Job.hash`); a job that depends
on another one names it by that hash, so changing a notice's budget changes the hash of every
transfer built on it. Targets planned by one `Planner` share their common jobs (fig5's runs are
table1's, table2 reuses table1's baselines).

Five kinds of job:

* ``train``: one `unn.experiments.train.train` run (a notice, a baseline, or C/D bases under the
  frozen notice of another train job; for adapt targets, a recovery run on a changed robot);
* ``evaluate``: a finished run's policy on presets 0 .. N-1, per-preset outcomes saved;
* ``transfer``: a notice zero-shot through new A or B bases on other robot(s), evaluated;
* ``oracle``: the task's scripted oracle on the same presets (on changed robots, for adapt targets, once
  not told of the change and once told of it);
* ``adapt``: a deployed notice before and after a robot change, and through S bases fitted on the
  changed robot (`unn.experiments.adapt.deployed_rows`).

A job's spec names what it reads by content, so that its hash does not depend on where the
checkout or the output folder lies: another job as ``job:<hash>``, a file of the checkout as
``repo:<path>`` (with its SHA-256 beside it), robot changes as their [change] tables (``changes``),
written into the job's folder when it runs.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from unn.bases.files import FIXED_TYPES, BasesConfig
from unn.bases.learned import B_OUTPUT_VERSION, RL_BASE_VERSION
from unn.envs.tasks import get_task
from unn.experiments.adapt import NOTICE_ROWS, SCRATCH_ROLES, AdaptConfig, Deployment, recovery_configs
from unn.experiments.reproduce.provenance import REPO_ROOT
from unn.experiments.reproduce.targets import Budget, PolicySpec, Row, Target
from unn.experiments.train import Agent, EnvConfig, TrainConfig
from unn.robots.changes import resolve_change

JOB_FORMAT = "unn-job/1"
"""Part of every job hash: bump it when a job's meaning changes, so old results are not reused."""
JOB_KINDS = ("train", "evaluate", "transfer", "oracle", "adapt")
FIRST_FIELDS = frozenset(
    {
        "agent", "checkpoint_every", "eval_every", "eval_presets", "notice_path", "seed", "total_steps",
        "bases.babble_fit_steps", "bases.babble_samples", "bases.fit_samples", "bases.fit_steps",
        "bases.init_samples", "bases.init_steps", "bases.types",
        "env.change", "env.num_envs", "env.robots", "env.stepping", "env.task",
        "network.critic_hidden", "network.hidden", "network.log_std",
        "ppo.anneal_lr", "ppo.clip_coef", "ppo.ent_coef", "ppo.gae_lambda", "ppo.gamma", "ppo.learning_rate",
        "ppo.max_grad_norm", "ppo.num_minibatches", "ppo.num_steps", "ppo.scale_rewards", "ppo.update_epochs",
        "ppo.vf_coef",
    }
)  # fmt: skip
"""The train-config fields of the first results/full jobs (commit ed33fc7), recorded once. A field added since
is left out of a train job's spec while at its default, so a job that does not use it keeps the hash it had
before the field existed and its finished folder is reused."""
ADAPT_BASES_FIELDS = frozenset(
    {
        "babble_fit_steps", "babble_samples", "fit_samples", "fit_steps", "init_samples", "init_steps",
        "jacobian_fit_steps", "types",
    }
)  # fmt: skip
"""The [bases] fields in the spec of the first results/full adapt jobs (session 26), kept as `FIRST_FIELDS`."""


def train_job_spec(config: TrainConfig, **fields: Any) -> dict[str, Any]:
    """A train job's spec: the config (`train_spec`), ``fields``, and for a run that trains C/D output bases
    their `RL_BASE_VERSION`: runs of bases that meant something else then get new hashes and are rerun."""
    spec = {"config": train_spec(config), **fields}
    if config.agent != "baseline" and not set(config.bases.types) <= set(FIXED_TYPES):
        spec["rl_bases"] = RL_BASE_VERSION
    if config.agent != "baseline":
        spec.update(b_bases_version(config.bases.types))
    return spec


def b_bases_version(types: Sequence[str]) -> dict[str, int]:
    """``{"b_bases": B_OUTPUT_VERSION}`` for a job with B bases, so jobs of the first B output base are rerun;
    nothing otherwise (the other jobs keep their hashes)."""
    return {"b_bases": B_OUTPUT_VERSION} if "B" in types else {}


def train_spec(config: TrainConfig) -> dict[str, Any]:
    """A train config as a job spec (JSON values): every field, but those added after `FIRST_FIELDS` only
    where they are set (a section left empty goes too)."""
    return _later_set(config.to_dict(), TrainConfig().to_dict(), "", FIRST_FIELDS)


def _later_set(data: dict[str, Any], default: dict[str, Any], prefix: str, first: frozenset[str]) -> dict[str, Any]:
    kept: dict[str, Any] = {}
    for name, value in data.items():
        path = prefix + name
        if path in first:
            kept[name] = value
        elif isinstance(value, dict):  # a section: kept if it has a field of the first jobs or one set
            table = _later_set(value, default[name], path + ".", first)
            if table or any(f.startswith(path + ".") for f in first):
                kept[name] = table
        elif value != default[name]:
            kept[name] = value
    return kept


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
        return job_folder(self.kind, self.hash)


def job_folder(kind: str, job_hash: str) -> str:
    """The folder of a job under the jobs root: its kind and hash (a job that reads another's output
    knows only that one's hash)."""
    return f"{kind}-{job_hash}"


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

        def config(agent: Agent, robots: tuple[str, ...], types: tuple[str, ...] | None, **kwargs: Any) -> TrainConfig:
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
        return self.add(Job("train", train_job_spec(config), label, (notice,) if notice else ()))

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
                    "bases": list(spec.bases or ()),  # set: a transfer's bases are not None
                    "seed": seed,
                    **presets,
                    **b_bases_version(spec.bases or ()),
                },
                f"transfer {_name(spec)} s{seed}",
                (notice,),
            )
            return self.add(job)
        run = self.train_job(target, budget, spec, seed)
        return self.add(Job("evaluate", {"train_job": run, **presets}, f"evaluate {_name(spec)} s{seed}", (run,)))

    def oracle_job(
        self, target: Target, budget: Budget, robots: tuple[str, ...], changes: Sequence[str] = (), told: bool = False
    ) -> str:
        """The task's oracle on ``robots``, changed by the ``changes`` files: not told of them, or ``told`` (its
        spec then says so; an untold job's spec, and hash, are what they were before told ones existed)."""
        spec: dict[str, Any] = {
            "task": target.task,
            "robots": list(robots),
            "presets": budget.eval_presets,
            "num_envs": budget.num_envs,
        }
        label = f"oracle {_short(robots)}"
        if changes:
            spec["changes"] = change_tables(changes)
            label += f" changed ({_short(changes)})"
            if told:
                spec["told"] = True
                label += ", told"
        return self.add(Job("oracle", spec, label))

    def adapt_jobs(self, target: Target, budget: Budget, row: Row, seed: int) -> dict[str, str]:
        """An adapt row's jobs for one seed (`unn.experiments.adapt`): ``deployed`` (before, after and S
        bases), and one train job per recovery run (`recovery_configs`), by row key."""
        spec = row.policies["deployed"]
        robots, tables = spec.robots, change_tables(row.changes)
        if target.notice_file:  # a notice file, deployed through A bases
            path = Path(target.notice_file.format(seed=seed))
            if not path.is_file():
                raise ValueError(f"{target.path}: the notice of seed {seed}, {path}, does not exist")
            notice = run = file_reference(path)
            reads: dict[str, Any] = {"notice_sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
            deps: tuple[str, ...] = ()
        else:  # the notice trained on the row's robots: its run folder is the deployed policy
            notice_job = self.train_job(target, budget, spec, seed)
            notice = run = f"job:{notice_job}"
            reads, deps = {}, (notice_job,)
        config = AdaptConfig(
            run=run,
            change=row.changes,
            robots=robots,
            task=target.task,
            presets=budget.eval_presets,
            c_steps=budget.bases_steps or budget.total_steps,
            finetune_steps=budget.finetune_steps or budget.bases_steps or budget.total_steps,
            baseline_steps=budget.total_steps,
            scratch_steps=budget.total_steps,
            evaluations=budget.evaluations,
            stop_at_target=budget.stop_at_target,
            bases=budget.bases,
            ppo=budget.ppo,
            network=budget.network,
            seed=seed,
            num_envs=budget.num_envs,
        )
        deployment = Deployment(notice, target.task, robots, spec.bases or ())
        trains = recovery_configs(deployment, config, {role: budget.sections(role) for role in ("notice", "baseline")})
        name = f"{row.name} s{seed}"
        deployed = {
            "run": run,
            "task": target.task,
            "robots": list(robots),
            "presets": budget.eval_presets,
            "num_envs": budget.num_envs,
            "seed": seed,
            "bases": _later_set(asdict(budget.bases), asdict(BasesConfig()), "", ADAPT_BASES_FIELDS),
            "changes": tables,
            **reads,
        }
        jobs = {"deployed": self.add(Job("adapt", deployed, f"adapt {name}: before, after, S bases", deps))}
        for key, train_config in trains.items():
            uses_notice = key in NOTICE_ROWS
            job_spec = train_job_spec(train_config, changes=tables, **(reads if uses_notice else {}))
            job_spec["config"]["env"]["change"] = []  # the runner writes the tables' files into the job folder
            job_deps = deps if uses_notice else ()
            if config.stop_at_target and key in SCRATCH_ROLES:
                # Its stop is 95 % of the successes before the change, which the deployed job measures.
                job_spec["stop_at_target_of"] = jobs["deployed"]
                job_deps = (*job_deps, jobs["deployed"])
            jobs[key] = self.add(Job("train", job_spec, f"adapt {name}: {key}", job_deps))
        return jobs


@dataclass
class Plan:
    """A target's cells: (row, seed, policy name) -> job hash, plus the oracle's per row."""

    target: Target
    budget: Budget
    preset: str
    cells: dict[tuple[str, int, str], str]
    oracle: dict[str, str]
    told_oracle: dict[str, str] = field(default_factory=dict)
    """Per row of changed robots: the oracle told of the change (`Planner.oracle_job`)."""


def plan_target(planner: Planner, target: Target, preset: str) -> Plan:
    if preset not in target.presets:
        raise ValueError(f"{target.path}: no preset {preset!r}; presets are {sorted(target.presets)}")
    budget = target.presets[preset]
    if budget.eval_presets > (n := get_task(target.task).n_presets):
        raise ValueError(f"{target.path} [presets.{preset}]: eval_presets {budget.eval_presets} > the task's {n}")
    cells, oracle, told = {}, {}, {}
    for row in target.rows:
        for seed in budget.seeds:
            if target.kind == "adapt":
                jobs = planner.adapt_jobs(target, budget, row, seed)
                cells.update({(row.name, seed, key): job for key, job in jobs.items()})
                continue
            for key, spec in row.policies.items():
                make = planner.train_job if target.kind == "curves" else planner.eval_job
                cells[(row.name, seed, key)] = make(target, budget, spec, seed)
        if row.oracle:
            oracle[row.name] = planner.oracle_job(target, budget, row.oracle, row.changes)
            if row.changes:
                told[row.name] = planner.oracle_job(target, budget, row.oracle, row.changes, told=True)
    return Plan(target, budget, preset, cells, oracle, told)


def _short(robots: Iterable[str], bases: Iterable[str] | None = None) -> str:
    text = ",".join(Path(r).stem for r in robots)
    return f"{text} {'/'.join(bases)}" if bases else text


def _name(spec: PolicySpec) -> str:
    if spec.bases is None:
        return f"baseline {_short(spec.robots)}"
    if spec.role == "notice":
        return f"notice {_short(spec.robots, spec.bases)}"
    return f"notice {_short(spec.notice_robots, spec.notice_bases)} -> {_short(spec.robots, spec.bases)}"


def change_tables(files: Sequence[str]) -> list[dict[str, Any] | None]:
    """Each robot's change as its [change] table (None: unchanged), what a job's spec holds of change files."""
    tables = []
    for file in files:
        change = None if file.lower() == "none" else resolve_change(file)
        tables.append(None if change is None else change.to_dict())
    return tables


def file_reference(path: Path) -> str:
    """How a job's spec names an input file: ``repo:<path>`` inside the checkout (the same wherever it is
    cloned), else its absolute path."""
    path = path.resolve()
    return f"repo:{path.relative_to(REPO_ROOT).as_posix()}" if path.is_relative_to(REPO_ROOT) else str(path)


def resolve_reference(reference: str, jobs_root: Path, name: str = "notice.pt") -> Path:
    """The file a spec's reference names: ``job:<hash>`` is that train job's run folder (its file ``name``;
    the folder itself for ``name=""``), ``repo:<path>`` a file of the checkout; anything else a path."""
    if reference.startswith("job:"):
        return (jobs_root / job_folder("train", reference[4:]) / "run" / name).resolve()
    if reference.startswith("repo:"):
        return REPO_ROOT / reference[5:]
    return Path(reference)


def with_dependencies(hashes: Iterable[str], jobs: dict[str, Job]) -> set[str]:
    """The jobs and, transitively, every job they depend on."""
    found, stack = set(), list(hashes)
    while stack:
        h = stack.pop()
        if h not in found:
            found.add(h)
            stack += jobs[h].deps
    return found
