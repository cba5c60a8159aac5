"""GSA: a hierarchical policy over a learned state abstraction (after Akrour et al., 2018).

A gating network ``g(s)`` softly assigns each state to one of ``K`` abstract states; each
abstract state has a simple policy (a linear map of the features into a tanh-squashed
Gaussian). Trained by the mixture likelihood plus a load-balancing term:

    L = -log sum_k g_k(s) pi_k(a | s)  +  w_bal KL(mean_batch g || uniform)

(the balance term stops the gate from collapsing onto one expert early). Acting
(deterministic): the mode of the expert the gate ranks highest. Each expert's Gaussian is over
the action itself by default (``action_likelihood: action``, ``models.distributions``); fitted
in pre-tanh space (``pre-tanh``, tanh-corrected), the saturated throttle steps of the data get
an expert of their own that the gate picks too often, and the policy speeds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from fusiondrive.algos.base import Algorithm, FeedForwardPolicy, load_module_state, module_state
from fusiondrive.algos.registry import register
from fusiondrive.algos.safe_imitation import SafeEpisodeSelection, SafeImitationConfig
from fusiondrive.data.batch import TransitionBatch
from fusiondrive.models.distributions import action_distribution, check_action_likelihood, clamp_log_std
from fusiondrive.models.mlp import mlp
from fusiondrive.models.nets import ObsEncoder
from fusiondrive.models.optim import adamw, minimize
from fusiondrive.policy import Policy
from fusiondrive.spec import DataSpec


@dataclass
class GSAConfig(SafeImitationConfig):
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)  # the gating network
    bev_features: int = 128
    num_experts: int = 8
    balance_weight: float = 0.1
    action_likelihood: str = "action"  # or "pre-tanh" (distributions.ACTION_LIKELIHOODS)


class _LinearExperts(nn.Module):
    """``K`` linear Gaussian policies evaluated at once: ``[B, F] ->`` a distribution over ``[B, K, A]``."""

    def __init__(self, feature_dim: int, action_dim: int, num_experts: int, likelihood: str):
        super().__init__()
        self.likelihood = likelihood
        self.weight = nn.Parameter(torch.randn(num_experts, feature_dim, action_dim) / math.sqrt(feature_dim))
        self.bias = nn.Parameter(torch.zeros(num_experts, action_dim))
        self.log_std = nn.Parameter(torch.zeros(num_experts, action_dim))

    def forward(self, features: torch.Tensor):
        mean = torch.einsum("bf,kfa->bka", features, self.weight) + self.bias
        return action_distribution(self.likelihood, mean, clamp_log_std(self.log_std).expand_as(mean))


@register("gsa")
class GSA(SafeEpisodeSelection, Algorithm):
    description = "Hierarchical policy: a learned gate over a mixture of simple (linear) policies"
    config_cls = GSAConfig

    def __init__(self, config: GSAConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        self.encoder = ObsEncoder(spec, config.modalities, config.bev_features).to(self.device)
        dim = self.encoder.out_dim
        self.gate = mlp(dim, config.hidden, config.num_experts).to(self.device)
        check_action_likelihood(config.action_likelihood)
        self.experts = _LinearExperts(dim, spec.action_dim, config.num_experts, config.action_likelihood).to(
            self.device
        )
        params = [*self.encoder.parameters(), *self.gate.parameters(), *self.experts.parameters()]
        self.optimizer = adamw(params, config.lr)

    def update(self, batch: TransitionBatch, step: int) -> dict[str, float]:
        c = self.config
        features = self.encoder(batch.obs)
        log_gate = torch.log_softmax(self.gate(features), -1)  # [B, K]
        actions = batch.actions.unsqueeze(1).expand(-1, c.num_experts, -1)
        expert_log_prob = self.experts(features).log_prob(actions)
        nll = -torch.logsumexp(log_gate + expert_log_prob, dim=-1).mean()
        usage = log_gate.exp().mean(0)
        balance = (usage * (usage.clamp_min(1e-8).log() + math.log(c.num_experts))).sum()
        loss = nll + c.balance_weight * balance
        minimize(self.optimizer, loss)
        return {
            "loss": loss.item(),
            "nll": nll.item(),
            "balance_kl": balance.item(),
            "experts_used": float((usage > 0.5 / c.num_experts).sum().item()),
        }

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        features = self.encoder(obs)
        chosen = self.gate(features).argmax(-1)
        modes = self.experts(features).mode()  # [B, K, A]
        return modes[torch.arange(modes.shape[0], device=modes.device), chosen]

    def policy(self) -> Policy:
        return FeedForwardPolicy(self.act, self.config.modalities, self.device)

    def _modules(self) -> dict[str, nn.Module]:
        return {"encoder": self.encoder, "gate": self.gate, "experts": self.experts}

    def state_dict(self) -> dict[str, Any]:
        return module_state(self._modules(), {"main": self.optimizer})

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_module_state(state, self._modules(), {"main": self.optimizer})
