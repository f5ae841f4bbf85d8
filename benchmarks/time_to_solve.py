"""Time to solve the arm3 catcher: wall time until a learner wins 80 % of the oracle's successes on 200 presets.

    pip install -e ".[bench]"        # Stable-Baselines3
    python benchmarks/time_to_solve.py [--learner notice baseline sb3] [--presets 200] [--fraction 0.8]
                                       [--eval-every 100000] [--max-steps 3000000] [--max-minutes 60]
                                       [--stepping batch|worker] [--seed 0]

The bar: the task registry's scripted oracle (``unn.envs.tasks.CATCHER.make_oracle``, what
``unn oracle --presets 200`` reports) is evaluated on presets 0 .. N-1; a learner has solved the task
once its deterministic policy
succeeds on at least ``ceil(fraction x oracle successes)`` of them. Every ``--eval-every`` env steps
the learner is stopped, evaluated on those presets (`unn.evaluation.evaluate`, 64 envs), and goes on;
the clock counts training only (setup included, evaluations excluded). A learner that has not
solved it after ``--max-steps`` env steps or ``--max-minutes`` of training is reported "not reached".

Learners, each with one torch thread:

* ``notice``, ``baseline``: ``unn train``'s defaults (`unn.experiments.train.train`: 64 envs x 64
  steps, minibatch 1024, 5 epochs, lr 3e-4 annealed over the 3M-step budget, 64-64 networks),
  the envs stepped as ``--stepping`` says;
* ``sb3``: Stable-Baselines3 PPO (MultiInputPolicy, 64-64 tanh actor and critic) on the native env
  through `unn.integrations.sb3` (SB3's fastest env here, see benchmarks/train_speed.py) in
  ``VecNormalize``, with the same hyperparameters as ours: 64 envs x 64 steps, minibatch 1024,
  5 epochs, lr 3e-4 annealed linearly over ``--max-steps``, gamma 0.99, GAE lambda 0.95, clip 0.2, no
  entropy bonus, grad-norm 0.5. They are this project's PPO settings for this env (our learners
  solve it with them); they were not swept for SB3 separately. RL Zoo's PPO settings for the
  nearest continuous-control envs (e.g. the PyBullet ones: 256-256 ReLU networks, 20 epochs of
  128-sample minibatches, gSDE) are meant for millions of steps at a few hundred steps/s and
  were not tried.

Each learner can run in its own process (``--learner sb3``), so that several can share one
machine's load at the same time; print every line.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

import unn  # noqa: F401  (registers the envs)
from unn.envs.tasks import CATCHER
from unn.evaluation import evaluate
from unn.experiments.train import EnvConfig, TrainConfig, train

ROBOT = "arm3"
CATCHER_ID = CATCHER.env_id
LEARNERS = ("notice", "baseline", "sb3")


class Clock:
    """Training wall time: the time since `start`, minus the time spent in `evaluation` blocks."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.excluded = 0.0

    def training_seconds(self) -> float:
        return time.perf_counter() - self.start - self.excluded


class Judge:
    """Evaluates a policy every ``eval_every`` steps and says when the bar is reached (or the budget gone)."""

    def __init__(self, name: str, args: argparse.Namespace, bar: int, clock: Clock) -> None:
        self.name, self.args, self.bar, self.clock = name, args, bar, clock
        self.next_eval = args.eval_every
        self.log: list[dict[str, float]] = []
        self.solved: dict[str, float] | None = None

    def __call__(self, step: int, policy: Callable[[dict[str, np.ndarray]], np.ndarray]) -> bool:
        """True when training should stop: solved, or out of steps or minutes."""
        seconds = self.clock.training_seconds()
        out_of_budget = step >= self.args.max_steps or seconds >= 60 * self.args.max_minutes
        if step < self.next_eval and not out_of_budget:
            return False
        self.next_eval += self.args.eval_every
        begin = time.perf_counter()
        result = evaluate(CATCHER_ID, _Act(policy), self.args.presets, num_envs=64, robot=ROBOT)
        self.clock.excluded += time.perf_counter() - begin
        successes = int(result.success.sum())
        self.log.append({"step": step, "seconds": seconds, "successes": successes})
        print(f"  {self.name}: {step:8d} steps, {seconds:7.1f} s training: {successes}/{self.args.presets}", flush=True)
        if successes >= self.bar:
            self.solved = self.log[-1]
        return self.solved is not None or out_of_budget


