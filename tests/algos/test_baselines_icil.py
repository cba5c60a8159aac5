"""ICIL's energy term stays bounded and cannot outweigh imitation: the loss has a floor, the
actor keeps fitting the data, and the policy keeps a car on a straight synthetic track.

Before the fix the energy term also trained the (unbounded) latent dynamics model, which
learned to predict next states far outside the region the (unbounded, piecewise-linear) energy
model was fitted on: ``energy_policy`` fell to about -1,100, the actor's outputs saturated and
the car steered off the road within a few dozen steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.algos.helpers_baselines import ToyData, make_algorithm

torch.set_num_threads(1)

HALF_WIDTH = 2.0  # the track's half width in lateral-offset units
NOISE_DIMS = 4


def _expert_steer(y: np.ndarray, psi: np.ndarray) -> np.ndarray:
    return np.clip(-0.5 * y - 1.0 * psi, -1.0, 1.0)


def _step(y: np.ndarray, psi: np.ndarray, steer: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A kinematic lane keeper: the heading turns with the steering, the offset with the heading."""
    return y + 0.5 * psi, psi + 0.2 * steer


def _observe(y, psi, rng) -> dict[str, np.ndarray]:
    n = len(y)
    state = np.concatenate([np.stack([y, psi], 1), rng.normal(size=(n, NOISE_DIMS))], 1)
    return {"state": state.astype(np.float32), "lidar": rng.random((n, 8), dtype=np.float32)}


def straight_track(seed: int = 0, episodes: int = 60, length: int = 40) -> ToyData:
    """Expert lane keeping from random offsets/headings (slightly noisy steering, constant throttle)."""
    rng = np.random.default_rng(seed)
    y = rng.uniform(-1.5, 1.5, episodes)
    psi = rng.uniform(-0.3, 0.3, episodes)
    obs, actions = [], []
    for _ in range(length + 1):
        obs.append(_observe(y, psi, rng))
        steer = np.clip(_expert_steer(y, psi) + rng.normal(scale=0.05, size=episodes), -1, 1)
        actions.append(np.stack([steer, np.full(episodes, 0.3)], 1))
        y, psi = _step(y, psi, steer)
    # [T + 1, E] -> episode-major flat arrays; the extra step is each episode's final observation.
    flat = {m: np.stack([o[m] for o in obs[:length]], 1).reshape(episodes * length, -1) for m in obs[0]}
    final = {m: obs[length][m] for m in obs[0]}
    return ToyData(
        obs=flat,
        final=final,
        actions=np.stack(actions[:length], 1).reshape(episodes * length, 2).astype(np.float32),
        rewards=np.ones(episodes * length, dtype=np.float32),
        costs=np.zeros(episodes * length, dtype=np.float32),
        terminals=np.zeros(episodes * length, dtype=bool),
        episode_starts=np.arange(episodes) * length,
        episode_lengths=np.full(episodes, length),
        horizon=length,
    )


@pytest.fixture(scope="module")
def trained():
    """ICIL at the quick preset's latent sizes; the old code ran away by step ~400 of this run."""
    data = straight_track()
    torch.manual_seed(0)
    algo = make_algorithm("icil", data, hidden=(64, 64), batch_size=128, causal_dim=32, noise_dim=16)
    rng = np.random.default_rng(0)
    history = [algo.update(data.transition_batch(128, rng), step) for step in range(500)]
    return algo, history


def test_icil_energy_is_bounded_and_imitation_wins(trained):
    algo, history = trained
    c = algo.config
    energies = np.array([row["energy_policy"] for row in history])
    assert energies.min() >= -c.energy_bound  # old code: about -1,700
    # The total loss has a floor: every other term is >= 0 and the energy is > -B.
    assert min(row["loss"] for row in history) >= -c.energy_weight * c.energy_bound
    # Imitation is never traded for energy: over the second half the actor keeps fitting the
    # expert (old code: bc_loss jumped to ~1.6, the actions saturated).
    assert max(row["bc_loss"] for row in history[250:]) < 0.05


def test_icil_policy_stays_on_a_straight_track(trained):
    algo, _ = trained
    policy = algo.policy()
    rng = np.random.default_rng(7)
    y = np.array([-1.2, -0.5, 0.0, 0.6, 1.2])
    psi = np.array([0.2, -0.2, 0.1, 0.0, -0.25])
    policy.reset(len(y))
    worst = 0.0
    for _ in range(80):
        steer = policy.act(_observe(y, psi, rng))[:, 0].astype(np.float64)
        y, psi = _step(y, psi, steer)
        worst = max(worst, float(np.abs(y).max()))
    assert worst < HALF_WIDTH, f"left the track: |offset| reached {worst:.2f}"  # old code: 323
    # ... and it keeps the lane, not just the road: the offsets have settled near the centre.
    assert np.abs(y).max() < 0.5
