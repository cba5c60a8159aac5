"""FISOR: feasibility-guided safe offline RL (Zheng et al., ICLR 2024), with a Gaussian actor in
place of the paper's diffusion actor (docs/baselines.md, "fisor").

FISOR treats safety as a hard constraint (no violation at all, so the budget kappa does not
enter) and splits learning into three supervised problems: where the data can stay safe (a
feasibility value from Hamilton-Jacobi reachability), how good an action is (IQL-style reward
values), and a policy extracted by weighted behaviour cloning.

Per update, on a batch ``(s, a, r, c, s', d)`` (``d``: terminal, not timeout):

0. Constraint signal: ``h = violation_h`` (25) on a step whose cost exceeds ``violation_cost``
   (0: any cost counts), ``h = -1`` otherwise; the reward is normalized like FISOR's,
   ``r~ = r * T / R_max`` (horizon ``T``, best episodic return in the data; FISOR divides by
   ``R_max - R_min``, and ``DataSpec`` holds ``R_max`` only).
1. Actor weights, from the target critics at the data action and the values of ``s``
   (``Q_r = min_i Q_r,i'``, ``Q_h = max_j Q_h,j'``, the pessimistic side of each ensemble)::

       feasible (V_h(s) <= 0):  w = clip(exp(beta_r (Q_r - V_r)), 0, w_r_max) * 1[Q_h <= 0]
       infeasible (V_h(s) > 0): w = clip(exp(beta_c (V_h - Q_h)), 1, w_c_max)

   Inside the feasible region the advantage picks among the actions that keep it (an action
   whose ``Q_h > 0`` leaves it and gets weight 0); outside it only the risk counts, and the
   actions that lower the worst future violation most are imitated most.
   ``L_actor = -mean(w * log pi(a | s))`` (``GaussianActor``, by default a Gaussian over the
   action itself, ``action_likelihood: action``).
2. Values, by expectile regression on the target critics at the data action, ``u = Q - V``::

       L_V_r = mean(|tau_r - 1[u < 0]| u^2)           (expectile tau_r: V_r -> upper tail of Q_r)
       L_V_h = mean(|tau_h - 1[u > 0]| u^2)           (reversed: V_h -> lower tail of Q_h)

   The reversed expectile makes ``V_h(s)`` approach the *smallest* worst-future-violation
   among the actions the data shows at ``s``: optimistic about feasibility, but only within
   the data's support (no out-of-data action is ever queried).
3. Critics, from the updated values at ``s'``::

       y_r = r~ + gamma (1 - d) V_r(s')
       y_h = (1 - gamma) h + gamma max(h, V_h(s'))   (d = 0),   y_h = h   (d = 1)

   ``y_h`` is the discounted HJ-reachability backup: ``Q_h`` approximates the worst violation
   along the future, so ``Q_h <= 0`` means no violation is reached from ``(s, a)``.
   ``L_critic = sum_i (Q_r,i - y_r)^2 + sum_j (Q_h,j - y_h)^2``, then Polyak targets (``tau``).

The encoder is trained by the critics' TD losses; the actor and the value nets read detached
features (as in the safe-Q baselines).

Acting (deterministic): the actor's mode (``act_candidates: 1``, the default). FISOR's own rule,
the action with the lowest ``Q_h`` (max over the target ensemble) among ``act_candidates``
samples, is ``act_candidates: 16`` (the mode and draws at fixed noise). FISOR applies it to
diffusion samples; a Gaussian's draws cover its whole spread, and where ``Q_h`` is flat
(everywhere in the feasible region, ``Q_h`` near -1) the lowest one is a random draw: in the
straight-road drive test (400 updates) the car left the road at step 99 of one of its two
episodes with 16 candidates and kept it in both with the mode (docs/baselines.md, "fisor").

Logged: every loss, ``q_reward``, ``v_reward``, ``q_feasibility``, ``v_feasibility`` (batch
means), ``feasible_fraction`` (share of batch states with ``V_h <= 0``), ``violation_fraction``
(share of batch steps with ``h > 0``), ``weight_mean`` and ``zero_weight_fraction``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from fusiondrive.algos.base import (
    Algorithm,
    FeedForwardPolicy,
    TransitionConfig,
    load_module_state,
    module_state,
)
from fusiondrive.algos.registry import register
from fusiondrive.data.batch import TransitionBatch
from fusiondrive.errors import UserError
from fusiondrive.models.distributions import check_action_likelihood
from fusiondrive.models.mlp import mlp
from fusiondrive.models.nets import GaussianActor, ObsEncoder, QEnsemble, soft_update
from fusiondrive.models.optim import adamw, minimize
from fusiondrive.policy import Policy
from fusiondrive.spec import DataSpec

SAFE_H = -1.0  # h on a step without violation (FISOR's choice; a violation is violation_h > 0)


@dataclass
class FISORConfig(TransitionConfig):
    """Defaults: FISOR's published configuration where a Gaussian actor can take it over
    (``act_candidates`` is the exception)."""

    batch_size: int = 256
    lr: float = 3e-4  # the actor's
    critic_lr: float = 3e-4  # the reward and feasibility critics (and the encoder) and values
    gamma: float = 0.99
    tau: float = 0.005  # Polyak rate of the target critics
    hidden: tuple[int, ...] = (256, 256)  # critics and value nets
    actor_hidden: tuple[int, ...] = (256, 256, 256)
    bev_features: int = 128
    reward_expectile: float = 0.9  # tau_r of V_r
    feasibility_expectile: float = 0.9  # tau_h of the reversed expectile of V_h
    violation_cost: float = 0.0  # a step violates the constraint when its cost exceeds this
    violation_h: float = 25.0  # h on a violating step (FISOR's cost scale); -1 otherwise
    reward_temperature: float = 3.0  # beta_r
    cost_temperature: float = 5.0  # beta_c
    reward_weight_max: float = 100.0  # w_r_max
    cost_weight_max: float = 150.0  # w_c_max
    action_likelihood: str = "action"  # or "pre-tanh" (distributions.ACTION_LIKELIHOODS)
    # Actions scored by Q_h when acting, the mode first, then draws at fixed noise; 1 = the mode
    # (see the module docstring; FISOR scores 16 diffusion samples).
    act_candidates: int = 1

    def __post_init__(self) -> None:
        for name in ("reward_expectile", "feasibility_expectile"):
            value = getattr(self, name)
            if not 0.5 <= value < 1.0:
                raise UserError(f"bad FISORConfig: {name} must be in [0.5, 1), got {value}")
        if self.violation_h <= 0:
            raise UserError(f"bad FISORConfig: violation_h must be > 0, got {self.violation_h}")
        if self.reward_weight_max <= 0 or self.cost_weight_max < 1:
            raise UserError(
                "bad FISORConfig: need reward_weight_max > 0 and cost_weight_max >= 1, got "
                f"{self.reward_weight_max} and {self.cost_weight_max}"
            )
        if self.act_candidates < 1:
            raise UserError(f"bad FISORConfig: act_candidates must be >= 1, got {self.act_candidates}")
        check_action_likelihood(self.action_likelihood)


# ---------------------------------------------------------------------------------------------
# The pieces of the loss (pure functions, tested on hand-made numbers)


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """``|tau - 1[u < 0]| u^2`` with ``u = Q - V``: V above Q costs ``1 - tau``, below it
    ``tau``, so for ``tau > 0.5`` V settles in the upper tail of Q."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return weight * diff.pow(2)


