"""The task registry: every task's name, env id, robots, presets and oracle, in one place.

The command line, training, the run folders, ``unn reproduce`` and the benchmarks know a task
only through its `TaskSpec` here: ``get_task("double-catcher").n_robots``, never a string check
of its name. Adding a task is one `TaskSpec` plus its env module (see the README, "Add a task")::

    register_task(TaskSpec(
        name="reach", env_id="me/Reach-v0",
        entry_point="my_tasks.reach:ReachEnv", vector_entry_point="my_tasks.reach:ReachVectorEnv",
        n_robots=1, n_presets=100, default_robots=("arm3",), oracle="my_tasks.reach:ReachOracle",
    ))

Conventions every task follows, so that the rest of the code needs no per-task branch: its env
takes its arm as ``robot=`` when it has one robot and as ``robots=`` (a tuple) when it has
several; its oracle is built the same way, from the arm or the tuple of arms. A task whose env also takes
robot changes (`unn.robots.changes`) as ``change=`` (the `RobotChange` of its arm, or a tuple of
one `RobotChange` or None per arm) says so with ``takes_changes=True``; `TaskSpec.env_kwargs` then
accepts ``changes`` (``--change``, ``unn adapt``), and `TaskSpec.make_oracle` tells its oracle of them
with the same ``change=`` argument (an oracle told of the change: the feasibility reference of issue 13).

The oracle is named, not imported: a scripted controller lives in `unn.control`, a layer above
the envs (it reads the envs' geometry), so the registry holds its ``"module:attribute"`` path, as
Gymnasium does for entry points, and imports it only when a caller (the CLI, an experiment, a
benchmark: layers above `unn.control`) asks for one with `TaskSpec.make_oracle`. Nothing in
`unn.envs` imports `unn.control`.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gymnasium.envs.registration import register, registry

from unn.envs.base import MAX_EPISODE_STEPS
from unn.envs.presets import CATCHER_PRESETS, DOUBLE_CATCHER_PRESETS
from unn.robots.changes import RobotChange, resolve_change
from unn.robots.spec import ArmSpec, resolve_arm

Robot = str | Path | ArmSpec
"""A robot as users give it: a preset name (``arm3``), a TOML arm file, or an `ArmSpec`."""
Change = RobotChange | str | Path | None
"""A robot change as users give it: a `RobotChange`, a [change] TOML file, ``"none"`` or None (unchanged)."""


@dataclass(frozen=True)
class TaskSpec:
    """One task: what the CLI, training, experiments and benchmarks need to know about it."""

    name: str
    """The task's name in configs and on the command line (``--task NAME``)."""
    env_id: str
    """Its Gymnasium id, versioned (``unn/Catcher-v1``): results name it."""
    entry_point: str | Callable[..., Any]
    """The single env (Gymnasium's ``entry_point``: ``"module:Class"`` or the class)."""
    vector_entry_point: str | Callable[..., Any]
    """The native vector env (Gymnasium's ``vector_entry_point``)."""
    n_robots: int
    """Arms in one episode."""
    n_presets: int
    """Fixed evaluation episodes, ``reset(options={"preset": i})`` for ``0 <= i < n_presets``."""
    default_robots: tuple[str, ...]
    """The robots when none are given (one per arm)."""
    oracle: str | Callable[..., Any] | None = None
    """The scripted controller that gives the ceiling on the presets: ``"module:attribute"`` (imported
    when first asked for) or a callable, called with the arm (one robot) or the tuple of arms; None if
    the task has none."""
    max_episode_steps: int = MAX_EPISODE_STEPS
    """The registered time limit (steps)."""
    takes_changes: bool = False
    """Its env takes robot changes as ``change=`` (module docstring)."""
    frame: tuple[str, ...] = ()
    """The object the task moves and, if any, where to: prefixes of task-observation entries (``("beam",
    "target")``: ``beam_x``, ``beam_y``, ``beam_vx``, ``beam_vy``, ``beam_cos``, ``beam_sin``, ``target_x``, ...),
    from which a notice can see the task in each bar's frame (`unn.policy.frames`). Empty: no object."""
    task_frame: bool = False
    """Whether its notices see that frame by default (`NetworkConfig.task_frame` overrides)."""
    potential: str | Callable[..., Any] | None = None
    """A potential for reward shaping (`PPOConfig.shaping`): ``"module:attribute"`` or a callable from a
    batch of observations to one number per env, higher nearer the goal; None if the task has none."""
    curriculum: bool = False
    """Whether its env has a training curriculum (`BatchedTask.set_curriculum`, `TrainConfig.curriculum_steps`)."""

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[a-z][a-z0-9-]*", self.name):
            raise ValueError(f"a task name is lower-case letters, digits and '-', got {self.name!r}")
        if not re.search(r"-v\d+$", self.env_id):
            raise ValueError(f"task {self.name}: env_id must end in its version (-v1), got {self.env_id!r}")
        for field, value in (("n_robots", self.n_robots), ("n_presets", self.n_presets)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"task {self.name}: {field} must be a positive integer, got {value!r}")
        object.__setattr__(self, "default_robots", tuple(self.default_robots))  # a list given is kept as a tuple
        object.__setattr__(self, "frame", tuple(self.frame))
        if self.task_frame and not self.frame:
            raise ValueError(f"task {self.name}: task_frame needs a frame (the object the task moves)")
        if len(self.default_robots) != self.n_robots:
            raise ValueError(
                f"task {self.name}: give {self.n_robots} default robot(s), got {list(self.default_robots)}"
            )

    @property
    def has_oracle(self) -> bool:
        return self.oracle is not None

    def arms(self, robots: Sequence[Robot] | None = None) -> tuple[ArmSpec, ...]:
        """The task's arms for ``robots`` (default: `default_robots`); a wrong count is a ValueError."""
        robots = self.default_robots if robots is None or len(robots) == 0 else tuple(robots)
        if len(robots) != self.n_robots:
            shown = [r.name if isinstance(r, ArmSpec) else str(r) for r in robots]
            raise ValueError(f"the {self.name} takes {self.n_robots} robot(s), got {shown}")
        return tuple(resolve_arm(r) for r in robots)

    def env_kwargs(self, robots: Sequence[Robot] | None = None, changes: Sequence[Change] = ()) -> dict[str, Any]:
        """The keyword arguments of `gym.make` / `gym.make_vec` for ``robots``, changed by ``changes``
        (`robot_changes`; a ``change`` entry only when some robot changes)."""
        arms = self.arms(robots)
        kwargs: dict[str, Any] = {"robot" if self.n_robots == 1 else "robots": self._robot_argument(arms)}
        resolved = self.robot_changes(changes, arms)
        if any(c is not None for c in resolved):
            kwargs["change"] = resolved[0] if self.n_robots == 1 else resolved
        return kwargs

    def robot_changes(
        self, changes: Sequence[Change], robots: Sequence[Robot] | None = None
    ) -> tuple[RobotChange | None, ...]:
        """One `RobotChange` or None (unchanged) per robot, each read and checked against its arm; no
        changes given is every robot unchanged. A task that does not take changes refuses any."""
        arms = self.arms(robots)
        if not changes:
            return (None,) * len(arms)
        if not self.takes_changes:
            raise ValueError(f"the {self.name} does not take robot changes, got {[str(c) for c in changes]}")
        if len(changes) != self.n_robots:
            raise ValueError(
                f"the {self.name} takes {self.n_robots} change(s) ('none' for an unchanged robot), "
                f"got {[str(c) for c in changes]}"
            )
        resolved = [None if isinstance(c, str) and c.lower() == "none" else resolve_change(c) for c in changes]
        steps = self.max_episode_steps  # a delay must be shorter than an episode
        return tuple(None if c is None else c.check(arm, steps) for c, arm in zip(resolved, arms, strict=True))

    def changes_in(self, env_kwargs: dict[str, Any]) -> tuple[RobotChange | None, ...]:
        """The `RobotChange` (or None) of each robot in keyword arguments made by `env_kwargs`."""
        change = env_kwargs.get("change")
        if change is None:
            return (None,) * self.n_robots
        return tuple(change) if isinstance(change, tuple) else (change,)

    def make_oracle(self, robots: Sequence[Robot] | None = None, changes: Sequence[Change] = ()) -> Any:
        """The task's scripted oracle for ``robots``, told of ``changes`` (as `env_kwargs` takes them: the
        oracle gets ``change=`` the way the env does, only when some robot changes); a task without an
        oracle is a ValueError."""
        if self.oracle is None:
            raise ValueError(f"the {self.name} has no scripted oracle")
        factory = _load(self.oracle) if isinstance(self.oracle, str) else self.oracle
        change = self.env_kwargs(robots, changes).get("change")
        arms = self._robot_argument(self.arms(robots))
        return factory(arms) if change is None else factory(arms, change=change)

    def potential_function(self) -> Callable[[dict[str, Any]], Any]:
        """The task's shaping potential (`potential`); a task without one is a ValueError."""
        if self.potential is None:
            raise ValueError(f"the {self.name} has no potential for reward shaping")
        return _load(self.potential) if isinstance(self.potential, str) else self.potential

    def preset_count(self, requested: int | None = None) -> int:
        """``requested`` presets (all of them when None), refused below 1 or beyond the task's own."""
        if requested is None:
            return self.n_presets
        if requested < 1:
            raise ValueError(f"a number of presets is at least 1, got {requested}")
        if requested > self.n_presets:
            raise ValueError(f"there are at most {self.n_presets} presets on the {self.name}, got {requested}")
        return requested

    def _robot_argument(self, arms: tuple[ArmSpec, ...]) -> ArmSpec | tuple[ArmSpec, ...]:
        return arms[0] if self.n_robots == 1 else arms


