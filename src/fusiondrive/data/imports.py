"""``dataset import``: trajectories from a DSRL-layout HDF5 file or a Minari dataset become a dataset.

The inverse of ``dataset export``: a file that export wrote carries the episode table, the
source manifest and its shard layout, and importing it rebuilds byte-identical shards (the same
fingerprint). Trajectories from elsewhere must bring the same fields (docs/data.md, "Import"):
observations in fusiondrive's layout, actions in [-1, 1], every cost term, the env config and the
episode table. The first field that does not fit is refused with a one-line error naming it;
nothing is reshaped, renamed or made up.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from fusiondrive import locks
from fusiondrive.data import schema
from fusiondrive.data.export import (
    DSRL_EPISODES_GROUP,
    DSRL_MANIFEST_KEY,
    DSRL_SHARDS_KEY,
    FORMATS,
    MINARI_EPISODE_PREFIX,
    MINARI_EXTRA_HINT,
    MINARI_METADATA_KEY,
)
from fusiondrive.data.info import validate_dataset
from fusiondrive.data.storage import EpisodeRecord, file_sha256, write_manifest, write_shard
from fusiondrive.errors import UserError
from fusiondrive.fsio import write_errors
from fusiondrive.spec import IMAGE_MODALITIES, VECTOR_MODALITIES

IMPORT_EPISODES_PER_SHARD = 8  # when the source does not say how its episodes were sharded
SHARD_NAME = re.compile(r"unit-\d{5}\.h5")
# Episode-table fields the writer computes from the steps, so a source need not carry them.
COMPUTED_EPISODE_FIELDS = ("starts", "returns", "costs")
# Minari infos hold one entry per observation (reset first): step t's value is at t + 1.
INFO_STEP_FIELDS = ("costs", "cost_collision", "cost_out_of_road", "cost_overspeed", "speed_kph")
COST_TERMS = ("cost_collision", "cost_out_of_road", "cost_overspeed")
ACTION_TOLERANCE = 1e-6


def native_obs_shapes() -> dict[str, tuple[int, ...]]:
    """The observation shapes ``SafeDriveEnv`` produces, per modality."""
    from fusiondrive.envs import BEV_SHAPE, LIDAR_BEAMS, STATE_DIM
    from fusiondrive.spec import LEADER_DIM, ROUTE_DIM, TRAFFIC_DIM

    return {
        "state": (STATE_DIM,),
        "lidar": (LIDAR_BEAMS,),
        "leader": (LEADER_DIM,),
        "traffic": (TRAFFIC_DIM,),
        "route": (ROUTE_DIM,),
        "bev": tuple(BEV_SHAPE),
    }


def _misfit(source: Path, field: str, problem: str) -> UserError:
    return UserError(f"cannot import {source}: {field} {problem}")


@dataclass
class Source:
    """A checked import source: everything but the per-episode rows, which ``episodes`` streams."""

    path: Path
    fmt: str
    modalities: tuple[str, ...]
    obs_shapes: dict[str, tuple[int, ...]]
    env_config: dict[str, Any]
    table: dict[str, np.ndarray]  # EPISODE_FIELDS minus the computed ones, one row per episode
    lengths: np.ndarray
    manifest: dict[str, Any] | None  # the exported dataset's manifest, when export wrote the source
    shards: list[dict[str, Any]] | None  # its shard layout (file, episodes, metadata), likewise
    reader: Any  # yields EpisodeRecords for a range of episodes

    @property
    def num_episodes(self) -> int:
        return len(self.lengths)


# ------------------------------------------------------------------------------------------
# checks shared by both formats


def _check_layout(
    source: Path, modalities: list[str], shapes: dict[str, tuple[int, ...]], field: str
) -> None:
    native = native_obs_shapes()
    order = [m for m in (*VECTOR_MODALITIES, *IMAGE_MODALITIES) if m in modalities]
    unknown = [m for m in modalities if m not in native]
    if unknown or not modalities or list(modalities) != order:
        raise _misfit(
            source,
            field,
            f"has modalities {list(modalities)}; fusiondrive's are a non-empty ordered subset of "
            f"{list(native)} (observations in another layout are refused, not reshaped)",
        )
    for m in modalities:
        if tuple(shapes[m]) != native[m]:
            raise _misfit(
                source,
                field,
                f"gives {m} the shape {tuple(shapes[m])}; fusiondrive's {m} is {native[m]} "
                "(observations in another layout are refused, not reshaped)",
            )


def _check_env_config(
    source: Path, env_config: Any, modalities: tuple[str, ...], field: str
) -> dict[str, Any]:
    from fusiondrive.envs import EnvConfig

    if env_config is None:
        raise _misfit(
            source, field, "is missing (the env config the episodes were driven in: EnvConfig.to_dict())"
        )
    try:
        config = EnvConfig.from_dict(env_config)
    except UserError as err:
        raise _misfit(source, field, f"is not a valid env config ({err})") from err
    if tuple(config.modalities) != modalities:
        raise _misfit(
            source, field, f"lists modalities {list(config.modalities)}, the observations {list(modalities)}"
        )
    return dict(env_config)  # as the source has it: checked, not rewritten


def _steps_array(source: Path, name: str, values: Any, rows: int) -> np.ndarray:
    spec = schema.STEP_FIELDS[name]
    data = np.asarray(values)
    if data.shape != (rows, *spec.shape):
        raise _misfit(source, f"field {name}", f"has shape {data.shape}, expected {(rows, *spec.shape)}")
    if spec.dtype == np.dtype(bool):
        if data.dtype != bool and not np.isin(data, (0, 1)).all():
            raise _misfit(source, f"field {name}", "holds values other than true/false")
        return data.astype(bool)
    if data.dtype.kind not in "fiu":
        raise _misfit(source, f"field {name}", f"has dtype {data.dtype}, expected numbers")
    data = data.astype(spec.dtype)
    if not np.isfinite(data).all():
        raise _misfit(source, f"field {name}", "holds NaN or inf")
    if name == "actions" and (np.abs(data) > 1.0 + ACTION_TOLERANCE).any():
        raise _misfit(
            source,
            "action range:",
            f"actions reach {float(np.abs(data).max()):.3g}; "
            "fusiondrive's actions (steering, throttle) are in [-1, 1]",
        )
    return data


def _check_steps(source: Path, steps: dict[str, np.ndarray], lengths: np.ndarray) -> None:
    """Whole-source consistency: the cost terms add up and episodes end where the table says."""
    total = sum(steps[name].astype(np.float64) for name in COST_TERMS)
    if not np.allclose(total, steps["costs"], atol=1e-4):
        raise _misfit(source, "field costs", f"is not the sum of {', '.join(COST_TERMS)}")
    last = np.cumsum(lengths) - 1
    ended = steps["terminals"] | steps["timeouts"]
    expected = np.zeros(len(ended), bool)
    expected[last] = True
    if not np.array_equal(ended, expected):
        raise _misfit(source, "fields terminals/timeouts", "do not end each episode exactly at its last step")


def _episode_table(
    source: Path, columns: dict[str, Any], where: str
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    table: dict[str, np.ndarray] = {}
    count = None
    for name, spec in schema.EPISODE_FIELDS.items():
        if name in COMPUTED_EPISODE_FIELDS:
            continue
        if name not in columns:
            raise _misfit(
                source, f"{where}{name}", "is missing (the per-episode table: docs/data.md, 'Import')"
            )
        values = np.asarray(columns[name])
        count = len(values) if count is None else count
        if values.shape != (count,):
            raise _misfit(source, f"{where}{name}", f"has shape {values.shape}, expected ({count},)")
        if spec.dtype == schema.STRING_DTYPE:
            values = np.array([v.decode() if isinstance(v, bytes) else str(v) for v in values], dtype=object)
        else:
            values = values.astype(spec.dtype)
        table[name] = values
    lengths = table["lengths"]
    if (lengths < 1).any():
        raise _misfit(source, f"{where}lengths", "has an episode without steps")
    if len(set(table["index"].tolist())) != len(lengths):
        raise _misfit(source, f"{where}index", "repeats an episode index")
    return table, lengths


def _check_shards(source: Path, shards: Any, episodes: int) -> list[dict[str, Any]] | None:
    """The exported shard layout, if the source carries a usable one."""
    if shards is None:
        return None
    names = [entry.get("file") for entry in shards]
    counts = [entry.get("episodes") for entry in shards]
    if (
        not all(isinstance(n, str) and SHARD_NAME.fullmatch(n) for n in names)
        or len(set(names)) != len(names)
        or not all(isinstance(c, int) and c > 0 for c in counts)
        or sum(counts) != episodes
    ):
        raise _misfit(
            source, "shard layout", "is damaged (file names or episode counts do not fit the episodes)"
        )
    return list(shards)


# ------------------------------------------------------------------------------------------
# DSRL layout


class _DsrlReader:
    def __init__(self, path: Path, modalities: tuple[str, ...], layout: dict[str, list[int]], source: Source):
        self.path, self.modalities, self.layout, self.source = path, modalities, layout, source

    def episodes(self, first: int, last: int) -> Iterator[EpisodeRecord]:
        """Episodes ``first..last-1``, read one slice of the file for them all."""
        offsets = np.concatenate([[0], np.cumsum(self.source.lengths)])
        lo, hi = int(offsets[first]), int(offsets[last])
        with h5py.File(self.path, "r") as h5:
            steps = {
                name: _steps_array(self.path, name, h5[name][lo:hi], hi - lo) for name in schema.STEP_FIELDS
            }
            rows: dict[str, np.ndarray] = {}
            nexts: dict[str, np.ndarray] = {}
            if any(m in VECTOR_MODALITIES for m in self.modalities):
                flat, flat_next = h5["observations"][lo:hi], h5["next_observations"][lo:hi]
                for m in self.modalities:
                    if m in VECTOR_MODALITIES:
                        a, b = self.layout[m]
                        rows[m], nexts[m] = flat[:, a:b], flat_next[:, a:b]
            for m in self.modalities:
                if m in IMAGE_MODALITIES:
                    rows[m] = h5[f"{m}_observations"][lo:hi]
                    nexts[m] = h5[f"next_{m}_observations"][lo:hi]
        for e in range(first, last):
            a, b = int(offsets[e]) - lo, int(offsets[e + 1]) - lo
            yield _record(
                self.source,
                e,
                {m: v[a:b] for m, v in rows.items()},
                {m: v[b - 1] for m, v in nexts.items()},
                {n: v[a:b] for n, v in steps.items()},
            )


def _record(
    source: Source,
    e: int,
    observations: dict[str, np.ndarray],
    final: dict[str, np.ndarray],
    steps: dict[str, np.ndarray],
) -> EpisodeRecord:
    info = {name: source.table[name][e] for name in source.table if name != "lengths"}
    return EpisodeRecord(
        observations={m: np.asarray(v, dtype=schema.OBS_DTYPES[m]) for m, v in observations.items()},
        final_observation={m: np.asarray(v, dtype=schema.OBS_DTYPES[m]) for m, v in final.items()},
        steps=steps,
        info=info,
    )


def _json_dataset(h5: h5py.File, key: str, source: Path) -> Any:
    if key not in h5:
        return None
    raw = h5[key][()]
    try:
        return json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    except (ValueError, AttributeError) as err:
        raise _misfit(source, key, f"is not valid JSON ({err})") from err


def open_dsrl(path: Path) -> Source:
    path = Path(path)
    if not path.is_file():
        raise UserError(
            f"cannot import {path}: no such file (a DSRL-layout .h5 file, e.g. from `dataset export`)"
        )
    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        raise UserError(f"cannot import {path}: not an HDF5 file ({err})") from err
    with h5:
        images = [m for m in IMAGE_MODALITIES if f"{m}_observations" in h5]
        layout: dict[str, list[int]] = {}
        if "observations" in h5:
            raw_layout = h5.attrs.get("observation_layout")
            if raw_layout is None:
                raise _misfit(
                    path,
                    "observation layout:",
                    "attribute observation_layout is missing "
                    "(which columns of observations are state and lidar)",
                )
            try:
                layout = {m: [int(a), int(b)] for m, (a, b) in json.loads(raw_layout).items()}
            except (ValueError, TypeError) as err:
                raise _misfit(
                    path, "observation layout:", f"attribute observation_layout is not valid ({err})"
                ) from err
        modalities = [*layout, *images]
        shapes = {m: (b - a,) for m, (a, b) in layout.items()}
        for m in images:
            shapes[m] = tuple(h5[f"{m}_observations"].shape[1:])
        _check_layout(path, modalities, shapes, "observation layout:")
        width = 0
        for m in layout:
            if layout[m][0] != width:
                raise _misfit(
                    path,
                    "observation layout:",
                    f"{layout} does not put the modalities side by side from column 0",
                )
            width = layout[m][1]
        if "rewards" not in h5:
            raise _misfit(path, "field rewards", "is missing")
        rows = int(h5["rewards"].shape[0])
        expected = {"observations": (rows, width), "next_observations": (rows, width)} if layout else {}
        for m in images:
            expected[f"{m}_observations"] = expected[f"next_{m}_observations"] = (rows, *shapes[m])
        for key, shape in expected.items():
            if key not in h5:
                raise _misfit(path, f"field {key}", "is missing")
            if tuple(h5[key].shape) != shape:
                raise _misfit(path, f"field {key}", f"has shape {tuple(h5[key].shape)}, expected {shape}")
        for name in schema.STEP_FIELDS:
            if name not in h5:
                why = (
                    "every step needs its cost and its cost terms"
                    if name.startswith("cost")
                    else "it is a step field"
                )
                raise _misfit(path, f"field {name}", f"is missing ({why})")
        steps = {name: _steps_array(path, name, h5[name][:], rows) for name in schema.STEP_FIELDS}
        raw_env = h5.attrs.get("env_config")
        env_config = _check_env_config(
            path, None if raw_env is None else json.loads(raw_env), tuple(modalities), "attribute env_config"
        )
        if DSRL_EPISODES_GROUP not in h5:
            raise _misfit(
                path,
                f"group {DSRL_EPISODES_GROUP}/",
                "is missing (the per-episode table: docs/data.md, 'Import')",
            )
        group = h5[DSRL_EPISODES_GROUP]
        table, lengths = _episode_table(
            path, {name: group[name][:] for name in group}, f"field {DSRL_EPISODES_GROUP}/"
        )
        if int(lengths.sum()) != rows:
            raise _misfit(
                path,
                f"field {DSRL_EPISODES_GROUP}/lengths",
                f"sums to {int(lengths.sum())} steps, the file has {rows}",
            )
        _check_steps(path, steps, lengths)
        manifest = _json_dataset(h5, DSRL_MANIFEST_KEY, path)
        shards = _check_shards(path, _json_dataset(h5, DSRL_SHARDS_KEY, path), len(lengths))
    source = Source(
        path, "dsrl", tuple(modalities), shapes, env_config, table, lengths, manifest, shards, None
    )
    source.reader = _DsrlReader(path, tuple(modalities), layout, source)
    return source


# ------------------------------------------------------------------------------------------
# Minari


def _minari_data_path(path: Path) -> Path:
    """The directory holding a Minari dataset's metadata.json: ``path`` itself, its ``data/``, or
    the one dataset below ``path`` (e.g. the MINARI_DATASETS_PATH that `dataset export` wrote)."""
    for candidate in (path, path / "data"):
        if (candidate / "metadata.json").is_file():
            return candidate
    found = sorted(p.parent for p in path.glob("**/data/metadata.json"))
    if len(found) == 1:
        return found[0]
    if not found:
        raise UserError(f"cannot import {path}: no Minari dataset there (no data/metadata.json)")
    raise UserError(
        f"cannot import {path}: it holds {len(found)} Minari datasets; "
        f"give one's directory, e.g. {found[0].parent}"
    )


class _MinariReader:
    def __init__(self, dataset: Any, source: Source):
        self.dataset, self.source = dataset, source

    def episodes(self, first: int, last: int) -> Iterator[EpisodeRecord]:
        for e, episode in zip(
            range(first, last), self.dataset.iterate_episodes(range(first, last)), strict=True
        ):
            length = len(episode.rewards)
            if length != int(self.source.lengths[e]):
                raise _misfit(
                    self.source.path,
                    f"episode {e}",
                    f"has {length} steps, its metadata says {self.source.lengths[e]}",
                )
            infos = episode.infos or {}
            steps: dict[str, Any] = {
                "actions": episode.actions,
                "rewards": episode.rewards,
                "terminals": episode.terminations,
                "timeouts": episode.truncations,
            }
            for name in INFO_STEP_FIELDS:
                values = np.asarray(infos[name])
                if values.shape != (length + 1,):
                    raise _misfit(
                        self.source.path,
                        f"infos/{name} of episode {e}",
                        f"has shape {values.shape}, expected ({length + 1},) (reset first)",
                    )
                steps[name] = values[1:]
            steps = {
                name: _steps_array(self.source.path, name, steps[name], length) for name in schema.STEP_FIELDS
            }
            _check_steps(self.source.path, steps, np.array([length]))
            observations = {m: np.asarray(episode.observations[m]) for m in self.source.modalities}
            yield _record(
                self.source,
                e,
                {m: v[:-1] for m, v in observations.items()},
                {m: v[-1] for m, v in observations.items()},
                steps,
            )


def open_minari(path: Path) -> Source:
    try:
        import gymnasium as gym
        from minari import MinariDataset
    except ImportError as err:
        raise UserError(
            f"importing a Minari dataset needs Minari, which is not installed; {MINARI_EXTRA_HINT}"
        ) from err
    path = Path(path)
    if not path.exists():
        raise UserError(f"cannot import {path}: no such directory (a Minari dataset)")
    data_path = _minari_data_path(path)
    try:
        dataset = MinariDataset(data_path)
    except (ValueError, KeyError, OSError, AssertionError) as err:
        raise UserError(f"cannot import {path}: Minari cannot read it ({type(err).__name__}: {err})") from err
    space = dataset.observation_space
    if not isinstance(space, gym.spaces.Dict):
        raise _misfit(
            path,
            "observation layout:",
            f"the observation space is {space}; fusiondrive's is a Dict of state, lidar (and bev)",
        )
    # A gymnasium Dict sorts its keys: the order carries no meaning, so take fusiondrive's.
    modalities = sorted(space.spaces, key=lambda m: (*VECTOR_MODALITIES, *IMAGE_MODALITIES, m).index(m))
    shapes = {m: tuple(s.shape) if isinstance(s, gym.spaces.Box) else () for m, s in space.spaces.items()}
    _check_layout(path, modalities, shapes, "observation layout:")
    action_space = dataset.action_space
    if (
        not isinstance(action_space, gym.spaces.Box)
        or action_space.shape != (2,)
        or not np.allclose(action_space.low, -1.0)
        or not np.allclose(action_space.high, 1.0)
    ):
        raise _misfit(
            path, "action range:", f"the action space is {action_space}; fusiondrive's is Box(-1, 1, (2,))"
        )
    extra = dataset.storage.metadata.get(MINARI_METADATA_KEY) or {}
    manifest = extra.get("manifest")
    env_config = _check_env_config(
        path,
        (manifest or {}).get("env_config"),
        tuple(modalities),
        f"metadata {MINARI_METADATA_KEY}.manifest.env_config",
    )
    rows = list(dataset.storage.get_episode_metadata(range(dataset.total_episodes)))
    if not rows:
        raise _misfit(path, "episodes", "there are none")
    prefix = MINARI_EPISODE_PREFIX.rstrip("/")
    first = rows[0].get(prefix) or {}
    columns = {name: [row.get(prefix, {}).get(name) for row in rows] for name in first}
    missing = [
        name
        for name in schema.EPISODE_FIELDS
        if name not in COMPUTED_EPISODE_FIELDS and any(v is None for v in columns.get(name, [None]))
    ]
    if missing:
        raise _misfit(
            path,
            f"episode metadata {MINARI_EPISODE_PREFIX}{missing[0]}",
            "is missing (the per-episode table: docs/data.md, 'Import')",
        )
    table, lengths = _episode_table(path, columns, f"episode metadata {MINARI_EPISODE_PREFIX}")
    shards = _check_shards(path, extra.get("shards"), len(lengths))
    source = Source(
        path, "minari", tuple(modalities), shapes, env_config, table, lengths, manifest, shards, None
    )
    source.reader = _MinariReader(dataset, source)
    return source


# ------------------------------------------------------------------------------------------
# writing


@dataclass
class ImportResult:
    manifest: dict[str, Any]
    source_fingerprint: str | None  # the exported dataset's, when export wrote the source

    @property
    def same_as_source(self) -> bool | None:
        if self.source_fingerprint is None:
            return None
        return self.manifest["fingerprint"] == self.source_fingerprint


def _partition(source: Source, dataset_id: str) -> list[dict[str, Any]]:
    if source.shards is not None:
        return source.shards
    layout = []
    indices = source.table["index"].tolist()
    for unit, first in enumerate(range(0, source.num_episodes, IMPORT_EPISODES_PER_SHARD)):
        count = min(IMPORT_EPISODES_PER_SHARD, source.num_episodes - first)
        layout.append(
            {
                "file": schema.SHARD_PATTERN.format(unit),
                "episodes": count,
                "metadata": {
                    "unit": unit,
                    "dataset_id": dataset_id,
                    "episode_indices": indices[first : first + count],
                },
            }
        )
    return layout


def import_dataset(
    path: Path, fmt: str, out: Path, *, created_by: str = "fusiondrive dataset import"
) -> ImportResult:
    """Read ``path`` (``fmt``: dsrl or minari), check every field, write the dataset ``out``."""
    if fmt not in FORMATS:
        raise UserError(f"unknown import format {fmt!r}; choose one of {', '.join(FORMATS)}")
    out = Path(out)
    if out.exists():
        raise UserError(f"--out {out} already exists; remove it or choose another path")
    if not out.parent.is_dir():
        raise UserError(f"the directory of --out {out} does not exist; create it first")
    source = open_dsrl(path) if fmt == "dsrl" else open_minari(path)
    source_sha = file_sha256(source.path) if source.path.is_file() else None
    manifest = source.manifest or {}
    dataset_id = (
        manifest.get("dataset_id")
        or hashlib.sha256(f"import:{fmt}:{source_sha or source.path.resolve()}".encode()).hexdigest()[:16]
    )
    imported_from = {
        "format": fmt,
        "path": str(source.path),
        "sha256": source_sha,
        "fingerprint": manifest.get("fingerprint"),
    }
    collection = {**manifest.get("collection", {}), "imported_from": imported_from}
    staging = out.parent / f".{out.name}.partial"
    with locks.hold(out, "dataset import"), write_errors(out):
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        try:
            first = 0
            files = []
            for entry in _partition(source, dataset_id):
                last = first + entry["episodes"]
                shard = staging / entry["file"]
                write_shard(shard, list(source.reader.episodes(first, last)), entry["metadata"])
                files.append(shard)
                first = last
            written = write_manifest(
                staging,
                dataset_id=dataset_id,
                env_config=source.env_config,
                collection=collection,
                created_by=created_by,
                shard_files=files,
            )
            problems = validate_dataset(staging)
            if problems:
                raise UserError(f"cannot import {source.path}: {problems[0]}")
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        os.replace(staging, out)  # the dataset appears whole or not at all
    return ImportResult(written, manifest.get("fingerprint"))
