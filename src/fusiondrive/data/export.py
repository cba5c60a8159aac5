"""``dataset export``: the dataset as one flat D4RL/DSRL-style HDF5 file, or as a Minari dataset.

DSRL layout (one HDF5 file; docs/data.md lists every key): ``observations`` / ``next_observations``
are the vector modalities concatenated per step in manifest order (state, then lidar), with the
column ranges in the ``observation_layout`` attribute; BEV, if present, is kept as separate
``bev_observations`` / ``next_bev_observations`` uint8 arrays. ``next_observations`` is
materialized, using the stored final observation after each episode's last step. The episode
table (``episodes/``), the source manifest and the shard layout travel along, so that
``dataset import`` (data/imports.py) rebuilds the very same shards.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import warnings
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from fusiondrive import locks
from fusiondrive.data import schema
from fusiondrive.data.info import verify_dataset
from fusiondrive.data.sampler import OfflineDataset
from fusiondrive.data.storage import atomic_path, open_shard, read_field, shard_metadata
from fusiondrive.errors import UserError
from fusiondrive.fsio import WriteFailure, device_of, write_errors
from fusiondrive.spec import IMAGE_MODALITIES

FORMATS = ("dsrl", "minari")
MINARI_EXTRA_HINT = "install the 'minari' extra: pip install 'fusiondrive[minari]'"
MINARI_DATASET_ID = "fusiondrive/safedrive-v0"
# What an export carries besides the steps so that `dataset import` rebuilds the same shards
# (same fingerprint): the episode table, the source manifest and each shard's episodes and
# metadata. DSRL: an `episodes/` group and two JSON string datasets; Minari: per-episode metadata
# `fusiondrive/<field>` and a `fusiondrive` key in the dataset metadata.
DSRL_EPISODES_GROUP = schema.EPISODES_GROUP
DSRL_MANIFEST_KEY = "fusiondrive/manifest"
DSRL_SHARDS_KEY = "fusiondrive/shards"
MINARI_METADATA_KEY = "fusiondrive"
MINARI_EPISODE_PREFIX = "fusiondrive/"


def shard_layout(dataset: OfflineDataset) -> list[dict[str, Any]]:
    """Each shard's file name, episode count and metadata attribute, in manifest order."""
    layout = []
    for entry in dataset.manifest["shards"]:
        path = dataset.path / entry["file"]
        with open_shard(path) as h5:
            metadata = shard_metadata(h5, path)
        layout.append({"file": entry["file"], "episodes": int(entry["episodes"]), "metadata": metadata})
    return layout


def _json_value(value: Any) -> Any:
    """A numpy scalar as a plain Python value (HDF5 attributes and JSON take those)."""
    return value.item() if isinstance(value, np.generic) else value


def _next_rows(
    dataset: OfflineDataset, data: np.ndarray, finals: np.ndarray, starts: np.ndarray, lengths: np.ndarray
) -> np.ndarray:
    """data shifted by one step within each episode; the last step's next row is the final obs."""
    nxt = np.empty_like(data)
    nxt[:-1] = data[1:]
    last = starts + lengths - 1
    nxt[last] = finals
    return nxt


def _check_out(out: Path) -> None:
    if out.exists():
        raise UserError(f"--out {out} already exists; remove it or choose another path")
    if not out.parent.exists():
        raise UserError(f"the directory of --out {out} does not exist; create it first")


