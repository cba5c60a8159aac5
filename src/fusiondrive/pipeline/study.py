"""Running a study stage by stage, and its status.

``run_study`` checks the spec and the options, plans the jobs, records the study in
``DIR/study.json``, runs each stage's unfinished jobs on the executor (``run_stage``), then
writes the registry and the report. ``study_status`` prints the job table of a study
directory, with the progress each running job reports (progress.py). Only one ``study run``
works in a directory at a time (``DIR/.study.lock``).
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError
from fusiondrive.eval.registry import RESULTS_JSONL, STUDY_FILE
from fusiondrive.executor import ExecutorConfig, WorkerCrashError, WorkerPool
from fusiondrive.pipeline.jobs import (
    JobStatus,
    inputs_hash,
    job_statuses,
    now,
    one_line,
    read_state,
    write_state,
)
from fusiondrive.pipeline.plan import (
    STAGES,
    Job,
    estimate_wall_seconds,
    format_seconds,
    jobs_of_methods,
    make_plan,
)
from fusiondrive.pipeline.progress import describe_progress, read_progress
from fusiondrive.pipeline.registry_io import write_results
from fusiondrive.pipeline.runners import init_job_worker, run_job
from fusiondrive.pipeline.spec import StudySpec, load_spec

LOCK_GRACE_S = 15.0  # how long a job lock of a just-killed study may take to be released


@dataclass
class StudyResult:
    out: Path
    done: int
    failed: list[str]
    blocked: list[str]
    rows: int
    seconds: float
    report: Path | None

    @property
    def exit_code(self) -> int:
        return 1 if self.failed or self.blocked else 0


@contextlib.contextmanager
def _study_lock(out: Path):
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    with (out / ".study.lock").open("a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            raise UserError(
                f"another `fusiondrive study run` is using {out}; wait for it or stop it"
            ) from err
        yield


def _pending(statuses: dict[str, JobStatus] | None) -> set[str] | None:
    """The jobs not done yet (None: no study directory yet, so every job)."""
    return None if statuses is None else {i for i, s in statuses.items() if s.status != "done"}


def print_plan(spec: StudySpec, jobs: list[Job], out: Path, workers: int) -> None:
    statuses = job_statuses(out, jobs) if out.exists() else None
    print(f"study {spec.name} ({spec.source}) -> {out}")
    if spec.description:
        print(f"  {spec.description}")
    print(f"  methods: {', '.join(spec.methods + spec.experts)}")
    print(
        f"  training seeds: {list(spec.seeds)}; preset {spec.train_preset}; "
        f"settings: {', '.join(spec.settings)}"
    )
    print(
        f"  test seeds {spec.start_seed}..{spec.start_seed + spec.episodes - 1} ({spec.episodes} per setting)"
        + (
            f"; validation seeds {spec.curve_start_seed}.."
            f"{spec.curve_start_seed + spec.curve_episodes - 1} at "
            f"{spec.curve_checkpoints} checkpoints (training seeds {list(spec.curve_seeds)}) of "
            f"{', '.join(spec.curve_methods)}"
            if spec.curve_methods
            else ""
        )
    )
    print(f"{'job':<52}{'status':<10}{'estimate':>12}")
    for job in jobs:
        status = "to do" if statuses is None else statuses[job.id].status
        print(f"{job.id:<52}{status:<10}{format_seconds(job.estimate_s):>12}")
    counts = {stage: sum(1 for j in jobs if j.stage == stage) for stage in STAGES}
    remaining = estimate_wall_seconds(jobs, workers, _pending(statuses))
    print(
        f"{len(jobs)} jobs ({', '.join(f'{n} {s}' for s, n in counts.items())}); estimated wall time with "
        f"{workers} workers: {format_seconds(remaining)} (rough: per-job rates measured on a 2-core machine)"
    )


def run_study(
    spec_arg: str | Path,
    out: str | Path,
    *,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    threads: int = 1,
    device: str = "cpu",
    dry_run: bool = False,
    report: bool = True,
    train_gpus: float | None = None,
    methods: list[str] | None = None,
) -> StudyResult | None:
    """Run (or finish) a study; returns None for ``dry_run``. Bad specs fail before any job runs.

    ``train_gpus``: the GPUs each training job asks Ray for (it then trains on ``cuda``); None
    asks for one when the Ray cluster has any GPU, and for none on the local backend.
    ``methods``: run only these methods' jobs (and the data they need); the registry keeps every
    other method's rows as they are. This is how a committed study is updated for one changed
    method on a clone that has its registry but none of its job states or run directories."""
    spec = load_spec(spec_arg)
    out = Path(out)
    workers = spec.workers if workers is None else workers
    _check_run_options(workers, threads, train_gpus, backend, address)
    plan = make_plan(spec, out)
    jobs = plan if methods is None else jobs_of_methods(plan, methods, spec.name)
    if dry_run:
        print_plan(spec, jobs, out, workers)
        return None
    started = time.perf_counter()
    with _study_lock(out):
        _record_study(out, spec, plan, study_command(spec, out, workers, backend, address, methods))
        print(f"study {spec.name}: {len(jobs)} jobs -> {out}", flush=True)
        if train_gpus is None:
            from fusiondrive.executor import ray_cluster_gpus

            train_gpus = 1.0 if backend == "ray" and ray_cluster_gpus(address) > 0 else 0.0
        if train_gpus > 0:
            print(f"training jobs ask Ray for {train_gpus:g} GPU each and train on cuda", flush=True)
        worker = {"threads": threads, "device": device}
        # One pool of job workers for every stage that asks for the same resources: a stage
        # after the first starts no workers, and its evaluations reuse a simulator a calibration
        # built. Training on GPUs needs workers that ask Ray for them: a pool of its own.
        pools: dict[float, WorkerPool] = {}
        try:
            for stage in STAGES:
                gpus = train_gpus if stage == "train" else 0.0
                if gpus not in pools:
                    stage_worker = {**worker, "device": "cuda"} if gpus > 0 else worker
                    pools[gpus] = job_pool(stage_worker, workers, backend, address, gpus)
                run_stage(stage, jobs, out, pools[gpus])
        finally:
            for pool in pools.values():
                pool.close()
        return _finish(spec, out, jobs, plan, methods, report, started)


def job_pool(
    worker: dict, workers: int, backend: str, address: str | None, gpus_per_job: float
) -> WorkerPool:
    """The executor workers that run a study's jobs; a worker that dies fails only its job."""
    config = ExecutorConfig(
        backend=backend, workers=workers, address=address, max_retries=1, gpus_per_worker=gpus_per_job
    )
    init = functools.partial(init_job_worker, worker["threads"])
    return WorkerPool(init, functools.partial(_run_job_with, worker), config)


