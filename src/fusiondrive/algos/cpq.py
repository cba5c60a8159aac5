"""CPQ: constraints penalized Q-learning (Xu et al., 2022).

Out-of-distribution (OOD) actions are treated as unsafe: the cost critic is pushed up on them,
and the reward backup and the actor only count value where the cost critic is within the
threshold. Per update, on a batch ``(s, a, r, c, s', d)``:

1. Behaviour VAE: reconstruction + ``w_kl`` KL. An action is OOD at ``s`` when its latent KL
   ``KL(q(z|s,a) || N(0, I))`` exceeds ``ood_kl_factor`` times the batch's mean KL of the
   dataset's own actions (a scale-free cut: data actions sit near 1x).
2. Cost critic: ``(Q_c(s, a) - y_c)^2`` with ``y_c = c + gamma (1 - d) min_j Q_c,j'(s', a')``
   (``cost_target_reduce``; ``max`` is the pessimistic variant), ``a' ~ pi(s')``, plus
   ``w_ood * relu(ood_cost - Q_c(s, a_pi))^2`` on OOD policy actions:
   they are pushed up to at least ``ood_cost = ood_cost_factor * threshold`` (bounded so the
   push cannot diverge).
3. Reward critic: ``y_r = r + gamma (1 - d) min_i Q_r,i'(s', a') * 1[Q_c'(s', a') <= threshold]``.
4. Actor (tanh-Gaussian): ``L = -min_i Q_r,i(s, a_pi) * 1[Q_c(s, a_pi) <= threshold]
   + 1[Q_c(s, a_pi) > threshold] * max_j Q_c,j(s, a_pi) + w_ent log pi(a_pi | s)``
   (tanh-corrected log-probability). The second term is ours: with the indicator alone an
   action past the threshold gets no gradient at all, so an actor that starts (or drifts) into
   an unsafe region stays there; descending Q_c there leads it back to the feasible set.

Acting (deterministic): ``tanh(mean)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from fusiondrive.algos.registry import register
from fusiondrive.algos.safe_q import SafeQAlgorithm, SafeQConfig
from fusiondrive.data.batch import TransitionBatch
from fusiondrive.errors import UserError
from fusiondrive.models.nets import GaussianActor
from fusiondrive.models.optim import minimize
from fusiondrive.spec import DataSpec

COST_TARGET_REDUCES = ("min", "max")


@dataclass
class CPQConfig(SafeQConfig):
    # The VAE is CPQ's OOD detector. At SafeQConfig's 0.5 its KL collapsed (4e-6 on data actions
    # and 7e-6 at steer -1 after 3,000 updates), so the "2x the data's KL" cut flagged policy
    # samples almost at random; at 0.01 a far action's KL is ~40x the data's.
    vae_kl_weight: float = 0.01
    ood_kl_factor: float = 2.0  # OOD when the action's VAE KL exceeds this times the data's mean KL
    ood_weight: float = 1.0  # weight of the OOD push-up term in the cost critic loss
    ood_cost_factor: float = 2.0  # OOD actions are pushed up to this times the Q_c threshold
    entropy_weight: float = 0.01  # w_ent: keeps the actor from collapsing before the critics settle
    # How the twin target cost critics are combined in y_c. "max" (pessimistic) compounds with the
    # OOD push-up through the backup: Q_c settled above the per-step threshold on nearly every
    # state, masking the whole reward backup (docs/baselines.md, "cpq").
    cost_target_reduce: str = "min"

    def __post_init__(self) -> None:
        if self.cost_target_reduce not in COST_TARGET_REDUCES:
            raise UserError(
                f"bad CPQConfig: cost_target_reduce must be one of {COST_TARGET_REDUCES}, "
                f"got {self.cost_target_reduce!r}"
            )


@register("cpq")
class CPQ(SafeQAlgorithm):
    description = (
        "Constraints Penalized Q-learning: VAE OOD detection, cost critic pushed up on OOD, masked backup"
    )
    config_cls = CPQConfig

    def __init__(self, config: CPQConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        self.ood_cost = config.ood_cost_factor * self.threshold

    def make_actor(self, feature_dim: int, action_dim: int) -> nn.Module:
        return GaussianActor(feature_dim, action_dim, self.config.hidden)

    def target_cost_value(self, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``Q_c'(s', a')`` of the backup: the twin target cost critics reduced by
        ``cost_target_reduce``."""
        values = self.cost_critic_target(features, actions)
        return values.min(0).values if self.config.cost_target_reduce == "min" else values.max(0).values

    def update(self, batch: TransitionBatch, step: int) -> dict[str, float]:
        c = self.config
        features, next_features = self.encode(batch)
        state = features.detach()

        # 1. behaviour VAE and the OOD test
        vae_loss, vae_metrics = self.vae_step(state, batch.actions)
        with torch.no_grad():
            policy_actions, _ = self.actor(state).rsample()
            data_kl = self.vae.kl(state, batch.actions).mean()
            ood = (self.vae.kl(state, policy_actions) > c.ood_kl_factor * data_kl).float()

        # 2.-3. critics with the masked reward backup
        with torch.no_grad():
            next_actions, _ = self.actor(next_features).rsample()
            next_q_c = self.target_cost_value(next_features, next_actions)
            safe_next = (next_q_c <= self.threshold).float()
            next_q_r = self.reward_critic_target(next_features, next_actions).min(0).values
            not_done = 1.0 - batch.dones
            target_r = batch.rewards + c.gamma * not_done * next_q_r * safe_next
            target_c = batch.costs + c.gamma * not_done * next_q_c
        reward_critic_loss = sum(F.mse_loss(q, target_r) for q in self.reward_critic(features, batch.actions))
        cost_td_loss = sum(F.mse_loss(q, target_c) for q in self.cost_critic(features, batch.actions))
        q_c_ood = self.cost_critic(features, policy_actions)
        ood_loss = (ood * F.relu(self.ood_cost - q_c_ood).pow(2)).sum(0).mean()
        cost_critic_loss = cost_td_loss + c.ood_weight * ood_loss
        minimize(self.optimizers["critic"], reward_critic_loss + cost_critic_loss)

        # 4. actor: reward value only where the cost critic allows it
        dist = self.actor(state)
        actions, log_prob = dist.sample_with_log_prob()
        q_r_pi = self.reward_critic(state, actions).min(0).values
        q_c_pi = self.cost_critic(state, actions).max(0).values
        safe = (q_c_pi <= self.threshold).float().detach()
        actor_loss = (-q_r_pi * safe + (1.0 - safe) * q_c_pi + c.entropy_weight * log_prob).mean()
        minimize(self.optimizers["actor"], actor_loss)

        self.update_targets()
        return {
            "vae_loss": vae_loss.item(),
            **vae_metrics,
            "reward_critic_loss": reward_critic_loss.item(),
            "cost_critic_loss": cost_critic_loss.item(),
            "cost_td_loss": cost_td_loss.item(),
            "ood_loss": ood_loss.item(),
            "ood_fraction": ood.mean().item(),
            "actor_loss": actor_loss.item(),
            "q_reward": q_r_pi.mean().item(),
            "q_cost": q_c_pi.mean().item(),
            "safe_fraction": safe.mean().item(),
            "cost_threshold": self.threshold,
        }

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.actor(self.encoder(obs)).mode()
