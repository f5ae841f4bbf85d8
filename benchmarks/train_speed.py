"""Training env-steps per second on the arm3 catcher: our PPO beside Stable-Baselines3 PPO.

    pip install -e ".[bench]"        # Stable-Baselines3
    python benchmarks/train_speed.py [--num-envs 64] [--n-steps 64] [--batch-size 1024]
                                     [--epochs 5] [--iterations 8] [--warmup 1]

What is measured: the wall time of whole PPO iterations (rollout of num_envs x n_steps env
steps + GAE + `epochs` passes of minibatch updates), after one warm-up iteration, reported as
env-steps/s = rollout size / seconds per iteration. One process, ``torch.set_num_threads(1)``,
device cpu, for every learner.

* ours: `unn.algorithm.ppo.PPO` on the native vector env
  (``gym.make_vec("unn/Catcher-v1", robot="arm3", vectorization_mode="vector_entry_point",
  autoreset_mode="SameStep")``), with the baseline (64-64 tanh actor and critic: the same
  networks as SB3's MlpPolicy below), and, on a second line, a notice through type A
  bases (forward kinematics in, damped-least-squares IK out, both batched in numpy).
* SB3: ``PPO("MlpPolicy", net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=Tanh)`` on
  ``make_vec_env("unn/Catcher-v1", robot="arm3", wrapper_class=FlattenObservation)`` (a
  DummyVecEnv of single `gym.make` envs, each in a Monitor, the way an SB3 user vectorizes),
  wrapped in ``VecNormalize`` because our PPO also normalizes observations and scales rewards.
  Same rollout (num_envs x n_steps), minibatch size, epochs, gamma, lambda, clip, lr schedule.

The three learners are built once, warmed up (``--warmup`` iterations each), then their timed
iterations are interleaved: one iteration of each per round, the order rotated every round, so
that all see the same drifting load of a shared machine. Each line is the median seconds per
iteration; the tracked number is the ratio ours / SB3 measured in this one run (absolute numbers
drift), printed with the spread of the per-round ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

import unn  # noqa: F401  (registers the envs)
from unn.algorithm.ppo import PPO, PPOConfig
from unn.bases.files import make_bases
from unn.envs import CATCHER_ID
from unn.experiments.train import signature_for
from unn.policy.agents import Critic, ModularPolicy, baseline
from unn.policy.notice import Notice
from unn.robots.spec import resolve_arm


class Ours:
    """Our PPO on the native vector env; `iterate` returns the seconds of one PPO iteration."""

    def __init__(self, args: argparse.Namespace, agent_kind: str, seed: int = 0) -> None:
        torch.manual_seed(seed)
        self.env = gym.make_vec(
            CATCHER_ID,
            num_envs=args.num_envs,
            vectorization_mode="vector_entry_point",
            autoreset_mode="SameStep",
            robot=args.robot,
        )
        n_obs = sum(int(np.prod(space.shape)) for space in self.env.single_observation_space.values())
        if agent_kind == "baseline":
            agent = baseline([resolve_arm(args.robot)], n_obs)
        else:
            input_base, output_base = make_bases(resolve_arm(args.robot), "A", seed=seed)
            notice = Notice(signature_for(self.env, CATCHER_ID))
            agent = ModularPolicy(notice, [input_base], [output_base], Critic(n_obs))
        rollout = args.num_envs * args.n_steps
        config = PPOConfig(
            num_steps=args.n_steps, num_minibatches=rollout // args.batch_size, update_epochs=args.epochs
        )
        total = rollout * (args.warmup + args.iterations)
        self.ppo = PPO(agent, self.env, config, total_steps=total, seed=seed)

    def iterate(self) -> float:
        start = time.perf_counter()
        self.ppo.iterate()
        return time.perf_counter() - start


class SB3:
    """Stable-Baselines3 PPO on a DummyVecEnv of the same registered env, one iteration per call."""

    def __init__(self, args: argparse.Namespace, seed: int = 0) -> None:
        from gymnasium.wrappers import FlattenObservation
        from stable_baselines3 import PPO as SB3PPO
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import VecNormalize

        class Clock(BaseCallback):
            """Timestamps at the start of the rollout and at the end of the update."""

            def __init__(self) -> None:
                super().__init__()
                self.stamps: list[float] = []

            def _on_rollout_start(self) -> None:
                self.stamps.append(time.perf_counter())

            def _on_step(self) -> bool:
                return True

            def _on_training_end(self) -> None:
                self.stamps.append(time.perf_counter())

        venv = make_vec_env(
            CATCHER_ID,
            n_envs=args.num_envs,
            seed=seed,
            env_kwargs={"robot": args.robot},
            wrapper_class=FlattenObservation,
        )
        self.venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=0.99)
        self.model = SB3PPO(
            "MlpPolicy",
            self.venv,
            learning_rate=lambda frac: frac * 3e-4,
            n_steps=args.n_steps,
            batch_size=args.batch_size,
            n_epochs=args.epochs,
            gamma=0.99,
            gae_lambda=0.95,
            clip_range=0.2,
            ent_coef=0.0,
            vf_coef=0.5,
            max_grad_norm=0.5,
            policy_kwargs={"net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": torch.nn.Tanh},
            device="cpu",
            seed=seed,
            verbose=0,
        )
        self.clock = Clock()
        self.rollout = args.num_envs * args.n_steps

    def iterate(self) -> float:
        # learn() for one rollout's worth of steps = one collect + one update; the env keeps its
        # episodes between calls (reset_num_timesteps=False), setup time is outside the clock.
        self.clock.stamps.clear()
        self.model.learn(total_timesteps=self.rollout, callback=self.clock, reset_num_timesteps=False)
        return self.clock.stamps[-1] - self.clock.stamps[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--n-steps", type=int, default=64, help="rollout length per env")
    parser.add_argument(
        "--batch-size", type=int, default=1024, help="minibatch size (ours: rollout / batch-size minibatches)"
    )
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=8, help="timed PPO iterations of each learner, interleaved")
    parser.add_argument("--warmup", type=int, default=1, help="untimed PPO iterations of each learner first")
    parser.add_argument("--robot", default="arm3")
    parser.add_argument("--no-sb3", action="store_true", help="skip Stable-Baselines3 (ours only)")
    args = parser.parse_args()
    rollout = args.num_envs * args.n_steps
    if rollout % args.batch_size:
        parser.error(f"the rollout ({rollout}) must be a multiple of --batch-size ({args.batch_size})")
    torch.set_num_threads(1)

    learners = {"ours, baseline (MLP 64-64)": Ours(args, "baseline")}
    learners["ours, notice (A bases)"] = Ours(args, "notice")
    if not args.no_sb3:
        learners["SB3 PPO MlpPolicy (64-64)"] = SB3(args)
    names = list(learners)
    for learner in learners.values():
        for _ in range(args.warmup):
            learner.iterate()
    seconds: dict[str, list[float]] = {name: [] for name in names}
    for i in range(args.iterations):
        # One iteration of every learner per round, the order rotated each round, so that all of
        # them see the same (shared, drifting) machine load.
        for name in names[i % len(names) :] + names[: i % len(names)]:
            seconds[name].append(learners[name].iterate())
        print(f"  round {i}: " + ", ".join(f"{n.split(' (')[0]} {seconds[n][-1]:.2f} s" for n in names))

    print(
        f"PPO on {CATCHER_ID} {args.robot}: rollout {args.num_envs} envs x {args.n_steps} steps = {rollout}, "
        f"minibatch {args.batch_size}, {args.epochs} epochs, {args.iterations} timed iterations each (interleaved) "
        f"after {args.warmup} warm-up, torch threads {torch.get_num_threads()}"
    )
    for name in names:
        print(f"  {name:34s} {rollout / statistics.median(seconds[name]):9.0f} env-steps/s (median s/iter)")
    if not args.no_sb3:
        sb3_seconds = np.array(seconds[names[-1]])
        for name in names[:2]:
            per_round = sb3_seconds / np.array(seconds[name])
            print(
                f"  ratio {name} / SB3: {statistics.median(sb3_seconds) / statistics.median(seconds[name]):5.2f} "
                f"(per-round ratios: median {np.median(per_round):.2f}, min {per_round.min():.2f}, "
                f"max {per_round.max():.2f})"
            )


if __name__ == "__main__":
    main()
