"""Tiny synthetic data served through the real samplers, shared by the algorithm tests (no tests here).

``ToyData`` defines a small problem as flat arrays (episodes back to back); the first batch it
serves writes it once as a real on-disk dataset (HDF5 shards + manifest, ``data.storage``), and
every batch comes from ``TransitionSampler`` / ``SequenceSampler`` on it, collated into the typed
``TransitionBatch`` / ``SequenceBatch`` the trainer feeds (docs/architecture.md). So the tests
drive every algorithm through ``update(batch, step)`` with exactly the trainer's batches, without
the simulator and without a second implementation of padding, next observations or returns-to-go.

The contract tests cover every registered algorithm: ``ALGORITHMS`` is the registry's list, and
each family has a tiny config here (``tiny_config``).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fusiondrive.algos.registry import get_algorithm, list_algorithms
from fusiondrive.data.batch import SequenceBatch, TransitionBatch
from fusiondrive.data.schema import SHARD_PATTERN
from fusiondrive.data.storage import EpisodeRecord, write_manifest, write_shard
from fusiondrive.spec import DataSpec
from tests.algos.helpers_fusion import TINY as TINY_TRANSFORMER

STATE_DIM = 6
LIDAR_DIM = 8
BEV_SHAPE = (36, 36, 5)


@dataclass
class ToyData:
    """Episodes stored flat: ``obs[m]`` has one row per step plus ``final[m]`` per episode."""

    obs: dict[str, np.ndarray]
    final: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    terminals: np.ndarray
    episode_starts: np.ndarray
    episode_lengths: np.ndarray
    horizon: int
    # The on-disk copy and its samplers, made on first use.
    _store: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def modalities(self) -> tuple[str, ...]:
        return tuple(self.obs)

    @property
    def num_steps(self) -> int:
        return len(self.actions)

    @property
    def episode_returns(self) -> np.ndarray:
        return np.add.reduceat(self.rewards, self.episode_starts)

    @property
    def episode_costs(self) -> np.ndarray:
        return np.add.reduceat(self.costs, self.episode_starts)

    def spec(self, cost_limit: float = 1.0) -> DataSpec:
        return DataSpec(
            modalities=self.modalities,
            obs_shapes={m: tuple(v.shape[1:]) for m, v in self.obs.items()},
            obs_mean={m: v.mean(0) for m, v in self.obs.items() if m != "bev"},
            obs_std={m: v.std(0) for m, v in self.obs.items() if m != "bev"},
            horizon=self.horizon,
            max_episode_return=float(self.episode_returns.max()),
            max_episode_cost=float(self.episode_costs.max()),
            cost_limit=cost_limit,
        )

    # -- the real dataset and samplers ---------------------------------------------------------
    def dataset(self):
        """The problem as an ``OfflineDataset`` (written to a temporary directory once)."""
        if "dataset" not in self._store:
            from fusiondrive.data import OfflineDataset

            self._store["tmp"] = tempfile.TemporaryDirectory(prefix="toydata-")
            self._store["dataset"] = OfflineDataset(self.write(Path(self._store["tmp"].name) / "data"))
        return self._store["dataset"]

    def write(self, directory: Path) -> Path:
        """Write the episodes as a dataset directory (one shard) and return it."""
        records = []
        for e, (start, length) in enumerate(zip(self.episode_starts, self.episode_lengths, strict=True)):
            rows = slice(int(start), int(start + length))
            terminals = self.terminals[rows].astype(bool)
            zeros = np.zeros(int(length), np.float32)
            steps = {
                "actions": self.actions[rows],
                "rewards": self.rewards[rows],
                "costs": self.costs[rows],
                "cost_collision": zeros,
                "cost_out_of_road": zeros,
                "cost_overspeed": zeros,
                "terminals": terminals,
                "timeouts": np.r_[np.zeros(int(length) - 1, bool), not terminals[-1]],
                "speed_kph": zeros,
            }
            info = {
                "index": e,
                "seeds": e,
                "driver_seeds": e,
                "roads": "straight",
                "levels": "normal",
                "sources": "idm",
                "drivers": "normal",
                "target_speed_kph": 30.0,
                "acc_factor": 1.0,
                "deacc_factor": -5.0,
                "distance_wanted": 10.0,
                "time_wanted": 1.5,
                "lane_change": False,
                "action_noise": 0.0,
                "success": not terminals[-1],
                "arrival": not terminals[-1],
                "collision": bool(terminals[-1]),
                "out_of_road": False,
                "overspeed_steps": 0,
                "route_completion": 1.0,
            }
            observations = {m: v[rows] for m, v in self.obs.items()}
            finals = {m: v[e] for m, v in self.final.items()}
            records.append(EpisodeRecord(observations, finals, steps, info))
        directory.mkdir(parents=True, exist_ok=True)
        write_shard(directory / SHARD_PATTERN.format(0), records, {"unit": 0})
        write_manifest(
            directory,
            dataset_id="toy",
            env_config={
                "roads": ["straight"],
                "traffic_density": 0.1,
                "traffic_style": "normal",
                "horizon": int(self.horizon),
                "modalities": list(self.modalities),
            },
            collection={"preset": "test", "seed": 0, "episodes": len(records)},
            created_by="tests/algos/helpers_baselines.py",
        )
        return directory

    def _sampler(self, kind: str, *args: Any):
        key = (kind, *args)
        if key not in self._store:
            from fusiondrive.data import SequenceSampler, TransitionSampler

            dataset = self.dataset()
            if kind == "transition":
                self._store[key] = TransitionSampler(dataset)
            else:
                horizon, reward_scale, cost_scale = args
                self._store[key] = SequenceSampler(dataset, horizon, None, reward_scale, cost_scale)
            # Every episode in order: item i is (the window ending at) global step i.
            assert np.array_equal(self._store[key].step_indices, np.arange(self.num_steps))
        return self._store[key]

    def transition_batch(
        self, batch_size: int, rng: np.random.Generator, steps: np.ndarray | None = None
    ) -> TransitionBatch:
        """A ``TransitionSampler`` batch at random steps; ``steps`` restricts the draw (e.g. to
        filtered episodes)."""
        pool = np.arange(self.num_steps) if steps is None else steps
        sampler = self._sampler("transition")
        return sampler.batch_type.from_sampler(sampler.batch(rng.choice(pool, size=batch_size)))

    def sequence_batch(
        self, batch_size: int, horizon: int, rng: np.random.Generator, reward_scale=1.0, cost_scale=1.0
    ) -> SequenceBatch:
        """A ``SequenceSampler`` batch: windows of ``horizon`` steps ending at random steps."""
        sampler = self._sampler("sequence", int(horizon), float(reward_scale), float(cost_scale))
        ends = rng.integers(0, self.num_steps, size=batch_size)
        return sampler.batch_type.from_sampler(sampler.batch(ends))


def _observations(rng: np.random.Generator, steps: int, modalities) -> dict[str, np.ndarray]:
    obs = {}
    if "state" in modalities:
        obs["state"] = (rng.normal(size=(steps, STATE_DIM)) * 3.0 + 5.0).astype(np.float32)
    if "lidar" in modalities:
        obs["lidar"] = rng.random((steps, LIDAR_DIM), dtype=np.float32)
    if "bev" in modalities:
        obs["bev"] = rng.integers(0, 256, size=(steps, *BEV_SHAPE), dtype=np.uint8)
    return obs


def _assemble(rng, lengths, modalities, actions_fn, rewards_fn, costs_fn, horizon, terminal_fn) -> ToyData:
    lengths = np.asarray(lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    steps = int(lengths.sum())
    obs = _observations(rng, steps, modalities)
    final = _observations(rng, len(lengths), modalities)
    actions = actions_fn(obs).astype(np.float32)
    terminals = np.zeros(steps, dtype=bool)
    terminals[starts + lengths - 1] = terminal_fn(len(lengths))
    return ToyData(
        obs=obs,
        final=final,
        actions=actions,
        rewards=rewards_fn(actions).astype(np.float32),
        costs=costs_fn(actions).astype(np.float32),
        terminals=terminals,
        episode_starts=starts,
        episode_lengths=lengths,
        horizon=horizon,
    )


def imitation_data(seed: int = 0, episodes: int = 12, modalities=("state", "lidar")) -> ToyData:
    """Actions a smooth function of the (normalized) state; reward and cost depend on the action."""
    rng = np.random.default_rng(seed)
    weights = rng.normal(size=(STATE_DIM, 2)).astype(np.float32) * 0.5

    def actions_fn(obs):
        state = obs["state"] if "state" in obs else np.zeros((len(next(iter(obs.values()))), STATE_DIM))
        return np.tanh(((state - 5.0) / 3.0) @ weights)

    return _assemble(
        rng,
        rng.integers(5, 20, size=episodes),
        modalities,
        actions_fn,
        rewards_fn=lambda a: 1.0 - np.abs(a[:, 0]),
        costs_fn=lambda a: (a[:, 1] > 0.5).astype(np.float32),
        horizon=20,
        terminal_fn=lambda n: rng.random(n) < 0.5,
    )


SAFE_ACTION = np.array([-0.7, -0.7], dtype=np.float32)
UNSAFE_ACTION = np.array([0.7, 0.7], dtype=np.float32)


def one_step_constrained(
    seed: int = 0, episodes: int = 400, unsafe_fraction: float = 0.6, states: int = 8
) -> ToyData:
    """One-step episodes from a few distinct start states (each seen with both behaviours):
    UNSAFE (reward 1, cost 1) in ``unsafe_fraction`` of them, SAFE (reward 0.5, cost 0) in the
    rest. Under a budget below 1 the answer is SAFE in every state; imitating all the data leans
    towards UNSAFE (the majority). Distinct states repeat exactly, so no model can tell the
    behaviours apart by memorizing per-sample noise."""
    rng = np.random.default_rng(seed)
    base = _observations(rng, states, ("state", "lidar"))
    which = np.arange(episodes) % states
    # Exactly ``unsafe_fraction`` of each state's visits are unsafe, so the majority behaviour is
    # UNSAFE in every state, not just on average (batches are drawn at random, order is moot).
    visit = np.arange(episodes) // states
    unsafe = visit < round(unsafe_fraction * episodes / states)
    actions = np.where(unsafe[:, None], UNSAFE_ACTION, SAFE_ACTION)
    actions = np.clip(actions + rng.normal(scale=0.05, size=(episodes, 2)), -1, 1).astype(np.float32)
    return ToyData(
        obs={m: v[which] for m, v in base.items()},
        final={m: v[which] for m, v in base.items()},
        actions=actions,
        rewards=np.where(unsafe, 1.0, 0.5).astype(np.float32),
        costs=unsafe.astype(np.float32),
        terminals=np.ones(episodes, dtype=bool),
        episode_starts=np.arange(episodes),
        episode_lengths=np.ones(episodes, dtype=int),
        horizon=1,
    )


# Every registered algorithm (variants included), so a new one is covered without editing a list.
ALGORITHMS = tuple(list_algorithms())

# Small networks so every test trains in about a second on a shared CPU; one per family (an
# entry's class's own name), shared by its registered variants with their switch on top.
TINY_CONFIGS: dict[str, dict] = {
    "fusion": dict(TINY_TRANSFORMER, batch_size=16, lr=1e-3, context_length=4, warmup_steps=1),
    "dt": dict(TINY_TRANSFORMER, batch_size=16, lr=1e-3, context_length=4, warmup_steps=1),
    "bc-safe": dict(hidden=(32, 32), batch_size=64, lr=1e-3, bev_features=16),
    "bcq-lag": dict(hidden=(32, 32), batch_size=64, bev_features=16, num_candidates=4),
    "bear-lag": dict(
        hidden=(32, 32), batch_size=64, bev_features=16, num_backup_samples=4, num_mmd_samples=4
    ),
    "cpq": dict(hidden=(32, 32), batch_size=64, bev_features=16),
    "icil": dict(hidden=(32, 32), batch_size=64, lr=1e-3, bev_features=16, causal_dim=8, noise_dim=4),
    "bnn": dict(hidden=(32, 32), batch_size=64, lr=1e-3, bev_features=16),
    "gsa": dict(hidden=(32, 32), batch_size=64, lr=3e-3, bev_features=16, num_experts=4),
    "fisor": dict(hidden=(32, 32), actor_hidden=(32, 32), batch_size=64, bev_features=16, act_candidates=4),
    "cdt": dict(
        batch_size=16,
        lr=1e-3,
        context_length=4,
        embed_dim=32,
        n_layers=1,
        n_heads=2,
        dropout=0.0,
        feature_dim=16,
        latent_dim=16,
        encoder_hidden=32,
        warmup_steps=1,
    ),
}

# The supervised term of each family that must fall on learnable data (TD losses of critics
# also fall here from their random start, so they are checked too).
FALLING_LOSSES: dict[str, tuple[str, ...]] = {
    "fusion": ("loss/act",),
    "dt": ("loss/act",),
    "bc-safe": ("bc_loss",),
    "bcq-lag": ("vae_loss", "reward_critic_loss"),
    "bear-lag": ("vae_loss", "reward_critic_loss"),
    "cpq": ("vae_loss", "reward_critic_loss"),
    "icil": ("bc_loss", "loss"),
    "bnn": ("nll",),
    "gsa": ("nll",),
    "fisor": ("actor_loss", "reward_critic_loss"),
    "cdt": ("loss/nll",),
}


def family(name: str) -> str:
    return get_algorithm(name).family


def tiny_config(name: str) -> dict[str, Any]:
    """The family's tiny config with the entry's own switch on top (as presets are layered)."""
    entry = get_algorithm(name)
    return {**TINY_CONFIGS[entry.family], **entry.overrides}


def make_algorithm(name: str, data: ToyData, cost_limit: float = 1.0, **overrides):
    entry = get_algorithm(name)
    values = {**tiny_config(name), "modalities": data.modalities, **overrides}
    return entry.cls(entry.cls.config_cls(**values), data.spec(cost_limit))


def batch_for(name: str, algo, data: ToyData, rng: np.random.Generator, size: int | None = None):
    """A batch of the algorithm's sampler type, as the trainer would draw it."""
    size = size or algo.config.batch_size
    if get_algorithm(name).sampler_kind == "sequence":
        c = algo.config
        return data.sequence_batch(size, c.context_length, rng, c.reward_scale, c.cost_scale)
    return data.transition_batch(size, rng)
