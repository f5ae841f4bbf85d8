"""``train(config) -> TrainResult``: one training job and its run folder.

A run folder holds ``config.toml`` (the resolved config, a valid ``unn train --config`` file;
folders of older versions hold ``config.json``, still read), ``metrics.csv`` and TensorBoard
events, ``checkpoint.pt`` (written atomically every few iterations) and the final artifacts:
``notice.pt`` and ``bases_<k>.pt`` per robot, or ``agent.pt`` for the baseline, plus
``eval.json`` and, written last, ``train.json`` (steps and wall time). A run killed at any
moment continues from its last checkpoint with ``resume=True``, computing the same numbers as
an uninterrupted run (see `unn.experiments.run_folder`). A job is checked whole before anything
is written (`check_job`): a refused job leaves no folder and no file.

Three kinds of job (``agent``):

* ``notice``: train a notice through fixed bases of type A, B or S, one per robot, or together with C
  bases on every robot (from random weights, or fine-tuned from the notice file ``notice_path``);
* ``baseline``: the paper's R_j, plain PPO from the whole observation to joint velocities;
* ``bases``: under a frozen notice (``notice_path``), train output bases of type C or D.
"""

from __future__ import annotations

import copy
import io
import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, get_args

import gymnasium as gym
import numpy as np
import torch

from unn.algorithm.imitation import ImitationConfig, KeptCloning, imitate
from unn.algorithm.ppo import PPO, PPOConfig
from unn.bases.files import FIXED_TYPES, BasesConfig, load_bases, make_bases, save_bases
from unn.config import from_table, to_toml
from unn.envs.base import native_env
from unn.envs.physics import MAX_WORLDS
from unn.envs.tasks import CATCHER, TaskSpec, get_task
from unn.envs.workers import SplitVectorEnv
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
from unn.files import atomic_torch_save, atomic_write, read_torch_file, remove_stale_temp_files
from unn.nets import NetworkConfig
from unn.policy.agents import Critic, ModularPolicy, baseline
from unn.policy.notice import Notice, NoticeSignature
from unn.robots.spec import resolve_arm

MAX_TOTAL_STEPS = 10**10
"""Largest training budget accepted (env steps): 2000 times the paper's longest runs (5M steps).
A budget beyond it is a typo (``--steps 1e30`` would otherwise train without end)."""
MAX_SEED = 2**32 - 1
"""Seeds are 0 .. 2^32 - 1, the range every generator here (numpy, torch, Gymnasium) takes."""
MAX_BATCH = 2**20
"""Largest rollout batch (num_envs x rollout steps): its stored inputs take about a gigabyte."""


Agent = Literal["notice", "baseline", "bases"]
"""The three kinds of job (module docstring)."""
AGENTS: tuple[Agent, ...] = get_args(Agent)
BASELINE_FORMAT = "unn-baseline/2"
"""2: the baseline as a modular policy (its network's entries under ``notice.``). 1 (before 2026-12-15): the
same entries at the top of the state, still read (`unn.policy.agents.baseline_state_of_layout_1`)."""
BASELINE_FORMATS = (BASELINE_FORMAT, "unn-baseline/1")
"""The baseline agent files this version reads."""


STEPPINGS = ("batch", "halves", "worker")
"""The values of `EnvConfig.stepping`."""


