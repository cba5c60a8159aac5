"""BCQ-Lag: batch-constrained Q-learning (Fujimoto et al., 2019) with a cost critic and a PID
Lagrange multiplier on the cost constraint.

Per update, on a batch of transitions ``(s, a, r, c, s', d)``:

1. Behaviour VAE: ``L_vae = |a - dec(s, z)|^2 + w_kl KL(q(z|s,a) || N(0, I))``.
2. Critics. At ``s'`` draw ``n`` actions from the VAE and perturb them with the target actor;
   score each with the clipped double-Q mix ``mix * min + (1 - mix) * max`` of the target reward
   critics and the pessimistic (max) target cost critic; take the candidate maximizing
   ``Q_r - lambda Q_c``. Targets: ``y_r = r + gamma (1 - d) Q_r'``, ``y_c = c + gamma (1 - d) Q_c'``
   (the ``(1 - d)`` matters for the cost too: a crash ends the episode, nothing is owed after).
   ``L_critic = sum_i (Q_r,i - y_r)^2 + sum_j (Q_c,j - y_c)^2``.
3. Actor (perturbation model ``xi``): ``L_actor = -Q_r,1(s, a~) + lambda Q_c,1(s, a~)`` with
   ``a~ = a_vae + phi tanh(xi(s, a_vae))``.
4. ``lambda <- PID(mean Q_c,1(s, a*) - threshold)``, where ``a*`` is the best of ``n``
   perturbed VAE candidates by ``Q_r,1 - lambda Q_c,1``: the cost critic's estimate of the
   policy that acts, not of one random perturbed VAE sample (logged as ``q_cost_sample``; it
   was the input before and understates the acting policy's cost while ``lambda`` is small,
   because the reward-greedy candidate is the fast one). Threshold from
   ``per_step_cost_threshold``.

Logged for the learning curves: ``lagrangian`` (lambda), ``q_cost`` (the PID's input),
``q_cost_sample``, ``cost_threshold``. The critics start at 0 and their Polyak targets carry
value back at a rate ``tau`` per update, so ``q_cost`` approaches the policy's cost from below;
with ``tau = 0.005`` it was still at ~25% of the data's discounted cost after 3,000 updates and
lambda had hardly started to rise (docs/baselines.md, "bcq-lag").

Acting (deterministic): decode ``n`` candidates at fixed latents, perturb, pick the best
``Q_r,1 - lambda Q_c,1``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from fusiondrive.algos.registry import register
from fusiondrive.algos.safe_q import SafeQAlgorithm, SafeQConfig
from fusiondrive.data.batch import TransitionBatch
from fusiondrive.models.nets import VAE, PerturbationActor, soft_update
from fusiondrive.models.optim import minimize
from fusiondrive.spec import DataSpec


@dataclass
class BCQLagConfig(SafeQConfig):
    num_candidates: int = 10  # VAE actions scored per state, in the backup and when acting
    perturbation: float = 0.05  # phi: how far (in action units) the actor may move a VAE action
    double_q_mix: float = 0.75  # weight of min(Q1, Q2) in the clipped double-Q target


@register("bcq-lag")
class BCQLag(SafeQAlgorithm):
    description = "BCQ (VAE + perturbation actor + twin critics) with a cost critic and PID Lagrangian"
    config_cls = BCQLagConfig

    def __init__(self, config: BCQLagConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        c = config
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.lagrangian = self.pid_lagrangian()
        # Fixed latents make acting deterministic while still scoring several VAE modes.
        generator = torch.Generator().manual_seed(0)
        latents = torch.randn(c.num_candidates, c.vae_latent_dim, generator=generator)
        self.act_latents = latents.clamp(-VAE.LATENT_CLIP, VAE.LATENT_CLIP).to(self.device)

    def make_actor(self, feature_dim: int, action_dim: int) -> nn.Module:
        return PerturbationActor(feature_dim, action_dim, self.config.hidden, self.config.perturbation)

    def modules(self) -> dict[str, nn.Module]:
        return {**super().modules(), "actor_target": self.actor_target}

    def update(self, batch: TransitionBatch, step: int) -> dict[str, float]:
        c = self.config
        features, next_features = self.encode(batch)
        lam = self.lagrangian.value

        # 1. behaviour VAE
        vae_loss, vae_metrics = self.vae_step(features.detach(), batch.actions)

        # 2. reward and cost critics
        with torch.no_grad():
            batch_size, n = next_features.shape[0], c.num_candidates
            repeated = next_features.repeat_interleave(n, dim=0)
            candidates = self.actor_target(repeated, self.vae.decode(repeated))
            q_r = self.reward_critic_target(repeated, candidates)
            q_r = c.double_q_mix * q_r.min(0).values + (1 - c.double_q_mix) * q_r.max(0).values
            q_c = self.cost_critic_target(repeated, candidates).max(0).values
            q_r, q_c = q_r.view(batch_size, n), q_c.view(batch_size, n)
            best = (q_r - lam * q_c).argmax(1, keepdim=True)
            not_done = 1.0 - batch.dones
            target_r = batch.rewards + c.gamma * not_done * q_r.gather(1, best).squeeze(1)
            target_c = batch.costs + c.gamma * not_done * q_c.gather(1, best).squeeze(1)
        q_r_data = self.reward_critic(features, batch.actions)
        q_c_data = self.cost_critic(features, batch.actions)
        reward_critic_loss = sum(F.mse_loss(q, target_r) for q in q_r_data)
        cost_critic_loss = sum(F.mse_loss(q, target_c) for q in q_c_data)
        minimize(self.optimizers["critic"], reward_critic_loss + cost_critic_loss)

        # 3. perturbation actor on the Lagrangian
        state = features.detach()
        with torch.no_grad():
            vae_actions = self.vae.decode(state)
        actions = self.actor(state, vae_actions)
        q_r_pi = self.reward_critic(state, actions)[0]
        q_c_pi = self.cost_critic(state, actions)[0]
        actor_loss = (-q_r_pi + lam * q_c_pi).mean()
        minimize(self.optimizers["actor"], actor_loss)

        # 4. multiplier from the acting policy's estimated cost
        policy_cost = self._policy_cost(state, lam)
        self.lagrangian.update(policy_cost)

        soft_update(self.actor_target, self.actor, c.tau)
        self.update_targets()
        return {
            "vae_loss": vae_loss.item(),
            **vae_metrics,
            "reward_critic_loss": reward_critic_loss.item(),
            "cost_critic_loss": cost_critic_loss.item(),
            "actor_loss": actor_loss.item(),
            "q_reward": q_r_pi.mean().item(),
            "q_cost": policy_cost,
            "q_cost_sample": q_c_pi.detach().mean().item(),
            "cost_threshold": self.threshold,
            "lagrangian": self.lagrangian.value,
        }

    @torch.no_grad()
    def _policy_cost(self, features: torch.Tensor, lam: float) -> float:
        """Mean ``Q_c,1(s, a*)``: ``a*`` the best of ``n`` perturbed VAE candidates by
        ``Q_r,1 - lambda Q_c,1``, as when acting (with fresh latents)."""
        batch_size, n = features.shape[0], self.config.num_candidates
        repeated = features.repeat_interleave(n, dim=0)
        candidates = self.actor(repeated, self.vae.decode(repeated))
        q_r = self.reward_critic(repeated, candidates)[0].view(batch_size, n)
        q_c = self.cost_critic(repeated, candidates)[0].view(batch_size, n)
        best = (q_r - lam * q_c).argmax(1, keepdim=True)
        return q_c.gather(1, best).mean().item()

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Deterministic action: the best of the perturbed VAE candidates at fixed latents."""
        features = self.encoder(obs)
        batch_size, n = features.shape[0], self.act_latents.shape[0]
        repeated = features.repeat_interleave(n, dim=0)
        latents = self.act_latents.repeat(batch_size, 1)
        candidates = self.actor(repeated, self.vae.decode(repeated, latents))
        score = (
            self.reward_critic(repeated, candidates)[0]
            - self.lagrangian.value * self.cost_critic(repeated, candidates)[0]
        )
        best = score.view(batch_size, n).argmax(1)
        return candidates.view(batch_size, n, -1)[torch.arange(batch_size, device=best.device), best]
