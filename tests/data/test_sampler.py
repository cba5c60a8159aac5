"""Samplers: reward/cost-to-go, left padding and masks (property tests), next observations, loaders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fusiondrive.data.sampler import (
    Batches,
    OfflineDataset,
    SequenceSampler,
    TransitionSampler,
    split_episodes,
)
from fusiondrive.data.synthetic import SyntheticSpec, write_synthetic_dataset
from fusiondrive.errors import UserError


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> OfflineDataset:
    directory = tmp_path_factory.mktemp("sampler") / "d"
    write_synthetic_dataset(directory, SyntheticSpec(episodes=9, min_length=1, max_length=25, seed=5))
    return OfflineDataset(directory)


def _episode_of_item(sampler: SequenceSampler, item: int) -> tuple[int, int]:
    step = int(sampler.step_indices[item])
    episode = int(sampler.dataset.step_episode[step])
    return episode, step - int(sampler.dataset.episode_starts[episode])


PROPERTY = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@PROPERTY
@given(
    data=st.data(),
    horizon=st.integers(1, 30),
    reward_scale=st.floats(0.01, 10),
    cost_scale=st.floats(0.01, 10),
)
def test_window_padding_rtg_ctg(
    dataset: OfflineDataset, data, horizon: int, reward_scale: float, cost_scale: float
) -> None:
    sampler = SequenceSampler(dataset, horizon, reward_scale=reward_scale, cost_scale=cost_scale)
    item = data.draw(st.integers(0, len(sampler) - 1))
    batch = sampler[item]
    episode, t = _episode_of_item(sampler, item)
    start = int(dataset.episode_starts[episode])
    length = int(dataset.episode_lengths[episode])
    rewards = dataset.steps["rewards"][start : start + length].astype(np.float64)
    costs = dataset.steps["costs"][start : start + length].astype(np.float64)
    real = min(horizon, t + 1)
    mask = batch["mask"].numpy()
    # Left padding: the last position is always real, real positions are contiguous at the end.
    assert mask[-1] and mask.sum() == real and not mask[: horizon - real].any()
    for position in range(horizon):
        k = t - (horizon - 1 - position)  # the episode step at this position
        if k < 0:
            assert batch["rtg"][position] == 0 and batch["timesteps"][position] == 0
            assert not batch["obs/bev"][position].any() and batch["rewards"][position] == 0
            continue
        assert batch["timesteps"][position] == k
        assert batch["rtg"][position].item() == pytest.approx(
            rewards[k:].sum() * reward_scale, rel=1e-4, abs=1e-4
        )
        assert batch["ctg"][position].item() == pytest.approx(
            costs[k:].sum() * cost_scale, rel=1e-4, abs=1e-4
        )
        next_rtg = rewards[k + 1 :].sum() * reward_scale if k + 1 < length else 0.0
        next_ctg = costs[k + 1 :].sum() * cost_scale if k + 1 < length else 0.0
        assert batch["next_rtg"][position].item() == pytest.approx(next_rtg, rel=1e-4, abs=1e-4)
        assert batch["next_ctg"][position].item() == pytest.approx(next_ctg, rel=1e-4, abs=1e-4)
        assert batch["rewards"][position].item() == pytest.approx(rewards[k], rel=1e-6)
        for m in dataset.modalities:
            expected_obs = dataset.read_observations(m, start + k, start + k)[0]
            if k + 1 < length:
                expected_next = dataset.read_observations(m, start + k + 1, start + k + 1)[0]
            else:
                expected_next = dataset.final_observations[m][episode]
            np.testing.assert_array_equal(batch[f"obs/{m}"][position].numpy(), expected_obs)
            np.testing.assert_array_equal(batch[f"next_obs/{m}"][position].numpy(), expected_next)
    assert batch["dones"][-1].item() == bool(dataset.steps["terminals"][start + t])


@PROPERTY
@given(data=st.data())
def test_transition_matches_dataset(dataset: OfflineDataset, data) -> None:
    sampler = TransitionSampler(dataset)
    item = data.draw(st.integers(0, len(sampler) - 1))
    batch = sampler[item]
    step = int(sampler.step_indices[item])
    episode = int(dataset.step_episode[step])
    last = int(dataset.episode_starts[episode] + dataset.episode_lengths[episode] - 1)
    assert batch["dones"].item() == bool(dataset.steps["terminals"][step])
    assert batch["timeouts"].item() == bool(dataset.steps["timeouts"][step])
    for m in dataset.modalities:
        if step < last:
            expected = dataset.read_observations(m, step + 1, step + 1)[0]
        else:
            expected = dataset.final_observations[m][episode]
        np.testing.assert_array_equal(batch[f"next_obs/{m}"].numpy(), expected)


def test_shapes_and_dtypes(dataset: OfflineDataset) -> None:
    batch = SequenceSampler(dataset, 20)[5]
    assert batch["obs/bev"].shape == (20, 84, 84, 5) and batch["obs/bev"].dtype == torch.uint8
    assert batch["obs/state"].shape == (20, 19) and batch["obs/lidar"].dtype == torch.float32
    assert batch["actions"].shape == (20, 2)
    assert batch["timesteps"].dtype == torch.int64 and batch["mask"].dtype == torch.bool
    for key in ("rewards", "costs", "rtg", "ctg", "next_rtg", "next_ctg", "dones", "timeouts"):
        assert batch[key].shape == (20,)


def test_episode_filter_and_split(dataset: OfflineDataset) -> None:
    train, val = split_episodes(dataset, 0.3, seed=1)
    assert set(train).isdisjoint(val) and len(train) + len(val) == dataset.num_episodes and len(val) > 0
    again_train, again_val = split_episodes(dataset, 0.3, seed=1)
    np.testing.assert_array_equal(val, again_val)
    sampler = SequenceSampler(dataset, 4, episode_filter=val)
    assert len(sampler) == int(dataset.episode_lengths[val].sum())
    assert {int(dataset.step_episode[s]) for s in sampler.step_indices} == set(val.tolist())
    with pytest.raises(UserError, match="selects no episodes"):
        TransitionSampler(dataset, episode_filter=[])
    with pytest.raises(UserError, match="no bev observations"):
        SequenceSampler(_without_bev(dataset), 4, modalities=("bev",))


def _without_bev(dataset: OfflineDataset) -> OfflineDataset:
    clone = object.__new__(OfflineDataset)
    clone.__dict__.update(dataset.__getstate__())
    clone.modalities = ("state", "lidar")
    return clone


@PROPERTY
@given(data=st.data(), horizon=st.integers(1, 30), reward_scale=st.floats(0.01, 10))
def test_a_batch_is_its_items_stacked(
    dataset: OfflineDataset, data, horizon: int, reward_scale: float
) -> None:
    """``batch(items)`` builds all windows at once (array indexing; BEV read in runs of
    consecutive steps across windows): it must equal the items one by one, bit for bit, whatever
    the items' order, repeats and episode boundaries. The items themselves are checked against
    the dataset above."""
    sequences = SequenceSampler(dataset, horizon, reward_scale=reward_scale, cost_scale=0.5)
    transitions = TransitionSampler(dataset)
    for sampler in (sequences, transitions):
        items = data.draw(st.lists(st.integers(0, len(sampler) - 1), min_size=1, max_size=40))
        batch = sampler.batch(items)
        singles = [sampler[i] for i in items]
        assert set(batch) == set(singles[0])
        for key, value in batch.items():
            stacked = torch.stack([single[key] for single in singles])
            assert value.dtype == stacked.dtype and value.shape == stacked.shape, key
            assert value.numpy().tobytes() == stacked.numpy().tobytes(), key


def test_every_window_of_the_dataset_in_one_batch(dataset: OfflineDataset) -> None:
    """Consecutive windows of one episode share rows: the batched BEV read must still give each
    window its own padding and next observations."""
    sampler = SequenceSampler(dataset, 6)
    batch = sampler.batch(np.arange(len(sampler)))
    for i in range(len(sampler)):
        single = sampler[i]
        for key in ("obs/bev", "next_obs/bev", "obs/state", "next_obs/state", "mask", "next_ctg"):
            np.testing.assert_array_equal(batch[key][i].numpy(), single[key].numpy())


def test_multiworker_dataloader_matches_single_process(dataset: OfflineDataset) -> None:
    """The training loop's loader: ``Batches`` over a batch sampler, in spawned worker processes
    (each opens its own HDF5 handles for the BEV frames)."""
    sampler = SequenceSampler(dataset, 6, modalities=("state", "bev"))
    index_batches = [[0, 1, 2, 3], [7, 4, 5, 6]]
    loader = torch.utils.data.DataLoader(
        Batches(sampler),
        sampler=index_batches,
        batch_size=None,
        num_workers=2,
        multiprocessing_context="spawn",
    )
    for loaded, items in zip(loader, index_batches, strict=True):
        direct = sampler.batch(items)
        for key in ("obs/bev", "rtg", "mask"):
            np.testing.assert_array_equal(loaded[key].numpy(), direct[key].numpy())


def test_obs_stats(dataset: OfflineDataset) -> None:
    stats = dataset.obs_stats()
    assert set(stats) == {"state", "lidar"}
    mean, std = stats["lidar"]
    np.testing.assert_allclose(mean, dataset.observations["lidar"].mean(axis=0), rtol=1e-5)
    assert (std > 0).all()


def test_front_gaps_are_a_percentile_of_the_nearest_return_ahead_per_episode(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path / "d", SyntheticSpec(episodes=3, min_length=4, max_length=9, seed=2))
    data = OfflineDataset(tmp_path / "d")
    lidar = data.observations["lidar"]
    lidar[:] = 1.0  # nothing in range on any beam ...
    lidar[:, 120] = 0.1  # ... except right behind the ego, which the gap ahead must ignore
    first, length = int(data.episode_starts[1]), int(data.episode_lengths[1])
    lidar[first : first + length, 5] = np.linspace(0.2, 0.6, length)  # 7.5 degrees right of the heading
    gaps = data.episode_front_gaps_m(percentile=0.0)
    np.testing.assert_allclose(gaps, [50.0, 10.0, 50.0], rtol=1e-6)
    np.testing.assert_allclose(data.episode_front_gaps_m(percentile=100.0)[1], 30.0, rtol=1e-6)


def test_front_gaps_need_lidar(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path / "d", SyntheticSpec(episodes=2, modalities=("state",)))
    with pytest.raises(UserError, match="no lidar observations"):
        OfflineDataset(tmp_path / "d").episode_front_gaps_m()


def test_short_dataset_path(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path / "one", SyntheticSpec(episodes=1, min_length=1, max_length=1))
    one = OfflineDataset(tmp_path / "one")
    batch = SequenceSampler(one, 3)[0]
    assert batch["mask"].tolist() == [False, False, True]
    assert batch["next_rtg"].tolist() == [0.0, 0.0, 0.0]
