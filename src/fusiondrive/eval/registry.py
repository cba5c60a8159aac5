"""The results registry of a study and the report built from it.

A study directory (``fusiondrive study run``, docs/study.md) holds ``results.jsonl`` and
``results.csv``: one row per (method, training seed, setting) with every aggregate metric of
the evaluation JSON (overall and per road) and its provenance (config hash, dataset and
checkpoint fingerprints, evaluation seed range, git commit, wall times). ``curves.jsonl`` holds
the validation-seed checkpoint curves and ``constraints.jsonl`` the constrained methods' logged
cost estimate, threshold and multiplier over training (copied from the run directories, which
stay out of git). ``episodes.jsonl`` keeps each row's per-episode outcomes (scenario seed,
success, cost, reward), so that paired comparisons need no evaluation file. ``fusiondrive
report STUDY_DIR`` reads only these files.

This module is in ``eval`` (not beside the pipeline) so that ``fusiondrive report`` can read a
registry without importing the layer that writes it.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import tempfile
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError
from fusiondrive.eval.metrics import (
    SAFETY_METRICS,
    SUMMED_QUANTITIES,
    episode_outcome,
    mean_std,
    ordered_roads,
)
from fusiondrive.eval.tables import (
    TABLE_ONE_ORDER,
    TABLE_TWO_ORDER,
    build_table,
    display_name,
    ensemble_method,
    order_methods,
    to_csv,
    to_latex,
    to_markdown,
)

RESULTS_JSONL = "results.jsonl"
RESULTS_CSV = "results.csv"
CURVES_JSONL = "curves.jsonl"
CONSTRAINTS_JSONL = "constraints.jsonl"
EPISODES_JSONL = "episodes.jsonl"
# What episodes.jsonl keeps of a registry row (besides the per-episode lists): who and where.
EPISODE_ROW_KEYS = (
    "method",
    "training_seed",
    "setting",
    "evaluate_setting",
    "density_factor",
    "traffic_density",
    "roads",
    "horizon",
    "eval_file",
)
# The per-episode outcomes it keeps (success as 0/1): what a paired comparison compares.
EPISODE_METRICS = ("success", "cost", "reward")
# And per episode where it was driven and how it ended (``metrics.EPISODE_OUTCOMES``), with its
# steps over the speed limit (speeding costs but ends nothing): what the outcome section counts.
EPISODE_LABELS = ("road", "outcome", "overspeed_steps")
# What a constraint trace keeps of a training log row (the rest of the log stays in the run).
_CONSTRAINT_FIELDS = ("step", "q_cost", "cost_threshold", "lagrangian")
STUDY_FILE = "study.json"
PAPER_SETTINGS = ("policy-mismatch", "dynamics-mismatch")
SHIFT_SETTINGS = ("stress", "road-shift", "style-shift")
STUDY_SETTINGS = PAPER_SETTINGS + SHIFT_SETTINGS
# Quantities with a mean and std per evaluation (episode sums) plus the success rate.
_MEAN_STD = (*SUMMED_QUANTITIES, "success_rate")
# Row columns that change between two runs of the same study (excluded when comparing results).
TIMING_COLUMNS = ("train_wall_s", "eval_wall_s", "env_steps_per_s", "recorded_at")


def _flatten_aggregate(agg: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"episodes": int(agg["episodes"])}
    for name in _MEAN_STD:
        out[f"{name}_mean"] = agg[name]["mean"]
        out[f"{name}_std"] = agg[name]["std"]
    out["retries"] = int(agg.get("retries", 0))
    for metric in SAFETY_METRICS:
        out[metric] = agg["safety"][metric]
    return out


def registry_row(evaluation: dict[str, Any], setting: str, provenance: dict[str, Any]) -> dict[str, Any]:
    """One registry row from an evaluation output; ``setting`` is the study setting's name. An
    ensemble of runs (``evaluate RUN_A,RUN_B``) is a method of its own, ``<algorithm>-ensemble``
    (``-ensemble-<rule>`` under a rule other than the default), with one row per setting (no
    training seed) and its members' runs recorded."""
    config = evaluation["config"]
    seeds = config["seeds"]
    ensemble = config.get("kind") == "ensemble"
    row: dict[str, Any] = {
        "method": ensemble_method(config["method"], config.get("ensemble_action"))
        if ensemble
        else config["method"],
        "training_seed": config.get("training_seed"),
        "setting": setting,
        "evaluate_setting": config["setting"],
        "density_factor": config.get("density_factor"),
        "traffic_density": config["traffic_density"],
        "roads": list(config["roads"]),
        "eval_seed_start": int(seeds[0]),
        "eval_seed_end": int(seeds[-1]),
        "checkpoint_fingerprint": config.get("checkpoint_fingerprint"),
        "dataset_fingerprint": config.get("dataset_fingerprint"),
        "target_return": config.get("target_return"),
        "cost_budget": config.get("cost_budget"),  # an explicit --cost-budget
        # the default C0 a calibration chose on validation seeds (used when none is explicit)
        "calibrated_cost_budget": (config.get("calibration") or {}).get("cost_budget"),
        "horizon": config["horizon"],
        "package_version": config.get("package_version"),
        **provenance,
    }
    if ensemble:
        row["algorithm"] = config["method"]
        row["ensemble_action"] = config.get("ensemble_action")
        row["member_runs"] = [dict(member) for member in config.get("member_runs", [])]
    row.update(_flatten_aggregate(evaluation["aggregates"]["overall"]))
    row["per_road"] = {
        road: _flatten_aggregate(agg) for road, agg in evaluation["aggregates"]["per_road"].items()
    }
    row["eval_wall_s"] = evaluation.get("throughput", {}).get("wall_seconds")
    row["env_steps_per_s"] = evaluation.get("throughput", {}).get("env_steps_per_s")
    return row


