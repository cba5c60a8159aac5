"""Small specs for the model tests (CPU, one thread: the test machine is shared)."""

import pytest
import torch

from fusiondrive.spec import DataSpec

torch.set_num_threads(1)

SHAPES = {"state": (7,), "lidar": (240,), "bev": (84, 84, 5)}


@pytest.fixture
def spec_for():
    def build(modalities: tuple[str, ...]) -> DataSpec:
        return DataSpec(modalities=modalities, obs_shapes={m: SHAPES[m] for m in modalities}, horizon=30)

    return build
