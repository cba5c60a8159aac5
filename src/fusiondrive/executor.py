"""Run independent tasks on a pool of long-lived workers: local processes or Ray actors.

Collection and evaluation both use this. Each worker runs ``init_fn()`` once (building one
simulator is expensive, and MetaDrive allows one engine per process) and then runs tasks
``task_fn(state, task)`` one after another. A worker that dies mid-task (segfault, OOM kill,
``os._exit``) is replaced and the task re-run with the same inputs, at most ``max_retries``
times; each retry is logged and recorded in ``TaskRun.retries``. A worker that dies while
starting up (before its first task) is replaced the same way, at most ``max_retries`` times in
a row (``TaskRun.startup_failures``). Local workers ignore Ctrl-C (the parent stops them) and
exit when their parent process dies, so a killed parent never leaves a worker writing. A
``UserError`` raised in a worker (e.g. a disk-full ``WriteFailure``) reaches the caller as the
same one-line error. An ordinary Python exception
inside a task is a bug, not a crash: it is re-raised in the caller with the worker's traceback.

The local backend does not use ``multiprocessing.Pool`` because a pool hides which task a
dead worker held (and hangs on it). Here the parent hands each worker one task at a time over
its own pipe, so it always knows what a dead worker was doing. ``WorkerPool`` keeps the
workers between batches of tasks (a study's stages); ``run_tasks`` is a pool used for one batch.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import multiprocessing.util
import os
import signal
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any

from fusiondrive.errors import UserError

log = logging.getLogger(__name__)

BACKENDS = ("local", "ray")
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
RAY_EXTRA_HINT = "install the 'ray' extra: pip install 'fusiondrive[ray]'"


@dataclass
class ExecutorConfig:
    backend: str = "local"  # "local" (fork-server process pool) | "ray"
    workers: int = 1
    address: str | None = None  # Ray cluster address; None starts/joins a local Ray
    max_retries: int = 2  # a task whose worker died is re-run (same inputs) this often
    cpus_per_worker: float = 1.0  # Ray resource request per actor (one simulator per CPU)
    gpus_per_worker: float = 0.0  # Ray GPU request per actor (training jobs on a GPU cluster)

    def validate(self) -> None:
        if self.backend not in BACKENDS:
            raise UserError(f"unknown backend {self.backend!r}; choose one of {', '.join(BACKENDS)}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise UserError(f"workers must be a positive integer, got {self.workers!r}")
        if self.max_retries < 0:
            raise UserError(f"max_retries must be >= 0, got {self.max_retries!r}")
        if self.gpus_per_worker < 0:
            raise UserError(f"gpus per worker must be >= 0, got {self.gpus_per_worker!r}")
        if self.gpus_per_worker > 0 and self.backend != "ray":
            raise UserError("GPUs per worker are scheduled by the Ray backend only; add --backend ray")
        if self.address is not None and self.backend != "ray":
            raise UserError("an address is only used by the Ray backend; add --backend ray or drop --address")
        if self.backend == "ray":
            _import_ray()  # fail before any work starts, not after output directories exist


@dataclass(frozen=True)
class RetryRecord:
    task_index: int
    attempt: int  # the attempt that failed, 1 = first try
    reason: str


class WorkerCrashError(RuntimeError):
    """A task killed its worker more often than ``max_retries`` allows."""


class TaskError(RuntimeError):
    """``init_fn`` or ``task_fn`` raised; carries the worker-side traceback."""


@dataclass
class TaskRun:
    """The iterator ``run_tasks`` returns: yields ``(task_index, result)``; ``retries`` fills as it runs."""

    _generator: Iterator[tuple[int, Any]]
    retries: list[RetryRecord] = field(default_factory=list)
    # Workers that died while starting up (before their first task); each was replaced.
    startup_failures: list[str] = field(default_factory=list)

    def __iter__(self) -> TaskRun:
        return self

    def __next__(self) -> tuple[int, Any]:
        return next(self._generator)

    def close(self) -> None:
        """Stop all workers (also done when iteration ends or raises)."""
        self._generator.close()  # type: ignore[attr-defined]

    def __enter__(self) -> TaskRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_tasks(
    init_fn: Callable[[], Any],
    task_fn: Callable[[Any, Any], Any],
    tasks: Iterable[Any],
    config: ExecutorConfig | None = None,
) -> TaskRun:
    """Run ``task_fn(state, task)`` for every task; yield ``(task_index, result)`` as tasks finish.
    The workers start on the first ``next`` and stop when the iteration ends."""
    pool = WorkerPool(init_fn, task_fn, config)
    task_list = list(tasks)
    retries: list[RetryRecord] = []
    startup: list[str] = []

    def one_batch() -> Iterator[tuple[int, Any]]:
        try:
            yield from pool._run(task_list, retries, startup)
        finally:
            pool.close()

    return TaskRun(one_batch(), retries, startup)


class WorkerPool:
    """Workers kept between several batches of tasks (a study's stages): each worker runs
    ``init_fn`` once and then tasks of any batch, so a batch after the first starts no worker
    (no fork and no ``init_fn``; a Ray actor costs seconds) and finds what earlier tasks cached
    in the worker (e.g. the simulator a calibration built, which an evaluation reuses).

    A batch starts at most ``min(config.workers, len(tasks))`` workers, more only when a later
    batch needs them. A batch that ends early (an error, a worker that crashed too often, the
    caller closing it) stops every worker, as ``run_tasks`` does; the next batch starts new ones.
    """

    def __init__(
        self,
        init_fn: Callable[[], Any],
        task_fn: Callable[[Any, Any], Any],
        config: ExecutorConfig | None = None,
    ):
        self.config = config or ExecutorConfig()
        self.config.validate()
        self._backend = (
            _RayBackend(init_fn, task_fn, self.config)
            if self.config.backend == "ray"
            else _LocalBackend(init_fn, task_fn, self.config)
        )

    def run_tasks(self, tasks: Iterable[Any]) -> TaskRun:
        """Like ``run_tasks``, on this pool's workers; closing the returned run early stops them."""
        retries: list[RetryRecord] = []
        startup: list[str] = []
        return TaskRun(self._run(list(tasks), retries, startup), retries, startup)

    def _run(
        self, tasks: list[Any], retries: list[RetryRecord], startup: list[str]
    ) -> Iterator[tuple[int, Any]]:
        if not tasks:
            return
        finished = False
        try:
            yield from self._backend.run(tasks, retries, startup)
            finished = True
        finally:
            if not finished:
                self.close()

    def close(self) -> None:
        """Stop every worker: idle ones are asked to, busy ones killed (their output is atomic)."""
        self._backend.close()

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _record_retry(
    retries: list[RetryRecord], index: int, attempt: int, reason: str, max_retries: int
) -> None:
    if attempt > max_retries:
        raise WorkerCrashError(
            f"task {index} killed its worker {attempt} times (last: {reason}); giving up after "
            f"max_retries={max_retries}"
        )
    retries.append(RetryRecord(index, attempt, reason))
    log.warning("worker died running task %d (attempt %d: %s); re-running it", index, attempt, reason)


# --------------------------------------------------------------------------------------------
# local backend


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    return True


def _die_with_parent(owner_pid: int) -> None:
    """Make this worker exit when the process that owns its pool does (a killed owner must not
    leave it writing). A worker's parent is the fork server (``worker_context``), which exits as
    soon as the owner does; the death signal fires then."""
    # Ctrl-C reaches the whole process group; the owner decides what happens, workers stay quiet.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent or not _alive(owner_pid):  # it died before the signal was armed
        os._exit(1)
    # Elsewhere (and as a second line on Linux): a thread that watches the parent and the owner.
    import threading

    def watch() -> None:
        while os.getppid() == parent and _alive(owner_pid):
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


# What every worker imports anyway (torch; the simulator for collection and evaluation), imported
# once by the fork server instead of once per worker: a worker then starts in a fraction of a
# second, not the 2-5 s of a fresh interpreter importing them (measured on the 2-core box).
# torch._dynamo too: torch.optim wraps its optimizers' methods in torch._disable_dynamo, which
# imports torch._dynamo on the first call, so every training job's first optimizer paid that
# import (3.5-4.8 s on the 2-core box under load) in its freshly forked worker. The import
# starts no thread.
FORK_SERVER_PRELOAD = ("torch", "torch._dynamo", "metadrive", "fusiondrive.envs")


def worker_context() -> Any:
    """The multiprocessing context of local workers: a fork server. Each worker is forked from a
    clean server process that has imported ``FORK_SERVER_PRELOAD`` and built nothing (MetaDrive
    allows one engine per process, and a plain fork would copy the owner's engine and threads);
    the server starts on the first worker and serves every later one of this process."""
    context = mp.get_context("forkserver")
    context.set_forkserver_preload(list(FORK_SERVER_PRELOAD))
    return context


class _OwnerSurroundings:
    """What a spawned worker would have taken from its owner at start and a forked-from-the-server
    one does not: the environment and the standard output and error as they are now (the server
    has those of the moment it started; e.g. pytest redirects them per test). Pickled into the
    worker's arguments: the descriptors travel as duplicates (multiprocessing's ``DupFd``)."""

    def __init__(self) -> None:
        self.environ = dict(os.environ)

    def __reduce__(self) -> tuple[Callable, tuple]:
        from multiprocessing.reduction import DupFd

        streams = []
        for fd in (1, 2):
            try:
                os.fstat(fd)
                streams.append(DupFd(fd))
            except OSError:  # closed in the owner: the worker keeps the server's
                streams.append(None)
        return _adopt_surroundings, (self.environ, *streams)


def _adopt_surroundings(environ: dict[str, str], stdout: Any, stderr: Any) -> None:
    os.environ.clear()
    os.environ.update(environ)
    for target, stream in ((1, stdout), (2, stderr)):
        if stream is not None:
            fd = stream.detach()
            os.dup2(fd, target)
            os.close(fd)


def _local_worker(
    conn: Connection,
    init_fn: Callable[[], Any],
    task_fn: Callable[[Any, Any], Any],
    owner_pid: int | None = None,
    surroundings: None = None,  # unpickling _OwnerSurroundings already adopted them
) -> None:
    if owner_pid is not None:
        _die_with_parent(owner_pid)
    _thread_lock_for_progress_bars()
    try:
        _serve(conn, init_fn, task_fn)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        # The owner is gone (killed, or stopped by a signal) and its end of the pipe with it,
        # before the death signal reached this worker: nobody is left to report to, and each
        # task's files are written atomically. Leave quietly, not with one traceback per worker.
        os._exit(1)


def _thread_lock_for_progress_bars() -> None:
    """tqdm builds a multiprocessing lock (a named semaphore) for its first bar; a worker killed
    mid-task (a study stopped while it is busy) cannot unlink it, and the resource tracker then
    warns of leaked semaphores. A worker draws no bar beside another process's, so a thread lock
    does tqdm's job here."""
    try:
        from tqdm import tqdm
    except ImportError:
        return
    import threading

    tqdm.set_lock(threading.RLock())


def _serve(conn: Connection, init_fn: Callable[[], Any], task_fn: Callable[[Any, Any], Any]) -> None:
    """A worker's life: build its state, then run the owner's tasks until it says stop."""
    try:
        state = init_fn()
    except UserError as err:  # e.g. a write the file system refused: the parent shows its one line
        conn.send(("user_error", -1, err))
        return
    except BaseException:  # report any init failure to the parent instead of dying silently
        conn.send(("init_error", -1, traceback.format_exc()))
        return
    conn.send(("ready", -1, None))
    while True:
        message = conn.recv()
        if message is None:
            # Asked to stop with no task running: every result went out through the pipe and each
            # task's files were written atomically, so the interpreter's teardown (torch's and
            # MetaDrive's finalizers: 0.6-1 s a worker here, paid by every stage of a study and
            # every evaluation) has nothing left to save.
            # What it does not skip: multiprocessing's own exit finalizers, which unlink the named
            # semaphores this process made (a task's or a library's multiprocessing lock);
            # skipped, the resource tracker warns of "leaked semaphore objects" at the study's end.
            mp.util._run_finalizers(0)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)
        index, task = message
        try:
            result = task_fn(state, task)
        except UserError as err:
            conn.send(("user_error", index, err))
            continue
        except BaseException:
            conn.send(("task_error", index, traceback.format_exc()))
            continue
        conn.send(("result", index, result))