def _load(path: str) -> Callable[..., Any]:
    module, _, attribute = path.partition(":")
    return getattr(importlib.import_module(module), attribute)


_TASKS: dict[str, TaskSpec] = {}
"""The registry: every task by name (filled by `register_task`)."""


def register_task(spec: TaskSpec) -> TaskSpec:
    """Add a task to the registry and its env id to Gymnasium's; a name or id taken by another task is refused."""
    same = _TASKS.get(spec.name)
    if same is not None and same != spec:
        raise ValueError(f"task {spec.name!r} is registered already (as {same.env_id})")
    for other in _TASKS.values():
        if other.env_id == spec.env_id and other.name != spec.name:
            raise ValueError(f"env id {spec.env_id} is task {other.name!r}'s already")
    gym_spec = registry.get(spec.env_id)
    if gym_spec is not None and gym_spec.entry_point != spec.entry_point:
        raise ValueError(f"env id {spec.env_id} is registered in Gymnasium for {gym_spec.entry_point!r} already")
    _TASKS[spec.name] = spec
    if gym_spec is None:
        register(
            spec.env_id,
            entry_point=spec.entry_point,
            vector_entry_point=spec.vector_entry_point,
            max_episode_steps=spec.max_episode_steps,
        )
    return spec


def unregister_task(name: str) -> None:
    """Remove a task and its env id (a test's or a notebook's task, registered again after a change)."""
    spec = get_task(name)
    del _TASKS[name]
    registry.pop(spec.env_id, None)


