"""Shard and manifest I/O: atomic writes, and reads that turn damage into a clear UserError.

A shard holds a few whole episodes (one collector work unit). It is written to a temporary
file in the same directory, flushed to disk, and moved into place with ``os.replace``, so a
reader (or a resumed collection) sees either the complete shard or none. The manifest is
written the same way, last.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from fusiondrive.data import schema
from fusiondrive.errors import UserError

# The one atomic-write implementation lives in fusiondrive.fsio; re-exported for this package.
from fusiondrive.fsio import atomic_path, remove_stale_temp_files, write_json_atomic  # noqa: F401
from fusiondrive.spec import IMAGE_MODALITIES


@dataclass
class EpisodeRecord:
    """One episode in memory, as the collector produces it and the writer stores it."""

    observations: dict[str, np.ndarray]  # modality -> [T, ...]
    final_observation: dict[str, np.ndarray]  # modality -> [...], the obs after the last step
    steps: dict[str, np.ndarray]  # every schema.STEP_FIELDS name -> [T, ...]
    info: dict[str, Any] = field(default_factory=dict)  # EPISODE_FIELDS except starts/lengths/returns/costs

    @property
    def length(self) -> int:
        return int(len(self.steps["rewards"]))


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _create(group: h5py.Group, name: str, data: np.ndarray, *, image: bool) -> None:
    rows = max(1, len(data))
    if data.dtype == object:
        group.create_dataset(name, data=data.astype(str).astype(object), dtype=h5py.string_dtype())
    elif image:
        chunks = (min(schema.BEV_CHUNK_STEPS, rows), *data.shape[1:])
        group.create_dataset(
            name,
            data=data,
            chunks=chunks,
            compression=schema.BEV_COMPRESSION,
            compression_opts=schema.BEV_COMPRESSION_LEVEL,
        )
    else:
        chunks = (min(schema.VECTOR_CHUNK_STEPS, rows), *data.shape[1:])
        group.create_dataset(name, data=data, chunks=chunks, compression=schema.VECTOR_COMPRESSION)


def write_shard(path: Path, episodes: list[EpisodeRecord], metadata: dict[str, Any]) -> None:
    """Write ``episodes`` (back to back) as one shard, atomically. ``metadata`` goes into a JSON attr."""
    if not episodes:
        raise ValueError("a shard holds at least one episode")
    modalities = tuple(episodes[0].observations)
    lengths = np.array([ep.length for ep in episodes], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as h5:
        h5.attrs["format"] = schema.FORMAT_NAME
        h5.attrs["schema_version"] = schema.SCHEMA_VERSION
        h5.attrs["metadata"] = json.dumps(metadata, sort_keys=True)
        obs_group = h5.create_group(schema.OBS_GROUP)
        final_group = h5.create_group(schema.FINAL_OBS_GROUP)
        for m in modalities:
            dtype = schema.OBS_DTYPES[m]
            stacked = np.concatenate([np.asarray(ep.observations[m], dtype=dtype) for ep in episodes])
            _create(obs_group, m, stacked, image=m in IMAGE_MODALITIES)
            finals = np.stack([np.asarray(ep.final_observation[m], dtype=dtype) for ep in episodes])
            _create(final_group, m, finals, image=m in IMAGE_MODALITIES)
        for name, spec in schema.STEP_FIELDS.items():
            stacked = np.concatenate([np.asarray(ep.steps[name], dtype=spec.dtype) for ep in episodes])
            _create(h5, name, stacked, image=False)
        ep_group = h5.create_group(schema.EPISODES_GROUP)
        columns: dict[str, np.ndarray] = {
            "starts": starts,
            "lengths": lengths,
            "returns": np.array([np.sum(ep.steps["rewards"], dtype=np.float64) for ep in episodes]),
            "costs": np.array([np.sum(ep.steps["costs"], dtype=np.float64) for ep in episodes]),
        }
        for name, spec in schema.EPISODE_FIELDS.items():
            if name not in columns:
                columns[name] = np.array([ep.info[name] for ep in episodes], dtype=spec.dtype)
            _create(ep_group, name, columns[name], image=False)


def _shard_error(path: Path, what: str, err: BaseException | str) -> UserError:
    detail = err if isinstance(err, str) else f"{type(err).__name__}: {err}"
    return UserError(
        f"shard {path.name} of dataset {path.parent} is damaged ({what}: {detail}); "
        "re-run the same `fusiondrive collect` command to re-collect it"
    )


def open_shard(path: Path) -> h5py.File:
    """Open a shard read-only; a truncated or non-HDF5 file -> UserError naming the shard."""
    path = Path(path)
    if not path.is_file():
        raise UserError(
            f"shard {path.name} listed in the manifest is missing from {path.parent}; "
            "re-run the collection command to restore it"
        )
    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        raise _shard_error(path, "file cannot be opened", err) from err
    return h5


def read_field(h5: h5py.File, path: Path, name: str, selection: Any = ()) -> np.ndarray:
    """Read ``h5[name][selection]``; a missing field or bad chunk -> UserError naming shard and field."""
    if name not in h5:
        raise _shard_error(Path(path), f"field {name}", "missing")
    try:
        data = h5[name][selection]
    except (OSError, ValueError, RuntimeError) as err:
        raise _shard_error(Path(path), f"field {name}", err) from err
    if isinstance(data, np.ndarray) and data.dtype == object:
        data = np.array([v.decode() if isinstance(v, bytes) else str(v) for v in data], dtype=object)
    return data


def read_episode_column(h5: h5py.File, path: Path, name: str) -> np.ndarray:
    """``episodes/<name>`` of a shard. A version-1 shard has no sources/drivers: every one of its
    episodes was driven by an IDM driver, whose name is its level."""
    key = f"{schema.EPISODES_GROUP}/{name}"
    if key not in h5 and name in schema.ADDED_IN_VERSION_2 and int(h5.attrs.get("schema_version", 0)) == 1:
        levels = read_field(h5, path, f"{schema.EPISODES_GROUP}/levels")
        if name == "sources":
            return np.full(len(levels), schema.SOURCE_IDM, dtype=object)
        return levels
    return read_field(h5, path, key)


def read_shard(path: Path, modalities: tuple[str, ...] | None = None) -> list[EpisodeRecord]:
    """The episodes of one shard, whole (the inverse of ``write_shard``); only ``modalities``
    (default: all the shard has) are read."""
    path = Path(path)
    with open_shard(path) as h5:
        shard_metadata(h5, path)
        table = {name: read_episode_column(h5, path, name) for name in schema.EPISODE_FIELDS}
        if modalities is None:
            modalities = tuple(m for m in schema.OBS_DTYPES if f"{schema.OBS_GROUP}/{m}" in h5)
        observations = {m: read_field(h5, path, f"{schema.OBS_GROUP}/{m}") for m in modalities}
        finals = {m: read_field(h5, path, f"{schema.FINAL_OBS_GROUP}/{m}") for m in modalities}
        steps = {name: read_field(h5, path, name) for name in schema.STEP_FIELDS}
    episodes = []
    computed = ("starts", "lengths", "returns", "costs")  # write_shard derives these from the steps
    for e, (start, length) in enumerate(zip(table["starts"], table["lengths"], strict=True)):
        rows = slice(int(start), int(start + length))
        episodes.append(
            EpisodeRecord(
                observations={m: v[rows] for m, v in observations.items()},
                final_observation={m: v[e] for m, v in finals.items()},
                steps={name: v[rows] for name, v in steps.items()},
                info={name: v[e] for name, v in table.items() if name not in computed},
            )
        )
    return episodes


def shard_metadata(h5: h5py.File, path: Path) -> dict[str, Any]:
    version = h5.attrs.get("schema_version")
    if version is None or h5.attrs.get("format") != schema.FORMAT_NAME:
        raise _shard_error(Path(path), "attributes", "not a fusiondrive shard")
    if int(version) > schema.SCHEMA_VERSION:
        raise newer_schema_error(Path(path), int(version))
    try:
        return json.loads(h5.attrs["metadata"])
    except (KeyError, ValueError) as err:
        raise _shard_error(Path(path), "metadata", err) from err


def newer_schema_error(where: Path, version: int) -> UserError:
    return UserError(
        f"{where} uses dataset schema version {version}, newer than this fusiondrive supports "
        f"({schema.SCHEMA_VERSION}); upgrade fusiondrive to read it"
    )


def read_episode_fields(directory: Path, fields: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Only the named per-episode fields (``episodes/<field>``) of a dataset, concatenated over
    its shards in manifest order: the episode table without loading any step data."""
    directory = Path(directory)
    parts: dict[str, list[np.ndarray]] = {f: [] for f in fields}
    for entry in read_manifest(directory)["shards"]:
        path = directory / entry["file"]
        with open_shard(path) as h5:
            for name in fields:
                parts[name].append(read_episode_column(h5, path, name))
    return {name: np.concatenate(chunks) for name, chunks in parts.items()}