def export_dsrl(dataset: OfflineDataset, out: Path) -> Path:
    out = Path(out)
    _check_out(out)
    vectors = [m for m in dataset.modalities if m not in IMAGE_MODALITIES]
    layout: dict[str, list[int]] = {}
    column = 0
    for m in vectors:
        width = int(np.prod(dataset.obs_shapes[m]))
        layout[m] = [column, column + width]
        column += width
    starts, lengths = dataset.episode_starts, dataset.episode_lengths
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as h5:
        h5.attrs["source_fingerprint"] = dataset.fingerprint
        h5.attrs["source_schema_version"] = dataset.manifest["schema_version"]
        h5.attrs["observation_layout"] = json.dumps(layout)
        h5.attrs["env_config"] = json.dumps(dataset.manifest["env_config"], sort_keys=True)
        if vectors:
            obs = np.concatenate(
                [dataset.observations[m].reshape(dataset.num_steps, -1) for m in vectors], axis=1
            )
            finals = np.concatenate(
                [dataset.final_observations[m].reshape(dataset.num_episodes, -1) for m in vectors], axis=1
            )
            h5.create_dataset("observations", data=obs, compression=schema.VECTOR_COMPRESSION)
            h5.create_dataset(
                "next_observations",
                data=_next_rows(dataset, obs, finals, starts, lengths),
                compression=schema.VECTOR_COMPRESSION,
            )
        for name in schema.STEP_FIELDS:
            h5.create_dataset(name, data=dataset.steps[name], compression=schema.VECTOR_COMPRESSION)
        for image in (m for m in dataset.modalities if m in IMAGE_MODALITIES):
            _export_images(dataset, h5, image)
        episodes = h5.create_group(DSRL_EPISODES_GROUP)  # starts are rows of this flat file
        for name, spec in schema.EPISODE_FIELDS.items():
            values = dataset.episodes[name]
            if spec.dtype == schema.STRING_DTYPE:
                strings = values.astype(str).astype(object)
                episodes.create_dataset(name, data=strings, dtype=h5py.string_dtype())
            else:
                episodes.create_dataset(name, data=values.astype(spec.dtype))
        h5.create_dataset(DSRL_MANIFEST_KEY, data=json.dumps(dataset.manifest, sort_keys=True))
        h5.create_dataset(DSRL_SHARDS_KEY, data=json.dumps(shard_layout(dataset), sort_keys=True))
    return out


def _export_images(dataset: OfflineDataset, h5: h5py.File, modality: str) -> None:
    """Stream image observations shard by shard (they do not fit in RAM at the paper's scale)."""
    shape = dataset.obs_shapes[modality]
    options = {
        "shape": (dataset.num_steps, *shape),
        "dtype": np.uint8,
        "chunks": (schema.BEV_CHUNK_STEPS, *shape),
        "compression": schema.BEV_COMPRESSION,
        "compression_opts": schema.BEV_COMPRESSION_LEVEL,
    }
    obs_out = h5.create_dataset(f"{modality}_observations", **options)
    next_out = h5.create_dataset(f"next_{modality}_observations", **options)
    for shard_index, name in enumerate(dataset.shard_files):
        path = dataset.path / name
        offset = int(dataset.shard_offsets[shard_index])
        with open_shard(path) as shard:
            rows = read_field(shard, path, f"{schema.OBS_GROUP}/{modality}")
            finals = read_field(shard, path, f"{schema.FINAL_OBS_GROUP}/{modality}")
            local_starts = read_field(shard, path, f"{schema.EPISODES_GROUP}/starts")
            local_lengths = read_field(shard, path, f"{schema.EPISODES_GROUP}/lengths")
        obs_out[offset : offset + len(rows)] = rows
        next_out[offset : offset + len(rows)] = _next_rows(dataset, rows, finals, local_starts, local_lengths)


