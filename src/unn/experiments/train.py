"""``train(config) -> TrainResult``: one training job and its run folder.

A run folder holds ``config.json`` (the resolved config), ``metrics.csv`` and TensorBoard
events, ``checkpoint.pt`` (written atomically every few iterations) and the final artifacts:
``notice.pt`` and ``bases_<k>.pt`` per robot, or ``agent.pt`` for the baseline, plus
``eval.json`` and, written last, ``train.json`` (steps and wall time). A run killed at any
moment continues from its last checkpoint with ``resume=True``, computing the same numbers as
an uninterrupted run (see `unn.experiments.run_folder`). A job is checked whole before anything
is written (`check_job`): a refused job leaves no folder and no file.

Three kinds of job (``agent``):

* ``notice``: train a notice through fixed bases of type A or B, one per robot;
* ``baseline``: the paper's R_j, plain PPO from the whole observation to joint velocities;
* ``bases``: under a frozen notice (``notice_path``), train output bases of type C or D.
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from unn.algorithm.ppo import PPO, PPOConfig
from unn.bases.files import check_base_type, load_bases, make_bases, save_bases
from unn.envs import CATCHER_ID, DOUBLE_CATCHER_ID
from unn.envs.catcher import CatcherTask
from unn.envs.double_catcher import DoubleCatcherTask
from unn.envs.physics import MAX_WORLDS
from unn.evaluation import evaluate
from unn.experiments.run_folder import (
    CHECKPOINT,
    CONFIG,
    MetricsLog,
    check_run_folder,
    load_checkpoint,
    run_lock,
    save_checkpoint,
)
from unn.files import atomic_torch_save, atomic_write, remove_stale_temp_files
from unn.policy.agents import Agent, BaseAgent, BaselineAgent, NoticeAgent
from unn.policy.notice import Notice, NoticeSignature
from unn.robots.spec import resolve_arm

TASK_IDS = {"catcher": CATCHER_ID, "double-catcher": DOUBLE_CATCHER_ID}
TASK_PRESETS = {"catcher": CatcherTask.n_presets, "double-catcher": DoubleCatcherTask.n_presets}
"""Evaluation presets of each task: 2000 for the catcher, 1500 for the double-catcher."""
MAX_TOTAL_STEPS = 10**10
"""Largest training budget accepted (env steps): 2000 times the paper's longest runs (5M steps).
A budget beyond it is a typo (``--steps 1e30`` would otherwise train without end)."""
MAX_SEED = 2**32 - 1
"""Seeds are 0 .. 2^32 - 1, the range every generator here (numpy, torch, Gymnasium) takes."""
MAX_BATCH = 2**20
"""Largest rollout batch (num_envs x rollout steps): its stored inputs take about a gigabyte."""


def task_env_kwargs(task: str, robots: list | tuple) -> dict[str, Any]:
    """The env keyword arguments of ``task`` for ``robots`` (preset names, .toml paths or ArmSpecs)."""
    if task not in TASK_IDS:
        raise ValueError(f"unknown task {task!r}; tasks are {sorted(TASK_IDS)}")
    if task == "catcher":
        if len(robots) != 1:
            raise ValueError(f"the catcher takes one robot, got {list(robots)}")
        return {"robot": resolve_arm(robots[0])}
    if len(robots) != 2:
        raise ValueError(f"the double-catcher takes two robots, got {list(robots)}")
    return {"robots": tuple(resolve_arm(r) for r in robots)}


AGENTS = ("notice", "baseline", "bases")
BASELINE_FORMAT = "unn-baseline/1"


@dataclass
class TrainConfig:
    """One training job."""

    task: str = "catcher"
    """catcher or double-catcher."""
    robots: tuple[str, ...] = ("arm3",)
    """Robot presets or .toml arm files: one for catcher, two for double-catcher."""
    agent: str = "notice"
    """notice (bases A/B), baseline (no bases) or bases (train C/D under a frozen notice)."""
    bases: tuple[str, ...] = ("A",)
    """Base type per robot: A or B for agent=notice; C, D (or A, B for fixed robots) for agent=bases."""
    notice_path: str | None = None
    """The frozen notice, for agent=bases."""
    total_steps: int = 3_000_000
    """Training budget in env steps: at least one rollout batch, at most `MAX_TOTAL_STEPS`."""
    num_envs: int = 64
    seed: int = 0
    """0 .. 2^32 - 1."""
    eval_presets: int | None = None
    """Evaluate the final agent on presets 0 .. N-1 (0 to skip; None: all of the task's presets)."""
    checkpoint_every: int = 10
    """Iterations between checkpoints."""
    ppo: PPOConfig = field(default_factory=PPOConfig)

    def __post_init__(self) -> None:
        if isinstance(self.ppo, dict):
            self.ppo = PPOConfig(**self.ppo)
        self.robots, self.bases = tuple(self.robots), tuple(self.bases)
        if self.task not in TASK_IDS:
            raise ValueError(f"unknown task {self.task!r}; tasks are {sorted(TASK_IDS)}")
        if self.agent not in AGENTS:
            raise ValueError(f"unknown agent {self.agent!r}; agents are {list(AGENTS)}")
        expected = 1 if self.task == "catcher" else 2
        if len(self.robots) != expected:
            raise ValueError(f"the {self.task} takes {expected} robot(s), got {list(self.robots)}")
        for robot in self.robots:
            resolve_arm(robot)
        if self.agent != "baseline":
            if len(self.bases) == 1 and expected == 2:
                self.bases = self.bases * 2
            if len(self.bases) != expected:
                raise ValueError(f"give one base type per robot ({expected}), got {list(self.bases)}")
            for kind in self.bases:
                check_base_type(kind)
        if self.agent == "notice" and not set(self.bases) <= {"A", "B"}:
            raise ValueError(f"a notice is trained through fixed bases (A or B), got {list(self.bases)}")
        if self.agent == "bases":
            if self.notice_path is None:
                raise ValueError("agent=bases needs notice_path: the frozen notice to train bases under")
            if not set(self.bases) & {"C", "D"}:
                raise ValueError(f"agent=bases trains C or D bases, got {list(self.bases)}")
        n_presets = TASK_PRESETS[self.task]
        if self.eval_presets is None:
            self.eval_presets = n_presets
        self.total_steps = _whole("total_steps", self.total_steps, 1, MAX_TOTAL_STEPS)
        self.num_envs = _whole("num_envs", self.num_envs, 1, MAX_WORLDS)
        self.seed = _whole("seed", self.seed, 0, MAX_SEED)
        self.checkpoint_every = _whole("checkpoint_every", self.checkpoint_every, 1, None)
        self.eval_presets = _whole("eval_presets", self.eval_presets, 0, n_presets, f"the {self.task}'s presets")
        batch = self.num_envs * self.ppo.num_steps
        if batch > MAX_BATCH:
            raise ValueError(f"a rollout batch of num_envs x rollout = {batch} is more than {MAX_BATCH} transitions")
        if self.total_steps < batch:
            raise ValueError(
                f"TrainConfig.total_steps = {self.total_steps} is less than one rollout batch "
                f"(num_envs x rollout = {self.num_envs} x {self.ppo.num_steps} = {batch})"
            )

    @property
    def env_id(self) -> str:
        return TASK_IDS[self.task]

    def env_kwargs(self) -> dict[str, Any]:
        return task_env_kwargs(self.task, self.robots)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown config field(s) {unknown}; known fields are {sorted(known)}")
        return cls(**data)


def _whole(name: str, value: Any, low: int, high: int | None, what: str = "") -> int:
    """``value`` as an int in ``low .. high``, or a ValueError naming the field (floats must be whole)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"TrainConfig.{name} must be a whole number, got {value!r}")
    if isinstance(value, float | np.floating) and not (math.isfinite(value) and float(value).is_integer()):
        raise ValueError(f"TrainConfig.{name} must be a whole number, got {value}")
    number = int(value)
    if number < low or (high is not None and number > high):
        limit = f"at least {low}" if high is None else f"in {low} .. {high}" + (f" ({what})" if what else "")
        raise ValueError(f"TrainConfig.{name} must be {limit}, got {number}")
    return number


@dataclass
class TrainResult:
    run_dir: Path
    global_step: int
    seconds: float
    eval: dict[str, Any] | None
    curve: list[dict[str, float]]


def signature_for(env: gym.vector.VectorEnv, env_id: str) -> NoticeSignature:
    task = env.unwrapped.task
    return NoticeSignature(env_id, task.version, len(task.arms) if hasattr(task, "arms") else 1, tuple(task.task_obs))


def build_agent(config: TrainConfig, env: gym.vector.VectorEnv, run_dir: Path, notice: Notice | None) -> Agent:
    """The agent of a job, with its bases built (B fitted, C initialized) and saved to the run folder.

    ``notice`` is the frozen notice of an ``agent=bases`` job (`frozen_notice`).
    """
    arms = [resolve_arm(r) for r in config.robots]
    n_obs = sum(int(np.prod(space.shape)) for space in env.single_observation_space.values())
    if config.agent == "baseline":
        return BaselineAgent(n_obs, int(np.prod(env.single_action_space.shape)))
    inputs, outputs = [], []
    for k, (arm, kind) in enumerate(zip(arms, config.bases, strict=True)):
        path = run_dir / f"bases_{k}.pt"
        if path.exists():  # resuming: the bases were built (and B fitted) before
            _, input_base, output_base = load_bases(path, arm)
        else:
            input_base, output_base = make_bases(arm, kind, seed=config.seed + 17 * k)
            save_bases(path, arm, input_base, output_base)
        inputs.append(input_base)
        outputs.append(output_base)
    if config.agent == "notice":
        return NoticeAgent(Notice(signature_for(env, config.env_id)), inputs, outputs, n_obs)
    return BaseAgent(notice, inputs, outputs, n_obs)


def frozen_notice(config: TrainConfig, env: gym.vector.VectorEnv) -> Notice | None:
    """The notice an ``agent=bases`` job trains under, checked against the task (None for other jobs)."""
    if config.agent != "bases":
        return None
    return Notice.load(config.notice_path, expected=signature_for(env, config.env_id))


def make_train_env(config: TrainConfig) -> gym.vector.VectorEnv:
    return gym.make_vec(
        config.env_id,
        num_envs=config.num_envs,
        vectorization_mode="vector_entry_point",
        autoreset_mode="SameStep",
        **config.env_kwargs(),
    )


def check_job(config: TrainConfig, run_dir: str | Path, resume: bool = False) -> None:
    """Everything `train` refuses, checked without writing anything: the run folder (writable,
    empty or a run of this config to resume), the env, and the frozen notice's file and interface."""
    check_run_folder(Path(run_dir), config.to_dict(), resume)
    env = make_train_env(config)
    try:
        frozen_notice(config, env)
    finally:
        env.close()


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C (or any KeyboardInterrupt) stopped `train`; its run folder keeps its last checkpoint."""

    def __init__(self, run_dir: Path, step: int, checkpoint_step: int | None) -> None:
        self.run_dir, self.step, self.checkpoint_step = run_dir, step, checkpoint_step
        if checkpoint_step is None:
            where = " (from the start: there is no checkpoint yet)"
        elif checkpoint_step != step:
            where = f" (from its checkpoint at step {checkpoint_step})"
        else:
            where = ""
        super().__init__(f"interrupted at step {step}; continue with --resume{where}")


def train(config: TrainConfig, run_dir: str | Path, resume: bool = False, progress: Any = None) -> TrainResult:
    """Run one training job in ``run_dir``; ``progress(step, total)`` is called after each iteration.

    Raises ValueError (nothing written) for a job `check_job` refuses, `unn.files.FolderBusy`
    when another process trains in the folder, `TrainingInterrupted` on Ctrl-C, and OSError
    naming the file when a write fails (a full disk); the last checkpoint survives all of these.
    """
    run_dir = Path(run_dir)
    check_run_folder(run_dir, config.to_dict(), resume)
    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    env = make_train_env(config)
    notice = frozen_notice(config, env)
    ppo = None
    checkpoint = {"step": None}  # the step of the last checkpoint on disk, kept up to date by the loop
    try:
        with run_lock(run_dir):
            # Read again under the lock: another process may have written the folder meanwhile.
            previous = check_run_folder(run_dir, config.to_dict(), resume)
            remove_stale_temp_files(run_dir)  # what a writer killed mid-write left
            atomic_write(run_dir / CONFIG, json.dumps(config.to_dict(), indent=2))
            agent = build_agent(config, env, run_dir, notice)
            ppo = PPO(agent, env, config.ppo, config.total_steps, config.seed)
            seconds_before = 0.0
            if previous is not None and previous.checkpoint is not None:
                seconds_before = load_checkpoint(previous.checkpoint, ppo, config.seed, run_dir / CHECKPOINT)
                checkpoint["step"] = ppo.global_step
            metrics = MetricsLog(run_dir, previous)
            try:
                result = _train_loop(config, run_dir, ppo, agent, metrics, seconds_before, progress, checkpoint)
            finally:
                metrics.close()
    except KeyboardInterrupt:
        raise TrainingInterrupted(run_dir, ppo.global_step if ppo is not None else 0, checkpoint["step"]) from None
    finally:
        env.close()
    return result


def _train_loop(
    config: TrainConfig,
    run_dir: Path,
    ppo: PPO,
    agent: Agent,
    metrics: MetricsLog,
    seconds_before: float,
    progress: Any,
    checkpoint: dict[str, int | None],
) -> TrainResult:
    """The iterations left, checkpointed; then the artifacts and the final evaluation."""
    start = time.perf_counter()
    while ppo.iteration < ppo.iterations:
        stats, log = ppo.iterate()
        row = {
            "step": ppo.global_step,
            "episodes": len(log.returns),
            "return_mean": float(np.mean(log.returns)) if log.returns else float("nan"),
            "length_mean": float(np.mean(log.lengths)) if log.lengths else float("nan"),
            "success_rate": float(np.mean(log.successes)) if log.successes else float("nan"),
            **stats,
        }
        metrics.write(row)
        if ppo.iteration % config.checkpoint_every == 0 or ppo.iteration == ppo.iterations:
            save_checkpoint(run_dir / CHECKPOINT, ppo, seconds_before + time.perf_counter() - start)
            checkpoint["step"] = ppo.global_step
        if progress is not None:
            progress(ppo.global_step, ppo.iterations * ppo.batch_size)
    seconds = seconds_before + time.perf_counter() - start

    save_artifacts(agent, config, run_dir)
    summary = None
    if config.eval_presets:
        result = evaluate(config.env_id, agent, config.eval_presets, num_envs=config.num_envs, **config.env_kwargs())
        summary = {**result.summary(), "train_seconds": seconds, "train_steps": ppo.global_step}
        buffer = io.BytesIO()
        np.savez(buffer, presets=result.presets, returns=result.returns, success=result.success)
        atomic_write(run_dir / "eval_presets.npz", buffer.getvalue())
        atomic_write(run_dir / "eval.json", json.dumps(summary, indent=2))
    # Written last: its presence says the run is complete.
    atomic_write(run_dir / "train.json", json.dumps({"steps": ppo.global_step, "seconds": seconds}, indent=2))
    return TrainResult(run_dir, ppo.global_step, seconds, summary, metrics.rows)


def save_artifacts(agent: Agent, config: TrainConfig, run_dir: Path) -> None:
    """The job's products: the notice and each robot's bases, or the baseline's networks."""
    if isinstance(agent, (NoticeAgent, BaseAgent)):  # a bases run keeps a copy of its frozen notice
        agent.notice.save(run_dir / "notice.pt")
    if isinstance(agent, (NoticeAgent, BaseAgent)):
        for k, (robot, i, o) in enumerate(zip(config.robots, agent.inputs, agent.outputs, strict=True)):
            save_bases(run_dir / f"bases_{k}.pt", resolve_arm(robot), i, o)
    if isinstance(agent, BaselineAgent):
        atomic_torch_save(
            {"format": BASELINE_FORMAT, "config": config.to_dict(), "state": agent.state_dict()}, run_dir / "agent.pt"
        )
