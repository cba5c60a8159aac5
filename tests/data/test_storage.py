"""Shard/manifest round trip, atomic writes, and damage turned into clear errors."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from fusiondrive.data import schema
from fusiondrive.data.sampler import OfflineDataset
from fusiondrive.data.storage import atomic_path, read_manifest, write_shard
from fusiondrive.data.synthetic import SyntheticSpec, synthetic_episode, write_synthetic_dataset
from fusiondrive.errors import UserError


def test_round_trip_preserves_every_array(tmp_path: Path) -> None:
    spec = SyntheticSpec(episodes=4, episodes_per_shard=2, seed=11)
    write_synthetic_dataset(tmp_path / "d", spec)
    rng = np.random.default_rng(spec.seed)
    expected = [synthetic_episode(rng, i, spec) for i in range(spec.episodes)]
    dataset = OfflineDataset(tmp_path / "d")
    assert dataset.num_episodes == 4
    assert dataset.num_steps == sum(ep.length for ep in expected)
    for e, ep in enumerate(expected):
        start, length = dataset.episode_starts[e], dataset.episode_lengths[e]
        assert length == ep.length
        for name in schema.STEP_FIELDS:
            np.testing.assert_array_equal(dataset.steps[name][start : start + length], ep.steps[name])
        for m in spec.modalities:
            np.testing.assert_array_equal(
                dataset.read_observations(m, start, start + length - 1), ep.observations[m]
            )
            np.testing.assert_array_equal(dataset.final_observations[m][e], ep.final_observation[m])
        assert dataset.episode_roads[e] == ep.info["roads"]
        assert dataset.episode_levels[e] == ep.info["levels"]
        assert dataset.episode_returns[e] == pytest.approx(
            float(np.sum(ep.steps["rewards"], dtype=np.float64))
        )
    assert dataset.obs_shapes == {"state": (19,), "lidar": (240,), "bev": (84, 84, 5)}
    assert dataset.scenario_seeds == {0, 1, 2, 3}
    assert dataset.observations["lidar"].dtype == np.float32
    assert "bev" not in dataset.observations  # images stay on disk


def test_bev_is_chunked_and_compressed(synthetic_dir: Path) -> None:
    with h5py.File(synthetic_dir / "unit-00000.h5") as h5:
        bev = h5["observations/bev"]
        assert bev.dtype == np.uint8
        assert bev.chunks[0] <= schema.BEV_CHUNK_STEPS and bev.chunks[1:] == (84, 84, 5)
        assert bev.compression == schema.BEV_COMPRESSION


def test_fingerprint_changes_with_content(tmp_path: Path) -> None:
    a = write_synthetic_dataset(tmp_path / "a", SyntheticSpec(episodes=3, seed=1))
    b = write_synthetic_dataset(tmp_path / "b", SyntheticSpec(episodes=3, seed=1))
    c = write_synthetic_dataset(tmp_path / "c", SyntheticSpec(episodes=3, seed=2))
    assert a["fingerprint"] == b["fingerprint"]
    assert a["fingerprint"] != c["fingerprint"]


def test_atomic_write_leaves_nothing_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "unit-00000.h5"
    rng = np.random.default_rng(0)
    episode = synthetic_episode(rng, 0, SyntheticSpec())
    del episode.steps["costs"]  # makes the writer fail half way through
    with pytest.raises(KeyError):
        write_shard(target, [episode], {"unit": 0})
    assert list(tmp_path.iterdir()) == []


def test_atomic_path_replaces_only_on_success(tmp_path: Path) -> None:
    target = tmp_path / "manifest.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert target.read_text() == "old"
    with atomic_path(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["manifest.json"]


def test_newer_schema_is_refused(synthetic_dir: Path) -> None:
    manifest_path = synthetic_dir / schema.MANIFEST_NAME
    manifest = json.loads(manifest_path.read_text())
    manifest["schema_version"] = schema.SCHEMA_VERSION + 1
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="newer than this fusiondrive supports"):
        OfflineDataset(synthetic_dir)


def test_truncated_shard_names_the_shard(synthetic_dir: Path) -> None:
    shard = synthetic_dir / "unit-00001.h5"
    size = shard.stat().st_size
    with open(shard, "r+b") as handle:
        handle.truncate(size // 2)
    with pytest.raises(UserError, match="shard unit-00001.h5"):
        OfflineDataset(synthetic_dir)


def test_missing_manifest_and_file_path(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="does not exist"):
        read_manifest(tmp_path / "nope")
    (tmp_path / "f").write_text("x")
    with pytest.raises(UserError, match="is a file"):
        read_manifest(tmp_path / "f")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no manifest.json"):
        read_manifest(tmp_path / "empty")


def test_unpicklable_handles_are_not_pickled(synthetic_dir: Path) -> None:
    import pickle

    dataset = OfflineDataset(synthetic_dir)
    start = int(dataset.episode_starts[0])
    before = dataset.read_observations("bev", start, start + 1)
    assert dataset._handles  # a handle is open in this process
    clone = pickle.loads(pickle.dumps(dataset))
    assert not clone._handles
    np.testing.assert_array_equal(clone.read_observations("bev", start, start + 1), before)
    assert os.path.samefile(clone.path, dataset.path)


def test_episode_fields_alone_match_the_loaded_episode_table(synthetic_dir):
    from fusiondrive.data.sampler import OfflineDataset
    from fusiondrive.data.storage import read_episode_fields

    table = read_episode_fields(synthetic_dir, ("levels", "returns", "costs"))
    dataset = OfflineDataset(synthetic_dir)
    assert len(table["returns"]) == dataset.num_episodes
    np.testing.assert_array_equal(table["returns"], dataset.episode_returns)
    np.testing.assert_array_equal(table["costs"], dataset.episode_costs)
    np.testing.assert_array_equal(table["levels"], dataset.episode_levels)


def _downgrade_to_version_1(directory: Path) -> None:
    """Make a dataset look as fusiondrive wrote it before schema version 2 (no sources/drivers)."""
    from fusiondrive.data.storage import file_sha256, fingerprint_of

    manifest = read_manifest(directory)
    for entry in manifest["shards"]:
        path = directory / entry["file"]
        with h5py.File(path, "r+") as h5:
            for name in schema.ADDED_IN_VERSION_2:
                del h5[f"{schema.EPISODES_GROUP}/{name}"]
            h5.attrs["schema_version"] = 1
        entry["sha256"], entry["bytes"] = file_sha256(path), path.stat().st_size
    manifest["schema_version"] = 1
    manifest["fingerprint"] = fingerprint_of(manifest["shards"], 1)
    (directory / schema.MANIFEST_NAME).write_text(json.dumps(manifest))


def test_a_version_1_dataset_reads_as_all_idm_and_still_validates(tmp_path: Path) -> None:
    from fusiondrive.data.info import summarize, validate_dataset
    from fusiondrive.data.merge import merge_datasets

    write_synthetic_dataset(tmp_path / "v1", SyntheticSpec(episodes=5, seed=4))
    write_synthetic_dataset(tmp_path / "v2", SyntheticSpec(episodes=3, seed=5))
    _downgrade_to_version_1(tmp_path / "v1")
    assert validate_dataset(tmp_path / "v1") == []
    old = OfflineDataset(tmp_path / "v1")
    assert old.manifest["schema_version"] == 1
    assert old.episode_sources.tolist() == ["idm"] * 5
    assert old.episode_drivers.tolist() == old.episode_levels.tolist()
    assert set(summarize(old)["by_source"]) == {f"idm {level}" for level in old.episode_levels}
    # Merged with a version-2 dataset, its episodes are written as version 2, still all IDM.
    merged = merge_datasets([tmp_path / "v1", tmp_path / "v2"], tmp_path / "merged")
    assert merged["schema_version"] == schema.SCHEMA_VERSION
    assert OfflineDataset(tmp_path / "merged").episode_sources.tolist() == ["idm"] * 8