def sort_rows(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    def key(row: dict[str, Any]) -> tuple:
        setting = row["setting"]
        order = STUDY_SETTINGS.index(setting) if setting in STUDY_SETTINGS else len(STUDY_SETTINGS)
        seed = row.get("training_seed")
        return (row["method"], -1 if seed is None else int(seed), order, setting)

    return sorted(rows, key=key)


def atomic_write_text(path: Path, text: str) -> None:
    from fusiondrive.eval.evaluate import atomic_write_bytes

    atomic_write_bytes(path, text.encode())


def _json_value(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def registry_csv(rows: Sequence[dict[str, Any]]) -> str:
    """The rows flattened: per-road metrics become ``<road>.<metric>`` columns; lists join with ','."""
    flat_rows = []
    for row in rows:
        flat = {k: v for k, v in row.items() if k != "per_road"}
        flat["roads"] = ",".join(row.get("roads", []))
        for road, values in row.get("per_road", {}).items():
            for name, value in values.items():
                flat[f"{road}.{name}"] = value
        flat_rows.append(flat)
    columns: dict[str, None] = {}
    for flat in flat_rows:
        columns.update(dict.fromkeys(flat))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), extrasaction="ignore")
    writer.writeheader()
    for flat in flat_rows:
        writer.writerow({k: "" if flat.get(k) is None else flat.get(k) for k in columns})
    return buffer.getvalue()


