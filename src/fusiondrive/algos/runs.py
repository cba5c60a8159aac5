"""Run directories: ``run.json``, checkpoints, and loading a trained algorithm or its policy.

Layout (docs/training.md)::

    RUN/run.json               algo, config, seed, data spec, dataset fingerprint, env_config, scenario_seeds
    RUN/checkpoints/last.pt    latest checkpoint (resume point), written atomically
    RUN/checkpoints/final.pt   the weights at the last step (what evaluation loads)
    RUN/metrics.jsonl          one JSON object per logged step
    RUN/tb/                    TensorBoard events
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from fusiondrive.algos.base import Algorithm, DataSpec
from fusiondrive.algos.presets import config_from_dict
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.errors import UserError
from fusiondrive.policy import Policy

RUN_SCHEMA_VERSION = 1
CHECKPOINT_SCHEMA_VERSION = 1
RUN_FILE = "run.json"
CHECKPOINT_DIR = "checkpoints"
LAST_CHECKPOINT = "last.pt"
FINAL_CHECKPOINT = "final.pt"
METRICS_FILE = "metrics.jsonl"
TB_DIR = "tb"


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


def write_json_atomic(path: Path, data: Any) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=2, sort_keys=True)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """``torch.save`` to a temp file in the same directory, fsync, then rename over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save({"schema_version": CHECKPOINT_SCHEMA_VERSION, **payload}, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    if not path.is_file():
        raise UserError(
            f"no checkpoint at {path}; train first (fusiondrive train ... --out {path.parent.parent})"
        )
    try:
        payload = torch.load(path, map_location=device, weights_only=False)
    except Exception as err:  # a truncated or foreign file
        raise UserError(
            f"cannot read checkpoint {path}: {err}; it is damaged or not a fusiondrive checkpoint"
        ) from err
    version = payload.get("schema_version") if isinstance(payload, dict) else None
    if version != CHECKPOINT_SCHEMA_VERSION:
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
    data = json.loads(path.read_text())
    if data.get("schema_version") != RUN_SCHEMA_VERSION:
        raise UserError(
            f"{path} has schema version {data.get('schema_version')!r}, expected {RUN_SCHEMA_VERSION}; "
            "retrain the run with this fusiondrive version"
        )
    return RunInfo(
        run_dir=run_dir,
        algo=data["algo"],
        config=data["config"],
        seed=int(data["seed"]),
        preset=data["preset"],
        data_spec=DataSpec.from_dict(data["data_spec"]),
        dataset_fingerprint=data["dataset"]["fingerprint"],
        dataset_path=data["dataset"]["path"],
        env_config=data["dataset"]["env_config"],
        scenario_seeds={int(s) for s in data["dataset"]["scenario_seeds"]},
        validation_episodes=list(data.get("validation_episodes", [])),
    )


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
    run_dir: str | Path, device: str | torch.device = "cpu", checkpoint: str = "final"
) -> tuple[Policy, RunInfo]:
    """``(policy, run info)`` of a trained run; the evaluator calls this in each worker."""
    algo, info = _load(run_dir, device, checkpoint)
    return algo.policy(), info


def _load(run_dir: str | Path, device: str | torch.device, checkpoint: str) -> tuple[Algorithm, RunInfo]:
    if checkpoint not in ("final", "last"):
        raise UserError(f"checkpoint must be 'final' or 'last', got {checkpoint!r}")
    info = read_run_info(run_dir)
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
