"""``train(config) -> TrainResult``: one training job and its run folder.

A run folder holds ``config.json`` (the resolved config), ``metrics.csv`` and TensorBoard
events, ``checkpoint.pt`` (written atomically every few iterations) and the final artifacts:
``notice.pt`` and ``bases_<k>.pt`` per robot, or ``agent.pt`` for the baseline, plus
``eval.json`` and, written last, ``train.json`` (steps and wall time). A run killed at any
moment continues from its last checkpoint with ``resume=True``.

Three kinds of job (``agent``):

* ``notice``: train a notice through fixed bases of type A or B, one per robot;
* ``baseline``: the paper's R_j, plain PPO from the whole observation to joint velocities;
* ``bases``: under a frozen notice (``notice_path``), train output bases of type C or D.
"""

from __future__ import annotations

import csv
import io
import json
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
from unn.evaluation import evaluate
from unn.files import atomic_torch_save, atomic_write, read_torch_file
from unn.policy.agents import Agent, BaseAgent, BaselineAgent, NoticeAgent
from unn.policy.notice import Notice, NoticeSignature
from unn.robots.spec import resolve_arm

TASK_IDS = {"catcher": CATCHER_ID, "double-catcher": DOUBLE_CATCHER_ID}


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
    """Training budget in env steps."""
    num_envs: int = 64
    seed: int = 0
    eval_presets: int = 2000
    """Evaluate the final agent on presets 0 .. N-1 (0 to skip)."""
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
        for name in ("total_steps", "num_envs", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainConfig.{name} must be at least 1, got {getattr(self, name)}")
        if self.eval_presets < 0:
            raise ValueError(f"TrainConfig.eval_presets must be >= 0, got {self.eval_presets}")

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


def build_agent(config: TrainConfig, env: gym.vector.VectorEnv, run_dir: Path) -> Agent:
    """The agent of a job, with its bases built (B fitted, C initialized) and saved to the run folder."""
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
    signature = signature_for(env, config.env_id)
    if config.agent == "notice":
        return NoticeAgent(Notice(signature), inputs, outputs, n_obs)
    notice = Notice.load(config.notice_path, expected=signature)
    return BaseAgent(notice, inputs, outputs, n_obs)


def train(config: TrainConfig, run_dir: str | Path, resume: bool = False, progress: Any = None) -> TrainResult:
    """Run one training job in ``run_dir``; ``progress(step, total)`` is called after each iteration."""
    run_dir = Path(run_dir)
    config_path, checkpoint_path = run_dir / "config.json", run_dir / "checkpoint.pt"
    if run_dir.exists() and any(run_dir.iterdir()):
        if not resume:
            raise ValueError(f"run folder {run_dir} is not empty: pass resume=True (--resume) or pick another folder")
        if config_path.exists():
            saved = json.loads(config_path.read_text())
            if saved != json.loads(json.dumps(config.to_dict())):
                raise ValueError(f"{run_dir} holds a run with another config; resume with the same arguments")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(config_path, json.dumps(config.to_dict(), indent=2))

    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    env = gym.make_vec(
        config.env_id,
        num_envs=config.num_envs,
        vectorization_mode="vector_entry_point",
        autoreset_mode="SameStep",
        **config.env_kwargs(),
    )
    agent = build_agent(config, env, run_dir)
    ppo = PPO(agent, env, config.ppo, config.total_steps, config.seed)
    metrics = MetricsLog(run_dir)
    seconds_before = 0.0
    if resume and checkpoint_path.exists():
        checkpoint = read_torch_file(checkpoint_path, "checkpoint")
        ppo.load_state_dict(checkpoint["ppo"])
        seconds_before = float(checkpoint.get("seconds", 0.0))
        # The episodes that were in flight are lost; the env restarts from a seed tied to the step.
        ppo.obs, _ = env.reset(seed=config.seed + ppo.iteration)
        metrics.truncate(ppo.global_step)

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
            elapsed = seconds_before + time.perf_counter() - start
            atomic_torch_save({"ppo": ppo.state_dict(), "seconds": elapsed}, checkpoint_path)
        if progress is not None:
            progress(ppo.global_step, ppo.iterations * ppo.batch_size)
    seconds = seconds_before + time.perf_counter() - start
    env.close()
    metrics.close()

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
            {"format": "unn-baseline/1", "config": config.to_dict(), "state": agent.state_dict()}, run_dir / "agent.pt"
        )


class MetricsLog:
    """metrics.csv, rewritten atomically each iteration, and TensorBoard events if available."""

    def __init__(self, run_dir: Path) -> None:
        self.path = run_dir / "metrics.csv"
        self.rows: list[dict[str, float]] = []
        if self.path.exists():
            with self.path.open() as f:
                self.rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(run_dir / "tensorboard"))
        except ImportError:  # tensorboard is optional
            self.writer = None

    def truncate(self, step: int) -> None:
        self.rows = [r for r in self.rows if r["step"] <= step]

    def write(self, row: dict[str, float]) -> None:
        self.rows.append(row)
        if self.writer is not None:
            for key, value in row.items():
                if key != "step":
                    self.writer.add_scalar(key, value, int(row["step"]))
        lines = [",".join(row.keys())] + [",".join(repr(float(r.get(k, float("nan")))) for k in row) for r in self.rows]
        atomic_write(self.path, "\n".join(lines) + "\n")

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
