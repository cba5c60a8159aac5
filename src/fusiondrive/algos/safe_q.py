"""What the Q-learning baselines with a cost critic (BCQ-Lag, BEAR-Lag, CPQ) share.

- ``per_step_cost_threshold`` / ``cost_threshold`` — the episodic budget kappa as a threshold on
  the discounted cost critic Q_c.
- ``PIDLagrangian`` — the Lagrange multiplier on the cost constraint (Stooke et al., 2020).
- ``SafeQConfig`` / ``SafeQAlgorithm`` — the common fields and the common plumbing: the
  constructor (encoder, behaviour VAE, actor, twin reward and cost critics with their Polyak
  targets, three optimizers), the modules list, the encoder step, the VAE step, the target
  update and the checkpoint I/O. Each method's file keeps its own critic backup and actor loss
  in its ``update``.
"""

from __future__ import annotations

import abc
import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from fusiondrive.algos.base import (
    Algorithm,
    FeedForwardPolicy,
    TransitionConfig,
    load_module_state,
    module_state,
)
from fusiondrive.data.batch import TransitionBatch
from fusiondrive.models.nets import VAE, ObsEncoder, QEnsemble, soft_update
from fusiondrive.models.optim import adamw, minimize
from fusiondrive.policy import Policy
from fusiondrive.spec import DataSpec

# ---------------------------------------------------------------------------------------------
# Budget conversion


def per_step_cost_threshold(cost_limit: float, horizon: int, gamma: float) -> float:
    """The episodic cost budget ``kappa`` as a threshold on the discounted cost critic Q_c(s, a).

    A critic estimates ``Q_c = E[sum_t gamma^t c_t]``, not the undiscounted episodic cost the
    constraint is written in. Spreading the budget evenly over the horizon ``T`` (``kappa / T``
    per step) and discounting gives::

        threshold = (kappa / T) * sum_{t<T} gamma^t = (kappa / T) * (1 - gamma^T) / (1 - gamma)

    It equals ``kappa`` for ``gamma = 1`` and ``kappa / T`` for ``gamma = 0``.
    """
    if cost_limit < 0 or horizon <= 0 or not 0.0 <= gamma <= 1.0:
        raise ValueError(
            f"need cost_limit >= 0, horizon > 0, gamma in [0, 1]; got {cost_limit}, {horizon}, {gamma}"
        )
    if gamma == 1.0:
        return float(cost_limit)
    return float(cost_limit / horizon * (1.0 - gamma**horizon) / (1.0 - gamma))


def cost_threshold(spec: DataSpec, gamma: float) -> float:
    """The Q_c threshold of this dataset's budget and horizon (see ``per_step_cost_threshold``)."""
    return per_step_cost_threshold(spec.cost_limit, spec.horizon, gamma)


# ---------------------------------------------------------------------------------------------
# Lagrange multiplier


