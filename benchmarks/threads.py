"""Training env-steps per second of one train config at several torch thread counts (`unn --threads`).

    python benchmarks/threads.py experiments/tuned/catcher_arm3_notice_study2.toml [--threads 1 2] [--rounds 2]

Each round trains the config for ``--steps`` env steps (no evaluation) once per thread count, the
order rotated every round so that all counts see the same drifting load; a line per count gives
the median env-steps/s over the rounds and its ratio to the first count's. The counts give
different numbers in their last bits (the run is not the same run): this measures speed only.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

import unn  # noqa: F401  (registers the envs)
from unn.experiments.train import TrainConfig, train
from unn.files import read_toml


def steps_per_second(config: TrainConfig, threads: int) -> float:
    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        train(config, Path(folder) / "run")
        return config.total_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="a train config TOML file")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=81920, help="env steps per training")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    table = read_toml(args.config)
    config = TrainConfig.from_dict({**table, "total_steps": args.steps, "eval_presets": 0}, args.config)
    speeds: dict[int, list[float]] = {n: [] for n in args.threads}
    for r in range(args.rounds):
        for n in args.threads[r % len(args.threads) :] + args.threads[: r % len(args.threads)]:
            speeds[n].append(steps_per_second(config, n))
    first = statistics.median(speeds[args.threads[0]])
    for n, values in speeds.items():
        median = statistics.median(values)
        print(f"{n} thread(s): {median:,.0f} env-steps/s ({median / first:.2f}x of {args.threads[0]})")


if __name__ == "__main__":
    main()
