"""The ``unn`` command line: evaluate controllers on the presets and render episodes.

unn train [--config FILE.toml] [--ppo.learning-rate 1e-3 ...] [--print-config]
unn tune --agent notice|baseline [--config FILE.toml] --trials 50 --trial-steps 1e6 [--jobs 2]
unn oracle [--robots arm3 arm4 arm5 arm6] [--presets 2000] [--gif runs/oracle/catcher.gif]
unn render --policy oracle --robot arm5 --preset 3 --out episode.gif
unn export runs/c_arm5 --robot arm5 --onnx policy.onnx
unn adapt runs/notice_arm3 --change experiments/changes/weak_motor.toml [--c-steps 2e5 --baseline-steps 3e6 ...]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table
from rich.text import Text

from unn.bases.files import C_INITS
from unn.bases.online import PREDICT
from unn.config import add_options, from_table, merge, option_values
from unn.envs.tasks import CATCHER, TaskSpec, get_task, task_names
from unn.evaluation import EvalResult, RandomPolicy, ZeroPolicy, compare, evaluate, record_episode
from unn.experiments.train import MAX_SEED, MAX_TOTAL_STEPS, TrainConfig
from unn.files import FolderBusy, check_writable_file, read_toml
from unn.robots.spec import PRESET_NAMES
from unn.ui import progress_bar

POLICIES = ("oracle", "zero", "random")


# ---------------------------------------------------------------------- helpers
USAGE, FAULT, INTERRUPTED = 2, 1, 130
"""Exit codes: a refused command (bad input; nothing written), a fault while running (a full
disk, a failed job), Ctrl-C (128 + SIGINT, as shells report it)."""


def print_error(message: str, label: str = "error: ") -> None:
    """One line on stderr, printed as is: the message's brackets (``[nan, nan]``) are not markup."""
    line = " ".join(str(message).split())  # one line, whatever the message holds
    text = Text(label, style="red") if label else Text()
    text.append(line)
    Console(stderr=True, soft_wrap=True, highlight=False).print(text)


def os_error(e: OSError) -> str:
    """``cannot write PATH: No space left on device`` for an OSError from a file operation."""
    reason = e.strerror or str(e)
    return f"cannot write {e.filename}: {reason}" if e.filename else reason


def make_policy(name: str, task: TaskSpec, robots: list[str]):
    """A reference controller by name (`POLICIES`), for the given task and robot(s)."""
    if name == "zero":
        return ZeroPolicy()
    if name == "random":
        return RandomPolicy(seed=0)
    return task.make_oracle(robots)


def run_evaluation(console: Console, label: str, env_id: str, policy, presets: int, **kwargs) -> EvalResult:
    bar = progress_bar(console)
    job = None

    def update(done: int) -> None:
        nonlocal job
        if job is None:  # shown from the first finished batch: a refused evaluation prints nothing
            bar.start()
            job = bar.add_task(f"evaluating {label}", total=presets)
        bar.update(job, completed=done)

    try:
        return evaluate(env_id, policy, presets, progress=update, **kwargs)
    finally:
        if job is not None:
            bar.stop()


def comparison_table(title: str, first: str, second: str, rows: list[tuple[str, dict]]) -> Table:
    """The paper's layout: common success / common fail / success of only one, of only the other."""
    table = Table(title=title)
    for column in ("config", "common success", "common fail", f"success {first} only", f"success {second} only"):
        table.add_column(column, justify="right")
    for name, c in rows:
        table.add_row(name, *(str(c[k]) for k in ("common_success", "common_fail", "only_first", "only_second")))
    return table


def change_label(task: TaskSpec, env_kwargs: dict) -> str:
    """`` changed (torque_loss 1:0.6)`` for a changed robot's env, nothing for an unchanged one."""
    if "change" not in env_kwargs:
        return ""
    labels = [c.label() if c is not None else "unchanged" for c in task.changes_in(env_kwargs)]
    return f" changed ({'; '.join(labels)})"


def summary_line(name: str, result: EvalResult) -> str:
    s = result.summary()
    rate, mean = s["success_rate"], s["mean_return"]
    return f"{name}: {s['successes']}/{s['episodes']} successes ({rate:.1%}), mean return {mean:.1f}"


