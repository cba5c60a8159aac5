"""Safe-episode selection shared by the safe imitation baselines (bc-safe, icil, bnn, gsa).

``SafeEpisodeSelection`` is the trainer's ``select_episodes`` hook for a ``SafeImitationConfig``:
train on the episodes whose cost is strictly below kappa unless ``safe_episodes_only: false``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fusiondrive.algos.base import TransitionConfig
from fusiondrive.errors import UserError
from fusiondrive.spec import manifest_cost_limit


def safe_episodes(episode_costs: np.ndarray, episodes: np.ndarray, cost_limit: float) -> np.ndarray:
    """The subset of ``episodes`` whose episodic cost is strictly below ``cost_limit``.

    With kappa = 1 a collision or leaving the road costs exactly 1 and ends the episode, so
    "cost <= 1" would keep crashed episodes that had no other cost; "< kappa" is the paper's
    "no critical violation occurred".
    """
    episodes = np.asarray(episodes, dtype=np.int64)
    return episodes[np.asarray(episode_costs)[episodes] < cost_limit]


@dataclass
class SafeImitationConfig(TransitionConfig):
    """Fields of every safe imitation baseline."""

    # Train on the episodes whose cost is below kappa only ("safe state and action transition
    # pairs", the paper's IL baselines); false imitates every episode (plain imitation).
    safe_episodes_only: bool = True


class SafeEpisodeSelection:
    """Mixin for an ``Algorithm`` whose config is a ``SafeImitationConfig``: the trainer's
    ``select_episodes`` hook keeps the safe episodes (kappa from the dataset manifest, like the
    ``DataSpec``) unless ``config.safe_episodes_only`` is false."""

    @classmethod
    def select_episodes(cls, dataset: Any, config: SafeImitationConfig, episodes: np.ndarray) -> np.ndarray:
        if not isinstance(config.safe_episodes_only, bool):
            raise UserError(f"safe_episodes_only must be true or false, got {config.safe_episodes_only!r}")
        if not config.safe_episodes_only:
            return np.asarray(episodes, dtype=np.int64)
        cost_limit = manifest_cost_limit(getattr(dataset, "manifest", None))
        return safe_episodes(dataset.episode_costs, episodes, cost_limit)
