"""``train(config) -> TrainResult``: one training job and its run folder.

A run folder holds ``config.toml`` (the resolved config, a valid ``unn train --config`` file;
folders of older versions hold ``config.json``, still read), ``metrics.csv`` and TensorBoard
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
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch

from unn.algorithm.ppo import PPO, PPOConfig
from unn.bases.files import BasesConfig, load_bases, make_bases, save_bases
from unn.config import from_table, read_toml, to_toml
from unn.envs import CATCHER_ID, DOUBLE_CATCHER_ID
from unn.evaluation import evaluate
from unn.files import atomic_torch_save, atomic_write, read_torch_file
from unn.policy.agents import Agent, BaseAgent, BaselineAgent, NoticeAgent
from unn.policy.networks import NetworkConfig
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
CONFIG_FILE = "config.toml"
"""The resolved config in a run folder (older run folders hold ``config.json``, still read)."""


@dataclass
class EnvConfig:
    """The task and its robots (the ``[env]`` table of a train config)."""

    task: Literal["catcher", "double-catcher"] = "catcher"
    """catcher or double-catcher."""
    robots: tuple[str, ...] = ()
    """Robot presets or .toml arm files: one for the catcher, two for the double-catcher (default: arm3 for each)."""
    num_envs: int = 64
    """Episodes simulated together, in training and in evaluation."""

    def __post_init__(self) -> None:
        if self.task not in TASK_IDS:
            raise ValueError(f"unknown task {self.task!r}; tasks are {sorted(TASK_IDS)}")
        expected = 1 if self.task == "catcher" else 2
        self.robots = tuple(self.robots) or ("arm3",) * expected
        if len(self.robots) != expected:
            raise ValueError(f"the {self.task} takes {expected} robot(s), got {list(self.robots)}")
        for robot in self.robots:
            resolve_arm(robot)
        if int(self.num_envs) < 1:
            raise ValueError(f"EnvConfig.num_envs must be at least 1, got {self.num_envs}")

    @property
    def env_id(self) -> str:
        return TASK_IDS[self.task]

    def env_kwargs(self) -> dict[str, Any]:
        return task_env_kwargs(self.task, self.robots)


@dataclass
class TrainConfig:
    """One training job. In a ``unn train --config`` file: these fields at the top, then one table per section."""

    agent: Literal["notice", "baseline", "bases"] = "notice"
    """notice (trained through A/B bases), baseline (plain PPO, no bases) or bases (C/D under a frozen notice)."""
    notice_path: str | None = None
    """The frozen notice file, for agent=bases."""
    total_steps: int = 3_000_000
    """Training budget in env steps."""
    seed: int = 0
    """Seed of the networks' initialization, the env episodes and the minibatch order."""
    eval_presets: int = 2000
    """Evaluate the final agent on presets 0 .. N-1 (0 to skip)."""
    eval_every: int = 0
    """Also evaluate on those presets every this many env steps while training (0: only at the end); the results
    go to metrics.csv and to the train() callback."""
    checkpoint_every: int = 10
    """PPO iterations between checkpoints."""
    env: EnvConfig = field(default_factory=EnvConfig)
    bases: BasesConfig = field(default_factory=BasesConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)

    def __post_init__(self) -> None:
        for f in fields(self):  # sections given as plain tables from Python are validated alike
            if isinstance(value := getattr(self, f.name), dict):
                setattr(self, f.name, from_table(type(f.default_factory()), value, "TrainConfig", f.name))
        if self.agent not in AGENTS:
            raise ValueError(f"unknown agent {self.agent!r}; agents are {list(AGENTS)}")
        expected = len(self.env.robots)
        if self.agent != "baseline":
            types = self.bases.types
            if len(types) == 1 and expected == 2:
                self.bases = replace(self.bases, types=types * 2)
            if len(self.bases.types) != expected:
                raise ValueError(f"give one base type per robot ({expected}), got {list(types)}")
        if self.agent == "notice" and not set(self.bases.types) <= {"A", "B"}:
            raise ValueError(f"a notice is trained through fixed bases (A or B), got {list(self.bases.types)}")
        if self.agent == "bases":
            if self.notice_path is None:
                raise ValueError("agent=bases needs notice_path: the frozen notice to train bases under")
            if not set(self.bases.types) & {"C", "D"}:
                raise ValueError(f"agent=bases trains C or D bases, got {list(self.bases.types)}")
        for name in ("total_steps", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainConfig.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("eval_presets", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.eval_every and not self.eval_presets:
            raise ValueError("TrainConfig.eval_every needs eval_presets >= 1: the presets to evaluate on")

    @property
    def env_id(self) -> str:
        return self.env.env_id

    def env_kwargs(self) -> dict[str, Any]:
        return self.env.env_kwargs()

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_toml(self) -> str:
        return to_toml(self, "unn train config (resolved). Train with it: unn train --config FILE")

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "config") -> TrainConfig:
        """A config from its table (a TOML file's); errors name ``where`` and the field."""
        return from_table(cls, data, where)


def _from_flat_layout(data: dict[str, Any]) -> dict[str, Any]:
    """The layout of run folders written before the [env] and [bases] sections (task, robots and
    num_envs at the top, ``bases`` a list of types), in today's layout."""
    out = {k: v for k, v in data.items() if k not in ("task", "robots", "num_envs", "bases")}
    out["env"] = {k: data[k] for k in ("task", "robots", "num_envs") if k in data}
    if "bases" in data:
        out["bases"] = {"types": data["bases"]}
    return out


def read_run_config(run_dir: str | Path) -> TrainConfig | None:
    """The config a run folder was made with (None when it has none)."""
    run_dir = Path(run_dir)
    if (run_dir / CONFIG_FILE).is_file():
        return TrainConfig.from_dict(read_toml(run_dir / CONFIG_FILE), str(run_dir / CONFIG_FILE))
    legacy = run_dir / "config.json"
    if legacy.is_file():
        try:
            data = json.loads(legacy.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise ValueError(f"{legacy}: not a readable config file (broken JSON)") from None
        if not isinstance(data, dict):
            raise ValueError(f"{legacy}: not a config (a JSON object)")
        return TrainConfig.from_dict(_from_flat_layout(data), str(legacy))
    return None


TrainCallback = Callable[[int, "Agent", dict[str, float]], bool | None]
"""``callback(step, agent, metrics)`` after every PPO iteration: the env steps so far, the agent and the
iteration's metrics row (with ``eval_successes``, ``eval_success_rate`` and ``eval_mean_return`` when
``eval_every`` is set: NaN where no evaluation ran). Return True to stop early (the run is then finished
as at the end of its budget); an exception it raises propagates and leaves the run folder resumable."""


@dataclass
class TrainResult:
    run_dir: Path
    global_step: int
    seconds: float
    eval: dict[str, Any] | None
    curve: list[dict[str, float]]
    stopped_early: bool = False
    """The callback stopped training before the budget."""


def signature_for(env: gym.vector.VectorEnv, env_id: str) -> NoticeSignature:
    task = env.unwrapped.task
    return NoticeSignature(env_id, task.version, len(task.arms) if hasattr(task, "arms") else 1, tuple(task.task_obs))


def build_agent(config: TrainConfig, env: gym.vector.VectorEnv, run_dir: Path) -> Agent:
    """The agent of a job, with its bases built (B fitted, C initialized) and saved to the run folder."""
    arms = [resolve_arm(r) for r in config.env.robots]
    net = config.network
    n_obs = sum(int(np.prod(space.shape)) for space in env.single_observation_space.values())
    if config.agent == "baseline":
        n_actions = int(np.prod(env.single_action_space.shape))
        return BaselineAgent(n_obs, n_actions, net.hidden, net.log_std, net.critic_hidden)
    inputs, outputs = [], []
    for k, (arm, kind) in enumerate(zip(arms, config.bases.types, strict=True)):
        path = run_dir / f"bases_{k}.pt"
        if path.exists():  # resuming: the bases were built (and B fitted) before
            _, input_base, output_base = load_bases(path, arm)
        else:
            input_base, output_base = make_bases(arm, kind, config.seed + 17 * k, config.bases, net.log_std)
            save_bases(path, arm, input_base, output_base)
        inputs.append(input_base)
        outputs.append(output_base)
    signature = signature_for(env, config.env_id)
    if config.agent == "notice":
        return NoticeAgent(Notice(signature, net.hidden, net.log_std), inputs, outputs, n_obs, net.critic_hidden)
    notice = Notice.load(config.notice_path, expected=signature)
    return BaseAgent(notice, inputs, outputs, n_obs, net.critic_hidden)


EVAL_KEYS = ("eval_successes", "eval_success_rate", "eval_mean_return")


def train(
    config: TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    progress: Any = None,
    callback: TrainCallback | None = None,
) -> TrainResult:
    """Run one training job in ``run_dir``.

    ``progress(step, total)`` is called after each iteration, then ``callback`` (`TrainCallback`),
    which can stop training early.
    """
    run_dir = Path(run_dir)
    checkpoint_path = run_dir / "checkpoint.pt"
    if run_dir.exists() and any(run_dir.iterdir()):
        if not resume:
            raise ValueError(f"run folder {run_dir} is not empty: pass resume=True (--resume) or pick another folder")
        saved = read_run_config(run_dir)
        if saved is not None and saved.to_dict() != config.to_dict():
            raise ValueError(f"{run_dir} holds a run with another config; resume with the same arguments")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(run_dir / CONFIG_FILE, config.to_toml())

    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    env = gym.make_vec(
        config.env_id,
        num_envs=config.env.num_envs,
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

    def save_checkpoint() -> None:
        elapsed = seconds_before + time.perf_counter() - start
        atomic_torch_save({"ppo": ppo.state_dict(), "seconds": elapsed}, checkpoint_path)

    stop = False
    while ppo.iteration < ppo.iterations and not stop:
        stats, log = ppo.iterate()
        row = {
            "step": ppo.global_step,
            "episodes": len(log.returns),
            "return_mean": float(np.mean(log.returns)) if log.returns else float("nan"),
            "length_mean": float(np.mean(log.lengths)) if log.lengths else float("nan"),
            "success_rate": float(np.mean(log.successes)) if log.successes else float("nan"),
            **stats,
        }
        if config.eval_every:
            row.update(_evaluation_during_training(config, agent, ppo))
        metrics.write(row)
        if ppo.iteration % config.checkpoint_every == 0 or ppo.iteration == ppo.iterations:
            save_checkpoint()
        if progress is not None:
            progress(ppo.global_step, ppo.iterations * ppo.batch_size)
        if callback is not None and callback(ppo.global_step, agent, row):
            stop = True
            save_checkpoint()  # the run ends here; its checkpoint says where
    seconds = seconds_before + time.perf_counter() - start
    env.close()
    metrics.close()

    save_artifacts(agent, config, run_dir)
    summary = None
    if config.eval_presets:
        kwargs = config.env_kwargs()
        result = evaluate(config.env_id, agent, config.eval_presets, num_envs=config.env.num_envs, **kwargs)
        summary = {**result.summary(), "train_seconds": seconds, "train_steps": ppo.global_step}
        buffer = io.BytesIO()
        np.savez(buffer, presets=result.presets, returns=result.returns, success=result.success)
        atomic_write(run_dir / "eval_presets.npz", buffer.getvalue())
        atomic_write(run_dir / "eval.json", json.dumps(summary, indent=2))
    # Written last: its presence says the run is complete.
    done = {"steps": ppo.global_step, "seconds": seconds, "stopped_early": stop}
    atomic_write(run_dir / "train.json", json.dumps(done, indent=2))
    return TrainResult(run_dir, ppo.global_step, seconds, summary, metrics.rows, stop)


def _evaluation_during_training(config: TrainConfig, agent: Agent, ppo: PPO) -> dict[str, float]:
    """The ``eval_*`` entries of an iteration's metrics: an evaluation when a multiple of eval_every
    was crossed (not at the last iteration, which the final evaluation covers), else NaN."""
    due = ppo.global_step // config.eval_every > (ppo.global_step - ppo.batch_size) // config.eval_every
    if not due or ppo.iteration == ppo.iterations:
        return dict.fromkeys(EVAL_KEYS, float("nan"))
    # The deterministic policy on fixed presets: no sampling, so training's random streams are untouched.
    result = evaluate(config.env_id, agent, config.eval_presets, num_envs=config.env.num_envs, **config.env_kwargs())
    s = result.summary()
    return dict(zip(EVAL_KEYS, (float(s["successes"]), float(s["success_rate"]), float(s["mean_return"])), strict=True))


def save_artifacts(agent: Agent, config: TrainConfig, run_dir: Path) -> None:
    """The job's products: the notice and each robot's bases, or the baseline's networks."""
    if isinstance(agent, (NoticeAgent, BaseAgent)):  # a bases run keeps a copy of its frozen notice
        agent.notice.save(run_dir / "notice.pt")
    if isinstance(agent, (NoticeAgent, BaseAgent)):
        for k, (robot, i, o) in enumerate(zip(config.env.robots, agent.inputs, agent.outputs, strict=True)):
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
