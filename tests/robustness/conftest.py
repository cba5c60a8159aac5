"""Fixtures: a small synthetic dataset in the real format, and a cheap training configuration."""

from __future__ import annotations

from pathlib import Path

import pytest

from fusiondrive.data.synthetic import SyntheticSpec, write_synthetic_dataset

# A tiny FUSION: a training step takes milliseconds on one CPU thread.
TINY_SET = [
    "embed_dim=16",
    "n_layers=1",
    "n_heads=2",
    "feature_dim=8",
    "latent_dim=8",
    "encoder_hidden=16",
    "context_length=3",
    "batch_size=4",
    "warmup_steps=1",
]


@pytest.fixture()
def dataset_dir(tmp_path: Path) -> Path:
    directory = tmp_path / "data"
    spec = SyntheticSpec(episodes=6, min_length=4, max_length=12, modalities=("state", "lidar"), seed=1)
    write_synthetic_dataset(directory, spec)
    return directory


def set_args() -> list[str]:
    return [arg for pair in TINY_SET for arg in ("--set", pair)]
