"""The interface shared by FUSION and every baseline.

One trainer (``trainer.py``) drives any ``Algorithm``: it builds the algorithm's sampler,
feeds batches to ``update`` and saves ``state_dict``; one evaluator drives its ``policy()``.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

from fusiondrive.errors import UserError
from fusiondrive.policy import Policy

VECTOR_MODALITIES = ("state", "lidar")
IMAGE_MODALITIES = ("bev",)


@dataclass
class DataSpec:
    """What an algorithm needs to know about its dataset to build its networks."""

    modalities: tuple[str, ...]
    obs_shapes: dict[str, tuple[int, ...]]
    # Per vector modality (mean, std) from the training data: observation normalization.
    obs_mean: dict[str, np.ndarray] = field(default_factory=dict)
    obs_std: dict[str, np.ndarray] = field(default_factory=dict)
    action_dim: int = 2
    horizon: int = 1000  # the env's episode step limit
    max_episode_return: float = 1.0
    max_episode_cost: float = 1.0
    cost_limit: float = 1.0  # kappa, episodic
    # Per road, every episode's [cost, return]: conditioned policies pick feasible targets from it.
    episode_outcomes: dict[str, list[list[float]]] = field(default_factory=dict)

    @classmethod
    def from_dataset(cls, dataset: Any, modalities: tuple[str, ...], cost_limit: float = 1.0) -> DataSpec:
        missing = [m for m in modalities if m not in dataset.modalities]
        if missing:
            raise UserError(
                f"the config needs modalities {missing} but the dataset has only {list(dataset.modalities)}; "
                "collect with them (e.g. drop --no-bev) or switch them off in the config"
            )
        stats = dataset.obs_stats()
        vec = [m for m in modalities if m in VECTOR_MODALITIES]
        return cls(
            modalities=tuple(modalities),
            obs_shapes={m: tuple(dataset.obs_shapes[m]) for m in modalities},
            obs_mean={m: np.asarray(stats[m][0], dtype=np.float32) for m in vec},
            obs_std={m: np.asarray(stats[m][1], dtype=np.float32) for m in vec},
            horizon=int(dataset.env_config.horizon),
            max_episode_return=float(np.max(dataset.episode_returns)),
            max_episode_cost=float(np.max(dataset.episode_costs)),
            cost_limit=cost_limit,
            episode_outcomes=_episode_outcomes(dataset),
        )

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["obs_mean"] = {k: v.tolist() for k, v in self.obs_mean.items()}
        out["obs_std"] = {k: v.tolist() for k, v in self.obs_std.items()}
        out["obs_shapes"] = {k: list(v) for k, v in self.obs_shapes.items()}
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DataSpec:
        data = dict(data)
        data["modalities"] = tuple(data["modalities"])
        data["obs_shapes"] = {k: tuple(v) for k, v in data["obs_shapes"].items()}
        data["obs_mean"] = {k: np.asarray(v, dtype=np.float32) for k, v in data["obs_mean"].items()}
        data["obs_std"] = {k: np.asarray(v, dtype=np.float32) for k, v in data["obs_std"].items()}
        return cls(**data)


def _episode_outcomes(dataset: Any) -> dict[str, list[list[float]]]:
    table: dict[str, list[list[float]]] = {}
    roads = [r.decode() if isinstance(r, bytes) else str(r) for r in dataset.episode_roads]
    for road, cost, ret in zip(roads, dataset.episode_costs, dataset.episode_returns, strict=True):
        table.setdefault(road, []).append([round(float(cost), 4), round(float(ret), 4)])
    return table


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
