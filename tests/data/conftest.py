"""Shared fixtures: small synthetic datasets in the real on-disk format (no simulator needed)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from fusiondrive.data import schema
from fusiondrive.data.human import human_episode_fields
from fusiondrive.data.storage import write_manifest, write_shard
from fusiondrive.data.synthetic import SyntheticSpec, synthetic_episode, write_synthetic_dataset

# The synthetic_dir fixture's spec; a human dataset with the same horizon has the same env config.
SYNTHETIC = SyntheticSpec(episodes=7, min_length=2, max_length=30, seed=3)


@pytest.fixture()
def synthetic_dir(tmp_path: Path) -> Path:
    directory = tmp_path / "synthetic"
    write_synthetic_dataset(directory, SYNTHETIC)
    return directory


def _write_human_dataset(directory: Path, episodes: int = 4, **spec_changes) -> Path:
    """Synthetic episodes relabelled as a person's driving on the straight road (source human,
    driver alice, NaN driver parameters), in the synthetic_dir fixture's env config."""
    spec = SyntheticSpec(**{**vars(SYNTHETIC), "episodes": episodes, "seed": 9, **spec_changes})
    rng = np.random.default_rng(spec.seed)
    directory.mkdir(parents=True)
    for i in range(episodes):
        record = synthetic_episode(rng, i, spec)
        record.info.update(human_episode_fields(i, 50 + i, "straight", "alice"))
        shard = directory / schema.SHARD_PATTERN.format(i)
        write_shard(shard, [record], {"unit": i, "dataset_id": "human"})
    env_config = {"roads": ["straight"], "traffic_density": 0.15, "traffic_style": "normal"}
    env_config |= {"horizon": spec.max_length, "modalities": list(spec.modalities)}
    write_manifest(
        directory,
        dataset_id="human",
        env_config=env_config,
        collection={"source": "human"},
        created_by="tests/data/conftest.py",
    )
    return directory


@pytest.fixture()
def write_human_dataset() -> Callable[..., Path]:
    return _write_human_dataset