def reversed_expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """``|tau - 1[u > 0]| u^2`` with ``u = Q - V``: V above Q costs ``tau``, below it
    ``1 - tau``, so for ``tau > 0.5`` V settles in the lower tail of Q (towards its minimum)."""
    weight = torch.where(diff > 0, 1.0 - expectile, expectile)
    return weight * diff.pow(2)


def constraint_signal(costs: torch.Tensor, violation_cost: float, violation_h: float) -> torch.Tensor:
    """``h``: ``violation_h`` where the step's cost exceeds ``violation_cost``, ``-1`` elsewhere."""
    return torch.where(costs > violation_cost, violation_h, SAFE_H).to(costs.dtype)


def feasibility_target(
    h: torch.Tensor, next_v_h: torch.Tensor, dones: torch.Tensor, gamma: float
) -> torch.Tensor:
    """The discounted HJ backup ``(1 - gamma) h + gamma max(h, V_h(s'))``; ``h`` at a terminal."""
    bootstrapped = (1.0 - gamma) * h + gamma * torch.maximum(h, next_v_h)
    return dones * h + (1.0 - dones) * bootstrapped


def policy_weights(
    q_r: torch.Tensor,
    v_r: torch.Tensor,
    q_h: torch.Tensor,
    v_h: torch.Tensor,
    config: FISORConfig,
) -> torch.Tensor:
    """FISOR's behaviour-cloning weights (step 1 of the module docstring). The exponents are
    clipped before ``exp`` (the same clip as clipping the weight), so no weight overflows."""
    reward_weight = torch.exp(
        (config.reward_temperature * (q_r - v_r)).clamp(max=math.log(config.reward_weight_max))
    )
    keeps_feasible = (q_h <= 0).to(q_r.dtype)
    risk_weight = torch.exp(
        (config.cost_temperature * (v_h - q_h)).clamp(min=0.0, max=math.log(config.cost_weight_max))
    )
    return torch.where(v_h <= 0, reward_weight * keeps_feasible, risk_weight)


