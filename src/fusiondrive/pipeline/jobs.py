"""Job state and trust: what a job's inputs are, and whether its recorded result still holds.

Every job has a state file ``DIR/jobs/<id>.json`` (status, inputs and their hash, times, its
output) and a lock ``DIR/jobs/<id>.lock`` held while it runs. A job is trusted as finished
only if its state says ``done``, the hash of its current inputs (dataset fingerprint, config
hash, code version, the fingerprint of the weights it evaluates, its seeds) matches the one
recorded, and its output is on disk; otherwise it runs again.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import fusiondrive
from fusiondrive.errors import UserError
from fusiondrive.pipeline.plan import Job
from fusiondrive.spec import CALIBRATION_FILE, CHECKPOINT_DIR, FINAL_CHECKPOINT

JOBS_DIR = "jobs"


def now() -> str:
    return _dt.datetime.now().isoformat(timespec="seconds")


def state_path(out: Path, job_id: str) -> Path:
    return out / JOBS_DIR / f"{job_id}.json"


def lock_path(out: Path, job_id: str) -> Path:
    return out / JOBS_DIR / f"{job_id}.lock"


def read_state(out: Path, job_id: str) -> dict[str, Any] | None:
    try:
        return json.loads(state_path(out, job_id).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def write_state(out: Path, job_id: str, state: dict[str, Any]) -> None:
    from fusiondrive.eval.evaluate import atomic_write_bytes

    atomic_write_bytes(state_path(out, job_id), (json.dumps(state, indent=1, sort_keys=True) + "\n").encode())


def inputs_hash(inputs: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]


def job_inputs(job: Job, dep_states: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Everything a job's result depends on; its hash decides whether a finished job is still valid."""
    code = fusiondrive.__version__
    p = job.params
    if job.kind == "collect":
        return {"kind": "collect", "collection": p["collection"], "code": code}
    if job.kind == "dataset":
        return {"kind": "dataset", "path": p["path"]}
    dep = dep_states[job.deps[0]]["output"]
    if job.kind == "train":
        return {
            "kind": "train",
            "method": p["method"],
            "seed": p["seed"],
            "config_hash": p["config_hash"],
            "checkpoints": p["checkpoints"],
            "dataset_fingerprint": dep["dataset_fingerprint"],
            "code": code,
        }
    if job.kind == "calibrate":
        keys = ("budgets", "episodes", "start_seed", "setting")
        return {
            "kind": "calibrate",
            "checkpoint": dep["checkpoint_fingerprint"],
            **{k: p[k] for k in keys},
            "code": code,
        }
    if job.kind == "evaluate":
        keys = ("setting", "evaluate_setting", "density_factor", "roads", "episodes", "start_seed", "method")
        if "ensemble_action" in p:  # an ensemble of runs: every member's weights and C0
            members = [dep_states[d]["output"] for d in job.deps]
            return {
                "kind": "evaluate",
                "targets": [m["checkpoint_fingerprint"] for m in members],
                "cost_budgets": [m.get("cost_budget") for m in members],
                "ensemble_action": p["ensemble_action"],
                **{k: p[k] for k in keys},
                "code": code,
            }
        target = dep.get("checkpoint_fingerprint") or dep.get("dataset_fingerprint")
        calibrated = {"cost_budget": dep["cost_budget"]} if "cost_budget" in dep else {}
        return {"kind": "evaluate", "target": target, **{k: p[k] for k in keys}, **calibrated, "code": code}
    if job.kind == "curve":
        fingerprint = dep["snapshots"][str(p["step"])]
        return {
            "kind": "curve",
            "snapshot": fingerprint,
            "episodes": p["episodes"],
            "start_seed": p["start_seed"],
            "code": code,
        }
    raise ValueError(f"unknown job kind {job.kind!r}")


