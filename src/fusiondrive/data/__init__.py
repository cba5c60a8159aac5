"""fusiondrive.data: the dataset format, collector, validation, export and training samplers.

The samplers import torch; import them from here (``from fusiondrive.data import OfflineDataset``)
or from ``fusiondrive.data.sampler``.
"""

from fusiondrive.data.sampler import (
    Batches,
    OfflineDataset,
    SequenceSampler,
    TransitionSampler,
    split_episodes,
)
from fusiondrive.data.schema import SCHEMA_VERSION

__all__ = [
    "SCHEMA_VERSION",
    "Batches",
    "OfflineDataset",
    "SequenceSampler",
    "TransitionSampler",
    "split_episodes",
]
