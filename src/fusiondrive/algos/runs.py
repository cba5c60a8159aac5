"""Run directories: ``run.json``, checkpoints, and loading a trained algorithm or its policy.

The layout's names (``RUN_FILE``, ``CHECKPOINT_DIR``, ``LAST_CHECKPOINT``, ``FINAL_CHECKPOINT``,
``METRICS_FILE``, ``TB_DIR``; docs/training.md) live in ``fusiondrive.spec`` so that evaluation
and the report can read them without importing torch; this module reads and writes them.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from fusiondrive import fsio
from fusiondrive.algos.base import Algorithm
from fusiondrive.algos.presets import config_from_dict
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.errors import UserError
from fusiondrive.policy import Policy
from fusiondrive.spec import (
    CALIBRATION_FILE,
    CHECKPOINT_DIR,
    FINAL_CHECKPOINT,
    LAST_CHECKPOINT,
    RUN_FILE,
    DataSpec,
)

log = logging.getLogger(__name__)

RUN_SCHEMA_VERSION = 1
CHECKPOINT_SCHEMA_VERSION = 2  # 2: the file carries a sha256 trailer that loading verifies
LEGACY_CHECKPOINT_VERSION = 1  # written before checksums: still read, with a warning


@dataclass
class RunInfo:
    """What ``run.json`` says about a run; the evaluator reads contexts and seeds from it."""

    run_dir: Path
    algo: str
    config: dict[str, Any]
    seed: int
    preset: str
    data_spec: DataSpec
    dataset_fingerprint: str
    dataset_path: str
    env_config: dict[str, Any]
    scenario_seeds: set[int] = field(default_factory=set)
    validation_episodes: list[int] = field(default_factory=list)
    step: int = 0  # step of the checkpoint that was loaded (0 if none)


def resolve_device(device: str | torch.device) -> torch.device:
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"device {device!r} asked for but CUDA is not available; use --device cpu or auto")
    if str(device) not in ("cpu",) and not str(device).startswith("cuda"):
        raise UserError(f"unknown device {device!r}; use auto, cpu or cuda")
    return torch.device(device)


# A checkpoint file is torch.save's bytes followed by this trailer: magic + sha256 of those bytes.
# torch.load ignores trailing bytes, so plain torch.load still reads a checkpoint.
CHECKSUM_MAGIC = b"FDCKSHA256:"
CHECKSUM_TRAILER_BYTES = len(CHECKSUM_MAGIC) + 32


def write_json_atomic(path: Path, data: Any) -> None:
    fsio.write_json_atomic(path, data)


def non_finite_tensors(state: Any, prefix: str = "") -> list[str]:
    """Names of floating-point tensors in a (nested) state dict holding NaN or inf."""
    bad: list[str] = []
    if isinstance(state, torch.Tensor):
        if state.is_floating_point() and not bool(torch.isfinite(state).all()):
            bad.append(prefix or "<tensor>")
    elif isinstance(state, dict):
        for key, value in state.items():
            bad += non_finite_tensors(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(state, (list, tuple)):
        for i, value in enumerate(state):
            bad += non_finite_tensors(value, f"{prefix}[{i}]")
    return bad


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Atomically write ``payload`` with a checksum; refuses model state holding NaN/inf.

    A checkpoint on disk is therefore always a good one: finite and verifiable on load.
    """
    bad = non_finite_tensors(payload.get("algo_state", {}))
    if bad:
        shown = ", ".join(bad[:3]) + (" ..." if len(bad) > 3 else "")
        raise NonFiniteStateError(
            f"the model state at step {payload.get('step')} holds NaN or inf ({shown}); it was not saved, "
            f"so {path} still holds the last good state (lower the lr or check the data)"
        )
    buffer = io.BytesIO()
    torch.save({"schema_version": CHECKPOINT_SCHEMA_VERSION, **payload}, buffer)
    body = buffer.getvalue()
    fsio.write_bytes_atomic(path, body + CHECKSUM_MAGIC + hashlib.sha256(body).digest())