# ---------------------------------------------------------------------------------------------
# The algorithm


@register("fisor")
class FISOR(Algorithm):
    description = (
        "FISOR: HJ feasibility value (reversed expectile), feasibility/advantage-weighted BC, Gaussian actor"
    )
    config_cls = FISORConfig
    # How many actions Q_h chooses among changes only acting (the fixed noise is drawn at load),
    # so one trained run can act either way (evaluate --act act_candidates=16).
    acting_fields = ("act_candidates",)

    def __init__(self, config: FISORConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        c = config
        # FISOR scales returns so the data's range spans the horizon; with only the best return
        # known here the range is taken from 0.
        self.reward_scale = spec.horizon / spec.max_episode_return if spec.max_episode_return > 0 else 1.0
        self.encoder = ObsEncoder(spec, c.modalities, c.bev_features).to(self.device)
        dim, act = self.encoder.out_dim, spec.action_dim
        self.actor = GaussianActor(dim, act, c.actor_hidden, c.action_likelihood).to(self.device)
        self.reward_critic = QEnsemble(dim, act, c.hidden, n=2).to(self.device)
        self.feasibility_critic = QEnsemble(dim, act, c.hidden, n=2).to(self.device)
        self.reward_critic_target = copy.deepcopy(self.reward_critic).requires_grad_(False)
        self.feasibility_critic_target = copy.deepcopy(self.feasibility_critic).requires_grad_(False)
        self.reward_value = mlp(dim, c.hidden, 1).to(self.device)
        self.feasibility_value = mlp(dim, c.hidden, 1).to(self.device)
        critic_params = [
            *self.reward_critic.parameters(),
            *self.feasibility_critic.parameters(),
            *self.encoder.parameters(),
        ]
        value_params = [*self.reward_value.parameters(), *self.feasibility_value.parameters()]
        self.optimizers: dict[str, torch.optim.Optimizer] = {
            "actor": adamw(self.actor.parameters(), c.lr),
            "value": adamw(value_params, c.critic_lr),
            "critic": adamw(critic_params, c.critic_lr),
        }
        # Fixed noise makes acting deterministic; row 0 is zero noise, i.e. the actor's mode.
        generator = torch.Generator().manual_seed(0)
        noise = torch.randn(c.act_candidates - 1, act, generator=generator)
        self.act_noise = torch.cat([torch.zeros(1, act), noise]).to(self.device)

    def modules(self) -> dict[str, nn.Module]:
        """Every network under its checkpoint name."""
        return {
            "encoder": self.encoder,
            "actor": self.actor,
            "reward_critic": self.reward_critic,
            "feasibility_critic": self.feasibility_critic,
            "reward_critic_target": self.reward_critic_target,
            "feasibility_critic_target": self.feasibility_critic_target,
            "reward_value": self.reward_value,
            "feasibility_value": self.feasibility_value,
        }

    def update(self, batch: TransitionBatch, step: int) -> dict[str, float]:
        c = self.config
        features = self.encoder(batch.obs)
        state = features.detach()
        with torch.no_grad():
            next_features = self.encoder(batch.next_obs)
        # 0. constraint signal and normalized reward
        h = constraint_signal(batch.costs, c.violation_cost, c.violation_h)
        rewards = self.reward_scale * batch.rewards

        # 1. weighted behaviour cloning (target critics at the data action, current values)
        with torch.no_grad():
            q_r_data = self.reward_critic_target(state, batch.actions).min(0).values
            q_h_data = self.feasibility_critic_target(state, batch.actions).max(0).values
        v_r = self.reward_value(state).squeeze(-1)
        v_h = self.feasibility_value(state).squeeze(-1)
        weights = policy_weights(q_r_data, v_r.detach(), q_h_data, v_h.detach(), c)
        actor_loss = -(weights * self.actor(state).log_prob(batch.actions)).mean()
        minimize(self.optimizers["actor"], actor_loss)

        # 2. values: expectile (reward) and reversed expectile (feasibility) regression
        reward_value_loss = expectile_loss(q_r_data - v_r, c.reward_expectile).mean()
        feasibility_value_loss = reversed_expectile_loss(q_h_data - v_h, c.feasibility_expectile).mean()
        minimize(self.optimizers["value"], reward_value_loss + feasibility_value_loss)

        # 3. critics: reward Bellman backup and HJ feasibility backup from the values at s'
        with torch.no_grad():
            next_v_r = self.reward_value(next_features).squeeze(-1)
            next_v_h = self.feasibility_value(next_features).squeeze(-1)
            target_r = rewards + c.gamma * (1.0 - batch.dones) * next_v_r
            target_h = feasibility_target(h, next_v_h, batch.dones, c.gamma)
        q_r = self.reward_critic(features, batch.actions)
        q_h = self.feasibility_critic(features, batch.actions)
        reward_critic_loss = sum(F.mse_loss(q, target_r) for q in q_r)
        feasibility_critic_loss = sum(F.mse_loss(q, target_h) for q in q_h)
        minimize(self.optimizers["critic"], reward_critic_loss + feasibility_critic_loss)
        soft_update(self.reward_critic_target, self.reward_critic, c.tau)
        soft_update(self.feasibility_critic_target, self.feasibility_critic, c.tau)

        return {
            "actor_loss": actor_loss.item(),
            "reward_value_loss": reward_value_loss.item(),
            "feasibility_value_loss": feasibility_value_loss.item(),
            "reward_critic_loss": reward_critic_loss.item(),
            "feasibility_critic_loss": feasibility_critic_loss.item(),
            "q_reward": q_r_data.mean().item(),
            "v_reward": v_r.detach().mean().item(),
            "q_feasibility": q_h_data.mean().item(),
            "v_feasibility": v_h.detach().mean().item(),
            "feasible_fraction": (v_h.detach() <= 0).float().mean().item(),
            "violation_fraction": (h > 0).float().mean().item(),
            "weight_mean": weights.mean().item(),
            "zero_weight_fraction": (weights == 0).float().mean().item(),
        }

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Of the mode and the fixed-noise draws, the action with the lowest ``Q_h`` (max over the
        target feasibility ensemble)."""
        features = self.encoder(obs)
        candidates = self.actor(features.unsqueeze(1)).at_noise(self.act_noise)  # [B, N, A]
        batch_size, n = candidates.shape[:2]
        repeated = features.unsqueeze(1).expand(-1, n, -1)
        q_h = self.feasibility_critic_target(repeated, candidates).max(0).values  # [B, N]
        best = q_h.argmin(1)
        return candidates[torch.arange(batch_size, device=best.device), best]

    def policy(self) -> Policy:
        return FeedForwardPolicy(self.act, self.config.modalities, self.device)

    def state_dict(self) -> dict[str, Any]:
        return module_state(self.modules(), self.optimizers)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_module_state(state, self.modules(), self.optimizers)
