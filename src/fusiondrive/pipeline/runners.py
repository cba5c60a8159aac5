"""What each kind of job does, in a worker (a local process or a Ray actor).

``run_job`` is the executor's task function: it takes the job's lock, records its state
(``running``, then ``done`` with its output or ``failed`` with a one-line error) and calls the
runner of its kind: ``collect`` (a dataset from a collect spec), ``dataset`` (an existing
directory, fingerprinted), ``train`` (a run, in segments that stop at each curve checkpoint),
``calibrate`` (C0 on validation seeds), ``evaluate`` (one run or expert in one setting on the
test seeds) and ``curve`` (one checkpoint on the validation seeds). Training and evaluation
jobs report their progress to ``DIR/jobs/progress/<id>.json`` (progress.py).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError
from fusiondrive.pipeline.jobs import (
    git_commit,
    lock_path,
    now,
    one_line,
    read_state,
    weights_fingerprint,
    write_state,
)
from fusiondrive.pipeline.plan import Job
from fusiondrive.pipeline.progress import ProgressCallback, ProgressFile, RunningTotal, progress_path
from fusiondrive.policy import DEFAULT_ENSEMBLE_ACTION
from fusiondrive.spec import (
    CALIBRATION_DIR,
    CALIBRATION_FILE,
    CHECKPOINT_DIR,
    FINAL_CHECKPOINT,
    LAST_CHECKPOINT,
    RUN_FILE,
)

# What a job's progress counts; collecting and fingerprinting a dataset report none.
PROGRESS_UNITS = {"train": "updates", "calibrate": "episodes", "evaluate": "episodes", "curve": "episodes"}


def init_job_worker(threads: int) -> dict[str, Any]:
    """Executor ``init_fn``: single-threaded torch; allowed to start the episode workers of its jobs."""
    import multiprocessing as mp

    process = mp.current_process()
    if process.daemon:
        # Local executor workers are daemonic, and daemonic processes may not start children;
        # collection and evaluation jobs start their own simulator workers. Those die with this
        # worker (the executor arms a parent-death signal in every worker it starts).
        process.daemon = False
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    import torch

    torch.set_num_threads(threads)
    return {"threads": threads}


def run_job(worker: dict[str, Any], task: dict[str, Any]) -> dict[str, Any]:
    """Executor ``task_fn``: run one job under its lock, record its state; never raises."""
    import fcntl

    out = Path(task["out"])
    job = Job.from_dict(task["job"])
    lock = lock_path(out, job.id)
    lock.parent.mkdir(parents=True, exist_ok=True)
    with lock.open("a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return {"id": job.id, "status": "failed", "error": "the job is running in another process"}
        previous = read_state(out, job.id) or {}
        same_inputs = previous.get("inputs_hash") == task["inputs_hash"]
        state = {
            "id": job.id,
            "kind": job.kind,
            "status": "running",
            "inputs": task["inputs"],
            "inputs_hash": task["inputs_hash"],
            "started": now(),
            "attempt": int(previous.get("attempt", 0)) + 1 if same_inputs else 1,
            "pid": os.getpid(),
        }
        write_state(out, job.id, state)
        progress_file = progress_path(out, job.id)
        progress_file.unlink(missing_ok=True)  # an earlier attempt's
        unit = PROGRESS_UNITS.get(job.kind)
        progress = ProgressFile(progress_file, unit) if unit else None
        started = time.perf_counter()
        try:
            output = RUNNERS[job.kind](job, worker, resume=same_inputs, progress=progress)
        except Exception as err:  # a failed job is recorded and the study goes on
            if job.kind in ("calibrate", "evaluate", "curve"):
                with contextlib.suppress(Exception):
                    drop_cached_env()  # it may be in a bad state after a failure
            state.update(
                status="failed", error=one_line(err), finished=now(), seconds=time.perf_counter() - started
            )
            write_state(out, job.id, state)
            return {"id": job.id, "status": "failed", "error": state["error"], "seconds": state["seconds"]}
        state.update(status="done", output=output, finished=now(), seconds=time.perf_counter() - started)
        state.pop("error", None)
        write_state(out, job.id, state)
        return {"id": job.id, "status": "done", "seconds": state["seconds"]}


def run_collect(
    job: Job, worker: dict[str, Any], resume: bool, progress: ProgressCallback | None = None
) -> dict[str, Any]:
    from fusiondrive.data import OfflineDataset
    from fusiondrive.data.collect import CollectionSpec, collect
    from fusiondrive.executor import ExecutorConfig

    path = Path(job.params["path"])
    if not resume and path.exists():
        shutil.rmtree(path)  # another collection spec: start over (collect resumes only the same one)
    spec = CollectionSpec(**job.params["collection"])
    collect(
        spec,
        path,
        executor=ExecutorConfig(workers=job.params["workers"]),
        created_by=f"fusiondrive study ({job.id})",
        progress=False,
    )
    return {"dataset_fingerprint": str(OfflineDataset(path).fingerprint), "path": str(path)}


def run_dataset(
    job: Job, worker: dict[str, Any], resume: bool, progress: ProgressCallback | None = None
) -> dict[str, Any]:
    from fusiondrive.data import OfflineDataset

    return {
        "dataset_fingerprint": str(OfflineDataset(job.params["path"]).fingerprint),
        "path": job.params["path"],
    }


def _copy_atomic(source: Path, target: Path) -> None:
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.copyfile(source, tmp)
    os.replace(tmp, target)


def run_train(
    job: Job, worker: dict[str, Any], resume: bool, progress: ProgressCallback | None = None
) -> dict[str, Any]:
    from fusiondrive.algos.trainer import train

    p = job.params
    run = Path(p["run_dir"])
    ckpt = run / CHECKPOINT_DIR
    if run.exists() and (
        not resume or not (run / RUN_FILE).is_file() or not (ckpt / LAST_CHECKPOINT).is_file()
    ):
        shutil.rmtree(run)  # inputs changed, or killed before the first checkpoint: start over
    snapshots = {}
    for step in p["checkpoints"]:
        snapshot = ckpt / f"step{step}.pt"
        if not snapshot.is_file():
            has_run = (run / RUN_FILE).is_file()
            train(
                p["method"],
                p["data_dir"],
                run,
                preset=p["preset"],
                steps=p["steps"],
                seed=p["seed"],
                device=worker.get("device", "cpu"),
                resume=has_run,
                overrides=None if has_run else dict(p["overrides"]),
                progress=False,
                threads=worker["threads"],
                stop_at=step,
                on_progress=progress,
            )
            # Each segment stops inside the one run (its lr schedule spans all of it) on the
            # weights an uninterrupted run has at that step (resume-exact).
            _copy_atomic(ckpt / LAST_CHECKPOINT, snapshot)
        snapshots[str(step)] = weights_fingerprint(snapshot)
    return {
        "run_dir": str(run),
        "checkpoint_fingerprint": weights_fingerprint(ckpt / FINAL_CHECKPOINT),
        "snapshots": snapshots,
        "git_commit": git_commit(),
    }


class _KeptEnv:
    """A simulator the job worker keeps between evaluation jobs: ``close`` is left to the cache."""

    def __init__(self, env: Any):
        self._env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def close(self) -> None:
        pass


_ENV_CACHE: dict[str, Any] = {}


def cached_env(env_config: dict[str, Any]) -> Any:
    """One simulator per job worker, rebuilt only when the env config changes.

    An episode is a pure function of (env config, scenario seed, road, policy), so reusing the
    simulator of the previous evaluation job gives the same records and saves its start-up
    (several seconds per job, most of a small evaluation). MetaDrive allows one engine per
    process: the old one is closed before another is built.
    """
    from fusiondrive.envs import make_safe_drive_env

    key = json.dumps(env_config, sort_keys=True)
    if _ENV_CACHE.get("key") != key:
        drop_cached_env()
        _ENV_CACHE["env"] = make_safe_drive_env(env_config)
        _ENV_CACHE["key"] = key
    return _KeptEnv(_ENV_CACHE["env"])


def drop_cached_env() -> None:
    old = _ENV_CACHE.pop("env", None)
    _ENV_CACHE.pop("key", None)
    if old is not None:
        old.close()


def run_evaluate(
    job: Job, worker: dict[str, Any], resume: bool, progress: ProgressCallback | None = None
) -> dict[str, Any]:
    from fusiondrive.eval.evaluate import evaluate

    p = job.params
    for run in p["target"].split(",") if "ensemble_action" in p else [p["target"]]:
        leftover = Path(run) / CALIBRATION_FILE
        if p.get("uncalibrated") and leftover.is_file():
            # load_policy would silently take its C0 although the spec no longer calibrates this method.
            raise UserError(
                f"{leftover} is left from an earlier calibration of {p['method']}, which the spec no "
                f"longer calibrates; delete it (and {leftover.parent / CALIBRATION_DIR}) or add "
                f"{p['method']} to calibrate.methods"
            )
    evaluate(
        p["target"],
        p["evaluate_setting"],
        p["episodes"],
        p["start_seed"],
        roads=p["roads"],
        workers=1,
        out=p["out"],
        data=p["data"],
        density_factor=p["density_factor"],
        ensemble_action=p.get("ensemble_action", DEFAULT_ENSEMBLE_ACTION),
        verbose=False,
        in_process=True,
        env_factory=cached_env,
        on_progress=progress,
    )
    return {"eval_file": p["out"], "git_commit": git_commit()}


def run_calibrate(
    job: Job, worker: dict[str, Any], resume: bool, progress: ProgressCallback | None = None
) -> dict[str, Any]:
    from fusiondrive.eval.calibrate import calibrate

    p = job.params
    run = Path(p["run_dir"])
    planned = len(p["budgets"]) * p["episodes"]  # an ensemble's member screening comes on top
    if not resume:  # new weights or new candidates: this job's earlier sweep points do not apply
        shutil.rmtree(run / CALIBRATION_DIR, ignore_errors=True)
        (run / CALIBRATION_FILE).unlink(missing_ok=True)
    chosen = calibrate(
        run,
        p["budgets"],
        p["episodes"],
        p["start_seed"],
        p["setting"],
        workers=1,
        verbose=False,
        in_process=True,
        env_factory=cached_env,
        on_progress=None if progress is None else RunningTotal(progress, planned),
    )
    return {
        "run_dir": str(run),
        "checkpoint_fingerprint": weights_fingerprint(run / CHECKPOINT_DIR / FINAL_CHECKPOINT),
        "cost_budget": chosen["cost_budget"],
        "calibration_file": str(run / CALIBRATION_FILE),
        "git_commit": git_commit(),
    }


def run_curve(
    job: Job, worker: dict[str, Any], resume: bool, progress: ProgressCallback | None = None
) -> dict[str, Any]:
    from fusiondrive.eval.evaluate import evaluate

    p = job.params
    view = Path(p["view_dir"])
    if view.exists():
        shutil.rmtree(view)
    (view / CHECKPOINT_DIR).mkdir(parents=True)
    # A run directory whose final weights are this checkpoint: evaluate loads it like any run.
    shutil.copyfile(Path(p["run_dir"]) / RUN_FILE, view / RUN_FILE)
    snapshot = Path(p["run_dir"]) / CHECKPOINT_DIR / f"step{p['step']}.pt"
    try:
        os.link(snapshot, view / CHECKPOINT_DIR / FINAL_CHECKPOINT)
    except OSError:
        shutil.copyfile(snapshot, view / CHECKPOINT_DIR / FINAL_CHECKPOINT)
    evaluate(
        str(view),
        "policy-mismatch",
        p["episodes"],
        p["start_seed"],
        workers=1,
        out=p["out"],
        verbose=False,
        in_process=True,
        env_factory=cached_env,
        on_progress=progress,
    )
    return {"eval_file": p["out"], "git_commit": git_commit()}


RUNNERS = {
    "collect": run_collect,
    "dataset": run_dataset,
    "train": run_train,
    "calibrate": run_calibrate,
    "evaluate": run_evaluate,
    "curve": run_curve,
}
