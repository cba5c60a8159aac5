"""Tiny data for the FUSION/DT/trainer tests: a hand-made batch and a learnable dataset on disk.

Imported by the other test_fusion*/test_trainer*/test_dt* files (pytest puts this directory on
sys.path); the one test here checks the learnable dataset really is what the others assume.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from fusiondrive.data.schema import SHARD_PATTERN
from fusiondrive.data.storage import write_manifest, write_shard
from fusiondrive.data.synthetic import SYNTHETIC_STATE_DIM, SyntheticSpec, synthetic_episode
from fusiondrive.spec import DataSpec

torch.set_num_threads(1)  # the CI box is shared; OpenMP threads thrash under contention

STATE_DIM = SYNTHETIC_STATE_DIM
TINY = dict(
    embed_dim=32, n_layers=2, n_heads=2, feature_dim=16, latent_dim=16, encoder_hidden=32, dropout=0.0
)


def expert_action(state: np.ndarray) -> np.ndarray:
    """The data's behaviour policy: a fixed smooth function of the ego-state vector."""
    return np.tanh(np.stack([state[..., 0] - 0.5 * state[..., 1], 0.8 * state[..., 2]], axis=-1)).astype(
        np.float32
    )


def write_learnable_dataset(
    directory: Path, episodes: int = 12, modalities: tuple[str, ...] = ("state", "lidar"), seed: int = 0
) -> Path:
    """A real on-disk dataset whose actions are ``expert_action(state)``, so imitation is learnable."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    spec = SyntheticSpec(episodes=episodes, min_length=8, max_length=24, modalities=modalities, seed=seed)
    rng = np.random.default_rng(seed)
    records = []
    for i in range(episodes):
        record = synthetic_episode(rng, i, spec)
        record.steps["actions"] = expert_action(record.observations["state"])
        records.append(record)
    for unit, first in enumerate(range(0, episodes, 4)):
        write_shard(directory / SHARD_PATTERN.format(unit), records[first : first + 4], {"unit": unit})
    write_manifest(
        directory,
        dataset_id="learnable",
        env_config={
            "roads": ["straight", "curve"],
            "traffic_density": 0.15,
            "traffic_style": "normal",
            "horizon": spec.max_length,
            "modalities": list(modalities),
        },
        collection={"preset": "test", "seed": seed, "episodes": episodes},
        created_by="tests/algos/helpers_fusion.py",
    )
    return directory


def tiny_spec(modalities: tuple[str, ...] = ("state", "lidar"), horizon: int = 50) -> DataSpec:
    shapes = {"state": (STATE_DIM,), "lidar": (240,), "bev": (84, 84, 5)}
    return DataSpec(
        modalities=modalities,
        obs_shapes={m: shapes[m] for m in modalities},
        horizon=horizon,
        max_episode_return=30.0,
        max_episode_cost=2.0,
        cost_limit=1.0,
    )


def make_batch(
    spec: DataSpec, size: int = 3, horizon: int = 4, pad: tuple[int, ...] = (), seed: int = 0
) -> dict[str, torch.Tensor]:
    """A sequence batch like ``SequenceSampler``'s, item ``i`` left-padded by ``pad[i]`` steps."""
    gen = torch.Generator().manual_seed(seed)
    batch: dict[str, torch.Tensor] = {}
    for m in spec.modalities:
        shape = (size, horizon, *spec.obs_shapes[m])
        if m == "bev":
            batch[f"obs/{m}"] = torch.randint(0, 256, shape, generator=gen, dtype=torch.uint8)
            batch[f"next_obs/{m}"] = torch.randint(0, 256, shape, generator=gen, dtype=torch.uint8)
        else:
            batch[f"obs/{m}"] = torch.rand(shape, generator=gen)
            batch[f"next_obs/{m}"] = torch.rand(shape, generator=gen)
    batch["actions"] = torch.rand(size, horizon, 2, generator=gen) * 1.6 - 0.8
    for key in ("rewards", "costs", "rtg", "ctg", "next_rtg", "next_ctg"):
        batch[key] = torch.rand(size, horizon, generator=gen)
    batch["timesteps"] = torch.arange(horizon).repeat(size, 1)
    mask = torch.ones(size, horizon, dtype=torch.bool)
    for i, p in enumerate(pad):
        mask[i, :p] = False
    batch["mask"] = mask
    batch["dones"] = torch.zeros(size, horizon, dtype=torch.bool)
    batch["timeouts"] = torch.zeros(size, horizon, dtype=torch.bool)
    return batch