@dataclass
class EnvConfig:
    """The task and its robots (the ``[env]`` table of a train config)."""

    task: str = CATCHER.name
    """A task of the registry (`unn.envs.tasks`): catcher or double-catcher, or one you registered."""
    robots: tuple[str, ...] = ()
    """Robot presets or .toml arm files: one for the catcher, two for the double-catcher (default: the task's,
    arm3 for each)."""
    num_envs: int = 64
    """Episodes simulated together, in training and in evaluation."""
    stepping: Literal["batch", "halves", "worker"] = "batch"
    """How training steps the worlds: batch (all in one call, in the learner's process), halves (two halves
    one after the other, in the learner's process) or worker (the two halves stepped by a worker process on
    a second core while the learner computes the other half's actions). halves and worker give the same
    numbers; batch other ones (see unn.envs.workers)."""
    change: tuple[str, ...] = ()
    """Robot changes: a [change] TOML file per robot (none for an unchanged one; empty: no change), see
    unn.robots.changes."""

    def __post_init__(self) -> None:
        spec = get_task(self.task)
        self.robots = tuple(self.robots) or spec.default_robots
        self.change = tuple(str(c) for c in self.change)
        spec.env_kwargs(self.robots, self.change)  # the count, every robot resolves, the changes fit them
        self.num_envs = _whole("EnvConfig.num_envs", self.num_envs, 1, MAX_WORLDS)
        if self.stepping not in STEPPINGS:
            raise ValueError(f"EnvConfig.stepping must be one of {list(STEPPINGS)}, got {self.stepping!r}")
        if self.stepping != "batch" and self.num_envs < 2:
            raise ValueError(f"EnvConfig.stepping = {self.stepping} splits the envs in two: num_envs must be >= 2")

    @property
    def spec(self) -> TaskSpec:
        """The task's registry entry."""
        return get_task(self.task)

    @property
    def env_id(self) -> str:
        return self.spec.env_id

    def env_kwargs(self) -> dict[str, Any]:
        return self.spec.env_kwargs(self.robots, self.change)


