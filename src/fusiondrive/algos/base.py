"""The interface shared by FUSION and every baseline.

One trainer (``trainer.py``) drives any ``Algorithm``: it builds the algorithm's sampler,
feeds batches to ``update`` and saves ``state_dict``; one evaluator drives its ``policy()``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from fusiondrive.policy import Policy
from fusiondrive.spec import DataSpec


@dataclass
class AlgoConfig:
    """Fields every algorithm has; each algorithm subclasses it with its own."""

    steps: int = 10_000
    batch_size: int = 64
    lr: float = 3e-4
    modalities: tuple[str, ...] = ("state", "lidar")


class Algorithm(abc.ABC):
    """An offline learner: ``update`` on batches from its sampler, then act through ``policy()``."""

    name: ClassVar[str]
    description: ClassVar[str]
    config_cls: ClassVar[type[AlgoConfig]]
    sampler_kind: ClassVar[str]  # "sequence" (windows of H steps) or "transition"

    def __init__(self, config: AlgoConfig, spec: DataSpec, device: str | torch.device = "cpu"):
        self.config = config
        self.spec = spec
        self.device = torch.device(device)

    @classmethod
    def sample_weights(cls, dataset: Any, config: AlgoConfig, episodes: np.ndarray) -> np.ndarray | None:
        """Relative sampling weight of each training episode (``episodes``), or None for uniform
        draws over every step of them; the trainer gives each step its episode's weight."""
        return None

    @abc.abstractmethod
    def update(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, float]:
        """One gradient update; returns every loss term and diagnostic as floats."""

    @abc.abstractmethod
    def policy(self) -> Policy:
        """A policy acting with the current weights (CPU inference unless the algorithm says otherwise)."""

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Every model and optimizer state needed to resume training exactly."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of ``state_dict``."""
