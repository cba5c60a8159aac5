"""Networks shared by the baselines, written once.

Everything here works on a flat feature vector produced by ``ObsEncoder`` (normalized state and
lidar, plus BEV CNN features when the config asks for BEV). The pieces:

- ``ObsEncoder`` — observation dict -> feature vector (normalization from the dataset).
- ``QEnsemble`` — ``n`` independent Q(s, a) heads (twin critics are ``n=2``).
- ``VAE`` — conditional behaviour model of actions given the state (BCQ, BEAR, CPQ).
- ``GaussianActor`` / ``DeterministicActor`` / ``PerturbationActor`` — policies.
- ``PIDLagrangian`` — the Lagrange multiplier on the cost constraint (Stooke et al., 2020).
- ``per_step_cost_threshold`` — the episodic budget kappa as a threshold on discounted cost Q.
- ``FeedForwardPolicy`` — wraps any ``obs -> action`` function as a ``fusiondrive.policy.Policy``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from fusiondrive.algos.base import AlgoConfig
from fusiondrive.errors import UserError
from fusiondrive.models.distributions import TanhGaussian, clamp_log_std
from fusiondrive.models.encoders import BevEncoder, EncoderConfig
from fusiondrive.models.mlp import mlp
from fusiondrive.models.normalize import ObsNormalizer
from fusiondrive.policy import Policy
from fusiondrive.spec import IMAGE_MODALITIES, VECTOR_MODALITIES, DataSpec, manifest_cost_limit

BEV_CHANNELS = EncoderConfig().bev_channels  # the same CNN widths as FUSION's BEV encoder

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


# ---------------------------------------------------------------------------------------------
# Observations


class ObsEncoder(nn.Module):
    """Observation dict -> one feature vector.

    Vector modalities are normalized with the dataset statistics (``ObsNormalizer``) and
    concatenated; BEV goes through the shared BEV CNN. With vectors only the encoder has no
    parameters, so sharing it between networks costs nothing.
    """

    def __init__(self, spec: DataSpec, modalities: Sequence[str], bev_features: int = 128):
        super().__init__()
        unknown = [m for m in modalities if m not in VECTOR_MODALITIES + IMAGE_MODALITIES]
        if unknown:
            raise UserError(
                f"unknown modalities {unknown}; use a subset of {VECTOR_MODALITIES + IMAGE_MODALITIES}"
            )
        missing = [m for m in modalities if m not in spec.modalities]
        if missing:
            raise UserError(
                f"config modalities {missing} are not in the data spec {list(spec.modalities)}; "
                "pick modalities the dataset has"
            )
        self.modalities = tuple(modalities)
        self.vector_modalities = tuple(m for m in self.modalities if m in VECTOR_MODALITIES)
        sub_spec = DataSpec(
            modalities=self.modalities,
            obs_shapes={m: spec.obs_shapes[m] for m in self.modalities},
            obs_mean={m: v for m, v in spec.obs_mean.items() if m in self.modalities},
            obs_std={m: v for m, v in spec.obs_std.items() if m in self.modalities},
        )
        self.normalizer = ObsNormalizer(sub_spec)
        self.out_dim = sum(int(np.prod(spec.obs_shapes[m])) for m in self.vector_modalities)
        self.bev: nn.Module | None = None
        if "bev" in self.modalities:
            self.bev = _BevFeatures(spec.obs_shapes["bev"], bev_features)
            self.out_dim += bev_features

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        normalized = self.normalizer(obs)
        parts = [normalized[m] for m in self.vector_modalities]
        if self.bev is not None:
            parts.append(self.bev(normalized["bev"]))
        return torch.cat(parts, dim=-1)


class _BevFeatures(nn.Module):
    """The shared BEV CNN (``models.encoders.BevEncoder``) over any leading dims, with a ReLU so
    the features sit on the same footing as the normalized vectors they are concatenated with."""

    def __init__(self, bev_shape: Sequence[int], out_features: int):
        super().__init__()
        self.cnn = BevEncoder(tuple(bev_shape), BEV_CHANNELS, out_features)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        lead = bev.shape[:-3]
        out = torch.relu(self.cnn(bev.reshape(-1, *bev.shape[-3:])))
        return out.reshape(*lead, -1)


# ---------------------------------------------------------------------------------------------
# Critics


class QEnsemble(nn.Module):
    """``n`` independent critics Q_i(s, a); ``forward`` returns ``[n, B]``."""

    def __init__(self, feature_dim: int, action_dim: int, hidden: Sequence[int], n: int = 2):
        super().__init__()
        self.heads = nn.ModuleList(mlp(feature_dim + action_dim, hidden, 1) for _ in range(n))

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([features, action], dim=-1)
        return torch.stack([head(x).squeeze(-1) for head in self.heads])


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging ``target <- (1 - tau) target + tau source``."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters(), strict=True):
            t.lerp_(s, tau)


# ---------------------------------------------------------------------------------------------
# Behaviour model


class VAE(nn.Module):
    """Conditional VAE of actions given state features: ``q(z | s, a)``, ``p(a | s, z)``.

    The decoder's output is tanh-squashed into the action box. Sampling uses the prior clipped
    to [-0.5, 0.5] per latent dim (Fujimoto et al., 2019), which keeps samples near the data.
    """

    LATENT_CLIP = 0.5

    def __init__(self, feature_dim: int, action_dim: int, latent_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.latent_dim = latent_dim
        self.encoder = mlp(feature_dim + action_dim, hidden, 2 * latent_dim)
        self.decoder = mlp(feature_dim + latent_dim, hidden, action_dim)

    def encode(self, features: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.encoder(torch.cat([features, action], -1)).chunk(2, -1)
        return mean, log_std.clamp(-4.0, 15.0)

    def decode(self, features: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        if z is None:
            shape = (*features.shape[:-1], self.latent_dim)
            z = torch.randn(shape, device=features.device).clamp(-self.LATENT_CLIP, self.LATENT_CLIP)
        return torch.tanh(self.decoder(torch.cat([features, z], -1)))

    def kl(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """KL(q(z | s, a) || N(0, I)) per sample ``[B]``: large for actions the data never shows."""
        mean, log_std = self.encode(features, action)
        return 0.5 * (mean.pow(2) + (2 * log_std).exp() - 2 * log_std - 1.0).sum(-1)

    def loss(
        self, features: torch.Tensor, action: torch.Tensor, kl_weight: float
    ) -> tuple[torch.Tensor, dict]:
        """ELBO loss: reconstruction MSE + ``kl_weight`` KL. Returns (loss, metrics)."""
        mean, log_std = self.encode(features, action)
        z = mean + log_std.exp() * torch.randn_like(mean)
        recon = self.decode(features, z)
        recon_loss = (recon - action).pow(2).sum(-1).mean()
        kl = 0.5 * (mean.pow(2) + (2 * log_std).exp() - 2 * log_std - 1.0).sum(-1).mean()
        return recon_loss + kl_weight * kl, {"vae_recon": recon_loss.item(), "vae_kl": kl.item()}


# ---------------------------------------------------------------------------------------------
# Actors


class GaussianActor(nn.Module):
    """State features -> tanh-squashed diagonal Gaussian over actions."""

    def __init__(self, feature_dim: int, action_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.net = mlp(feature_dim, hidden, 2 * action_dim)

    def forward(self, features: torch.Tensor) -> TanhGaussian:
        mean, log_std = self.net(features).chunk(2, -1)
        return TanhGaussian(mean, clamp_log_std(log_std))


class DeterministicActor(nn.Module):
    """State features -> action in [-1, 1]."""

    def __init__(self, feature_dim: int, action_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.net = mlp(feature_dim, hidden, action_dim, output_activation=nn.Tanh)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


class PerturbationActor(nn.Module):
    """BCQ's perturbation model: ``a + phi * tanh(xi(s, a))``, clipped to [-1, 1]."""

    def __init__(self, feature_dim: int, action_dim: int, hidden: Sequence[int], phi: float):
        super().__init__()
        self.phi = phi
        self.net = mlp(feature_dim + action_dim, hidden, action_dim, output_activation=nn.Tanh)

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return (action + self.phi * self.net(torch.cat([features, action], -1))).clamp(-1.0, 1.0)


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
# Policy wrapper


