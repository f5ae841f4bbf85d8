"""The ``unn`` command line: evaluate controllers on the presets and render episodes.

unn oracle [--robots arm3 arm4 arm5 arm6] [--presets 2000] [--gif runs/oracle/catcher.gif]
unn render --policy oracle --robot arm5 --preset 3 --out episode.gif
unn export runs/notice_arm3 --robot arm3 --onnx policy.onnx
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from unn.envs import CATCHER_ID, DOUBLE_CATCHER_ID
from unn.envs.presets import CATCHER_PRESETS
from unn.evaluation import EvalResult, RandomPolicy, ZeroPolicy, compare, evaluate, record_episode
from unn.robots.spec import PRESET_NAMES, resolve_arm
from unn.ui import progress_bar

TASKS = {"catcher": CATCHER_ID, "double-catcher": DOUBLE_CATCHER_ID}
POLICIES = ("oracle", "zero", "random")


# ---------------------------------------------------------------------- helpers
def make_policy(name: str, task: str, robots: list[str]):
    """A reference controller by name, for the given task and robot(s)."""
    if name == "zero":
        return ZeroPolicy()
    if name == "random":
        return RandomPolicy(seed=0)
    if task == "catcher":
        from unn.control import CatcherOracle

        return CatcherOracle(robots[0])
    from unn.control.double_oracle import DoubleCatcherOracle

    return DoubleCatcherOracle(tuple(robots))


def run_evaluation(console: Console, label: str, env_id: str, policy, presets: int, **kwargs) -> EvalResult:
    with progress_bar(console) as bar:
        job = bar.add_task(f"evaluating {label}", total=presets)
        result = evaluate(env_id, policy, presets, progress=lambda done: bar.update(job, completed=done), **kwargs)
    return result


def comparison_table(title: str, first: str, second: str, rows: list[tuple[str, dict]]) -> Table:
    """The paper's layout: common success / common fail / success of only one, of only the other."""
    table = Table(title=title)
    for column in ("config", "common success", "common fail", f"success {first} only", f"success {second} only"):
        table.add_column(column, justify="right")
    for name, c in rows:
        table.add_row(name, *(str(c[k]) for k in ("common_success", "common_fail", "only_first", "only_second")))
    return table


def summary_line(name: str, result: EvalResult) -> str:
    s = result.summary()
    rate, mean = s["success_rate"], s["mean_return"]
    return f"{name}: {s['successes']}/{s['episodes']} successes ({rate:.1%}), mean return {mean:.1f}"


# ---------------------------------------------------------------------- commands
def cmd_train(args: argparse.Namespace, console: Console) -> int:
    from unn.algorithm.ppo import PPOConfig
    from unn.experiments.train import TrainConfig, train

    config = TrainConfig(
        task=args.task,
        robots=tuple(args.robot or (["arm3"] if args.task == "catcher" else ["arm3", "arm3"])),
        agent=args.agent,
        bases=tuple(args.bases),
        notice_path=args.notice,
        total_steps=int(args.steps),
        num_envs=args.num_envs,
        seed=args.seed,
        eval_presets=args.eval_presets,
        ppo=PPOConfig(num_steps=args.rollout),
    )
    run_dir = Path(args.run_dir or f"runs/{config.task}_{config.agent}_{'-'.join(config.robots)}_s{config.seed}")
    console.print(
        f"training {config.agent} on {config.task} {list(config.robots)} for {config.total_steps} steps -> {run_dir}"
    )
    with progress_bar(console) as bar:
        job = bar.add_task("training", total=config.total_steps)
        result = train(config, run_dir, resume=args.resume, progress=lambda s, t: bar.update(job, completed=s, total=t))
    console.print(
        f"trained {result.global_step} steps in {result.seconds:.0f} s "
        f"({result.global_step / max(result.seconds, 1e-9):.0f} steps/s)"
    )
    if result.eval:
        e = result.eval
        console.print(
            f"presets: {e['successes']}/{e['episodes']} successes ({e['success_rate']:.1%}), "
            f"mean return {e['mean_return']:.1f}"
        )
    console.print(f"run folder: {run_dir}")
    return 0


def cmd_evaluate(args: argparse.Namespace, console: Console) -> int:
    from unn.experiments.artifacts import load_policy

    policy, config = load_policy(args.run)
    result = run_evaluation(console, args.run, config.env_id, policy, args.presets, **config.env_kwargs())
    console.print(summary_line(str(args.run), result))
    if args.json:
        print(json.dumps(result.summary()))
    return 0


def cmd_compare(args: argparse.Namespace, console: Console) -> int:
    from unn.experiments.artifacts import load_policy

    results = []
    for run in (args.first, args.second):
        policy, config = load_policy(run)
        results.append(run_evaluation(console, run, config.env_id, policy, args.presets, **config.env_kwargs()))
    for run, result in zip((args.first, args.second), results, strict=True):
        console.print(summary_line(run, result))
    rows = [(f"{args.presets} presets", compare(*results))]
    console.print(comparison_table("episode-by-episode comparison", "first", "second", rows))
    return 0


