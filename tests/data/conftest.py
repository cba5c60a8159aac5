"""Shared fixtures: small synthetic datasets in the real on-disk format (no simulator needed)."""

from __future__ import annotations

from pathlib import Path

import pytest

from fusiondrive.data.synthetic import SyntheticSpec, write_synthetic_dataset


@pytest.fixture()
def synthetic_dir(tmp_path: Path) -> Path:
    directory = tmp_path / "synthetic"
    write_synthetic_dataset(directory, SyntheticSpec(episodes=7, min_length=2, max_length=30, seed=3))
    return directory
