"""Reading a dataset for training: the episode table, windows for sequence models, transitions.

``OfflineDataset`` loads the small per-step fields and vector observations (state, lidar)
into RAM, concatenated over shards, and leaves image observations (BEV) on disk: a sampler
reads the frames a window needs from the shard holding that episode (an episode never spans
shards). HDF5 handles are opened lazily in whichever process reads, so a sampler can be
handed to a multi-worker ``DataLoader``: each worker opens its own handles; none is pickled.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from fusiondrive.data import schema
from fusiondrive.data.batch import EPISODE_FIELDS, SequenceBatch, TransitionBatch
from fusiondrive.data.storage import (
    open_shard,
    read_episode_column,
    read_field,
    read_manifest,
    shard_metadata,
)
from fusiondrive.errors import UserError
from fusiondrive.spec import IMAGE_MODALITIES, front_gap_m

# Open shard handles per process; past this many the least recently used one is closed. The paper
# preset has 375 shards: all stay open, so random windows never pay for re-opening a file.
MAX_OPEN_SHARDS = 400


class OfflineDataset:
    """A collected dataset: manifest, episode table, in-RAM vector data, lazily-read images."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.manifest: dict[str, Any] = read_manifest(self.path)
        self.modalities: tuple[str, ...] = tuple(self.manifest["modalities"])
        self.obs_shapes: dict[str, tuple[int, ...]] = {
            m: tuple(shape) for m, shape in self.manifest["obs_shapes"].items()
        }
        self.fingerprint: str = self.manifest["fingerprint"]
        self.scenario_seeds: set[int] = {int(s) for s in self.manifest["scenario_seeds"]}
        self.shard_files: list[str] = [entry["file"] for entry in self.manifest["shards"]]
        self._load()
        self._handles: OrderedDict[int, h5py.File] = OrderedDict()

    # -- loading -------------------------------------------------------------------------
    def _load(self) -> None:
        steps: dict[str, list[np.ndarray]] = {name: [] for name in schema.STEP_FIELDS}
        vectors = [m for m in self.modalities if m not in IMAGE_MODALITIES]
        obs: dict[str, list[np.ndarray]] = {m: [] for m in vectors}
        finals: dict[str, list[np.ndarray]] = {m: [] for m in self.modalities}
        episodes: dict[str, list[np.ndarray]] = {name: [] for name in schema.EPISODE_FIELDS}
        shard_of_episode: list[np.ndarray] = []
        offset = 0
        for shard_index, name in enumerate(self.shard_files):
            path = self.path / name
            with open_shard(path) as h5:
                shard_metadata(h5, path)
                lengths = read_field(h5, path, f"{schema.EPISODES_GROUP}/lengths")
                num_steps = int(lengths.sum())
                for field_name in schema.EPISODE_FIELDS:
                    episodes[field_name].append(read_episode_column(h5, path, field_name))
                for field_name in schema.STEP_FIELDS:
                    data = read_field(h5, path, field_name)
                    if len(data) != num_steps:
                        raise UserError(
                            f"shard {name} is damaged (field {field_name}: {len(data)} rows, episodes "
                            f"say {num_steps}); re-run the collection"
                        )
                    steps[field_name].append(data)
                for m in vectors:
                    obs[m].append(read_field(h5, path, f"{schema.OBS_GROUP}/{m}"))
                for m in self.modalities:
                    finals[m].append(read_field(h5, path, f"{schema.FINAL_OBS_GROUP}/{m}"))
                for m in IMAGE_MODALITIES:
                    if m in self.modalities and h5[f"{schema.OBS_GROUP}/{m}"].shape[0] != num_steps:
                        raise UserError(
                            f"shard {name} is damaged (field {schema.OBS_GROUP}/{m}: wrong "
                            "number of rows); re-run the collection"
                        )
            episodes["starts"][-1] = episodes["starts"][-1] + offset
            shard_of_episode.append(np.full(len(lengths), shard_index, dtype=np.int64))
            offset += num_steps

        self.steps = {name: np.concatenate(parts) for name, parts in steps.items()}
        self.observations = {m: np.concatenate(parts) for m, parts in obs.items()}
        self.final_observations = {m: np.concatenate(parts) for m, parts in finals.items()}
        self.episodes = {name: np.concatenate(parts) for name, parts in episodes.items()}
        self.episode_shard = np.concatenate(shard_of_episode)
        # Global start of each shard, to turn a global step index into a row of that shard.
        shard_steps = [int(e["steps"]) for e in self.manifest["shards"]]
        self.shard_offsets = np.concatenate([[0], np.cumsum(shard_steps)[:-1]]).astype(np.int64)

        self.num_episodes = len(self.episodes["starts"])
        self.num_steps = offset
        self.episode_starts = self.episodes["starts"]
        self.episode_lengths = self.episodes["lengths"]
        self.episode_returns = self.episodes["returns"]
        self.episode_costs = self.episodes["costs"]
        self.episode_roads = self.episodes["roads"]
        self.episode_levels = self.episodes["levels"]
        self.episode_sources = self.episodes["sources"]
        self.episode_drivers = self.episodes["drivers"]
        # Which episode each step belongs to, and the undiscounted suffix sums within episodes.
        self.step_episode = np.repeat(np.arange(self.num_episodes), self.episode_lengths)
        self.reward_to_go = _suffix_sums(self.steps["rewards"], self.episode_starts, self.episode_lengths)
        self.cost_to_go = _suffix_sums(self.steps["costs"], self.episode_starts, self.episode_lengths)
        crashes = (self.steps["cost_collision"] > 0) | (self.steps["cost_out_of_road"] > 0)
        self.steps_to_crash = _steps_to_next(crashes, self.step_episode)

    @property
    def env_config(self):  # -> fusiondrive.envs.EnvConfig (imported lazily: it pulls in the env package)
        from fusiondrive.envs.config import EnvConfig

        return EnvConfig.from_dict(self.manifest["env_config"])

    def obs_stats(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per-feature mean and std (std floored at 1e-6) of each vector modality, over all steps."""
        stats = {}
        for m, data in self.observations.items():
            mean = data.mean(axis=0, dtype=np.float64).astype(np.float32)
            std = data.std(axis=0, dtype=np.float64).astype(np.float32)
            stats[m] = (mean, np.maximum(std, 1e-6))
        return stats

    def episode_indices(self) -> np.ndarray:
        return np.arange(self.num_episodes)

    def episode_front_gaps_m(self, percentile: float = 5.0) -> np.ndarray:
        """Per episode, this percentile over its steps of the gap ahead (``spec.front_gap_m``), in
        metres: how close the driver let the traffic ahead come. Needs the lidar modality."""
        if "lidar" not in self.observations:
            raise UserError(
                f"{self.path} has no lidar observations; the front gap needs them "
                "(collect with the lidar modality, or drop episode_weight_front_gap_m)"
            )
        gaps = front_gap_m(self.observations["lidar"])
        return np.array(
            [
                np.percentile(gaps[s : s + n], percentile)
                for s, n in zip(self.episode_starts, self.episode_lengths, strict=True)
            ]
        )

    # -- lazy image reads ----------------------------------------------------------------
    def _shard(self, shard_index: int) -> h5py.File:
        handle = self._handles.get(shard_index)
        if handle is None:
            handle = open_shard(self.path / self.shard_files[shard_index])
            self._handles[shard_index] = handle
            while len(self._handles) > MAX_OPEN_SHARDS:
                _, oldest = self._handles.popitem(last=False)
                oldest.close()
        else:
            self._handles.move_to_end(shard_index)
        return handle

    def read_observations(self, modality: str, first: int, last: int) -> np.ndarray:
        """Rows ``first..last`` (global step indices, inclusive, same episode) of one modality."""
        if modality in self.observations:
            return self.observations[modality][first : last + 1]
        shard_index = int(self.episode_shard[self.step_episode[first]])
        offset = int(self.shard_offsets[shard_index])
        path = self.path / self.shard_files[shard_index]
        return read_field(
            self._shard(shard_index),
            path,
            f"{schema.OBS_GROUP}/{modality}",
            np.s_[first - offset : last - offset + 1],
        )

    def close(self) -> None:
        for handle in self._handles.values():
            handle.close()
        self._handles.clear()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_handles"] = OrderedDict()  # never pickle an open HDF5 handle
        return state

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown may have torn h5py down already
            self.close()


def _suffix_sums(values: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    out = np.empty(len(values), dtype=np.float64)
    for start, length in zip(starts, lengths, strict=True):
        segment = values[start : start + length].astype(np.float64)
        out[start : start + length] = np.cumsum(segment[::-1])[::-1]
    return out


def _steps_to_next(events: np.ndarray, step_episode: np.ndarray) -> np.ndarray:
    """Per step, how many steps until the next ``events`` step of the same episode (0: this one);
    ``inf`` if none follows."""
    where = np.flatnonzero(events)
    out = np.full(len(events), np.inf, dtype=np.float32)
    if len(where) == 0:
        return out
    steps = np.arange(len(events))
    following = where[np.minimum(np.searchsorted(where, steps), len(where) - 1)]
    same_episode = (following >= steps) & (step_episode[following] == step_episode)
    out[same_episode] = (following - steps)[same_episode]
    return out


def _check_modalities(dataset: OfflineDataset, modalities: tuple[str, ...] | None) -> tuple[str, ...]:
    if modalities is None:
        return dataset.modalities
    missing = [m for m in modalities if m not in dataset.modalities]
    if missing:
        raise UserError(
            f"dataset {dataset.path} has no {', '.join(missing)} observations (it has "
            f"{', '.join(dataset.modalities)}); collect with them or drop them from the config"
        )
    return tuple(modalities)


def _episode_list(dataset: OfflineDataset, episode_filter: Any) -> np.ndarray:
    if episode_filter is None:
        return dataset.episode_indices()
    episodes = np.asarray(episode_filter, dtype=np.int64).reshape(-1)
    if len(episodes) == 0:
        raise UserError("the episode filter selects no episodes; relax it")
    if episodes.min() < 0 or episodes.max() >= dataset.num_episodes:
        raise ValueError(f"episode_filter indices must be in [0, {dataset.num_episodes})")
    return np.unique(episodes)


def _step_indices(dataset: OfflineDataset, episodes: np.ndarray) -> np.ndarray:
    return np.concatenate(
        [
            np.arange(dataset.episode_starts[e], dataset.episode_starts[e] + dataset.episode_lengths[e])
            for e in episodes
        ]
    )


def _obs_and_next(
    dataset: OfflineDataset,
    modality: str,
    steps: np.ndarray,
    episodes: np.ndarray,
    real: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The observations at global ``steps`` (any leading shape) and their next observations (the
    stored final obs after an episode's last step), zero where ``real`` is False (a window's
    padding). In-RAM modalities are gathered at once; image modalities are read from disk one run
    of consecutive real steps at a time."""
    ends = dataset.episode_starts[episodes] + dataset.episode_lengths[episodes] - 1
    if modality in dataset.observations:
        rows = dataset.observations[modality]
        obs = rows[steps]
        next_obs = rows[np.minimum(steps + 1, dataset.num_steps - 1)]
        at_end = steps == ends
        next_obs[at_end] = dataset.final_observations[modality][episodes[at_end]]
        if real is not None:
            obs[~real] = 0
            next_obs[~real] = 0
        return obs, next_obs
    shape = dataset.obs_shapes[modality]
    obs = np.zeros((*steps.shape, *shape), dtype=dataset.final_observations[modality].dtype)
    next_obs = np.zeros_like(obs)
    flat_obs, flat_next = obs.reshape(-1, *shape), next_obs.reshape(-1, *shape)
    where = np.arange(steps.size) if real is None else np.flatnonzero(real)
    flat_steps, flat_episodes = steps.reshape(-1)[where], episodes.reshape(-1)[where]
    flat_ends = ends.reshape(-1)[where]
    # A window's real rows are consecutive steps of one episode: one read per maximal run, plus
    # the row after it unless the run ends the episode (then the stored final observation).
    breaks = np.flatnonzero((np.diff(flat_steps) != 1) | (np.diff(flat_episodes) != 0)) + 1
    for run_start, run_end in zip(np.r_[0, breaks], np.r_[breaks, len(where)], strict=True):
        first, last = int(flat_steps[run_start]), int(flat_steps[run_end - 1])
        episode, episode_end = int(flat_episodes[run_start]), int(flat_ends[run_start])
        rows = dataset.read_observations(modality, first, min(last + 1, episode_end))
        if last == episode_end:
            rows = np.concatenate([rows, dataset.final_observations[modality][episode][None]])
        flat_obs[where[run_start:run_end]] = rows[:-1]
        flat_next[where[run_start:run_end]] = rows[1:]
    return obs, next_obs


def _zero_padding(values: np.ndarray, real: np.ndarray, dtype: Any = None) -> torch.Tensor:
    """``values`` (B, H, ...) with the padding positions (``real`` False) set to zero."""
    values = np.asarray(values) if dtype is None else np.asarray(values, dtype=dtype)
    real = real.reshape(real.shape + (1,) * (values.ndim - real.ndim))
    return torch.from_numpy(np.where(real, values, np.zeros((), dtype=values.dtype)))


class SequenceSampler(Dataset):
    """Windows of ``horizon`` steps ending at every step of the selected episodes, left-padded.

    Item ``i`` is the window ending at the i-th selected step; the last position is always a
    real step (like a policy's online context), earlier positions before the episode start are
    padding (mask False, zeros). ``rtg``/``ctg`` are undiscounted suffix sums of reward/cost
    from that step to the episode end, times ``reward_scale``/``cost_scale``. ``batch(items)``
    builds many windows at once with array indexing (what ``default_collate`` of the items
    gives, element for element, in a fraction of the time); a batch becomes a ``batch_type``
    (``SequenceBatch.from_sampler``).
    """

    batch_type = SequenceBatch

    def __init__(
        self,
        dataset: OfflineDataset,
        horizon: int,
        modalities: tuple[str, ...] | None = None,
        reward_scale: float = 1.0,
        cost_scale: float = 1.0,
        episode_filter: Any = None,
        episode_fields: Mapping[str, Any] | None = None,
    ):
        if not isinstance(horizon, int) or horizon < 1:
            raise UserError(f"the sequence horizon must be a positive integer, got {horizon!r}")
        self.dataset = dataset
        self.horizon = horizon
        self.modalities = _check_modalities(dataset, modalities)
        self.reward_scale = float(reward_scale)
        self.cost_scale = float(cost_scale)
        self.episodes = _episode_list(dataset, episode_filter)
        self.step_indices = _step_indices(dataset, self.episodes)
        # Per dataset episode, values the algorithm reads (``Algorithm.episode_fields``, e.g.
        # FUSION's imitation flags and paces); each window carries its episode's value under the
        # same name.
        self.episode_fields: dict[str, np.ndarray] = {}
        for name, values in (episode_fields or {}).items():
            if name not in EPISODE_FIELDS:
                known = ", ".join(EPISODE_FIELDS)
                raise ValueError(f"{name} is not a per-episode batch field (those are {known})")
            if np.shape(values) != (dataset.num_episodes,):
                raise ValueError(f"{name} needs one value per dataset episode ({dataset.num_episodes})")
            self.episode_fields[name] = np.asarray(values, dtype=np.float32)

    def __len__(self) -> int:
        return len(self.step_indices)

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        return {key: value[0] for key, value in self.batch([item]).items()}

    def batch(self, items: Any) -> dict[str, torch.Tensor]:
        """The windows of ``items`` stacked on a leading batch axis."""
        ds = self.dataset
        last = self.step_indices[np.asarray(items, dtype=np.int64).reshape(-1)]
        episode = ds.step_episode[last]
        episode_start = ds.episode_starts[episode]
        episode_end = episode_start + ds.episode_lengths[episode] - 1
        # (B, H) global step of each position; padding positions point at the episode's first
        # step (a valid row) and are zeroed below.
        wanted = last[:, None] + np.arange(1 - self.horizon, 1)
        real = wanted >= episode_start[:, None]
        steps = np.maximum(wanted, episode_start[:, None])
        episodes = np.broadcast_to(episode[:, None], steps.shape)
        ends = episode_end[:, None]

        batch: dict[str, torch.Tensor] = {}
        for m in self.modalities:
            obs, next_obs = _obs_and_next(ds, m, steps, episodes, real)
            batch[f"obs/{m}"] = torch.from_numpy(obs)
            batch[f"next_obs/{m}"] = torch.from_numpy(next_obs)
        is_last = steps == ends
        next_steps = np.minimum(steps + 1, ends)
        next_rtg = np.where(is_last, 0.0, ds.reward_to_go[next_steps] * self.reward_scale)
        next_ctg = np.where(is_last, 0.0, ds.cost_to_go[next_steps] * self.cost_scale)
        batch["actions"] = _zero_padding(ds.steps["actions"][steps], real)
        batch["rewards"] = _zero_padding(ds.steps["rewards"][steps], real)
        batch["costs"] = _zero_padding(ds.steps["costs"][steps], real)
        batch["rtg"] = _zero_padding(ds.reward_to_go[steps] * self.reward_scale, real, np.float32)
        batch["ctg"] = _zero_padding(ds.cost_to_go[steps] * self.cost_scale, real, np.float32)
        batch["next_rtg"] = _zero_padding(next_rtg, real, np.float32)
        batch["next_ctg"] = _zero_padding(next_ctg, real, np.float32)
        batch["timesteps"] = _zero_padding(steps - episode_start[:, None], real, np.int64)
        batch["mask"] = torch.from_numpy(real)
        batch["dones"] = _zero_padding(ds.steps["terminals"][steps], real)
        batch["timeouts"] = _zero_padding(ds.steps["timeouts"][steps], real)
        batch["steps_to_crash"] = _zero_padding(ds.steps_to_crash[steps], real)
        # The window's whole episode outcome (raw units): CDT relabels on the episodes' frontier.
        batch["episode_return"] = torch.from_numpy(ds.episode_returns[episode].astype(np.float32))
        batch["episode_cost"] = torch.from_numpy(ds.episode_costs[episode].astype(np.float32))
        for name, values in self.episode_fields.items():
            batch[name] = torch.from_numpy(values[episode])
        return batch


class TransitionSampler(Dataset):
    """Single transitions (s, a, r, c, s', done) of the selected episodes, for Q-learning baselines.

    ``dones`` is True only for a real terminal (collision / off road / arrival-ending step that
    the env terminated), not for a timeout: a timeout's next state still has value. ``batch(items)``
    builds many at once (``default_collate`` of the items, element for element); a batch becomes a
    ``batch_type`` (``TransitionBatch.from_sampler``).
    """

    batch_type = TransitionBatch

    def __init__(
        self,
        dataset: OfflineDataset,
        modalities: tuple[str, ...] | None = None,
        episode_filter: Any = None,
    ):
        self.dataset = dataset
        self.modalities = _check_modalities(dataset, modalities)
        self.episodes = _episode_list(dataset, episode_filter)
        self.step_indices = _step_indices(dataset, self.episodes)

    def __len__(self) -> int:
        return len(self.step_indices)

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        return {key: value[0] for key, value in self.batch([item]).items()}

    def batch(self, items: Any) -> dict[str, torch.Tensor]:
        """The transitions of ``items`` stacked on a leading batch axis."""
        ds = self.dataset
        steps = self.step_indices[np.asarray(items, dtype=np.int64).reshape(-1)]
        episodes = ds.step_episode[steps]
        batch: dict[str, torch.Tensor] = {}
        for m in self.modalities:
            obs, next_obs = _obs_and_next(ds, m, steps, episodes)
            batch[f"obs/{m}"] = torch.from_numpy(obs)
            batch[f"next_obs/{m}"] = torch.from_numpy(next_obs)
        batch["actions"] = torch.from_numpy(ds.steps["actions"][steps])
        for key, name in (
            ("rewards", "rewards"),
            ("costs", "costs"),
            ("dones", "terminals"),
            ("timeouts", "timeouts"),
        ):
            batch[key] = torch.from_numpy(ds.steps[name][steps])
        return batch


class Batches(Dataset):
    """A sampler seen through a batch sampler: item ``[i, j, ...]`` is ``sampler.batch([i, j,
    ...])``. Hand it to a ``DataLoader`` with ``sampler=<batch sampler>, batch_size=None``, so
    every batch is built by array indexing instead of one window at a time and then collated."""

    def __init__(self, sampler: SequenceSampler | TransitionSampler):
        self.sampler = sampler

    def __len__(self) -> int:
        return len(self.sampler)

    def __getitem__(self, items: Any) -> dict[str, torch.Tensor]:
        return self.sampler.batch(items)


def split_episodes(
    dataset: OfflineDataset, val_fraction: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic held-out split by episode: (train_episode_indices, val_episode_indices).

    Stratified by road so every road is in both parts where it has at least two episodes; the
    same (dataset, fraction, seed) always gives the same split.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise UserError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
    rng = np.random.default_rng([seed, int(hashlib.sha256(dataset.fingerprint.encode()).hexdigest()[:8], 16)])
    val: list[int] = []
    for road in sorted(set(dataset.episode_roads.tolist())):
        members = np.flatnonzero(dataset.episode_roads == road)
        count = int(round(val_fraction * len(members)))
        if val_fraction > 0 and len(members) >= 2:
            count = min(max(count, 1), len(members) - 1)
        val.extend(rng.permutation(members)[:count].tolist())
    val_set = np.array(sorted(val), dtype=np.int64)
    train = np.setdiff1d(dataset.episode_indices(), val_set)
    return train, val_set
