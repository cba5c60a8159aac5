"""Observation preprocessing shared by every model: dataset-statistics normalization."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from fusiondrive.spec import IMAGE_MODALITIES, DataSpec

# Lidar beams and padding dims can be constant in the data; never divide by ~0.
_MIN_STD = 1e-3


class ObsNormalizer(nn.Module):
    """Vector modalities -> (x - mean) / std from the training data; BEV uint8 -> float in [0, 1],
    channels first. Statistics are buffers, so they travel inside checkpoints."""

    def __init__(self, spec: DataSpec):
        super().__init__()
        self.modalities = tuple(spec.modalities)
        for m in self.modalities:
            if m in IMAGE_MODALITIES:
                continue
            mean = spec.obs_mean.get(m, np.zeros(spec.obs_shapes[m], np.float32))
            std = spec.obs_std.get(m, np.ones(spec.obs_shapes[m], np.float32))
            self.register_buffer(f"mean_{m}", torch.as_tensor(mean, dtype=torch.float32))
            self.register_buffer(f"std_{m}", torch.as_tensor(np.maximum(std, _MIN_STD), dtype=torch.float32))

    def normalize(self, m: str, x: torch.Tensor) -> torch.Tensor:
        if m in IMAGE_MODALITIES:
            # [..., H, W, C] uint8 -> [..., C, H, W] float
            return x.float().div(255.0).movedim(-1, -3)
        return (x.float() - getattr(self, f"mean_{m}")) / getattr(self, f"std_{m}")

    def forward(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {m: self.normalize(m, obs[m]) for m in self.modalities}

    def forward_some(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Normalize only the modalities present in ``obs`` (e.g. just the next frames needed)."""
        return {m: self.normalize(m, x) for m, x in obs.items()}
