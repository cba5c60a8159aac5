"""``fusiondrive demo``: collect -> train FUSION (the recommended ``cpu-safe`` preset) and Safe-BC
-> evaluate both settings beside the cautious IDM expert -> report, and one verdict line.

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
    # The recommended recipe's data size: at the quick preset's 180 episodes FUSION trails Safe-BC
    # (docs/research/small-data.md). None: the preset's.
    collect_episodes: int | None = 720
    train_preset: str = "cpu-safe"  # FUSION's preset: the one the README recommends
    baseline_preset: str = "quick"  # Safe-BC's preset
    train_steps: int | None = None  # None: the preset's
    train_overrides: dict[str, Any] = field(default_factory=dict)
    baseline_steps: int | None = None  # None: the baseline's quick preset
    # Three episodes per road per setting: every road exercised, small enough for 2 cores (a
    # smoke-size comparison; the measured ones are over 180 paired scenarios, speeding-cause.md).
    episodes_per_road: int = 3
    eval_roads: tuple[str, ...] | None = None  # None: the dataset's roads
    expert: str = "expert:cautious"  # the data's most careful driver: the teacher to beat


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
    print(demo_verdict(paths, config.train_preset, config.expert), flush=True)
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


def demo_verdict(paths: DemoPaths, preset: str, expert: str) -> str:
    """One line: FUSION's success and cost against Safe-BC's and the expert's in both settings,
    on how many episodes, and where FUSION trails either (with where the measured comparison is)."""
    from fusiondrive.eval.evaluate import load_evaluation

    def overall(name: str, setting: str) -> dict[str, Any]:
        return load_evaluation(paths.evals / f"{name}_{setting}.json")["aggregates"]["overall"]

    parts, behind = [], []
    for setting in ("policy-mismatch", "dynamics-mismatch"):
        ours = overall("fusion", setting)
        row = [f"{setting} success {ours['success_rate']['mean']:.2f} (cost {ours['cost']['mean']:.2f})"]
        ahead_of_us = []
        for name, label in ((DEMO_BASELINE, DEMO_BASELINE), ("expert", expert)):
            theirs = overall(name, setting)
            row.append(f"{label} {theirs['success_rate']['mean']:.2f} ({theirs['cost']['mean']:.2f})")
            if ours["success_rate"]["mean"] < theirs["success_rate"]["mean"]:
                ahead_of_us.append(label)
        parts.append(", ".join(row))
        if ahead_of_us:
            behind.append(f"{' and '.join(ahead_of_us)} in {setting}")
    episodes = overall("fusion", "policy-mismatch")["episodes"]
    line = (
        f"FUSION ({preset}) vs {DEMO_BASELINE} and {expert}, {episodes} test episodes per setting: "
        + "; ".join(parts)
    )
    if behind:
        line += (
            f" -- FUSION trails {', '.join(behind)} on these few episodes; over 180 paired test "
            "scenarios per setting the measured comparison is in docs/research/speeding-cause.md"
        )
    return line
