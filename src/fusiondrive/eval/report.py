"""``fusiondrive report``: evaluation outputs and training runs -> tables, figures and index.md.

Inputs are evaluation JSON files, training run directories (their ``eval/`` outputs are picked
up too, and they give learning curves and attention maps), or directories holding either. The
report directory is assembled in a temporary sibling and renamed into place at the end, so a
failed report leaves nothing half-written.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from fusiondrive import locks
from fusiondrive.errors import UserError
from fusiondrive.eval.evaluate import SETTINGS, load_evaluation
from fusiondrive.eval.metrics import EpisodeRecord, combine_seeds, episode_outcome, ordered_roads
from fusiondrive.eval.registry import commands_root, relative_command
from fusiondrive.eval.tables import (
    TABLE_ONE_ORDER,
    TABLE_TWO_ORDER,
    build_table,
    display_name,
    order_methods,
    to_csv,
    to_latex,
    to_markdown,
)
from fusiondrive.spec import CHECKPOINT_DIR, FINAL_CHECKPOINT, METRICS_FILE, RUN_FILE

log = logging.getLogger(__name__)

REPORT_MARKER = ".fusiondrive-report"  # marks a directory `report` wrote (and may replace)
# Attention: the paper's figure compares FUSION with FUSION w/o CEWM; other transformers follow.
ATTENTION_ORDER = ("fusion", "fusion-no-cewm", "fusion-no-cbl", "fusion-short", "cdt", "dt")
# Case study: the clip of the first of these methods that recorded frames.
CASE_STUDY_ORDER = ("fusion", "fusion-no-cewm", "fusion-no-cbl", "fusion-short")


def collect_inputs(inputs: list[str], command: str = "report") -> tuple[list[dict[str, Any]], list[Path]]:
    """Evaluation dicts and run directories named by ``inputs`` (deduplicated); ``command`` names
    the caller in the error messages."""
    if not inputs:
        raise UserError(
            f"{command} needs at least one evaluation JSON, run directory, or directory holding them"
        )
    eval_paths: dict[Path, None] = {}
    run_dirs: dict[Path, None] = {}
    for raw in inputs:
        path = Path(raw)
        if not path.exists():
            raise UserError(f"{command} input {raw!r} does not exist")
        if path.is_file():
            eval_paths[path.resolve()] = None
            continue
        for run_json in sorted(path.rglob(RUN_FILE)):
            run_dirs[run_json.parent.resolve()] = None
        for candidate in sorted(path.rglob("*.json")):
            if candidate.name == RUN_FILE or candidate.name.startswith("."):
                continue
            try:
                head = json.loads(candidate.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            if isinstance(head, dict) and "schema" in head and "episodes" in head:
                eval_paths[candidate.resolve()] = None
    evaluations = [load_evaluation(p) for p in eval_paths]
    versions = {e["schema_version"] for e in evaluations}
    if len(versions) > 1:
        by_version = {v: [e["path"] for e in evaluations if e["schema_version"] == v][:2] for v in versions}
        raise UserError(
            f"{command} inputs mix evaluation schema versions {sorted(versions)} ({by_version}); "
            "re-run the older evaluations with this fusiondrive version"
        )
    if not evaluations and not run_dirs:
        raise UserError(f"no evaluation outputs or training runs found in {', '.join(inputs)}")
    return evaluations, list(run_dirs)


def group_evaluations(
    evaluations: list[dict[str, Any]],
) -> dict[tuple[str, str], dict[Any, list[EpisodeRecord]]]:
    """``(method, setting) -> {training seed: pooled episodes}``."""
    groups: dict[tuple[str, str], dict[Any, list[EpisodeRecord]]] = defaultdict(lambda: defaultdict(list))
    for evaluation in evaluations:
        config = evaluation["config"]
        records = [EpisodeRecord.from_dict(e) for e in evaluation["episodes"]]
        groups[(config["method"], config["setting"])][config.get("training_seed")].extend(records)
    return groups


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _learning_curve_runs(run_dirs: list[Path]) -> list[dict[str, Any]]:
    runs = []
    for run_dir in run_dirs:
        metrics = run_dir / METRICS_FILE
        if not metrics.is_file():
            continue
        info = json.loads((run_dir / RUN_FILE).read_text())
        rows = []
        for line in metrics.read_text().splitlines():
            line = line.strip()
            if line:
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    log.warning("skipping an unreadable line of %s", metrics)
        runs.append({"method": info.get("algo", run_dir.name), "seed": info.get("seed"), "rows": rows})
    return runs


def _attention(run_dirs: list[Path], windows: int) -> list[Any]:
    from fusiondrive.eval.attention import run_attention

    by_method: dict[str, Any] = {}
    for run_dir in run_dirs:
        info = json.loads((run_dir / RUN_FILE).read_text())
        method = info.get("algo", "")
        if method in by_method or not (run_dir / CHECKPOINT_DIR / FINAL_CHECKPOINT).is_file():
            continue  # one run per method: the first seed given
        _progress(f"attention maps of {run_dir} ({windows} windows)")
        summary = run_attention(run_dir, windows)
        if summary is not None:
            by_method[method] = summary
    ordered = [by_method[m] for m in ATTENTION_ORDER if m in by_method]
    return ordered + [s for m, s in sorted(by_method.items()) if m not in ATTENTION_ORDER]


def _case_study(evaluations: list[dict[str, Any]], out: Path) -> list[tuple[str, Path]]:
    from fusiondrive.eval.plots import case_study_gif

    with_frames = [e for e in evaluations if e["config"].get("frames_file")]
    if not with_frames:
        return []

    def rank(e: dict[str, Any]) -> tuple[int, int]:
        method = e["config"]["method"]
        order = CASE_STUDY_ORDER.index(method) if method in CASE_STUDY_ORDER else len(CASE_STUDY_ORDER)
        return order, SETTINGS.index(e["config"]["setting"])

    chosen = min(with_frames, key=rank)
    frames_path = Path(chosen["path"]).with_name(chosen["config"]["frames_file"])
    if not frames_path.is_file():
        raise UserError(f"{chosen['path']} names frames file {frames_path.name}, which is missing")
    config = chosen["config"]
    speed_limit = float(config["env_config"]["cost"]["speed_limit_kph"])
    clips = []
    with np.load(frames_path) as archive:
        roads = ordered_roads(key.split("/")[0] for key in archive.files)
        for road in roads:
            frames = {
                key.split("/", 1)[1]: archive[key] for key in archive.files if key.split("/")[0] == road
            }
            episode = next((e for e in chosen["episodes"] if e["road"] == road), None)
            outcome = "" if episode is None else f" seed {episode['seed']}: {episode_outcome(episode)}"
            caption = f"{display_name(config['method'])} | {road} | {config['setting']}{outcome}"
            clips.append(
                (road, case_study_gif(frames, caption, out / "case_study" / f"{road}.gif", speed_limit))
            )
    return clips


def build_report(inputs: list[str], out: str | Path, attention_windows: int = 30) -> Path:
    """Write the report directory ``out``; returns the path of its ``index.md``."""
    from fusiondrive.eval import plots

    if attention_windows <= 0:
        raise UserError(f"--attention-windows must be positive, got {attention_windows}")
    out = Path(out)
    check_report_out(out, inputs)
    evaluations, run_dirs = collect_inputs(inputs)
    _progress(f"{len(evaluations)} evaluations and {len(run_dirs)} training runs")
    with locks.hold(out, "report"):
        check_report_out(out, inputs)  # again, now that no other writer can change it
        final = Path(os.path.abspath(out))
        final.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{final.name}.partial."))
        try:
            index = _build(evaluations, run_dirs, staging, attention_windows, inputs, out, plots)
            (staging / REPORT_MARKER).write_text(
                "written by `fusiondrive report`; it may replace this directory\n"
            )
            _swap_in(staging, final)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    return out / index.name


def _progress(message: str) -> None:
    print(f"report: {message}", file=sys.stderr, flush=True)


def check_report_out(out: Path, inputs: list[str]) -> None:
    """Refuse an ``--out`` the report could damage: a file, a directory holding anything but a
    previous report (recognised by ``REPORT_MARKER``), or one that is or contains an input."""
    final = Path(os.path.abspath(out)).resolve()
    if final.exists() and not final.is_dir():
        raise UserError(f"--out {out} is a file; give a directory for the report, e.g. --out report")
    for raw in inputs:
        source = Path(os.path.abspath(raw)).resolve()
        if source == final or final in source.parents:
            raise UserError(
                f"--out {out} is or contains the report input {raw}; the report replaces its --out "
                "directory, so choose a separate one, e.g. --out report"
            )
    if final.is_dir() and any(final.iterdir()) and not (final / REPORT_MARKER).is_file():
        raise UserError(
            f"--out {out} already holds files that are not a fusiondrive report; choose a new or empty "
            "directory (a report only ever replaces a previous report)"
        )


def _swap_in(staging: Path, final: Path) -> None:
    """Put the finished report at ``final``; an existing previous report (or empty dir) goes last."""
    if not final.exists():
        staging.rename(final)
        return
    old = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{final.name}.old."))
    old.rmdir()
    final.rename(old)
    try:
        staging.rename(final)
    except BaseException:
        old.rename(final)  # put the previous report back
        raise
    shutil.rmtree(old, ignore_errors=True)


def _build(
    evaluations: list[dict[str, Any]],
    run_dirs: list[Path],
    staging: Path,
    attention_windows: int,
    inputs: list[str],
    final_out: Path,
    plots: Any,
) -> Path:
    sections: list[str] = ["# fusiondrive report", ""]
    # Paths on the page are relative to the repository holding the report (else to the report).
    root = commands_root(final_out)
    command = (
        f"fusiondrive report {' '.join(inputs)} --out {final_out} --attention-windows {attention_windows}"
    )
    sections += ["Produced by:", "", "```", relative_command(command, root), "```", ""]
    groups = group_evaluations(evaluations)
    horizons = {
        (e["config"]["method"], e["config"]["setting"]): int(e["config"]["horizon"]) for e in evaluations
    }
    combined = {
        key: combine_seeds(list(per_seed.values()), horizons[key]) for key, per_seed in groups.items()
    }
    methods = [m for m, _ in combined]

    if combined:
        sections += [
            "Cells: mean ± std over training seeds of each seed's episode mean; † = a single seed, so the "
            "std is over episodes. Bold = best in the row. Definitions: docs/evaluation.md.",
            "",
        ]
        tables = (
            ("table1", "Table I form: all methods", TABLE_ONE_ORDER, "tab:main_results"),
            (
                "table2",
                "Table II form: FUSION, its ablations and the IDM expert",
                TABLE_TWO_ORDER,
                "tab:ablation",
            ),
        )
        for stem, title, preferred, label in tables:
            chosen = order_methods(methods, preferred)
            if stem == "table2":
                chosen = [m for m in chosen if m in TABLE_TWO_ORDER or m.startswith("expert:")]
            if not chosen:
                continue
            table = build_table(combined, chosen)
            markdown = to_markdown(table)
            _write(staging / f"{stem}.md", markdown)
            _write(staging / f"{stem}.csv", to_csv(table))
            _write(staging / f"{stem}.tex", to_latex(table, title, label))
            sections += [
                f"## {title}",
                "",
                markdown,
                f"Files: [{stem}.md]({stem}.md), [{stem}.csv]({stem}.csv), [{stem}.tex]({stem}.tex)",
                "",
            ]

        sections += ["## Safety metrics per road (radar)", ""]
        for setting in SETTINGS:
            safety = {m: combined[(m, s)]["safety_per_road"] for (m, s) in combined if s == setting}
            if not safety:
                continue
            ordered = {m: safety[m] for m in order_methods(list(safety), TABLE_ONE_ORDER)}
            stem = f"radar_{setting}"
            plots.radar(ordered, setting, staging / stem)
            sections += [f"![radar {setting}]({stem}.png)", ""]
        sections += [
            "AR arrival rate, NS fraction of steps at or below the speed limit, IT arrived within the step "
            "limit, CF collision-free episodes, SL episodes that stayed on the road; episodes of every "
            "training seed pooled per road.",
            "",
        ]

    curves = _learning_curve_runs(run_dirs)
    if curves and plots.learning_curves(curves, staging / "learning_curves") is not None:
        sections += [
            "## Learning curves",
            "",
            "![learning curves](learning_curves.png)",
            "",
            "From each run's metrics.jsonl: " + ", ".join(str(r) for r in run_dirs),
            "",
        ]

    summaries = _attention(run_dirs, attention_windows)
    if summaries:
        plots.attention_grid(summaries, staging / "attention", per_head=False)
        plots.attention_grid(summaries, staging / "attention_heads", per_head=True)
        sections += [
            "## Attention maps",
            "",
            "![attention](attention.png)",
            "",
            "Per head: [attention_heads.png](attention_heads.png).",
            "",
        ]
        sections += ["| method | run | windows | mean entropy per layer (nats) |", "|---|---|---|---|"]
        for s in summaries:
            per_layer = ", ".join(f"{np.mean(e):.3f}" for e in s.entropy)
            sections.append(f"| {display_name(s.method)} | {s.run_dir} | {s.windows} | {per_layer} |")
        sections.append("")

    clips = _case_study(evaluations, staging)
    if clips:
        sections += ["## Case study", ""]
        for road, path in clips:
            sections += [f"### {road}", "", f"![{road}]({path.relative_to(staging)})", ""]

    if evaluations:
        sections += [
            "## Evaluations and the commands that produced them",
            "",
            "| method | training seed | setting | episodes | density | checkpoint | file |",
            "|---|---|---|---|---|---|---|",
        ]
        for e in sorted(
            evaluations, key=lambda e: (e["config"]["method"], e["config"]["setting"], str(e["path"]))
        ):
            c = e["config"]
            fingerprint = (c.get("checkpoint_fingerprint") or "–")[:19]
            sections.append(
                f"| {display_name(c['method'])} | {c.get('training_seed')} | {c['setting']} "
                f"| {len(e['episodes'])} | {c['traffic_density']:.3g} | {fingerprint} "
                f"| {os.path.relpath(e['path'], root) if os.path.isabs(e['path']) else e['path']} |"
            )
        commands = sorted({relative_command(e["config"]["command"], root) for e in evaluations})
        sections += ["", "```", *commands, "```", ""]
    return _write(staging / "index.md", "\n".join(sections))
