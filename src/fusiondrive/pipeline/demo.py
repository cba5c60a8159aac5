"""``fusiondrive demo``: collect -> train FUSION and Safe-BC -> evaluate both settings beside the
IDM expert -> report, and one verdict line.

Each stage leaves its output under the demo directory and is skipped when rerun if that output
is complete, so an interrupted demo continues where it stopped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError
from fusiondrive.spec import CHECKPOINT_DIR, EVAL_SEED_START, FINAL_CHECKPOINT, LAST_CHECKPOINT

DEMO_ALGORITHM = "fusion"
# Trained beside FUSION so the demo shows whether it beats the strongest one-step imitator.
DEMO_BASELINE = "bc-safe"
DEMO_TRAINING_SEED = 0


@dataclass
class DemoConfig:
    """What the demo runs; ``fusiondrive demo`` uses the defaults (tests shrink them)."""

    collect_preset: str = "quick"
    collect_episodes: int | None = None  # None: the preset's
    train_preset: str = "quick"  # FUSION's preset
    baseline_preset: str = "quick"  # Safe-BC's preset
    train_steps: int | None = None  # None: the preset's
    train_overrides: dict[str, Any] = field(default_factory=dict)
    baseline_steps: int | None = None  # None: the baseline's quick preset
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
        return self.run_of(DEMO_ALGORITHM)

    def run_of(self, algorithm: str) -> Path:
        return self.root / "runs" / f"{algorithm}-seed{DEMO_TRAINING_SEED}"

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
    """Run (or finish) every stage of the demo; returns the report's ``index.md``."""
    from fusiondrive.eval.report import build_report

    if workers < 1:
        raise UserError(f"--workers must be a positive integer, got {workers}")
    config = config or DemoConfig()
    paths = DemoPaths(Path(out))
    paths.root.mkdir(parents=True, exist_ok=True)
    total = time.perf_counter()
    _collect(paths, config, workers)
    _train(paths, config)
    _evaluate(paths, config, workers)
    started = _stage(f"report -> {paths.report}")
    index = build_report([str(paths.run), str(paths.evals)], paths.report)
    _done("report", started)
    print(demo_verdict(paths), flush=True)
    print(f"demo finished in {time.perf_counter() - total:.0f} s; the report is at {index}", flush=True)
    return index


def _collect(paths: DemoPaths, config: DemoConfig, workers: int) -> None:
    from fusiondrive.data.collect import build_spec, collect
    from fusiondrive.executor import ExecutorConfig

    started = _stage(f"collect ({config.collect_preset} preset) -> {paths.data}")
    result = collect(
        build_spec(config.collect_preset, episodes=config.collect_episodes),
        paths.data,
        executor=ExecutorConfig(workers=workers),
        created_by=f"fusiondrive demo --out {paths.root} --workers {workers}",
    )
    _done("collect", started, " (already complete)" if result.units_run == 0 else "")


def _train(paths: DemoPaths, config: DemoConfig) -> None:
    """FUSION and the baseline, each resumed from its last checkpoint if one is there."""
    from fusiondrive.algos.trainer import train

    for algorithm, preset, steps, overrides in (
        (DEMO_ALGORITHM, config.train_preset, config.train_steps, config.train_overrides),
        (DEMO_BASELINE, config.baseline_preset, config.baseline_steps, {}),
    ):
        run_dir = paths.run_of(algorithm)
        started = _stage(f"train {algorithm} ({preset} preset) -> {run_dir}")
        if (run_dir / CHECKPOINT_DIR / FINAL_CHECKPOINT).is_file():
            _done("train", started, " (already trained)")
            continue
        resume = (run_dir / CHECKPOINT_DIR / LAST_CHECKPOINT).is_file()
        train(
            algorithm,
            paths.data,
            run_dir,
            preset=preset,
            steps=steps,
            seed=DEMO_TRAINING_SEED,
            device="cpu",
            resume=resume,
            overrides=None if resume else dict(overrides),
        )
        _done("train", started, " (resumed)" if resume else "")


def _evaluate(paths: DemoPaths, config: DemoConfig, workers: int) -> None:
    """FUSION, the baseline and the expert in both settings, on the same test seeds."""
    from fusiondrive.data import OfflineDataset
    from fusiondrive.eval.evaluate import evaluate

    dataset = OfflineDataset(paths.data)
    roads = config.eval_roads or tuple(dataset.env_config.roads)
    episodes = config.episodes_per_road * len(roads)
    start_seed = EVAL_SEED_START  # above every collected seed; the same for every evaluation
    baseline = str(paths.run_of(DEMO_BASELINE))
    evaluations = [
        (str(paths.run), "policy-mismatch", paths.evals / "fusion_policy-mismatch.json", True),
        (str(paths.run), "dynamics-mismatch", paths.evals / "fusion_dynamics-mismatch.json", False),
        (baseline, "policy-mismatch", paths.evals / f"{DEMO_BASELINE}_policy-mismatch.json", False),
        (baseline, "dynamics-mismatch", paths.evals / f"{DEMO_BASELINE}_dynamics-mismatch.json", False),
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
            # One worker: the episodes run in this process, so the six evaluations pay no
            # simulator-worker start-up each (about 4 s apiece here); more workers run in a pool.
            in_process=workers == 1,
            out=eval_out,
            data=str(paths.data) if target.startswith("expert:") else None,
            record_frames=record_frames,
        )
        _done("evaluate", started)


def demo_verdict(paths: DemoPaths) -> str:
    """One line: FUSION's success and cost against Safe-BC's in both settings, and what to do
    if FUSION trails (the demo's budget is small; the recipe the README recommends is the
    cpu-safe preset on 720 episodes, docs/research/speeding-cause.md)."""
    from fusiondrive.eval.evaluate import load_evaluation

    def overall(name: str, setting: str) -> dict[str, Any]:
        return load_evaluation(paths.evals / f"{name}_{setting}.json")["aggregates"]["overall"]

    parts, trails = [], False
    for setting in ("policy-mismatch", "dynamics-mismatch"):
        ours, theirs = overall("fusion", setting), overall(DEMO_BASELINE, setting)
        ours_success, their_success = ours["success_rate"]["mean"], theirs["success_rate"]["mean"]
        trails |= ours_success < their_success
        parts.append(
            f"{setting} success {ours_success:.2f} (cost {ours['cost']['mean']:.2f}) vs "
            f"{their_success:.2f} (cost {theirs['cost']['mean']:.2f})"
        )
    line = f"FUSION vs {DEMO_BASELINE}: " + "; ".join(parts)
    if trails:
        line += (
            f" -- FUSION trails {DEMO_BASELINE} at the demo's quick preset on 180 episodes; the "
            "recommended recipe is 720 episodes and the cpu-safe preset (collect --episodes 720, "
            "train --preset cpu-safe: docs/research/speeding-cause.md, docs/fusion.md)"
        )
    return line