class NonFiniteStateError(UserError):
    """Training produced non-finite weights; no checkpoint of them is written."""


def _verified_body(path: Path) -> tuple[bytes, bool]:
    """The torch.save bytes of a checkpoint, and whether a checksum verified them."""
    data = path.read_bytes()
    trailer = data[-CHECKSUM_TRAILER_BYTES:]
    if len(data) <= CHECKSUM_TRAILER_BYTES or not trailer.startswith(CHECKSUM_MAGIC):
        return data, False
    body = data[:-CHECKSUM_TRAILER_BYTES]
    if hashlib.sha256(body).digest() != trailer[len(CHECKSUM_MAGIC) :]:
        raise UserError(
            f"checkpoint {path} is damaged (its checksum does not match its contents); "
            f"resume from {LAST_CHECKPOINT} with --resume or retrain the run"
        )
    return body, True


def load_checkpoint(path: Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    if not path.is_file():
        raise UserError(
            f"no checkpoint at {path}; train first (fusiondrive train ... --out {path.parent.parent})"
        )
    body, verified = _verified_body(path)
    try:
        payload = torch.load(io.BytesIO(body), map_location=device, weights_only=False)
    except Exception as err:  # a truncated or foreign file
        raise UserError(
            f"cannot read checkpoint {path}: {err}; it is damaged or not a fusiondrive checkpoint"
        ) from err
    version = payload.get("schema_version") if isinstance(payload, dict) else None
    if version == CHECKPOINT_SCHEMA_VERSION and not verified:
        raise UserError(
            f"checkpoint {path} is damaged (its checksum trailer is missing or corrupt); "
            f"resume from {LAST_CHECKPOINT} with --resume or retrain the run"
        )
    if version == LEGACY_CHECKPOINT_VERSION:
        log.warning("checkpoint %s predates checksums; it is loaded unverified", path)
    elif version != CHECKPOINT_SCHEMA_VERSION:
        raise UserError(
            f"checkpoint {path} has schema version {version!r} but this fusiondrive reads version "
            f"{CHECKPOINT_SCHEMA_VERSION}; retrain the run or use the fusiondrive version that wrote it"
        )
    return payload


def read_run_info(run_dir: str | Path) -> RunInfo:
    run_dir = Path(run_dir)
    path = run_dir / RUN_FILE
    if not path.is_file():
        raise UserError(f"{run_dir} is not a run directory (no {RUN_FILE}); pass the --out of a train run")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise UserError(f"cannot read {path}: {err}; is the run complete?") from err
    if data.get("schema_version") != RUN_SCHEMA_VERSION:
        raise UserError(
            f"{path} has schema version {data.get('schema_version')!r}, expected {RUN_SCHEMA_VERSION}; "
            "retrain the run with this fusiondrive version"
        )
    spec = DataSpec.from_dict(data["data_spec"])
    if spec.speed_limit_kph is None:  # a run written before the spec recorded it: its env config has it
        limit = data["dataset"]["env_config"].get("cost", {}).get("speed_limit_kph")
        spec.speed_limit_kph = None if limit is None else float(limit)
    return RunInfo(
        run_dir=run_dir,
        algo=data["algo"],
        config=data["config"],
        seed=int(data["seed"]),
        preset=data["preset"],
        data_spec=spec,
        dataset_fingerprint=data["dataset"]["fingerprint"],
        dataset_path=data["dataset"]["path"],
        env_config=data["dataset"]["env_config"],
        scenario_seeds={int(s) for s in data["dataset"]["scenario_seeds"]},
        validation_episodes=list(data.get("validation_episodes", [])),
    )


def open_run_dataset(info: RunInfo) -> Any:
    """The dataset a run was trained on, checked against the fingerprint ``run.json`` recorded."""
    from fusiondrive.data import OfflineDataset

    path = Path(info.dataset_path)
    if not (path / "manifest.json").is_file():
        raise UserError(
            f"the dataset of run {info.run_dir} (fingerprint {info.dataset_fingerprint}) was at {path}, "
            "which is moved or missing; put it back there (or symlink it) and re-run"
        )
    dataset = OfflineDataset(path)
    if dataset.fingerprint != info.dataset_fingerprint:
        raise UserError(
            f"{path} now holds dataset {dataset.fingerprint}, but run {info.run_dir} was trained on "
            f"{info.dataset_fingerprint}; the run's dataset was moved or replaced"
        )
    return dataset


def build_algorithm(info: RunInfo, device: str | torch.device) -> Algorithm:
    entry = get_algorithm(info.algo)
    config = config_from_dict(entry.cls.config_cls, info.config)
    return entry.cls(config, info.data_spec, resolve_device(device))


def load_algorithm(
    run_dir: str | Path, device: str | torch.device = "cpu", checkpoint: str = "final"
) -> Algorithm:
    """The trained ``Algorithm`` of a run (``checkpoint``: "final" or "last")."""
    algo, _ = _load(run_dir, device, checkpoint)
    return algo


def load_policy(
    run_dir: str | Path,
    device: str | torch.device = "cpu",
    checkpoint: str = "final",
    members: list[int] | None = None,
    acting: dict[str, Any] | None = None,
) -> tuple[Policy, RunInfo]:
    """``(policy, run info)`` of a trained run; the evaluator calls this in each worker.

    The run's calibration (if any) sets the default C0 and, for an ensemble, the members that act;
    ``members`` overrides the latter. ``acting`` overrides config fields that only change how the
    model acts (the algorithm's ``acting_fields``, e.g. ``{"speed_guard_margin_kph": 2}``)."""
    algo, info = _load(run_dir, device, checkpoint, acting)
    policy = algo.policy()
    calibration = read_calibration(run_dir)
    if calibration is not None:
        policy.set_default_cost_budget(calibration["cost_budget"])
    chosen = members if members is not None else (calibration or {}).get("members")
    if chosen is not None:
        policy.select_members(chosen)
    return policy, info


def read_calibration(run_dir: str | Path) -> dict[str, Any] | None:
    """The budget ``fusiondrive calibrate`` chose for this run on validation seeds, if any."""
    path = Path(run_dir) / CALIBRATION_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        float(data["cost_budget"])
    except (ValueError, KeyError, TypeError) as err:
        raise UserError(
            f"{path} is damaged ({err}); re-run `fusiondrive calibrate {run_dir}` or delete it"
        ) from err
    return data


def _load(
    run_dir: str | Path, device: str | torch.device, checkpoint: str, acting: dict[str, Any] | None = None
) -> tuple[Algorithm, RunInfo]:
    if checkpoint not in ("final", "last"):
        raise UserError(f"checkpoint must be 'final' or 'last', got {checkpoint!r}")
    info = read_run_info(run_dir)
    if acting:
        allowed = get_algorithm(info.algo).cls.acting_fields
        wrong = sorted(set(acting) - set(allowed))
        if wrong:
            raise UserError(
                f"--act {', '.join(wrong)}: not an acting setting of {info.algo} (training fixed it); "
                f"acting settings: {', '.join(allowed) or 'none'}"
            )
        info.config = {**info.config, **acting}
    name = FINAL_CHECKPOINT if checkpoint == "final" else LAST_CHECKPOINT
    path = Path(run_dir) / CHECKPOINT_DIR / name
    if checkpoint == "final" and not path.is_file() and (path.parent / LAST_CHECKPOINT).is_file():
        raise UserError(
            f"run {run_dir} has not finished training (no {name}); finish it with "
            f"`fusiondrive train {info.algo} ... --out {run_dir} --resume`"
        )
    payload = load_checkpoint(path, resolve_device(device))
    algo = build_algorithm(info, device)
    algo.load_state_dict(payload["algo_state"])
    info.step = int(payload["step"])
    return algo, info
