"""Where does a double-catcher policy fail? Catch, hold, or bring the beam to the target.

    python benchmarks/double_catcher_failures.py RUN [RUN ...] [--presets 128]

For each trained run folder (a notice or a baseline; ``oracle``: the scripted oracle on arm3, arm3),
rolls its deterministic policy out on presets 0 .. N-1 and prints: how many episodes end early (the
beam fell), when, and whether both bars had held it first, how fast the beam turned just before
the bars lost it (against full-length episodes at the same steps), how far apart the bars hold it and at
what angle to the beam each bar is held (full-length against early-ended episodes), how far each
bar is from its arm's base (as a share of the arm's reach: near 1, the arm is stretched), how many never
get both bars on the beam and when the first double contact comes, how many full-length episodes
hold the beam more than the success's 450 steps, their final distance and angle to the target, and
the beam's height above the target over time, where both bars hold it (the median over those
episodes).
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import torch

import unn  # noqa: F401  (registers the envs)
from unn.envs.double_catcher import (
    SUCCESS_ANGLE,
    SUCCESS_POSITION,
    SUCCESS_STEPS,
    DoubleCatcherTask,
    target_errors,
)
from unn.envs.tasks import get_task
from unn.evaluation import Step, evaluate
from unn.experiments.artifacts import load_policy

CHECKPOINTS = (30, 60, 100, 300, 499)
"""Steps at which the beam's height above the target is reported."""
APART_STEP = 50
"""Step at which the distance between the two bars holding the beam is reported (before most falls)."""
OMEGA = DoubleCatcherTask.task_obs.index("beam_omega")
REACH_STEP = 100
"""Step at which each bar's distance from its arm's base is reported, where both bars hold the beam."""
BEFORE_LOSS = 5
"""Steps before the bars last held the beam together at which a dropped beam's spin is reported."""


def _median(values: np.ndarray) -> float:
    values = values[~np.isnan(values)]
    return float(np.median(values)) if values.size else float("nan")


def diagnose(run: str, n_presets: int, num_envs: int = 64) -> dict[str, float]:
    if run == "oracle":
        task = get_task("double-catcher")
        policy, env_id, env_kwargs = task.make_oracle(), task.env_id, task.env_kwargs()
        max_steps = task.max_episode_steps
    else:
        policy, config = load_policy(run)
        env_id, env_kwargs, max_steps = config.env_id, config.env_kwargs(), config.env.spec.max_episode_steps
    first_both, d_pos, d_ori = np.full(n_presets, -1), np.zeros(n_presets), np.zeros(n_presets)
    height: dict[int, list[float]] = {t: [] for t in CHECKPOINTS}
    apart = np.full(n_presets, np.nan)  # the bar centres' distance at step APART_STEP, where both hold the beam
    tilt = np.full((2, n_presets), np.nan)  # each bar's angle to the beam at step APART_STEP (rad, 0: parallel)
    stretch = np.full((2, n_presets), np.nan)  # each bar's distance from its base / the arm's reach, at REACH_STEP
    spin = np.full((n_presets, max_steps), np.nan)  # the beam's angular speed (rad/s), per step
    last_both = np.full(n_presets, -1)

    def watch(step: Step) -> None:
        live, presets = step.live, step.presets[step.live]
        both = step.info["contact_0"] & step.info["contact_1"]
        first_both[presets] = np.where(both[live] & (first_both[presets] < 0), step.t, first_both[presets])
        last_both[presets] = np.where(both[live], step.t, last_both[presets])
        spin[presets, step.t] = np.abs(step.task.observe()["task"][live, OMEGA])
        pos, ori = target_errors(step.task.beam_pose, step.task.target)
        d_pos[presets], d_ori[presets] = pos[live], ori[live]  # at the episode's last step, in the end
        if step.t == APART_STEP:
            gap = np.linalg.norm(step.task.bars[0][:, :2] - step.task.bars[1][:, :2], axis=-1)
            apart[presets] = np.where(both[live], gap[live], np.nan)
            beam = step.task.beam_pose[:, 2]
            for k, bar in enumerate(step.task.bars):  # the angle between two lines: 0 .. pi/2
                cos = np.abs(bar[:, 2] * np.cos(beam) + bar[:, 3] * np.sin(beam))
                tilt[k, presets] = np.where(both[live], np.arccos(np.minimum(cos, 1.0))[live], np.nan)
        if step.t == REACH_STEP:
            for k, (bar, arm) in enumerate(zip(step.task.bars, step.task.body_arms, strict=True)):
                share = np.linalg.norm(bar[:, :2] - np.asarray(arm.base), axis=-1) / arm.reach
                stretch[k, presets] = np.where(both[live], share[live], np.nan)
        if step.t in height:
            height[step.t] += list((step.task.beam_pose[:, 1] - step.task.target[:, 1])[live & both])

    result = evaluate(env_id, policy, n_presets, num_envs=num_envs, watch=watch, **env_kwargs)
    held, full, nan = result.held, result.steps >= max_steps, float("nan")
    dropped = ~full & (first_both >= 0)
    before = np.maximum(last_both[dropped] - BEFORE_LOSS, 0)  # per dropped episode, and full-length ones then
    spin_dropped = spin[dropped, before] if dropped.any() else np.full(1, nan)
    spin_full = spin[full][:, before] if dropped.any() and full.any() else np.full(1, nan)
    out = {
        "successes": float(result.success.sum()),
        "ended early": float(np.mean(~full)),
        "ended early: after both bars held it": float(np.mean(first_both[~full] >= 0)) if (~full).any() else nan,
        "dropped after both bars held it (of all episodes)": float(np.mean(dropped)),
        f"dropped: beam spin {BEFORE_LOSS} steps before the bars lose it (median, rad/s)": _median(spin_dropped),
        "full-length: beam spin at those same steps (median, rad/s)": _median(spin_full.ravel()),
        "ended early: median step of the fall": _median(result.steps[~full].astype(float)),
        f"bars apart at step {APART_STEP}, full-length (median, m)": _median(apart[full]),
        f"bars apart at step {APART_STEP}, ended early (median, m)": _median(apart[~full]),
        **{
            f"bar {k} to beam at step {APART_STEP}, {which} (median, rad)": _median(tilt[k][rows])
            for k in (0, 1)
            for which, rows in (("full-length", full), ("ended early", ~full))
        },
        **{
            f"bar {k} from its base at step {REACH_STEP}, of the arm's reach (median)": _median(stretch[k])
            for k in (0, 1)
        },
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
    parser.add_argument("runs", nargs="+", help="trained double-catcher run folders, or oracle")
    parser.add_argument("--presets", type=int, default=128)
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", UserWarning)  # files of older versions carry no checksum
    for run in args.runs:
        print(f"{run} ({args.presets} presets):")
        for key, value in diagnose(run, args.presets).items():
            print(f"  {key:68s} {value:8.3f}")


if __name__ == "__main__":
    main()
