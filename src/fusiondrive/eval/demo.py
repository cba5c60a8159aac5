"""``fusiondrive demo``: the whole quick pipeline on a fresh machine.

collect (quick preset) -> train FUSION (quick preset) -> evaluate in both settings, plus the
IDM expert for reference -> report. Each stage leaves its output under ``OUT`` and is skipped
when rerun if that output is complete, so an interrupted demo continues where it stopped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from fusiondrive.errors import UserError

DEMO_COLLECT_PRESET = "quick"
DEMO_TRAIN_PRESET = "quick"
DEMO_ALGORITHM = "fusion"
DEMO_TRAINING_SEED = 0
# Two episodes per road per setting: enough to exercise every road, small enough for 2 cores.
DEMO_EPISODES_PER_ROAD = 2
DEMO_EXPERT = "expert:normal"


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


def run_demo(out: str | Path = "demo", workers: int = 2) -> Path:
    """Run (or finish) every stage; returns the report's ``index.md``."""
    from fusiondrive.algos.trainer import train
    from fusiondrive.data import OfflineDataset
    from fusiondrive.data.collect import build_spec, collect
    from fusiondrive.eval.evaluate import DEFAULT_START_SEED, evaluate
    from fusiondrive.eval.report import build_report
    from fusiondrive.executor import ExecutorConfig

    if workers < 1:
        raise UserError(f"--workers must be a positive integer, got {workers}")
    paths = DemoPaths(Path(out))
    paths.root.mkdir(parents=True, exist_ok=True)
    total = time.perf_counter()

    started = _stage(f"collect ({DEMO_COLLECT_PRESET} preset) -> {paths.data}")
    result = collect(
        build_spec(DEMO_COLLECT_PRESET),
        paths.data,
        executor=ExecutorConfig(workers=workers),
        created_by=f"fusiondrive demo --out {paths.root} --workers {workers}",
    )
    _done("collect", started, " (already complete)" if result.units_run == 0 else "")

    started = _stage(f"train {DEMO_ALGORITHM} ({DEMO_TRAIN_PRESET} preset) -> {paths.run}")
    final = paths.run / "checkpoints" / "final.pt"
    if final.is_file():
        _done("train", started, " (already trained)")
    else:
        resume = (paths.run / "checkpoints" / "last.pt").is_file()
        train(
            DEMO_ALGORITHM,
            paths.data,
            paths.run,
            preset=DEMO_TRAIN_PRESET,
            seed=DEMO_TRAINING_SEED,
            device="cpu",
            resume=resume,
        )
        _done("train", started, " (resumed)" if resume else "")

    dataset = OfflineDataset(paths.data)
    roads = tuple(dataset.env_config.roads)
    episodes = DEMO_EPISODES_PER_ROAD * len(roads)
    start_seed = DEFAULT_START_SEED  # above every collected seed; the same for every evaluation
    evaluations = [
        (str(paths.run), "policy-mismatch", paths.evals / "fusion_policy-mismatch.json", True),
        (str(paths.run), "dynamics-mismatch", paths.evals / "fusion_dynamics-mismatch.json", False),
        (DEMO_EXPERT, "policy-mismatch", paths.evals / "expert_policy-mismatch.json", False),
        (DEMO_EXPERT, "dynamics-mismatch", paths.evals / "expert_dynamics-mismatch.json", False),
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
