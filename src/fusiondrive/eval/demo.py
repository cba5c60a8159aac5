"""``fusiondrive demo``: the whole quick pipeline on a fresh machine.

collect (quick preset) -> train FUSION (quick preset) -> evaluate in both settings, plus the
IDM expert for reference -> report. Each stage leaves its output under ``OUT`` and is skipped
when rerun if that output is complete, so an interrupted demo continues where it stopped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError

DEMO_ALGORITHM = "fusion"
DEMO_TRAINING_SEED = 0


@dataclass
class DemoConfig:
    """What the demo runs; ``fusiondrive demo`` uses the defaults (tests shrink them)."""

    collect_preset: str = "quick"
    collect_episodes: int | None = None  # None: the preset's
    train_preset: str = "quick"
    train_steps: int | None = None  # None: the preset's
    train_overrides: dict[str, Any] = field(default_factory=dict)
    # Two episodes per road per setting: every road exercised, small enough for 2 cores.
    episodes_per_road: int = 2
    eval_roads: tuple[str, ...] | None = None  # None: the dataset's roads
    expert: str = "expert:normal"


@dataclass
class DemoPaths:
    root: Path

    @property
    def data(self) -> Path:
        return self.root / "data"

    @property
    def run(self) -> Path:
        return self.root / "runs" / f"{DEMO_ALGORITHM}-seed{DEMO_TRAINING_SEED}"

    @property
    def evals(self) -> Path:
        return self.root / "evals"

    @property
    def report(self) -> Path:
        return self.root / "report"


def _stage(name: str) -> float:
    print(f"== {name}", flush=True)
    return time.perf_counter()


def _done(name: str, started: float, note: str = "") -> None:
    print(f"   {name}: {time.perf_counter() - started:.0f} s{note}", flush=True)


def _finished_evaluation(path: Path) -> bool:
    from fusiondrive.eval.evaluate import SCHEMA_VERSION, load_evaluation

    if not path.is_file():
        return False
    try:
        return load_evaluation(path)["schema_version"] == SCHEMA_VERSION
    except UserError:
        return False


def run_demo(out: str | Path = "demo", workers: int = 2, config: DemoConfig | None = None) -> Path:
    """Run (or finish) every stage; returns the report's ``index.md``."""
    from fusiondrive.algos.trainer import train
    from fusiondrive.data import OfflineDataset
    from fusiondrive.data.collect import build_spec, collect
    from fusiondrive.eval.evaluate import DEFAULT_START_SEED, evaluate
    from fusiondrive.eval.report import build_report
    from fusiondrive.executor import ExecutorConfig

    if workers < 1:
        raise UserError(f"--workers must be a positive integer, got {workers}")
    config = config or DemoConfig()
    paths = DemoPaths(Path(out))
    paths.root.mkdir(parents=True, exist_ok=True)
    total = time.perf_counter()

    started = _stage(f"collect ({config.collect_preset} preset) -> {paths.data}")
    result = collect(
        build_spec(config.collect_preset, episodes=config.collect_episodes),
        paths.data,
        executor=ExecutorConfig(workers=workers),
        created_by=f"fusiondrive demo --out {paths.root} --workers {workers}",
    )
    _done("collect", started, " (already complete)" if result.units_run == 0 else "")

    started = _stage(f"train {DEMO_ALGORITHM} ({config.train_preset} preset) -> {paths.run}")
    final = paths.run / "checkpoints" / "final.pt"
    if final.is_file():
        _done("train", started, " (already trained)")
    else:
        resume = (paths.run / "checkpoints" / "last.pt").is_file()
        train(
            DEMO_ALGORITHM,
            paths.data,
            paths.run,
            preset=config.train_preset,
            steps=config.train_steps,
            seed=DEMO_TRAINING_SEED,
            device="cpu",
            resume=resume,
            overrides=None if resume else dict(config.train_overrides),
        )
        _done("train", started, " (resumed)" if resume else "")

    dataset = OfflineDataset(paths.data)
    roads = config.eval_roads or tuple(dataset.env_config.roads)
    episodes = config.episodes_per_road * len(roads)
    start_seed = DEFAULT_START_SEED  # above every collected seed; the same for every evaluation
    evaluations = [
        (str(paths.run), "policy-mismatch", paths.evals / "fusion_policy-mismatch.json", True),
        (str(paths.run), "dynamics-mismatch", paths.evals / "fusion_dynamics-mismatch.json", False),
        (config.expert, "policy-mismatch", paths.evals / "expert_policy-mismatch.json", False),
        (config.expert, "dynamics-mismatch", paths.evals / "expert_dynamics-mismatch.json", False),
    ]
    for target, setting, eval_out, record_frames in evaluations:
        started = _stage(f"evaluate {target} ({setting}, {episodes} episodes) -> {eval_out}")
        if _finished_evaluation(eval_out):
            _done("evaluate", started, " (already done)")
            continue
        evaluate(
            target,
            setting,
            episodes,
            start_seed,
            roads=config.eval_roads,
            workers=workers,
            out=eval_out,
            data=str(paths.data) if target.startswith("expert:") else None,
            record_frames=record_frames,
        )
        _done("evaluate", started)

    started = _stage(f"report -> {paths.report}")
    index = build_report([str(paths.run), str(paths.evals)], paths.report)
    _done("report", started)
    print(f"demo finished in {time.perf_counter() - total:.0f} s; the report is at {index}", flush=True)
    return index
