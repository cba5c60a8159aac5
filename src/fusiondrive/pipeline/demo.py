"""``fusiondrive demo``: collect -> train FUSION (the recommended ``cpu-safe`` preset) and Safe-BC
-> evaluate both settings beside the cautious IDM expert -> report, and one verdict line.

Each stage leaves its output under the demo directory and is skipped when rerun if that output
is complete, so an interrupted demo continues where it stopped. With two or more workers FUSION
trains alone in this process on as many torch threads, then Safe-BC's training and evaluations,
FUSION's and the expert's evaluations run side by side on that many single-threaded worker
processes. With one worker everything runs in turn in this process."""

from __future__ import annotations

import sys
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


def _say(line: str) -> None:
    """One whole line in one write: side by side, two worker processes print to one terminal, and
    ``print`` writes the text and its newline separately (the other's line could land between)."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _stage(name: str) -> float:
    _say(f"== {name}")
    return time.perf_counter()


def _done(name: str, started: float, note: str = "") -> None:
    _say(f"   {name}: {time.perf_counter() - started:.0f} s{note}")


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
    side_by_side = workers > 1
    # FUSION's training is the long pole: it runs alone, on every core the demo may use (on the
    # 2-core box 2 threads train it ~1.4x faster than 1), and nothing waits beside it on an idle
    # core. Everything after it is short and independent: side by side on the worker processes.
    threads = workers if side_by_side else 1
    _train_one(
        paths,
        DEMO_ALGORITHM,
        config.train_preset,
        config.train_steps,
        config.train_overrides,
        threads=threads,
        note=f" on {threads} torch threads",
    )
    if side_by_side:
        _say(f"== then {', '.join(AFTER_FUSION)} on {workers} workers (one torch thread each)")
    _run_branches(list(AFTER_FUSION), paths, config, workers)
    started = _stage(f"report -> {paths.report}")
    index = build_report([str(paths.run), str(paths.evals)], paths.report)
    _done("report", started)
    print(demo_verdict(paths, config.train_preset, config.expert), flush=True)
    print(f"demo finished in {time.perf_counter() - total:.0f} s; the report is at {index}", flush=True)
    return index


SETTINGS = ("policy-mismatch", "dynamics-mismatch")
# What runs after FUSION's training, independent of each other, longest first so that two workers
# end together: Safe-BC's training and its two evaluations, FUSION's evaluation that records the
# case-study frames (rendering them doubles its time), its other one, the expert's two.
BASELINE_BRANCH = "Safe-BC"
EVALUATE = "evaluate "
AFTER_FUSION = (
    BASELINE_BRANCH,
    f"{EVALUATE}fusion in {SETTINGS[0]}",
    f"{EVALUATE}fusion in {SETTINGS[1]}",
    f"{EVALUATE}expert in {SETTINGS[0]}",
    f"{EVALUATE}expert in {SETTINGS[1]}",
)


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


def _run_branches(names: list[str], paths: DemoPaths, config: DemoConfig, workers: int) -> None:
    """Run the branches ``names``: side by side on ``workers`` single-threaded worker processes
    (each evaluation in its worker's process, so no simulator pool starts per evaluation), or,
    with one worker, one after the other in this process."""
    from fusiondrive.executor import ExecutorConfig, run_tasks

    branches = [(name, str(paths.root), config) for name in names]
    if workers < 2:
        for branch in branches:
            _run_branch({"side_by_side": False}, branch)
        return
    with run_tasks(_init_branch_worker, _run_branch, branches, ExecutorConfig(workers=workers)) as run:
        for _ in run:
            pass


def _init_branch_worker() -> dict[str, Any]:
    from fusiondrive.pipeline.runners import init_job_worker

    return {**init_job_worker(threads=1), "side_by_side": True}


def _run_branch(worker: dict[str, Any], branch: tuple[str, str, DemoConfig]) -> None:
    """Executor task (or a plain call from ``_run_branches``): one branch, by its name."""
    name, root, config = branch
    paths = DemoPaths(Path(root))
    side_by_side = worker["side_by_side"]
    # Side by side, two processes share the terminal: progress bars and episode counters (which
    # redraw one line) would break each other's lines, so each prints whole lines only.
    verbose = not side_by_side
    if name == BASELINE_BRANCH:
        _train_one(paths, DEMO_BASELINE, config.baseline_preset, config.baseline_steps, {}, progress=verbose)
        for setting in SETTINGS:
            _evaluate_one(paths, config, str(paths.run_of(DEMO_BASELINE)), DEMO_BASELINE, setting, verbose)
        return
    label, _, setting = name.removeprefix(EVALUATE).partition(" in ")
    target = str(paths.run) if label == "fusion" else config.expert
    _evaluate_one(paths, config, target, label, setting, verbose)


def _train_one(
    paths: DemoPaths,
    algorithm: str,
    preset: str,
    steps: int | None,
    overrides: dict[str, Any],
    progress: bool = True,
    threads: int = 1,
    note: str = "",
) -> None:
    """Train one run on ``threads`` torch threads, resumed from its last checkpoint if one is there."""
    from fusiondrive.algos.trainer import train

    run_dir = paths.run_of(algorithm)
    started = _stage(f"train {algorithm} ({preset} preset{note}) -> {run_dir}")
    if (run_dir / CHECKPOINT_DIR / FINAL_CHECKPOINT).is_file():
        _done(f"train {algorithm}", started, " (already trained)")
        return
    resume = (run_dir / CHECKPOINT_DIR / LAST_CHECKPOINT).is_file()
    tenths_printed = -1

    def print_tenths(done: int, total: int) -> None:  # progress as lines, when there is no bar
        nonlocal tenths_printed
        if not progress and done * 10 // total > tenths_printed:
            tenths_printed = done * 10 // total
            _say(f"   {algorithm}: {done}/{total} updates")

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
        progress=progress,
        threads=threads,
        on_progress=print_tenths,
    )
    _done(f"train {algorithm}", started, " (resumed)" if resume else "")


def _evaluate_one(
    paths: DemoPaths, config: DemoConfig, target: str, name: str, setting: str, verbose: bool
) -> None:
    """One target in one setting on the demo's test seeds (the same for every target), written to
    ``evals/<name>_<setting>.json``; skipped when that file is a finished evaluation. The episodes
    run in this process: no simulator-worker start-up per evaluation (about 4 s apiece here)."""
    from fusiondrive.data import OfflineDataset
    from fusiondrive.eval.evaluate import evaluate

    roads = config.eval_roads or tuple(OfflineDataset(paths.data).env_config.roads)
    episodes = config.episodes_per_road * len(roads)
    eval_out = paths.evals / f"{name}_{setting}.json"
    started = _stage(f"evaluate {target} ({setting}, {episodes} episodes) -> {eval_out}")
    if _finished_evaluation(eval_out):
        _done("evaluate", started, " (already done)")
        return
    result = evaluate(
        target,
        setting,
        episodes,
        EVAL_SEED_START,  # above every collected seed
        roads=config.eval_roads,
        in_process=True,
        out=eval_out,
        data=str(paths.data) if target.startswith("expert:") else None,
        record_frames=name == "fusion" and setting == SETTINGS[0],
        verbose=verbose,
    )
    overall = result["aggregates"]["overall"]
    note = f" (success {overall['success_rate']['mean']:.2f}, cost {overall['cost']['mean']:.2f})"
    _done(f"evaluate {name} {setting}", started, note)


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
