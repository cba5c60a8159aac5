"""``dataset info``: full validation of a dataset on disk, and a per-road / per-level summary.

Validation reads every field of every shard (so a damaged chunk anywhere is found), checks
dtypes, shapes, NaN/inf, the episode index and the manifest's checksums, and reports each
problem naming the shard and field. The summary's "safe" episode is one with episodic cost
strictly below the cost limit kappa = 1: a crash alone costs exactly 1, so "<= 1" would count
crashed episodes as safe.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fusiondrive.data import schema
from fusiondrive.data.storage import file_sha256, fingerprint_of, open_shard, read_manifest
from fusiondrive.errors import UserError
from fusiondrive.spec import COST_LIMIT

READ_BLOCK_ROWS = 2048  # validate big fields block by block to bound memory


def _not_finite(block: np.ndarray) -> np.ndarray:
    return ~np.isfinite(block)


def _read_checked(
    h5: Any,
    name: str,
    where: str,
    problems: list[str],
    spec_dtype: np.dtype,
    row_shape: tuple[int, ...] | None,
    rows: int | None,
    nan_allowed: bool = False,
) -> np.ndarray | None:
    """Read one field fully, recording any problem; returns the data for small fields, None for images.
    ``nan_allowed``: NaN is not a problem here (the caller checks it row by row)."""
    label = f"shard {where}, field {name}"
    if name not in h5:
        problems.append(f"{label}: missing")
        return None
    ds = h5[name]
    if spec_dtype == schema.STRING_DTYPE:
        if ds.dtype.kind not in ("O", "S", "U"):
            problems.append(f"{label}: dtype {ds.dtype}, expected strings")
    elif ds.dtype != spec_dtype:
        problems.append(f"{label}: dtype {ds.dtype}, expected {spec_dtype}")
    if row_shape is not None and tuple(ds.shape[1:]) != tuple(row_shape):
        problems.append(f"{label}: row shape {tuple(ds.shape[1:])}, expected {tuple(row_shape)}")
    if rows is not None and ds.shape[0] != rows:
        problems.append(f"{label}: {ds.shape[0]} rows, expected {rows}")
    keep = ds.ndim <= 2 and ds.dtype != np.uint8
    parts = []
    finite = True
    try:
        for first in range(0, ds.shape[0], READ_BLOCK_ROWS):
            block = ds[first : first + READ_BLOCK_ROWS]
            if finite and block.dtype.kind == "f" and (np.isinf if nan_allowed else _not_finite)(block).any():
                problems.append(f"{label}: contains NaN or inf")
                finite = False
            if keep:
                parts.append(block)
    except (OSError, ValueError, RuntimeError) as err:
        problems.append(f"{label}: unreadable ({type(err).__name__}: {err})")
        return None
    if not keep:
        return None
    if not parts:
        return np.zeros((0, *ds.shape[1:]), dtype=ds.dtype)
    return np.concatenate(parts)


def _check_shard(
    directory: Path, entry: dict[str, Any], manifest: dict[str, Any], problems: list[str]
) -> None:
    path = directory / entry["file"]
    name = entry["file"]
    if not path.is_file():
        problems.append(f"shard {name}: missing")
        return
    try:
        h5 = open_shard(path)
    except UserError:
        problems.append(f"shard {name}: cannot be opened (truncated or not an HDF5 file)")
        return
    with h5:
        version = h5.attrs.get("schema_version")
        if version is None or int(version) > schema.SCHEMA_VERSION:
            problems.append(
                f"shard {name}: schema version {version}, this fusiondrive reads <= {schema.SCHEMA_VERSION}"
            )
        episodes: dict[str, np.ndarray | None] = {}
        for field, spec in schema.EPISODE_FIELDS.items():
            if version is not None and int(version) == 1 and field in schema.ADDED_IN_VERSION_2:
                continue  # read as all-IDM (storage.read_episode_column)
            episodes[field] = _read_checked(
                h5,
                f"{schema.EPISODES_GROUP}/{field}",
                name,
                problems,
                spec.dtype,
                spec.shape,
                entry["episodes"],
                nan_allowed=field in schema.DRIVER_PARAM_FIELDS,
            )
        _check_drivers(name, episodes, problems)
        lengths, starts = episodes["lengths"], episodes["starts"]
        steps = int(lengths.sum()) if lengths is not None else None
        if steps is not None and steps != entry["steps"]:
            problems.append(
                f"shard {name}, field episodes/lengths: sums to {steps}, manifest says {entry['steps']}"
            )
        if lengths is not None and starts is not None:
            if (lengths < 1).any():
                problems.append(f"shard {name}, field episodes/lengths: an episode has no steps")
            expected_starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
            if not np.array_equal(starts, expected_starts):
                problems.append(
                    f"shard {name}, field episodes/starts: not back-to-back with episodes/lengths"
                )
        step_data: dict[str, np.ndarray | None] = {}
        for field, spec in schema.STEP_FIELDS.items():
            step_data[field] = _read_checked(h5, field, name, problems, spec.dtype, spec.shape, steps)
        for m in manifest["modalities"]:
            shape = tuple(manifest["obs_shapes"][m])
            _read_checked(h5, f"{schema.OBS_GROUP}/{m}", name, problems, schema.OBS_DTYPES[m], shape, steps)
            _read_checked(
                h5,
                f"{schema.FINAL_OBS_GROUP}/{m}",
                name,
                problems,
                schema.OBS_DTYPES[m],
                shape,
                entry["episodes"],
            )
    if lengths is None or starts is None or any(v is None for v in step_data.values()):
        return
    if len(step_data["rewards"]) != steps:
        return
    last = starts + lengths - 1
    ended = step_data["terminals"] | step_data["timeouts"]
    if not ended[last].all():
        problems.append(
            f"shard {name}, field terminals/timeouts: an episode's last step neither terminates nor times out"
        )
    inner = np.ones(steps, bool)
    inner[last] = False
    if ended[inner].any():
        problems.append(f"shard {name}, field terminals/timeouts: an episode ends before its last step")
    term_sum = step_data["cost_collision"] + step_data["cost_out_of_road"] + step_data["cost_overspeed"]
    if not np.allclose(term_sum, step_data["costs"], atol=1e-4):
        problems.append(f"shard {name}, field costs: not the sum of the three cost terms")
    if episodes["returns"] is not None:
        sums = np.add.reduceat(step_data["rewards"].astype(np.float64), starts)
        if not np.allclose(sums, episodes["returns"], rtol=1e-5, atol=1e-3):
            problems.append(f"shard {name}, field episodes/returns: not the sum of the episode's rewards")
    if episodes["seeds"] is not None and sorted(episodes["seeds"].tolist()) != sorted(
        entry["scenario_seeds"]
    ):
        problems.append(f"shard {name}, field episodes/seeds: differs from the manifest")
    if "sha256" in entry and file_sha256(path) != entry["sha256"]:
        problems.append(
            f"shard {name}: checksum differs from the manifest (the file was modified or damaged)"
        )


def _check_drivers(shard: str, episodes: dict[str, np.ndarray | None], problems: list[str]) -> None:
    """Every episode names its source and driver; IDM episodes have finite driver parameters
    (the others store NaN: no IDM driver drove them)."""
    for field in ("sources", "drivers"):
        values = episodes.get(field)
        if values is not None and any(not str(v).strip() for v in values):
            problems.append(f"shard {shard}, field episodes/{field}: an episode has an empty name")
    sources = episodes.get("sources")  # None in a version-1 shard: every episode is IDM
    for field, spec in schema.DRIVER_PARAM_FIELDS.items():
        values = episodes.get(field)
        if values is None or spec.dtype.kind != "f":
            continue
        nan = np.isnan(values)
        if sources is not None and len(sources) == len(nan):
            nan &= sources == schema.SOURCE_IDM
        if nan.any():
            problems.append(f"shard {shard}, field episodes/{field}: NaN for an episode an IDM driver drove")


def validate_dataset(directory: str | Path) -> list[str]:
    """Every problem found, one line each (empty = valid). A missing/newer manifest raises UserError."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    problems: list[str] = []
    for key in (
        "modalities",
        "obs_shapes",
        "shards",
        "num_episodes",
        "num_steps",
        "scenario_seeds",
        "env_config",
    ):
        if key not in manifest:
            problems.append(f"manifest: missing key {key!r}")
    if problems:
        return problems
    for entry in manifest["shards"]:
        _check_shard(directory, entry, manifest, problems)
    if sum(e["episodes"] for e in manifest["shards"]) != manifest["num_episodes"]:
        problems.append("manifest: num_episodes differs from the shards' episode counts")
    if sum(e["steps"] for e in manifest["shards"]) != manifest["num_steps"]:
        problems.append("manifest: num_steps differs from the shards' step counts")
    if fingerprint_of(manifest["shards"], manifest.get("schema_version", 1)) != manifest.get("fingerprint"):
        problems.append("manifest: fingerprint does not match the shard checksums")
    indices = [i for e in manifest["shards"] for i in e.get("episode_indices", [])]
    if len(set(indices)) != len(indices):
        problems.append("manifest: an episode index appears in two shards (duplicated episodes)")
    return problems


