"""Sampler batches on their way to a model.

A batch is what a ``DataLoader`` over ``SequenceSampler`` / ``TransitionSampler`` yields: a dict
of tensors under flat string keys (``"obs/state"``, ``"next_obs/bev"``, ``"actions"``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch


def flatten_batch(batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The batch as a plain dict (a collated batch's keys are already flat)."""
    return dict(batch)


def to_device(batch: Mapping[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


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
