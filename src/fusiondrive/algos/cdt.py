"""CDT: the Constrained Decision Transformer (Liu et al., 2023).

Per timestep the tokens are ``R_t, C_t, s_t, a_t`` (scaled reward-to-go, cost-to-go, encoded
state, action), embedded with a timestep embedding and run through the shared causal
transformer (``models.transformer``) and state encoder (``models.encoders``). On a batch of
left-padded windows (padding masked everywhere):

- Policy (state-token output, tanh-squashed Gaussian): ``L_act = -log pi(a_t | ...)`` with the
  tanh-corrected log-probability, minus ``alpha H(pi)``, the entropy (estimated with
  ``-log pi`` of a reparameterized sample); the temperature ``alpha`` is learned so that the
  entropy tracks ``target_entropy`` (``L_alpha = alpha (H - target)``, H detached).
- Cost prediction (action-token output): ``L_cost = (c_hat_t - c_t * cost_scale)^2``.
- ``L = L_act - alpha H + w_cost L_cost``.

Return relabelling for infeasible targets: CDT trains on targets beyond the data's
reward/cost Pareto frontier, paired with the best behaviour that meets the cost target, so an
unreachable return request makes the policy respect the budget instead of chasing the return.
Only the batch is at hand here, so the frontier is the batch's: a window whose last step
``(R, C)`` is not beaten in return by any window with cost-to-go <= C is frontier; with
probability ``augment_prob`` such a window's return tokens are raised by the same amount to a
target drawn between its own return and the dataset's best return (``relabel_infeasible``).
Its cost tokens are left unchanged, so the cost target always stays feasible for the
behaviour shown.

Acting: ``reset`` sets ``R_0`` (default: the best episode return) and ``C_0`` (default: kappa);
``observe`` subtracts each step's reward and cost; ``act`` reruns the last ``H`` steps and
takes ``tanh(mean)``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from fusiondrive.algos.base import AlgoConfig, Algorithm
from fusiondrive.algos.registry import register
from fusiondrive.errors import UserError
from fusiondrive.models.encoders import LIDAR_ENCODERS, EncoderConfig, StateEncoder
from fusiondrive.models.heads import PolicyHead
from fusiondrive.models.normalize import ObsNormalizer
from fusiondrive.models.optim import adamw, clip_and_step, minimize, set_lr, warmup_lr
from fusiondrive.models.transformer import CausalTransformer
from fusiondrive.policy import Policy
from fusiondrive.spec import DataSpec

# atanh is infinite at |a| = 1 and expert data brakes fully; take the likelihood just inside.
ACTION_LIKELIHOOD_LIMIT = 0.999
TOKEN_KINDS = ("rtg", "ctg", "state", "action")


@dataclass
class CDTConfig(AlgoConfig):
    batch_size: int = 64
    lr: float = 1e-4
    context_length: int = 10  # H, steps per window
    embed_dim: int = 128
    n_layers: int = 3
    n_heads: int = 4
    dropout: float = 0.1
    feature_dim: int = 64
    latent_dim: int = 64
    encoder_hidden: int = 128
    lidar_encoder: str = "conv"
    reward_scale: float = 0.01  # R tokens: undiscounted reward-to-go times this
    cost_scale: float = 1.0  # C tokens: undiscounted cost-to-go times this
    cost_weight: float = 0.1  # w_cost
    target_entropy: float | None = None  # None: -action_dim
    init_temperature: float = 0.1
    temperature_lr: float = 1e-4
    augment_prob: float = 0.2  # share of frontier windows relabelled with an infeasible return target
    weight_decay: float = 1e-4
    warmup_steps: int = 1000
    grad_clip: float = 0.25
    target_return: float | None = None  # R_0 in reward units; None: the dataset's best episode return
    cost_budget: float | None = None  # C_0 in cost units; None: the cost limit kappa

    def __post_init__(self) -> None:
        if self.embed_dim % self.n_heads:
            raise UserError(
                f"bad CDTConfig: embed_dim {self.embed_dim} must be divisible by n_heads {self.n_heads}"
            )
        if self.lidar_encoder not in LIDAR_ENCODERS:
            raise UserError(f"bad CDTConfig: lidar_encoder must be one of {LIDAR_ENCODERS}")
        if not 0.0 <= self.augment_prob <= 1.0:
            raise UserError(f"bad CDTConfig: augment_prob must be in [0, 1], got {self.augment_prob}")


def relabel_infeasible(
    rtg: torch.Tensor, ctg: torch.Tensor, mask: torch.Tensor, max_return: float, prob: float, generator=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """CDT's relabelling on a batch of windows ``[B, H]`` (scaled units; last position real).

    Returns ``(new_rtg, relabelled [B] bool)``. A relabelled window is on the batch frontier at
    its last step and gets all its real return tokens raised by ``delta = U * (max_return -
    R_last)``; its cost tokens are untouched, so every target pair stays one whose cost the
    window's own behaviour meets.
    """
    r_last, c_last = rtg[:, -1], ctg[:, -1]
    # j dominates i when it reaches more return within i's cost-to-go.
    dominated = ((c_last[None, :] <= c_last[:, None]) & (r_last[None, :] > r_last[:, None])).any(1)
    draw = torch.rand(rtg.shape[0], generator=generator, device=rtg.device)
    relabelled = ~dominated & (draw < prob) & (r_last < max_return)
    fraction = torch.rand(rtg.shape[0], generator=generator, device=rtg.device)
    delta = torch.where(relabelled, fraction * (max_return - r_last), torch.zeros_like(r_last))
    return rtg + delta[:, None] * mask.float(), relabelled


class CDTModel(nn.Module):
    def __init__(self, config: CDTConfig, spec: DataSpec):
        super().__init__()
        self.modalities = tuple(config.modalities)
        width = config.embed_dim
        self.normalizer = ObsNormalizer(
            DataSpec(
                modalities=self.modalities,
                obs_shapes={m: spec.obs_shapes[m] for m in self.modalities},
                obs_mean={m: v for m, v in spec.obs_mean.items() if m in self.modalities},
                obs_std={m: v for m, v in spec.obs_std.items() if m in self.modalities},
            )
        )
        self.encoder = StateEncoder(
            EncoderConfig(
                modalities=self.modalities,
                feature_dim=config.feature_dim,
                latent_dim=config.latent_dim,
                hidden=config.encoder_hidden,
                lidar_encoder=config.lidar_encoder,
            ),
            spec.obs_shapes,
        )
        sizes = {"rtg": 1, "ctg": 1, "state": config.latent_dim, "action": spec.action_dim}
        self.embed = nn.ModuleDict({k: nn.Linear(sizes[k], width) for k in TOKEN_KINDS})
        self.max_timestep = int(spec.horizon)
        self.embed_time = nn.Embedding(self.max_timestep + 1, width)
        self.embed_ln = nn.LayerNorm(width)
        self.transformer = CausalTransformer(width, config.n_layers, config.n_heads, config.dropout)
        self.policy_head = PolicyHead(width, spec.action_dim)
        self.cost_head = nn.Linear(width, 1)

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``{m: [B, H, ...]}`` -> ``[B, H, latent]``."""
        size, horizon = next(iter(obs.values())).shape[:2]
        flat = {m: obs[m].flatten(0, 1) for m in self.modalities}
        return self.encoder(self.normalizer(flat)).view(size, horizon, -1)

    def forward(self, rtg, ctg, latent, actions, timesteps, mask, return_attention=False):
        """Windows ``[B, H]`` -> (state-token outputs, action-token outputs, attention)."""
        size, horizon = mask.shape
        time = self.embed_time(timesteps.long().clamp(0, self.max_timestep))
        values = {"rtg": rtg.unsqueeze(-1), "ctg": ctg.unsqueeze(-1), "state": latent, "action": actions}
        tokens = torch.stack([self.embed_ln(self.embed[k](values[k]) + time) for k in TOKEN_KINDS], dim=2)
        hidden, attention, _ = self.transformer(
            tokens.reshape(size, horizon * len(TOKEN_KINDS), -1),
            mask.repeat_interleave(len(TOKEN_KINDS), dim=1),
            return_attention=return_attention,
        )
        hidden = hidden.view(size, horizon, len(TOKEN_KINDS), -1)
        return hidden[:, :, TOKEN_KINDS.index("state")], hidden[:, :, TOKEN_KINDS.index("action")], attention