def _group_stats(mask: np.ndarray, table: dict[str, np.ndarray]) -> dict[str, float]:
    lengths = table["lengths"][mask]
    count = int(mask.sum())
    return {
        "episodes": count,
        "steps": int(lengths.sum()),
        "success_rate": float(table["success"][mask].mean()) if count else 0.0,
        "mean_return": float(table["returns"][mask].mean()) if count else 0.0,
        "mean_cost": float(table["costs"][mask].mean()) if count else 0.0,
        "collision_rate": float(table["collision"][mask].mean()) if count else 0.0,
        "out_of_road_rate": float(table["out_of_road"][mask].mean()) if count else 0.0,
        "overspeed_step_fraction": float(table["overspeed_steps"][mask].sum() / max(1, lengths.sum())),
        "safe_fraction": float((table["costs"][mask] < COST_LIMIT).mean()) if count else 0.0,
        "mean_length": float(lengths.mean()) if count else 0.0,
    }


def summarize(dataset: Any) -> dict[str, Any]:
    """Per-road, per-driver-level and per-source (IDM level or named person) statistics of an
    ``OfflineDataset``."""
    table = dataset.episodes
    everything = np.ones(dataset.num_episodes, bool)
    roads = sorted(set(dataset.episode_roads.tolist()))
    levels = sorted(set(dataset.episode_levels.tolist()))
    # Who drove: "idm <level>" or "human <name>" (and any other source an import kept).
    pairs = zip(dataset.episode_sources, dataset.episode_drivers, strict=True)
    drivers = np.array([f"{source} {driver}" for source, driver in pairs], dtype=object)
    return {
        "path": str(dataset.path),
        "fingerprint": dataset.fingerprint,
        "schema_version": dataset.manifest["schema_version"],
        "modalities": list(dataset.modalities),
        "obs_shapes": {m: list(s) for m, s in dataset.obs_shapes.items()},
        "episodes": dataset.num_episodes,
        "steps": dataset.num_steps,
        "shards": len(dataset.shard_files),
        "bytes": int(sum(e.get("bytes", 0) for e in dataset.manifest["shards"])),
        "scenario_seed_range": dataset.manifest.get("scenario_seed_range"),
        "safe_definition": f"episodic cost < {COST_LIMIT:g}",
        "overall": _group_stats(everything, table),
        "by_road": {road: _group_stats(dataset.episode_roads == road, table) for road in roads},
        "by_level": {level: _group_stats(dataset.episode_levels == level, table) for level in levels},
        "by_source": {key: _group_stats(drivers == key, table) for key in sorted(set(drivers.tolist()))},
    }