@dataclass
class TrainConfig:
    """One training job. In a ``unn train --config`` file: these fields at the top, then one table per section."""

    agent: Agent = "notice"
    """notice (trained through fixed A/B/S bases, or together with C/D bases: every robot's then), baseline (plain
    PPO, no bases) or bases (C/D under a frozen notice)."""
    notice_path: str | None = None
    """A notice file: the frozen notice of agent=bases; for agent=notice, the notice to fine-tune (its weights,
    statistics, log-std and task frame; network.hidden and task_frame are then the file's), instead of a new one."""
    total_steps: int = 3_000_000
    """Training budget in env steps: at least one rollout batch, at most 1e10."""
    seed: int = 0
    """Seed of the networks' initialization, the env episodes, the sampled actions and the minibatch order:
    0 .. 2^32 - 1."""
    eval_presets: int | None = None
    """Evaluate the final agent on presets 0 .. N-1 (0 to skip; default: all of the task's presets, 2000 for the
    catcher, 1500 for the double-catcher)."""
    eval_every: int = 0
    """Also evaluate on those presets every this many env steps while training (0: only at the end); the results
    go to metrics.csv and to the train() callback."""
    stop_successes: int = 0
    """Stop after the first evaluation during training (eval_every) that succeeds on at least this many of the
    presets (0: train the whole budget); the run is then finished as at the end of its budget."""
    checkpoint_every: int = 10
    """PPO iterations between checkpoints."""
    curriculum_steps: int = 0
    """Ramp the task's training curriculum (if it has one: the double-catcher's lifted targets) linearly from its
    easiest to the real task over the first this many env steps (0: no curriculum). Evaluation is never changed."""
    env: EnvConfig = field(default_factory=EnvConfig)
    bases: BasesConfig = field(default_factory=BasesConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    imitation: ImitationConfig = field(default_factory=ImitationConfig)

    def __post_init__(self) -> None:
        for f in fields(self):  # sections given as plain tables from Python are validated alike
            if isinstance(value := getattr(self, f.name), dict) and callable(f.default_factory):
                setattr(self, f.name, from_table(type(f.default_factory()), value, "TrainConfig", f.name))
        if self.agent not in AGENTS:
            raise ValueError(f"unknown agent {self.agent!r}; agents are {list(AGENTS)}")
        expected = len(self.env.robots)
        if self.agent != "baseline":
            types = self.bases.types
            if len(types) == 1 and expected > 1:
                self.bases = replace(self.bases, types=types * 2)
            if len(self.bases.types) != expected:
                raise ValueError(f"give one base type per robot ({expected}), got {list(types)}")
        fixed = [kind in FIXED_TYPES for kind in self.bases.types]
        if self.agent == "notice" and any(fixed) and not all(fixed):
            raise ValueError(
                "a notice is trained through fixed bases (A, B or S) or together with trained ones (C or D) on "
                f"every robot, not a mix: got {list(self.bases.types)}"
            )
        if self.agent == "notice" and "D" in self.bases.types:
            raise ValueError(
                "a notice is trained together with C bases, not D: the bases' input statistics stay fixed in that "
                "mode, and a D base starts without any (C's are primed on its initialization samples)"
            )
        if self.agent == "bases":
            if self.notice_path is None:
                raise ValueError("agent=bases needs notice_path: the frozen notice to train bases under")
            if not set(self.bases.types) & {"C", "D"}:
                raise ValueError(f"agent=bases trains C or D bases, got {list(self.bases.types)}")
        if self.ppo.shaping and self.env.spec.potential is None:
            raise ValueError(f"PPOConfig.shaping: the {self.env.task} has no potential for reward shaping")
        if self.ppo.noise_correlation and self.env.stepping != "batch":
            raise ValueError(
                "PPOConfig.noise_correlation follows each env's episodes step by step: "
                f"use env.stepping = batch, not {self.env.stepping}"
            )
        if self.network.task_frame is not None and self.agent != "notice":
            raise ValueError(f"NetworkConfig.task_frame is what a trained notice sees: agent={self.agent} has none")
        if self.agent == "baseline" and self.notice_path is not None:
            raise ValueError("agent=baseline has no notice: notice_path is for agent=bases or agent=notice")
        if self.imitation.episodes and self.agent != "baseline" and not all(fixed):
            raise ValueError(
                "ImitationConfig.episodes: imitation starts a notice through fixed bases or a baseline, "
                "not C/D bases (under a frozen notice or trained with it)"
            )
        if self.imitation.episodes and not self.env.spec.has_oracle:
            raise ValueError(f"ImitationConfig.episodes: the {self.env.task} has no oracle to imitate")
        if self.imitation.episodes and "S" in self.bases.types and self.agent == "notice":
            raise ValueError("ImitationConfig.episodes: imitation needs stateless output bases, not S")
        if self.network.task_frame and not self.env.spec.frame:
            raise ValueError(f"NetworkConfig.task_frame: the {self.env.task} names no object to see from the bars")
        n_presets = self.env.spec.n_presets
        if self.eval_presets is None:
            self.eval_presets = n_presets
        self.total_steps = _whole("TrainConfig.total_steps", self.total_steps, 1, MAX_TOTAL_STEPS)
        self.seed = _whole("TrainConfig.seed", self.seed, 0, MAX_SEED)
        self.checkpoint_every = _whole("TrainConfig.checkpoint_every", self.checkpoint_every, 1, None)
        what = f"the {self.env.task}'s presets"
        self.eval_presets = _whole("TrainConfig.eval_presets", self.eval_presets, 0, n_presets, what)
        self.eval_every = _whole("TrainConfig.eval_every", self.eval_every, 0, None)
        if self.eval_every and not self.eval_presets:
            raise ValueError("TrainConfig.eval_every needs eval_presets >= 1: the presets to evaluate on")
        stop = self.stop_successes
        self.stop_successes = _whole("TrainConfig.stop_successes", stop, 0, self.eval_presets, "the presets")
        if self.stop_successes and not self.eval_every:
            raise ValueError("TrainConfig.stop_successes is judged by the evaluations during training: set eval_every")
        self.curriculum_steps = _whole("TrainConfig.curriculum_steps", self.curriculum_steps, 0, self.total_steps)
        if self.curriculum_steps and not self.env.spec.curriculum:
            raise ValueError(f"TrainConfig.curriculum_steps: the {self.env.task} has no curriculum")
        num_envs, rollout = self.env.num_envs, self.ppo.num_steps
        batch = num_envs * rollout
        if batch > MAX_BATCH:
            raise ValueError(f"a rollout batch of num_envs x rollout = {batch} is more than {MAX_BATCH} transitions")
        if self.total_steps < batch:
            raise ValueError(
                f"TrainConfig.total_steps = {self.total_steps} is less than one rollout batch "
                f"(num_envs x rollout = {num_envs} x {rollout} = {batch})"
            )

    @property
    def env_id(self) -> str:
        return self.env.env_id

    def env_kwargs(self) -> dict[str, Any]:
        return self.env.env_kwargs()

    def notice_frame(self) -> tuple[str, ...]:
        """The task frame a notice trained by this config sees (`unn.policy.frames`): the task's, if wanted."""
        wanted = self.env.spec.task_frame if self.network.task_frame is None else self.network.task_frame
        return self.env.spec.frame if wanted else ()

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_toml(self) -> str:
        return to_toml(self, "unn train config (resolved). Train with it: unn train --config FILE")

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "config") -> TrainConfig:
        """A config from its table (a TOML file's); errors name ``where`` and the field."""
        return from_table(cls, data, where)


