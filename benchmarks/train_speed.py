"""Training env-steps per second on the arm3 catcher: our PPO beside Stable-Baselines3 PPO, on one and on two cores.

    pip install -e ".[bench]"        # Stable-Baselines3
    python benchmarks/train_speed.py [--num-envs 64] [--n-steps 64] [--batch-size 1024]
                                     [--epochs 5] [--iterations 8] [--warmup 1] [--no-subproc]

What is measured: the wall time of whole PPO iterations (rollout of num_envs x n_steps env
steps + GAE + `epochs` passes of minibatch updates), after one warm-up iteration, reported as
env-steps/s = rollout size / seconds per iteration. ``torch.set_num_threads(1)``, device cpu,
for every learner.

* ours: `unn.algorithm.ppo.PPO` with the baseline (64-64 tanh actor and critic: the same
  networks as SB3's) and with a notice through type A bases (forward kinematics in,
  damped-least-squares IK out, batched in numpy), each on the native vector env stepped
  * ``batch`` (one core): ``gym.make_vec("unn/Catcher-v1", robot="arm3",
    vectorization_mode="vector_entry_point", autoreset_mode="SameStep")``, one call per step;
  * ``worker`` (two cores): `unn.envs.workers.SplitVectorEnv` with ``worker=True``, two halves
    stepped by a worker process while the learner computes the other half's actions
    (``unn train --env.stepping worker``).
* SB3: ``PPO(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=Tanh)``, observations and
  rewards normalized by ``VecNormalize`` (as ours), same rollout (num_envs x n_steps),
  minibatch, epochs, gamma, lambda, clip and lr schedule, on
  * ``DummyVecEnv`` (one core): ``make_vec_env("unn/Catcher-v1", wrapper_class=FlattenObservation)``,
    single `gym.make` envs stepped one after the other (what an SB3 user writes), MlpPolicy;
  * ``adapter`` (one core): our native vector env through `unn.integrations.sb3` (all worlds in
    one call), MultiInputPolicy;
  * ``SubprocVecEnv`` (two cores): ``make_vec_env(..., vec_env_cls=SubprocVecEnv)`` with 2 worker
    processes; SB3 runs one env per worker, so 2 envs and n_steps = rollout / 2 (its policy then
    runs on batches of 2 during the rollout), MlpPolicy.

The learners are built once, warmed up (``--warmup`` iterations each), then their timed
iterations are interleaved: one iteration of each per round, the order rotated every round, so
that all see the same drifting load of a shared machine. Each line is the median seconds per
iteration. The tracked numbers are ratios measured in this one run (absolute numbers drift):
on one core, ours (batch) / SB3 DummyVecEnv, the comparison of earlier versions, and ours
(batch) / SB3's best one-core line; on two cores, ours (worker) / SB3's best line of all.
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
from unn.envs.workers import SplitVectorEnv
from unn.experiments.train import signature_for
from unn.integrations.sb3 import make_sb3_vec_env
from unn.policy.agents import Critic, ModularPolicy, baseline
from unn.policy.notice import Notice
from unn.robots.spec import resolve_arm

SUBPROC_WORKERS = 2
"""SB3's SubprocVecEnv: one worker process per core."""


