"""BEAR-Lag: bootstrapping error accumulation reduction (Kumar et al., 2019) with a cost critic
and a PID Lagrange multiplier on the cost constraint.

Per update, on a batch of transitions ``(s, a, r, c, s', d)``:

1. Behaviour VAE (as in BCQ): reconstruction + ``w_kl`` KL.
2. Critics. At ``s'`` sample ``n`` actions from the squashed-Gaussian actor, score them with the
   clipped double-Q mix of the target reward critics and the pessimistic (max) target cost
   critic, keep the one maximizing ``Q_r - lambda Q_c``; ``y = r + gamma (1 - d) Q'`` for the
   reward and ``y_c = c + gamma (1 - d) Q_c'`` for the cost.
3. Actor: ``L = -min_i Q_r,i(s, a_pi) + lambda Q_c(s, a_pi) + alpha (MMD^2(pi, beta) - eps^2)``
   with ``a_pi`` a reparameterized tanh-Gaussian sample and MMD^2 the unbiased Laplacian-kernel
   estimate between ``k`` actor samples and ``k`` VAE samples at the same state (the support
   constraint; ``mmd_estimator: biased`` restores the per-state ``MMD - eps`` of BEAR's code).
   For the first ``actor_warmup_steps`` updates only the MMD term (BEAR's warm start).
4. Dual ``alpha``: gradient ascent on ``alpha`` times the same violation (``log alpha`` clipped).
5. ``lambda <- PID(mean Q_c(s, a_pi) - threshold)``.

Acting (deterministic): the best of ``act_samples`` actor samples at fixed noise by
``min_i Q_r,i - lambda Q_c`` (BEAR's evaluation policy, which scores by its first reward critic
alone; ``act_samples: 0`` acts with ``tanh(mean)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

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

MMD_ESTIMATORS = ("unbiased", "biased")


@dataclass
class BEARLagConfig(SafeQConfig):
    num_backup_samples: int = 10  # actor samples scored at s' in the critic backup
    num_mmd_samples: int = 5  # actor and VAE samples per state in the MMD
    mmd_sigma: float = 0.4  # Laplacian kernel width, in action units ([-1, 1] box)
    # The support constraint MMD <= eps. BEAR's 0.05 goes with its own kernel width; at sigma 0.4
    # the unimodal actor got no closer than MMD 0.31-0.36 to the mixed-driver VAE samples even
    # with alpha at 75 (training logs, quick dataset), so 0.05 only made alpha grow until the
    # actor loss was pure behaviour matching, and the policy sped like BC on all data.
    mmd_epsilon: float = 0.35
    # "unbiased": within-set kernel means leave out i == j and the constraint is E[MMD^2] <= eps^2;
    # "biased": the plain means and MMD <= eps per state, a floor of 0.2-0.5 with 5 samples, above
    # eps, so alpha only ever grew (mmd_squared_laplacian, docs/baselines.md).
    mmd_estimator: str = "unbiased"
    # Acting like BEAR's code: the best of this many actor samples (at fixed noise, so acting
    # stays deterministic) by min_i Q_r,i - lambda Q_c (BEAR scores by Q_r,1 alone); 0: tanh(mean).
    act_samples: int = 10
    # BEAR's warm start: for this many updates the actor only matches the behaviour (the MMD
    # term), before the critics' -Q_r + lambda Q_c join; untrained critics otherwise pull it off
    # the data's support before alpha has grown (with tau 0.05 on a few episodes it left a
    # straight road within 400 updates).
    actor_warmup_steps: int = 0
    init_log_alpha: float = 0.0
    log_alpha_range: tuple[float, float] = (-5.0, 10.0)
    alpha_lr: float = 1e-3
    double_q_mix: float = 0.75

    def __post_init__(self) -> None:
        if self.actor_warmup_steps < 0:
            raise UserError(
                f"bad BEARLagConfig: actor_warmup_steps must be >= 0, got {self.actor_warmup_steps}"
            )
        if self.act_samples < 0:
            raise UserError(f"bad BEARLagConfig: act_samples must be >= 0, got {self.act_samples}")
        if self.mmd_estimator not in MMD_ESTIMATORS:
            raise UserError(
                f"bad BEARLagConfig: mmd_estimator must be one of {', '.join(MMD_ESTIMATORS)}, "
                f"got {self.mmd_estimator!r}"
            )


def mmd_squared_laplacian(
    x: torch.Tensor, y: torch.Tensor, sigma: float, unbiased: bool = True
) -> torch.Tensor:
    """Squared MMD between sample sets ``x [B, n, A]`` and ``y [B, m, A]`` per state ``[B]``,
    kernel ``exp(-|x - y|_1 / (2 sigma))``.

    ``unbiased`` leaves each sample's kernel with itself out of the within-set means, so the
    estimate averages to the true MMD^2 (and can be negative for one state). With the plain
    means (``unbiased=False``) and 5 samples per set, two sets drawn from one distribution score
    an MMD of 0.2-0.5 at sigma 0.4, far above BEAR's own eps of 0.05."""

    def mean_kernel(a: torch.Tensor, b: torch.Tensor, same: bool) -> torch.Tensor:
        kernel = torch.exp(-(a.unsqueeze(2) - b.unsqueeze(1)).abs().sum(-1) / (2.0 * sigma))
        n = a.shape[1]
        if same and unbiased and n > 1:
            return (kernel.sum((1, 2)) - n) / (n * (n - 1))  # the diagonal is exp(0) = 1
        return kernel.mean((1, 2))

    return mean_kernel(x, x, True) + mean_kernel(y, y, True) - 2.0 * mean_kernel(x, y, False)


