"""The B input base's twist: the tangent carried through the layers (`LearnedInputBase.pose_and_rate`, what the
base runs) against ``torch.func.jvp`` of its pose network (what it ran up to session 23), in one run.

    python benchmarks/input_base_speed.py [--robots arm3 arm6] [--batch 64] [--calls 400] [--rounds 5]

One call is one rollout step's features for ``--batch`` worlds. Each round times ``--calls`` calls of each,
the order alternated every round, one torch thread; a line per robot gives the median microseconds per
call of each and their ratio, and checks that both give the same numbers, bit for bit.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from unn.bases.learned import LearnedInputBase, sample_robot_obs
from unn.robots.spec import preset_arm


def microseconds(call, calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        call()
    return (time.perf_counter() - start) / calls * 1e6


def measure(robot: str, batch: int, calls: int, rounds: int) -> None:
    arm = preset_arm(robot)
    base = LearnedInputBase(arm, generator=torch.Generator().manual_seed(0))
    n = arm.n_joints
    obs = torch.as_tensor(sample_robot_obs(arm, np.random.default_rng(0), batch), dtype=torch.float32)
    q, qdot = obs[:, :n], obs[:, n:]
    with torch.no_grad():
        ours, jvp = (lambda: base.pose_and_rate(q, qdot)), (lambda: torch.func.jvp(base.pose, (q,), (qdot,)))
        same = all(torch.equal(a, b) for a, b in zip(ours(), jvp(), strict=True))
        times: dict[str, list[float]] = {"tangent": [], "jvp": []}
        for r in range(rounds):
            for name, call in [("tangent", ours), ("jvp", jvp)][:: 1 if r % 2 == 0 else -1]:
                times[name].append(microseconds(call, calls))
    tangent, reference = statistics.median(times["tangent"]), statistics.median(times["jvp"])
    print(
        f"{robot}: tangent {tangent:.0f} us, torch.func.jvp {reference:.0f} us per call of {batch} "
        f"worlds: {reference / tangent:.1f}x; bit for bit the same: {same}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=["arm3", "arm6"])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--calls", type=int, default=400)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for robot in args.robots:
        measure(robot, args.batch, args.calls, args.rounds)


if __name__ == "__main__":
    main()
