"""Tiny data for the FUSION/DT/trainer tests: real sampler batches and a learnable dataset on disk.

Imported by the test_fusion*/test_trainer*/test_dt*/test_cdt files and the baseline helpers
(test_fusion_learning checks the learnable dataset really is what the others assume).
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from fusiondrive.algos.fusion import FusionAlgorithm, FusionConfig
from fusiondrive.data.batch import SequenceBatch
from fusiondrive.data.schema import SHARD_PATTERN
from fusiondrive.data.storage import write_manifest, write_shard
from fusiondrive.data.synthetic import (
    SYNTHETIC_STATE_DIM,
    SyntheticSpec,
    synthetic_episode,
    write_synthetic_dataset,
)
from fusiondrive.errors import UserError
from fusiondrive.spec import LEADER_DIM, DataSpec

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
    shapes = {"state": (STATE_DIM,), "lidar": (240,), "leader": (LEADER_DIM,), "bev": (84, 84, 5)}
    return DataSpec(
        modalities=modalities,
        obs_shapes={m: shapes[m] for m in modalities},
        horizon=horizon,
        max_episode_return=30.0,
        max_episode_cost=2.0,
        cost_limit=1.0,
    )


# Datasets behind make_batch, one per modality set, written once per test session.
_BATCH_DATA: dict[tuple[str, ...], Any] = {}
BATCH_EPISODE_LENGTHS = (12, 24)  # every window of H <= 12 steps exists with any left padding


def _batch_dataset(modalities: tuple[str, ...]):
    if modalities not in _BATCH_DATA:
        from fusiondrive.data import OfflineDataset

        tmp = tempfile.TemporaryDirectory(prefix="fusion-batches-")
        low, high = BATCH_EPISODE_LENGTHS
        spec = SyntheticSpec(episodes=6, min_length=low, max_length=high, modalities=modalities, seed=11)
        write_synthetic_dataset(Path(tmp.name) / "data", spec)
        _BATCH_DATA[modalities] = (tmp, OfflineDataset(Path(tmp.name) / "data"))
    return _BATCH_DATA[modalities][1]


def make_batch(
    spec: DataSpec,
    size: int = 3,
    horizon: int = 4,
    pad: tuple[int, ...] = (),
    seed: int = 0,
    reward_scale: float = 1.0,
    cost_scale: float = 1.0,
) -> SequenceBatch:
    """``size`` windows of the real ``SequenceSampler`` on a synthetic dataset of ``spec``'s
    modalities (and shapes: 19-dim state, 240 beams, 84x84x5 BEV), item ``i`` left-padded by
    ``pad[i]`` steps (the window ending at step ``horizon - 1 - pad[i]`` of an episode; items past
    ``pad`` have a full context and end at a random later step). Random episodes, by ``seed``."""
    from fusiondrive.data import SequenceSampler

    if horizon > BATCH_EPISODE_LENGTHS[0]:
        raise ValueError(f"make_batch serves windows of at most {BATCH_EPISODE_LENGTHS[0]} steps")
    dataset = _batch_dataset(tuple(spec.modalities))
    sampler = SequenceSampler(dataset, horizon, tuple(spec.modalities), reward_scale, cost_scale)
    rng = np.random.default_rng(seed)
    items = []
    for i in range(size):
        episode = int(rng.integers(dataset.num_episodes))
        length = int(dataset.episode_lengths[episode])
        p = pad[i] if i < len(pad) else 0
        end = horizon - 1 - p if p > 0 else int(rng.integers(horizon - 1, length))
        items.append(int(dataset.episode_starts[episode]) + end)  # every episode: item = step index
    batch = sampler.batch_type.from_sampler(sampler.batch(items))
    expected = torch.ones(size, horizon, dtype=torch.bool)
    for i, p in enumerate(pad):
        expected[i, :p] = False
    assert torch.equal(batch.mask, expected)
    return batch


def window_batch(mask: torch.Tensor, obs: dict[str, torch.Tensor], **fields: torch.Tensor) -> SequenceBatch:
    """A hand-made ``SequenceBatch`` of windows ``[B, H]`` (a policy's own trace, a made-up
    problem): the given fields, zeros for the rest (``next_obs``: zeros shaped like ``obs``)."""
    size, horizon = mask.shape
    zeros = torch.zeros(size, horizon)
    defaults: dict[str, Any] = {
        "next_obs": {m: torch.zeros_like(v) for m, v in obs.items()},
        "actions": torch.zeros(size, horizon, 2),
        **{k: zeros for k in ("rewards", "costs", "rtg", "ctg", "next_rtg", "next_ctg", "dones", "timeouts")},
        "timesteps": torch.arange(horizon).repeat(size, 1),
    }
    return SequenceBatch(mask=mask, obs=obs, **{**defaults, **fields})


def check_guard_needs_its_observation(make_policy, modality: str, **off: Any) -> None:
    """A guard's policy (``make_policy()``) asks the evaluator for ``modality`` and, acting without
    it, says which observation it reads; with ``off`` (the guard's switch off) it asks for nothing."""
    policy = make_policy()
    assert modality in policy.extra_modalities
    assert make_policy(**off).extra_modalities == ()
    policy.reset(1)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=f"reads the '{modality}' observation"):
        policy.act({"state": rng.random((1, 19), np.float32), "lidar": rng.random((1, 240), np.float32)})


def check_settings_refused(config_cls, cases: list[tuple[dict[str, Any], str]]) -> None:
    """Each ``(fields, message)`` of ``cases`` builds ``config_cls(**fields)`` and must be refused
    with a UserError that says ``message``."""
    for fields, message in cases:
        with pytest.raises(UserError, match=message):
            config_cls(**fields)


def guard_policy(**fields: Any):
    """The acting policy of a tiny untrained FUSION (state + lidar, H = 4, the cost's speed limit
    40 km/h) with ``fields`` set: what the guard tests drive with made-up world models."""
    torch.manual_seed(0)
    config = FusionConfig(modalities=("state", "lidar"), context_length=4, **{**TINY, **fields})
    spec = dataclasses.replace(tiny_spec(("state", "lidar")), speed_limit_kph=40.0)
    return FusionAlgorithm(config, spec).policy()