# ---------------------------------------------------------------------- commands
def train_config(args: argparse.Namespace) -> TrainConfig:
    """The train config of a command: its ``--config`` file (if any) with the options given on top."""
    table, overrides = {}, option_values(args, "train")
    if args.config:
        table = read_toml(args.config)
    where = "command line" if not args.config else f"{args.config}" + (" with command-line options" * bool(overrides))
    return TrainConfig.from_dict(merge(table, overrides), where)


def cmd_train(args: argparse.Namespace, console: Console) -> int:
    from unn.experiments.train import TrainingInterrupted, check_job, train

    config = train_config(args)
    if args.print_config:
        print(config.to_toml(), end="")
        return 0
    env = config.env
    run_dir = Path(args.run_dir or f"runs/{env.task}_{config.agent}_{'-'.join(env.robots)}_s{config.seed}")
    check_job(config, run_dir, resume=args.resume)  # the whole job, before anything is printed or written
    console.print(
        f"training {config.agent} on {env.task} {list(env.robots)} for {config.total_steps} steps -> {run_dir}"
    )
    try:
        with progress_bar(console) as bar:
            job = bar.add_task("training", total=config.total_steps)
            result = train(
                config, run_dir, resume=args.resume, progress=lambda s, t: bar.update(job, completed=s, total=t)
            )
    except TrainingInterrupted as stop:
        print_error(str(stop), label="")
        return INTERRUPTED
    except OSError as e:
        print_error(f"{os_error(e)}; the run folder keeps its last checkpoint: continue with --resume")
        return FAULT
    console.print(
        f"trained {result.global_step} steps in {result.seconds:.0f} s "
        f"({result.global_step / max(result.seconds, 1e-9):.0f} steps/s)"
    )
    if result.eval:
        scores = result.eval
        console.print(
            f"presets: {scores['successes']}/{scores['episodes']} successes ({scores['success_rate']:.1%}), "
            f"mean return {scores['mean_return']:.1f}"
        )
    console.print(f"run folder: {run_dir}")
    return 0


def cmd_tune(args: argparse.Namespace, console: Console) -> int:
    from unn.experiments.tune import StudySpec, TuneConfig, tune

    spec = StudySpec(from_table(TuneConfig, option_values(args, "tune"), "command line"), train_config(args))
    env = spec.train.env
    run_dir = Path(args.run_dir or f"runs/tune_{env.task}_{spec.train.agent}_{'-'.join(env.robots)}")
    console.print(
        f"tuning {spec.train.agent} on {env.task} {list(env.robots)}: {spec.tune.trials} trials of "
        f"{spec.tune.trial_steps} steps x {len(spec.tune.seeds)} seed(s) -> {run_dir}"
    )
    try:
        result = tune(spec, run_dir, args.jobs, args.ray, args.storage, log=lambda m: console.print(m, markup=False))
    except KeyboardInterrupt:
        print_error(f"interrupted; rerun the same command to continue the study in {run_dir}", label="")
        return INTERRUPTED
    table = Table(title=f"best trial {result.best_trial}: {result.best_value:g} mean successes")
    table.add_column("parameter")
    table.add_column("value", justify="right")
    for name, value in result.best_params.items():
        table.add_row(name, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)
    console.print(f"{result.finished} trials finished, {result.pruned} pruned; study in {run_dir}")
    console.print(f"tuned config: {result.tuned_config} (train with: unn train --config {result.tuned_config})")
    return 0


def cmd_evaluate(args: argparse.Namespace, console: Console) -> int:
    from unn.experiments.artifacts import load_policy

    policy, config = load_policy(args.run)
    presets = config.env.spec.preset_count(args.presets)
    spec = config.env.spec
    kwargs = config.env_kwargs() if args.change is None else spec.env_kwargs(config.env.robots, args.change)
    result = run_evaluation(console, args.run, config.env_id, policy, presets, **kwargs)
    console.print(summary_line(str(args.run) + change_label(spec, kwargs), result))
    if args.json:
        print(json.dumps(result.summary()))
    return 0


