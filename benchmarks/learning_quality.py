"""Learning quality: the notice on arm3 vs the oracle, zero-shot transfer vs native notices.

    python benchmarks/learning_quality.py [--steps 5e6] [--presets 2000] [--seed 0] [--out runs/quality]

Trains (or reuses, if finished) in ``--out``: a notice on arm3 with A bases, the plain-PPO
baseline on arm3 with the same budget, and native notices on arm4, arm5, arm6; evaluates all of
them, the scripted oracle and the arm3 notice transferred zero-shot (A bases) to arm4..arm6 on
the presets. Prints the table our goals are stated in: notice / oracle on arm3 (goal >= 80%) and
transferred / native on each arm (goal >= 90%), with the training wall time.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from unn.envs.tasks import CATCHER
from unn.evaluation import evaluate
from unn.experiments.artifacts import load_policy, transfer_policy
from unn.experiments.train import EnvConfig, TrainConfig, train


def trained(out: Path, name: str, config: TrainConfig) -> tuple[Path, float]:
    run_dir = out / name
    if not (run_dir / "train.json").exists():  # written when a run completes
        train(config, run_dir, resume=run_dir.exists())
    return run_dir, json.loads((run_dir / "train.json").read_text())["seconds"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=float, default=5e6)
    parser.add_argument("--presets", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/quality")
    args = parser.parse_args()
    torch.set_num_threads(1)  # single-threaded torch is fastest for these small networks (as the CLI runs them)
    out, steps = Path(args.out), int(args.steps)

    def config(robot: str, agent: str = "notice") -> TrainConfig:
        env = EnvConfig(robots=(robot,))
        return TrainConfig(agent=agent, env=env, total_steps=steps, seed=args.seed, eval_presets=0)

    runs = {f"notice_{r}": trained(out, f"notice_{r}_A", config(r)) for r in ("arm3", "arm4", "arm5", "arm6")}
    runs["baseline_arm3"] = trained(out, "baseline_arm3", config("arm3", "baseline"))

    def successes(policy, robot: str) -> int:
        return int(evaluate(CATCHER.env_id, policy, args.presets, **CATCHER.env_kwargs([robot])).success.sum())

    rows = []
    notice_file = runs["notice_arm3"][0] / "notice.pt"
    for robot in ("arm3", "arm4", "arm5", "arm6"):
        oracle = successes(CATCHER.make_oracle([robot]), robot)
        native = successes(load_policy(runs[f"notice_{robot}"][0])[0], robot)
        moved = successes(transfer_policy(notice_file, CATCHER.name, [robot], ["A"]), robot)
        rows.append((robot, oracle, native, moved, runs[f"notice_{robot}"][1]))
    baseline = successes(load_policy(runs["baseline_arm3"][0])[0], "arm3")

    print(f"catcher, {args.presets} presets, {steps} training steps per agent, seed {args.seed}")
    print(f"{'arm':6s} {'oracle':>7s} {'native notice':>14s} {'arm3 notice (A, zero-shot)':>27s}", end="")
    print(f" {'transfer/native':>16s} {'train s':>8s}")
    for robot, oracle, native, moved, seconds in rows:
        ratio = moved / max(native, 1)
        print(f"{robot:6s} {oracle:7d} {native:14d} {moved:27d} {ratio:16.0%} {seconds:8.0f}")
    arm3 = rows[0]
    print(f"notice on arm3 / oracle on arm3: {arm3[2] / max(arm3[1], 1):.0%} (goal >= 80%)")
    print(f"baseline R3 with the same budget: {baseline} successes ({runs['baseline_arm3'][1]:.0f} s of training)")


if __name__ == "__main__":
    main()
