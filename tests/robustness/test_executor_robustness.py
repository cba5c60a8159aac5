"""Executor: a worker dying during start-up is replaced (issue 11 item 10); workers die with
their parent (item 10) and stay quiet on Ctrl-C (item 5); a UserError in a worker reaches the
caller as itself (item 11)."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from fusiondrive.errors import UserError
from fusiondrive.executor import ExecutorConfig, WorkerCrashError, run_tasks
from tests.robustness import helpers

ROOT = Path(__file__).resolve().parents[2]


def test_worker_dying_during_startup_is_replaced(tmp_path: Path) -> None:
    init = functools.partial(helpers.init_crash_first_times, str(tmp_path), 1)
    run = run_tasks(init, helpers.double_task, range(4), ExecutorConfig(workers=1, max_retries=2))
    results = dict(run)
    assert results == {i: 2 * i for i in range(4)}
    assert len(run.startup_failures) == 1 and "exit code" in run.startup_failures[0]


def test_worker_that_always_dies_during_startup_gives_up(tmp_path: Path) -> None:
    init = functools.partial(helpers.init_crash_first_times, str(tmp_path), 100)
    with pytest.raises(WorkerCrashError, match="starting up 3 times in a row"):
        dict(run_tasks(init, helpers.double_task, range(2), ExecutorConfig(workers=1, max_retries=2)))


def test_user_error_in_worker_reaches_caller_as_itself() -> None:
    with pytest.raises(UserError, match="no space left on /data writing unit-00001.h5"):
        dict(run_tasks(helpers.none_init, helpers.user_error_task, [1], ExecutorConfig(workers=1)))


def test_a_progress_bar_in_a_worker_makes_no_named_semaphore() -> None:
    # Killed mid-task (a study stopped while busy), a worker cannot unlink what it made; tqdm's
    # lock is a thread lock in workers, so its bars make nothing to leak.
    made = dict(run_tasks(helpers.none_init, helpers.progress_bar_task, [3, 4], ExecutorConfig(workers=2)))
    assert made == {0: [], 1: []}


@pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="POSIX named semaphores live in /dev/shm")
def test_workers_that_made_semaphores_leave_none_behind() -> None:
    # A worker stops with os._exit (no interpreter teardown); the semaphores it made must still be
    # unlinked, or the resource tracker warns of leaked ones when the owner exits.
    names = dict(run_tasks(helpers.none_init, helpers.semaphore_task, [0, 1], ExecutorConfig(workers=2)))
    assert len(names) == 2 and all(names.values())
    left = [n for n in names.values() if Path("/dev/shm", "sem." + n.lstrip("/")).exists()]
    assert not left, f"semaphores left behind by stopped workers: {left}"


def test_a_worker_whose_owner_is_gone_leaves_without_a_traceback(tmp_path: Path) -> None:
    # The owner died (its pipe end closed) before the death signal reached the worker: the
    # worker's next send fails. It must leave quietly, not print a traceback into the owner's log.
    script = tmp_path / "orphan.py"
    script.write_text(
        textwrap.dedent(
            """
            import multiprocessing as mp
            from fusiondrive.executor import _local_worker
            from tests.robustness import helpers
            owner_end, worker_end = mp.Pipe(duplex=True)
            owner_end.close()
            _local_worker(worker_end, helpers.none_init, helpers.double_task)
            print("not reached: the worker returned")
            """
        )
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, str(script)], cwd=ROOT, env=env, capture_output=True, text=True)
    assert done.returncode == 1 and "not reached" not in done.stdout
    assert done.stderr == "", done.stderr


def _script(marker_dir: Path, seconds: float) -> str:
    return textwrap.dedent(
        f"""
        import sys
        from fusiondrive.executor import ExecutorConfig, run_tasks
        from tests.robustness import helpers
        if __name__ == "__main__":
            try:
                for _ in run_tasks(helpers.none_init, helpers.slow_marker_task,
                                   [({str(marker_dir)!r}, {seconds})] * 2, ExecutorConfig(workers=2)):
                    pass
            except KeyboardInterrupt:
                print("parent interrupted", file=sys.stderr)
                sys.exit(130)
        """
    )


def _start(tmp_path: Path, seconds: float) -> tuple[subprocess.Popen, list[int]]:
    script = tmp_path / "parent.py"
    script.write_text(_script(tmp_path, seconds))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        cwd=ROOT,
        env=env,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=helpers.default_sigint,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list(tmp_path.glob("started-*"))) < 2:
        time.sleep(0.1)
    pids = [int(p.name.split("-")[1]) for p in tmp_path.glob("started-*")]
    assert len(pids) == 2, "the workers did not start"
    return proc, pids


def test_workers_exit_when_their_parent_is_killed(tmp_path: Path) -> None:
    proc, pids = _start(tmp_path, seconds=4.0)
    proc.kill()  # SIGKILL: no cleanup code runs in the parent
    proc.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(helpers.process_alive(p) for p in pids):
        time.sleep(0.1)
    assert not any(helpers.process_alive(p) for p in pids)
    # No wait needed here: a worker that outlived its parent long enough to finish its 4 s task
    # wrote its done file before it died, and a dead worker writes nothing more.
    assert not list(tmp_path.glob("done-*")), "an orphaned worker finished its task after the parent died"


def test_ctrl_c_stops_workers_quietly(tmp_path: Path) -> None:
    proc, pids = _start(tmp_path, seconds=30.0)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    assert not any(helpers.process_alive(p) for p in pids)
