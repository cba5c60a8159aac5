"""How far a running job is: ``DIR/jobs/progress/<id>.json``, written by the job, read by status.

The training loop and the evaluator know nothing of studies; they take a generic
``on_progress(done, total)`` callback. A job passes them a ``ProgressFile``, which rewrites
the job's progress file atomically at most every ``WRITE_INTERVAL_S`` seconds (and at the
end), with the rate measured since its first report and the time left at that rate.
``fusiondrive study status`` shows it beside each running job.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fusiondrive.fsio import WriteFailure, write_json_atomic
from fusiondrive.pipeline.jobs import JOBS_DIR, now
from fusiondrive.pipeline.plan import format_seconds

WRITE_INTERVAL_S = 2.0  # often enough for a person watching, rarely enough to cost nothing
# Beside the state files, not among them: DIR/jobs/*.json are the job states.
PROGRESS_DIR = "progress"

ProgressCallback = Callable[[int, int], None]


def progress_path(out: Path, job_id: str) -> Path:
    return out / JOBS_DIR / PROGRESS_DIR / f"{job_id}.json"


class ProgressFile:
    """An ``on_progress(done, total)`` callback that keeps one job's progress file current.

    The rate counts only what was done since the first report, so a training resumed at step
    600 of 1000 (first report: 600) or an evaluation whose simulator took a while to start
    (first report: after its first episode) is not credited with work it did not do here.
    """

    def __init__(
        self,
        path: Path,
        unit: str,
        interval_s: float = WRITE_INTERVAL_S,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.path, self.unit, self.interval_s, self._clock = path, unit, interval_s, clock
        self._first: tuple[int, float] | None = None  # (done, time) of the first report
        self._written_at: float | None = None

    def __call__(self, done: int, total: int) -> None:
        at = self._clock()
        if self._first is None:
            self._first = (done, at)
        due = self._written_at is None or at - self._written_at >= self.interval_s
        if not due and done < total:
            return
        first_done, first_at = self._first
        rate = (done - first_done) / (at - first_at) if done > first_done and at > first_at else None
        progress = {
            "unit": self.unit,
            "done": int(done),
            "total": int(total),
            "per_s": rate,
            "eta_s": (total - done) / rate if rate else None,
            "updated": now(),
        }
        try:
            write_json_atomic(self.path, progress)
        except WriteFailure:
            return  # only `study status` reads it: a full disk must not fail the job it describes
        self._written_at = at


class RunningTotal:
    """One callback over several evaluations run one after another (a calibration's sweep
    points): each reports its own ``(done, total)``; this adds up the finished ones. The total
    is ``planned`` until more than that has been reported (an ensemble's member screening)."""

    def __init__(self, sink: ProgressCallback, planned: int):
        self._sink, self._planned, self._finished = sink, planned, 0

    def __call__(self, done: int, total: int) -> None:
        self._sink(self._finished + done, max(self._planned, self._finished + total))
        if done >= total:
            self._finished += total


def read_progress(out: Path, job_id: str) -> dict[str, Any] | None:
    try:
        progress = json.loads(progress_path(out, job_id).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return progress if isinstance(progress, dict) and {"unit", "done", "total"} <= set(progress) else None


def describe_progress(progress: dict[str, Any]) -> str:
    """``630/3000 updates, ETA 4 min 10 s`` (no ETA before the rate can be measured)."""
    text = f"{progress['done']}/{progress['total']} {progress['unit']}"
    eta = progress.get("eta_s")
    return text + (f", ETA {format_seconds(eta)}" if eta is not None else ", ETA not yet known")
