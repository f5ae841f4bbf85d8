"""``unn tune``: a hyperparameter search with Optuna, the same search for the notice and the baseline.

A fair comparison tunes both sides alike: the search space is defined once (`SEARCH_SPACE`), and
the trial count, each trial's env-step budget, its training seeds and its evaluation presets are
one `TuneConfig`, whatever the agent. A trial trains the base config (a ``unn train --config``
file) with the trial's hyperparameters on every seed; its value is the mean number of successes
on presets 0 .. N-1, as ``unn train`` evaluates (for a notice with ``transfer_robots``, averaged
with its zero-shot successes on those arms). Every ``eval_every`` env steps the trial is judged
so on those presets and Optuna's `MedianPruner` may stop it (through `train`'s callback).

The study lives in the run folder (``study.db``, an SQLite file; any Optuna storage URL with
``storage``), beside ``tune.toml`` (what the study is: checked when the command is rerun) and
``trials/<k>/seed<s>/`` (each trial's train run folders). Rerunning the same command continues
the study up to its trial count. A trial whose process died (killed, Ctrl-C) is found by its
folder lock being free: it is marked failed and queued again with the same parameters and
folder, so it resumes from its checkpoints (to the same numbers as an uninterrupted trial:
see `unn.experiments.run_folder`). Parallel trials are
processes (or Ray tasks) sharing the study through its storage; the folder locks are ``flock``
locks, so on a multi-node cluster the run folder must be on a file system with working locks.

At the end, ``tuned.toml`` holds the base config with the best trial's hyperparameters: a
``unn train --config`` file. Its budget, seed and presets are the base config's, not the
trials' (which are shorter): the learning rate anneals over whatever budget it is trained with.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from unn.config import from_table, set_path, to_toml
from unn.evaluation import evaluate
from unn.experiments.artifacts import transfer_policy
from unn.experiments.processes import in_worker, single_threaded
from unn.experiments.reproduce.runner import JobBusy, connect_ray, job_lock
from unn.experiments.train import EnvConfig, TrainConfig, train
from unn.files import atomic_write, read_toml
from unn.policy.notice import Notice

TUNED_AGENTS = ("notice", "baseline")
SPEC_FILE = "tune.toml"
TUNED_FILE = "tuned.toml"


@dataclass(frozen=True)
class Param:
    """One searched hyperparameter: its Optuna name, range or choices, and the train-config fields it sets."""

    name: str
    """Optuna's name of the parameter; also the dotted config field it sets unless ``sets`` says otherwise."""
    low: float = 0.0
    high: float = 0.0
    log: bool = False
    """Sample uniformly in log space (for rates)."""
    integer: bool = False
    choices: tuple[int | bool, ...] = ()
    """Categorical values (instead of a range)."""
    sets: tuple[str, ...] = ()
    """Dotted config fields the value goes to; a layer-width tuple gets it for each of its layers."""

    def suggest(self, trial: Any) -> Any:
        if self.choices:
            return trial.suggest_categorical(self.name, list(self.choices))
        if self.integer:
            return trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log)
        return trial.suggest_float(self.name, self.low, self.high, log=self.log)

    def apply(self, table: dict[str, Any], value: Any) -> None:
        """Write ``value`` into a train config's table."""
        for path in self.sets or (self.name,):
            section, name = path.split(".")
            current = table[section][name]
            set_path(table, path, [value] * len(current) if isinstance(current, list | tuple) else value)


SEARCH_SPACE: tuple[Param, ...] = (
    Param("ppo.learning_rate", 1e-4, 3e-3, log=True),
    Param("ppo.update_epochs", 3, 10, integer=True),
    # The minibatch size is num_envs * num_steps / num_minibatches (1024 for the default 64 x 64 / 4).
    Param("ppo.num_minibatches", choices=(2, 4, 8, 16)),
    Param("ppo.clip_coef", 0.1, 0.3),
    Param("ppo.ent_coef", 0.0, 0.01),
    Param("ppo.gae_lambda", 0.8, 0.99),
    Param("ppo.gamma", 0.95, 0.999),
    Param("network.width", choices=(32, 64, 128, 256), sets=("network.hidden", "network.critic_hidden")),
    Param("network.log_std", -2.0, 0.0),
    Param("ppo.smooth_coef", 0.0, 2.0),
    Param("ppo.bound_coef", 0.0, 2.0),
    # Last, so that a study's draws of the parameters above are those of a study of the space without it.
    Param("ppo.bound_samples", choices=(False, True)),
)
"""What `unn tune` searches, for every agent: PPO's main hyperparameters, the networks' width
(actor and critic, every hidden layer), the trained Gaussian's initial log-std, the weights of
the temporal smoothness loss and of the bound loss (the double-catcher's dead zone, README), and
whether the bound loss acts on the samples (the noise past the dead zone, README)."""


