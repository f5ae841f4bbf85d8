"""Does a notice learn better through a less damped A output base? A pilot, one seed per setting.

    python benchmarks/a_base_pilot.py [--task catcher|double-catcher] [--robots arm3 ...]
                                      [--steps 3e6] [--seed 0] [--damping 0.3 0.05]
                                      [--range-factor 1] [--reach-features] [--ent-coef 0]
                                      [--transfer arm4 arm5 arm6]

`benchmarks/base_ceiling.py` shows that the A output base bends the motions of the scripted
oracle, most of all through its IK damping (`IK_DAMPING` = 0.3). This trains a notice through A
bases whose output base uses another damping (and optionally a wider instruction range:
an instruction of 1 then asks for ``range_factor`` times `INSTRUCTION_SCALE`), with the same PPO
and budget as `unn train`, and evaluates it on the presets (2000 catcher, 1500 double-catcher);
on the catcher it also moves the notice zero-shot to the ``--transfer`` arms through A bases of
the same damping. One line per damping. Only this script builds such bases: the library's A
bases, and every result in results/, use the defaults.

``--reach-features`` tests another suspect: the notice sees each arm only through its bar's
pose and twist, not how much room the arm has left (the baseline sees the joint angles). It
appends two robot-agnostic numbers to every arm's s'_i (`ReachInputBase`): the smallest margin
of any joint to its nearer limit, as a fraction of half that joint's range (1 in the middle of
every range, 0 at a limit), and the manipulability sqrt(det(J J^T)) of the bar pose over the
squared reach (0 at a singularity).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import gymnasium as gym
import numpy as np
import torch

import unn  # noqa: F401  (registers the envs)
from unn.algorithm.ppo import PPO, PPOConfig
from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.bases.interface import FEATURES, INSTRUCTION_SCALE, split_robot_obs
from unn.evaluation import evaluate
from unn.experiments.train import TASK_IDS, signature_for, task_env_kwargs
from unn.policy.agents import ModularPolicy, NoticeAgent
from unn.policy.notice import Notice
from unn.robots.kinematics import bar_jacobian, joint_limits
from unn.robots.spec import ArmSpec, resolve_arm

REACH_FEATURES = (*FEATURES, "joint_margin", "manipulability")


class ReachInputBase(AnalyticalInputBase):
    """A's features plus how much room the arm has left: see the module docstring."""

    def features(self, robot_obs: np.ndarray) -> np.ndarray:
        q, _ = split_robot_obs(robot_obs, self.arm.n_joints)
        lower, upper = joint_limits(self.arm)
        margin = (np.minimum(q - lower, upper - q) / ((upper - lower) / 2)).min(axis=-1)
        jac = bar_jacobian(self.arm, q)
        manipulability = np.sqrt(np.abs(np.linalg.det(jac @ np.swapaxes(jac, -1, -2)))) / self.arm.reach**2
        return np.concatenate([super().features(robot_obs), margin[..., None], manipulability[..., None]], -1)


def output_bases(arms: list[ArmSpec], damping: float, range_factor: float) -> list[AnalyticalOutputBase]:
    scale = tuple(np.asarray(INSTRUCTION_SCALE) * range_factor)
    return [AnalyticalOutputBase(arm, damping=damping, scale=scale) for arm in arms]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=["catcher", "double-catcher"], default="catcher")
    parser.add_argument("--robots", nargs="+", default=None)
    parser.add_argument("--steps", type=float, default=3e6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--damping", type=float, nargs="+", default=[0.3, 0.05])
    parser.add_argument("--range-factor", type=float, default=1.0)
    parser.add_argument("--reach-features", action="store_true", help="append ReachInputBase's two features")
    parser.add_argument("--ent-coef", type=float, default=0.0, help="PPO's entropy bonus (unn train: 0)")
    parser.add_argument("--transfer", nargs="*", default=["arm4", "arm5", "arm6"], help="catcher only")
    parser.add_argument("--num-envs", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(1)
    double = args.task == "double-catcher"
    try:
        kwargs = task_env_kwargs(args.task, args.robots or (["arm3", "arm3"] if double else ["arm3"]))
    except ValueError as error:
        parser.error(f"--robots: {error}")
    arms = list(kwargs["robots"]) if double else [kwargs["robot"]]
    env_id, presets = TASK_IDS[args.task], (1500 if double else 2000)

    for damping in args.damping:
        torch.manual_seed(args.seed)
        env = gym.make_vec(
            env_id,
            num_envs=args.num_envs,
            vectorization_mode="vector_entry_point",
            autoreset_mode="SameStep",
            **kwargs,
        )
        n_obs = sum(int(np.prod(space.shape)) for space in env.single_observation_space.values())
        input_base = ReachInputBase if args.reach_features else AnalyticalInputBase
        inputs = [input_base(arm) for arm in arms]
        signature = signature_for(env, env_id)
        if args.reach_features:
            signature = dataclasses.replace(signature, features=REACH_FEATURES)
        agent = NoticeAgent(Notice(signature), inputs, output_bases(arms, damping, args.range_factor), n_obs)
        ppo = PPO(agent, env, PPOConfig(ent_coef=args.ent_coef), int(args.steps), args.seed)
        start = time.perf_counter()
        while ppo.iteration < ppo.iterations:
            ppo.iterate()
        seconds = time.perf_counter() - start
        env.close()
        policy = ModularPolicy(agent.notice, agent.inputs, agent.outputs)
        result = evaluate(env_id, policy, presets, num_envs=args.num_envs, **kwargs).summary()
        line = (
            f"damping {damping:g}, range x{args.range_factor:g}, "
            f"{'reach features, ' * args.reach_features}entropy bonus {args.ent_coef:g}, "
            f"{args.task} {'+'.join(a.name for a in arms)}, "
            f"seed {args.seed}, {ppo.global_step} steps ({seconds:.0f} s): {result['successes']}/{presets} "
            f"successes, mean return {result['mean_return']:.1f}"
        )
        if not double:
            for name in args.transfer:
                arm = resolve_arm(name)
                moved = ModularPolicy(agent.notice, [input_base(arm)], output_bases([arm], damping, args.range_factor))
                summary = evaluate(env_id, moved, presets, num_envs=args.num_envs, robot=arm).summary()
                line += f"; zero-shot {name} {summary['successes']}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
