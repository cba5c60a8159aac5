"""Writing a study's results registry from its finished jobs, and ``study import``.

``write_results`` turns every finished evaluation into one registry row (its metrics and
their provenance: the weights' fingerprint, config hash, preset, steps, the training job and
its wall time), every checkpoint evaluation into a curve point and every constrained run's
log into its constraint trace. ``import_evaluations`` builds a registry from evaluations run
by hand and from other studies' registries. The registry's format and the report built from
it belong to ``fusiondrive.eval.registry``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError
from fusiondrive.eval.registry import (
    CONSTRAINTS_JSONL,
    CURVES_JSONL,
    EPISODES_JSONL,
    RESULTS_JSONL,
    STUDY_FILE,
    read_jsonl,
    recorded_command,
    write_jsonl,
    write_registry,
)
from fusiondrive.pipeline.jobs import JobStatus, git_commit, inputs_hash
from fusiondrive.pipeline.plan import Job
from fusiondrive.spec import METRICS_FILE, RUN_FILE

# The provenance columns of every registry row, in their column order (registry.registry_row
# adds them after the evaluation's own columns); a study job or an import fills what it knows.
PROVENANCE_KEYS = (
    "git_commit",
    "job",
    "eval_file",
    "recorded_at",
    "weights_fingerprint",
    "config_hash",
    "preset",
    "steps",
    "overrides",
    "train_job",
    "train_wall_s",
    "data_variant",
    "dataset_episodes",
)


def provenance(**known: Any) -> dict[str, Any]:
    unknown = set(known) - set(PROVENANCE_KEYS)
    if unknown:
        raise ValueError(f"not provenance columns: {sorted(unknown)}")
    return {key: known.get(key) for key in PROVENANCE_KEYS}


# ============================================================================================
# a study's registry


def write_results(
    out: Path,
    jobs: list[Job],
    statuses: dict[str, JobStatus],
    plan: list[Job],
    methods: list[str] | None = None,
) -> int:
    """The registry from the finished jobs; with ``methods`` (``run_study(methods=...)``) only
    those methods' rows, curves and traces are rebuilt and the other methods' are kept."""
    from fusiondrive.eval.evaluate import load_evaluation
    from fusiondrive.eval.registry import constraint_trace, registry_row

    commit = git_commit()
    by_id = {j.id: j for j in jobs}
    sizes = _dataset_sizes(jobs, statuses)
    rows, curves, traces = [], [], []
    for job in jobs:
        status = statuses[job.id]
        if job.kind == "train" and status.status == "done":
            p = job.params
            traces += constraint_trace(p["method"], p["seed"], Path(p["run_dir"]) / METRICS_FILE)
        if job.kind not in ("evaluate", "curve") or status.status != "done":
            continue
        evaluation = load_evaluation(status.state["output"]["eval_file"])
        if job.kind == "curve":
            curves.append(_curve_point(job, evaluation))
            continue
        known = _row_provenance(job, status, statuses, by_id, commit)
        known["dataset_episodes"] = sizes.get(known["data_variant"])
        rows.append(registry_row(evaluation, job.params["setting"], known))
    if methods is not None:
        # An ensemble's rows (<algorithm>-ensemble[-<rule>]) belong to their algorithm.
        kept = [r for r in read_jsonl(out / RESULTS_JSONL) if r.get("algorithm", r["method"]) not in methods]
        order = {j.id: i for i, j in enumerate(plan)}
        rows = sorted(kept + rows, key=lambda r: order.get(r.get("job"), len(order)))
        curves += [c for c in read_jsonl(out / CURVES_JSONL) if c["method"] not in methods]
        traces = [t for t in read_jsonl(out / CONSTRAINTS_JSONL) if t["method"] not in methods] + traces
    write_registry(out, rows)
    write_jsonl(
        out / CURVES_JSONL, sorted(curves, key=lambda c: (c["method"], c["training_seed"], c["step"]))
    )
    write_jsonl(out / CONSTRAINTS_JSONL, sorted(traces, key=lambda t: (t["method"], t["training_seed"])))
    return len(rows)


def _dataset_sizes(jobs: list[Job], statuses: dict[str, JobStatus]) -> dict[str, int | None]:
    """Episodes in each data variant's dataset, read from its manifest: the registry's
    ``dataset_episodes``, which a curve over dataset sizes (``report --size-curve``) plots against."""
    sizes: dict[str, int | None] = {}
    for job in jobs:
        if job.kind in ("collect", "dataset") and statuses[job.id].status == "done":
            sizes[job.id.split(".", 1)[1]] = manifest_episodes(statuses[job.id].state["output"]["path"])
    return sizes


def manifest_episodes(dataset_dir: str | Path | None) -> int | None:
    """The number of episodes in a dataset directory, or None when it is not there to read (a
    registry row then records no size rather than failing on provenance)."""
    from fusiondrive.data.storage import read_manifest

    if dataset_dir is None:
        return None
    try:
        return int(read_manifest(Path(dataset_dir))["num_episodes"])
    except UserError:
        return None


def _curve_point(job: Job, evaluation: dict[str, Any]) -> dict[str, Any]:
    overall = evaluation["aggregates"]["overall"]
    seeds = evaluation["config"]["seeds"]
    return {
        "method": job.params["method"],
        "training_seed": job.params["training_seed"],
        "step": job.params["step"],
        "episodes": overall["episodes"],
        "success_rate": overall["success_rate"]["mean"],
        "reward": overall["reward"]["mean"],
        "cost": overall["cost"]["mean"],
        "eval_seed_start": seeds[0],
        "eval_seed_end": seeds[-1],
    }


def _row_provenance(
    job: Job,
    status: JobStatus,
    statuses: dict[str, JobStatus],
    by_id: dict[str, Job],
    commit: str | None,
) -> dict[str, Any]:
    """Where an evaluation row came from: its job, and the training job behind the weights."""
    dep = statuses[job.deps[0]]
    dep_job = by_id[job.deps[0]]
    if dep_job.kind == "calibrate":  # provenance of the weights: the run's training job
        dep = statuses[dep_job.deps[0]]
        dep_job = by_id[dep_job.deps[0]]
    known = provenance(
        git_commit=status.state["output"].get("git_commit", commit),  # when it was evaluated
        job=job.id,
        eval_file=status.state["output"]["eval_file"],
        recorded_at=status.state.get("finished"),
    )
    if len(job.deps) > 1:  # an ensemble of runs: its members' weights are in its member_runs
        known.update(train_job=",".join(job.deps), data_variant=dep_job.params["variant"])
    elif dep_job.kind == "train":
        known.update(
            weights_fingerprint=dep.state["output"]["checkpoint_fingerprint"],
            config_hash=dep_job.params["config_hash"],
            preset=dep_job.params["preset"],
            steps=dep_job.params["steps"],
            overrides=json.dumps(dep_job.params["overrides"], sort_keys=True),
            train_job=dep_job.id,
            train_wall_s=dep.state.get("seconds"),
            data_variant=dep_job.params["variant"],
        )
    else:
        known["data_variant"] = dep_job.id.split(".", 1)[1]
    return known


# ============================================================================================
# study import


def import_evaluations(
    inputs: list[str],
    out: str | Path,
    name: str | None = None,
    method_from_run: bool = False,
    methods: list[str] | None = None,
) -> int:
    """A registry from evaluations run by hand (``fusiondrive evaluate``), for ``report DIR``.

    ``inputs`` are evaluation JSON files, directories holding them, or study directories. Each
    evaluation becomes one registry row with its own provenance (its command, the run's preset,
    steps and config from ``run.json``). A study directory contributes its registry's rows as
    they are (provenance included) and its commands; ``methods`` keeps only those methods' rows
    of the study directories. Two rows for one (method, training seed, setting) are refused.
    ``out`` must be new or a previous import: nothing else is overwritten. With
    ``method_from_run`` a run's rows are named after its directory instead of its algorithm
    (variants of one algorithm trained with different ``--set``, e.g. a ladder); runs named
    ``NAME-s<training seed>`` pool as the seeds of ``NAME``. Returns the number of rows.
    """
    out = Path(out)
    _check_import_out(out)
    files, studies = _import_inputs(inputs, out)
    if methods is not None and not studies:
        raise UserError("--methods selects rows of study directories, and no input is one")
    if not files and not studies:
        raise UserError("no evaluation JSON files among the inputs")
    rows, sources, commands = _study_rows(studies, methods)
    known_episodes = [e for study_dir in studies for e in read_jsonl(study_dir / EPISODES_JSONL)]
    commit = git_commit()
    for path in files:
        row, row_commands = _evaluation_row(path, commit, method_from_run)
        rows.append(row)
        sources.append(str(path))
        commands.extend(row_commands)
    _refuse_duplicate_rows(rows, sources)
    out.mkdir(parents=True, exist_ok=True)
    write_registry(out, rows, known_episodes)
    write_jsonl(out / CURVES_JSONL, [])
    write_jsonl(out / CONSTRAINTS_JSONL, [])
    command = (
        f"fusiondrive study import {' '.join(inputs)} --out {out}"
        + (" --method-from-run" if method_from_run else "")
        + (f" --methods {','.join(methods)}" if methods is not None else "")
    )
    study = {
        "imported": True,
        "spec": {"name": name or out.name},
        "commands": [
            *dict.fromkeys(recorded_command(c, out) for c in commands),
            recorded_command(command, out),
        ],
    }
    from fusiondrive.fsio import write_json_atomic

    write_json_atomic(out / STUDY_FILE, study)
    return len(rows)


def _check_import_out(out: Path) -> None:
    if out.exists() and any(out.iterdir()):
        marker = out / STUDY_FILE
        previous = json.loads(marker.read_text()) if marker.is_file() else {}
        if previous.get("imported") is not True:
            raise UserError(f"--out {out} exists and is not an imported registry; choose a new directory")


def _import_inputs(inputs: list[str], out: Path) -> tuple[list[Path], list[Path]]:
    """The inputs sorted into evaluation files and study directories."""
    from fusiondrive.eval.registry import is_study_dir

    files: list[Path] = []
    studies: list[Path] = []
    for item in inputs:
        path = Path(item)
        if is_study_dir(path):
            if path.resolve() == out.resolve():
                raise UserError(f"{path} is --out itself; import from another study directory")
            if not (path / RESULTS_JSONL).is_file():
                raise UserError(f"study {path} has no {RESULTS_JSONL} yet; finish it with `study run`")
            studies.append(path)
        elif path.is_dir():
            files.extend(sorted(p for p in path.glob("*.json") if not p.name.startswith(".")))
        elif path.is_file():
            files.append(path)
        else:
            raise UserError(
                f"{path} does not exist; pass evaluation JSON files, directories of them or study directories"
            )
    return files, studies


def _study_rows(
    studies: list[Path], methods: list[str] | None
) -> tuple[list[dict[str, Any]], list[str], list[str]]:
    """The study directories' rows (only ``methods``' if given), where each came from, and
    the studies' commands."""
    rows: list[dict[str, Any]] = []
    sources: list[str] = []  # where each row came from, for the duplicate check
    commands: list[str] = []
    registries = {study_dir: read_jsonl(study_dir / RESULTS_JSONL) for study_dir in studies}
    if methods is not None:
        present = {r["method"] for study_rows in registries.values() for r in study_rows}
        missing = [m for m in methods if m not in present]
        if missing:
            raise UserError(f"--methods: no study among the inputs has rows of {missing[0]}")
    for study_dir, study_rows in registries.items():
        picked = [r for r in study_rows if methods is None or r["method"] in methods]
        rows.extend(picked)
        sources.extend(f"study {study_dir}" for _ in picked)
        commands.extend(json.loads((study_dir / STUDY_FILE).read_text()).get("commands", []))
    return rows, sources, commands