def _output_exists(job: Job, state: dict[str, Any]) -> bool:
    output = state.get("output") or {}
    if job.kind in ("collect", "dataset"):
        return (Path(job.params["path"]) / "manifest.json").is_file()
    if job.kind == "train":
        return (Path(job.params["run_dir"]) / CHECKPOINT_DIR / FINAL_CHECKPOINT).is_file()
    if job.kind == "calibrate":
        return (Path(job.params["run_dir"]) / CALIBRATION_FILE).is_file()
    return Path(output.get("eval_file", job.params["out"])).is_file()


def _lock_is_held(path: Path) -> bool:
    import fcntl

    if not path.exists():
        return False
    with path.open("a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(handle, fcntl.LOCK_UN)
    return False


@dataclass
class JobStatus:
    job: Job
    status: str  # done | running | failed | blocked | to do
    note: str = ""
    state: dict[str, Any] | None = None
    inputs: dict[str, Any] | None = None


def job_statuses(out: Path, jobs: list[Job]) -> dict[str, JobStatus]:
    """The effective status of every job: its state file checked against its current inputs."""
    result: dict[str, JobStatus] = {}
    for job in jobs:
        state = read_state(out, job.id)
        if _lock_is_held(lock_path(out, job.id)):
            result[job.id] = JobStatus(job, "running", "", state)
            continue
        deps = [result[d] for d in job.deps]
        if any(d.status != "done" for d in deps):
            waiting = [d.job.id for d in deps if d.status != "done"]
            bad = [d.job.id for d in deps if d.status in ("failed", "blocked")]
            if bad:
                result[job.id] = JobStatus(job, "blocked", f"needs {bad[0]}", state)
            else:
                note = "interrupted" if state and state.get("status") == "running" else ""
                result[job.id] = JobStatus(job, "to do", note or f"after {waiting[0]}", state)
            continue
        inputs = job_inputs(job, {d.job.id: d.state for d in deps if d.state})
        result[job.id] = _checked_status(job, state, inputs)
    return result


def _checked_status(job: Job, state: dict[str, Any] | None, inputs: dict[str, Any]) -> JobStatus:
    """A job whose dependencies are done: its state file against its current inputs."""
    if state is None:
        return JobStatus(job, "to do", "", None, inputs)
    if state.get("inputs_hash") != inputs_hash(inputs):
        return JobStatus(job, "to do", "inputs changed", state, inputs)
    if state.get("status") == "done" and _output_exists(job, state):
        return JobStatus(job, "done", "", state, inputs)
    if state.get("status") == "failed":
        return JobStatus(job, "failed", state.get("error", ""), state, inputs)
    note = "interrupted" if state.get("status") == "running" else "output missing"
    return JobStatus(job, "to do", note, state, inputs)


def one_line(err: BaseException) -> str:
    if isinstance(err, UserError):
        return str(err)
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}"[:500]


def weights_fingerprint(path: Path) -> str:
    """A hash of a checkpoint's content (step, config, every tensor of the model and optimizers).

    ``torch.save`` bytes differ between two processes saving identical state, so the file's
    sha256 would call a bit-identical retraining "changed"; this hash does not.
    """
    import numpy as np
    import torch

    from fusiondrive.algos.runs import load_checkpoint

    payload = load_checkpoint(path, "cpu")
    digest = hashlib.sha256()

    def feed(value: Any, name: str) -> None:
        if isinstance(value, dict):
            for key in sorted(value, key=str):
                feed(value[key], f"{name}/{key}")
        elif isinstance(value, (list, tuple)):
            for i, item in enumerate(value):
                feed(item, f"{name}[{i}]")
        elif isinstance(value, torch.Tensor):
            tensor = value.detach().cpu().contiguous()
            digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
            digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
        elif isinstance(value, np.ndarray):
            digest.update(
                f"{name}:{value.dtype}:{value.shape}".encode() + np.ascontiguousarray(value).tobytes()
            )
        else:
            digest.update(f"{name}={value!r}".encode())

    feed({k: payload[k] for k in ("step", "config", "algo_state") if k in payload}, "")
    return "weights:" + digest.hexdigest()


def git_commit() -> str | None:
    """The commit of the code that ran (``-dirty`` with uncommitted changes), for provenance."""
    root = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("-dirty" if dirty else "")
