"""Networks of the transition baselines (bc-safe, bcq-lag, bear-lag, cpq, icil, bnn, gsa, fisor).

Everything here works on a flat feature vector produced by ``ObsEncoder`` (normalized state and
lidar, plus BEV CNN features when the config asks for BEV). The pieces:

- ``ObsEncoder`` — observation dict -> feature vector (normalization from the dataset).
- ``QEnsemble`` — ``n`` independent Q(s, a) heads (twin critics are ``n=2``); ``soft_update``.
- ``VAE`` — conditional behaviour model of actions given the state (BCQ, BEAR, CPQ).
- ``GaussianActor`` / ``DeterministicActor`` / ``PerturbationActor`` — policies.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from fusiondrive.errors import UserError
from fusiondrive.models.distributions import BoundedGaussian, TanhGaussian, action_distribution, clamp_log_std
from fusiondrive.models.encoders import BevEncoder, EncoderConfig
from fusiondrive.models.mlp import mlp
from fusiondrive.models.normalize import ObsNormalizer
from fusiondrive.spec import IMAGE_MODALITIES, VECTOR_MODALITIES, DataSpec

BEV_CHANNELS = EncoderConfig().bev_channels  # the same CNN widths as FUSION's BEV encoder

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
    """State features -> diagonal Gaussian over actions: tanh-squashed (``"pre-tanh"``, the
    sampling actors of the actor-critics) or over the action itself (``"action"``, for imitation
    by likelihood; ``distributions.ACTION_LIKELIHOODS``)."""

    def __init__(
        self, feature_dim: int, action_dim: int, hidden: Sequence[int], likelihood: str = "pre-tanh"
    ):
        super().__init__()
        self.likelihood = likelihood
        self.net = mlp(feature_dim, hidden, 2 * action_dim)

    def forward(self, features: torch.Tensor) -> TanhGaussian | BoundedGaussian:
        mean, log_std = self.net(features).chunk(2, -1)
        return action_distribution(self.likelihood, mean, clamp_log_std(log_std))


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