TrainCallback = Callable[[int, "ModularPolicy", dict[str, float]], bool | None]
"""``callback(step, agent, metrics)`` after every PPO iteration: the env steps so far, the agent and the
iteration's metrics row (with ``eval_successes``, ``eval_success_rate`` and ``eval_mean_return`` when
``eval_every`` is set: NaN where no evaluation ran). Return True to stop early (the run is then finished
as at the end of its budget); an exception it raises propagates and leaves the run folder resumable. Its own
time is not counted in the run's ``seconds``."""


def _whole(name: str, value: Any, low: int, high: int | None, what: str = "") -> int:
    """``value`` as an int in ``low .. high``, or a ValueError naming the field ``name`` (floats must be whole)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a whole number, got {value!r}")
    if isinstance(value, float | np.floating) and not (math.isfinite(value) and float(value).is_integer()):
        raise ValueError(f"{name} must be a whole number, got {value}")
    number = int(value)
    if number < low or (high is not None and number > high):
        limit = f"at least {low}" if high is None else f"in {low} .. {high}" + (f" ({what})" if what else "")
        raise ValueError(f"{name} must be {limit}, got {number}")
    return number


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
    task = native_env(env).task
    return NoticeSignature(env_id, task.version, len(task.arms) if hasattr(task, "arms") else 1, tuple(task.task_obs))


def build_agent(config: TrainConfig, env: gym.vector.VectorEnv, run_dir: Path, notice: Notice | None) -> ModularPolicy:
    """The policy a job trains, with its critic, its bases built (B fitted, C initialized) and saved to the run
    folder. Where its Gaussian sits follows from the bases (`ModularPolicy`): on the notice through A/B bases,
    on the C/D output bases under the frozen ``notice`` of an ``agent=bases`` job (`given_notice`), on C bases
    trained with the notice of a notice job over C bases (a notice job fine-tunes the ``notice`` it is given,
    else starts a new one). The
    trained networks are initialized from one generator seeded with ``config.seed`` (the bases draw from
    their own), so they depend on the seed alone, not on the bases built before them.
    """
    arms = [resolve_arm(r) for r in config.env.robots]
    net = config.network
    n_obs = observation_size(env)
    generator = torch.Generator().manual_seed(config.seed)
    if config.agent == "baseline":
        return baseline(arms, n_obs, net.hidden, net.critic_hidden, generator=generator, **net.log_std_kwargs())
    inputs, outputs = [], []
    changes = config.env.spec.changes_in(config.env_kwargs())
    for k, (arm, kind) in enumerate(zip(arms, config.bases.types, strict=True)):
        path = run_dir / f"bases_{k}.pt"
        if path.exists():  # resuming: the bases were built (and B fitted) before
            _, input_base, output_base = load_bases(path, arm)
        else:
            seed = config.seed + 17 * k
            kwargs: dict[str, Any] = {**net.log_std_kwargs(), "change": changes[k]}
            input_base, output_base = make_bases(arm, kind, seed, config.bases, **kwargs)
            save_bases(path, arm, input_base, output_base)
        inputs.append(input_base)
        outputs.append(output_base)
    if config.agent == "notice" and notice is None:  # else it fine-tunes the notice it is given
        frame = config.notice_frame()
        notice = Notice(
            signature_for(env, config.env_id), net.hidden, generator=generator, frame=frame, **net.log_std_kwargs()
        )
    if notice is None:
        raise ValueError("an agent=bases job trains under a frozen notice: give it (given_notice)")
    critic = Critic(n_obs, net.critic_hidden, generator)
    return ModularPolicy(notice, inputs, outputs, critic, notice_trained=config.agent == "notice")


def observation_size(env: gym.vector.VectorEnv) -> int:
    """Entries of one env's whole observation (every robot's and the task's): the critic's and the baseline's input."""
    return gym.spaces.flatdim(env.single_observation_space)