def cmd_compare(args: argparse.Namespace, console: Console) -> int:
    from unn.experiments.artifacts import load_policy

    loaded = [load_policy(run) for run in (args.first, args.second)]  # both, before the long evaluations
    tasks = [config.env.task for _, config in loaded]
    if tasks[0] != tasks[1]:
        raise ValueError(f"{args.first} is a {tasks[0]} run, {args.second} a {tasks[1]} run: compare runs of one task")
    presets = loaded[0][1].env.spec.preset_count(args.presets)
    results = []
    for run, (policy, config) in zip((args.first, args.second), loaded, strict=True):
        results.append(run_evaluation(console, run, config.env_id, policy, presets, **config.env_kwargs()))
    for run, result in zip((args.first, args.second), results, strict=True):
        console.print(summary_line(run, result))
    rows = [(f"{presets} presets", compare(*results))]
    console.print(comparison_table("episode-by-episode comparison", "first", "second", rows))
    return 0


def cmd_transfer(args: argparse.Namespace, console: Console) -> int:
    from unn.envs.tasks import task_of_env
    from unn.experiments.artifacts import check_online, load_policy, transfer_policy
    from unn.policy.notice import Notice

    if args.predict and not args.online:
        raise ValueError("--predict is a setting of the online bases: give --online too")
    check_online(args.bases, args.online, args.predict or "auto")
    notice = args.notice if args.task else Notice.load(args.notice)  # read once; checked by transfer_policy
    task = args.task or task_of_env(notice.signature.task_id)
    robots = args.robot or list(task.default_robots)
    arms = task.arms(robots)
    presets = task.preset_count(args.presets)
    bases = args.bases * len(arms) if len(args.bases) == 1 else args.bases
    if len(bases) != len(arms):
        raise ValueError(f"give one base type (or one for all) per robot: {len(arms)} robot(s), bases {args.bases}")
    kwargs = task.env_kwargs(arms, args.change or ())  # the change files, checked before any base is made
    policy = transfer_policy(
        notice,
        task.name,
        arms,
        bases,
        changes=args.change or (),
        online=args.online,
        predict=args.predict or "auto",
    )
    result = run_evaluation(console, f"{args.notice} on {robots}", task.env_id, policy, presets, **kwargs)
    kinds = "/".join(bases) + (" online" if args.online else "") + " bases"
    if args.online:
        kinds += f", predict {args.predict or 'auto'}"
    label = f"notice {args.notice} -> {robots}{change_label(task, kwargs)} ({kinds}, zero-shot)"
    console.print(summary_line(label, result))
    if args.against:
        native, config = load_policy(args.against)
        reference = run_evaluation(console, args.against, config.env_id, native, presets, **config.env_kwargs())
        console.print(summary_line(f"native {args.against}", reference))
        c = compare(reference, result)
        console.print(comparison_table("transfer vs native", "native", "transferred", [(str(robots), c)]))
    return 0


def cmd_adapt(args: argparse.Namespace, console: Console) -> int:
    from unn.algorithm.ppo import PPOConfig
    from unn.bases.files import BasesConfig
    from unn.experiments.adapt import FEASIBLE, TARGET, AdaptConfig, adapt

    out = args.out or f"runs/adapt_{Path(args.run).stem}_{'-'.join(Path(c).stem for c in args.change)}"
    config = AdaptConfig(
        run=args.run,
        change=tuple(args.change),
        robots=tuple(args.robot or ()),
        task=args.task.name if args.task else None,
        presets=args.presets,
        c_steps=args.c_steps,
        finetune_steps=args.finetune_steps,
        baseline_steps=args.baseline_steps,
        scratch_steps=args.scratch_steps,
        evaluations=args.evaluations,
        stop_at_target=args.stop_at_target,
        c_init=args.c_init,
        bases=BasesConfig(babble_samples=args.babble_samples),
        ppo=PPOConfig(num_steps=args.rollout),
        seed=args.seed,
        num_envs=args.num_envs,
    )
    result = adapt(config, out, log=lambda m: console.print(m, markup=False, highlight=False))
    target = "no target" if not result.target else f"target {result.target:g}"
    table = Table(title=f"{args.run} on the changed robot: successes on {args.presets} presets ({target})")
    share = f"{TARGET * 100:g} %"
    table.add_column("", no_wrap=True)
    for column in ("successes", "env steps", f"steps to {share}", "robot time", "wall time"):
        table.add_column(column, justify="right")
    for row in result.rows:
        reached = row["steps_to_target"] is not None
        table.add_row(
            row["method"],
            f"{row['successes']}/{row['episodes']}",
            str(row["env_steps"]),
            str(row["steps_to_target"]) if reached else "not reached",
            f"{row['robot_seconds_to_target']:.0f} s" if reached else "-",
            f"{row['wall_seconds_to_target']:.1f} s" if reached else "-",
        )
    console.print(table)
    if result.oracle:
        told, n = result.oracle["told"], result.oracle["episodes"]
        feasible = "feasible" if told >= FEASIBLE * n else "infeasible"
        console.print(
            f"oracle on the changed robot: {result.oracle['untold']}/{n} not told of the change, {told}/{n} told "
            f"({feasible}: the goals apply where the told oracle succeeds on >= {FEASIBLE:.0%})"
        )
    console.print(f"rows and curves: {result.path}; figure: {result.figure}")
    if args.json:
        print(json.dumps([{k: v for k, v in row.items() if k != "curve"} for row in result.rows]))
    return 0