class FeedForwardPolicy(Policy):
    """A memoryless policy: ``act`` runs ``act_fn`` (torch obs dict -> ``[B, A]`` actions) without
    gradients on the given device. The caller puts its modules in eval mode."""

    def __init__(self, act_fn: Callable[[dict[str, torch.Tensor]], torch.Tensor], modalities, device):
        self.act_fn = act_fn
        self.modalities = tuple(modalities)
        self.device = torch.device(device)

    def reset(self, batch_size=1, *, target_return=None, cost_budget=None, envs=None) -> None:
        """Nothing to reset: the policy has no memory and ignores return/cost targets."""

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        tensors = {m: torch.as_tensor(np.asarray(obs[m]), device=self.device) for m in self.modalities}
        with torch.no_grad():
            action = self.act_fn(tensors)
        return action.clamp(-1.0, 1.0).cpu().numpy().astype(np.float32)


def module_state(modules: dict[str, nn.Module], optimizers: dict[str, torch.optim.Optimizer]) -> dict:
    """Checkpoint helper: every module's and optimizer's state under its name."""
    return {
        "modules": {k: m.state_dict() for k, m in modules.items()},
        "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
    }


def load_module_state(
    state: dict, modules: dict[str, nn.Module], optimizers: dict[str, torch.optim.Optimizer]
) -> None:
    for k, m in modules.items():
        m.load_state_dict(state["modules"][k])
    for k, o in optimizers.items():
        o.load_state_dict(state["optimizers"][k])