def given_notice(config: TrainConfig, env: gym.vector.VectorEnv) -> Notice | None:
    """The notice file of the job (``notice_path``), checked against the task: the frozen notice of an
    ``agent=bases`` job, the notice an ``agent=notice`` job fine-tunes (None when there is none)."""
    if config.notice_path is None:
        if config.agent == "bases":  # refused at construction; a config changed since may lack it
            raise ValueError("agent=bases needs notice_path: the frozen notice to train bases under")
        return None
    return Notice.load(config.notice_path, expected=signature_for(env, config.env_id))


def make_train_env(config: TrainConfig) -> gym.vector.VectorEnv:
    if config.env.stepping != "batch":
        worker = config.env.stepping == "worker"
        return SplitVectorEnv(config.env_id, config.env.num_envs, worker=worker, **config.env_kwargs())
    return gym.make_vec(
        config.env_id,
        num_envs=config.env.num_envs,
        vectorization_mode="vector_entry_point",
        autoreset_mode="SameStep",
        **config.env_kwargs(),
    )


def check_job(config: TrainConfig, run_dir: str | Path, resume: bool = False) -> None:
    """Everything `train` refuses, checked without writing anything: the run folder (writable,
    empty or a run of this config to resume), the env, and the frozen notice's file and interface."""
    check_run_folder(Path(run_dir), config, resume)
    env = make_train_env(config)
    try:
        given_notice(config, env)
    finally:
        env.close()


EVAL_KEYS = ("eval_successes", "eval_success_rate", "eval_mean_return", "eval_seconds")
"""The metrics of an evaluation during training (``eval_every``); ``eval_seconds`` is the evaluation's wall time.
With them every row also has ``seconds``, the training's wall time so far (evaluations included), so that
the evaluations can be placed in wall time (`unn.experiments.adapt`). Rows of runs without evaluations carry
no time: their metrics are the same, to the byte, for the same seed."""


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


def train(
    config: TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    progress: Any = None,
    callback: TrainCallback | None = None,
) -> TrainResult:
    """Run one training job in ``run_dir``.

    ``progress(step, total)`` is called after each iteration, then ``callback`` (`TrainCallback`),
    which can stop training early (the run is then finished, its checkpoint at the step it stopped).

    Raises ValueError (nothing written) for a job `check_job` refuses, `unn.files.FolderBusy`
    when another process trains in the folder, `TrainingInterrupted` on Ctrl-C, and OSError
    naming the file when a write fails (a full disk); the last checkpoint survives all of these.
    """
    run_dir = Path(run_dir)
    check_run_folder(run_dir, config, resume)
    env = make_train_env(config)
    notice = given_notice(config, env)
    ppo = None
    # The step of the last checkpoint on disk, kept up to date by the loop.
    checkpoint: dict[str, int | None] = {"step": None}
    try:
        with run_lock(run_dir):
            # Read again under the lock: another process may have written the folder meanwhile.
            previous = check_run_folder(run_dir, config, resume)
            remove_stale_temp_files(run_dir)  # what a writer killed mid-write left
            atomic_write(run_dir / CONFIG, config.to_toml())
            agent = build_agent(config, env, run_dir, notice)
            potential = config.env.spec.potential_function() if config.ppo.shaping else None
            ppo = PPO(agent, env, config.ppo, config.total_steps, config.seed, potential)
            seconds_before = 0.0
            if previous is not None and previous.checkpoint is not None:
                seconds_before = load_checkpoint(previous.checkpoint, ppo, config.seed, run_dir / CHECKPOINT)
                checkpoint["step"] = ppo.global_step
                if config.imitation.keep_weight:
                    ppo.cloning = load_demonstrations(run_dir, config.imitation)
            elif config.imitation.episodes:  # a fresh start (or one killed before its first checkpoint)
                ppo.cloning = start_by_imitation(config, agent, run_dir)
            metrics = MetricsLog(run_dir, previous)
            try:
                result = _train_loop(
                    config, run_dir, ppo, agent, metrics, seconds_before, progress, callback, checkpoint
                )
            finally:
                metrics.close()
    except KeyboardInterrupt:
        raise TrainingInterrupted(run_dir, ppo.global_step if ppo is not None else 0, checkpoint["step"]) from None
    finally:
        env.close()
    return result