def cmd_oracle(args: argparse.Namespace, console: Console) -> int:
    from unn.control import oracle_table
    from unn.control.reference import robot_groups

    task: TaskSpec = args.task
    robots = args.robots or (list(PRESET_NAMES) if task is CATCHER else list(task.default_robots))
    presets, groups = task.preset_count(args.presets), robot_groups(task, robots)
    for group in groups:  # fail early: the arms, the change, the oracle
        task.make_oracle(group, [args.change] * len(group) if args.change else ())
    gif = f"runs/oracle/{task.name}_oracle.gif" if args.gif is None else args.gif
    if gif:
        check_writable_file(gif, "GIF file")  # before the evaluation, not after it
    console.print(f"Evaluating the oracle, zero and random policies on {presets} {task.name} presets ...")
    rows = oracle_table(robots, presets=presets, num_envs=args.num_envs, change=args.change, task=task)
    title = f"{task.name}: successes on {presets} presets"
    columns = {"oracle": "oracle", "zero": "zero action", "random": "uniform random"}
    if args.change:
        title += f"; changed robots: {Path(args.change).name} (zero, random and the last two oracles)"
        columns = {"oracle": "oracle (unchanged)", "untold": "oracle (not told)", "told": "oracle (told)"} | {
            k: v for k, v in columns.items() if k != "oracle"
        }
    table = Table(title=title)
    for column in ("robot", *columns.values(), "oracle mean return"):
        table.add_column(column, justify="right")
    for row in rows:
        n = row["episodes"]
        cells = [f"{row[key]} ({row[key] / n:.1%})" for key in columns]
        table.add_row(row["robot"], *cells, f"{row['oracle_mean_return']:.1f}")
    console.print(table)
    if gif:
        first = groups[0]
        oracle = make_policy("oracle", task, list(first))
        out = record_episode(task.env_id, oracle, gif, **task.env_kwargs(first))
        console.print(f"wrote {out['path']} (oracle, {'+'.join(first)}, preset 0, held {out['held']} steps)")
    return 0


def cmd_render(args: argparse.Namespace, console: Console) -> int:
    if args.agent:
        from unn.experiments.artifacts import load_policy

        policy, config = load_policy(args.agent)
        env_id, kwargs, label = config.env_id, config.env_kwargs(), args.agent
    else:
        task = args.task
        robots = args.robot or list(task.default_robots)
        kwargs = task.env_kwargs(robots)
        policy, env_id, label = make_policy(args.policy, task, robots), task.env_id, f"{args.policy} {robots}"
    out = record_episode(env_id, policy, args.out, preset=args.preset, **kwargs)
    console.print(
        f"wrote {out['path']}: {label}, preset {args.preset}, {out['steps']} steps, "
        f"return {out['return']:.1f}, success {out['success']}"
    )
    return 0