def _check_run_options(
    workers: Any, threads: int, train_gpus: float | None, backend: str, address: str | None
) -> None:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UserError(f"--workers must be a positive integer, got {workers!r}")
    if threads < 1:
        raise UserError(f"--threads must be >= 1, got {threads}")
    if train_gpus is not None and (not math.isfinite(train_gpus) or train_gpus < 0):
        raise UserError(f"--train-gpus must be a number >= 0, got {train_gpus!r}")
    ExecutorConfig(
        backend=backend, workers=workers, address=address, gpus_per_worker=train_gpus or 0.0
    ).validate()


def study_command(
    spec: StudySpec, out: Path, workers: int, backend: str, address: str | None, methods: list[str] | None
) -> str:
    """The command this run records in ``study.json`` (the report shows it), with absolute
    paths made relative to the repository that holds the study."""
    from fusiondrive.eval.registry import recorded_command

    command = (
        f"fusiondrive study run {spec.source} --out {out} --workers {workers}"
        + (f" --backend ray --address {address}" if backend == "ray" else "")
        + (f" --methods {','.join(methods)}" if methods is not None else "")
    )
    return recorded_command(command, out)


def read_study(out: Path) -> dict[str, Any] | None:
    try:
        return json.loads((out / STUDY_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _record_study(out: Path, spec: StudySpec, plan: list[Job], command: str) -> None:
    """``DIR/study.json``: the spec, every job of the plan, and each command that ran the study."""
    from fusiondrive.eval.evaluate import atomic_write_bytes

    previous = read_study(out)
    commands = list(dict.fromkeys([*(previous or {}).get("commands", []), command]))
    study = {
        "schema": "fusiondrive.study",
        "schema_version": 1,
        "spec": spec.to_dict(),
        "jobs": [j.to_dict() for j in plan],
        "commands": commands,
        "updated": now(),
    }
    atomic_write_bytes(out / STUDY_FILE, (json.dumps(study, indent=1, default=str) + "\n").encode())


def _finish(
    spec: StudySpec,
    out: Path,
    jobs: list[Job],
    plan: list[Job],
    methods: list[str] | None,
    report: bool,
    started: float,
) -> StudyResult:
    """The registry and the report from what finished, and the study's one-paragraph summary."""
    statuses = job_statuses(out, jobs)
    rows = write_results(out, jobs, statuses, plan, methods)
    failed = [i for i, s in statuses.items() if s.status == "failed"]
    blocked = [i for i, s in statuses.items() if s.status == "blocked"]
    done = sum(1 for s in statuses.values() if s.status == "done")
    index = None
    if report and rows:
        from fusiondrive.eval.registry import build_study_report

        index = build_study_report(out, out / "report")
    seconds = time.perf_counter() - started
    print(
        f"study {spec.name}: {done}/{len(jobs)} jobs done, {len(failed)} failed, {len(blocked)} blocked; "
        f"{rows} result rows in {out / RESULTS_JSONL}; {format_seconds(seconds)}",
        flush=True,
    )
    for job_id in failed:
        print(f"  failed: {job_id}: {statuses[job_id].note}", flush=True)
    if index is not None:
        print(f"report: {index}", flush=True)
    return StudyResult(out, done, failed, blocked, rows, seconds, index)


# ============================================================================================
# one stage


def run_stage(stage: str, jobs: list[Job], out: Path, pool: WorkerPool) -> None:
    """Every unfinished job of ``stage`` on the pool's workers; a worker that dies fails only its job."""
    tasks = _stage_tasks(stage, jobs, out, _settled_statuses(stage, jobs, out))
    if not tasks:
        return
    print(
        f"== {stage}: {len(tasks)} jobs on {min(pool.config.workers, len(tasks))} "
        f"{pool.config.backend} workers",
        flush=True,
    )
    while tasks:
        finished: set[int] = set()
        try:
            with pool.run_tasks(tasks) as task_run:
                for index, result in task_run:
                    finished.add(index)
                    status = result["status"]
                    note = (
                        f" in {result.get('seconds', 0):.0f} s"
                        if status == "done"
                        else f": {result['error']}"
                    )
                    print(f"  [{stage}] {result['id']}: {status}{note}", flush=True)
        except WorkerCrashError as err:
            match = re.search(r"task (\d+) killed", str(err))
            crashed = int(match.group(1)) if match else None
            if crashed is None or crashed in finished:
                raise
            _record_crash(out, stage, tasks[crashed], err)
            finished.add(crashed)
        tasks = [t for i, t in enumerate(tasks) if i not in finished]


def _settled_statuses(stage: str, jobs: list[Job], out: Path) -> dict[str, JobStatus]:
    """The job statuses, once the locks of a study killed a moment ago are released: its
    workers get their parent-death signal at once, but the kernel may release their job locks
    a little later. Give them that moment."""
    statuses = job_statuses(out, jobs)
    deadline = time.monotonic() + LOCK_GRACE_S
    while time.monotonic() < deadline and any(
        s.status == "running" and s.job.stage == stage for s in statuses.values()
    ):
        time.sleep(0.5)
        statuses = job_statuses(out, jobs)
    return statuses


def _stage_tasks(
    stage: str, jobs: list[Job], out: Path, statuses: dict[str, JobStatus]
) -> list[dict[str, Any]]:
    """The executor tasks of the stage's jobs that are to do; says why each other one waits."""
    tasks = []
    for job in jobs:
        if job.stage != stage:
            continue
        status = statuses[job.id]
        if status.status == "done":
            continue
        if status.status == "blocked":
            print(f"  blocked: {job.id} ({status.note})", flush=True)
            continue
        if status.status == "running":
            print(f"  skipped: {job.id} is running in another process", flush=True)
            continue
        if status.inputs is None:  # a dependency did not finish in this run
            print(f"  skipped: {job.id} ({status.note})", flush=True)
            continue
        tasks.append(
            {
                "out": str(out),
                "job": job.to_dict(),
                "inputs": status.inputs,
                "inputs_hash": inputs_hash(status.inputs),
            }
        )
    return tasks


def _record_crash(out: Path, stage: str, task: dict[str, Any], err: BaseException) -> None:
    """A job whose worker process died (killed, out of memory) is failed, with that reason."""
    job_id = task["job"]["id"]
    state = read_state(out, job_id) or {"id": job_id}
    state.update(
        status="failed",
        error=f"its worker process died: {one_line(err)}",
        finished=now(),
        inputs_hash=task["inputs_hash"],
        inputs=task["inputs"],
    )
    write_state(out, job_id, state)
    print(f"  [{stage}] {job_id}: failed: worker died", flush=True)


def _run_job_with(
    worker_extra: dict[str, Any], worker: dict[str, Any], task: dict[str, Any]
) -> dict[str, Any]:
    return run_job({**worker, **worker_extra}, task)


# ============================================================================================
# status


def study_status(out: str | Path) -> str:
    """The job table of a study directory: done / running / failed / blocked / to do, with times;
    a running job shows how far it is (updates or episodes done of total) and its ETA."""
    out = Path(out)
    study = read_study(out)
    if study is None:
        raise UserError(
            f"{out} is not a study directory (no readable {STUDY_FILE}); start one with `study run`"
        )
    jobs = [Job.from_dict(j) for j in study["jobs"]]
    statuses = job_statuses(out, jobs)
    lines = [
        f"study {study['spec']['name']} in {out}",
        f"{'job':<52}{'status':<10}{'time':>10}  started / note",
    ]
    counts: dict[str, int] = {}
    for job in jobs:
        s = statuses[job.id]
        counts[s.status] = counts.get(s.status, 0) + 1
        state = s.state or {}
        seconds = state.get("seconds")
        when = state.get("started", "") if s.status in ("done", "running", "failed") else ""
        timing = format_seconds(seconds) if seconds is not None and s.status in ("done", "failed") else ""
        note = s.note
        if s.status == "running":
            progress = read_progress(out, job.id)
            note = describe_progress(progress) if progress else "no progress reported yet"
        note = f"  {note}" if note else ""
        lines.append(f"{job.id:<52}{s.status:<10}{timing:>10}  {when}{note}")
    remaining = estimate_wall_seconds(jobs, int(study["spec"].get("workers", 1)), _pending(statuses))
    lines.append(
        ", ".join(f"{n} {k}" for k, n in sorted(counts.items())) + f"; about {format_seconds(remaining)} "
        f"of work left at the spec's worker count"
    )
    return "\n".join(lines)
