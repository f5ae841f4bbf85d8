"""``adapt(config, out) -> AdaptResult``: a deployed notice on a robot that changed, and its recovery.

Lifelong adaptation (issue 13): a robot changes (`unn.robots.changes`); how fast does it get its
successes back, and at what cost? `adapt` measures, on the same presets 0 .. N-1:

* ``before``: the deployed policy (notice + its bases) on the robot as it was;
* ``after``: the same policy on the changed robot (the drop);

then recovers by each of these, on the changed robot:

* (a) ``S``: the notice, frozen, through self-supervised bases fitted on babbling of the changed
  robot (no task reward, no model; `unn.bases.self_supervised`);
* (b) ``C``: the notice, frozen, through C output bases trained by PPO on the task reward
  (``agent = "bases"``; the input bases stay the model's A), first fitted to the deployed A output
  base (`AdaptConfig.c_init`);
* (c) ``together``: the notice and C output bases fine-tuned together by PPO, the notice from its
  trained weights, the bases initialized as (b)'s (``agent = "notice"`` with
  ``notice_path`` and C bases: the Gaussian on the bases' joint actions, the gradient through them
  into the notice; `unn.policy.agents.ModularPolicy`);
* (c') ``finetune``: the notice alone fine-tuned by PPO through the deployed (fixed) bases, from its
  trained weights (``agent = "notice"`` with ``notice_path``), with the same budget as (c);
* (d) ``baseline``: the paper's baseline R_j trained by PPO from scratch on the changed robot;
* (e) ``scratch``: a new notice trained by PPO from scratch through bases of the deployed types.

Each row reports what it cost to reach **95 % of the pre-change successes** (`TARGET`): the env
steps on the changed robot, that much robot time (steps x the control step, 0.02 s) and the wall
time here. The trained rows (b)-(e) are evaluated on the presets every budget / ``evaluations`` env
steps while they train (`TrainConfig.eval_every`) and at their end; their first evaluation at the
target gives the steps, and "not reached within budget" is a result like any other. The wall time of
a trained row is its PPO loop's up to that evaluation, the evaluations' own time left out (and the
bases' construction before the loop, seconds for C). Row (a) has one point: its babbling budget.

Beside the rows, the task's scripted oracle on the changed robot (`oracle_references`), not told of the
change and told of it: the told one is issue 13's feasibility reference (the goals apply where it still
succeeds on >= 80 % of the presets, `FEASIBLE`).

The configs of the trained rows come from one place, `recovery_configs`, which ``unn reproduce
adapt`` also runs as separate jobs; `recovery_row` reads a finished run back, from its folder alone.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from unn.algorithm.ppo import PPOConfig
from unn.bases.files import C_INITS, FIXED_TYPES, BasesConfig, make_bases, save_bases
from unn.config import from_table
from unn.envs.physics import PhysicsConfig
from unn.envs.tasks import task_of_env
from unn.evaluation import Policy, evaluate
from unn.experiments import figures
from unn.experiments.artifacts import load_policy, run_config, transfer_policy
from unn.experiments.run_folder import METRICS, read_metrics
from unn.experiments.train import Agent, EnvConfig, TrainConfig, train
from unn.files import atomic_write
from unn.nets import NetworkConfig
from unn.policy.agents import ModularPolicy
from unn.policy.notice import Notice
from unn.robots.spec import resolve_arm

RESULT, FIGURE = "adapt.json", "recovery"
TARGET = 0.95
"""A row has recovered when its successes are at least this share of the deployed policy's before the change."""
CONTROL_DT = PhysicsConfig().dt
"""Robot time of one env step (s): one control step of every robot."""
METHODS = {
    "before": "before (unchanged robot)",
    "after": "after (changed robot)",
    "S": "(a) S bases, babbling",
    "C": "(b) C bases, PPO",
    "together": "(c) notice + C bases fine-tuned",
    "finetune": "(c') notice fine-tuned alone",
    "baseline": "(d) baseline, scratch",
    "scratch": "(e) notice, scratch",
}
"""The rows of the table, in order: key -> label."""
TRAINED = ("C", "together", "finetune", "baseline", "scratch")
"""The rows obtained by PPO on the changed robot, each a training run (`recovery_configs`)."""
SCRATCH_ROLES = {"scratch": "notice", "baseline": "baseline"}
"""The rows trained from scratch, and the role whose hyperparameters they may take (`recovery_configs`)."""
NOTICE_ROWS = ("C", "together", "finetune")
"""The trained rows that start from the deployed notice (and so depend on it)."""
FEASIBLE = 0.8
"""Issue 13: a change is feasible when the oracle told of it still succeeds on this share of the presets."""


