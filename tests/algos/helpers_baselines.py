"""Tiny synthetic data in the samplers' batch format, shared by the baseline tests (no tests here).

``ToyData`` holds episodes as flat arrays and serves batches with exactly the keys of
``TransitionSampler`` and ``SequenceSampler`` (docs/architecture.md), so every algorithm can be
driven through ``update(batch, step)`` without HDF5 or the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fusiondrive.spec import DataSpec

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

    def _episode_of(self, index: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.episode_starts, index, side="right") - 1

    def _next_obs(self, index: np.ndarray, m: str) -> np.ndarray:
        episode = self._episode_of(index)
        last = index == self.episode_starts[episode] + self.episode_lengths[episode] - 1
        following = self.obs[m][np.minimum(index + 1, self.num_steps - 1)]
        return np.where(last.reshape(-1, *[1] * (following.ndim - 1)), self.final[m][episode], following)

    def transition_batch(
        self, batch_size: int, rng: np.random.Generator, steps: np.ndarray | None = None
    ) -> dict[str, torch.Tensor]:
        """TransitionSampler keys; ``steps`` restricts sampling (e.g. to filtered episodes)."""
        pool = np.arange(self.num_steps) if steps is None else steps
        index = rng.choice(pool, size=batch_size)
        batch = {f"obs/{m}": torch.as_tensor(v[index]) for m, v in self.obs.items()}
        batch.update({f"next_obs/{m}": torch.as_tensor(self._next_obs(index, m)) for m in self.obs})
        batch["actions"] = torch.as_tensor(self.actions[index])
        batch["rewards"] = torch.as_tensor(self.rewards[index])
        batch["costs"] = torch.as_tensor(self.costs[index])
        batch["dones"] = torch.as_tensor(self.terminals[index].astype(np.float32))
        batch["timeouts"] = torch.zeros(batch_size)
        return batch

    def sequence_batch(
        self, batch_size: int, horizon: int, rng: np.random.Generator, reward_scale=1.0, cost_scale=1.0
    ) -> dict[str, torch.Tensor]:
        """SequenceSampler keys: windows of ``horizon`` steps ending at a random step, left-padded."""
        ends = rng.integers(0, self.num_steps, size=batch_size)
        items: dict[str, list] = {}
        for end in ends:
            episode = self._episode_of(np.array([end]))[0]
            start, length = self.episode_starts[episode], self.episode_lengths[episode]
            first = max(start, end - horizon + 1)
            index = np.arange(first, end + 1)
            pad = horizon - len(index)
            suffix_r = np.cumsum(self.rewards[start : start + length][::-1])[::-1]
            suffix_c = np.cumsum(self.costs[start : start + length][::-1])[::-1]
            local = index - start
            fields = {
                **{f"obs/{m}": v[index] for m, v in self.obs.items()},
                **{f"next_obs/{m}": self._next_obs(index, m) for m in self.obs},
                "actions": self.actions[index],
                "rewards": self.rewards[index],
                "costs": self.costs[index],
                "rtg": suffix_r[local] * reward_scale,
                "ctg": suffix_c[local] * cost_scale,
                "next_rtg": np.append(suffix_r, 0.0)[local + 1] * reward_scale,
                "next_ctg": np.append(suffix_c, 0.0)[local + 1] * cost_scale,
                "timesteps": local.astype(np.int64),
                "mask": np.ones(len(index), dtype=bool),
                "dones": self.terminals[index].astype(np.float32),
                "timeouts": np.zeros(len(index), dtype=np.float32),
            }
            for key, value in fields.items():
                padded = np.concatenate([np.zeros((pad, *value.shape[1:]), dtype=value.dtype), value])
                items.setdefault(key, []).append(padded)
        return {k: torch.as_tensor(np.stack(v)) for k, v in items.items()}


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


BASELINES = ("bc-safe", "bcq-lag", "bear-lag", "cpq", "icil", "bnn", "gsa", "cdt")
SEQUENCE_BASELINES = ("cdt",)

# Small networks so every test trains in about a second on a shared CPU.
TINY_CONFIGS: dict[str, dict] = {
    "bc-safe": dict(hidden=(32, 32), batch_size=64, lr=1e-3, bev_features=16),
    "bcq-lag": dict(hidden=(32, 32), batch_size=64, bev_features=16, num_candidates=4),
    "bear-lag": dict(
        hidden=(32, 32), batch_size=64, bev_features=16, num_backup_samples=4, num_mmd_samples=4
    ),
    "cpq": dict(hidden=(32, 32), batch_size=64, bev_features=16),
    "icil": dict(hidden=(32, 32), batch_size=64, lr=1e-3, bev_features=16, causal_dim=8, noise_dim=4),
    "bnn": dict(hidden=(32, 32), batch_size=64, lr=1e-3, bev_features=16),
    "gsa": dict(hidden=(32, 32), batch_size=64, lr=3e-3, bev_features=16, num_experts=4),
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

# The supervised term of each method that must fall on learnable data (TD losses of critics
# also fall here from their random start, so they are checked too).
FALLING_LOSSES: dict[str, tuple[str, ...]] = {
    "bc-safe": ("bc_loss",),
    "bcq-lag": ("vae_loss", "reward_critic_loss"),
    "bear-lag": ("vae_loss", "reward_critic_loss"),
    "cpq": ("vae_loss", "reward_critic_loss"),
    "icil": ("bc_loss", "loss"),
    "bnn": ("nll",),
    "gsa": ("nll",),
    "cdt": ("loss/nll",),
}


def make_algorithm(name: str, data: ToyData, cost_limit: float = 1.0, **overrides):
    from fusiondrive.algos.registry import get_algorithm

    entry = get_algorithm(name)
    values = {**TINY_CONFIGS[name], "modalities": data.modalities, **overrides}
    return entry.cls(entry.cls.config_cls(**values), data.spec(cost_limit))


def batch_for(name: str, algo, data: ToyData, rng: np.random.Generator, size: int | None = None):
    size = size or algo.config.batch_size
    if name in SEQUENCE_BASELINES:
        c = algo.config
        return data.sequence_batch(size, c.context_length, rng, c.reward_scale, c.cost_scale)
    return data.transition_batch(size, rng)
