"""Time to evaluate one agent on all 2000 catcher presets with `unn.evaluation.evaluate`.

    python benchmarks/eval_speed.py [--num-envs 64 128 256] [--presets 2000] [--robot arm3]
                                    [--cases notice oracle zero]

What is measured, for each batch size (``num_envs``) and each policy, in one run:

* wall seconds of ``evaluate("unn/Catcher-v1", policy, presets, num_envs=...)`` (env creation,
  one full reset per batch of presets, stepping until the batch's last episode ends);
* ``episode steps``: the sum of the episodes' lengths; ``stepped``: env-steps actually simulated,
  ``num_envs`` per loop step, since a batch steps all its envs (finished ones and the padding of
  the last batch included) until its longest episode ends;
* the share of the time spent in ``policy.act``, the rest being the env (and evaluate's loop);
* the ratio of the stepped env-steps/s to raw stepping of the same vector env in this run
  (``vec.step`` of random actions, no policy), measured before and after the cases;
* ``env/s``: stepped env-steps per second of the time outside ``policy.act`` (the env in the
  state distribution this policy produces: a ball held on the bar costs more contact solving);
* ``full-len s``: a projection of the full-length case, every preset run for 500 steps (2000
  presets: 1M episode steps, ``ceil(2000 / num_envs) * num_envs * 500`` stepped) at this case's
  stepped rate.

Policies: ``notice`` is a `ModularPolicy` through type A bases with untrained weights (its episodes
end early: the ball falls, so its 1M projection is what a trained agent that holds the ball for
500 steps would cost per step); ``oracle`` is the scripted `unn.control.CatcherOracle` (catches
most balls, so episodes run close to the full 500 steps: the realistic long-episode case, with a
heavier policy than the notice); ``zero`` is `ZeroPolicy` (no policy cost: the env's share).
The goal we track: one agent on all 2000 presets in <= 60 s.
"""

from __future__ import annotations

import argparse
import math
import time

import gymnasium as gym
import numpy as np
import torch

import unn  # noqa: F401  (registers the envs)
from unn.bases.files import make_bases
from unn.envs import CATCHER_ID
from unn.evaluation import ZeroPolicy, evaluate
from unn.experiments.train import signature_for
from unn.policy.agents import ModularPolicy
from unn.policy.notice import Notice
from unn.robots.spec import resolve_arm

FULL_EPISODE = 500


class Timed:
    """A policy wrapper counting loop steps and the seconds spent in ``act``."""

    def __init__(self, policy) -> None:
        self.policy = policy
        self.calls = 0
        self.act_seconds = 0.0

    def reset(self, worlds: np.ndarray) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset(worlds)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        start = time.perf_counter()
        actions = self.policy.act(obs)
        self.act_seconds += time.perf_counter() - start
        self.calls += 1
        return actions


def make_policy(case: str, robot: str):
    if case == "zero":
        return ZeroPolicy()
    if case == "oracle":
        from unn.control import CatcherOracle

        return CatcherOracle(robot)
    if case == "notice":
        env = gym.make_vec(CATCHER_ID, num_envs=1, vectorization_mode="vector_entry_point", robot=robot)
        input_base, output_base = make_bases(resolve_arm(robot), "A", seed=0)
        notice = Notice(signature_for(env, CATCHER_ID), generator=torch.Generator().manual_seed(0))
        agent = ModularPolicy(notice, [input_base], [output_base])
        env.close()
        return agent
    raise ValueError(f"unknown case {case!r}")


def raw_rate(robot: str, num_envs: int, steps: int) -> float:
    """Env-steps/s of the evaluation vector env stepping random actions, no policy."""
    vec = gym.make_vec(
        CATCHER_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode="Disabled", robot=robot
    )
    vec.reset(options={"preset": list(range(num_envs))})
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, *vec.action_space.shape)).astype(np.float32)
    start = time.perf_counter()
    for a in actions:
        vec.step(a)
    rate = num_envs * steps / (time.perf_counter() - start)
    vec.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[64])
    parser.add_argument("--presets", type=int, default=2000)
    parser.add_argument("--robot", default="arm3")
    parser.add_argument("--cases", nargs="+", default=["notice", "oracle", "zero"])
    parser.add_argument("--raw-steps", type=int, default=500)
    args = parser.parse_args()
    torch.set_num_threads(1)

    cases = []
    for case in args.cases:
        try:
            make_policy(case, args.robot)
            cases.append(case)
        except ImportError as error:
            print(f"skipping {case}: {error}")

    print(f"evaluate() on {CATCHER_ID} {args.robot}, presets 0..{args.presets - 1}, torch threads 1")
    for num_envs in args.num_envs:
        raw_before = raw_rate(args.robot, num_envs, args.raw_steps)
        rows = []
        for case in cases:
            policy = Timed(make_policy(case, args.robot))
            start = time.perf_counter()
            result = evaluate(CATCHER_ID, policy, args.presets, num_envs=num_envs, robot=args.robot)
            seconds = time.perf_counter() - start
            rows.append((case, seconds, result, policy))
        raw = (raw_before + raw_rate(args.robot, num_envs, args.raw_steps)) / 2
        full = math.ceil(args.presets / num_envs) * num_envs * FULL_EPISODE
        print(f"num_envs {num_envs}: raw vec.step (random actions, no policy) {raw:8.0f} env-steps/s")
        print(
            f"  {'case':7s} {'seconds':>8s} {'ep.steps':>9s} {'mean len':>8s} {'stepped':>9s} {'ep.st/s':>8s} "
            f"{'stepped/s':>9s} {'/raw':>5s} {'act %':>5s} {'env/s':>8s} {'success':>7s} {'full-len s':>10s}"
        )
        for case, seconds, result, policy in rows:
            episode_steps = int(result.steps.sum())
            stepped = policy.calls * num_envs
            rate = stepped / seconds
            print(
                f"  {case:7s} {seconds:8.1f} {episode_steps:9d} {result.steps.mean():8.1f} {stepped:9d} "
                f"{episode_steps / seconds:8.0f} {rate:9.0f} {rate / raw:5.2f} "
                f"{100 * policy.act_seconds / seconds:5.0f} "
                f"{stepped / (seconds - policy.act_seconds):8.0f} {result.success_rate:7.3f} {full / rate:10.1f}"
            )


if __name__ == "__main__":
    main()