def _evaluation_row(
    path: Path, commit: str | None, method_from_run: bool
) -> tuple[dict[str, Any], list[str]]:
    """One hand-run evaluation's registry row and the commands that produced it."""
    from fusiondrive.algos import runs
    from fusiondrive.eval.evaluate import load_evaluation
    from fusiondrive.eval.registry import registry_row

    evaluation = load_evaluation(path)
    config = evaluation["config"]
    commands: list[str] = []
    known = provenance(
        git_commit=commit,
        eval_file=str(path.resolve()),
        weights_fingerprint=config.get("checkpoint_fingerprint"),
        dataset_episodes=manifest_episodes(config.get("dataset_dir")),
    )
    run_dir = config.get("run_dir")
    if run_dir and (Path(run_dir) / RUN_FILE).is_file():
        info = runs.read_run_info(Path(run_dir))
        known.update(
            preset=info.preset,
            steps=int(info.config.get("steps", 0)) or None,
            config_hash=inputs_hash(info.config),
        )
        commands.extend(run_commands(Path(run_dir), info))
    for member in config.get("member_runs") or []:  # an ensemble of runs: each member's commands
        member_dir = Path(member["run_dir"])
        if (member_dir / RUN_FILE).is_file():
            commands.extend(run_commands(member_dir, runs.read_run_info(member_dir)))
    if config.get("calibration"):
        commands.append(str(config["calibration"]["command"]))
    commands.append(config["command"])
    row = registry_row(evaluation, config["setting"], known)
    if method_from_run and run_dir:
        # Runs NAME-s<seed> of one variant pool as its training seeds.
        label = Path(run_dir).name
        suffix = f"-s{config.get('training_seed')}"
        label = label[: -len(suffix)] if label.endswith(suffix) and len(label) > len(suffix) else label
        row["algorithm"], row["method"] = row["method"], label
    return row, commands


