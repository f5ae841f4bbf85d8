"""How much of a successful policy survives being routed through the A output base?

    python benchmarks/base_ceiling.py [--task catcher|double-catcher] [--robots arm3 ...]
                                      [--presets 400] [--dampings 0.3 0.05 0.01]

A notice drives an arm only through its output base: it asks for a bar twist, and the A output
base turns that into joint speeds (damped-least-squares IK with damping ``lambda``, joint-limit
avoidance, joint-speed and joint-acceleration limits). This script measures what that costs a
policy known to succeed. The scripted oracle of the task plays every preset twice, in one run:

* ``oracle``: its own joint-speed commands, straight to the env;
* ``through A``: the same commands turned into the bar twist they would produce,
  ``J(q) qdot``, expressed as an instruction (clipped to [-1, 1] at the instruction scale) and
  sent through an `AnalyticalOutputBase`, once per damping in ``--dampings`` (first, the
  library's default `IK_DAMPING`), then with the smallest damping and no acceleration limit, and
  last with a 4x wider instruction range as well (the notice's instructions are clipped to
  [-1, 1] of `INSTRUCTION_SCALE`: 2 m/s, 2 m/s, 4 rad/s).

The oracle plans for its own joint-space motions and reacts to where the arm really is, so its
routed success is a lower bound of what the best notice could do through that base, not an
upper one; the gap between the two lines says how far the base bends the motions a good policy
makes. Prints success rates and mean episode returns.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import unn  # noqa: F401  (registers the envs)
from unn.bases.analytical import IK_DAMPING, MAX_JOINT_ACCELERATION, AnalyticalOutputBase
from unn.bases.interface import INSTRUCTION_SCALE
from unn.control import CatcherOracle
from unn.control.double_oracle import DoubleCatcherOracle
from unn.evaluation import evaluate
from unn.experiments.train import TASK_IDS, task_env_kwargs
from unn.robots.kinematics import bar_jacobian
from unn.robots.spec import ArmSpec


class ThroughOutputBases:
    """The oracle's joint commands re-expressed as bar-twist instructions for A output bases."""

    def __init__(
        self, oracle, arms: list[ArmSpec], damping: float, max_acceleration: float, range_factor: float = 1.0
    ) -> None:
        self.oracle = oracle
        self.arms = arms
        self.scale = np.asarray(INSTRUCTION_SCALE) * range_factor  # an instruction of 1 asks for this twist
        self.bases = [AnalyticalOutputBase(arm, damping, max_acceleration, tuple(self.scale)) for arm in arms]

    def reset(self, worlds: np.ndarray) -> None:
        self.oracle.reset(worlds)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        commands = self.oracle.act(obs).astype(np.float64)
        keys = ["robot"] if len(self.arms) == 1 else [f"robot_{k}" for k in range(len(self.arms))]
        actions, start = [], 0
        for arm, base, key in zip(self.arms, self.bases, keys, strict=True):
            n = arm.n_joints
            q = obs[key][:, :n].astype(np.float64)
            twist = np.einsum("bij,bj->bi", bar_jacobian(arm, q), commands[:, start : start + n] * arm.max_joint_speed)
            instruction = np.clip(twist / self.scale, -1.0, 1.0)
            actions.append(base.joint_actions(instruction, obs[key]))
            start += n
        return np.concatenate(actions, axis=-1).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=["catcher", "double-catcher"], default="catcher")
    parser.add_argument("--robots", nargs="+", default=None, help="arm3 (catcher) or arm3 arm3 (double-catcher)")
    parser.add_argument("--presets", type=int, default=400, help="evaluate on presets 0 .. N-1")
    parser.add_argument("--dampings", type=float, nargs="+", default=[IK_DAMPING, 0.05, 0.01])
    parser.add_argument("--num-envs", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(1)
    double = args.task == "double-catcher"
    names = args.robots or (["arm3", "arm3"] if double else ["arm3"])
    try:
        env_kwargs = task_env_kwargs(args.task, names)
    except ValueError as error:
        parser.error(f"--robots: {error}")
    arms = list(env_kwargs["robots"]) if double else [env_kwargs["robot"]]
    env_id = TASK_IDS[args.task]

    def oracle():
        return DoubleCatcherOracle(tuple(arms)) if double else CatcherOracle(arms[0])

    def report(label: str, policy) -> None:
        summary = evaluate(env_id, policy, args.presets, num_envs=args.num_envs, **env_kwargs).summary()
        print(f"  {label:66s} success {summary['success_rate']:6.1%}   mean return {summary['mean_return']:8.1f}")

    print(f"{args.task} {' + '.join(names)}, presets 0..{args.presets - 1}:")
    report("oracle, its own joint commands", oracle())
    for damping in args.dampings:
        label = f"through A: damping {damping:g}, acceleration limit {MAX_JOINT_ACCELERATION:g} rad/s^2"
        report(label, ThroughOutputBases(oracle(), arms, damping, MAX_JOINT_ACCELERATION))
    smallest = min(args.dampings)
    report(f"through A: damping {smallest:g}, no acceleration limit", ThroughOutputBases(oracle(), arms, smallest, 1e9))
    report(
        f"through A: damping {smallest:g}, no acceleration limit, 4x twist range",
        ThroughOutputBases(oracle(), arms, smallest, 1e9, range_factor=4.0),
    )


if __name__ == "__main__":
    main()