class _LocalWorker:
    def __init__(self, context: Any, init_fn: Callable, task_fn: Callable):
        self.conn, child_conn = context.Pipe(duplex=True)
        self.process = context.Process(
            target=_local_worker,
            args=(child_conn, init_fn, task_fn, os.getpid(), _OwnerSurroundings()),
            daemon=True,
        )
        self.process.start()
        child_conn.close()  # so the parent sees EOF when the child dies
        self.task: tuple[int, Any] | None = None
        self.ready = False

    def stop(self) -> None:
        if self.process.is_alive():
            with contextlib.suppress(BrokenPipeError, OSError):  # it may be dying already
                self.conn.send(None)
            self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout=5)
        self.conn.close()


class _LocalBackend:
    def __init__(self, init_fn: Callable, task_fn: Callable, config: ExecutorConfig):
        self.init_fn, self.task_fn, self.config = init_fn, task_fn, config
        self.context = worker_context()
        self.workers: list[_LocalWorker] = []

    def _start_worker(self) -> _LocalWorker:
        return _LocalWorker(self.context, self.init_fn, self.task_fn)

    def run(
        self, tasks: list[Any], retries: list[RetryRecord], startup_failures: list[str]
    ) -> Iterator[tuple[int, Any]]:
        config = self.config
        consecutive_startup_deaths = 0  # reset whenever a worker comes up
        pending: deque[tuple[int, Any]] = deque(enumerate(tasks))
        attempts = [0] * len(tasks)
        remaining = len(tasks)
        workers = self.workers
        while len(workers) < min(config.workers, len(tasks)):
            workers.append(self._start_worker())

        def assign(worker: _LocalWorker) -> None:
            if pending and worker.ready and worker.task is None:
                task = pending.popleft()
                try:
                    worker.conn.send(task)
                except OSError:  # it died while idle (e.g. between batches): replaced in the loop
                    pending.appendleft(task)
                    return
                worker.task = task

        for worker in workers:  # those left ready by an earlier batch send nothing until asked
            assign(worker)
        while remaining:
            ready = wait([w.conn for w in workers] + [w.process.sentinel for w in workers])
            for slot, worker in enumerate(list(workers)):
                message = None
                dead = False
                if worker.conn in ready or worker.process.sentinel in ready:
                    try:
                        if worker.conn.poll():
                            message = worker.conn.recv()
                        elif not worker.process.is_alive():
                            dead = True
                    except (EOFError, OSError):
                        dead = True
                if dead:
                    worker.process.join(timeout=5)
                    reason = f"exit code {worker.process.exitcode}"
                    if worker.task is None:
                        if not worker.ready:
                            # Like a crash mid-task (MetaDrive can segfault while building its
                            # engine): replace the worker, at most max_retries times in a row.
                            consecutive_startup_deaths += 1
                            if consecutive_startup_deaths > config.max_retries:
                                raise WorkerCrashError(
                                    f"workers died while starting up {consecutive_startup_deaths} times "
                                    f"in a row (last: {reason}); giving up after "
                                    f"max_retries={config.max_retries}"
                                )
                            startup_failures.append(reason)
                            log.warning("a worker died while starting up (%s); starting another", reason)
                    else:
                        index, task = worker.task
                        attempts[index] += 1
                        _record_retry(retries, index, attempts[index], reason, config.max_retries)
                        pending.appendleft((index, task))
                    worker.stop()
                    workers[slot] = self._start_worker()
                    continue
                if message is None:
                    continue
                kind, index, payload = message
                if kind == "ready":
                    worker.ready = True
                    consecutive_startup_deaths = 0
                elif kind == "user_error":
                    raise payload
                elif kind == "init_error":
                    raise TaskError(f"worker initialisation failed:\n{payload}")
                elif kind == "task_error":
                    raise TaskError(f"task {index} raised:\n{payload}")
                else:
                    worker.task = None
                    remaining -= 1
                    yield index, payload
                assign(worker)

    def close(self) -> None:
        # Idle workers are asked to stop; busy ones (an interruption or error) are killed at once:
        # their task's output is atomic, so a killed task leaves nothing half-written.
        workers, self.workers = self.workers, []
        for worker in workers:
            if worker.task is not None and worker.process.is_alive():
                worker.process.kill()
        for worker in workers:
            worker.stop()


