"""``adapt(config) -> AdaptResult``: a deployed notice on a robot that changed, and its recovery.

Lifelong adaptation (issue 13): the notice stays frozen; only the robot-specific parts are
obtained again, from the changed robot's own experience. `adapt` measures, on the same presets:

* ``before``: the deployed policy (notice + its bases) on the robot as it was;
* ``after``: the same policy on the changed robot (the drop);
* ``S bases``: the notice through self-supervised bases fitted on babbling of the changed robot
  (no task reward, no model; `unn.bases.self_supervised`);
* ``C bases``: the notice through C output bases trained by PPO on the changed robot, the notice
  frozen (`unn.experiments.train`, ``agent = "bases"``).

Each recovery row says what it cost: env steps on the changed robot, that much robot time, and
the wall time here. Not yet here (issue 13 item 3): fine-tuning notice and bases together, a
baseline from scratch, the notice retrained from scratch, the steps to 95 % of the pre-change
successes and their curves.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from unn.algorithm.ppo import PPOConfig
from unn.bases.files import BasesConfig, make_bases, save_bases
from unn.envs.physics import PhysicsConfig
from unn.envs.tasks import CATCHER
from unn.evaluation import Policy, evaluate
from unn.experiments.artifacts import load_policy, run_config, transfer_policy
from unn.experiments.train import EnvConfig, TrainConfig, train
from unn.files import atomic_write
from unn.policy.agents import ModularPolicy
from unn.policy.notice import PolicyNetwork
from unn.robots.spec import resolve_arm

RESULT = "adapt.json"


@dataclass
class AdaptConfig:
    """One adaptation study: a deployed notice, a change, the recoveries' budgets."""

    run: str
    """A run folder of a trained notice (its notice and bases are the deployed policy), or a notice file
    (deployed through A bases on `robots`)."""
    change: tuple[str, ...]
    """The [change] TOML file of each robot ('none' for an unchanged one)."""
    out: str
    """Folder for the result table and the recoveries' artifacts (must be new or empty)."""
    robots: tuple[str, ...] = ()
    """The robots, for a notice file (a run folder names its own)."""
    task: str = CATCHER.name
    """The task, for a notice file."""
    presets: int = 200
    """Evaluate on presets 0 .. N-1, the same for every row."""
    c_steps: int = 200_000
    """(b): PPO env steps of the C output bases on the changed robot."""
    bases: BasesConfig = field(default_factory=BasesConfig)
    """Budgets of the S bases' babbling and fitting, and of the C bases' initialization."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """(b): PPO's settings for the C bases."""
    seed: int = 0
    num_envs: int = 64


@dataclass
class AdaptResult:
    rows: list[dict[str, Any]]
    """One row per line of the table: ``method``, ``successes``, ``episodes``, ``env_steps``,
    ``robot_seconds``, ``wall_seconds`` (costs of obtaining the bases; 0 for before/after)."""
    path: Path


def _deployed(config: AdaptConfig) -> tuple[Policy, PolicyNetwork, Path, str, tuple[str, ...]]:
    """The deployed policy, its notice and the notice file, the task and the robots."""
    path = Path(config.run)
    if path.is_dir():
        run = run_config(path)
        policy, _ = load_policy(path)
        return policy, policy.notice, path / "notice.pt", run.env.task, tuple(run.env.robots)
    if not config.robots:
        raise ValueError(f"{path} is a notice file: give the robot(s) it is deployed on (--robot)")
    policy = transfer_policy(path, config.task, config.robots, ["A"] * len(config.robots), seed=config.seed)
    return policy, policy.notice, path, config.task, tuple(config.robots)


def adapt(config: AdaptConfig, log: Callable[[str], None] = print) -> AdaptResult:
    """Measure the drop and the recoveries (module docstring); writes ``adapt.json`` in ``config.out``.

    Everything is checked before the long work: the run or notice, the change files against the
    robots, and that the output folder is new or empty.
    """
    out = Path(config.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"output folder {out} is not empty: choose another --out")
    policy, notice, notice_path, task, robots = _deployed(config)
    env = EnvConfig(task=task, robots=robots, num_envs=config.num_envs)  # checks task and robots
    presets = env.spec.preset_count(config.presets)
    plain_kwargs = env.env_kwargs()
    changed_kwargs = env.spec.env_kwargs(robots, config.change)
    changes = env.spec.changes_in(changed_kwargs)
    if all(c is None for c in changes):
        raise ValueError(f"the change files {list(config.change)} change nothing")
    label = "; ".join("unchanged" if c is None else c.label() for c in changes)
    rows: list[dict[str, Any]] = []

    def measure(method: str, deployed: Policy, kwargs: dict, steps: int = 0, seconds: float = 0.0) -> dict:
        result = evaluate(env.env_id, deployed, presets, num_envs=config.num_envs, **kwargs)
        s = result.summary()
        row = {
            "method": method,
            "successes": s["successes"],
            "episodes": s["episodes"],
            "mean_return": s["mean_return"],
            "env_steps": steps,
            "robot_seconds": steps * PhysicsConfig().dt,
            "wall_seconds": seconds,
        }
        rows.append(row)
        log(f"{method}: {s['successes']}/{s['episodes']} successes ({steps} env steps, {seconds:.0f} s)")
        return row

    log(f"adapting {config.run} on {task} {list(robots)} to: {label}")
    measure("before (deployed, unchanged robot)", policy, plain_kwargs)
    measure("after (deployed, changed robot)", policy, changed_kwargs)
    out.mkdir(parents=True, exist_ok=True)

    # (a) S bases: babbling on the changed robot, then supervised fits; no task reward.
    start = time.perf_counter()
    inputs, outputs = [], []
    for k, (robot, change) in enumerate(zip(robots, changes, strict=True)):
        arm = resolve_arm(robot)
        i, o = make_bases(arm, "S", config.seed + 17 * k, config.bases, change=change)
        save_bases(out / f"s_bases_{k}.pt", arm, i, o)
        inputs.append(i)
        outputs.append(o)
    babbling = config.bases.babble_samples * len(robots)
    measure("S bases (babbling, no reward)", ModularPolicy(notice, inputs, outputs), changed_kwargs, babbling,
            time.perf_counter() - start)  # fmt: skip

    # (b) C bases: PPO on the task reward under the frozen notice, on the changed robot.
    c_config = TrainConfig(
        agent="bases",
        notice_path=str(notice_path),
        total_steps=config.c_steps,
        seed=config.seed,
        eval_presets=0,
        env=EnvConfig(task=task, robots=robots, num_envs=config.num_envs, change=tuple(config.change)),
        bases=BasesConfig(**{**asdict(config.bases), "types": ("C",) * len(robots)}),
        ppo=config.ppo,
    )
    trained = train(c_config, out / "c_bases")
    c_policy, _ = load_policy(out / "c_bases")
    measure("C bases (PPO, frozen notice)", c_policy, changed_kwargs, trained.global_step, trained.seconds)

    payload = {"run": str(config.run), "task": task, "robots": list(robots), "change": label, "rows": rows}
    path = out / RESULT
    atomic_write(path, json.dumps(payload, indent=2))
    return AdaptResult(rows, path)