def cmd_export(args: argparse.Namespace, console: Console) -> int:
    from unn.export.graph import export_run

    result = export_run(args.run, args.robot, args.onnx)
    inputs = ", ".join(f"{name} ({width})" for name, width in result.inputs.items())
    console.print(
        f"wrote {result.path}: the {result.kind} policy of {args.run} for {' + '.join(args.robot)}, "
        f"inputs {inputs} -> action ({result.n_actions}); onnxruntime matches the Python policy on "
        f"{result.checked} observations (max |difference| {result.max_difference:.1e})",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    return 0


def cmd_demo(args: argparse.Namespace, console: Console) -> int:
    from unn.experiments.demo import DemoConfig, run_demo

    run_demo(DemoConfig(out=args.out, steps=args.steps, presets=args.presets, seed=args.seed), console)
    return 0


def cmd_reproduce(args: argparse.Namespace, console: Console) -> int:
    import shlex
    from collections import Counter

    from unn.experiments.reproduce import JobFailed, out_folder, pending, report_finished, reproduce

    # The exact command line for the provenance file (None when called as a function: rebuilt there).
    command = shlex.join(["unn", *sys.argv[1:]]) if sys.argv[1:2] == ["reproduce"] else None

    def log(message: str) -> None:
        console.print(message, markup=False, highlight=False, soft_wrap=True)  # labels hold brackets

    if args.dry_run:
        jobs, todo = pending(args.target, args.preset, args.out, args.experiments)
        kinds = Counter(job.kind for job in todo)
        log(
            f"{args.target} ({args.preset}): {len(jobs)} job(s) in {out_folder(args.out, args.preset)}, "
            f"{len(jobs) - len(todo)} finished, {len(todo)} to run"
            + (f" ({', '.join(f'{n} {kind}' for kind, n in kinds.items())})" if todo else "")
        )
        for job in todo:
            log(f"  {job.label} ({job.folder})")
        return 0
    if args.finished:
        report_finished(args.target, args.preset, args.out, command, args.experiments, log)
        return 0
    try:
        reproduce(args.target, args.preset, args.out, args.workers, args.ray, command, args.experiments, log)
    except JobFailed as e:
        print_error(str(e))
        return FAULT
    return 0


# ---------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="unn", description="Universal Notice Network: transferable robot skills.")
    sub = parser.add_subparsers(dest="command", required=True)  # typed Any below: argparse keeps its class private
    for add in (
        _demo_parser,
        _train_parser,
        _tune_parser,
        _evaluate_parser,
        _compare_parser,
        _transfer_parser,
        _adapt_parser,
        _export_parser,
        _oracle_parser,
        _render_parser,
        _reproduce_parser,
    ):
        add(sub)
    for command in sub.choices.values():
        command.add_argument(
            "--threads",
            type=_whole(1, MAX_THREADS),
            default=1,
            help="torch threads of this process (default 1, fastest for small networks; 2-4 speed up wide ones "
            "on free cores; the numbers depend on it). Worker processes (--jobs, --workers) keep one each",
        )
    return parser


def _demo_parser(sub: Any) -> None:
    p = sub.add_parser("demo", help="the main job: notice on arm3, oracle and baseline beside it, transfer, C bases")
    p.add_argument("--out", default="runs/demo", help="folder for the runs, tables and GIF")
    p.add_argument("--steps", type=_steps, default=3_000_000, help="training budget of the notice and the baseline")
    p.add_argument(
        "--presets", type=_presets(CATCHER), default=CATCHER.n_presets, help="evaluate on catcher presets 0 .. N-1"
    )
    p.add_argument("--seed", type=_whole(0, MAX_SEED), default=0)
    p.set_defaults(func=cmd_demo)


def _train_parser(sub: Any) -> None:
    p = sub.add_parser(
        "train",
        help="train a notice, a baseline, C/D bases under a frozen notice, or a notice with C bases",
        description="Train one agent. Every field of a train config file is an option here and overrides the file.",
    )
    p.add_argument("--config", metavar="FILE", help="a train config TOML file (write one with --print-config)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config as TOML and exit")
    add_options(p, TrainConfig, "train", TRAIN_ALIASES, parsers=TRAIN_TYPES)
    p.add_argument("--run-dir", help="run folder (default runs/<task>_<agent>_<robots>_s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its last checkpoint")
    p.set_defaults(func=cmd_train)


def _tune_parser(sub: Any) -> None:
    from unn.experiments.tune import TuneConfig

    p = sub.add_parser(
        "tune",
        help="search PPO and network hyperparameters with Optuna (the same search for notice and baseline)",
        description="Tune the notice or the baseline: every trial trains the train config (--config and the "
        "train options) with the trial's hyperparameters; the result is a train config file.",
    )
    p.add_argument("--config", metavar="FILE", help="the train config TOML file the trials start from")
    add_options(p, TrainConfig, "train", TRAIN_ALIASES, exclude=TUNE_SETS, parsers=TRAIN_TYPES)
    add_options(p, TuneConfig, "tune")
    p.add_argument("--run-dir", help="study folder (default runs/tune_<task>_<agent>_<robots>); rerun to continue")
    p.add_argument("--jobs", type=_positive, default=1, help="trials run in parallel, as processes sharing the study")
    p.add_argument("--ray", metavar="ADDRESS", help="run the --jobs workers as Ray tasks: cluster ADDRESS or 'local'")
    p.add_argument("--storage", metavar="URL", help="an Optuna storage URL instead of the study folder's SQLite file")
    p.set_defaults(func=cmd_tune)


def _evaluate_parser(sub: Any) -> None:
    p = sub.add_parser("evaluate", help="evaluate a run's agent on the presets")
    p.add_argument("run", help="run folder")
    p.add_argument("--presets", type=_positive, help=ALL_PRESETS)
    p.add_argument("--json", action="store_true", help="also print the summary as JSON")
    p.add_argument("--change", nargs="+", metavar="FILE", help=CHANGE_HELP)
    p.set_defaults(func=cmd_evaluate)


def _compare_parser(sub: Any) -> None:
    p = sub.add_parser("compare", help="compare two runs' agents episode by episode (the paper's layout)")
    p.add_argument("first")
    p.add_argument("second")
    p.add_argument("--presets", type=_positive, help=ALL_PRESETS)
    p.set_defaults(func=cmd_compare)


def _transfer_parser(sub: Any) -> None:
    p = sub.add_parser("transfer", help="evaluate a notice zero-shot on other robot(s) through A or B bases")
    p.add_argument("notice", help="notice file (notice.pt)")
    p.add_argument("--task", type=_task, metavar="TASK", help=task_help("the notice's own"))
    p.add_argument("--robot", nargs="+", help="target robot(s) (default: the task's)")
    p.add_argument(
        "--bases", nargs="+", default=["A"], help="A, B, S (fitted from babbling on the robot) or a bases .pt file"
    )
    p.add_argument("--presets", type=_positive, help=ALL_PRESETS)
    p.add_argument("--against", help="a native run folder on the same robot(s) to compare with")
    p.add_argument("--change", nargs="+", metavar="FILE", help=CHANGE_HELP)
    p.add_argument(
        "--online",
        action="store_true",
        help="A output bases that learn each joint's response and the actuation delay while they run "
        "(unn.bases.online); what they learn carries over from one batch of presets to the next, as in a robot's life",
    )
    p.add_argument(
        "--predict",
        choices=list(PREDICT),
        help="with --online: who is given the state predicted across a learned delay (default auto): "
        + "; ".join(f"{k}: {v}" for k, v in PREDICT.items()),
    )
    p.set_defaults(func=cmd_transfer)


def _adapt_parser(sub: Any) -> None:
    p = sub.add_parser(
        "adapt",
        help="a deployed notice on a changed robot: its drop, and the cost of each way to recover",
        description="Measure a trained notice's successes before and after a robot change, then recover them "
        "on the changed robot by (a) self-supervised S bases fitted on babbling (no reward), (b) C output bases "
        "trained by PPO under the frozen notice, (c) the notice and C output bases fine-tuned together by PPO, "
        "(c') the notice alone fine-tuned by PPO through its deployed bases, (d) a "
        "baseline trained from scratch, (e) a notice trained from scratch. Each row reports the env steps, "
        "robot time and wall time to reach 95 % of the successes before the change. Writes adapt.json, "
        "recovery.png / .csv and every row's run folder in --out.",
    )
    p.add_argument("run", help="run folder of a trained notice, or a notice file (then --robot; A bases deployed)")
    p.add_argument("--change", nargs="+", required=True, metavar="FILE", help=CHANGE_HELP)
    p.add_argument("--robot", nargs="+", help="robot(s) a notice file is deployed on")
    p.add_argument("--task", type=_task, metavar="TASK", help="task of a notice file: " + task_help("the notice's own"))
    p.add_argument("--presets", type=_positive, default=200, help="evaluate on presets 0 .. N-1 (default 200)")
    p.add_argument("--c-steps", type=_steps, default=200_000, help="(b) env steps of the C bases' PPO (default 2e5)")
    p.add_argument("--finetune-steps", type=_steps, default=200_000, help="(c), (c') env steps of fine-tuning (2e5)")
    p.add_argument("--baseline-steps", type=_steps, default=3_000_000, help="(d) env steps of the baseline (3e6)")
    p.add_argument("--scratch-steps", type=_steps, default=3_000_000, help="(e) env steps of the new notice (3e6)")
    p.add_argument("--evaluations", type=_positive, default=20, help="evaluations during each of (b)-(e) (20)")
    p.add_argument(
        "--stop-at-target",
        action="store_true",
        help="stop (d) and (e), the runs from scratch, at their first evaluation at the target",
    )
    p.add_argument("--rollout", type=_positive, default=64, help="PPO rollout steps per env of (b)-(e)")
    p.add_argument("--babble-samples", type=_positive, default=32_768, help="(a) S bases: babbling transitions")
    p.add_argument(
        "--c-init",
        choices=C_INITS,
        default="A",
        help="(b), (c): C output bases start from a fit to the A output base (A, default) or the paper's forward_model",
    )
    p.add_argument("--num-envs", type=_positive, default=64, help="episodes simulated together")
    p.add_argument("--seed", type=_whole(0, MAX_SEED), default=0)
    p.add_argument("--out", help="output folder (default runs/adapt_<run>_<change>)")
    p.add_argument("--json", action="store_true", help="also print the rows (without their curves) as JSON")
    p.set_defaults(func=cmd_adapt)


def _export_parser(sub: Any) -> None:
    p = sub.add_parser(
        "export",
        help="write a run's deployed policy (bases + notice, or the baseline) as ONNX (not A output bases)",
    )
    p.add_argument("run", help="run folder")
    p.add_argument("--robot", nargs="+", required=True, help="the run's robot(s), in order: what the graph drives")
    p.add_argument("--onnx", required=True, metavar="FILE", help="the ONNX file to write")
    p.set_defaults(func=cmd_export)


def _oracle_parser(sub: Any) -> None:
    p = sub.add_parser("oracle", help="evaluate a task's scripted oracle (and zero/random policies) on its presets")
    p.add_argument("--task", type=_task, default=CATCHER, metavar="TASK", help=task_help())
    p.add_argument(
        "--robots",
        nargs="+",
        help="preset names or .toml arm files, in groups of the task's robot count (default: every preset arm "
        "for the catcher, the task's robots otherwise)",
    )
    p.add_argument("--presets", type=_positive, help="evaluate presets 0 .. N-1 (default: all of the task's)")
    p.add_argument("--num-envs", type=_positive, default=64, help="episodes simulated together")
    p.add_argument("--gif", help="write one oracle episode here ('' to skip; default runs/oracle/<task>_oracle.gif)")
    p.add_argument(
        "--change",
        metavar="FILE",
        help="a [change] TOML file applied to every robot: also the oracle on the changed robot, not told of the "
        "change and told of it (see unn.robots.changes)",
    )
    p.set_defaults(func=cmd_oracle)


def _render_parser(sub: Any) -> None:
    p = sub.add_parser("render", help="write one episode of an agent or a reference controller as a GIF")
    p.add_argument("--agent", help="run folder of a trained agent")
    p.add_argument("--task", type=_task, default=CATCHER, metavar="TASK", help=task_help())
    p.add_argument("--robot", nargs="+", help="robot(s): one for catcher, two for double-catcher (default: the task's)")
    p.add_argument("--policy", choices=POLICIES, default="oracle", help="reference controller when no --agent")
    p.add_argument("--preset", type=int, default=0)
    p.add_argument("--out", default="runs/episode.gif")
    p.set_defaults(func=cmd_render)


def _reproduce_parser(sub: Any) -> None:
    p = sub.add_parser("reproduce", help="the paper's tables and figures as resumable jobs (experiments/*.toml)")
    p.add_argument(
        "target",
        help="table1 .. table4, fig5, fig6, fig8, all (those seven), adapt, or a path to an experiment .toml file",
    )
    p.add_argument("--preset", choices=("quick", "full"), default="quick", help="budgets: quick (minutes) or full")
    p.add_argument("--out", help="output folder (default results/<preset>); finished jobs there are skipped")
    p.add_argument("--workers", type=_positive, default=2, help="local worker processes (1: run in this process)")
    p.add_argument("--ray", metavar="ADDRESS", help="run the jobs as Ray tasks: cluster ADDRESS, 'auto', or 'local'")
    p.add_argument("--experiments", help="folder of the target .toml files (default ./experiments)")
    only = p.add_mutually_exclusive_group()
    only.add_argument(
        "--dry-run", action="store_true", help="list the jobs not finished in --out yet; run and write nothing"
    )
    only.add_argument(
        "--finished",
        action="store_true",
        help="write the tables from the rows whose jobs have all finished in --out; run nothing (no --workers, --ray)",
    )
    p.set_defaults(func=cmd_reproduce)


MAX_THREADS = 256
CHANGE_HELP = "robot changes: a [change] TOML file per robot ('none' for an unchanged one); see unn.robots.changes"
TRAIN_ALIASES: dict[str, tuple[str, ...]] = {
    "env.change": ("--change",),
    "env.task": ("--task",),
    "env.robots": ("--robot",),
    "env.num_envs": ("--num-envs",),
    "bases.types": ("--bases",),
    "notice_path": ("--notice",),
    "total_steps": ("--steps",),
    "ppo.num_steps": ("--rollout",),
}
"""Short spellings of train-config options (the options of earlier versions)."""
TUNE_SETS = frozenset({"total_steps", "seed", "eval_presets", "eval_every"})
"""Train-config fields that `unn tune` sets for every trial (from its own options)."""


def _positive(text: str) -> int:
    """A positive whole number, written ``64`` or ``1e3``: not ``2.7``, ``inf`` or ``nan``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if not (math.isfinite(value) and value.is_integer() and value >= 1):
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return int(value)


def _whole(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse type: a whole number in ``low .. high`` (no upper bound when None)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if value < low or (high is not None and value > high):
            limit = f"a whole number >= {low}" if high is None else f"in {low} .. {high}"
            raise argparse.ArgumentTypeError(f"must be {limit}, got {text}")
        return value

    return parse


def _steps(text: str) -> int:
    """A training budget: a whole number of env steps, written ``3000000`` or ``3e6``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of env steps, got {text!r}") from None
    if not (math.isfinite(value) and value.is_integer() and 1 <= value <= MAX_TOTAL_STEPS):
        raise argparse.ArgumentTypeError(f"must be a whole number of env steps, 1 .. {MAX_TOTAL_STEPS:.0e}, got {text}")
    return int(value)


def _presets(task: TaskSpec) -> Callable[[str], int]:
    """An argparse type: a number of ``task``'s presets, 1 .. all of them."""

    def parse(text: str) -> int:
        try:
            return task.preset_count(_positive(text))
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    return parse


def _task(text: str) -> TaskSpec:
    """An argparse type: a registered task's name (the registry at the time the command is read)."""
    try:
        return get_task(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _task_name(text: str) -> str:
    return _task(text).name


ALL_PRESETS = "evaluate on presets 0 .. N-1 (default: all of the task's)"


def task_help(default: str = CATCHER.name) -> str:
    """The ``--task`` help: the tasks registered when the parser is built."""
    return f"a task of the registry (unn.envs.tasks): {', '.join(task_names())} (default: {default})"


TRAIN_TYPES = {
    "env.task": _task_name,
    "total_steps": _steps,
    "seed": _whole(0, MAX_SEED),
    "eval_presets": _whole(0),
    "env.num_envs": _positive,
    "ppo.num_steps": _positive,
}
"""Argparse types of train-config options checked as they are read (the config checks the rest)."""


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns its exit code (0, or `USAGE`, `FAULT`, `INTERRUPTED`)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from unn.experiments.processes import set_threads

    set_threads(args.threads)
    console = Console()

    def show_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
        print_error(str(message), label="warning: ")  # one line, not Python's two

    try:
        with warnings.catch_warnings():
            warnings.showwarning = show_warning
            return args.func(args, console)
    except (ValueError, FolderBusy) as e:  # a refused command: nothing was written
        print_error(str(e))
        return USAGE
    except OSError as e:
        print_error(os_error(e))
        return FAULT
    except KeyboardInterrupt:
        print_error("interrupted", label="")
        return INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
