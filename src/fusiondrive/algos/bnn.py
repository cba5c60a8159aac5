"""BNN: an uncertainty-aware ensemble of policies over different sensors (Lee et al., 2019).

Each member sees its own subset of the modalities (e.g. state only, lidar only, both; BEV when
enabled) through its own encoder and predicts a tanh-squashed Gaussian over actions. Members
are trained independently by maximum likelihood:

    L = sum_k -log pi_k(a | s_k)      (tanh-corrected log-probability)

Acting: every member proposes its mode; per state, the member with the lowest predicted
uncertainty (sum of pre-tanh log-std, i.e. the Gaussian's entropy up to a constant) acts. A
sensor whose view is ambiguous for the situation predicts a wide distribution and is outvoted.

Each member's Gaussian is over the action itself by default (``action_likelihood: action``,
``models.distributions``): fitted in pre-tanh space (``pre-tanh``), the saturated throttle steps
of the data pull every member's mean towards full throttle and the ensemble speeds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from fusiondrive.algos.base import Algorithm, FeedForwardPolicy, load_module_state, module_state
from fusiondrive.algos.registry import register
from fusiondrive.algos.safe_imitation import SafeEpisodeSelection, SafeImitationConfig
from fusiondrive.data.batch import TransitionBatch
from fusiondrive.errors import UserError
from fusiondrive.models.distributions import check_action_likelihood
from fusiondrive.models.nets import GaussianActor, ObsEncoder
from fusiondrive.models.optim import adamw, minimize
from fusiondrive.policy import Policy
from fusiondrive.spec import DataSpec


@dataclass
class BNNConfig(SafeImitationConfig):
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    bev_features: int = 128
    # One member per entry: "+"-joined modalities it sees; each must be in ``modalities``.
    members: tuple[str, ...] = ("state", "lidar", "state+lidar")
    action_likelihood: str = "action"  # or "pre-tanh" (distributions.ACTION_LIKELIHOODS)


class _Member(nn.Module):
    def __init__(
        self, spec: DataSpec, modalities: tuple[str, ...], hidden, bev_features: int, likelihood: str
    ):
        super().__init__()
        self.modalities = modalities
        self.encoder = ObsEncoder(spec, modalities, bev_features)
        self.actor = GaussianActor(self.encoder.out_dim, spec.action_dim, hidden, likelihood)

    def forward(self, obs: dict[str, torch.Tensor]):
        return self.actor(self.encoder({m: obs[m] for m in self.modalities}))


@register("bnn")
class BNN(SafeEpisodeSelection, Algorithm):
    description = "Ensemble of policies on different sensor encoders; the least uncertain member acts"
    config_cls = BNNConfig

    def __init__(self, config: BNNConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        member_modalities = [tuple(entry.split("+")) for entry in config.members]
        for modalities in member_modalities:
            if not modalities or not set(modalities) <= set(config.modalities):
                raise UserError(
                    f"bnn member {'+'.join(modalities)!r} uses modalities outside {list(config.modalities)}; "
                    "list members as '+'-joined subsets of the config's modalities"
                )
        check_action_likelihood(config.action_likelihood)
        self.members = nn.ModuleList(
            _Member(spec, modalities, config.hidden, config.bev_features, config.action_likelihood)
            for modalities in member_modalities
        ).to(self.device)
        self.optimizer = adamw(self.members.parameters(), config.lr)

    def update(self, batch: TransitionBatch, step: int) -> dict[str, float]:
        nlls = [-member(batch.obs).log_prob(batch.actions).mean() for member in self.members]
        loss = torch.stack(nlls).sum()
        minimize(self.optimizer, loss)
        metrics = {"nll": loss.item()}
        metrics.update(
            {f"nll_{entry}": nll.item() for entry, nll in zip(self.config.members, nlls, strict=True)}
        )
        return metrics

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        dists = [member(obs) for member in self.members]
        modes = torch.stack([d.mode() for d in dists])  # [K, B, A]
        uncertainty = torch.stack([d.log_std.sum(-1) for d in dists])  # [K, B]
        chosen = uncertainty.argmin(0)
        return modes[chosen, torch.arange(modes.shape[1], device=modes.device)]

    def policy(self) -> Policy:
        return FeedForwardPolicy(self.act, self.config.modalities, self.device)

    def state_dict(self) -> dict[str, Any]:
        return module_state({"members": self.members}, {"members": self.optimizer})

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_module_state(state, {"members": self.members}, {"members": self.optimizer})