def start_by_imitation(config: TrainConfig, agent: ModularPolicy, run_dir: Path) -> KeptCloning | None:
    """Clone the task's oracle into ``agent`` before PPO (`unn.algorithm.imitation`), from episodes of
    their own seed, and write what it did to ``imitation.json``. With ``keep_weight``, the cloning loss
    PPO keeps, its demonstrations saved in the run folder for a resumed run."""
    arms = [resolve_arm(r) for r in config.env.robots]
    seed = int(np.random.SeedSequence((config.seed, IMITATION_STREAM)).generate_state(1)[0])
    # Told of the robot's change, if any: it demonstrates the robot as it is.
    oracle = config.env.spec.make_oracle(config.env.robots, config.env.change)
    done, kept = imitate(
        config.env_id, agent, oracle, arms, config.imitation, config.env.num_envs, seed, **config.env_kwargs()
    )
    if config.imitation.keep_weight:
        atomic_torch_save({"format": DEMONSTRATIONS_FORMAT, **kept.state_dict()}, run_dir / DEMONSTRATIONS)
    atomic_write(run_dir / "imitation.json", json.dumps(done.to_dict(), indent=2))
    return kept if config.imitation.keep_weight else None


def load_demonstrations(run_dir: Path, config: ImitationConfig) -> KeptCloning:
    """The kept cloning loss of a run resumed after its imitation (its demonstrations file)."""
    data = read_torch_file(run_dir / DEMONSTRATIONS, "demonstrations", DEMONSTRATIONS_FORMAT)
    return KeptCloning(data["raw"], data["target"], config.keep_weight, config.keep_steps)


DEMONSTRATIONS = "demonstrations.pt"
DEMONSTRATIONS_FORMAT = "unn-demonstrations/1"


IMITATION_STREAM = 1
"""Tag of the demonstrations' seed, so that their episodes are not the training episodes of the same seed."""


def _train_loop(
    config: TrainConfig,
    run_dir: Path,
    ppo: PPO,
    agent: ModularPolicy,
    metrics: MetricsLog,
    seconds_before: float,
    progress: Any,
    callback: TrainCallback | None,
    checkpoint: dict[str, int | None],
) -> TrainResult:
    """The iterations left, checkpointed; then the artifacts and the final evaluation."""
    start, in_callback = time.perf_counter(), 0.0

    def seconds() -> float:  # the training's wall time: the callback's own work (a study's judging) is not in it
        return seconds_before + time.perf_counter() - start - in_callback

    def save() -> None:
        save_checkpoint(run_dir / CHECKPOINT, ppo, seconds())
        checkpoint["step"] = ppo.global_step

    # A run stopped at its target and killed before its end files stops again where it was.
    stop = any(reached(config, row) for row in metrics.rows)
    while ppo.iteration < ppo.iterations and not stop:
        level = curriculum_level(config, ppo.global_step)
        if config.curriculum_steps:  # a function of the step alone, so a resumed run draws what it would have
            native_env(ppo.env).set_curriculum(level)
        stats, log = ppo.iterate()
        row = {
            "step": ppo.global_step,
            "episodes": len(log.returns),
            "return_mean": float(np.mean(log.returns)) if log.returns else float("nan"),
            "length_mean": float(np.mean(log.lengths)) if log.lengths else float("nan"),
            "success_rate": float(np.mean(log.successes)) if log.successes else float("nan"),
            **stats,
        }
        if config.curriculum_steps:
            row["curriculum"] = level
        if config.eval_every:
            row.update(_evaluation_during_training(config, agent, ppo))
            row["seconds"] = seconds()
        metrics.write(row)
        if ppo.iteration % config.checkpoint_every == 0 or ppo.iteration == ppo.iterations:
            save()
        if progress is not None:
            progress(ppo.global_step, ppo.iterations * ppo.batch_size)
        if callback is not None:
            called = time.perf_counter()
            stop = bool(callback(ppo.global_step, agent, row))
            in_callback += time.perf_counter() - called
        stop = stop or reached(config, row)
        if stop and checkpoint["step"] != ppo.global_step:
            save()  # the run ends here; its checkpoint says where
    train_seconds = seconds()

    save_artifacts(agent, config, run_dir)
    summary = None
    if config.eval_presets:
        kwargs = config.env_kwargs()
        result = evaluate(config.env_id, agent, config.eval_presets, num_envs=config.env.num_envs, **kwargs)
        summary = {**result.summary(), "train_seconds": train_seconds, "train_steps": ppo.global_step}
        buffer = io.BytesIO()
        np.savez(buffer, presets=result.presets, returns=result.returns, success=result.success)
        atomic_write(run_dir / "eval_presets.npz", buffer.getvalue())
        atomic_write(run_dir / "eval.json", json.dumps(summary, indent=2))
    # Written last: its presence says the run is complete.
    done = {
        "steps": ppo.global_step,
        "seconds": train_seconds,
        "stopped_early": stop,
        "threads": torch.get_num_threads(),
    }
    atomic_write(run_dir / "train.json", json.dumps(done, indent=2))
    return TrainResult(run_dir, ppo.global_step, train_seconds, summary, metrics.rows, stop)


