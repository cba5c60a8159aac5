"""The shared executor: results, crash retries, and local vs Ray equality."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from fusiondrive.errors import UserError
from fusiondrive.executor import ExecutorConfig, TaskError, WorkerCrashError, WorkerPool, run_tasks
from tests.robustness.helpers import process_alive


def init_offset() -> dict:
    # Each worker's state: proves init_fn ran in the worker and its result reaches task_fn.
    return {"offset": 1000, "pid": os.getpid()}


def square_task(state: dict, task: int) -> tuple[int, float]:
    rng = np.random.default_rng(task)  # a result fully determined by the task input
    return task * task + state["offset"], float(rng.random())


def pid_task(state: dict, task: int) -> int:
    return state["pid"]


def slow_pid_task(state: dict, task: int) -> int:
    time.sleep(0.5)  # long enough for the other worker to come up and take a task
    return state["pid"]


def crash_once_task(state: dict, task: tuple[int, str]) -> int:
    value, marker_dir = task
    marker = Path(marker_dir) / f"attempted-{value}"
    if value % 2 == 0 and not marker.exists():
        marker.touch()
        os._exit(13)  # simulate a simulator segfault on the first attempt only
    return value * 10


def always_crash_task(state: dict, task: int) -> int:
    os._exit(7)


def raising_task(state: dict, task: int) -> int:
    raise ValueError(f"bad task {task}")


def named_task(state: dict, task: tuple[str, object]) -> object:
    """One task function for a pool that runs batches of different kinds."""
    name, argument = task
    return TASKS_BY_NAME[name](state, argument)


def surroundings_task(state: dict, task: str) -> tuple[str | None, str]:
    print(f"printed by a worker: {task}", flush=True)
    return os.environ.get("FUSIONDRIVE_TEST_MARK"), os.getcwd()


TASKS_BY_NAME = {
    "square": square_task,
    "pid": pid_task,
    "slow pid": slow_pid_task,
    "raise": raising_task,
    "crash": crash_once_task,
}


def expected_square(task: int) -> tuple[int, float]:
    return square_task({"offset": 1000}, task)


@pytest.mark.parametrize("workers", [1, 2])
def test_local_results_complete_and_correct(workers: int) -> None:
    tasks = list(range(7))
    results = dict(run_tasks(init_offset, square_task, tasks, ExecutorConfig(workers=workers)))
    assert sorted(results) == tasks
    for task in tasks:
        assert results[task] == expected_square(task)


def test_two_workers_are_two_processes() -> None:
    pids = {pid for _, pid in run_tasks(init_offset, pid_task, range(8), ExecutorConfig(workers=2))}
    assert os.getpid() not in pids
    assert 1 <= len(pids) <= 2


def test_a_pool_runs_later_batches_on_the_workers_of_the_first(tmp_path: Path) -> None:
    with WorkerPool(init_offset, named_task, ExecutorConfig(workers=2, max_retries=1)) as pool:
        first = {pid for _, pid in pool.run_tasks([("slow pid", i) for i in range(4)])}
        assert len(first) == 2 and os.getpid() not in first
        squares = dict(pool.run_tasks([("square", i) for i in range(5)]))
        assert squares == {i: expected_square(i) for i in range(5)}
        # A batch smaller than the pool keeps the idle worker for later.
        assert {pid for _, pid in pool.run_tasks([("pid", 0)])} <= first
        crashed = pool.run_tasks([("crash", (i, str(tmp_path))) for i in range(3)])
        assert dict(crashed) == {0: 0, 1: 10, 2: 20}
        assert sorted(r.task_index for r in crashed.retries) == [0, 2]
        after_crashes = {pid for _, pid in pool.run_tasks([("slow pid", i) for i in range(4)])}
        assert len(after_crashes) == 2 and after_crashes != first  # crashed workers were replaced
    assert not any(process_alive(pid) for pid in first | after_crashes)  # closing the pool stopped them


def test_a_worker_that_died_between_batches_is_replaced_before_the_next() -> None:
    import signal

    with WorkerPool(init_offset, named_task, ExecutorConfig(workers=1)) as pool:
        (first,) = {pid for _, pid in pool.run_tasks([("pid", 0)])}
        os.kill(first, signal.SIGKILL)  # e.g. the OOM killer, while the worker waits for work
        run = pool.run_tasks([("pid", 1), ("square", 2)])
        results = dict(run)
        assert results[0] != first and results[1] == expected_square(2)
        # Its first task went either nowhere (the send failed) or into a dead worker's pipe (the
        # kernel took it before the kill landed): then it is re-run once, as after any crash.
        assert all(r.task_index == 0 and "-9" in r.reason for r in run.retries) and len(run.retries) <= 1


def test_a_failed_batch_stops_the_pool_and_the_next_batch_starts_new_workers() -> None:
    with WorkerPool(init_offset, named_task, ExecutorConfig(workers=2)) as pool:
        first = {pid for _, pid in pool.run_tasks([("pid", i) for i in range(4)])}
        with pytest.raises(TaskError, match="bad task 3"):
            list(pool.run_tasks([("pid", 0), ("raise", 3), ("pid", 1)]))
        assert not any(process_alive(pid) for pid in first)
        again = {pid for _, pid in pool.run_tasks([("pid", i) for i in range(4)])}
        assert again and not again & first


def test_workers_take_the_owners_current_output_environment_and_directory(tmp_path, monkeypatch) -> None:
    # The fork server starts with the first worker of this process (maybe in an earlier test);
    # what changes in the owner after that must still reach workers started later, as with spawn.
    list(run_tasks(init_offset, pid_task, [0], ExecutorConfig()))
    monkeypatch.setenv("FUSIONDRIVE_TEST_MARK", "set after the server started")
    monkeypatch.chdir(tmp_path)
    sink = tmp_path / "stdout.txt"
    saved = os.dup(1)
    try:
        with sink.open("w") as handle:
            os.dup2(handle.fileno(), 1)
            results = dict(run_tasks(init_offset, surroundings_task, ["hello"], ExecutorConfig()))
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    assert results == {0: ("set after the server started", str(tmp_path))}
    assert "printed by a worker: hello" in sink.read_text()


@pytest.mark.parametrize("workers", [1, 2])
def test_crashed_task_is_retried_with_same_inputs(tmp_path: Path, workers: int) -> None:
    tasks = [(value, str(tmp_path)) for value in range(5)]
    run = run_tasks(init_offset, crash_once_task, tasks, ExecutorConfig(workers=workers, max_retries=2))
    results = dict(run)
    assert results == {i: i * 10 for i in range(5)}
    retried = sorted(record.task_index for record in run.retries)
    assert retried == [0, 2, 4]  # the even tasks crashed once each
    assert all(record.attempt == 1 and "13" in record.reason for record in run.retries)


def test_retries_are_bounded() -> None:
    with pytest.raises(WorkerCrashError, match="max_retries=1"):
        list(run_tasks(init_offset, always_crash_task, [0], ExecutorConfig(max_retries=1)))


def test_task_exception_is_reraised_with_traceback() -> None:
    with pytest.raises(TaskError, match="bad task 3"):
        list(run_tasks(init_offset, raising_task, [3], ExecutorConfig()))


def test_bad_config_is_user_error() -> None:
    with pytest.raises(UserError, match="unknown backend"):
        run_tasks(init_offset, square_task, [1], ExecutorConfig(backend="spark"))
    with pytest.raises(UserError, match="workers"):
        run_tasks(init_offset, square_task, [1], ExecutorConfig(workers=0))


def test_missing_ray_gives_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_ray(name: str, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(UserError, match=r"pip install 'fusiondrive\[ray\]'"):
        run_tasks(init_offset, square_task, [1], ExecutorConfig(backend="ray"))


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    repo_root = str(Path(__file__).resolve().parents[1])
    # Ray workers do not inherit the test's sys.path; they must import this module by name.
    pythonpath = os.pathsep.join(p for p in [repo_root, os.environ.get("PYTHONPATH", "")] if p)
    ray.init(
        num_cpus=2,
        num_gpus=1,  # a declared resource (no device needed): tests GPU requests are scheduled
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": pythonpath}},
    )
    yield ray
    ray.shutdown()


@pytest.mark.ray
def test_ray_matches_local(local_ray, tmp_path: Path) -> None:
    tasks = list(range(6))
    local = dict(run_tasks(init_offset, square_task, tasks, ExecutorConfig(workers=2)))
    on_ray = dict(run_tasks(init_offset, square_task, tasks, ExecutorConfig(backend="ray", workers=2)))
    assert on_ray == local


@pytest.mark.ray
def test_ray_retries_dead_actor(local_ray, tmp_path: Path) -> None:
    tasks = [(value, str(tmp_path)) for value in range(3)]
    run = run_tasks(init_offset, crash_once_task, tasks, ExecutorConfig(backend="ray", workers=2))
    assert dict(run) == {0: 0, 1: 10, 2: 20}
    assert sorted(record.task_index for record in run.retries) == [0, 2]


def gpu_ids_task(state, task):
    import ray

    return list(ray.get_gpu_ids())


@pytest.mark.ray
def test_ray_actors_get_the_gpus_they_ask_for(local_ray) -> None:
    from fusiondrive.executor import ray_cluster_gpus

    assert ray_cluster_gpus(None) == 1.0
    with_gpu = dict(
        run_tasks(init_offset, gpu_ids_task, [0], ExecutorConfig(backend="ray", gpus_per_worker=1))
    )
    assert len(with_gpu[0]) == 1  # the actor holds the cluster's one GPU
    without = dict(run_tasks(init_offset, gpu_ids_task, [0], ExecutorConfig(backend="ray")))
    assert without[0] == []


def test_gpus_per_worker_needs_the_ray_backend() -> None:
    with pytest.raises(UserError, match="scheduled by the Ray backend only"):
        ExecutorConfig(gpus_per_worker=1).validate()