def get_task(name: str) -> TaskSpec:
    """The registered task called ``name``; an unknown name is a ValueError listing the tasks."""
    try:
        return _TASKS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown task {name!r}; tasks are {task_names()}") from None


def task_of_env(env_id: str) -> TaskSpec:
    """The registered task whose env is ``env_id`` (a notice's `NoticeSignature.task_id`)."""
    for spec in _TASKS.values():
        if spec.env_id == env_id:
            return spec
    raise ValueError(f"no registered task has the env {env_id!r}; tasks are {task_names()}")


def task_names() -> list[str]:
    """The registered tasks' names, sorted."""
    return sorted(_TASKS)


CATCHER = register_task(
    TaskSpec(
        name="catcher",
        env_id="unn/Catcher-v1",
        entry_point="unn.envs.catcher:CatcherEnv",
        vector_entry_point="unn.envs.catcher:CatcherVectorEnv",
        n_robots=1,
        n_presets=CATCHER_PRESETS,
        default_robots=("arm3",),
        oracle="unn.control.oracle:CatcherOracle",
        takes_changes=True,
        frame=("ball",),
    )
)
"""The paper's catcher (section IV-B): an arm catches a falling ball on its bar."""
DOUBLE_CATCHER = register_task(
    TaskSpec(
        name="double-catcher",
        env_id="unn/DoubleCatcher-v1",
        entry_point="unn.envs.double_catcher:DoubleCatcherEnv",
        vector_entry_point="unn.envs.double_catcher:DoubleCatcherVectorEnv",
        n_robots=2,
        n_presets=DOUBLE_CATCHER_PRESETS,
        default_robots=("arm3", "arm3"),
        oracle="unn.control.double_oracle:DoubleCatcherOracle",
        takes_changes=True,
        frame=("beam", "target"),  # off by default: it did not make the catch reliable (README, issue 10)
        potential="unn.envs.double_catcher:beam_potential",
        curriculum=True,  # targets lifted towards the catch height early in training: off by default
    )
)
"""The paper's double-catcher (section IV-D): two arms catch a falling beam and carry it to a target."""
