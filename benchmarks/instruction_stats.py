"""How a notice instructs its arms: size, step-to-step change and saturation of its instructions.

A notice that sends bang-bang instructions (saturated, flipping sign from one step to the next) can
still succeed on the arm it was trained on, whose base carries such commands crisply, and then fail
on another arm (issue 10). This runs notices zero-shot through A bases on the first presets and
prints, per phase (the first ``--hold-after`` steps, then the rest), the mean |u| and |u_t - u_(t-1)|
per instruction entry (units of the instruction range) and the share of steps whose instruction is
outside [-1, 1] in some entry (the base then scales it down as a whole), and the mean |u - e| between
the instruction and what the arm's joint commands really make of it (`ModularPolicy.executed`): a
large gap means the arm is asked for what it cannot do (past its reach), where changing the
instruction changes nothing.

    python benchmarks/instruction_stats.py pretrained/catcher_arm3_A_s0.pt RUN/notice.pt --robot arm3
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import unn  # noqa: F401  (registers the envs)
from unn.envs.tasks import get_task
from unn.evaluation import Step, evaluate
from unn.experiments.artifacts import transfer_policy


def instruction_stats(notice: str, task: str, robots: list[str], presets: int, hold_after: int) -> dict:
    spec = get_task(task)
    policy = transfer_policy(notice, task, robots, ["A"] * len(robots))
    phases: dict[str, list[np.ndarray]] = {"approach": [], "hold": []}
    previous = np.zeros(0)  # the instruction of the step before, in this batch

    def watch(step: Step) -> None:
        nonlocal previous
        with torch.no_grad():
            mean = policy.distribution(policy.normalize(policy.trained_inputs(step.obs))).mean
            u, executed = mean.numpy(), policy.executed(step.obs, mean).numpy()
        if step.t > 0:
            saturated = np.abs(u).max(-1, keepdims=True) > 1.0
            rows = np.c_[np.abs(u), np.abs(u - previous), np.abs(u - executed), saturated][step.live]
            phases["approach" if step.t < hold_after else "hold"].append(rows)
        previous = u

    result = evaluate(spec.env_id, policy, presets, num_envs=presets, watch=watch, **spec.env_kwargs(robots))
    width = previous.shape[-1]
    out: dict = {"successes": int(result.success.sum())}
    for phase, rows in phases.items():
        r = np.concatenate(rows)
        u, du, gap = (r[:, i * width : (i + 1) * width].mean(0) for i in range(3))
        out[phase] = {"u": u, "du": du, "gap": gap, "saturated": r[:, -1].mean()}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("notices", nargs="+", help="notice files (notice.pt)")
    parser.add_argument("--task", default="catcher")
    parser.add_argument("--robot", nargs="+", default=None, help="the arm(s) it instructs (default: the task's)")
    parser.add_argument("--presets", type=int, default=100)
    parser.add_argument("--hold-after", type=int, default=100, help="steps of the approach phase")
    args = parser.parse_args()
    torch.set_num_threads(1)
    robots = args.robot or list(get_task(args.task).default_robots)
    head = f"{args.task} on {' '.join(robots)}, presets 0..{args.presets - 1}"
    print(f"{head}; |u|, |du|, |u-e| per entry, saturated share")
    for notice in args.notices:
        s = instruction_stats(notice, args.task, robots, args.presets, args.hold_after)
        line = [f"{notice}: {s['successes']}/{args.presets} successes"]
        for phase in ("approach", "hold"):
            p = s[phase]
            line.append(
                f"{phase}: |u| {np.round(p['u'], 2)} |du| {np.round(p['du'], 2)} |u-e| {np.round(p['gap'], 2)} "
                f"saturated {p['saturated']:.2f}"
            )
        print("\n  ".join(line), flush=True)


if __name__ == "__main__":
    main()
