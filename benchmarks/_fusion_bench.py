"""Shared pieces of the FUSION benchmarks: configs from the shipped presets and a synthetic batch."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from fusiondrive.algos.presets import build_config
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.data.batch import SequenceBatch
from fusiondrive.spec import DataSpec

STATE_DIM = 19  # any width works; this is about the size of the ego/navigation vector
SHAPES = {"state": (STATE_DIM,), "lidar": (240,), "bev": (84, 84, 5)}


def spec_for(modalities: tuple[str, ...]) -> DataSpec:
    return DataSpec(
        modalities=modalities,
        obs_shapes={m: SHAPES[m] for m in modalities},
        horizon=1000,
        max_episode_return=300.0,
        max_episode_cost=5.0,
    )


def build(name: str, preset: str, device: str, **overrides):
    entry = get_algorithm(name)
    config = dataclasses.replace(build_config(entry, preset), **overrides)
    spec = spec_for(tuple(config.modalities))
    return entry.cls(config, spec, device), config, spec


def shape_update(name: str, preset: str, shape: tuple, **overrides):
    """One training update of algorithm ``name`` (``preset``'s recipe) at ``shape`` = (label, batch,
    context, width, layers, heads), as a function of the step, on a fixed synthetic batch."""
    _, batch, horizon, width, layers, heads = shape
    algo, config, spec = build(
        name,
        preset,
        "cpu",
        batch_size=batch,
        context_length=horizon,
        embed_dim=width,
        n_layers=layers,
        n_heads=heads,
        **overrides,
    )
    data = sequence_batch(spec, config.batch_size, config.context_length, "cpu")
    return lambda step: algo.update(data, step)


def sequence_batch(spec: DataSpec, size: int, horizon: int, device: str, seed: int = 0) -> SequenceBatch:
    gen = torch.Generator().manual_seed(seed)
    batch: dict[str, torch.Tensor] = {}
    for m in spec.modalities:
        shape = (size, horizon, *spec.obs_shapes[m])
        for key in (f"obs/{m}", f"next_obs/{m}"):
            if m == "bev":
                batch[key] = torch.randint(0, 256, shape, generator=gen, dtype=torch.uint8)
            else:
                batch[key] = torch.rand(shape, generator=gen)
        # Like the sampler's windows: the next observation of step t is the observation of t+1.
        batch[f"next_obs/{m}"][:, :-1] = batch[f"obs/{m}"][:, 1:]
    batch["actions"] = torch.rand(size, horizon, 2, generator=gen) * 2 - 1
    for key in ("rewards", "costs", "rtg", "ctg", "next_rtg", "next_ctg"):
        batch[key] = torch.rand(size, horizon, generator=gen)
    batch["timesteps"] = torch.arange(horizon).repeat(size, 1)
    mask = torch.ones(size, horizon, dtype=torch.bool)
    mask[: size // 4, : horizon // 2] = False  # some left padding, like episode starts
    batch["mask"] = mask
    batch["dones"] = batch["timeouts"] = torch.zeros(size, horizon)
    return SequenceBatch.from_sampler(batch).to(device)


def random_obs(spec: DataSpec, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    obs = {}
    for m in spec.modalities:
        if m == "bev":
            obs[m] = rng.integers(0, 256, (batch, *spec.obs_shapes[m]), dtype=np.uint8)
        else:
            obs[m] = rng.random((batch, *spec.obs_shapes[m]), dtype=np.float32)
    return obs