def write_jsonl(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    text = "".join(
        json.dumps({k: _json_value(v) for k, v in row.items()}, sort_keys=True) + "\n" for row in rows
    )
    atomic_write_text(path, text)


def write_registry(
    study_dir: Path, rows: Sequence[dict[str, Any]], known_episodes: Sequence[dict[str, Any]] = ()
) -> list[dict[str, Any]]:
    """``results.jsonl``, ``results.csv`` and ``episodes.jsonl`` of ``rows``; a row whose evaluation
    file is not here keeps its episodes from the directory's episodes.jsonl or ``known_episodes``
    (e.g. the episodes.jsonl of the studies an import reads)."""
    rows = sort_rows(rows)
    episodes = episode_rows(rows, [*read_jsonl(study_dir / EPISODES_JSONL), *known_episodes])
    write_jsonl(study_dir / RESULTS_JSONL, rows)
    atomic_write_text(study_dir / RESULTS_CSV, registry_csv(rows))
    write_jsonl(study_dir / EPISODES_JSONL, episodes)
    return rows


def ordered_settings(settings: Iterable[str]) -> list[str]:
    """``settings`` once each: the study settings in ``STUDY_SETTINGS`` order, then any other
    name alphabetically (the order every report section lists settings in)."""
    present = set(settings)
    return [s for s in STUDY_SETTINGS if s in present] + sorted(present - set(STUDY_SETTINGS))


def _episode_key(row: dict[str, Any]) -> tuple:
    return tuple(json.dumps(row.get(k), sort_keys=True) for k in EPISODE_ROW_KEYS)


def episode_rows(
    rows: Sequence[dict[str, Any]], previous: Sequence[dict[str, Any]] = ()
) -> list[dict[str, Any]]:
    """Per registry row, its episodes' scenario seeds, success (0/1), cost and reward, road,
    outcome and steps over the speed limit, read from the row's evaluation file; where that file
    is not here (a registry rebuilt in a clone, which holds no evaluation files), the row's entry
    in ``previous`` (the registry's episodes.jsonl) is kept, and a row with neither has no entry."""
    from fusiondrive.eval.evaluate import load_evaluation

    kept = {_episode_key(r): r for r in previous}
    out = []
    for row in rows:
        entry = {k: row.get(k) for k in EPISODE_ROW_KEYS}
        path = row.get("eval_file")
        if path and Path(path).is_file():
            episodes = sorted(load_evaluation(path)["episodes"], key=lambda e: int(e["seed"]))
            entry["seeds"] = [int(e["seed"]) for e in episodes]
            for metric in EPISODE_METRICS:
                convert = int if metric == "success" else float
                entry[metric] = [convert(e[metric]) for e in episodes]
            entry["road"] = [str(e["road"]) for e in episodes]
            entry["outcome"] = [episode_outcome(e) for e in episodes]
            entry["overspeed_steps"] = [int(e["overspeed_steps"]) for e in episodes]
            out.append(entry)
        elif _episode_key(entry) in kept:
            out.append(kept[_episode_key(entry)])
    return out


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as err:
            raise UserError(
                f"{path} line {number} is not JSON ({err}); re-run `fusiondrive study run`"
            ) from err
    return rows


def is_study_dir(path: str | Path) -> bool:
    path = Path(path)
    return path.is_dir() and (path / STUDY_FILE).is_file()


def comparable(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows without the columns that differ between two runs of the same study (wall times)."""
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows]


# --------------------------------------------------------------------------------------------
# rows -> the combined cells of the tables (same numbers as metrics.combine_seeds)


def combine_rows(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Rows of one (method, setting), one per training seed -> ``metrics.combine_seeds``' form.

    A table cell is the mean ± std over seeds of each seed's episode mean; a single seed shows
    its std over episodes (``std_over``). Per-road safety rates pool every seed's episodes
    (episode-weighted means of the per-seed rates, which is exactly the pooled rate).
    """
    if not rows:
        raise ValueError("combine_rows needs at least one row")
    out: dict[str, Any] = {"seeds": len(rows), "episodes": int(sum(r["episodes"] for r in rows))}
    names = ("reward", "cost", "success_rate", "cost_collision", "cost_out_of_road", "cost_overspeed")
    if len(rows) == 1:
        out["std_over"] = "episodes"
        for name in names:
            out[name] = {"mean": rows[0][f"{name}_mean"], "std": rows[0][f"{name}_std"]}
    else:
        out["std_over"] = "training seeds"
        for name in names:
            out[name] = mean_std([float(r[f"{name}_mean"]) for r in rows])
    per_road: dict[str, dict[str, float]] = {}
    roads = ordered_roads(road for r in rows for road in r.get("per_road", {}))
    for road in roads:
        entries = [r["per_road"][road] for r in rows if road in r.get("per_road", {})]
        total = sum(e["episodes"] for e in entries)
        per_road[road] = {m: sum(e[m] * e["episodes"] for e in entries) / total for m in SAFETY_METRICS}
    out["safety_per_road"] = per_road
    return out


def combined_cells(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["method"], row["setting"])].append(row)
    return {key: combine_rows(group) for key, group in groups.items()}


# --------------------------------------------------------------------------------------------
# the report of a study directory


def check_report_out(out: Path, studies: Sequence[Path]) -> None:
    """Refuse an ``--out`` that a report of ``studies`` would replace to their harm: one of the
    studies itself, a directory holding one, or an existing directory that is not a report."""
    final = out.resolve()
    for study_dir in studies:
        source = study_dir.resolve()
        if source == final:
            raise UserError(
                f"--out {out} is the study directory itself; pass a subdirectory such as {out}/report"
            )
        if final in source.parents:
            raise UserError(
                f"--out {out} holds the study directory {study_dir}; the report replaces its --out "
                "directory, so choose a separate one"
            )
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "index.md").is_file())):
        raise UserError(f"--out {out} exists and is not a report directory; choose a new or empty directory")


