"""Running jobs: one job in its folder (`run_job`), and a graph of them in dependency order (`execute`).

A job runs in ``<out>/jobs/<kind>-<hash>/`` under an exclusive lock and ends by writing
``result.json`` atomically; a job whose ``result.json`` exists for its hash is skipped, and an
interrupted training run resumes from its last checkpoint. Jobs run in a local process pool
(``workers``) or as Ray tasks on a cluster (``ray_address``).
"""

from __future__ import annotations

import contextlib
import io
import json
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from unn.envs.tasks import get_task
from unn.evaluation import EvalResult
from unn.experiments.processes import in_worker, single_threaded
from unn.experiments.reproduce.jobs import JOB_KINDS, Job, job_folder, resolve_reference
from unn.experiments.reproduce.provenance import machine, note_moved_checkout
from unn.experiments.train import TrainConfig
from unn.files import FolderBusy, atomic_write, folder_lock


# ---------------------------------------------------------------------- running one job
def run_job(kind: str, spec: dict[str, Any], job_hash: str, jobs_root: str) -> dict[str, Any]:
    """Run one job in ``<jobs_root>/<kind>-<hash>/`` and write its ``result.json`` atomically.

    A pure function of its arguments and the dependency folders it reads, so it runs the same
    in this process, in a process pool worker or as a Ray task (given a shared file system).
    """
    if kind not in JOB_KINDS:
        raise ValueError(f"unknown job kind {kind!r}; kinds are {list(JOB_KINDS)}")
    root = Path(jobs_root)
    folder = root / f"{kind}-{job_hash}"
    with job_lock(folder):
        done = _finished_result(folder, job_hash)
        if done is not None:  # another reproduction finished it while this one waited to start it
            return done
        atomic_write(folder / "job.json", json.dumps({"hash": job_hash, "kind": kind, "spec": spec}, indent=2))
        start, ran_on = time.perf_counter(), machine()  # the commit the job starts from
        run = {"train": _run_train, "adapt": _run_adapt}.get(kind)
        output = run(spec, folder, root) if run else _run_evaluation(kind, spec, folder, root)
        note_moved_checkout(ran_on, ran_on["git_commit"])
        result = {"hash": job_hash, "kind": kind, "seconds": time.perf_counter() - start, "ran_on": ran_on, **output}
        atomic_write(folder / "result.json", json.dumps(result, indent=2))
    return result


class JobBusy(FolderBusy):
    """Another process is running this job (in the same jobs folder) right now."""


def job_lock(folder: Path, wait: bool = False) -> contextlib.AbstractContextManager[bool]:
    """Hold an exclusive lock on a job folder while its job runs (`unn.files.folder_lock`; ``wait``:
    until the holder lets go, instead of raising `JobBusy`).

    Two reproductions writing into the same ``--out`` (or a pool worker that outlived a killed
    parent) would otherwise run one job twice into one folder, mixing its checkpoints.
    """

    def busy(holder: str) -> JobBusy:
        return JobBusy(
            f"{folder.name} is being run by another process ({holder}): another `unn reproduce` into the "
            "same --out? Let it finish (or stop it), then rerun; finished jobs are skipped."
        )

    return folder_lock(folder, busy, wait)


def _finished_result(folder: Path, job_hash: str) -> dict[str, Any] | None:
    path = folder / "result.json"
    try:
        result = json.loads(path.read_text()) if path.is_file() else None
    except (json.JSONDecodeError, OSError):
        return None
    return result if isinstance(result, dict) and result.get("hash") == job_hash else None


def _run_train(spec: dict[str, Any], folder: Path, root: Path) -> dict[str, Any]:
    from unn.experiments.train import train

    config = dict(spec["config"])
    if config.get("notice_path"):
        config["notice_path"] = str(resolve_reference(config["notice_path"], root))
    if "changes" in spec:
        config["env"] = {**config["env"], "change": _change_files(spec["changes"], folder)}
    if "stop_at_target_of" in spec:  # a recovery run from scratch: stop at 95 % of the deployed policy's before
        from unn.experiments.adapt import stop_successes_for, target_of

        deployed = _finished_result(root / job_folder("adapt", spec["stop_at_target_of"]), spec["stop_at_target_of"])
        if deployed is None:
            raise RuntimeError(f"adapt job {spec['stop_at_target_of']} has not finished: run it first")
        target = target_of(deployed["rows"][0]["successes"])
        if target is not None:
            config["stop_successes"] = stop_successes_for(target)
    run_dir = folder / "run"
    resume = run_dir.exists() and any(run_dir.iterdir())  # an interrupted run continues from its checkpoint
    result = train(TrainConfig.from_dict(config), run_dir, resume=resume)
    return {"run_dir": "run", "global_step": result.global_step, "train_seconds": result.seconds}


