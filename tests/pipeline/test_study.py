"""Studies end to end on a tiny dataset: SIGKILL resume, invalidation, failures, a Ray cluster.

Every study here trains two small baselines for a few steps and evaluates them and the IDM
expert on two episodes of the smoke dataset (horizon 30), so each takes well under a minute.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import pytest
import yaml

from fusiondrive.eval.registry import RESULTS_JSONL, comparable, read_jsonl
from fusiondrive.pipeline import JOBS_DIR, run_study, study_status
from tests.shared import built_once

pytestmark = pytest.mark.metadrive


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from fusiondrive.data.collect import build_spec, collect
    from fusiondrive.executor import ExecutorConfig

    def build(out: Path) -> None:
        collect(build_spec("smoke", episodes=2), out, executor=ExecutorConfig(workers=1), progress=False)

    return built_once(tmp_path_factory, "study-data", build)


@pytest.fixture(scope="module")
def finished_study(tmp_path_factory, dataset):
    """The default spec's study run to its end once: what several tests compare against (read only)."""

    def build(out: Path) -> None:
        spec = write_spec(out.with_name("finished-spec.yaml"), dataset)
        result = run_study(spec, out, workers=1)
        assert result.exit_code == 0 and result.rows == 3

    return built_once(tmp_path_factory, "finished-study", build)


# Only the shared finished study writes a report (and a test checks it); the other studies here
# assert on their registry and job states, so they skip the report's figures (seconds each).
def write_spec(path: Path, dataset: Path, **changes) -> Path:
    spec = {
        "name": "tiny",
        "dataset": {"path": str(dataset)},
        "methods": ["bc-safe", "gsa", "expert:normal"],
        "seeds": [0],
        "train": {"preset": "quick", "steps": 6, "overrides": {"batch_size": 8}},
        "evaluate": {"settings": ["policy-mismatch"], "episodes": 2},
        "curves": {"methods": ["bc-safe"], "checkpoints": 2, "episodes": 1},
        "workers": 1,
    }
    spec.update(changes)
    path.write_text(yaml.safe_dump(spec))
    return path


def states(out: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / JOBS_DIR).glob("*.json"))}


# Differ between two runs of one study: the file paths name the study directory, torch.save's
# bytes (checkpoint_fingerprint is the file's sha256; weights_fingerprint, compared, is the
# content's), and the git commit when someone commits in between. Wall times are dropped too.
UNSTABLE = ("eval_file", "checkpoint_fingerprint", "git_commit")


def results(out: Path) -> list[dict]:
    rows = comparable(read_jsonl(out / RESULTS_JSONL))
    return [{k: v for k, v in row.items() if k not in UNSTABLE} for row in rows]