# ---------------------------------------------------------------------------------------------
# Config and plumbing shared by the Q-learning baselines (BCQ-Lag, BEAR-Lag, CPQ)


@dataclass
class SafeQConfig(AlgoConfig):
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


def transition_tensors(
    batch: dict[str, torch.Tensor], modalities: Sequence[str], device: torch.device
) -> dict:
    """Move a TransitionSampler batch to ``device``; rewards/costs/dones as float ``[B]``."""
    out: dict[str, Any] = {
        "obs": {m: batch[f"obs/{m}"].to(device) for m in modalities},
        "next_obs": {m: batch[f"next_obs/{m}"].to(device) for m in modalities},
        "actions": batch["actions"].to(device).float(),
    }
    for key in ("rewards", "costs", "dones"):
        out[key] = batch[key].to(device).float().reshape(-1)
    return out


def cost_threshold(spec: DataSpec, gamma: float) -> float:
    """The Q_c threshold of this dataset's budget and horizon (see ``per_step_cost_threshold``)."""
    return per_step_cost_threshold(spec.cost_limit, spec.horizon, gamma)


# ---------------------------------------------------------------------------------------------
# Safe-episode selection shared by the safe imitation baselines (bc-safe, icil, bnn, gsa)


def safe_episodes(episode_costs: np.ndarray, episodes: np.ndarray, cost_limit: float) -> np.ndarray:
    """The subset of ``episodes`` whose episodic cost is strictly below ``cost_limit``.

    With kappa = 1 a collision or leaving the road costs exactly 1 and ends the episode, so
    "cost <= 1" would keep crashed episodes that had no other cost; "< kappa" is the paper's
    "no critical violation occurred".
    """
    episodes = np.asarray(episodes, dtype=np.int64)
    return episodes[np.asarray(episode_costs)[episodes] < cost_limit]


@dataclass
class SafeImitationConfig(AlgoConfig):
    """Fields of every safe imitation baseline."""

    # Train on the episodes whose cost is below kappa only ("safe state and action transition
    # pairs", the paper's IL baselines); false imitates every episode (plain imitation).
    safe_episodes_only: bool = True


class SafeEpisodeSelection:
    """Mixin for an ``Algorithm`` whose config is a ``SafeImitationConfig``: the trainer's
    ``select_episodes`` hook keeps the safe episodes (kappa from the dataset manifest, like the
    ``DataSpec``) unless ``config.safe_episodes_only`` is false."""

    @classmethod
    def select_episodes(cls, dataset: Any, config: SafeImitationConfig, episodes: np.ndarray) -> np.ndarray:
        if not isinstance(config.safe_episodes_only, bool):
            raise UserError(f"safe_episodes_only must be true or false, got {config.safe_episodes_only!r}")
        if not config.safe_episodes_only:
            return np.asarray(episodes, dtype=np.int64)
        cost_limit = manifest_cost_limit(getattr(dataset, "manifest", None))
        return safe_episodes(dataset.episode_costs, episodes, cost_limit)
