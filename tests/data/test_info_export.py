"""dataset info (validation + summary) and export on synthetic datasets."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from fusiondrive.cli import main
from fusiondrive.data.export import export_dsrl, export_minari
from fusiondrive.data.info import summarize, validate_dataset
from fusiondrive.data.sampler import OfflineDataset


def test_valid_dataset_has_no_problems_and_summary_adds_up(synthetic_dir: Path, capsys) -> None:
    assert validate_dataset(synthetic_dir) == []
    dataset = OfflineDataset(synthetic_dir)
    summary = summarize(dataset)
    assert summary["episodes"] == dataset.num_episodes
    assert sum(s["episodes"] for s in summary["by_road"].values()) == dataset.num_episodes
    assert sum(s["steps"] for s in summary["by_level"].values()) == dataset.num_steps
    expected_safe = float((dataset.episode_costs < 1.0).mean())
    assert summary["overall"]["safe_fraction"] == pytest.approx(expected_safe)
    assert main(["dataset", "info", str(synthetic_dir), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["valid"] and report["summary"]["steps"] == dataset.num_steps


def test_safe_means_cost_strictly_below_one(tmp_path: Path) -> None:
    from fusiondrive.data.info import _group_stats

    table = {
        "lengths": np.array([5, 5, 5]),
        "success": np.array([True, False, False]),
        "returns": np.zeros(3),
        "costs": np.array([0.5, 1.0, 2.0]),  # a crash alone costs exactly 1: not safe
        "collision": np.array([False, True, True]),
        "out_of_road": np.zeros(3, bool),
        "overspeed_steps": np.array([0, 1, 4]),
    }
    stats = _group_stats(np.ones(3, bool), table)
    assert stats["safe_fraction"] == pytest.approx(1 / 3)
    assert stats["overspeed_step_fraction"] == pytest.approx(5 / 15)


def _corrupt_chunk(path: Path, field: str) -> None:
    with h5py.File(path, "r") as h5:
        info = h5[field].id.get_chunk_info(0)
    with open(path, "r+b") as handle:
        handle.seek(info.byte_offset + info.size // 3)
        handle.write(b"\xff" * max(8, info.size // 3))


def test_validation_names_shard_and_field_of_a_corrupted_chunk(synthetic_dir: Path, capsys) -> None:
    _corrupt_chunk(synthetic_dir / "unit-00001.h5", "observations/bev")
    problems = validate_dataset(synthetic_dir)
    assert any("unit-00001.h5" in p and "observations/bev" in p for p in problems), problems
    assert main(["dataset", "info", str(synthetic_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert "unit-00001.h5" in err and "observations/bev" in err and len(err.splitlines()) == 1


def test_validation_catches_truncated_shard(synthetic_dir: Path) -> None:
    shard = synthetic_dir / "unit-00002.h5"
    with open(shard, "r+b") as handle:
        handle.truncate(shard.stat().st_size - 1000)
    problems = validate_dataset(synthetic_dir)
    assert problems and all("unit-00002.h5" in p for p in problems)


def test_validation_catches_nan_and_inconsistent_index(synthetic_dir: Path) -> None:
    shard = synthetic_dir / "unit-00000.h5"
    with h5py.File(shard, "r+") as h5:
        h5["rewards"][1] = np.nan
        h5["terminals"][0] = True  # an episode "ends" at its first step but goes on
    problems = validate_dataset(synthetic_dir)
    assert any("field rewards" in p and "NaN" in p for p in problems)
    assert any("ends before its last step" in p for p in problems)
    assert any("checksum" in p for p in problems)


def test_dsrl_export_flat_with_next_observations(synthetic_dir: Path, tmp_path: Path) -> None:
    dataset = OfflineDataset(synthetic_dir)
    out = export_dsrl(dataset, tmp_path / "flat.h5")
    with h5py.File(out) as h5:
        layout = json.loads(h5.attrs["observation_layout"])
        obs, nxt = h5["observations"][:], h5["next_observations"][:]
        assert obs.shape == (dataset.num_steps, 19 + 240)
        lo, hi = layout["lidar"]
        np.testing.assert_array_equal(obs[:, lo:hi], dataset.observations["lidar"])
        e = 2
        last = int(dataset.episode_starts[e] + dataset.episode_lengths[e] - 1)
        np.testing.assert_array_equal(nxt[last, lo:hi], dataset.final_observations["lidar"][e])
        np.testing.assert_array_equal(nxt[last - 1], obs[last])
        bev_next = h5["next_bev_observations"][last]
        np.testing.assert_array_equal(bev_next, dataset.final_observations["bev"][e])
        np.testing.assert_array_equal(h5["costs"][:], dataset.steps["costs"])
        assert h5["terminals"].dtype == bool


def test_minari_export_round_trip(synthetic_dir: Path, tmp_path: Path, monkeypatch) -> None:
    minari = pytest.importorskip("minari")
    dataset = OfflineDataset(synthetic_dir)
    out = export_minari(dataset, tmp_path / "minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out))
    loaded = minari.load_dataset("fusiondrive/safedrive-v0")
    assert loaded.total_episodes == dataset.num_episodes
    assert loaded.total_steps == dataset.num_steps
    episode = next(iter(loaded.iterate_episodes([1])))
    start, length = int(dataset.episode_starts[1]), int(dataset.episode_lengths[1])
    np.testing.assert_array_equal(
        episode.observations["bev"][:-1], dataset.read_observations("bev", start, start + length - 1)
    )
    np.testing.assert_allclose(episode.infos["costs"][1:], dataset.steps["costs"][start : start + length])