@dataclass
class AdaptConfig:
    """One adaptation study: a deployed notice, a change, the recoveries' budgets."""

    run: str
    """A run folder of a trained notice (its notice and bases are the deployed policy), or a notice file
    (deployed through A bases on `robots`)."""
    change: tuple[str, ...]
    """The [change] TOML file of each robot ('none' for an unchanged one)."""
    robots: tuple[str, ...] = ()
    """The robots, for a notice file (a run folder names its own)."""
    task: str | None = None
    """The task, for a notice file; None: the notice's own (its signature's env)."""
    presets: int = 200
    """Evaluate on presets 0 .. N-1, the same for every row and every evaluation during training."""
    c_steps: int = 200_000
    """(b): PPO env steps of the C output bases."""
    finetune_steps: int = 200_000
    """(c) and (c'): PPO env steps of the notice's fine-tuning, with C bases and alone."""
    baseline_steps: int = 3_000_000
    """(d): PPO env steps of the baseline from scratch."""
    scratch_steps: int = 3_000_000
    """(e): PPO env steps of the notice from scratch."""
    evaluations: int = 20
    """Evaluations on the presets during each of (b)-(e), evenly spaced over its budget (plus one at its end)."""
    stop_at_target: bool = False
    """Stop (d) and (e), the runs from scratch, at their first evaluation at the target: what they are measured by
    is when they get there, and they are most of the budget (`TrainConfig.stop_successes`)."""
    c_init: str = "A"
    """What the C output bases of (b) and (c) start from (`BasesConfig.c_init`): "A", a fit to the deployed
    robot's A output base (what the deployed policy runs, or the model its B or S bases approximate), so they
    start near the drop rather than at none; "forward_model", the paper's C recipe, which starts at no success."""
    bases: BasesConfig = field(default_factory=BasesConfig)
    """Budgets of the S bases' babbling and fitting, and of the C bases' initialization (not the types)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO's settings for (b)-(e)."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Network sizes for (b)-(e) (a fine-tuned notice keeps its own)."""
    seed: int = 0
    num_envs: int = 64

    def __post_init__(self) -> None:
        self.change, self.robots = tuple(str(c) for c in self.change), tuple(self.robots)
        for name in ("presets", "evaluations", "num_envs"):
            if not isinstance(value := getattr(self, name), int) or value < 1:
                raise ValueError(f"AdaptConfig.{name} must be a whole number >= 1, got {value!r}")
        if not self.change:
            raise ValueError("AdaptConfig.change: give the [change] file of each robot")
        if self.c_init not in C_INITS:
            raise ValueError(f"AdaptConfig.c_init must be one of {list(C_INITS)}, got {self.c_init!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "adapt config") -> AdaptConfig:
        return from_table(cls, data, where)


@dataclass(frozen=True)
class Deployment:
    """A trained notice as deployed: its file, its task and robots, its bases' types."""

    notice: str
    """The notice file (what (b) trains under and (c), (c') fine-tune)."""
    task: str
    robots: tuple[str, ...]
    types: tuple[str, ...]
    """The deployed bases' types, fixed ones (A, B or S): (c') and (e) train through bases of these types."""


@dataclass
class AdaptResult:
    rows: list[dict[str, Any]]
    """One row per line of the table (`METHODS`): ``key``, ``method``, ``successes``, ``episodes``,
    ``env_steps``, ``robot_seconds``, ``wall_seconds`` (what the row cost; 0 for before/after),
    ``steps_to_target`` (None: not reached), ``robot_seconds_to_target``, ``wall_seconds_to_target`` and
    ``curve``, the evaluations as ``{step, successes, seconds}``."""
    target: float
    """95 % of the successes before the change."""
    path: Path
    figure: Path
    oracle: dict[str, int] = field(default_factory=dict)
    """`oracle_references`: the oracle's successes on the changed robot, ``untold`` and ``told`` (empty when the
    task has no oracle)."""


def oracle_references(env: EnvConfig, presets: int) -> dict[str, int]:
    """The task's oracle on ``env``'s changed robot over presets 0 .. N-1: successes ``untold`` (not told of the
    change) and ``told`` (`TaskSpec.make_oracle` with the changes), and ``episodes``; empty without an oracle."""
    spec = env.spec
    if not spec.has_oracle:
        return {}
    changed = env.env_kwargs()
    out = {"episodes": presets}
    for key, oracle in (("untold", spec.make_oracle(env.robots)), ("told", spec.make_oracle(env.robots, env.change))):
        out[key] = int(evaluate(env.env_id, oracle, presets, num_envs=env.num_envs, **changed).success.sum())
    return out


# ---------------------------------------------------------------------- the deployed policy
def deployment_of(config: AdaptConfig) -> tuple[Deployment, ModularPolicy]:
    """The deployed notice (`Deployment`) and the deployed policy, from a run folder or a notice file."""
    path = Path(config.run)
    if path.is_dir():
        run = run_config(path)
        if run.agent != "notice":
            raise ValueError(
                f"{path} is a run of agent={run.agent}: adapt starts from a notice trained through fixed bases "
                "(give its notice file and --robot to deploy it through A bases)"
            )
        policy, _ = load_policy(path)
        deployment = Deployment(str(path / "notice.pt"), run.env.task, tuple(run.env.robots), tuple(run.bases.types))
        return deployment, policy
    if not config.robots:
        raise ValueError(f"{path} is a notice file: give the robot(s) it is deployed on (--robot)")
    types = ("A",) * len(config.robots)
    policy = transfer_policy(path, config.task, config.robots, types, seed=config.seed)
    assert isinstance(policy.notice, Notice)  # transfer_policy plugs in the notice it read
    task = config.task or task_of_env(policy.notice.signature.task_id).name
    return Deployment(str(path), task, config.robots, types), policy


def recovery_configs(
    deployment: Deployment, config: AdaptConfig, hyperparameters: Mapping[str, Mapping[str, Any]] | None = None
) -> dict[str, TrainConfig]:
    """The training runs of rows (b)-(e) (`TRAINED`) on the changed robot, each evaluated on the presets
    every budget / ``config.evaluations`` env steps. ``hyperparameters`` may give, per role of a run from
    scratch (`SCRATCH_ROLES`: "notice" for (e), "baseline" for (d)), the [ppo], [network] and [bases]
    sections to use instead of the config's (e.g. tuned ones); (b), (c) and (c') keep the config's. Building them
    checks the budgets against the rollout size and the change files against the robots."""
    if not set(deployment.types) <= set(FIXED_TYPES):
        raise ValueError(f"the deployed bases must be fixed ones {list(FIXED_TYPES)}, got {list(deployment.types)}")
    env = EnvConfig(deployment.task, deployment.robots, config.num_envs, change=config.change)
    env.spec.preset_count(config.presets)  # the presets exist (refused in the task's words)
    own = {"ppo": config.ppo, "network": config.network, "bases": config.bases}

    def job(key: str, agent: Agent, steps: int, types: tuple[str, ...], notice: str | None = None) -> TrainConfig:
        sections = {**own, **(hyperparameters or {}).get(SCRATCH_ROLES.get(key, ""), {})}
        bases = replace(sections["bases"], types=types)
        if "C" in types:
            bases = replace(bases, c_init=config.c_init)
        every = max(1, steps // config.evaluations)
        return TrainConfig(
            agent=agent,
            notice_path=notice,
            total_steps=steps,
            seed=config.seed,
            eval_presets=config.presets,
            eval_every=every,
            env=env,
            ppo=sections["ppo"],
            network=sections["network"],
            bases=bases,
        )

    c_bases = ("C",) * len(deployment.robots)
    return {
        "C": job("C", "bases", config.c_steps, c_bases, deployment.notice),
        "together": job("together", "notice", config.finetune_steps, c_bases, deployment.notice),
        "finetune": job("finetune", "notice", config.finetune_steps, deployment.types, deployment.notice),
        "baseline": job("baseline", "baseline", config.baseline_steps, BasesConfig().types),
        "scratch": job("scratch", "notice", config.scratch_steps, deployment.types),
    }


def stopped_at(configs: Mapping[str, TrainConfig], target: float | None) -> dict[str, TrainConfig]:
    """The recovery runs with the runs from scratch (`SCRATCH_ROLES`) stopping at their first evaluation at
    ``target`` (`steps_to_target`'s rule: successes >= target); unchanged without a target."""
    if target is None:
        return dict(configs)
    stop = stop_successes_for(target)
    return {key: replace(c, stop_successes=stop) if key in SCRATCH_ROLES else c for key, c in configs.items()}


def stop_successes_for(target: float) -> int:
    """The fewest successes that reach ``target`` (`steps_to_target`'s rule, successes >= target)."""
    return math.ceil(target)


# ---------------------------------------------------------------------- measuring the rows
def steps_to_target(curve: Sequence[Mapping[str, float]], target: float | None) -> Mapping[str, float] | None:
    """The first point of ``curve`` (``{step, successes, ...}`` in training order) whose successes reach
    ``target``; None when none does, or when there is no target (no successes before the change)."""
    if target is None:
        return None
    return next((point for point in curve if point["successes"] >= target), None)


def target_of(before_successes: int) -> float | None:
    """`TARGET` of the successes before the change (None when there were none: nothing to recover)."""
    return TARGET * before_successes if before_successes > 0 else None


def row_entry(
    key: str,
    successes: int,
    episodes: int,
    steps: int,
    seconds: float,
    curve: list[dict[str, float]],
    target: float | None,
) -> dict[str, Any]:
    """One row of the table: what it reached, what it cost, and when it reached `TARGET` (`AdaptResult.rows`)."""
    reached = steps_to_target(curve, target)
    return {
        "key": key,
        "method": METHODS[key],
        "successes": successes,
        "episodes": episodes,
        "env_steps": steps,
        "robot_seconds": steps * CONTROL_DT,
        "wall_seconds": seconds,
        "steps_to_target": None if reached is None else int(reached["step"]),
        "robot_seconds_to_target": None if reached is None else reached["step"] * CONTROL_DT,
        "wall_seconds_to_target": None if reached is None else reached["seconds"],
        "curve": curve,
    }


def recovery_curve(run_dir: str | Path) -> list[dict[str, float]]:
    """A finished run's evaluations on its presets: ``{step, successes, seconds}`` in training order, the
    last one its final evaluation; ``seconds`` is its PPO loop's wall time up to there, without the
    evaluations. Read from the run folder alone (metrics.csv, eval.json, train.json)."""
    run_dir = Path(run_dir)
    try:
        final = json.loads((run_dir / "eval.json").read_text())
        done = json.loads((run_dir / "train.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{run_dir} is not a finished, evaluated run: {type(e).__name__}: {e}") from None
    points, evaluating = [], 0.0
    for row in read_metrics(run_dir / METRICS):
        if math.isfinite(row.get("eval_successes", math.nan)):
            evaluating += row["eval_seconds"]
            points.append((row["step"], row["eval_successes"], row["seconds"] - evaluating))
    points.append((float(done["steps"]), float(final["successes"]), done["seconds"] - evaluating))
    return [{"step": step, "successes": successes, "seconds": seconds} for step, successes, seconds in points]


def recovery_row(key: str, run_dir: str | Path, target: float | None) -> dict[str, Any]:
    """Row ``key`` of `TRAINED` from its finished run folder."""
    curve = recovery_curve(run_dir)
    final = json.loads((Path(run_dir) / "eval.json").read_text())
    last = curve[-1]
    return row_entry(key, final["successes"], final["episodes"], int(last["step"]), last["seconds"], curve, target)


def deployed_rows(
    config: AdaptConfig,
    deployment: Deployment,
    policy: ModularPolicy,
    out: Path,
    log: Callable[[str], None] = print,
    require_successes: bool = True,
) -> list[dict[str, Any]]:
    """Rows before, after and (a): the deployed policy on the robot as it was and as it is, and the notice
    through S bases fitted on babbling of the changed robot (saved as ``out/s_bases_<k>.pt``).

    With ``require_successes``, a deployed policy without any success before the change is refused
    (ValueError, before ``out`` is created): it has nothing to recover.
    """
    env = EnvConfig(deployment.task, deployment.robots, config.num_envs, change=config.change)
    presets = env.spec.preset_count(config.presets)
    changed = env.env_kwargs()
    changes = env.spec.changes_in(changed)

    def measure(deployed: Policy, kwargs: dict[str, Any]) -> dict[str, Any]:
        return evaluate(env.env_id, deployed, presets, num_envs=config.num_envs, **kwargs).summary()

    before = measure(policy, env.spec.env_kwargs(deployment.robots))
    if require_successes and before["successes"] == 0:
        raise ValueError(
            f"the deployed policy succeeds on none of the {presets} presets before the change: nothing to recover"
        )
    target = target_of(before["successes"])
    rows = []
    for key, summary in (("before", before), ("after", measure(policy, changed))):
        point = [{"step": 0.0, "successes": float(summary["successes"]), "seconds": 0.0}]
        rows.append(row_entry(key, summary["successes"], summary["episodes"], 0, 0.0, point, target))
        log(f"{METHODS[key]}: {summary['successes']}/{summary['episodes']} successes")
    out.mkdir(parents=True, exist_ok=True)

    # (a) S bases: babbling on the changed robot, then supervised fits; no task reward.
    start = time.perf_counter()
    inputs, outputs = [], []
    for k, (robot, change) in enumerate(zip(deployment.robots, changes, strict=True)):
        arm = resolve_arm(robot)
        i, o = make_bases(arm, "S", config.seed + 17 * k, config.bases, change=change)
        save_bases(out / f"s_bases_{k}.pt", arm, i, o)
        inputs.append(i)
        outputs.append(o)
    seconds = time.perf_counter() - start
    s = measure(ModularPolicy(policy.notice, inputs, outputs), changed)
    babbling = config.bases.babble_samples * len(deployment.robots)
    point = [{"step": float(babbling), "successes": float(s["successes"]), "seconds": seconds}]
    rows.append(row_entry("S", s["successes"], s["episodes"], babbling, seconds, point, target))
    log(f"{METHODS['S']}: {s['successes']}/{s['episodes']} successes ({babbling} babbling steps, {seconds:.0f} s)")
    return rows


# ---------------------------------------------------------------------- the study
def adapt(config: AdaptConfig, out: str | Path, log: Callable[[str], None] = print) -> AdaptResult:
    """Measure the drop and every recovery (module docstring) in ``out``: ``adapt.json`` (the rows and
    their curves), ``recovery.png`` and ``recovery.csv`` (the curves drawn), the S bases and one run
    folder per trained row.

    Everything is checked before the long work and before anything is written: the run or notice, the
    change files against the robots, the budgets, that the deployed policy has successes to recover,
    and that ``out`` is new or empty.
    """
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"output folder {out} is not empty: choose another --out")
    deployment, policy = deployment_of(config)
    configs = recovery_configs(deployment, config)
    env = configs["C"].env  # every trained row's: the changed robot
    changed = env.spec.changes_in(env.env_kwargs())
    if all(c is None for c in changed):
        raise ValueError(f"the change files {list(config.change)} change nothing")
    label = "; ".join("unchanged" if c is None else c.label() for c in changed)
    log(f"adapting {config.run} on {deployment.task} {list(deployment.robots)} to: {label}")

    rows = deployed_rows(config, deployment, policy, out, log)
    target = target_of(rows[0]["successes"])
    oracle = oracle_references(env, config.presets)
    if oracle:
        log(f"oracle on the changed robot: {oracle['untold']}/{oracle['episodes']} not told, {oracle['told']} told")
    configs = stopped_at(configs, target) if config.stop_at_target else configs
    for key in TRAINED:
        log(f"{METHODS[key]}: training {configs[key].total_steps} steps")
        train(configs[key], out / key)
        rows.append(recovery_row(key, out / key, target))
        log(f"{METHODS[key]}: {rows[-1]['successes']}/{rows[-1]['episodes']} successes; {reached_text(rows[-1])}")

    payload = {
        "run": str(config.run),
        "task": deployment.task,
        "robots": list(deployment.robots),
        "change": label,
        "target": target,
        "config": config.to_dict(),
        "rows": rows,
        "oracle": oracle,
    }
    path = out / RESULT
    atomic_write(path, json.dumps(payload, indent=2))
    panel = figures.RecoveryPanel(
        f"{'/'.join(deployment.robots)}: {label}",
        target,
        {key: float(rows[i]["successes"]) for i, key in enumerate(("before", "after"))},
        {METHODS[r["key"]]: [[(p["step"], p["successes"]) for p in r["curve"]]] for r in rows[2:]},
    )
    _, files = figures.write_recovery_figure(FIGURE, f"Recovery on {config.presets} presets", [panel], out)
    return AdaptResult(rows, target or 0.0, path, files[0], oracle)


def reached_text(row: Mapping[str, Any]) -> str:
    """``95 % at N env steps (robot time, wall time)`` or ``95 % not reached within N env steps``."""
    share = f"{TARGET * 100:g} %"
    if row["steps_to_target"] is None:
        return f"{share} not reached within {row['env_steps']} env steps"
    return (
        f"{share} at {row['steps_to_target']} env steps ({row['robot_seconds_to_target']:.0f} s of robot time, "
        f"{row['wall_seconds_to_target']:.0f} s wall)"
    )
