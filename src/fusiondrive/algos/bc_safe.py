"""Safe BC: behaviour cloning on the safe trajectories only (Pan et al., 2020).

``select_episodes`` keeps the episodes whose episodic cost is *strictly below* the budget
kappa. With kappa = 1 a collision or leaving the road costs exactly 1 and ends the episode, so
"cost <= 1" would keep crashed episodes that had no other cost; "< kappa" is what the paper
means by "no critical violation occurred". The trainer calls it to restrict the sampler.

Loss: ``L = |pi(s) - a|^2`` (deterministic tanh actor; acting uses ``pi(s)`` itself).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from fusiondrive.algos.base import AlgoConfig, Algorithm, DataSpec
from fusiondrive.algos.nets import (
    DeterministicActor,
    FeedForwardPolicy,
    ObsEncoder,
    load_module_state,
    module_state,
)
from fusiondrive.algos.registry import register
from fusiondrive.models.optim import adamw, minimize
from fusiondrive.policy import Policy

DEFAULT_COST_LIMIT = 1.0  # the paper's kappa, used when the dataset manifest does not name one


@dataclass
class BCSafeConfig(AlgoConfig):
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    bev_features: int = 128


def safe_episodes(episode_costs: np.ndarray, episodes: np.ndarray, cost_limit: float) -> np.ndarray:
    """The subset of ``episodes`` whose episodic cost is strictly below ``cost_limit``."""
    episodes = np.asarray(episodes, dtype=np.int64)
    return episodes[np.asarray(episode_costs)[episodes] < cost_limit]


@register("bc-safe")
class BCSafe(Algorithm):
    name = "bc-safe"
    description = "Behaviour cloning on the trajectories whose episodic cost is below kappa"
    config_cls = BCSafeConfig
    sampler_kind = "transition"

    @classmethod
    def select_episodes(cls, dataset: Any, config: BCSafeConfig, episodes: np.ndarray) -> np.ndarray:
        """Trainer hook: train only on safe episodes (kappa from the dataset manifest, like the DataSpec)."""
        cost_limit = float(dataset.manifest.get("cost_limit", DEFAULT_COST_LIMIT))
        return safe_episodes(dataset.episode_costs, episodes, cost_limit)

    def __init__(self, config: BCSafeConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        self.encoder = ObsEncoder(spec, config.modalities, config.bev_features).to(self.device)
        self.actor = DeterministicActor(self.encoder.out_dim, spec.action_dim, config.hidden).to(self.device)
        self.optimizer = adamw([*self.encoder.parameters(), *self.actor.parameters()], config.lr)

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        obs = {m: batch[f"obs/{m}"].to(self.device) for m in self.config.modalities}
        actions = batch["actions"].to(self.device).float()
        return (self.actor(self.encoder(obs)) - actions).pow(2).sum(-1).mean()

    def update(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, float]:
        loss = self.loss(batch)
        minimize(self.optimizer, loss)
        return {"bc_loss": loss.item()}

    def validation_losses(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        with torch.no_grad():
            return {"bc_loss": self.loss(batch).item()}

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.actor(self.encoder(obs))

    def policy(self) -> Policy:
        return FeedForwardPolicy(self.act, self.config.modalities, self.device)

    def state_dict(self) -> dict[str, Any]:
        return module_state({"encoder": self.encoder, "actor": self.actor}, {"actor": self.optimizer})

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_module_state(state, {"encoder": self.encoder, "actor": self.actor}, {"actor": self.optimizer})