def export_minari(dataset: OfflineDataset, out: Path, dataset_id: str = MINARI_DATASET_ID) -> Path:
    """A Minari dataset under ``out`` (used as MINARI_DATASETS_PATH). BEV is a raw uint8 Box array:
    Minari's default JPEG encoding cannot encode 5-channel images."""
    try:
        import gymnasium as gym
        import minari
        from minari.data_collector.episode_buffer import EpisodeBuffer
    except ImportError as err:
        raise UserError(
            f"exporting to Minari needs Minari, which is not installed; {MINARI_EXTRA_HINT}"
        ) from err
    out = Path(out)
    _check_out(out)
    spaces = {}
    for m in dataset.modalities:
        if m in IMAGE_MODALITIES:
            spaces[m] = gym.spaces.Box(0, 255, shape=dataset.obs_shapes[m], dtype=np.uint8)
        else:
            spaces[m] = gym.spaces.Box(-np.inf, np.inf, shape=dataset.obs_shapes[m], dtype=np.float32)
    observation_space = gym.spaces.Dict(spaces)
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    staging = out.parent / f".{out.name}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(staging)
    try:
        buffers = []
        for e in range(dataset.num_episodes):
            start, length = int(dataset.episode_starts[e]), int(dataset.episode_lengths[e])
            last = start + length - 1
            observations = {
                m: np.concatenate(
                    [dataset.read_observations(m, start, last), dataset.final_observations[m][e][None]]
                )
                for m in dataset.modalities
            }
            # Minari's infos have one entry per observation (reset first); step t's cost is at t + 1.
            infos: dict[str, Any] = {}
            for name in ("costs", "cost_collision", "cost_out_of_road", "cost_overspeed", "speed_kph"):
                infos[name] = np.concatenate([[0.0], dataset.steps[name][start : last + 1]]).astype(
                    np.float32
                )
            buffers.append(
                EpisodeBuffer(
                    id=e,
                    seed=int(dataset.episodes["seeds"][e]),
                    observations=observations,
                    actions=dataset.steps["actions"][start : last + 1],
                    rewards=dataset.steps["rewards"][start : last + 1].tolist(),
                    terminations=dataset.steps["terminals"][start : last + 1].tolist(),
                    truncations=dataset.steps["timeouts"][start : last + 1].tolist(),
                    infos=infos,
                )
            )
        with warnings.catch_warnings():
            # Minari warns about metadata we cannot know (author e-mail, code permalink, eval env).
            warnings.simplefilter("ignore", UserWarning)
            exported = minari.create_dataset_from_buffers(
                dataset_id=dataset_id,
                buffer=buffers,
                observation_space=observation_space,
                action_space=action_space,
                algorithm_name="IDM drivers (fusiondrive collect)",
                author="fusiondrive",
                description=f"fusiondrive dataset {dataset.fingerprint} exported from {dataset.path}",
                data_format="hdf5",
                jpeg_encoding=False,
            )
        exported.storage.update_episode_metadata(
            [
                {
                    f"{MINARI_EPISODE_PREFIX}{name}": _json_value(dataset.episodes[name][e])
                    for name in schema.EPISODE_FIELDS
                    if name != "starts"  # a row offset into the shard; meaningless here
                }
                for e in range(dataset.num_episodes)
            ]
        )
        exported.storage.update_metadata(
            {MINARI_METADATA_KEY: {"manifest": dataset.manifest, "shards": shard_layout(dataset)}}
        )
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
    os.replace(staging, out)  # the export appears whole or not at all
    return out


def _check_space(dataset: OfflineDataset, out: Path) -> None:
    """Refuse up front when the export clearly cannot fit: HDF5 segfaults on some full disks."""
    out = Path(os.path.abspath(out))
    # Observations are stored twice (obs and next obs); compression is like the shards'.
    need = 2 * sum(int(e.get("bytes", 0)) for e in dataset.manifest["shards"])
    try:
        free = shutil.disk_usage(out.parent).free
    except OSError:
        return
    if need > free:
        raise WriteFailure(
            f"no space left on {device_of(out.parent)} writing {out}: the export needs about "
            f"{need / 1e6:.1f} MB, {free / 1e6:.1f} MB are free; free some space or export elsewhere"
        )


def export_dataset(directory: Path, fmt: str, out: Path, progress: bool = True) -> Path:
    if fmt not in FORMATS:
        raise UserError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    out = Path(out)
    _check_out(out)
    dataset = OfflineDataset(directory)
    if progress:
        print(
            f"export: verifying {directory} ({len(dataset.shard_files)} shards)", file=sys.stderr, flush=True
        )
    verify_dataset(dataset)  # never stamp damaged rows with the source fingerprint
    _check_space(dataset, out)
    with locks.hold(out, "dataset export"), write_errors(out):
        _check_out(out)
        if progress:
            print(f"export: writing {fmt} to {out}", file=sys.stderr, flush=True)
        return export_dsrl(dataset, out) if fmt == "dsrl" else export_minari(dataset, out)
