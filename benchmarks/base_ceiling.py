"""How much of a successful policy survives being routed through an output base? The contract.

    python benchmarks/base_ceiling.py [--task catcher|double-catcher] [--robots arm3 ...]
                                      [--presets N] [--bases A B [B,A ...]]

A notice drives an arm only through its output base: it asks for a bar twist, and the base turns
it into joint speeds. This measures what that costs a policy known to succeed. The scripted
oracle of the task plays every preset, in one run:

* ``oracle``: its own joint-speed commands, straight to the env;
* ``through A`` / ``through B``: the same commands turned into the bar twist they would produce,
  ``J(q) qdot``, expressed as an instruction (divided by `INSTRUCTION_SCALE`) and sent through
  the A output base (`AnalyticalOutputBase`) or a B output base (a network of the Jacobian fitted to
  the model, inverted by A's solver: `unn.control.routing.ThroughOutputBases`); with ``--phases
  hold`` only the holding phase. ``B,A`` gives each robot its own type (here B for the first).

The oracle reacts to where the arm really is, so what survives is a lower bound of what the best
notice could do through that base. On redundant arms (4 joints and more) the oracle's approach
to the ball is a joint-space motion, and its null-space part is not in any twist: the routed
arm takes another path in joint space, and the oracle's joint-space commands, evaluated there,
ask for other twists. Prints successes, their ratio to the oracle's, and mean returns.
Issue 10's contract: A keeps >= 95 % of the oracle's successes on the catcher (arm3 ... arm6)
and >= 90 % on the double-catcher; B >= 90 %.
"""

from __future__ import annotations

import argparse

import torch

import unn  # noqa: F401  (registers the envs)
from unn.bases.analytical import AnalyticalOutputBase
from unn.bases.files import BasesConfig
from unn.bases.interface import OutputBase
from unn.bases.learned import JacobianOutputBase
from unn.control.routing import ThroughOutputBases
from unn.envs.tasks import CATCHER, get_task, task_names
from unn.evaluation import EvalResult, evaluate
from unn.robots.spec import ArmSpec


def output_base(
    kind: str, arm: ArmSpec, seed: int = 0, fit_steps: int = BasesConfig().jacobian_fit_steps
) -> OutputBase:
    if kind == "A":
        return AnalyticalOutputBase(arm)
    base = JacobianOutputBase(arm, generator=torch.Generator().manual_seed(seed))
    base.fit(steps=fit_steps, seed=seed)  # as make_bases fits it
    return base


def ceiling(
    task: str,
    robots: list[str],
    presets: int,
    kinds: list[str],
    num_envs: int = 50,
    phases: str = "all",
    fit_steps: int = BasesConfig().jacobian_fit_steps,
) -> dict[str, dict]:
    """Summaries of the oracle and of the oracle through each base kind in ``kinds``."""
    spec = get_task(task)
    arms = spec.arms(robots)
    env_id, env_kwargs = spec.env_id, spec.env_kwargs(arms)
    per_robot = {kind: robot_types(kind, len(arms)) for kind in kinds}  # refuse a bad --bases before any run
    out = {"oracle": _summary(evaluate(env_id, spec.make_oracle(arms), presets, num_envs=num_envs, **env_kwargs))}
    for kind in kinds:
        types = per_robot[kind]
        bases = [output_base(t, arm, fit_steps=fit_steps) for t, arm in zip(types, arms, strict=True)]
        for t, arm, base in zip(types, arms, bases, strict=True):
            if t == "B":  # the held-out error of its fitted Jacobian (`JacobianOutputBase.fit`)
                print(f"  B fit on {arm.name}: |M - J| / |J| median {base.fit_error['J_relative_median']:.4f}")
        policy = ThroughOutputBases(spec.make_oracle(arms), list(arms), bases, phases)
        out[kind] = _summary(evaluate(env_id, policy, presets, num_envs=num_envs, **env_kwargs))
    return out


def _summary(result: EvalResult) -> dict:
    """`EvalResult.summary` and how many episodes caught at all (held at least one step)."""
    return {**result.summary(), "caught": int((result.held > 0).sum())}


def robot_types(kind: str, n_robots: int) -> list[str]:
    """``A`` or ``B`` for every robot, or one type per robot (``B,A``)."""
    types = kind.split(",")
    if len(types) == 1:
        types *= n_robots
    if len(types) != n_robots or not set(types) <= {"A", "B"}:
        raise ValueError(f"--bases {kind}: A or B, or one of them per robot ({n_robots}), comma-separated")
    return types


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=task_names(), default=CATCHER.name)
    parser.add_argument("--robots", nargs="+", default=None, help="arm3 (catcher) or arm3 arm3 (double-catcher)")
    parser.add_argument("--presets", type=int, default=None, help="presets 0 .. N-1 (default: all of the task's)")
    parser.add_argument("--bases", nargs="+", default=["A"], help="A, B, or one per robot: B,A")
    parser.add_argument("--num-envs", type=int, default=50)
    parser.add_argument("--phases", choices=["all", "hold"], default="all", help="hold: route only the holding phase")
    parser.add_argument(
        "--fit-steps", type=int, default=BasesConfig().jacobian_fit_steps, help="B: fitting steps of the Jacobian"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    spec = get_task(args.task)
    robots = args.robots or list(spec.default_robots)
    presets = args.presets or spec.n_presets
    try:
        results = ceiling(args.task, robots, presets, args.bases, args.num_envs, args.phases, args.fit_steps)
    except ValueError as error:
        parser.error(str(error))
    oracle = results["oracle"]["successes"]
    print(f"{args.task} {' + '.join(robots)}, presets 0..{presets - 1}:")
    for label, summary in results.items():
        ratio = summary["successes"] / max(oracle, 1)
        print(
            f"  {'oracle' if label == 'oracle' else 'through ' + label:10s} {summary['successes']:5d} successes "
            f"({summary['success_rate']:6.1%}), {ratio:6.1%} of the oracle's, "
            f"mean return {summary['mean_return']:8.1f}, {summary['caught']} caught (held at least one step)"
        )


if __name__ == "__main__":
    main()
