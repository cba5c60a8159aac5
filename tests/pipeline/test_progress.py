"""A job's progress file: throttled, with a rate and an ETA; `study status` shows it while the job runs."""

from __future__ import annotations

import fcntl
import json

import pytest

from fusiondrive.pipeline import make_plan, parse_spec, study_status
from fusiondrive.pipeline.jobs import lock_path
from fusiondrive.pipeline.progress import (
    ProgressFile,
    RunningTotal,
    describe_progress,
    progress_path,
    read_progress,
)
from tests.pipeline.helpers import spec_with


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_progress_is_throttled_and_its_rate_counts_only_what_was_done_here(tmp_path):
    clock = FakeClock()
    path = progress_path(tmp_path, "train.x-seed0")
    progress = ProgressFile(path, "updates", interval_s=2.0, clock=clock)
    progress(600, 1000)  # a resumed run reports its checkpoint first
    first = json.loads(path.read_text())
    assert (first["done"], first["total"], first["unit"], first["eta_s"]) == (600, 1000, "updates", None)
    assert describe_progress(first) == "600/1000 updates, ETA not yet known"
    clock.now = 1.0
    progress(610, 1000)
    assert json.loads(path.read_text()) == first  # within the interval: not rewritten
    clock.now = 4.0
    progress(640, 1000)
    later = read_progress(tmp_path, "train.x-seed0")
    assert later["per_s"] == pytest.approx(10.0)  # 40 updates in 4 s, not 640
    assert later["eta_s"] == pytest.approx(36.0)
    assert describe_progress(later) == "640/1000 updates, ETA 36 s"
    clock.now = 4.5
    progress(1000, 1000)  # the last report is written whatever the interval
    assert read_progress(tmp_path, "train.x-seed0")["done"] == 1000
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # atomic: no temporary left


def test_a_calibrations_sweep_points_add_up_to_one_total():
    seen = []
    total = RunningTotal(lambda done, of: seen.append((done, of)), planned=4)
    for _ in range(2):  # two sweep points of two episodes each
        for done in (1, 2):
            total(done, 2)
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]
    total(1, 2)  # more than planned (an ensemble's member screening): the total grows
    assert seen[-1] == (5, 6)


def test_status_shows_each_running_jobs_progress_and_eta(tmp_path):
    out = tmp_path / "study"
    spec = parse_spec(spec_with(seeds=[0]))
    jobs = make_plan(spec, out)
    (out / "jobs").mkdir(parents=True)
    study = {"spec": spec.to_dict(), "jobs": [j.to_dict() for j in jobs]}
    (out / "study.json").write_text(json.dumps(study, default=str))
    clock = FakeClock()
    progress = ProgressFile(progress_path(out, "train.bc-safe-seed0"), "updates", clock=clock)
    progress(0, 100)
    clock.now = 10.0
    progress(40, 100)
    held = []
    for job_id in ("train.bc-safe-seed0", "evaluate.expert-normal.policy-mismatch"):
        handle = lock_path(out, job_id).open("a")
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as run_job holds it while the job runs
        held.append(handle)
    try:
        lines = {line.split()[0]: line for line in study_status(out).splitlines()[2:-1]}
    finally:
        for handle in held:
            handle.close()
    assert " running " in lines["train.bc-safe-seed0"]
    assert lines["train.bc-safe-seed0"].endswith("40/100 updates, ETA 15 s")
    assert lines["evaluate.expert-normal.policy-mismatch"].endswith("no progress reported yet")
    assert "updates" not in lines["collect.main"]  # not running: no progress shown
