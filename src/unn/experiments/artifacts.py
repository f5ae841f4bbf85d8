"""Turning run folders and notice files back into policies: evaluation and transfer."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym

from unn.bases.analytical import AnalyticalOutputBase
from unn.bases.files import FIXED_TYPES, BasesConfig, load_bases, make_bases
from unn.bases.online import PREDICT, OnlineOutputBase
from unn.envs.tasks import Change, Robot, TaskSpec, get_task, task_of_env
from unn.experiments.run_folder import CONFIG, LEGACY_CONFIG, read_run_config
from unn.experiments.train import BASELINE_FORMATS, TrainConfig, observation_size, signature_for
from unn.files import read_torch_file
from unn.policy.agents import ModularPolicy, baseline
from unn.policy.notice import Notice
from unn.robots.spec import resolve_arm


def run_config(run_dir: str | Path) -> TrainConfig:
    config = read_run_config(run_dir)
    if config is None:
        raise ValueError(f"{run_dir} is not a run folder (no {CONFIG}, nor the {LEGACY_CONFIG} of older versions)")
    return config


def load_policy(run_dir: str | Path) -> tuple[ModularPolicy, TrainConfig]:
    """The deterministic policy a finished run produced, and its config."""
    run_dir = Path(run_dir)
    config = run_config(run_dir)
    if config.agent == "baseline":
        path = run_dir / "agent.pt"
        payload = read_torch_file(path, "baseline agent")
        if (found := payload.get("format")) not in BASELINE_FORMATS:
            raise ValueError(f"{path} is not a baseline agent file (format {found!r}, expected {BASELINE_FORMATS[0]})")
        env = _env(config.env_id, config.env_kwargs())
        net = config.network
        arms = [resolve_arm(r) for r in config.env.robots]
        agent = baseline(arms, observation_size(env), net.hidden, net.critic_hidden)
        try:
            agent.load_state_dict(payload["state"])
        except (KeyError, TypeError, RuntimeError) as e:
            raise ValueError(f"{path} is a damaged baseline agent file: {type(e).__name__}") from None
        return agent, config
    notice = Notice.load(run_dir / "notice.pt")
    inputs, outputs = [], []
    for k, robot in enumerate(config.env.robots):
        _, i, o = load_bases(run_dir / f"bases_{k}.pt", resolve_arm(robot))
        inputs.append(i)
        outputs.append(o)
    return ModularPolicy(notice, inputs, outputs), config


def check_online(bases: Sequence[str], online: bool, predict: str) -> None:
    """`transfer_policy`'s ``online`` and ``predict`` against the base types, before any file is read."""
    if online and any(kind != "A" for kind in bases):
        raise ValueError(f"online adaptation wraps A output bases; got bases {list(bases)}")
    if predict not in PREDICT:
        raise ValueError(f"predict must be one of {', '.join(PREDICT)}; got {predict!r}")


def notice_task(path: str | Path) -> TaskSpec:
    """The task a notice file was trained on (its signature's env), so that a user need not name it."""
    return task_of_env(Notice.load(path).signature.task_id)


def transfer_policy(
    notice: str | Path | Notice,
    task: str | None,
    robots: Sequence[Robot],
    bases: Sequence[str],
    seed: int = 0,
    changes: Sequence[Change] = (),
    config: BasesConfig | None = None,
    online: bool = False,
    predict: str = "auto",
) -> ModularPolicy:
    """A notice (a file, or one in memory) plugged zero-shot into other robots through new bases of
    type A, B or S (or saved bases files), checked against the task's signature. ``task`` None: the
    notice's own (its signature's env). S bases babble on each robot as ``changes``
    (`TaskSpec.robot_changes`) make it. ``online``: the A output bases learn each joint's response while
    they run, and their actuation delay (`unn.bases.online.OnlineOutputBase`; ``predict``: who is given
    the state predicted across it, `unn.bases.online.PREDICT`); other base types are then refused."""
    check_online(bases, online, predict)
    name = "" if isinstance(notice, Notice) else str(notice)
    if task is None:  # the file is read once, and checked below
        notice = notice if isinstance(notice, Notice) else Notice.load(notice)
        spec = task_of_env(notice.signature.task_id)
    else:
        spec = get_task(task)
    arms = spec.arms(robots)
    robot_changes = spec.robot_changes(changes, arms)  # bad change files fail before a named task's notice is read
    expected = signature_for(_env(spec.env_id, spec.env_kwargs(arms)), spec.env_id)
    if isinstance(notice, Notice):
        notice.check_fits(expected, name)
    else:
        notice = Notice.load(notice, expected=expected)
    inputs, outputs = [], []
    for k, (arm, kind, change) in enumerate(zip(arms, bases, robot_changes, strict=True)):
        if kind.endswith(".pt"):
            _, i, o = load_bases(kind, arm)
        elif kind in FIXED_TYPES:
            i, o = make_bases(arm, kind, seed=seed + 17 * k, config=config, change=change)
        else:
            raise ValueError(f"zero-shot transfer uses bases of type A, B or S (or a bases .pt file), got {kind!r}")
        inputs.append(i)
        outputs.append(OnlineOutputBase(AnalyticalOutputBase(arm), predict=predict) if online else o)
    return ModularPolicy(notice, inputs, outputs)


def _env(env_id: str, kwargs: dict) -> gym.vector.VectorEnv:
    return gym.make_vec(env_id, num_envs=1, vectorization_mode="vector_entry_point", **kwargs)