def apply_params(config: TrainConfig, params: dict[str, Any], **fields: Any) -> TrainConfig:
    """``config`` with searched ``params`` (by Optuna name) and top-level ``fields`` set, validated."""
    table = json.loads(json.dumps(config.to_dict()))
    for param in SEARCH_SPACE:
        if param.name in params:
            param.apply(table, params[param.name])
    return TrainConfig.from_dict({**table, **fields}, "tuned config")


@dataclass
class TuneConfig:
    """A search: how many trials, how long each trains, on which seeds, judged on which presets."""

    trials: int = 50
    """Trials of the study in all (finished and pruned ones, over every run of the command)."""
    trial_steps: int = 1_000_000
    """Env-step budget of each trial's training, per seed."""
    seeds: tuple[int, ...] = (0,)
    """Training seeds of every trial; its value is the mean of its successes over them."""
    eval_presets: int = 200
    """A trial's value: successes on presets 0 .. N-1 of the task."""
    eval_every: int = 250_000
    """Evaluate a trial on those presets every this many env steps, for pruning (0: no pruning)."""
    random_trials: int = 10
    """Trials drawn at random before Optuna's TPE sampler models the space."""
    prune_after_trials: int = 5
    """MedianPruner: trials that finish before any is pruned."""
    prune_warmup_steps: int = 500_000
    """MedianPruner: env steps of a trial's first seed before it can be pruned."""
    sampler_seed: int = 0
    """Seed of the sampler (trial k draws its parameters with seed sampler_seed + k; the rerun of a trial
    whose process died keeps its k)."""
    transfer_robots: tuple[str, ...] = ()
    """A notice's study only: also judge each evaluation zero-shot on these robots (presets or .toml
    arm files, the robot in every slot of the task, unchanged) through A bases; the value is then the
    mean of the successes on the training robots and on each of these. A notice is for moving, so it
    is judged by how it moves, not by its training arm alone."""

    def __post_init__(self) -> None:
        self.seeds = tuple(self.seeds)
        for name in ("trials", "trial_steps", "eval_presets"):
            if getattr(self, name) < 1:
                raise ValueError(f"TuneConfig.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("eval_every", "random_trials", "prune_after_trials", "prune_warmup_steps", "sampler_seed"):
            if getattr(self, name) < 0:
                raise ValueError(f"TuneConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or min(self.seeds) < 0:
            raise ValueError(f"TuneConfig.seeds must be distinct integers >= 0, got {list(self.seeds)}")
        if isinstance(self.transfer_robots, str):
            raise ValueError(f"TuneConfig.transfer_robots must be a list of robots, got {self.transfer_robots!r}")
        self.transfer_robots = tuple(str(r) for r in self.transfer_robots)
        if len(set(self.transfer_robots)) != len(self.transfer_robots):
            raise ValueError(f"TuneConfig.transfer_robots must be distinct, got {list(self.transfer_robots)}")


@dataclass
class StudySpec:
    """What a study is (``tune.toml``): the search, and the train config every trial starts from."""

    tune: TuneConfig = field(default_factory=TuneConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        if self.train.agent not in TUNED_AGENTS:
            raise ValueError(f"unn tune tunes agent notice or baseline, got {self.train.agent!r}")
        presets = self.train.env.spec.n_presets
        if self.tune.eval_presets > presets:
            raise ValueError(
                f"TuneConfig.eval_presets {self.tune.eval_presets} > the {self.train.env.task}'s {presets} presets"
            )
        if self.tune.transfer_robots and self.train.agent != "notice":
            raise ValueError(f"TuneConfig.transfer_robots judges how a notice moves: agent {self.train.agent} has none")
        for robot in self.tune.transfer_robots:
            if robot in self.train.env.robots:
                raise ValueError(f"TuneConfig.transfer_robots: {robot} is a training robot; give other arms")
            transfer_env(self.train, robot)  # an unknown arm, or one the task cannot take: fails before any folder
        self.trial_config(self.tune.seeds[0])  # a trial's config must be valid before any folder is made

    def judge(self, notice: Notice | Path | None, own_successes: float) -> dict[str, float]:
        """The successes a trial is judged on at one evaluation: ``own`` (on the training robots, as
        given) and zero-shot of ``notice`` (or its file, read only then) on each transfer robot; the
        trial's value is their mean."""
        presets, robots = self.tune.eval_presets, self.tune.transfer_robots
        if not robots:
            return {"own": own_successes}
        if isinstance(notice, Path):
            notice = Notice.load(notice)
        if not isinstance(notice, Notice):
            raise TypeError(f"a study with transfer robots judges a Notice, got {type(notice).__name__}")
        return {"own": own_successes, **{r: zero_shot_successes(notice, self.train, r, presets) for r in robots}}

    def trial_config(self, seed: int, params: dict[str, Any] | None = None) -> TrainConfig:
        """The train config of one trial's run on ``seed``."""
        budget = {"total_steps": self.tune.trial_steps, "seed": seed, "eval_presets": self.tune.eval_presets}
        return apply_params(self.train, params or {}, eval_every=self.tune.eval_every, **budget)


def transfer_env(train: TrainConfig, robot: str) -> EnvConfig:
    """The env of ``train`` with ``robot``, unchanged, in every robot slot (a training robot's change
    file names that robot's joints)."""
    return replace(train.env, robots=(robot,) * len(train.env.robots), change=())


def zero_shot_successes(notice: Notice, train: TrainConfig, robot: str, presets: int) -> float:
    """Successes of ``notice`` on presets 0 .. presets-1 of `transfer_env` through new A bases."""
    env = transfer_env(train, robot)
    policy = transfer_policy(notice, env.task, env.robots, ["A"] * len(env.robots), config=train.bases)
    result = evaluate(env.env_id, policy, presets, num_envs=env.num_envs, **env.env_kwargs())
    return float(result.summary()["successes"])


@dataclass
class TuneResult:
    run_dir: Path
    best_params: dict[str, Any]
    best_value: float
    """The best trial's value: its mean successes on the presets over its seeds (with the transfer
    robots', for a notice study that has them)."""
    best_trial: int
    finished: int
    pruned: int
    tuned_config: Path
    """``tuned.toml``: the base config with the best parameters (a ``unn train --config`` file)."""


def _optuna() -> Any:
    try:
        import optuna
    except ImportError:
        raise ValueError("unn tune needs Optuna: pip install 'unn[tune]'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)  # the worker prints one line per trial
    return optuna


def storage_url(run_dir: Path, storage: str | None) -> str:
    return storage or f"sqlite:///{(run_dir / 'study.db').resolve()}"


def open_study(url: str, name: str, config: TuneConfig) -> Any:
    """The study ``name`` in the storage at ``url``, created if new; a storage that cannot be opened is a ValueError."""
    optuna = _optuna()
    engine = {"connect_args": {"timeout": 120}} if url.startswith("sqlite") else None  # processes share the file
    pruner = optuna.pruners.MedianPruner(
        n_startup_trials=config.prune_after_trials, n_warmup_steps=config.prune_warmup_steps
    )
    try:
        storage = optuna.storages.RDBStorage(url, engine_kwargs=engine)
        return optuna.create_study(
            storage=storage, study_name=name, direction="maximize", pruner=pruner, load_if_exists=True
        )
    except Exception as e:  # SQLAlchemy's many kinds: a bad URL, a missing driver, a server not reachable
        raise ValueError(f"cannot open the study storage {url}: {type(e).__name__}: {e}") from None


def tune(
    spec: StudySpec,
    run_dir: str | Path,
    jobs: int = 1,
    ray_address: str | None = None,
    storage: str | None = None,
    log: Callable[[str], None] = print,
) -> TuneResult:
    """Run (or continue) the study of ``spec`` in ``run_dir`` with ``jobs`` parallel trials; write ``tuned.toml``."""
    _optuna()
    run_dir = Path(run_dir)
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"run folder {run_dir} is a file")
    saved_path = run_dir / SPEC_FILE
    if saved_path.is_file():
        saved = from_table(StudySpec, read_toml(saved_path), str(saved_path))
        if _identity(saved) != _identity(spec):
            raise ValueError(
                f"{run_dir} holds a study with another config; rerun with the same arguments (only --trials may change)"
            )
    elif run_dir.exists() and any(run_dir.iterdir()):
        raise ValueError(f"{run_dir} is not empty and holds no study ({SPEC_FILE}): pick another folder")
    url, name = storage_url(run_dir, storage), run_dir.resolve().name
    if storage or saved_path.is_file():  # a storage given must open before anything is written
        check_space(open_study(url, name, spec.tune), run_dir)
    if ray_address:
        ray = connect_ray(ray_address, jobs)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(saved_path, to_toml(spec, "unn tune study: the search and the train config its trials start from"))
    open_study(url, name, spec.tune)  # created once, before workers race to it

    worker_args = (str(run_dir.resolve()), url)
    if ray_address:
        remote = ray.remote(num_cpus=1, max_retries=0)(in_worker)
        ray.get([remote.remote(run_worker, *worker_args) for _ in range(jobs)])
    elif jobs == 1:
        run_worker(*worker_args, log=log)
    else:
        with ProcessPoolExecutor(jobs, mp_context=get_context("spawn"), initializer=single_threaded) as pool:
            for future in [pool.submit(run_worker, *worker_args) for _ in range(jobs)]:
                future.result()
    return write_tuned_config(spec, run_dir, url)


def check_space(study: Any, run_dir: Path) -> None:
    """Refuse to continue a study whose trials searched another space (one of an older version)."""
    searched = {name for trial in study.get_trials(deepcopy=False) for name in trial.params}
    space = {param.name for param in SEARCH_SPACE}
    if searched and searched != space:
        raise ValueError(
            f"{run_dir}'s study searched {sorted(searched)}, this version searches {sorted(space)}: start a new folder"
        )


def _identity(spec: StudySpec) -> dict[str, Any]:
    """What makes two studies the same: everything but the trial count (a study can be extended)."""
    search = {k: v for k, v in vars(spec.tune).items() if k != "trials"}
    return json.loads(json.dumps({"tune": search, "train": spec.train.to_dict()}))


def _mean(judged: dict[str, float]) -> float:
    return float(np.mean(list(judged.values())))


def _short(params: dict[str, Any]) -> str:
    return " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())


def write_tuned_config(spec: StudySpec, run_dir: Path, url: str) -> TuneResult:
    """``tuned.toml`` from the study's best trial."""
    optuna = _optuna()
    study = open_study(url, run_dir.resolve().name, spec.tune)
    states = [t.state for t in study.get_trials(deepcopy=False)]
    finished = states.count(optuna.trial.TrialState.COMPLETE)
    pruned = states.count(optuna.trial.TrialState.PRUNED)
    if not finished:
        raise ValueError(f"no trial of {run_dir} has finished yet: rerun the command to continue the study")
    best = study.best_trial
    tuned = apply_params(spec.train, best.params)
    t = spec.tune
    moved = f" (averaged with zero-shot on {list(t.transfer_robots)} through A bases)" if t.transfer_robots else ""
    header = (
        f"unn tune: the best of {finished} finished trials ({pruned} pruned) in {run_dir}: trial {best.number},\n"
        f"mean successes {best.value:g} on presets 0 .. {t.eval_presets - 1}{moved} over seeds {list(t.seeds)} "
        f"after {t.trial_steps} env steps.\n"
        f"Searched: {', '.join(best.params)}.\n"
        "Train with: unn train --config FILE\n"
    )
    path = atomic_write(run_dir / TUNED_FILE, to_toml(tuned, header))
    return TuneResult(run_dir, dict(best.params), float(best.value), best.number, finished, pruned, path)


# ---------------------------------------------------------------------- one process's trials
def run_worker(run_dir: str, url: str, log: Callable[[str], None] = print) -> int:
    """Trials of the study in ``run_dir`` until it has its count; returns how many this process ran.

    Asking for a trial and locking its folder happen under one study-wide lock, so a trial that
    is RUNNING with a free folder lock is one whose process died.
    """
    optuna = _optuna()
    root = Path(run_dir)
    spec = from_table(StudySpec, read_toml(root / SPEC_FILE), str(root / SPEC_FILE))
    study = open_study(url, root.name, spec.tune)
    finished_states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    ran = 0
    while True:
        with contextlib.ExitStack() as held:
            with job_lock(root / "trials", wait=True):  # the study-wide lock
                recover_interrupted(study, root / "trials")
                trials = study.get_trials(deepcopy=False)
                counted = sum(t.state in finished_states or t.state == optuna.trial.TrialState.RUNNING for t in trials)
                if counted >= spec.tune.trials:
                    return ran
                # A fresh trial's draw is its place among the trials that count: a failed (dead) trial's rerun
                # takes its place, so an interrupted study draws what an uninterrupted one draws.
                drawn = sum(t.state != optuna.trial.TrialState.FAIL for t in trials)
                study.sampler = optuna.samplers.TPESampler(
                    seed=spec.tune.sampler_seed + drawn, n_startup_trials=spec.tune.random_trials
                )
                trial = study.ask()
                folder = str(trial.user_attrs.get("folder", trial.number))  # a resumed trial keeps its folder
                trial.set_user_attr("folder", folder)
                held.enter_context(job_lock(root / "trials" / folder))
            start = time.perf_counter()
            try:
                value = run_trial(trial, spec, root / "trials" / folder, study)
            except optuna.TrialPruned as pruned:
                study.tell(trial, state=optuna.trial.TrialState.PRUNED)
                log(f"trial {trial.number}: pruned ({pruned}): {_short(trial.params)}")
            except Exception:
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
                raise
            else:
                study.tell(trial, value)
                seconds = time.perf_counter() - start
                log(f"trial {trial.number}: {value:g} successes ({seconds:.0f} s): {_short(trial.params)}")
            ran += 1


def recover_interrupted(study: Any, trials_dir: Path) -> list[int]:
    """Mark trials whose process died as failed and queue them again (same parameters, same folder)."""
    import optuna

    recovered = []
    for trial in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        folder = str(trial.user_attrs.get("folder", trial.number))
        try:
            with job_lock(trials_dir / folder):
                pass
        except JobBusy:
            continue  # alive in another process
        study.tell(trial.number, state=optuna.trial.TrialState.FAIL)
        study.enqueue_trial(trial.params, user_attrs={"folder": folder, "resumes": trial.number})
        recovered.append(trial.number)
    return recovered


def run_trial(trial: Any, spec: StudySpec, folder: Path, study: Any) -> float:
    """Train the trial's config on every seed; its value is the mean over them of what `StudySpec.judge`
    gives for the final notice."""
    import optuna

    params = {param.name: param.suggest(trial) for param in SEARCH_SPACE}
    reported: set[int] = set()
    if (resumes := trial.user_attrs.get("resumes")) is not None:  # what the interrupted trial had reported
        for step, value in study.get_trials(deepcopy=False)[resumes].intermediate_values.items():
            trial.report(value, step)
            reported.add(step)

    def report(step: int, value: float, prune: bool = True) -> None:
        # Steps count on over the seeds, so that trials are compared at the same seed and step.
        if step not in reported:
            trial.report(value, step)
            reported.add(step)
        if prune and trial.should_prune():
            raise optuna.TrialPruned(f"{value:g} successes at step {step}")

    successes = []
    for k, seed in enumerate(spec.tune.seeds):
        offset, run = k * spec.tune.trial_steps, folder / f"seed{seed}"

        def callback(step: int, agent: Any, metrics: dict[str, float], offset: int = offset) -> bool:
            if not math.isnan(metrics.get("eval_successes", math.nan)):
                report(offset + step, _mean(spec.judge(agent.notice, metrics["eval_successes"])))
            return False

        if (run / "train.json").is_file():  # finished before an interruption
            summary = json.loads((run / "eval.json").read_text())
        else:
            resume = run.exists() and any(run.iterdir())
            summary = train(spec.trial_config(seed, params), run, resume=resume, callback=callback).eval
        judged = spec.judge(run / "notice.pt", float(summary["successes"]))
        if len(judged) > 1:
            trial.set_user_attr(f"seed{seed}", judged)  # what the value is the mean of
        successes.append(_mean(judged))
        report(offset + spec.tune.trial_steps, successes[-1], prune=k < len(spec.tune.seeds) - 1)
    return float(np.mean(successes))