# The first words of every generated results page; ``--docs`` replaces only a file that has them.
GENERATED_MARKER = "Generated by `fusiondrive report`"


def repository_root(path: str | Path) -> Path | None:
    """The git work tree holding ``path`` (the nearest directory above it with a ``.git``)."""
    path = Path(path).resolve()
    return next((p for p in (path, *path.parents) if (p / ".git").exists()), None)


def commands_root(directory: str | Path) -> Path:
    """What a generated page writes the paths of a directory's commands relative to: the
    repository that holds it, else the directory itself."""
    return repository_root(directory) or Path(directory).resolve()


def recorded_command(command: str, directory: str | Path) -> str:
    """A command as ``study.json`` records it: relative to the repository holding ``directory``
    (a committed study must not name the checkout it was made in); outside one, as given."""
    root = repository_root(directory)
    return command if root is None else relative_command(command, root)


def relative_command(command: str, root: Path) -> str:
    """``command`` with each absolute path (a word, or the value of ``--option=``) written
    relative to ``root``, so that a recorded command or a generated page names no directory
    of the machine it was made on."""
    words = []
    for word in command.split(" "):
        option, equals, value = word.partition("=") if word.startswith("--") else ("", "", word)
        if value.startswith("/"):
            value = os.path.relpath(value, root)
        words.append(option + equals + value)
    return " ".join(words)


def check_docs_target(docs: Path) -> None:
    if docs.is_dir():
        raise UserError(
            f"--docs {docs} is a directory; name the markdown file to write, e.g. docs/results.md"
        )
    if docs.exists():
        head = docs.read_text(errors="replace")[:2000]
        if GENERATED_MARKER not in head:
            raise UserError(
                f"--docs {docs} exists and was not generated by `fusiondrive report`; "
                "choose a new file name (it is never overwritten)"
            )