def cmd_transfer(args: argparse.Namespace, console: Console) -> int:
    from unn.experiments.artifacts import load_policy, transfer_policy
    from unn.experiments.train import task_env_kwargs

    robots = args.robot or (["arm3"] if args.task == "catcher" else ["arm3", "arm3"])
    kwargs = task_env_kwargs(args.task, robots)
    arms = [kwargs["robot"]] if args.task == "catcher" else list(kwargs["robots"])
    bases = args.bases * len(arms) if len(args.bases) == 1 else args.bases
    policy = transfer_policy(args.notice, args.task, arms, bases)
    result = run_evaluation(console, f"{args.notice} on {robots}", TASKS[args.task], policy, args.presets, **kwargs)
    console.print(summary_line(f"notice {args.notice} -> {robots} ({'/'.join(bases)} bases, zero-shot)", result))
    if args.against:
        native, config = load_policy(args.against)
        reference = run_evaluation(console, args.against, config.env_id, native, args.presets, **config.env_kwargs())
        console.print(summary_line(f"native {args.against}", reference))
        c = compare(reference, result)
        console.print(comparison_table("transfer vs native", "native", "transferred", [(str(robots), c)]))
    return 0


def cmd_oracle(args: argparse.Namespace, console: Console) -> int:
    from unn.control.oracle import oracle_table

    for robot in args.robots:
        resolve_arm(robot)  # fail early, with the arm's own message
    console.print(f"Evaluating the oracle, zero and random policies on {args.presets} catcher presets ...")
    rows = oracle_table(tuple(args.robots), presets=args.presets, num_envs=args.num_envs)
    table = Table(title=f"catcher: successes on {args.presets} presets (ball held > 450 of 500 steps)")
    for column in ("robot", "oracle", "zero action", "uniform random", "oracle mean return"):
        table.add_column(column, justify="right")
    for row in rows:
        n = row["episodes"]
        table.add_row(
            row["robot"],
            f"{row['oracle']} ({row['oracle'] / n:.1%})",
            f"{row['zero']} ({row['zero'] / n:.1%})",
            f"{row['random']} ({row['random'] / n:.1%})",
            f"{row['oracle_mean_return']:.1f}",
        )
    console.print(table)
    if args.gif:
        oracle = make_policy("oracle", "catcher", args.robots[:1])
        out = record_episode(CATCHER_ID, oracle, args.gif, robot=args.robots[0])
        console.print(f"wrote {out['path']} (oracle, {args.robots[0]}, preset 0, held {out['held']} steps)")
    return 0


def cmd_render(args: argparse.Namespace, console: Console) -> int:
    if args.agent:
        from unn.experiments.artifacts import load_policy

        policy, config = load_policy(args.agent)
        env_id, kwargs, label = config.env_id, config.env_kwargs(), args.agent
    else:
        from unn.experiments.train import task_env_kwargs

        robots = args.robot or (["arm3"] if args.task == "catcher" else ["arm3", "arm3"])
        kwargs = task_env_kwargs(args.task, robots)
        policy, env_id, label = make_policy(args.policy, args.task, robots), TASKS[args.task], f"{args.policy} {robots}"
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

    run_demo(DemoConfig(out=args.out, steps=int(args.steps), presets=args.presets, seed=args.seed), console)
    return 0


def cmd_reproduce(args: argparse.Namespace, console: Console) -> int:
    import shlex

    from rich.markup import escape

    from unn.experiments.reproduce import JobFailed, reproduce

    # The exact command line for the provenance file (None when called as a function: rebuilt there).
    command = shlex.join(["unn", *sys.argv[1:]]) if sys.argv[1:2] == ["reproduce"] else None

    def log(message: str) -> None:
        console.print(message, markup=False, highlight=False, soft_wrap=True)  # labels hold brackets

    try:
        reproduce(args.target, args.preset, args.out, args.workers, args.ray, command, args.experiments, log)
    except JobFailed as e:
        console.print(f"[red]error:[/red] {escape(str(e))}")
        return 1
    return 0


