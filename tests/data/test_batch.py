"""Typed batches: a collated sampler dict becomes a SequenceBatch / TransitionBatch with nested
observations and every dtype settled once; ``.to(device)`` moves every field."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, default_collate

from fusiondrive.data.batch import SequenceBatch, TransitionBatch
from fusiondrive.data.sampler import OfflineDataset, SequenceSampler, TransitionSampler
from fusiondrive.data.synthetic import SyntheticSpec, write_synthetic_dataset

MODALITIES = ("state", "lidar", "bev")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> OfflineDataset:
    directory = tmp_path_factory.mktemp("batch") / "d"
    write_synthetic_dataset(directory, SyntheticSpec(episodes=4, min_length=2, max_length=9, seed=2))
    return OfflineDataset(directory)


def _fields(batch) -> dict:
    return {name: getattr(batch, name) for name in batch.__dataclass_fields__}


def _assert_on(batch, device: str) -> None:
    for name, value in _fields(batch).items():
        for tensor in value.values() if isinstance(value, dict) else [value]:
            assert tensor.device.type == device, name


def test_sequence_batch_from_the_sampler(dataset: OfflineDataset):
    sampler = SequenceSampler(dataset, 5, MODALITIES, reward_scale=0.5, cost_scale=2.0)
    assert sampler.batch_type is SequenceBatch
    items = [sampler[i] for i in (0, 3, len(sampler) - 1)]
    raw = default_collate(items)
    batch = SequenceBatch.collate(items)
    assert list(batch.obs) == list(batch.next_obs) == list(MODALITIES)  # the sampler's order
    for m in MODALITIES:
        assert torch.equal(batch.obs[m], raw[f"obs/{m}"]) and torch.equal(
            batch.next_obs[m], raw[f"next_obs/{m}"]
        )
    assert batch.obs["bev"].dtype == torch.uint8 and batch.obs["state"].dtype == torch.float32
    assert batch.actions.shape == (3, 5, 2) and batch.mask.dtype == torch.bool
    assert batch.timesteps.dtype == torch.int64
    for name in ("actions", "rewards", "costs", "rtg", "ctg", "next_rtg", "next_ctg", "dones", "timeouts"):
        value = getattr(batch, name)
        assert value.dtype == torch.float32, name
        assert torch.equal(value, raw[name].float()), name
    assert batch.episode_return.shape == (3,) and batch.episode_cost.dtype == torch.float32
    assert torch.equal(batch.mask, raw["mask"])


def test_sequence_windows_carry_their_episodes_imitation_flag(dataset: OfflineDataset):
    from fusiondrive.algos.fusion import FusionAlgorithm, FusionConfig
    from fusiondrive.errors import UserError

    config = FusionConfig(modalities=("state",), imitate_levels=("cautious", "aggressive"))
    flags = FusionAlgorithm.episode_fields(dataset, config)["episode_imitated"]
    levels = list(dataset.episode_levels)
    assert flags.tolist() == [level in ("cautious", "aggressive") for level in levels] and 0 < flags.sum() < 4
    sampler = SequenceSampler(dataset, 5, ("state",), episode_fields={"episode_imitated": flags})
    items = list(range(len(sampler)))
    batch = SequenceBatch.from_sampler(sampler.batch(items))
    episode = dataset.step_episode[sampler.step_indices]
    assert torch.equal(batch.episode_imitated, torch.from_numpy(flags[episode].astype("float32")))
    assert SequenceSampler(dataset, 5, ("state",)).batch([0]).get("episode_imitated") is None
    assert FusionAlgorithm.episode_fields(dataset, FusionConfig(modalities=("state",))) == {}
    human = FusionConfig(modalities=("state",), imitate_levels=("human",))
    with pytest.raises(UserError, match="imitate_levels names human, which no episode of this dataset has"):
        FusionAlgorithm.episode_fields(dataset, human)
    with pytest.raises(ValueError, match="episode_imitated needs one value per dataset episode"):
        SequenceSampler(dataset, 5, ("state",), episode_fields={"episode_imitated": flags[:2]})
    with pytest.raises(ValueError, match="episode_level is not a per-episode batch field"):
        SequenceSampler(dataset, 5, ("state",), episode_fields={"episode_level": flags})


def test_sequence_windows_carry_their_episodes_pace(dataset: OfflineDataset):
    from types import SimpleNamespace

    from fusiondrive.algos.fusion import FusionAlgorithm, FusionConfig
    from fusiondrive.errors import UserError

    config = FusionConfig(modalities=("state",), pace_input=True, pace_kph=25.0)
    paces = FusionAlgorithm.episode_fields(dataset, config)["episode_pace_kph"]
    assert np.array_equal(paces, np.asarray(dataset.episodes["target_speed_kph"]))
    assert len(set(paces.tolist())) == dataset.num_episodes  # distinct: the test can tell them apart
    sampler = SequenceSampler(dataset, 5, ("state",), episode_fields={"episode_pace_kph": paces})
    batch = SequenceBatch.from_sampler(sampler.batch(list(range(len(sampler)))))
    episode = dataset.step_episode[sampler.step_indices]
    assert torch.equal(batch.episode_pace_kph, torch.from_numpy(paces[episode].astype("float32")))
    assert SequenceSampler(dataset, 5, ("state",)).batch([0]).get("episode_pace_kph") is None
    both = FusionConfig(
        modalities=("state",), pace_input=True, pace_kph=25.0, imitate_levels=("cautious", "aggressive")
    )
    assert sorted(FusionAlgorithm.episode_fields(dataset, both)) == ["episode_imitated", "episode_pace_kph"]
    # A human episode has no target speed: refused with what to do, not trained on a NaN.
    with_human = SimpleNamespace(episodes={"target_speed_kph": np.array([25.0, np.nan, 31.0])})
    refusal = "1 episodes of this dataset have none .* --set pace_input=false --set pace_kph=null"
    with pytest.raises(UserError, match=refusal):
        FusionAlgorithm.episode_fields(with_human, config)
    with pytest.raises(ValueError, match="episode_pace_kph needs one value per dataset episode"):
        SequenceSampler(dataset, 5, ("state",), episode_fields={"episode_pace_kph": paces[:2]})


def test_transition_batch_from_the_sampler(dataset: OfflineDataset):
    sampler = TransitionSampler(dataset, ("state", "bev"))
    assert sampler.batch_type is TransitionBatch
    items = [sampler[i] for i in range(6)]
    raw = default_collate(items)
    batch = TransitionBatch.collate(items)
    assert list(batch.obs) == ["state", "bev"] and torch.equal(batch.next_obs["bev"], raw["next_obs/bev"])
    assert batch.actions.shape == (6, 2)
    for name in ("rewards", "costs", "dones", "timeouts"):
        value = getattr(batch, name)
        assert value.shape == (6,) and value.dtype == torch.float32, name
        assert torch.equal(value, raw[name].float()), name


def test_to_moves_every_field(dataset: OfflineDataset):
    flags = [True] * dataset.num_episodes  # every optional field present
    paces = [30.0] * dataset.num_episodes
    fields = {"episode_imitated": flags, "episode_pace_kph": paces}
    sequence = SequenceBatch.collate([SequenceSampler(dataset, 3, episode_fields=fields)[1]])
    transition = TransitionBatch.collate([TransitionSampler(dataset)[2]])
    for batch in (sequence, transition):
        moved = batch.to("meta")
        _assert_on(moved, "meta")
        _assert_on(batch, "cpu")  # the original is left where it was
        assert type(moved) is type(batch)
    # An optional field a hand-made batch lacks stays None.
    bare = SequenceBatch(**{**_fields(sequence), "episode_return": None, "episode_cost": None})
    assert bare.to("meta").episode_return is None


def test_a_loader_batch_is_what_the_trainer_builds(dataset: OfflineDataset):
    sampler = SequenceSampler(
        dataset,
        4,
        episode_fields={
            "episode_imitated": [True, False] * (dataset.num_episodes // 2),
            "episode_pace_kph": np.arange(dataset.num_episodes, dtype=np.float64) + 20.0,
        },
    )
    raw = next(iter(DataLoader(sampler, batch_size=5)))
    batch = sampler.batch_type.from_sampler(raw)
    same = SequenceBatch.collate([sampler[i] for i in range(5)])
    for name, value in _fields(batch).items():
        other = getattr(same, name)
        if isinstance(value, dict):
            assert all(torch.equal(value[m], other[m]) for m in value), name
        else:
            assert torch.equal(value, other), name