def build_study_report(
    study_dir: str | Path, out: str | Path | None = None, docs: str | Path | None = None
) -> Path:
    """Tables I, II (and the shift table), radars and validation curves from a study's registry.

    Writes ``out`` (default ``STUDY/report``) atomically and returns its ``index.md``. With
    ``docs``, also writes that markdown file (e.g. docs/results.md) with links relative to it.
    """
    from fusiondrive.eval import plots

    study_dir = Path(study_dir)
    if not is_study_dir(study_dir):
        raise UserError(
            f"{study_dir} is not a study directory (no {STUDY_FILE}); run `fusiondrive study run`"
        )
    rows = read_jsonl(study_dir / RESULTS_JSONL)
    if not rows:
        raise UserError(
            f"{study_dir / RESULTS_JSONL} holds no results yet; finish the study with `fusiondrive study run`"
        )
    curves = read_jsonl(study_dir / CURVES_JSONL)
    traces = read_jsonl(study_dir / CONSTRAINTS_JSONL)
    episodes = read_jsonl(study_dir / EPISODES_JSONL)
    study = json.loads((study_dir / STUDY_FILE).read_text())
    out = Path(out) if out is not None else study_dir / "report"
    check_report_out(out, [study_dir])
    if docs is not None:
        check_docs_target(Path(docs))  # before any work: nothing half-written on a refusal
    return publish_report(
        out,
        docs,
        lambda staging: _study_report(rows, curves, traces, episodes, study, study_dir, staging, plots),
    )