# ---------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="unn", description="Universal Notice Network: transferable robot skills.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="the main job: notice on arm3, oracle and baseline beside it, transfer, C bases")
    p.add_argument("--out", default="runs/demo", help="folder for the runs, tables and GIF")
    p.add_argument("--steps", type=float, default=3e6, help="training budget of the notice and the baseline")
    p.add_argument("--presets", type=_presets, default=CATCHER_PRESETS, help="evaluate on presets 0 .. N-1")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("train", help="train a notice, a baseline, or C/D bases under a frozen notice")
    p.add_argument("--task", choices=sorted(TASKS), default="catcher")
    p.add_argument("--robot", nargs="+", help="robot(s): one for catcher, two for double-catcher (default arm3)")
    p.add_argument("--agent", choices=("notice", "baseline", "bases"), default="notice")
    p.add_argument("--bases", nargs="+", default=["A"], help="base type per robot: A/B (notice), C/D (bases)")
    p.add_argument("--notice", help="frozen notice file, for --agent bases")
    p.add_argument("--steps", type=float, default=3e6, help="training budget in env steps")
    p.add_argument("--rollout", type=_positive, default=64, help="rollout length per env")
    p.add_argument("--num-envs", type=_positive, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-presets", type=int, default=CATCHER_PRESETS, help="evaluate on presets 0 .. N-1 at the end")
    p.add_argument("--run-dir", help="run folder (default runs/<task>_<agent>_<robots>_s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its last checkpoint")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="evaluate a run's agent on the presets")
    p.add_argument("run", help="run folder")
    p.add_argument("--presets", type=_presets, default=CATCHER_PRESETS)
    p.add_argument("--json", action="store_true", help="also print the summary as JSON")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("compare", help="compare two runs' agents episode by episode (the paper's layout)")
    p.add_argument("first")
    p.add_argument("second")
    p.add_argument("--presets", type=_presets, default=CATCHER_PRESETS)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("transfer", help="evaluate a notice zero-shot on other robot(s) through A or B bases")
    p.add_argument("notice", help="notice file (notice.pt)")
    p.add_argument("--task", choices=sorted(TASKS), default="catcher")
    p.add_argument("--robot", nargs="+", help="target robot(s)")
    p.add_argument("--bases", nargs="+", default=["A"], help="A, B or a bases .pt file, per robot")
    p.add_argument("--presets", type=_presets, default=CATCHER_PRESETS)
    p.add_argument("--against", help="a native run folder on the same robot(s) to compare with")
    p.set_defaults(func=cmd_transfer)

    p = sub.add_parser("export", help="write a run's deployed policy (bases + notice, or the baseline) as ONNX")
    p.add_argument("run", help="run folder")
    p.add_argument("--robot", nargs="+", required=True, help="the run's robot(s), in order: what the graph drives")
    p.add_argument("--onnx", required=True, metavar="FILE", help="the ONNX file to write")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("oracle", help="evaluate the scripted oracle (and zero/random policies) on the catcher presets")
    p.add_argument("--robots", nargs="+", default=list(PRESET_NAMES), help="preset names or .toml arm files")
    p.add_argument("--presets", type=_presets, default=CATCHER_PRESETS, help="evaluate presets 0 .. N-1")
    p.add_argument("--num-envs", type=_positive, default=64, help="episodes simulated together")
    p.add_argument("--gif", default="runs/oracle/catcher_oracle.gif", help="write one oracle episode here ('' to skip)")
    p.set_defaults(func=cmd_oracle)

    p = sub.add_parser("render", help="write one episode of an agent or a reference controller as a GIF")
    p.add_argument("--agent", help="run folder of a trained agent")
    p.add_argument("--task", choices=sorted(TASKS), default="catcher")
    p.add_argument("--robot", nargs="+", help="robot(s): one for catcher, two for double-catcher")
    p.add_argument("--policy", choices=POLICIES, default="oracle", help="reference controller when no --agent")
    p.add_argument("--preset", type=int, default=0)
    p.add_argument("--out", default="runs/episode.gif")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("reproduce", help="the paper's tables and figures as resumable jobs (experiments/*.toml)")
    p.add_argument("target", help="table1 .. table4, fig5, fig6, fig8, all, or a path to an experiment .toml file")
    p.add_argument("--preset", choices=("quick", "full"), default="quick", help="budgets: quick (minutes) or full")
    p.add_argument("--out", help="output folder (default results/<preset>); finished jobs there are skipped")
    p.add_argument("--workers", type=_positive, default=2, help="local worker processes (1: run in this process)")
    p.add_argument("--ray", metavar="ADDRESS", help="run the jobs as Ray tasks: cluster ADDRESS, 'auto', or 'local'")
    p.add_argument("--experiments", help="folder of the target .toml files (default ./experiments)")
    p.set_defaults(func=cmd_reproduce)
    return parser


def _positive(text: str) -> int:
    try:
        value = int(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _presets(text: str) -> int:
    value = _positive(text)
    if value > CATCHER_PRESETS:
        raise argparse.ArgumentTypeError(f"there are at most {CATCHER_PRESETS} presets, got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)  # measured: single-threaded torch is fastest for these small networks
    console = Console()
    try:
        return args.func(args, console)
    except ValueError as e:
        console.print(f"[red]error:[/red] {e}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