def read_manifest(directory: Path) -> dict[str, Any]:
    """Load and check ``manifest.json``: exists, parses, right format, not a newer schema."""
    directory = Path(directory)
    if not directory.exists():
        raise UserError(f"dataset directory {directory} does not exist; create it with `fusiondrive collect`")
    if not directory.is_dir():
        raise UserError(
            f"{directory} is a file, not a dataset directory; pass the directory `collect --out` made"
        )
    manifest_path = directory / schema.MANIFEST_NAME
    if not manifest_path.is_file():
        hint = (
            "an unfinished collection: re-run the same `fusiondrive collect` (or `drive`) command "
            "to finish it"
            if (directory / schema.COLLECTION_SPEC_NAME).exists()
            else "not a dataset made by `fusiondrive collect`"
        )
        raise UserError(f"{directory} has no {schema.MANIFEST_NAME} ({hint})")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as err:
        raise UserError(f"{manifest_path} is not valid JSON ({err}); re-run the collection") from err
    if not isinstance(manifest, dict) or manifest.get("format") != schema.FORMAT_NAME:
        raise UserError(f"{manifest_path} is not a fusiondrive dataset manifest")
    version = manifest.get("schema_version")
    if not isinstance(version, int):
        raise UserError(
            f"{manifest_path} has no integer schema_version; it is damaged, re-run the collection"
        )
    if version > schema.SCHEMA_VERSION:
        raise newer_schema_error(manifest_path, version)
    return manifest


