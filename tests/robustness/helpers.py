"""Worker functions for the robustness tests (top-level, so spawned workers can import them)."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from fusiondrive.errors import UserError


def init_crash_first_times(marker_dir: str, times: int) -> dict:
    """Die during start-up (like a MetaDrive segfault) the first ``times`` worker starts."""
    directory = Path(marker_dir)
    started = len(list(directory.glob("start-*")))
    (directory / f"start-{started}-{os.getpid()}").touch()
    if started < times:
        os._exit(11)
    return {"pid": os.getpid()}


def double_task(state: dict, task: int) -> int:
    return 2 * task


def user_error_task(state: dict, task: int) -> int:
    raise UserError(f"no space left on /data writing unit-{task:05d}.h5")


def slow_marker_task(state: dict, task: tuple[str, float]) -> int:
    """Mark that the task started, sleep, then write a 'done' file (must not happen if orphaned)."""
    marker_dir, seconds = task
    directory = Path(marker_dir)
    (directory / f"started-{os.getpid()}").touch()
    time.sleep(seconds)
    (directory / f"done-{os.getpid()}").touch()
    return 0


def none_init() -> None:
    return None


def progress_bar_task(state: None, task: int) -> list[str]:
    """What a training or collection job does in a worker: a (quiet) progress bar. Returns the
    names of the named semaphores behind tqdm's write lock (none is wanted in a worker)."""
    from tqdm import tqdm

    sum(tqdm(range(task), disable=True))
    lock = tqdm.get_lock()  # tqdm's own: a pair of a multiprocessing and a thread lock
    return [part._semlock.name for part in getattr(lock, "locks", [lock]) if hasattr(part, "_semlock")]


_KEPT: list = []  # alive until the worker stops, as a library's module-level lock would be


def semaphore_task(state: None, task: int) -> str:
    """A named multiprocessing semaphore made in a worker and kept; returns its name."""
    import multiprocessing

    lock = multiprocessing.get_context("spawn").Lock()
    _KEPT.append(lock)
    return lock._semlock.name


def default_sigint() -> None:
    """``preexec_fn`` for the Ctrl-C tests' children: SIGINT at its default disposition.

    A process started in the background by a non-interactive shell (``cmd &``, as a CI script
    or ``nohup`` may do) inherits SIGINT *ignored*, and Python then installs no
    KeyboardInterrupt handler, so a child started from there would ignore the test's Ctrl-C.
    The tests check how fusiondrive handles Ctrl-C, so they give the child a terminal's default.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def process_alive(pid: int) -> bool:
    """Whether ``pid`` is a running process (a zombie, dead but not yet reaped, is not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text()
