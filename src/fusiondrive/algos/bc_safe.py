"""Safe BC: behaviour cloning on the safe trajectories only (Pan et al., 2020).

``select_episodes`` keeps the episodes whose episodic cost is *strictly below* the budget
kappa. With kappa = 1 a collision or leaving the road costs exactly 1 and ends the episode, so
"cost <= 1" would keep crashed episodes that had no other cost; "< kappa" is what the paper
means by "no critical violation occurred". The trainer calls it to restrict the sampler. The
hook is ``safe_imitation.SafeEpisodeSelection``, shared with icil, bnn and gsa; ``safe_episodes_only:
false`` turns it off (plain BC on every episode).

Loss: ``L = |pi(s) - a|^2`` (deterministic tanh actor; acting uses ``pi(s)`` itself).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from fusiondrive.algos.base import Algorithm, FeedForwardPolicy, load_module_state, module_state
from fusiondrive.algos.registry import register
from fusiondrive.algos.safe_imitation import SafeEpisodeSelection, SafeImitationConfig, safe_episodes
from fusiondrive.data.batch import TransitionBatch
from fusiondrive.models.nets import DeterministicActor, ObsEncoder
from fusiondrive.models.optim import adamw, minimize
from fusiondrive.policy import Policy
from fusiondrive.spec import DataSpec

__all__ = ["BCSafe", "BCSafeConfig", "safe_episodes"]


@dataclass
class BCSafeConfig(SafeImitationConfig):
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    bev_features: int = 128


@register("bc-safe")
class BCSafe(SafeEpisodeSelection, Algorithm):
    description = "Behaviour cloning on the trajectories whose episodic cost is below kappa"
    config_cls = BCSafeConfig

    def __init__(self, config: BCSafeConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        self.encoder = ObsEncoder(spec, config.modalities, config.bev_features).to(self.device)
        self.actor = DeterministicActor(self.encoder.out_dim, spec.action_dim, config.hidden).to(self.device)
        self.optimizer = adamw([*self.encoder.parameters(), *self.actor.parameters()], config.lr)

    def loss(self, batch: TransitionBatch) -> torch.Tensor:
        return (self.actor(self.encoder(batch.obs)) - batch.actions).pow(2).sum(-1).mean()

    def update(self, batch: TransitionBatch, step: int) -> dict[str, float]:
        loss = self.loss(batch)
        minimize(self.optimizer, loss)
        return {"bc_loss": loss.item()}

    def validation_losses(self, batch: TransitionBatch) -> dict[str, float]:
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