@register("cdt")
class CDT(Algorithm):
    name = "cdt"
    description = (
        "Constrained Decision Transformer: (R, C, s, a) tokens, entropy-regularized actor, relabelling"
    )
    config_cls = CDTConfig
    sampler_kind = "sequence"

    def __init__(self, config: CDTConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        self.model = CDTModel(config, spec).to(self.device)
        self.target_entropy = (
            -float(spec.action_dim) if config.target_entropy is None else config.target_entropy
        )
        self.log_temperature = torch.tensor(
            math.log(config.init_temperature), device=self.device, requires_grad=True
        )
        self.optimizer = adamw(self.model.parameters(), config.lr, config.weight_decay)
        self.temperature_optimizer = torch.optim.Adam([self.log_temperature], lr=config.temperature_lr)
        self.max_return_token = float(spec.max_episode_return) * config.reward_scale

    def _inputs(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        b = {k: v.to(self.device) for k, v in batch.items()}
        return {
            "obs": {m: b[f"obs/{m}"] for m in self.config.modalities},
            "actions": b["actions"].float(),
            "costs": b["costs"].float(),
            "rtg": b["rtg"].float(),
            "ctg": b["ctg"].float(),
            "timesteps": b["timesteps"],
            "mask": b["mask"].bool(),
        }

    def losses(self, batch: dict[str, torch.Tensor], augment: bool) -> dict[str, torch.Tensor]:
        c = self.config
        b = self._inputs(batch)
        rtg, relabelled = b["rtg"], torch.zeros(b["rtg"].shape[0], dtype=torch.bool, device=self.device)
        if augment:
            rtg, relabelled = relabel_infeasible(
                rtg, b["ctg"], b["mask"], self.max_return_token, c.augment_prob
            )
        latent = self.model.encode(b["obs"])
        state_out, action_out, _ = self.model(rtg, b["ctg"], latent, b["actions"], b["timesteps"], b["mask"])
        weights = b["mask"].float()
        count = weights.sum().clamp_min(1.0)
        dist = self.model.policy_head(state_out)
        clipped = b["actions"].clamp(-ACTION_LIKELIHOOD_LIMIT, ACTION_LIKELIHOOD_LIMIT)
        nll = (-dist.log_prob(clipped) * weights).sum() / count
        _, sample_log_prob = dist.sample_with_log_prob()
        entropy = (-sample_log_prob * weights).sum() / count
        cost_pred = self.model.cost_head(action_out).squeeze(-1)
        cost_loss = ((cost_pred - b["costs"] * c.cost_scale).pow(2) * weights).sum() / count
        temperature = self.log_temperature.exp().detach()
        total = nll - temperature * entropy + c.cost_weight * cost_loss
        return {
            "total": total,
            "nll": nll,
            "entropy": entropy,
            "cost_loss": cost_loss,
            "relabelled_fraction": relabelled.float().mean(),
        }

    def update(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, float]:
        c = self.config
        self.model.train()
        lr = warmup_lr(c.lr, step, c.warmup_steps)
        set_lr(self.optimizer, lr)
        losses = self.losses(batch, augment=True)
        losses["total"].backward()
        grad_norm = clip_and_step(self.optimizer, c.grad_clip)
        temperature_loss = self.log_temperature.exp() * (losses["entropy"].detach() - self.target_entropy)
        minimize(self.temperature_optimizer, temperature_loss)
        metrics = {f"loss/{k}": float(v.detach()) for k, v in losses.items()}
        metrics.update(
            {"temperature": math.exp(self.log_temperature.item()), "lr": lr, "grad_norm": grad_norm}
        )
        return metrics

    @torch.no_grad()
    def validation_losses(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        self.model.eval()
        return {f"loss/{k}": float(v) for k, v in self.losses(batch, augment=False).items()}

    @torch.no_grad()
    def attention_maps(self, batch: dict[str, torch.Tensor]) -> list[np.ndarray]:
        """Per layer ``[B, heads, L, L]`` (rows = query token), ``L = 4 H``."""
        self.model.eval()
        b = self._inputs(batch)
        latent = self.model.encode(b["obs"])
        _, _, attention = self.model(
            b["rtg"], b["ctg"], latent, b["actions"], b["timesteps"], b["mask"], return_attention=True
        )
        return [a.cpu().numpy() for a in attention]

    def policy(self) -> CDTPolicy:
        return CDTPolicy(self.model, self.config, self.spec, self.device)

    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "log_temperature": self.log_temperature.detach().clone(),
            "temperature_optimizer": self.temperature_optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        with torch.no_grad():
            self.log_temperature.copy_(state["log_temperature"])
        self.temperature_optimizer.load_state_dict(state["temperature_optimizer"])


class CDTPolicy(Policy):
    """Keeps the last ``H`` steps of ``(R, C, z, a, t)`` per environment and reruns the window."""

    def __init__(self, model: CDTModel, config: CDTConfig, spec: DataSpec, device):
        self.model = model
        self.config = config
        self.device = torch.device(device)
        self.default_target_return = (
            float(config.target_return)
            if config.target_return is not None
            else float(spec.max_episode_return)
        )
        self.default_cost_budget = (
            float(config.cost_budget) if config.cost_budget is not None else spec.cost_limit
        )
        self.reset()

    def reset(self, batch_size=1, *, target_return=None, cost_budget=None, envs=None) -> None:
        r0 = self.default_target_return if target_return is None else float(target_return)
        c0 = self.default_cost_budget if cost_budget is None else float(cost_budget)
        self.batch_size = batch_size
        self.rtg = torch.full((batch_size,), r0 * self.config.reward_scale, device=self.device)
        self.ctg = torch.full((batch_size,), c0 * self.config.cost_scale, device=self.device)
        self.t = 0
        self.steps: deque[dict[str, torch.Tensor]] = deque(maxlen=self.config.context_length)

    def observe(self, rewards: np.ndarray, costs: np.ndarray) -> None:
        self.rtg = (
            self.rtg
            - torch.as_tensor(np.asarray(rewards, np.float32), device=self.device) * self.config.reward_scale
        )
        self.ctg = (
            self.ctg
            - torch.as_tensor(np.asarray(costs, np.float32), device=self.device) * self.config.cost_scale
        )

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.model.eval()
        tensors = {
            m: torch.as_tensor(np.asarray(obs[m]), device=self.device)[:, None] for m in self.model.modalities
        }
        latent = self.model.encode(tensors)[:, 0]
        size = latent.shape[0]
        if size != self.batch_size:
            raise ValueError(f"observations have batch {size} but reset() was called with {self.batch_size}")
        step = {
            "rtg": self.rtg.clone(),
            "ctg": self.ctg.clone(),
            "latent": latent,
            # The current action token is not known yet; causality keeps it out of the state token's view.
            "action": torch.zeros(size, self.model.policy_head.gaussian.dim, device=self.device),
            "timestep": torch.full((size,), self.t, dtype=torch.long, device=self.device),
        }
        self.steps.append(step)
        window = {k: torch.stack([s[k] for s in self.steps], dim=1) for k in step}
        mask = torch.ones(window["rtg"].shape, dtype=torch.bool, device=self.device)
        state_out, _, _ = self.model(
            window["rtg"], window["ctg"], window["latent"], window["action"], window["timestep"], mask
        )
        action = self.model.policy_head(state_out[:, -1]).mode()
        step["action"] = action
        self.t += 1
        return action.cpu().numpy().astype(np.float32)
