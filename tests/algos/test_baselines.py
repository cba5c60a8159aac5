"""Every registered algorithm (the registry's list, variants included): trains on tiny batches of
the real samplers with falling losses, acts deterministically through the Policy interface, and
round-trips its full state (models and optimizers)."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from fusiondrive.algos.registry import get_algorithm
from fusiondrive.policy import Policy
from tests.algos.helpers_baselines import (
    ALGORITHMS,
    FALLING_LOSSES,
    TINY_CONFIGS,
    batch_for,
    family,
    imitation_data,
    make_algorithm,
)

torch.set_num_threads(1)


def _obs(data, rows):
    return {m: v[rows] for m, v in data.obs.items()}


def test_every_registered_family_has_a_tiny_config_and_falling_losses():
    families = {family(name) for name in ALGORITHMS}
    assert families <= TINY_CONFIGS.keys(), "add a tiny config to tests/algos/helpers_baselines.py"
    assert families <= FALLING_LOSSES.keys(), "add the losses that must fall to helpers_baselines.py"


@pytest.mark.parametrize("name", ALGORITHMS)
def test_trains_and_losses_fall(name):
    torch.manual_seed(0)
    data = imitation_data(seed=0)
    algo = make_algorithm(name, data)
    rng = np.random.default_rng(0)
    steps = 60 if get_algorithm(name).sampler_kind == "sequence" else 120
    history = [algo.update(batch_for(name, algo, data, rng), step) for step in range(steps)]
    assert all(np.isfinite(v) for row in history for v in row.values())
    window = steps // 6
    for key in FALLING_LOSSES[family(name)]:
        first = np.mean([row[key] for row in history[:window]])
        last = np.mean([row[key] for row in history[-window:]])
        assert last < first, f"{name}: {key} went {first:.4f} -> {last:.4f}"


@pytest.mark.parametrize("name", ALGORITHMS)
def test_policy_is_batched_bounded_and_deterministic(name):
    torch.manual_seed(1)
    data = imitation_data(seed=1)
    algo = make_algorithm(name, data)
    rng = np.random.default_rng(1)
    for step in range(3):
        algo.update(batch_for(name, algo, data, rng), step)
    policy = algo.policy()
    assert isinstance(policy, Policy)
    obs = _obs(data, np.arange(5))
    actions = []
    for _ in range(2):
        policy.reset(5)
        actions.append(policy.act(obs))
    assert actions[0].shape == (5, 2) and actions[0].dtype == np.float32
    assert np.abs(actions[0]).max() <= 1.0
    np.testing.assert_array_equal(actions[0], actions[1])
    # Different states get different actions (the policy reads its input).
    assert not np.allclose(actions[0][0], actions[0][1:])


@pytest.mark.parametrize("name", ALGORITHMS)
def test_state_dict_round_trip_resumes_exactly(name):
    data = imitation_data(seed=2)
    torch.manual_seed(2)
    trained = make_algorithm(name, data)
    rng = np.random.default_rng(2)
    for step in range(4):
        trained.update(batch_for(name, trained, data, rng), step)
    buffer = io.BytesIO()
    torch.save(trained.state_dict(), buffer)
    buffer.seek(0)
    torch.manual_seed(99)  # a different initialization, overwritten by the load
    restored = make_algorithm(name, data)
    restored.load_state_dict(torch.load(buffer, weights_only=False))

    obs = _obs(data, np.arange(4))
    policies = [trained.policy(), restored.policy()]
    for p in policies:
        p.reset(4)
    np.testing.assert_array_equal(policies[0].act(obs), policies[1].act(obs))

    # One more identical update on both: same metrics, so optimizer and multiplier state came along.
    batch = batch_for(name, trained, data, np.random.default_rng(5))
    torch.manual_seed(7)
    after_trained = trained.update(batch, 4)
    torch.manual_seed(7)
    after_restored = restored.update(batch, 4)
    assert after_trained.keys() == after_restored.keys()
    for key in after_trained:
        assert after_trained[key] == pytest.approx(after_restored[key], rel=1e-5, abs=1e-6), key


BEV_MEMBERS = {"bnn": dict(members=("state+bev", "lidar"))}


@pytest.mark.parametrize("name", ["bc-safe", "bcq-lag", "icil", "bnn", "cdt"])
def test_trains_and_acts_with_bev(name):
    torch.manual_seed(3)
    data = imitation_data(seed=3, episodes=4, modalities=("state", "lidar", "bev"))
    algo = make_algorithm(name, data, **BEV_MEMBERS.get(name, {}))
    rng = np.random.default_rng(3)
    bev_params = [p for n, p in _named_parameters(algo) if "bev" in n or "cnn" in n]
    assert bev_params, "the BEV encoder should be part of the model"
    before = [p.detach().clone() for p in bev_params]
    for step in range(2):
        metrics = algo.update(batch_for(name, algo, data, rng, size=8), step)
    assert all(np.isfinite(v) for v in metrics.values())
    assert any(not torch.equal(b, p) for b, p in zip(before, bev_params, strict=True)), (
        "BEV encoder not trained"
    )
    policy = algo.policy()
    policy.reset(3)
    assert policy.act(_obs(data, np.arange(3))).shape == (3, 2)


def _named_parameters(algo):
    modules = {k: v for k, v in vars(algo).items() if isinstance(v, torch.nn.Module)}
    return [(f"{k}.{n}", p) for k, m in modules.items() for n, p in m.named_parameters()]


def test_cdt_policy_decrements_targets_and_keeps_h_steps():
    data = imitation_data(seed=4)
    algo = make_algorithm("cdt", data)
    c = algo.config
    policy = algo.policy()
    policy.reset(2, target_return=10.0, cost_budget=1.0)
    np.testing.assert_allclose(policy.rtg.numpy(), 10.0 * c.reward_scale)
    obs = _obs(data, np.arange(2))
    policy.act(obs)
    policy.observe(np.array([1.0, 2.0]), np.array([0.0, 0.5]))
    np.testing.assert_allclose(policy.rtg.numpy(), np.array([9.0, 8.0]) * c.reward_scale, rtol=1e-6)
    np.testing.assert_allclose(policy.ctg.numpy(), np.array([1.0, 0.5]) * c.cost_scale, rtol=1e-6)
    for _ in range(c.context_length + 2):
        policy.act(obs)
        policy.observe(np.zeros(2), np.zeros(2))
    assert len(policy.history) == c.context_length - 1  # plus the current step: H (base.context_history)
    # The default targets are the dataset's best return and the budget kappa.
    policy.reset(1)
    np.testing.assert_allclose(policy.rtg.numpy(), algo.spec.max_episode_return * c.reward_scale, rtol=1e-6)
    np.testing.assert_allclose(policy.ctg.numpy(), algo.spec.cost_limit * c.cost_scale, rtol=1e-6)


def test_cdt_attention_maps_cover_the_window_causally():
    data = imitation_data(seed=5)
    algo = make_algorithm("cdt", data)
    c = algo.config
    batch = data.sequence_batch(3, c.context_length, np.random.default_rng(5), c.reward_scale, c.cost_scale)
    maps = algo.attention_maps(batch)
    length = 4 * c.context_length
    assert len(maps) == c.n_layers
    assert maps[0].shape == (3, c.n_heads, length, length)
    np.testing.assert_allclose(maps[0].sum(-1), 1.0, atol=1e-5)
    assert np.allclose(np.triu(maps[0], k=1), 0.0)  # no token attends to a later one


def test_bear_acts_with_its_best_scored_actor_sample():
    # BEAR's evaluation policy: of the actor's samples at fixed noise, the one with the highest
    # Q_r - lambda Q_c; act_samples = 0 is tanh(mean).
    torch.manual_seed(2)
    data = imitation_data(seed=2)
    algo = make_algorithm("bear-lag", data)
    rng = np.random.default_rng(2)
    for step in range(5):
        algo.update(batch_for("bear-lag", algo, data, rng), step)
    algo.lagrangian.value = 3.0  # make the cost term count in the score
    obs = {m: torch.as_tensor(v) for m, v in _obs(data, np.arange(4)).items()}
    with torch.no_grad():
        features = algo.encoder(obs)
        policy = algo.actor(features)
        chosen = algo.act(obs)
        candidates = torch.tanh(policy.mean.unsqueeze(1) + policy.std.unsqueeze(1) * algo.act_noise)
        for row in range(4):
            c = candidates[row]
            f = features[row : row + 1].expand(len(c), -1)
            score = algo.reward_critic(f, c).min(0).values - 3.0 * algo.cost_critic(f, c)[0]
            assert torch.allclose(chosen[row], c[score.argmax()])
        assert len({tuple(c.round(decimals=4).tolist()) for c in candidates[0]}) > 1
        algo.act_noise = algo.act_noise[:0]
        assert torch.equal(algo.act(obs), policy.mode())
