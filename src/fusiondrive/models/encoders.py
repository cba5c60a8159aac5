"""The state encoder phi: one encoder per observation modality, fused into one state vector.

Paper, Definition "Factorizable State Space": the state splits into ego/navigation vector,
240-beam lidar and an 84x84x5 bird's-eye view (and, where a dataset records it, the lane's leader:
fusiondrive.spec). Each gets its own encoder; their features are
concatenated and mapped to the state representation ``z = phi(s)`` that the transformer embeds
as the state token and that the bisimulation loss shapes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from fusiondrive.models.mlp import mlp

LIDAR_ENCODERS = ("conv", "mlp")


@dataclass
class EncoderConfig:
    modalities: tuple[str, ...] = ("state", "lidar")
    feature_dim: int = 64  # per-modality feature width
    latent_dim: int = 64  # width of phi(s)
    hidden: int = 128  # hidden width of the vector encoders
    lidar_encoder: str = "conv"
    bev_channels: tuple[int, ...] = (16, 32, 32)


class LidarConvEncoder(nn.Module):
    """1-D convolution around the beam ring: neighbouring beams see neighbouring obstacles."""

    def __init__(self, beams: int, feature_dim: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv1d(1, 16, kernel_size=5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv1d(16, 16, kernel_size=5, stride=2, padding=2),
            nn.ReLU(),
        )
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, 1, beams)).numel()
        self.out = nn.Linear(flat, feature_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.conv(x.unsqueeze(1)).flatten(1))


class BevEncoder(nn.Module):
    """Small strided CNN for the [C, 84, 84] bird's-eye view (already float in [0, 1])."""

    def __init__(self, shape_hwc: tuple[int, int, int], channels: tuple[int, ...], feature_dim: int):
        super().__init__()
        height, width, in_ch = shape_hwc
        layers: list[nn.Module] = []
        specs = [(8, 4), (4, 2), (3, 1)]
        for i, out_ch in enumerate(channels):
            kernel, stride = specs[min(i, len(specs) - 1)]
            layers += [nn.Conv2d(in_ch, out_ch, kernel, stride), nn.ReLU()]
            in_ch = out_ch
        self.conv = nn.Sequential(*layers)
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, shape_hwc[2], height, width)).numel()
        self.out = nn.Linear(flat, feature_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.conv(x).flatten(1))


class StateEncoder(nn.Module):
    """phi: normalized observations ``{m: [N, ...]}`` -> per-modality features -> ``z`` [N, latent]."""

    def __init__(self, config: EncoderConfig, obs_shapes: dict[str, tuple[int, ...]]):
        super().__init__()
        self.modalities = tuple(config.modalities)
        encoders: dict[str, nn.Module] = {}
        for m in self.modalities:
            shape = tuple(obs_shapes[m])
            if m in ("state", "leader", "traffic", "route"):
                encoders[m] = mlp(shape[0], [config.hidden], config.feature_dim)
            elif m == "lidar":
                if config.lidar_encoder == "conv":
                    encoders[m] = LidarConvEncoder(shape[0], config.feature_dim)
                else:
                    encoders[m] = mlp(shape[0], [config.hidden], config.feature_dim)
            elif m == "bev":
                encoders[m] = BevEncoder(shape, config.bev_channels, config.feature_dim)
            else:
                raise ValueError(f"no encoder for modality {m!r}")
        self.encoders = nn.ModuleDict(encoders)
        self.fuse = nn.Sequential(
            nn.ReLU(),
            nn.Linear(config.feature_dim * len(self.modalities), config.latent_dim),
            nn.LayerNorm(config.latent_dim),
        )

    def components(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {m: self.encoders[m](obs[m]) for m in self.modalities}

    def fuse_components(self, features: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.fuse(torch.cat([features[m] for m in self.modalities], dim=-1))

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.fuse_components(self.components(obs))