def reached(config: TrainConfig, row: Mapping[str, float]) -> bool:
    """Whether a metrics row's evaluation met ``config.stop_successes`` (never when that is 0)."""
    successes = row.get("eval_successes", math.nan)
    return bool(config.stop_successes) and math.isfinite(successes) and successes >= config.stop_successes


def curriculum_level(config: TrainConfig, step: int) -> float:
    """The curriculum level of the iteration that starts at env step ``step``: 0 .. 1, linear over
    ``config.curriculum_steps``; 1 (the real task) without a curriculum."""
    if not config.curriculum_steps:
        return 1.0
    return min(1.0, step / config.curriculum_steps)


def _evaluation_during_training(config: TrainConfig, agent: ModularPolicy, ppo: PPO) -> dict[str, float]:
    """The ``eval_*`` entries of an iteration's metrics: an evaluation when a multiple of eval_every
    was crossed (not at the last iteration, which the final evaluation covers), else NaN."""
    due = ppo.global_step // config.eval_every > (ppo.global_step - ppo.batch_size) // config.eval_every
    if not due or ppo.iteration == ppo.iterations:
        return dict.fromkeys(EVAL_KEYS, float("nan"))
    # The deterministic policy on fixed presets: no sampling, so training's random streams are untouched.
    start = time.perf_counter()
    in_flight = copy.deepcopy(agent.memory_state())  # the evaluation's episodes go through the bases' memories too
    result = evaluate(config.env_id, agent, config.eval_presets, num_envs=config.env.num_envs, **config.env_kwargs())
    agent.load_memory_state(in_flight)  # training's episodes go on from where they were
    s = result.summary()
    values = (float(s["successes"]), float(s["success_rate"]), float(s["mean_return"]), time.perf_counter() - start)
    return dict(zip(EVAL_KEYS, values, strict=True))


def save_artifacts(agent: ModularPolicy, config: TrainConfig, run_dir: Path) -> None:
    """The job's products: the notice and each robot's bases (a bases run keeps a copy of its frozen notice),
    or the baseline's networks, which have no notice file of their own."""
    if config.agent == "baseline":
        payload = {"format": BASELINE_FORMAT, "config": config.to_dict(), "state": agent.state_dict()}
        atomic_torch_save(payload, run_dir / "agent.pt")
        return
    if not isinstance(agent.notice, Notice):  # only a baseline's network is not a notice
        raise TypeError(f"a {config.agent} agent's network is not a Notice")
    agent.notice.save(run_dir / "notice.pt")
    for k, (robot, i, o) in enumerate(zip(config.env.robots, agent.inputs, agent.outputs, strict=True)):
        save_bases(run_dir / f"bases_{k}.pt", resolve_arm(robot), i, o)