class PIDLagrangian:
    """PID-controlled Lagrange multiplier on ``cost <= threshold`` (Stooke et al., 2020).

    Each ``update(cost)`` feeds the constraint error ``e = cost - threshold``: the integral
    term accumulates ``ki * e`` (kept >= 0), the proportional term is ``kp * e`` and the
    derivative term ``kd * max(0, d cost)`` on a smoothed cost. ``lambda = clip(P + I + D, 0,
    max)``: it rises while the cost exceeds the threshold and decays back when it does not.
    """

    def __init__(
        self,
        threshold: float,
        kp: float = 0.05,
        ki: float = 0.01,
        kd: float = 0.01,
        init: float = 0.0,
        max_value: float = 100.0,
        cost_smoothing: float = 0.95,
    ):
        self.threshold = float(threshold)
        self.kp, self.ki, self.kd = kp, ki, kd
        self.max_value = max_value
        self.cost_smoothing = cost_smoothing
        self.integral = float(init)
        self.smoothed_cost: float | None = None
        self.previous_smoothed_cost: float | None = None
        self.value = float(np.clip(init, 0.0, max_value))

    def update(self, cost: float) -> float:
        error = float(cost) - self.threshold
        self.integral = max(0.0, self.integral + self.ki * error)
        self.previous_smoothed_cost = self.smoothed_cost
        if self.smoothed_cost is None:
            self.smoothed_cost = float(cost)
        else:
            self.smoothed_cost = self.cost_smoothing * self.smoothed_cost + (1 - self.cost_smoothing) * float(
                cost
            )
        derivative = 0.0
        if self.previous_smoothed_cost is not None:
            derivative = max(0.0, self.smoothed_cost - self.previous_smoothed_cost)
        self.value = float(
            np.clip(self.kp * error + self.integral + self.kd * derivative, 0.0, self.max_value)
        )
        return self.value

    def state_dict(self) -> dict[str, Any]:
        return {
            "integral": self.integral,
            "smoothed_cost": self.smoothed_cost,
            "previous_smoothed_cost": self.previous_smoothed_cost,
            "value": self.value,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.integral = float(state["integral"])
        self.smoothed_cost = state["smoothed_cost"]
        self.previous_smoothed_cost = state["previous_smoothed_cost"]
        self.value = float(state["value"])


# ---------------------------------------------------------------------------------------------
# Config


@dataclass
class SafeQConfig(TransitionConfig):
    """Fields of every actor-critic baseline with a cost critic."""

    batch_size: int = 256
    gamma: float = 0.99  # discount of reward and cost critics; enters the kappa -> Q_c threshold
    tau: float = 0.005  # Polyak rate of the target critics
    hidden: tuple[int, ...] = (256, 256)
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    vae_lr: float = 3e-4
    vae_latent_dim: int = 8  # the behaviour VAE's latent size (BCQ: 2 x action dim is common)
    vae_kl_weight: float = 0.5
    bev_features: int = 128  # size of the BEV CNN output when "bev" is among the modalities
    # PID Lagrangian gains on ``Q_c(s, pi(s)) <= threshold`` (Stooke et al., 2020)
    pid_kp: float = 0.1
    pid_ki: float = 0.003
    pid_kd: float = 0.01
    lagrangian_max: float = 100.0


# ---------------------------------------------------------------------------------------------
# The shared base


class SafeQAlgorithm(Algorithm):
    """Encoder, behaviour VAE, actor (``make_actor``), twin reward and cost critics and their
    Polyak targets, built in this order; optimizers ``vae``, ``actor`` and ``critic`` (the
    encoder, parameter-free unless BEV is used, learns from the critics' TD errors).

    A subclass defines ``make_actor``, ``update`` (its critic backup and actor loss, using
    ``encode``, ``vae_step`` and ``update_targets``) and ``act``; it sets ``self.lagrangian =
    self.pid_lagrangian()`` when it has a multiplier (saved with the checkpoint), and extends
    ``modules()`` with any further network.
    """

    config: SafeQConfig

    def __init__(self, config: SafeQConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        c = config
        self.threshold = cost_threshold(spec, c.gamma)
        self.encoder = ObsEncoder(spec, c.modalities, c.bev_features).to(self.device)
        dim, act = self.encoder.out_dim, spec.action_dim
        self.vae = VAE(dim, act, c.vae_latent_dim, c.hidden).to(self.device)
        self.actor = self.make_actor(dim, act).to(self.device)
        self.reward_critic = QEnsemble(dim, act, c.hidden, n=2).to(self.device)
        self.cost_critic = QEnsemble(dim, act, c.hidden, n=2).to(self.device)
        self.reward_critic_target = copy.deepcopy(self.reward_critic).requires_grad_(False)
        self.cost_critic_target = copy.deepcopy(self.cost_critic).requires_grad_(False)
        critic_params = [
            *self.reward_critic.parameters(),
            *self.cost_critic.parameters(),
            *self.encoder.parameters(),
        ]
        self.optimizers: dict[str, torch.optim.Optimizer] = {
            "vae": adamw(self.vae.parameters(), c.vae_lr),
            "actor": adamw(self.actor.parameters(), c.actor_lr),
            "critic": adamw(critic_params, c.critic_lr),
        }
        self.lagrangian: PIDLagrangian | None = None

    @abc.abstractmethod
    def make_actor(self, feature_dim: int, action_dim: int) -> nn.Module:
        """The method's actor on ``feature_dim`` state features."""

    @abc.abstractmethod
    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Deterministic actions ``[B, A]`` for a torch observation dict."""

    def pid_lagrangian(self) -> PIDLagrangian:
        """A multiplier on ``Q_c <= threshold`` with the config's PID gains."""
        c = self.config
        return PIDLagrangian(self.threshold, c.pid_kp, c.pid_ki, c.pid_kd, max_value=c.lagrangian_max)

    def modules(self) -> dict[str, nn.Module]:
        """Every network under its checkpoint name."""
        return {
            "encoder": self.encoder,
            "vae": self.vae,
            "actor": self.actor,
            "reward_critic": self.reward_critic,
            "cost_critic": self.cost_critic,
            "reward_critic_target": self.reward_critic_target,
            "cost_critic_target": self.cost_critic_target,
        }

    def encode(self, batch: TransitionBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Features of ``s`` (with gradients, for the critics) and of ``s'`` (without)."""
        features = self.encoder(batch.obs)
        with torch.no_grad():
            next_features = self.encoder(batch.next_obs)
        return features, next_features

    def vae_step(self, state: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """One step on the behaviour VAE's ELBO loss (``state``: detached features)."""
        vae_loss, vae_metrics = self.vae.loss(state, actions, self.config.vae_kl_weight)
        minimize(self.optimizers["vae"], vae_loss)
        return vae_loss, vae_metrics

    def update_targets(self) -> None:
        """Polyak step of the target critics."""
        soft_update(self.reward_critic_target, self.reward_critic, self.config.tau)
        soft_update(self.cost_critic_target, self.cost_critic, self.config.tau)

    def policy(self) -> Policy:
        return FeedForwardPolicy(self.act, self.config.modalities, self.device)

    def state_dict(self) -> dict[str, Any]:
        state = module_state(self.modules(), self.optimizers)
        if self.lagrangian is not None:
            state["lagrangian"] = self.lagrangian.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_module_state(state, self.modules(), self.optimizers)
        if self.lagrangian is not None:
            self.lagrangian.load_state_dict(state["lagrangian"])
