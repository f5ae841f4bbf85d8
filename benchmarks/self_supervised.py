"""How well do the self-supervised (S) bases recover the arm from babbling? The measurement
behind tests/test_self_supervised.py's cheap checks, at the default budget.

    python benchmarks/self_supervised.py [--robots arm3 arm5] [--change FILE] [--samples N] [--fit-steps N]

For each robot: babble (`BabblingConfig`, ``--samples`` transitions), fit both S bases, and on
held-out joint angles (fresh babbling, seed 9) print

* the S input base's RMSE per feature against the tracked bar (and against the analytical model);
* the S output base's measured Jacobian ``M(q) / top speed`` against the analytical ``J(q)``
  (unchanged arm: they should agree): the median cosine of their columns and the relative error
  ``|M/top - J| / |J|`` (Frobenius);
* the median cosine between the S and A output bases' commands for instructions of 10 % of the
  range, and the sample cost in robot time.

Task successes through the S bases are `unn transfer ... --bases S`'s (README).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import unn  # noqa: F401  (registers the envs)
from unn.bases.analytical import AnalyticalOutputBase
from unn.bases.self_supervised import BabblingConfig, babble, fit_self_supervised_bases
from unn.robots.changes import load_change
from unn.robots.kinematics import bar_jacobian
from unn.robots.spec import preset_arm


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", nargs="+", default=["arm3", "arm5"])
    parser.add_argument("--change", default=None)
    parser.add_argument("--samples", type=int, default=BabblingConfig.samples)
    parser.add_argument("--fit-steps", type=int, default=3000)
    args = parser.parse_args()
    change = load_change(args.change) if args.change else None
    torch.set_num_threads(1)
    for name in args.robots:
        arm = preset_arm(name)
        n = arm.n_joints
        start = time.perf_counter()
        forward, inverse, log = fit_self_supervised_bases(
            arm, change, BabblingConfig(samples=args.samples), args.fit_steps
        )
        seconds = time.perf_counter() - start
        held = babble(arm, change, BabblingConfig(samples=4096, num_envs=32, seed=9))
        obs = held.robot_obs.reshape(-1, 2 * n)
        tracked = held.bar.reshape(-1, 6)
        feats = forward.features(obs)
        pose_err = np.sqrt(((feats[:, :2] - tracked[:, :2]) ** 2).mean(0))
        twist_err = np.sqrt(((feats[:, 4:] - tracked[:, 3:]) ** 2).mean(0))
        m = inverse.joint_jacobian(obs[:, :n])
        j = bar_jacobian(arm, obs[:, :n])
        col_cos = (m * j).sum(-2) / (np.linalg.norm(m, axis=-2) * np.linalg.norm(j, axis=-2) + 1e-12)
        rel = np.linalg.norm(m - j, axis=(-2, -1)) / np.linalg.norm(j, axis=(-2, -1))
        rng = np.random.default_rng(1)
        instruction = rng.uniform(-1, 1, (len(obs), 3)) * 0.1
        s, a = inverse.joint_actions(instruction, obs), AnalyticalOutputBase(arm).joint_actions(instruction, obs)
        cosine = (s * a).sum(-1) / (np.linalg.norm(s, axis=-1) * np.linalg.norm(a, axis=-1) + 1e-9)
        print(
            f"{name} ({change.describe() if change else 'unchanged'}): {log.samples} samples = "
            f"{log.robot_seconds:.0f} s robot time, babble+fit {seconds:.0f} s wall; latency {int(inverse.latency)}\n"
            f"  input base RMSE vs tracker: x, y {pose_err.round(3).tolist()} m; twist {twist_err.round(3).tolist()}\n"
            f"  M/top vs analytical J: column cosine median {np.median(col_cos):.3f} (5th pct "
            f"{np.percentile(col_cos, 5):.3f}); relative error median {np.median(rel):.3f}\n"
            f"  output base fit RMSE (held-out worlds): {inverse.fit_error}\n"
            f"  S vs A commands, instructions of 10 %: median cosine {np.median(cosine):.3f}"
        )


if __name__ == "__main__":
    main()