def package_versions() -> dict[str, str]:
    """Versions of the packages that determine a dataset's content, for the metadata record."""
    from importlib import metadata

    versions = {}
    for name in ("fusiondrive", "metadrive-simulator", "numpy", "h5py", "gymnasium"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def shard_summary(path: Path) -> dict[str, Any]:
    """The manifest entry of one finished shard (read back from disk, so it describes what is there)."""
    path = Path(path)
    with open_shard(path) as h5:
        metadata = shard_metadata(h5, path)
        lengths = read_field(h5, path, f"{schema.EPISODES_GROUP}/lengths")
        seeds = read_field(h5, path, f"{schema.EPISODES_GROUP}/seeds")
        indices = read_field(h5, path, f"{schema.EPISODES_GROUP}/index")
        modalities = [m for m in schema.OBS_DTYPES if f"{schema.OBS_GROUP}/{m}" in h5]
        obs_shapes = {m: list(h5[f"{schema.OBS_GROUP}/{m}"].shape[1:]) for m in modalities}
    return {
        "file": path.name,
        "sha256": file_sha256(path),
        "bytes": path.stat().st_size,
        "episodes": int(len(lengths)),
        "steps": int(lengths.sum()),
        "episode_indices": [int(i) for i in indices],
        "scenario_seeds": [int(s) for s in seeds],
        "modalities": modalities,
        "obs_shapes": obs_shapes,
        "unit": metadata.get("unit"),
    }


def fingerprint_of(shards: list[dict[str, Any]], schema_version: int = schema.SCHEMA_VERSION) -> str:
    """Content fingerprint of a dataset: the schema version and every shard's checksum, in order."""
    digest = hashlib.sha256(f"{schema.FORMAT_NAME}/{schema_version}".encode())
    for entry in shards:
        digest.update(f"{entry['file']}:{entry['sha256']}".encode())
    return digest.hexdigest()[:16]


def write_manifest(
    directory: Path,
    *,
    dataset_id: str,
    env_config: dict[str, Any],
    collection: dict[str, Any],
    created_by: str,
    shard_files: list[Path] | None = None,
) -> dict[str, Any]:
    """Describe every shard in ``directory``; write ``manifest.json`` atomically (a collection's last act)."""
    directory = Path(directory)
    files = sorted(shard_files) if shard_files is not None else sorted(directory.glob(schema.SHARD_GLOB))
    if not files:
        raise ValueError(f"no shards in {directory}")
    shards = [shard_summary(f) for f in files]
    modalities = shards[0]["modalities"]
    obs_shapes = shards[0]["obs_shapes"]
    for entry in shards[1:]:
        if entry["modalities"] != modalities or entry["obs_shapes"] != obs_shapes:
            raise UserError(
                f"shard {entry['file']} has observations {entry['obs_shapes']}, other shards "
                f"{obs_shapes}; the directory mixes datasets, collect into a new directory"
            )
    seeds = sorted(s for entry in shards for s in entry["scenario_seeds"])
    indices = sorted(i for entry in shards for i in entry["episode_indices"])
    if len(set(indices)) != len(indices):
        raise UserError(f"{directory} holds duplicated episodes; collect into a new directory")
    manifest = {
        "format": schema.FORMAT_NAME,
        "schema_version": schema.SCHEMA_VERSION,
        "dataset_id": dataset_id,
        "fingerprint": fingerprint_of(shards),
        "created_by": created_by,
        "package_versions": package_versions(),
        "env_config": env_config,
        "collection": collection,
        "modalities": modalities,
        "obs_shapes": obs_shapes,
        "num_episodes": len(indices),
        "num_steps": int(sum(entry["steps"] for entry in shards)),
        "scenario_seeds": seeds,
        "scenario_seed_range": [seeds[0], seeds[-1]],
        "shards": [
            {k: v for k, v in entry.items() if k not in ("modalities", "obs_shapes")} for entry in shards
        ],
    }
    write_json_atomic(directory / schema.MANIFEST_NAME, manifest)
    return manifest
