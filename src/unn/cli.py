"""The ``unn`` command line: evaluate controllers on the presets and render episodes.

    unn oracle [--robots arm3 arm4 arm5 arm6] [--presets 2000] [--gif runs/oracle/catcher.gif]
    unn render --policy oracle --robot arm5 --preset 3 --out episode.gif
"""

from __future__ import annotations

import argparse
import sys

from rich.console import Console
from rich.table import Table

from unn.envs import CATCHER_ID, DOUBLE_CATCHER_ID
from unn.envs.presets import CATCHER_PRESETS
from unn.evaluation import RandomPolicy, ZeroPolicy, record_episode
from unn.robots.spec import PRESET_NAMES, resolve_arm

TASKS = {"catcher": CATCHER_ID, "double-catcher": DOUBLE_CATCHER_ID}
POLICIES = ("oracle", "zero", "random")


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


def env_kwargs(task: str, robots: list[str]) -> dict:
    if task == "catcher":
        if len(robots) != 1:
            raise ValueError(f"the catcher takes one robot, got {robots}")
        return {"robot": robots[0]}
    if len(robots) != 2:
        raise ValueError(f"the double-catcher takes two robots, got {robots}")
    return {"robots": tuple(robots)}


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
    robots = args.robot or (["arm3"] if args.task == "catcher" else ["arm3", "arm3"])
    kwargs = env_kwargs(args.task, robots)
    policy = make_policy(args.policy, args.task, robots)
    out = record_episode(TASKS[args.task], policy, args.out, preset=args.preset, **kwargs)
    console.print(
        f"wrote {out['path']}: {args.policy} on {args.task} {robots}, preset {args.preset}, "
        f"{out['steps']} steps, return {out['return']:.1f}, success {out['success']}"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="unn", description="Universal Notice Network: transferable robot skills.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("oracle", help="evaluate the scripted oracle (and zero/random policies) on the catcher presets")
    p.add_argument("--robots", nargs="+", default=list(PRESET_NAMES), help="preset names or .toml arm files")
    p.add_argument("--presets", type=_presets, default=CATCHER_PRESETS, help="evaluate presets 0 .. N-1")
    p.add_argument("--num-envs", type=_positive, default=64, help="episodes simulated together")
    p.add_argument("--gif", default="runs/oracle/catcher_oracle.gif", help="write one oracle episode here ('' to skip)")
    p.set_defaults(func=cmd_oracle)

    p = sub.add_parser("render", help="write one episode of a controller as a GIF")
    p.add_argument("--task", choices=sorted(TASKS), default="catcher")
    p.add_argument("--robot", nargs="+", help="robot(s): one for catcher, two for double-catcher")
    p.add_argument("--policy", choices=POLICIES, default="oracle")
    p.add_argument("--preset", type=int, default=0)
    p.add_argument("--out", default="runs/episode.gif")
    p.set_defaults(func=cmd_render)
    return parser


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _presets(text: str) -> int:
    value = _positive(text)
    if value > CATCHER_PRESETS:
        raise argparse.ArgumentTypeError(f"there are {CATCHER_PRESETS} presets, got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console = Console()
    try:
        return args.func(args, console)
    except ValueError as e:
        console.print(f"[red]error:[/red] {e}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