# --------------------------------------------------------------------------------------------
# Ray backend


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as err:
        raise UserError(f"the Ray backend needs Ray, which is not installed; {RAY_EXTRA_HINT}") from err
    return ray


def ray_cluster_gpus(address: str | None) -> float:
    """The GPUs the Ray cluster at ``address`` (None: a local one) offers; connects if needed
    (the connection stays for the tasks that follow)."""
    ray = _import_ray()
    _connect_ray(ray, address)
    return float(ray.cluster_resources().get("GPU", 0.0))


def _connect_ray(ray: Any, address: str | None) -> bool:
    """Connects to the cluster at ``address`` (None: starts a local one) unless already
    connected; True when this call made the connection."""
    if ray.is_initialized():
        return False
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    except ConnectionError as err:
        raise UserError(f"cannot reach the Ray cluster at {address!r}: {err}") from err
    return True


class _RayBackend:
    def __init__(self, init_fn: Callable, task_fn: Callable, config: ExecutorConfig):
        self.init_fn, self.task_fn, self.config = init_fn, task_fn, config
        self.actor_class: Any = None
        self.idle: list[Any] = []  # actors kept between batches
        self.in_flight: dict[Any, tuple[int, Any, Any]] = {}  # ref -> (index, task, actor)
        self.started_here = False

    def _start_actor(self) -> Any:
        return self.actor_class.remote(self.init_fn, self.task_fn)

    def run(
        self, tasks: list[Any], retries: list[RetryRecord], startup_failures: list[str]
    ) -> Iterator[tuple[int, Any]]:
        ray = _import_ray()
        config = self.config
        if self.actor_class is None:
            self.started_here = _connect_ray(ray, config.address)

            @ray.remote(num_cpus=config.cpus_per_worker, num_gpus=config.gpus_per_worker, max_restarts=0)
            class _Actor:
                def __init__(self, init_fn_: Callable, task_fn_: Callable):
                    self.state = init_fn_()
                    self.task_fn = task_fn_

                def run(self, task: Any) -> Any:
                    return self.task_fn(self.state, task)

            self.actor_class = _Actor
        pending: deque[tuple[int, Any]] = deque(enumerate(tasks))
        attempts = [0] * len(tasks)
        idle = self.idle
        while len(idle) < min(config.workers, len(tasks)):
            idle.append(self._start_actor())
        in_flight = self.in_flight
        while pending or in_flight:
            while pending and idle:
                actor = idle.pop()
                index, task = pending.popleft()
                in_flight[actor.run.remote(task)] = (index, task, actor)
            done, _ = ray.wait(list(in_flight), num_returns=1)
            ref = done[0]
            index, task, actor = in_flight.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayActorError as err:
                attempts[index] += 1
                ray.kill(actor, no_restart=True)
                _record_retry(
                    retries,
                    index,
                    attempts[index],
                    f"Ray actor died: {type(err).__name__}",
                    config.max_retries,
                )
                pending.appendleft((index, task))
                idle.append(self._start_actor())
                continue
            except ray.exceptions.RayTaskError as err:
                idle.append(actor)
                cause = getattr(err, "cause", None)
                if isinstance(cause, UserError):
                    raise cause from None
                raise TaskError(f"task {index} raised:\n{err}") from err
            idle.append(actor)
            yield index, result

    def close(self) -> None:
        if self.actor_class is None:
            return
        ray = _import_ray()
        actors = self.idle + [actor for _, _, actor in self.in_flight.values()]
        self.idle, self.in_flight = [], {}
        for actor in actors:
            with contextlib.suppress(Exception):  # an actor that already died cannot be killed again
                ray.kill(actor, no_restart=True)
        self.actor_class = None
        if self.started_here:
            ray.shutdown()
            self.started_here = False