def sb3_ppo(policy: str, venv, n_steps: int, batch_size: int, n_epochs: int, seed: int):
    """Stable-Baselines3 PPO with this project's PPO settings (lr 3e-4 annealed, 64-64 tanh networks)."""
    from stable_baselines3 import PPO as SB3PPO

    return SB3PPO(
        policy,
        venv,
        learning_rate=lambda frac: frac * 3e-4,
        n_steps=n_steps,
        batch_size=batch_size,
        n_epochs=n_epochs,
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


class Ours:
    """Our PPO on the native vector env; `iterate` returns the seconds of one PPO iteration."""

    def __init__(self, args: argparse.Namespace, agent_kind: str, stepping: str, seed: int = 0) -> None:
        generator = torch.Generator().manual_seed(seed)
        if stepping == "worker":
            self.env = SplitVectorEnv(CATCHER_ID, args.num_envs, worker=True, robot=args.robot)
        else:
            self.env = gym.make_vec(
                CATCHER_ID,
                num_envs=args.num_envs,
                vectorization_mode="vector_entry_point",
                autoreset_mode="SameStep",
                robot=args.robot,
            )
        n_obs = sum(int(np.prod(space.shape)) for space in self.env.single_observation_space.values())
        if agent_kind == "baseline":
            agent = baseline([resolve_arm(args.robot)], n_obs, generator=generator)
        else:
            input_base, output_base = make_bases(resolve_arm(args.robot), "A", seed=seed)
            notice = Notice(signature_for(self.env, CATCHER_ID), generator=generator)
            agent = ModularPolicy(notice, [input_base], [output_base], Critic(n_obs, generator=generator))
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

    def close(self) -> None:
        self.env.close()


class SB3:
    """Stable-Baselines3 PPO on the same registered env through ``vec`` (see the module docstring), one
    iteration per call."""

    def __init__(self, args: argparse.Namespace, vec: str, seed: int = 0) -> None:
        from gymnasium.wrappers import FlattenObservation
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import SubprocVecEnv, VecMonitor, VecNormalize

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

        rollout = args.num_envs * args.n_steps
        n_steps, policy = args.n_steps, "MlpPolicy"
        if vec == "adapter":
            venv = VecMonitor(make_sb3_vec_env(CATCHER_ID, args.num_envs, seed=seed, robot=args.robot))
            policy = "MultiInputPolicy"  # the adapter keeps the Dict observation; the same MLPs after flattening
        else:
            # "unn:" makes gym.make import unn (which registers the envs) in SubprocVecEnv's workers too.
            subproc = vec == "SubprocVecEnv"
            venv = make_vec_env(
                f"unn:{CATCHER_ID}",
                n_envs=SUBPROC_WORKERS if subproc else args.num_envs,
                seed=seed,
                env_kwargs={"robot": args.robot},
                wrapper_class=FlattenObservation,
                vec_env_cls=SubprocVecEnv if subproc else None,
            )
            n_steps = rollout // venv.num_envs
        self.venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=0.99)
        self.model = sb3_ppo(policy, self.venv, n_steps, args.batch_size, args.epochs, seed)
        self.clock = Clock()
        self.rollout = rollout

    def iterate(self) -> float:
        # learn() for one rollout's worth of steps = one collect + one update; the env keeps its
        # episodes between calls (reset_num_timesteps=False), setup time is outside the clock.
        self.clock.stamps.clear()
        self.model.learn(total_timesteps=self.rollout, callback=self.clock, reset_num_timesteps=False)
        return self.clock.stamps[-1] - self.clock.stamps[0]

    def close(self) -> None:
        self.venv.close()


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
    parser.add_argument("--no-subproc", action="store_true", help="skip SB3 on SubprocVecEnv (its slowest line)")
    args = parser.parse_args()
    rollout = args.num_envs * args.n_steps
    if rollout % args.batch_size or rollout % SUBPROC_WORKERS:
        parser.error(f"the rollout ({rollout}) must be a multiple of --batch-size ({args.batch_size}) and of 2")
    torch.set_num_threads(1)

    learners: dict[str, Ours | SB3] = {}
    for stepping in ("batch", "worker"):
        for kind, label in (("baseline", "baseline (MLP 64-64)"), ("notice", "notice (A bases)")):
            learners[f"ours {label}, {stepping}"] = Ours(args, kind, stepping)
    sb3_lines = []
    if not args.no_sb3:
        for vec in ("DummyVecEnv", "adapter") + (() if args.no_subproc else ("SubprocVecEnv",)):
            sb3_lines.append(f"SB3 PPO 64-64, {vec}")
            learners[sb3_lines[-1]] = SB3(args, vec)
    names = list(learners)
    try:
        for learner in learners.values():
            for _ in range(args.warmup):
                learner.iterate()
        seconds: dict[str, list[float]] = {name: [] for name in names}
        for i in range(args.iterations):
            # One iteration of every learner per round, the order rotated each round, so that all of
            # them see the same (shared, drifting) machine load.
            for name in names[i % len(names) :] + names[: i % len(names)]:
                seconds[name].append(learners[name].iterate())
            print(f"  round {i}: " + ", ".join(f"{n} {seconds[n][-1]:.2f} s" for n in names), flush=True)
    finally:
        for learner in learners.values():
            learner.close()

    print(
        f"PPO on {CATCHER_ID} {args.robot}: rollout {args.num_envs} envs x {args.n_steps} steps = {rollout}, "
        f"minibatch {args.batch_size}, {args.epochs} epochs, {args.iterations} timed iterations each (interleaved) "
        f"after {args.warmup} warm-up, torch threads {torch.get_num_threads()}"
    )
    rate = {name: rollout / statistics.median(seconds[name]) for name in names}
    for name in names:
        print(f"  {name:44s} {rate[name]:9.0f} env-steps/s (median s/iter)")
    if not sb3_lines:
        return
    one_core = [n for n in sb3_lines if "SubprocVecEnv" not in n]
    best_one, best_all = max(one_core, key=rate.get), max(sb3_lines, key=rate.get)
    for label in ("baseline", "notice"):
        batch, worker = (next(n for n in names if label in n and n.endswith(s)) for s in ("batch", "worker"))
        for ours, sb3, cores in ((batch, sb3_lines[0], 1), (batch, best_one, 1), (worker, best_all, 2)):
            per_round = np.array(seconds[sb3]) / np.array(seconds[ours])
            print(
                f"  {cores} core(s): {ours} / {sb3}: {rate[ours] / rate[sb3]:5.2f}x "
                f"(per-round ratios: median {np.median(per_round):.2f}, min {per_round.min():.2f}, "
                f"max {per_round.max():.2f})"
            )


if __name__ == "__main__":
    main()