COLUMNS = (
    ("episodes", "episodes", "{:d}"),
    ("steps", "steps", "{:d}"),
    ("success", "success_rate", "{:.2f}"),
    ("return", "mean_return", "{:.1f}"),
    ("cost", "mean_cost", "{:.2f}"),
    ("collision", "collision_rate", "{:.2f}"),
    ("off-road", "out_of_road_rate", "{:.2f}"),
    ("overspeed", "overspeed_step_fraction", "{:.2f}"),
    ("safe", "safe_fraction", "{:.2f}"),
)


def _table(title: str, rows: dict[str, dict[str, float]]) -> list[str]:
    header = [title] + [name for name, _, _ in COLUMNS]
    body = [[key] + [fmt.format(stats[field]) for _, field, fmt in COLUMNS] for key, stats in rows.items()]
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]
    line = "  ".join(h.ljust(widths[0]) if i == 0 else h.rjust(widths[i]) for i, h in enumerate(header))
    out = [line, "-" * len(line)]
    for row in body:
        out.append("  ".join(c.ljust(widths[0]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(row)))
    return out


def format_summary(summary: dict[str, Any]) -> str:
    shapes = ", ".join(f"{m} {tuple(summary['obs_shapes'][m])}" for m in summary["modalities"])
    lines = [
        f"dataset {summary['path']}  (fingerprint {summary['fingerprint']}, "
        f"schema v{summary['schema_version']})",
        f"{summary['episodes']} episodes, {summary['steps']} steps, {summary['shards']} shards, "
        f"{summary['bytes'] / 1e6:.1f} MB; observations: {shapes}",
        f"scenario seeds {summary['scenario_seed_range'][0]}..{summary['scenario_seed_range'][1]}; "
        f"safe = {summary['safe_definition']}; overspeed = fraction of steps over the speed limit",
        "",
        *_table("road", {**summary["by_road"], "all": summary["overall"]}),
        "",
        *_table("driver level", summary["by_level"]),
        "",
        *_table("source / driver", summary["by_source"]),
    ]
    return "\n".join(lines)


REPAIR_HINT = "re-run the same `fusiondrive collect` command to re-collect it"


def verify_dataset(dataset: Any) -> None:
    """Refuse a damaged dataset before training or export use it (UserError naming shard and field).

    Checks what those read: every floating-point value loaded into RAM is finite, and every shard
    still matches the checksum the manifest recorded (``dataset info`` validates everything).
    """
    path = Path(getattr(dataset, "path", "."))
    manifest = getattr(dataset, "manifest", None) or {}
    entries = manifest.get("shards", [])
    shard_files = [e["file"] for e in entries]

    def checksum_ok(name: str) -> bool:
        entry = next((e for e in entries if e["file"] == name), None)
        return entry is None or "sha256" not in entry or file_sha256(path / name) == entry["sha256"]

    def shard_of(kind: str, row: int) -> str:
        if not shard_files:
            return "?"
        if kind == "episode" and hasattr(dataset, "episode_shard"):
            return shard_files[int(dataset.episode_shard[row])]
        offsets = getattr(dataset, "shard_offsets", None)
        if kind == "step" and offsets is not None:
            return shard_files[int(np.searchsorted(offsets, row, side="right") - 1)]
        return "?"

    fields: list[tuple[str, str, np.ndarray]] = []
    fields += [("step", name, v) for name, v in (getattr(dataset, "steps", None) or {}).items()]
    for m, v in (getattr(dataset, "observations", None) or {}).items():
        fields.append(("step", f"{schema.OBS_GROUP}/{m}", v))
    for m, v in (getattr(dataset, "final_observations", None) or {}).items():
        fields.append(("episode", f"{schema.FINAL_OBS_GROUP}/{m}", v))
    for kind, name, values in fields:
        values = np.asarray(values)
        if values.dtype.kind != "f":
            continue
        finite = np.isfinite(values.reshape(len(values), -1)).all(axis=1) if len(values) else np.ones(0, bool)
        if finite.all():
            continue
        row = int(np.argmin(finite))
        shard = shard_of(kind, row)
        origin = (
            "its checksum matches the manifest, so the collector wrote these values"
            if shard != "?" and checksum_ok(shard)
            else "the shard was damaged after collection"
        )
        raise UserError(
            f"dataset {path} is damaged: shard {shard}, field {name} holds NaN or inf "
            f"({'episode' if kind == 'episode' else 'step'} row {row}; {origin}); {REPAIR_HINT}"
        )
    for name in shard_files:
        shard_path = path / name
        if not shard_path.is_file():
            raise UserError(f"dataset {path} is damaged: shard {name} is missing; {REPAIR_HINT}")
        if not checksum_ok(name):
            raise UserError(
                f"dataset {path} is damaged: shard {name} does not match its checksum in the manifest "
                f"(modified or corrupted after collection); {REPAIR_HINT}"
            )
