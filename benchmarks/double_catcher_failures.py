"""Where does a double-catcher policy fail? Catch, hold, or bring the beam to the target.

    python benchmarks/double_catcher_failures.py RUN [RUN ...] [--presets 128]

For each trained run folder (a notice or a baseline), rolls its deterministic policy out on presets
0 .. N-1 and prints: how many episodes end early (the beam fell), how many never get both bars on
the beam and when the first double contact comes, how many full-length episodes hold the beam
more than the success's 450 steps, their final distance and angle to the target, and the beam's
height above the target over time, where both bars hold it (the median over those episodes).
"""

from __future__ import annotations

import argparse
import warnings

import gymnasium as gym
import numpy as np
import torch

import unn  # noqa: F401  (registers the envs)
from unn.envs.double_catcher import SUCCESS_ANGLE, SUCCESS_POSITION, SUCCESS_STEPS, target_errors
from unn.experiments.artifacts import load_policy

CHECKPOINTS = (30, 60, 100, 300, 499)
"""Steps at which the beam's height above the target is reported."""


def diagnose(run: str, n_presets: int, num_envs: int = 64) -> dict[str, float]:
    policy, config = load_policy(run)
    vec = gym.make_vec(
        config.env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode="Disabled",
        **config.env_kwargs(),
    )  # fmt: skip
    task = vec.unwrapped.task
    length, first_both, held, d_pos, d_ori, success = ([] for _ in range(6))
    height = {t: [] for t in CHECKPOINTS}
    for start in range(0, n_presets, num_envs):
        presets = [min(p, n_presets - 1) for p in range(start, start + num_envs)]
        k = min(num_envs, n_presets - start)
        obs, _ = vec.reset(options={"preset": presets})
        live = np.ones(num_envs, dtype=bool)
        steps, first = np.zeros(num_envs, dtype=int), np.full(num_envs, -1)
        last = {k: np.zeros(num_envs) for k in ("held", "d_pos", "d_ori", "success")}
        for t in range(task.max_episode_steps or 500):
            obs, _, terminated, truncated, info = vec.step(policy.act(obs))
            both = info["contact_0"] & info["contact_1"]
            first = np.where(live & both & (first < 0), t, first)
            steps += live
            pos, ori = target_errors(task.beam_pose, task.target)
            for key, value in (("held", info["held"]), ("d_pos", pos), ("d_ori", ori), ("success", info["success"])):
                last[key] = np.where(live, value, last[key])
            if t in height:
                holding = (live & both)[: n_presets - start]  # the padding's repeated presets left out
                height[t] += list(
                    (task.beam_pose[: n_presets - start, 1] - task.target[: n_presets - start, 1])[holding]
                )
            live &= ~(terminated | truncated)
            if not live.any():
                break
        length += list(steps[:k])
        first_both += list(first[:k])
        held += list(last["held"][:k])
        d_pos += list(last["d_pos"][:k])
        d_ori += list(last["d_ori"][:k])
        success += list(last["success"][:k])
    vec.close()
    length, first_both, held = np.array(length), np.array(first_both), np.array(held)
    d_pos, d_ori, full = np.array(d_pos), np.array(d_ori), np.array(length) >= (task.max_episode_steps or 500)
    out = {
        "successes": float(np.sum(success)),
        "ended early": float(np.mean(~full)),
        "never both bars": float(np.mean(first_both < 0)),
        "first double contact (median step)": float(np.median(first_both[first_both >= 0])),
        "full-length: held > 450": float(np.mean(held[full] > SUCCESS_STEPS)),
        f"full-length: final distance < {SUCCESS_POSITION} m": float(np.mean(d_pos[full] < SUCCESS_POSITION)),
        f"full-length: final angle < {SUCCESS_ANGLE} rad": float(np.mean(d_ori[full] < SUCCESS_ANGLE)),
        "full-length: median final distance (m)": float(np.median(d_pos[full])),
    }
    for t, values in height.items():
        out[f"beam above target at step {t} (median, m)"] = float(np.median(values)) if values else float("nan")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="trained double-catcher run folders")
    parser.add_argument("--presets", type=int, default=128)
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", UserWarning)  # files of older versions carry no checksum
    for run in args.runs:
        print(f"{run} ({args.presets} presets):")
        for key, value in diagnose(run, args.presets).items():
            print(f"  {key:45s} {value:8.3f}")


if __name__ == "__main__":
    main()