def _change_files(tables: list[dict[str, Any] | None], folder: Path) -> list[str]:
    """The spec's [change] tables as files in the job's folder (written once: a resumed run finds them
    unchanged), one per robot, 'none' for an unchanged one."""
    from unn.robots.changes import change_from_dict

    files = []
    for k, table in enumerate(tables):
        if table is None:
            files.append("none")
            continue
        path = folder / f"change_{k}.toml"
        text = change_from_dict(table).to_toml()
        if not path.is_file() or path.read_text() != text:
            atomic_write(path, text)
        files.append(str(path.resolve()))
    return files


def _run_adapt(spec: dict[str, Any], folder: Path, root: Path) -> dict[str, Any]:
    """Before, after and S bases of an adapt row (`unn.experiments.adapt.deployed_rows`)."""
    from unn.bases.files import BasesConfig
    from unn.experiments.adapt import AdaptConfig, deployed_rows, deployment_of

    config = AdaptConfig(
        run=str(resolve_reference(spec["run"], root, name="")),
        change=tuple(_change_files(spec["changes"], folder)),
        robots=tuple(spec["robots"]),
        task=spec["task"],
        presets=spec["presets"],
        bases=BasesConfig(**spec["bases"]),
        seed=spec["seed"],
        num_envs=spec["num_envs"],
    )
    deployment, policy = deployment_of(config)
    rows = deployed_rows(config, deployment, policy, folder / "adapt", log=lambda _: None, require_successes=False)
    return {"rows": rows}


def _run_evaluation(kind: str, spec: dict[str, Any], folder: Path, root: Path) -> dict[str, Any]:
    from unn.evaluation import evaluate

    if kind == "evaluate":
        from unn.experiments.artifacts import load_policy

        policy, config = load_policy(root / job_folder("train", spec["train_job"]) / "run")
        env_id, env_kwargs = config.env_id, config.env_kwargs()
    else:
        task = get_task(spec["task"])
        arms = task.arms(spec["robots"])
        changes = _change_files(spec.get("changes", []), folder)
        env_id, env_kwargs = task.env_id, task.env_kwargs(arms, changes)
        if kind == "transfer":
            from unn.experiments.artifacts import transfer_policy

            notice = root / job_folder("train", spec["notice_job"]) / "run" / "notice.pt"
            policy = transfer_policy(notice, task.name, arms, spec["bases"], seed=spec["seed"])
        else:
            policy = task.make_oracle(arms, changes if spec.get("told") else ())
    result = evaluate(env_id, policy, spec["presets"], num_envs=spec["num_envs"], **env_kwargs)
    buffer = io.BytesIO()
    np.savez(
        buffer,
        presets=result.presets,
        returns=result.returns,
        held=result.held,
        success=result.success,
        steps=result.steps,
    )
    atomic_write(folder / "eval.npz", buffer.getvalue())
    return {"eval": result.summary()}


def load_eval(jobs_root: Path, job: Job) -> EvalResult:
    with np.load(jobs_root / job.folder / "eval.npz") as data:
        return EvalResult(data["presets"], data["returns"], data["held"], data["success"], data["steps"])


# ---------------------------------------------------------------------- running the graph
class JobFailed(RuntimeError):
    """Some jobs raised; the others finished and are kept, so a rerun only retries these."""


def is_done(jobs_root: Path, job: Job) -> bool:
    return _finished_result(jobs_root / job.folder, job.hash) is not None


def execute(
    jobs: dict[str, Job],
    jobs_root: Path,
    workers: int = 2,
    ray_address: str | None = None,
    log: Callable[[str], None] = print,
) -> tuple[list[str], list[str]]:
    """Run the jobs not done yet, each after its dependencies; returns (ran, skipped) hashes.

    Of the jobs ready to start, those deepest in the graph go first (an evaluation before the next
    training), and locally no more start than there are workers: a run cut short leaves finished
    cells of the table, not a row of trainings with none of them evaluated.
    """
    jobs_root.mkdir(parents=True, exist_ok=True)
    skipped = [h for h, job in jobs.items() if is_done(jobs_root, job)]
    pending = {h: job for h, job in jobs.items() if h not in skipped}
    done = set(skipped)
    ran: list[str] = []
    failed: dict[str, str] = {}  # hash -> why
    if skipped:
        log(f"{len(skipped)} job(s) already done, skipped")
    if not pending:
        return ran, skipped
    backend = _RayBackend(ray_address, workers) if ray_address else _LocalBackend(workers)
    depth = _depths(jobs)
    total = len(pending)
    try:
        running: dict[Any, str] = {}
        while pending or running:
            ready = [h for h, job in pending.items() if all(d in done for d in job.deps)]
            ready.sort(key=lambda h: -depth[h])  # stable: the plan's order within a depth
            free = len(ready) if backend.capacity is None else max(0, backend.capacity - len(running))
            for h in ready[:free]:
                job = pending.pop(h)
                running[backend.submit(job, jobs_root)] = h
            for h in [h for h, job in pending.items() if any(d in failed for d in job.deps)]:
                failed[h] = f"a job it depends on failed ({pending.pop(h).label})"
            if not running:
                if pending:  # only possible with a dependency outside the graph
                    raise ValueError(f"jobs with unknown dependencies: {[pending[h].label for h in pending]}")
                break
            for future, error in backend.wait(list(running)):
                h = running.pop(future)
                if error is None:
                    done.add(h)
                    ran.append(h)
                    log(f"[{len(ran)}/{total}] done: {jobs[h].label} ({jobs[h].folder})")
                else:
                    failed[h] = error
                    log(f"failed: {jobs[h].label} ({jobs[h].folder}): {error}")
    finally:
        backend.close()
    if failed:
        lines = "\n".join(f"  {jobs[h].label} ({jobs[h].folder}): {e}" for h, e in failed.items())
        raise JobFailed(f"{len(failed)} job(s) failed; rerun the same command to retry them:\n{lines}")
    return ran, skipped