class _Act:
    """A function of observations as the `act` method `evaluate` calls."""

    def __init__(self, fn: Callable[[dict[str, np.ndarray]], np.ndarray]) -> None:
        self.fn = fn

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.fn(obs)


def run_ours(agent: str, args: argparse.Namespace, bar: int) -> Judge:
    clock = Clock()
    judge = Judge(agent, args, bar, clock)
    config = TrainConfig(
        agent=agent,
        total_steps=args.max_steps,
        seed=args.seed,
        eval_presets=0,
        env=EnvConfig(robots=(ROBOT,), stepping=args.stepping),
    )
    with tempfile.TemporaryDirectory() as run_dir:
        train(config, Path(run_dir) / "run", callback=lambda step, policy, row: judge(step, policy.act))
    return judge


def run_sb3(args: argparse.Namespace, bar: int) -> Judge:
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
    from train_speed import sb3_ppo  # the same SB3 settings as the speed benchmark (a script beside this one)

    from unn.integrations.sb3 import make_sb3_vec_env

    clock = Clock()
    judge = Judge("sb3", args, bar, clock)
    venv = VecNormalize(VecMonitor(make_sb3_vec_env(CATCHER_ID, 64, seed=args.seed, robot=ROBOT)), gamma=0.99)
    model = sb3_ppo("MultiInputPolicy", venv, n_steps=64, batch_size=1024, n_epochs=5, seed=args.seed)

    def policy(obs: dict[str, np.ndarray]) -> np.ndarray:
        return model.predict(venv.normalize_obs(obs), deterministic=True)[0]

    class Stop(BaseCallback):
        def _on_step(self) -> bool:
            return not judge(self.num_timesteps, policy)

    model.learn(total_timesteps=args.max_steps, callback=Stop())
    venv.close()
    return judge


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--learner", nargs="+", choices=LEARNERS, default=list(LEARNERS))
    parser.add_argument("--presets", type=int, default=200)
    parser.add_argument("--fraction", type=float, default=0.8, help="of the oracle's successes")
    parser.add_argument("--eval-every", type=int, default=100_000, help="env steps between evaluations")
    parser.add_argument("--max-steps", type=int, default=3_000_000)
    parser.add_argument("--max-minutes", type=float, default=60.0, help="of training, per learner")
    parser.add_argument("--stepping", choices=("batch", "worker"), default="batch", help="ours: env.stepping")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="also write the results to this JSON file")
    args = parser.parse_args()
    if not 0 < args.fraction <= 1 or args.presets < 1 or args.eval_every < 1 or args.max_steps < 1:
        parser.error("--fraction must be in (0, 1]; --presets, --eval-every and --max-steps must be positive")
    torch.set_num_threads(1)

    oracle = int(
        evaluate(CATCHER_ID, CATCHER.make_oracle([ROBOT]), args.presets, num_envs=64, robot=ROBOT).success.sum()
    )
    bar = math.ceil(args.fraction * oracle)
    print(f"oracle: {oracle}/{args.presets} presets; the bar: {bar} ({args.fraction:.0%} of the oracle's)", flush=True)
    results = {}
    for name in args.learner:
        judge = run_sb3(args, bar) if name == "sb3" else run_ours(name, args, bar)
        results[name] = {"solved": judge.solved, "log": judge.log}
    print(
        f"time to solve the {ROBOT} catcher ({bar}/{args.presets} presets, "
        f"{args.fraction:.0%} of the oracle's {oracle}):"
    )
    for name, result in results.items():
        solved, last = result["solved"], result["log"][-1]
        if solved is None:
            best = max(r["successes"] for r in result["log"])
            what = f"not reached in {last['step']} steps / {last['seconds']:.0f} s (best {best})"
        else:
            what = f"{solved['seconds']:7.1f} s training, {solved['step']} env steps "
            what += f"({solved['successes']}/{args.presets})"
        print(f"  {name:9s} {what}")
    if args.out:
        args.out.write_text(
            json.dumps(
                {"oracle": oracle, "bar": bar, "args": vars(args) | {"out": str(args.out)}, "results": results},
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