def test_a_study_killed_with_sigkill_resumes_to_the_same_registry(tmp_path, dataset, finished_study):
    spec = write_spec(tmp_path / "spec.yaml", dataset)
    assert (finished_study / "results.csv").is_file()
    assert (finished_study / "report" / "table1.md").is_file()

    killed = tmp_path / "killed"
    command = [sys.executable, "-m", "fusiondrive.cli", "study", "run", str(spec), "--out", str(killed)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first_train = killed / JOBS_DIR / "train.bc-safe-seed0.json"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and process.poll() is None:
        with contextlib.suppress(OSError, json.JSONDecodeError):
            if json.loads(first_train.read_text())["status"] == "done":
                break
        time.sleep(0.2)
    assert process.poll() is None, "the study ended before it could be killed"
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (killed / RESULTS_JSONL).exists()  # killed midway: some jobs had not run
    unfinished = [s for s in states(killed).values() if s["status"] != "done"]
    finished = {k for k, s in states(killed).items() if s["status"] == "done"}

    resumed = run_study(spec, killed, workers=1, report=False)
    assert resumed.exit_code == 0
    assert results(killed) == results(finished_study)
    assert all(r["weights_fingerprint"].startswith("weights:") for r in results(killed) if r["steps"])
    after = states(killed)
    # Nothing that had finished ran again (same start time, first attempt).
    for job_id in finished:
        assert after[job_id]["attempt"] == 1, job_id
    assert len(after) == 8 and (unfinished or len(finished) < 8)

    # Rerunning a finished study redoes nothing.
    before = states(killed)
    again = run_study(spec, killed, workers=1, report=False)
    assert again.exit_code == 0 and states(killed) == before
    assert "8 done" in study_status(killed)


def test_the_constraint_traces_live_in_the_registry_not_in_the_ignored_runs(tmp_path, dataset):
    """A fresh clone has the committed registry but no run directories: its report must keep
    the constraint section the study's own report had."""
    import shutil

    from fusiondrive.eval.registry import CONSTRAINTS_JSONL, build_study_report

    out = tmp_path / "study"
    spec = write_spec(
        tmp_path / "spec.yaml", dataset, methods=["bcq-lag", "bc-safe"], curves={"checkpoints": 0}
    )
    assert run_study(spec, out, workers=1, report=False).exit_code == 0
    traces = read_jsonl(out / CONSTRAINTS_JSONL)
    assert traces and {t["method"] for t in traces} == {"bcq-lag"}
    assert traces[-1]["step"] == 6 and {"q_cost", "cost_threshold", "lagrangian"} <= set(traces[-1])
    shutil.rmtree(out / "runs")
    index = build_study_report(out, tmp_path / "fresh-report")
    assert "| BCQ-Lag | 0 | 6 |" in index.read_text()
    assert (tmp_path / "fresh-report" / "constraint_curves.png").is_file()


def test_a_changed_config_reruns_only_the_jobs_that_depend_on_it(tmp_path, dataset):
    out = tmp_path / "study"
    first = write_spec(tmp_path / "a.yaml", dataset, curves={"checkpoints": 0})
    run_study(first, out, workers=1, report=False)
    before = states(out)
    rows_before = {r["method"]: r for r in read_jsonl(out / RESULTS_JSONL)}

    train = {"preset": "quick", "steps": 6, "overrides": {"batch_size": 8}, "methods": {"gsa": {"steps": 8}}}
    spec = write_spec(tmp_path / "b.yaml", dataset, curves={"checkpoints": 0}, train=train)
    assert run_study(spec, out, workers=1, report=False).exit_code == 0
    after = states(out)
    rerun = {job_id for job_id in after if after[job_id] != before[job_id]}
    assert rerun == {"train.gsa-seed0", "evaluate.gsa-seed0.policy-mismatch"}
    rows_after = {r["method"]: r for r in read_jsonl(out / RESULTS_JSONL)}
    assert rows_after["gsa"]["config_hash"] != rows_before["gsa"]["config_hash"]
    assert rows_after["gsa"]["steps"] == 8
    assert comparable([rows_after["bc-safe"]]) == comparable([rows_before["bc-safe"]])


def test_a_fresh_clone_reruns_one_changed_method_and_keeps_the_others_rows(tmp_path, dataset, finished_study):
    """What a clone has of a committed study is its registry; ``methods`` re-runs one method
    (here gsa: more steps, and learning curves it did not have) without redoing the rest, whose
    rows stay as they were."""
    import shutil

    from fusiondrive.errors import UserError
    from fusiondrive.eval.registry import CURVES_JSONL, STUDY_FILE

    clone = tmp_path / "clone"
    clone.mkdir()
    for name in (RESULTS_JSONL, "results.csv", CURVES_JSONL, STUDY_FILE):
        shutil.copy(finished_study / name, clone / name)
    before = {r["method"]: r for r in read_jsonl(clone / RESULTS_JSONL)}
    curves_before = read_jsonl(clone / CURVES_JSONL)
    assert {(c["method"], c["step"]) for c in curves_before} == {("bc-safe", 3), ("bc-safe", 6)}

    train = {"preset": "quick", "steps": 6, "overrides": {"batch_size": 8}, "methods": {"gsa": {"steps": 8}}}
    curves = {"methods": ["bc-safe", "gsa"], "checkpoints": 2, "episodes": 1}
    spec_b = write_spec(tmp_path / "b.yaml", dataset, curves=curves, train=train)
    with pytest.raises(UserError, match="--methods: bcq is not a method of study tiny"):
        run_study(spec_b, clone, workers=1, methods=["bcq"], report=False)
    result = run_study(spec_b, clone, workers=1, methods=["gsa"], report=False)
    assert result.exit_code == 0
    ran = set(states(clone))
    gsa_curves = {"curve.gsa-seed0.step4", "curve.gsa-seed0.step8"}
    gsa_jobs = {"train.gsa-seed0", "evaluate.gsa-seed0.policy-mismatch", *gsa_curves}
    assert ran == {"dataset.main", *gsa_jobs}
    after = read_jsonl(clone / RESULTS_JSONL)
    whole = read_jsonl(finished_study / RESULTS_JSONL)
    assert [r["method"] for r in after] == [r["method"] for r in whole]  # the plan's order
    after = {r["method"]: r for r in after}
    assert after["gsa"]["steps"] == 8 and after["gsa"]["config_hash"] != before["gsa"]["config_hash"]
    for method in ("bc-safe", "expert:normal"):
        assert after[method] == before[method]  # kept as they were, timings and paths included
    curves = read_jsonl(clone / CURVES_JSONL)
    assert {(c["method"], c["step"]) for c in curves} == {
        ("bc-safe", 3),
        ("bc-safe", 6),
        ("gsa", 4),
        ("gsa", 8),
    }
    assert [c for c in curves if c["method"] == "bc-safe"] == curves_before  # kept as they were
    assert "--methods gsa" in json.loads((clone / STUDY_FILE).read_text())["commands"][-1]


def test_a_calibrated_method_is_evaluated_at_the_budget_its_validation_seeds_chose(tmp_path, dataset):
    from fusiondrive.eval.calibrate import RULE

    out = tmp_path / "study"
    tiny = {"batch_size": 8, "embed_dim": 16, "feature_dim": 16, "latent_dim": 16, "n_layers": 1}
    spec = write_spec(
        tmp_path / "spec.yaml",
        dataset,
        methods=["fusion", "bc-safe"],
        train={"preset": "quick", "steps": 4, "overrides": tiny},
        curves={"checkpoints": 0},
        calibrate={"methods": ["fusion"], "budgets": [0, 2], "episodes": 1, "start_seed": 2_100_000},
    )
    assert run_study(spec, out, workers=1, report=False).exit_code == 0
    calibration = json.loads((out / "runs" / "fusion-seed0" / "calibration.json").read_text())
    assert calibration["rule"] == RULE and calibration["seeds"] == [2_100_000, 2_100_000]
    assert calibration["cost_budget"] in (0.0, 2.0)
    rows = {r["method"]: r for r in read_jsonl(out / RESULTS_JSONL)}
    assert rows["fusion"]["calibrated_cost_budget"] == calibration["cost_budget"]
    assert rows["fusion"]["train_job"] == "train.fusion-seed0"  # provenance follows to the weights
    assert rows["bc-safe"]["calibrated_cost_budget"] is None
    evaluation = json.loads(Path(rows["fusion"]["eval_file"]).read_text())
    assert evaluation["config"]["calibration"]["cost_budget"] == calibration["cost_budget"]
    # Finished: a rerun redoes nothing, calibration included.
    before = states(out)
    assert run_study(spec, out, workers=1, report=False).exit_code == 0
    assert states(out) == before


def test_a_failing_job_does_not_stop_the_others(tmp_path, dataset):
    out = tmp_path / "study"
    (out / "runs").mkdir(parents=True)
    (out / "runs" / "gsa-seed0").write_text("a file where the run directory goes")  # training fails
    spec = write_spec(tmp_path / "spec.yaml", dataset, curves={"checkpoints": 0})
    result = run_study(spec, out, workers=2, report=False)
    assert result.exit_code == 1
    assert result.failed == ["train.gsa-seed0"]
    assert result.blocked == ["evaluate.gsa-seed0.policy-mismatch"]
    assert {r["method"] for r in read_jsonl(out / RESULTS_JSONL)} == {"bc-safe", "expert:normal"}
    # Every stage ran on the same two job workers (one pool for the study, not one per stage).
    assert len({s["pid"] for s in states(out).values()}) <= 2 < len(states(out))
    status = study_status(out)
    failed_line = next(line for line in status.splitlines() if line.startswith("train.gsa-seed0"))
    assert " failed " in failed_line and "NotADirectoryError" in failed_line
    assert "blocked" in next(line for line in status.splitlines() if line.startswith("evaluate.gsa"))

    (out / "runs" / "gsa-seed0").unlink()  # fix the cause; the rerun runs only what is missing
    done = states(out)["train.bc-safe-seed0"]
    fixed = run_study(spec, out, workers=2, report=False)
    assert fixed.exit_code == 0 and fixed.rows == 3
    assert states(out)["train.bc-safe-seed0"] == done


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_ray_head(ray_bin: Path, temp_dir: str) -> tuple[subprocess.Popen, int]:
    """A local Ray head (``--block``) accepting connections: ``(process, port)``. Once in a full
    suite on this 2-core box ``ray start --head`` exited with status 1 and started alone at once,
    so a head that exits is started again once, on a new port, with the first one's log shown.
    From Ray 2.61 on a head starts only with an authentication token: the suite's
    (``tests/conftest.py``), which this process, the head and its workers all read."""
    failures = []
    for _attempt in range(2):
        port = _free_port()
        log = Path(temp_dir) / f"head-{port}.log"
        with log.open("w") as sink:
            head = subprocess.Popen(
                [str(ray_bin), "start", "--head", "--port", str(port), "--node-ip-address", "127.0.0.1",
                 "--num-cpus", "2", "--object-store-memory", "100000000", "--include-dashboard", "false",
                 "--temp-dir", temp_dir, "--block"],
                stdout=sink,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and head.poll() is None:
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
                return head, port
            time.sleep(0.5)
        if head.poll() is None:  # not listening after two minutes: stop its whole session
            with contextlib.suppress(ProcessLookupError):
                os.killpg(head.pid, signal.SIGTERM)
            head.wait(timeout=30)
        tail = log.read_text()[-1500:]
        failures.append(f"ray start --head (port {port}) exited with {head.poll()}:\n{tail}")
        warnings.warn(failures[-1], stacklevel=1)
    pytest.fail("\n\n".join(failures))


@pytest.mark.ray
def test_the_ray_backend_on_a_local_cluster(tmp_path, dataset, request):
    pytest.importorskip("ray")
    ray_bin = Path(sys.executable).with_name("ray")
    if not ray_bin.exists():
        pytest.skip("the ray command is not installed next to this Python")
    temp_dir = tempfile.mkdtemp(prefix="/tmp/rt")  # short: Ray's socket paths have a length limit
    head, port = _start_ray_head(ray_bin, temp_dir)
    try:
        time.sleep(3)  # the GCS accepts connections before the raylet has registered
        spec = write_spec(tmp_path / "spec.yaml", dataset)
        address = f"127.0.0.1:{port}"
        on_ray = run_study(spec, tmp_path / "ray", workers=2, backend="ray", address=address, report=False)
        assert on_ray.exit_code == 0 and on_ray.rows == 3
        # The local backend's rows, asked for only now: the other worker builds them meanwhile.
        finished_study = request.getfixturevalue("finished_study")
        assert results(tmp_path / "ray") == results(finished_study)
    finally:
        # run_study leaves this process connected to the cluster (the GPU count it reads keeps the
        # connection for the tasks); drop it, so later Ray tests in this process start their own.
        import ray

        ray.shutdown()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(head.pid, signal.SIGTERM)
        try:
            # The head's GCS server ignores SIGTERM for about 30 s here (measured: every other head
            # process was gone at once); this test cluster's session files are deleted below, so
            # nothing is left to drain: kill what is left after a short grace.
            head.wait(timeout=3)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(head.pid, signal.SIGKILL)
            head.wait(timeout=10)
        shutil.rmtree(temp_dir, ignore_errors=True)  # the head's session files and logs


def test_the_recorded_command_is_relative_to_the_repository_holding_the_study(tmp_path):
    from fusiondrive.pipeline import parse_spec
    from fusiondrive.pipeline.study import study_command
    from tests.pipeline.helpers import spec_with

    repo = tmp_path / "checkout"
    (repo / ".git").mkdir(parents=True)
    spec = parse_spec(spec_with(), str(repo / "specs" / "mine.yaml"))
    command = study_command(spec, repo / "studies" / "mine", 2, "local", None, ["bc-safe"])
    assert command == "fusiondrive study run specs/mine.yaml --out studies/mine --workers 2 --methods bc-safe"
    outside = study_command(spec, tmp_path / "study", 1, "local", None, None)
    assert outside.endswith(f"--out {tmp_path / 'study'} --workers 1")  # no repository: as given


def test_an_ensemble_of_a_methods_seeds_gets_its_own_row_and_table_entry(tmp_path, dataset):
    spec = write_spec(
        tmp_path / "spec.yaml",
        dataset,
        methods=["bc-safe"],
        seeds=[0, 1],
        curves={"methods": []},
        ensembles={"methods": ["bc-safe"], "action": "cautious"},
    )
    result = run_study(spec, tmp_path / "study", workers=1, report=False)
    assert result.exit_code == 0 and result.rows == 3  # two seeds, and their ensemble
    rows = {(r["method"], r["training_seed"]): r for r in read_jsonl(tmp_path / "study" / RESULTS_JSONL)}
    ensemble = rows[("bc-safe-ensemble", None)]
    assert ensemble["algorithm"] == "bc-safe" and ensemble["ensemble_action"] == "cautious"
    members = [(m["training_seed"], m["checkpoint_fingerprint"]) for m in ensemble["member_runs"]]
    assert [seed for seed, _ in members] == [0, 1] and all(f.startswith("sha256:") for _, f in members)
    assert ensemble["train_job"] == "train.bc-safe-seed0,train.bc-safe-seed1"
    assert ensemble["episodes"] == rows[("bc-safe", 0)]["episodes"] == 2  # the same test seeds


def test_every_row_records_the_size_of_its_dataset(finished_study):
    """The registry's ``dataset_episodes``, what ``report --size-curve`` plots against."""
    rows = read_jsonl(finished_study / RESULTS_JSONL)
    assert rows and {r["dataset_episodes"] for r in rows} == {2}
