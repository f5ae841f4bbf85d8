"""Env-steps per second of the batched catcher, beside raw pymunk stepping of the same space.

    python benchmarks/env_speed.py [--num-envs 64] [--robot arm3] [--steps 2000] [--repeats 3]

Both are measured in this one run, alternating, and the ratio env / raw is what we track
(absolute numbers drift on a shared machine). Random actions, NEXT_STEP autoreset, so the
resets of finished episodes are part of the cost.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import unn  # noqa: F401  (registers the envs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--robot", default="arm3")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    env = gym.make_vec(
        "unn/Catcher-v1", num_envs=args.num_envs, vectorization_mode="vector_entry_point", robot=args.robot
    )
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (args.steps, *env.action_space.shape)).astype(np.float32)
    worlds = env.unwrapped.task.worlds
    h, substeps = worlds.config.physics_dt, worlds.config.substeps

    def run_env() -> float:
        start = time.perf_counter()
        for a in actions:
            env.step(a)
        return args.num_envs * args.steps / (time.perf_counter() - start)

    def run_raw() -> float:
        space = worlds.space
        start = time.perf_counter()
        for _ in range(args.steps):
            for _ in range(substeps):
                space.step(h)
        return args.num_envs * args.steps / (time.perf_counter() - start)

    run_env()  # warm up
    env_rates, raw_rates = [], []
    for _ in range(args.repeats):
        env_rates.append(run_env())
        raw_rates.append(run_raw())
    env_rate, raw_rate = statistics.median(env_rates), statistics.median(raw_rates)
    print(f"catcher, {args.num_envs} x {args.robot}, random actions, {substeps} substeps of {h * 1000:.1f} ms")
    print(f"  env (step + obs + reward + autoreset): {env_rate:10.0f} env-steps/s")
    print(f"  raw pymunk space.step, same space:     {raw_rate:10.0f} env-steps/s")
    print(f"  ratio env / raw:                       {env_rate / raw_rate:10.2f}")


if __name__ == "__main__":
    main()
