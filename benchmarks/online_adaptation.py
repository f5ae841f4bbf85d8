"""A robot that changes in the middle of an episode: does the online output base get the skill back?
(issue 13 item 5)

    python benchmarks/online_adaptation.py [--notice FILE] [--robots arm3 arm5] [--changes FILE...]
        [--at 100] [--until STEP] [--worlds 64] [--episodes 2]
    python benchmarks/online_adaptation.py --task double-catcher [--robots arm3 arm3] [--arm 0] ...

Each of ``--worlds`` worlds lives ``--episodes`` episodes back to back (world w plays presets w, w +
worlds, ...). At step ``--at`` of the first episode its robot changes (`BatchedTask.change_robots`:
a joint seizes where it is, a motor weakens, ...) and stays changed. On the double-catcher (``--task
double-catcher``) ``--robots`` is the pair and only arm ``--arm`` changes; a success is then the
pair's. The notice drives it zero-shot through A bases, once with the fixed A output base and once
with the online one (`unn.bases.online.OnlineOutputBase`, which learns each joint's response from
its own commands as it runs). Printed per robot, change and output base: the successes of each
episode of the life (the first is the one the change hit), and the env steps from the change to the
end of the world's first successful episode after it ("steps until success returns", median over the
worlds that got it back, and how many did not within the life), and for the online base how many
steps after the change its estimates settled ("learnt in": median over worlds of the last step at
which a joint's response was more than 0.1 from where the first episode left it). The row "none"
changes to the unchanged robot at the same step: the control. With ``--until`` the fault is
transient: at that step of the first episode the robot is mended (it changes back to the unchanged
robot) and stays so, which asks whether the online base trusts a joint that answers again.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import unn  # noqa: F401  (registers the envs)
from unn.envs.base import MAX_EPISODE_STEPS
from unn.envs.tasks import CATCHER, DOUBLE_CATCHER, get_task
from unn.evaluation import Step, evaluate
from unn.experiments.artifacts import transfer_policy
from unn.robots.changes import load_change

NOTICES = {
    CATCHER.name: "pretrained/catcher_arm3_A_study2_s0.pt",
    DOUBLE_CATCHER.name: "pretrained/double_catcher_arm3_arm3_A_bound_s1.pt",
}
CHANGES = ("locked_joint", "weak_motor", "friction", "payload", "encoder_offset")


def life(
    notice: str,
    task: str,
    robots: list[str],
    change_file: str | None,
    online: bool,
    at: int,
    worlds: int,
    episodes: int,
    until: int | None = None,
    arm: int = 0,
):
    """Successes ``(episodes, worlds)`` and episode lengths of one life per world; arm ``arm`` changes."""
    spec = get_task(task)
    change = None if change_file is None else load_change(change_file)
    changed = [change if k == arm else None for k in range(len(robots))]
    policy = transfer_policy(notice, task, robots, ["A"] * len(robots), online=online)

    gains: list[np.ndarray] = []  # the changed arm's joint responses after each step of the first episode

    def watch(step: Step) -> None:
        if step.presets[0] != 0:  # the first episode of every world
            return
        if step.t == at:
            step.task.change_robots(changed)
        if step.t == until:
            step.task.change_robots(None)
        if online and step.t >= at:
            gains.append(policy.outputs[arm].memory.gains(worlds))  # type: ignore[attr-defined]  (an OnlineOutputBase)

    result = evaluate(spec.env_id, policy, worlds * episodes, num_envs=worlds, watch=watch, **spec.env_kwargs(robots))
    return result.success.reshape(episodes, worlds), result.steps.reshape(episodes, worlds), gains


def steps_to_learn(gains: list[np.ndarray], tolerance: float = 0.1) -> float:
    """Median over worlds of the steps after the change until every joint's response stays within
    ``tolerance`` of where it is at the end of the first episode (NaN without an online base)."""
    if not gains:
        return float("nan")
    g = np.stack(gains)  # (steps, worlds, joints)
    off = (np.abs(g - g[-1]) > tolerance).any(axis=-1)  # (steps, worlds)
    last_off = np.where(off.any(axis=0), len(g) - np.argmax(off[::-1], axis=0), 0)
    return float(np.median(last_off))


def steps_until_success(success: np.ndarray, steps: np.ndarray, at: int) -> np.ndarray:
    """Per world: env steps from the change (step ``at`` of episode 0) to the end of its first successful
    episode, NaN if none succeeded."""
    elapsed = np.cumsum(steps, axis=0) - at
    first = np.argmax(success, axis=0)
    return np.where(success.any(axis=0), elapsed[first, np.arange(success.shape[1])], np.nan)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default=CATCHER.name, choices=sorted(NOTICES))
    parser.add_argument("--notice", help="default: the pretrained notice of the task (catcher: arm3 study2 s0)")
    parser.add_argument("--robots", nargs="+", help="catcher: each a row (default arm3 arm5); double-catcher: the pair")
    parser.add_argument("--arm", type=int, default=0, help="double-catcher: the arm that changes (0: left)")
    parser.add_argument("--changes", nargs="+", default=[f"experiments/changes/{c}.toml" for c in CHANGES])
    parser.add_argument("--at", type=int, default=100, help="the step of the first episode at which the robot changes")
    parser.add_argument("--until", type=int, help="the step of the first episode at which the robot is mended")
    parser.add_argument("--worlds", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=2)
    args = parser.parse_args()
    if args.until is not None and not args.at < args.until < MAX_EPISODE_STEPS:
        parser.error(f"--until must be after --at ({args.at}) and within an episode (< {MAX_EPISODE_STEPS})")
    pair = get_task(args.task).n_robots == 2
    notice = args.notice or NOTICES[args.task]
    robots = args.robots or (list(get_task(args.task).default_robots) if pair else ["arm3", "arm5"])
    if pair and (len(robots) != 2 or args.arm not in (0, 1)):
        parser.error("the double-catcher takes --robots LEFT RIGHT and --arm 0 or 1")
    if not pair and args.arm != 0:
        parser.error("--arm chooses the changing arm of the double-catcher; the catcher has one (0)")
    rows = [robots] if pair else [[robot] for robot in robots]
    mended = "" if args.until is None else f", mended at step {args.until}"
    where = f", arm {args.arm} changes" if pair else ""
    print(f"notice {notice}, change at step {args.at}{mended}{where}, {args.worlds} worlds x {args.episodes} episodes")
    print("robot  change          base    successes per episode  success back after (median steps)  never  learnt in")
    for row in rows:
        for change_file in [None, *args.changes]:
            name = "none" if change_file is None else Path(change_file).stem
            for online in (False, True):
                start = time.perf_counter()
                success, steps, gains = life(
                    notice, args.task, row, change_file, online, args.at, args.worlds, args.episodes, args.until,
                    args.arm,
                )  # fmt: skip
                back = steps_until_success(success, steps, args.at)
                median = np.nanmedian(back) if np.isfinite(back).any() else float("nan")
                counts = " ".join(f"{int(s)}/{args.worlds}" for s in success.sum(axis=1))
                seconds = time.perf_counter() - start
                print(
                    f"{'+'.join(row):6} {name:15} {'online' if online else 'A':7} {counts:22} {median:14.0f}"
                    f"{int(np.isnan(back).sum()):25} {steps_to_learn(gains):10.0f}   ({seconds:.0f} s)",
                    flush=True,
                )


if __name__ == "__main__":
    main()