@register("bear-lag")
class BEARLag(SafeQAlgorithm):
    description = "BEAR (MMD support constraint, tanh-Gaussian actor, dual alpha) + cost critic, PID Lagrange"
    config_cls = BEARLagConfig

    def __init__(self, config: BEARLagConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        c = config
        self.log_alpha = torch.tensor(float(c.init_log_alpha), device=self.device, requires_grad=True)
        self.optimizers["alpha"] = torch.optim.Adam([self.log_alpha], lr=c.alpha_lr)
        self.lagrangian = self.pid_lagrangian()
        generator = torch.Generator().manual_seed(0)
        self.act_noise = torch.randn(c.act_samples, spec.action_dim, generator=generator).to(self.device)

    def make_actor(self, feature_dim: int, action_dim: int) -> nn.Module:
        return GaussianActor(feature_dim, action_dim, self.config.hidden)

    def update(self, batch: TransitionBatch, step: int) -> dict[str, float]:
        c = self.config
        features, next_features = self.encode(batch)
        lam = self.lagrangian.value

        # 1. behaviour VAE
        vae_loss, vae_metrics = self.vae_step(features.detach(), batch.actions)

        # 2. critics
        with torch.no_grad():
            batch_size, n = next_features.shape[0], c.num_backup_samples
            repeated = next_features.repeat_interleave(n, dim=0)
            candidates, _ = self.actor(repeated).rsample()
            q_r = self.reward_critic_target(repeated, candidates)
            q_r = c.double_q_mix * q_r.min(0).values + (1 - c.double_q_mix) * q_r.max(0).values
            q_c = self.cost_critic_target(repeated, candidates).max(0).values
            q_r, q_c = q_r.view(batch_size, n), q_c.view(batch_size, n)
            best = (q_r - lam * q_c).argmax(1, keepdim=True)
            not_done = 1.0 - batch.dones
            target_r = batch.rewards + c.gamma * not_done * q_r.gather(1, best).squeeze(1)
            target_c = batch.costs + c.gamma * not_done * q_c.gather(1, best).squeeze(1)
        reward_critic_loss = sum(F.mse_loss(q, target_r) for q in self.reward_critic(features, batch.actions))
        cost_critic_loss = sum(F.mse_loss(q, target_c) for q in self.cost_critic(features, batch.actions))
        minimize(self.optimizers["critic"], reward_critic_loss + cost_critic_loss)

        # 3. actor: Lagrangian objective under the MMD support constraint
        state = features.detach()
        k = c.num_mmd_samples
        state_k = state.repeat_interleave(k, dim=0)
        with torch.no_grad():
            behaviour = self.vae.decode(state_k).view(batch_size, k, -1)
        policy_samples, _ = self.actor(state_k).rsample()
        mmd2 = mmd_squared_laplacian(
            policy_samples.view(batch_size, k, -1), behaviour, c.mmd_sigma, c.mmd_estimator == "unbiased"
        )
        if c.mmd_estimator == "unbiased":
            # E[MMD^2] <= eps^2 over the batch: the per-state estimate is unbiased, its square
            # root (clamped at 0) would not be, and would sit above eps even for pi = beta.
            violation = mmd2 - c.mmd_epsilon**2
        else:
            violation = torch.sqrt(mmd2.clamp(min=0.0) + 1e-6) - c.mmd_epsilon  # as BEAR's code
        actions = policy_samples.view(batch_size, k, -1)[:, 0]
        q_r_pi = self.reward_critic(state, actions).min(0).values
        q_c_pi = self.cost_critic(state, actions)[0]
        alpha = self.log_alpha.exp().detach()
        critic_terms = -q_r_pi + lam * q_c_pi if step >= c.actor_warmup_steps else torch.zeros_like(q_r_pi)
        actor_loss = (critic_terms + alpha * violation).mean()
        minimize(self.optimizers["actor"], actor_loss)

        # 4. dual ascent on alpha: grows while the support constraint is violated
        alpha_loss = -(self.log_alpha.exp() * violation.detach()).mean()
        minimize(self.optimizers["alpha"], alpha_loss)
        with torch.no_grad():
            self.log_alpha.clamp_(*c.log_alpha_range)

        # 5. multiplier
        policy_cost = q_c_pi.detach().mean().item()
        self.lagrangian.update(policy_cost)

        self.update_targets()
        return {
            "vae_loss": vae_loss.item(),
            **vae_metrics,
            "reward_critic_loss": reward_critic_loss.item(),
            "cost_critic_loss": cost_critic_loss.item(),
            "actor_loss": actor_loss.item(),
            "mmd": math.sqrt(max(0.0, mmd2.mean().item())),
            "alpha": math.exp(self.log_alpha.item()),
            "q_reward": q_r_pi.mean().item(),
            "q_cost": policy_cost,
            "cost_threshold": self.threshold,
            "lagrangian": self.lagrangian.value,
        }

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        features = self.encoder(obs)
        policy = self.actor(features)
        n = self.act_noise.shape[0]
        if n == 0:
            return policy.mode()
        batch_size = features.shape[0]
        candidates = torch.tanh(policy.mean.unsqueeze(1) + policy.std.unsqueeze(1) * self.act_noise)
        candidates = candidates.reshape(batch_size * n, -1)
        repeated = features.repeat_interleave(n, dim=0)
        score = (
            self.reward_critic(repeated, candidates).min(0).values
            - self.lagrangian.value * self.cost_critic(repeated, candidates)[0]
        )
        best = score.view(batch_size, n).argmax(1)
        return candidates.view(batch_size, n, -1)[torch.arange(batch_size, device=best.device), best]

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "log_alpha": self.log_alpha.detach().clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        super().load_state_dict(state)