def publish_report(out: Path, docs: str | Path | None, build: Callable[[Path], str]) -> Path:
    """``build(staging)`` writes a report's files into a new directory beside ``out`` and returns
    its markdown, whose figure links start with ``{FIG}``; the directory then replaces ``out``
    (with ``index.md``), and with ``docs`` the markdown is also written there, its links relative
    to it. A failure leaves ``out`` and ``docs`` as they were. Returns ``out/index.md``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.partial."))
    try:
        body = build(staging)
        (staging / "index.md").write_text(body.replace("{FIG}", ""))
        if out.exists():
            shutil.rmtree(out)
        staging.rename(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if docs is not None:
        docs = Path(docs)
        check_docs_target(docs)
        prefix = Path(os.path.relpath(out.resolve(), docs.resolve().parent)).as_posix() + "/"
        atomic_write_text(docs, body.replace("{FIG}", prefix))
    return out / "index.md"


def constraint_trace(method: str, seed: int, metrics_path: Path) -> list[dict[str, Any]]:
    """The registry rows of one training run's constraint: each logged row that has a
    ``cost_threshold`` (only the safe-Q methods log one), cut to ``_CONSTRAINT_FIELDS``."""
    if not metrics_path.is_file():
        return []
    return [
        {"method": method, "training_seed": seed, **{k: row[k] for k in _CONSTRAINT_FIELDS if k in row}}
        for row in read_jsonl(metrics_path)
        if "cost_threshold" in row
    ]


def _constraint_section(traces: list[dict[str, Any]], staging: Path, plots: Any) -> list[str]:
    """Whether each constrained method's constraint binds: its logged cost estimate, threshold
    and multiplier over training (the registry's ``constraints.jsonl``), figure and table."""
    grouped: dict[tuple[str, int], list[dict[str, Any]]] = defaultdict(list)
    for row in traces:
        grouped[(row["method"], row["training_seed"])].append(row)
    runs = [
        {"method": method, "seed": seed, "rows": sorted(rows, key=lambda r: r.get("step", 0))}
        for (method, seed), rows in sorted(grouped.items())
    ]
    if not runs or plots.constraint_curves(runs, staging / "constraint_curves") is None:
        return []
    lines = [
        "## Constraints of the safe-Q baselines",
        "",
        "Each method's cost critic's estimate of its policy's discounted cost (Q_c) against the "
        "per-step threshold that kappa becomes (`algos/safe_q.py`), and the Lagrange multiplier "
        "where the method has one; last logged values per training seed.",
        "",
        "![constraint curves]({FIG}constraint_curves.png)",
        "",
        "| method | training seed | step | Q_c | threshold | lambda | constraint |",
        "|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        last = run["rows"][-1]
        lam = last.get("lagrangian")
        if last["q_cost"] <= last["cost_threshold"]:
            verdict = "met"
        elif lam is not None and lam > 0:
            verdict = "violated (lambda > 0)"
        else:
            verdict = "violated"
        lines.append(
            f"| {display_name(run['method'])} | {run['seed']} | {last.get('step')} | {last['q_cost']:.3f} "
            f"| {last['cost_threshold']:.3f} | {'–' if lam is None else f'{lam:.3f}'} | {verdict} |"
        )
    return [*lines, ""]


def _paired_lines(episodes: list[dict[str, Any]], methods: list[str]) -> list[str]:
    """FUSION against every other method of the registry, paired by scenario (``compare``)."""
    from fusiondrive.eval.compare import paired_section

    others = [m for m in order_methods(methods, (*TABLE_TWO_ORDER, *TABLE_ONE_ORDER)) if m != "fusion"]
    lines = [
        "## FUSION against every other method, paired by scenario",
        "",
        "Per setting, FUSION (A) and method B on the test scenarios both were evaluated on: each "
        "scenario's outcome averaged over a method's runs (training seeds), the gap A - B is the mean "
        "over scenarios ± its standard error, for these trained models (`fusiondrive compare`, "
        "docs/evaluation.md). Against an ablation, a positive success gap is what the dropped term adds.",
        "",
    ]
    body = paired_section(episodes, "fusion", others) if episodes else []
    if not body:
        return lines + [
            f"No per-episode outcomes in this registry ({EPISODES_JSONL}, written by `study run` and "
            "`study import` since December 2026): rebuilding the registry where its evaluation files "
            "are (`fusiondrive study run SPEC --out DIR`, no job reruns) adds them.",
            "",
        ]
    return lines + body


def _outcome_lines(episodes: list[dict[str, Any]], methods: list[str]) -> list[str]:
    """How every method's episodes ended, per setting and road (``compare.outcome_section``)."""
    from fusiondrive.eval.compare import outcome_section

    body = outcome_section(episodes, order_methods(methods, (*TABLE_TWO_ORDER, *TABLE_ONE_ORDER)))
    if not body:
        return []
    return [
        "## How the episodes ended, per setting and road",
        "",
        "Each method's test episodes pooled over its runs (training seeds): the share that arrived "
        "(success), and of the rest what ended them first: a collision, leaving the road, the step "
        "limit (timeout) or neither (no arrival); \"over the limit\" is the share of episodes with "
        "at least one step above the speed limit (it costs, it does not end an episode).",
        "",
        *body,
    ]


def _study_report(
    rows: list[dict[str, Any]],
    curves: list[dict[str, Any]],
    traces: list[dict[str, Any]],
    episodes: list[dict[str, Any]],
    study: dict[str, Any],
    study_dir: Path,
    staging: Path,
    plots: Any,
) -> str:
    spec = study.get("spec", {})
    combined = combined_cells(rows)
    methods = list(dict.fromkeys(m for m, _ in combined))
    settings = ordered_settings(s for _, s in combined)
    commits = sorted({str(r.get("git_commit")) for r in rows})
    root = commands_root(study_dir)
    commands = [
        *study.get("commands", [f"fusiondrive study run ... --out {study_dir}"]),
        f"fusiondrive report {study_dir}",
    ]
    lines = [
        f"# Results of study `{spec.get('name', study_dir.name)}`",
        "",
        f"{GENERATED_MARKER} from the study's results registry "
        f"(`{RESULTS_JSONL}`, {len(rows)} rows); do not edit by hand. Produced by:",
        "",
        "```",
        *dict.fromkeys(relative_command(c, root) for c in commands),
        "```",
        "",
        f"Code: fusiondrive {', '.join(sorted({str(r.get('package_version')) for r in rows}))}, "
        f"git {', '.join(c[:12] for c in commits)}. Test seeds: "
        f"{min(r['eval_seed_start'] for r in rows)}..{max(r['eval_seed_end'] for r in rows)}.",
        "",
        "Cells: mean ± std over training seeds of each seed's episode mean; † = a single seed, so the std "
        "is over episodes. Bold = best in the row. Definitions: docs/evaluation.md and docs/study.md.",
        "",
    ]
    tables = (
        ("table1", "Table I form: all methods", TABLE_ONE_ORDER, PAPER_SETTINGS, "tab:main_results"),
        (
            "table2",
            "Table II form: FUSION, its ablations, the plain DT and the IDM expert",
            TABLE_TWO_ORDER,
            (*PAPER_SETTINGS, "stress"),
            "tab:ablation",
        ),
        ("table3", "Held-out shifts: all methods", TABLE_ONE_ORDER, SHIFT_SETTINGS, "tab:shifts"),
    )
    for stem, title, preferred, table_settings, label in tables:
        chosen = order_methods(methods, preferred)
        if stem == "table2":
            chosen = [m for m in chosen if m in TABLE_TWO_ORDER or m.startswith("expert:")]
        chosen = [m for m in chosen if any((m, s) in combined for s in table_settings)]
        if not chosen:
            continue
        table_settings = [s for s in table_settings if any((m, s) in combined for m in chosen)]
        table = build_table(combined, chosen, table_settings)
        markdown = to_markdown(table)
        (staging / f"{stem}.md").write_text(markdown)
        (staging / f"{stem}.csv").write_text(to_csv(table))
        (staging / f"{stem}.tex").write_text(to_latex(table, title, label))
        lines += [f"## {title}", "", markdown]
    if "fusion" in methods:
        lines += _paired_lines(episodes, methods)
    lines += _outcome_lines(episodes, methods)
    lines += ["## Safety metrics per road (radar)", ""]
    for setting in settings:
        safety = {m: combined[(m, s)]["safety_per_road"] for (m, s) in combined if s == setting}
        ordered = {m: safety[m] for m in order_methods(list(safety), TABLE_ONE_ORDER)}
        plots.radar(ordered, setting, staging / f"radar_{setting}")
        lines += [f"![radar {setting}]({{FIG}}radar_{setting}.png)", ""]
    if curves and plots.validation_curves(curves, staging / "validation_curves") is not None:
        starts = sorted({int(c["eval_seed_start"]) for c in curves})
        lines += [
            "## Checkpoints on validation seeds",
            "",
            f"Online success at each checkpoint on validation scenario seeds from {starts[0]} (their own "
            "range, never the test seeds); a curve still rising at its last checkpoint means the budget "
            "stops that method early.",
            "",
            "![validation curves]({FIG}validation_curves.png)",
            "",
            "| method | training seed | step | episodes | success | reward | cost |",
            "|---|---|---|---|---|---|---|",
        ]
        for c in sorted(curves, key=lambda c: (c["method"], c["training_seed"], c["step"])):
            lines.append(
                f"| {display_name(c['method'])} | {c['training_seed']} | {c['step']} | {c['episodes']} "
                f"| {c['success_rate']:.2f} | {c['reward']:.2f} | {c['cost']:.2f} |"
            )
        lines.append("")
    lines += _constraint_section(traces, staging, plots)
    lines += [
        "## Budgets and provenance",
        "",
        "| method | training seed | setting | steps | config hash | dataset | episodes | train s | eval s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        train_s = r.get("train_wall_s")
        eval_s = r.get("eval_wall_s")
        lines.append(
            f"| {display_name(r['method'])} | {r.get('training_seed')} | {r['setting']} "
            f"| {r.get('steps') or '–'} "
            f"| {(r.get('config_hash') or '–')[:12]} | {(r.get('dataset_fingerprint') or '–')[:16]} "
            f"| {r['episodes']} | {'–' if train_s is None else f'{train_s:.0f}'} "
            f"| {'–' if eval_s is None else f'{eval_s:.0f}'} |"
        )
    lines.append("")
    return "\n".join(lines)