def _depths(jobs: dict[str, Job]) -> dict[str, int]:
    """Per job, the longest chain of dependencies below it (0: it reads no other job)."""
    depth: dict[str, int] = {}
    for start in jobs:
        stack = [start]
        while stack:  # depth-first, without recursion: a chain can be long
            h = stack[-1]
            below = [d for d in jobs[h].deps if d in jobs and d not in depth]
            if below:
                stack += below
                continue
            depth[h] = 1 + max((depth[d] for d in jobs[h].deps if d in jobs), default=-1)
            stack.pop()
    return depth


class _LocalBackend:
    """Jobs in this process (workers=1) or in a pool of fresh ``spawn`` processes."""

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.capacity: int | None = workers
        """Jobs handed over at once: the pool's size (a job queued behind the others would start late)."""
        # spawn, not fork: a forked copy of a process that already ran torch can deadlock.
        self.pool = (
            ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=single_threaded)
            if workers > 1
            else None
        )

    def submit(self, job: Job, root: Path) -> Future:
        if self.pool is not None:
            return self.pool.submit(run_job, job.kind, job.spec, job.hash, str(root))
        future: Future = Future()
        try:
            future.set_result(run_job(job.kind, job.spec, job.hash, str(root)))
        except Exception as e:  # noqa: BLE001  (reported with the job's name, like a pool worker's)
            future.set_exception(e)
        return future

    def wait(self, futures: list[Future]) -> list[tuple[Future, str | None]]:
        finished, _ = wait(futures, return_when=FIRST_COMPLETED)
        return [(f, None if (error := f.exception()) is None else _describe(error)) for f in finished]

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)


class _RayBackend:
    """The same `run_job` as a Ray remote task (one CPU each) on the cluster at ``address``.

    ``address`` is what `ray.init` takes ("auto" for the cluster this machine belongs to,
    "ray://host:10001" for a remote one), or "local" to start a private instance here with
    ``workers`` CPUs.

    The workers read and write the jobs folder, so on a multi-node cluster ``--out`` must be on
    a file system every node mounts at the same path.
    """

    def __init__(self, address: str, workers: int) -> None:
        self.capacity: int | None = None  # every ready job at once: the cluster's scheduler spreads them
        self.ray = connect_ray(address, workers)
        self.remote = self.ray.remote(num_cpus=1, max_retries=0)(in_worker)

    def submit(self, job: Job, root: Path) -> Any:
        return self.remote.remote(run_job, job.kind, job.spec, job.hash, str(root.resolve()))

    def wait(self, refs: list[Any]) -> list[tuple[Any, str | None]]:
        ready, _ = self.ray.wait(refs, num_returns=1)
        out: list[tuple[Any, str | None]] = []
        for ref in ready:
            try:
                self.ray.get(ref)
                out.append((ref, None))
            except Exception as e:  # noqa: BLE001  (a task's error arrives wrapped by Ray)
                out.append((ref, _describe(getattr(e, "cause", None) or e)))
        return out

    def close(self) -> None:
        pass  # the cluster belongs to whoever started it


def connect_ray(address: str, workers: int) -> Any:
    """The ``ray`` module connected to the cluster at ``address`` ("local": a private one with ``workers`` CPUs)."""
    try:
        import ray
    except ImportError:
        raise ValueError(
            "--ray needs the optional Ray dependency: pip install 'unn[ray]' (or pip install 'ray>=2.9')"
        ) from None
    if ray.is_initialized():  # a driver that connected already (e.g. a test) is reused
        pass
    elif address == "local":  # a throwaway single-node instance with `workers` CPUs
        ray.init(num_cpus=workers, include_dashboard=False)
    else:
        ray.init(address=address)
    return ray


def _describe(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}"