def run_commands(run_dir: Path, info: Any) -> list[str]:
    """The collection and training commands behind a run, rebuilt from what it recorded: the
    dataset manifest's ``created_by`` and ``fusiondrive train`` with every config value that
    differs from the preset as ``--set``."""
    from fusiondrive.algos.presets import build_config, config_to_dict
    from fusiondrive.algos.registry import get_algorithm

    commands = []
    manifest = Path(info.dataset_path) / "manifest.json"
    if manifest.is_file():
        created_by = json.loads(manifest.read_text()).get("created_by")
        if created_by:
            commands.append(str(created_by))
    preset_config = config_to_dict(build_config(get_algorithm(info.algo), info.preset))
    sets = [
        f"--set {key}={json.dumps(value) if not isinstance(value, str) else value}"
        for key, value in info.config.items()
        if key != "steps" and preset_config.get(key) != value
    ]
    steps = int(info.config.get("steps", 0))
    parts = [
        f"fusiondrive train {info.algo} --data {info.dataset_path} --out {run_dir} --preset {info.preset}",
        f"--seed {info.seed} --threads 1",
        *([f"--steps {steps}"] if steps != preset_config.get("steps") else []),
        *sets,
    ]
    commands.append(" ".join(parts))
    return commands


def _refuse_duplicate_rows(rows: list[dict[str, Any]], sources: list[str]) -> None:
    seen: dict[tuple[Any, Any, Any], str] = {}
    for row, source in zip(rows, sources, strict=True):
        key = (row["method"], row.get("training_seed"), row["setting"])
        if key in seen:
            raise UserError(
                f"two rows for {key[0]} seed {key[1]} {key[2]}: {seen[key]} and {source}; "
                "leave one out (--methods selects a study's rows)"
            )
        seen[key] = source
