"""FUSION's hazard head (``hazard_horizon``: P(crash within k steps | history, action), fitted on
the finished model) and the hazard guard that acts on it (``hazard_guard``)."""

import json

import numpy as np
import pytest
import torch

from fusiondrive.algos.fusion import (
    THROTTLE,
    FusionConfig,
    crash_labels,
    roc_auc,
)
from fusiondrive.algos.trainer import train
from fusiondrive.data.sampler import OfflineDataset, SequenceSampler
from fusiondrive.errors import UserError
from tests.algos.helpers_fusion import TINY, window_batch, write_learnable_dataset
from tests.algos.test_fusion_speed_guard import check_ladder_steps, make_algo, random_obs


def test_steps_to_crash_counts_to_the_next_collision_or_departure_of_the_same_episode(tmp_path):
    dataset = OfflineDataset(write_learnable_dataset(tmp_path / "data"))
    crash = (dataset.steps["cost_collision"] > 0) | (dataset.steps["cost_out_of_road"] > 0)
    assert crash.any() and not crash.all()
    for episode in range(dataset.num_episodes):
        start, length = dataset.episode_starts[episode], dataset.episode_lengths[episode]
        for step in range(start, start + length):
            ahead = np.flatnonzero(crash[step : start + length])
            expected = ahead[0] if len(ahead) else np.inf
            assert dataset.steps_to_crash[step] == expected
    sampler = SequenceSampler(dataset, horizon=4)
    item = sampler[len(sampler) - 1]  # a window ending at the last step of the last episode
    last = int(sampler.step_indices[-1])
    torch.testing.assert_close(
        item["steps_to_crash"][-4:], torch.as_tensor(dataset.steps_to_crash[last - 3 : last + 1])
    )


def test_crash_labels_mark_the_steps_within_the_horizon_and_need_the_field():
    batch = window_batch(
        torch.ones(1, 5, dtype=torch.bool), {}, steps_to_crash=torch.tensor([[4.0, 3.0, 2.0, 1.0, 0.0]])
    )
    assert crash_labels(batch, 2).tolist() == [[0.0, 0.0, 0.0, 1.0, 1.0]]
    batch.steps_to_crash = None
    with pytest.raises(ValueError, match="steps_to_crash"):
        crash_labels(batch, 2)


def test_roc_auc_is_the_share_of_positive_negative_pairs_ranked_right():
    rng = np.random.default_rng(0)
    labels = rng.random(200) < 0.3
    scores = np.round(rng.random(200) + labels * 0.4, 1)  # rounded: ties happen
    pairs = [(p > n) + 0.5 * (p == n) for p in scores[labels] for n in scores[~labels]]
    assert roc_auc(labels.astype(float), scores) == pytest.approx(np.mean(pairs))


def test_hazard_settings_are_checked():
    with pytest.raises(UserError, match="hazard_guard needs the hazard head"):
        FusionConfig(hazard_guard=0.5)
    with pytest.raises(UserError, match="probability in"):
        FusionConfig(hazard_horizon=10, hazard_guard=1.5)
    with pytest.raises(UserError, match="hazard_horizon must be"):
        FusionConfig(hazard_horizon=0)


def test_the_head_is_fitted_after_training_and_leaves_every_other_weight_as_training_ended(tmp_path):
    data = write_learnable_dataset(tmp_path / "data")
    common = dict(preset="quick", steps=6, progress=False, threads=1, val_fraction=0.25)
    plain = train("fusion", data, tmp_path / "plain", overrides=TINY, **common)
    hazard = {**TINY, "hazard_horizon": 3, "hazard_steps": 40}
    with_head = train("fusion", data, tmp_path / "head", overrides=hazard, **common)
    load = lambda run: torch.load(run / "checkpoints" / "final.pt", weights_only=False)  # noqa: E731
    plain_state = load(plain)["algo_state"]["model"]
    head_state = load(with_head)["algo_state"]["model"]
    hazard_keys = {k for k in head_state if k.startswith("hazard_head.")}
    assert hazard_keys and set(head_state) - hazard_keys == set(plain_state)
    for key, value in plain_state.items():
        torch.testing.assert_close(head_state[key], value, rtol=0, atol=0)
    rows = [json.loads(line) for line in (with_head / "metrics.jsonl").read_text().splitlines()]
    fit = rows[-1]
    assert fit["step"] == 6 and {"hazard/train_bce", "hazard/val_bce", "hazard/val_positive_rate"} <= set(fit)
    assert not any(
        k.startswith("hazard/")
        for line in (plain / "metrics.jsonl").read_text().splitlines()
        for k in json.loads(line)
    )
    # Resuming the finished run fits the head again from its seed: the same head.
    train("fusion", data, tmp_path / "head", resume=True, progress=False, threads=1)
    again = load(with_head)["algo_state"]["model"]
    for key in hazard_keys:
        torch.testing.assert_close(again[key], head_state[key], rtol=0, atol=0)


def test_the_fit_learns_which_steps_end_in_a_crash(tmp_path):
    from fusiondrive.algos.fusion import fit_hazard_head

    data = OfflineDataset(write_learnable_dataset(tmp_path / "data", episodes=24))
    algo = make_algo(hazard_horizon=2, hazard_steps=300, batch_size=32)
    sampler = SequenceSampler(data, horizon=4)
    before = fit_hazard_head(algo.model, sampler, sampler, seed=0, device=torch.device("cpu"))
    assert before["hazard/val_positive_rate"] > 0
    # In this data the last steps of a terminal episode are the crash (and the state shows the
    # time step): the fitted head must rank them well above the rest on the data it saw.
    assert before["hazard/val_auc"] > 0.8
    assert before["hazard/val_bce"] < 0.9 * _constant_bce(before["hazard/val_positive_rate"])


def _constant_bce(rate: float) -> float:
    return float(-(rate * np.log(rate) + (1 - rate) * np.log(1 - rate)))


def test_guard_executes_the_highest_throttle_predicted_at_or_under_the_hazard_limit():
    algo = make_algo(hazard_horizon=5, hazard_guard=0.3)
    policy = algo.policy()
    seen = []

    def hazard(candidates, features):
        # A made-up head: the crash probability grows with the throttle, 0.3 at throttle 0.
        seen.append(candidates.clone())
        return 0.3 + 0.5 * candidates[:, :, THROTTLE]

    policy.predict_crash = hazard
    check_ladder_steps(algo, policy, seen, limit=0.0)  # 0.3 + 0.5 * throttle <= 0.3


def test_with_both_guards_the_least_hazardous_throttle_within_the_speed_limit_wins():
    algo = make_algo(hazard_horizon=5, hazard_guard=0.05, speed_guard_margin_kph=0.0)  # limit 40
    policy = algo.policy()
    # Speed: 45 + 10 * throttle, within 40 only at throttle <= -0.5. Hazard: never <= 0.05, least
    # at throttle -0.25: no candidate passes both, so the least hazardous within the speed limit
    # (-0.5, not the globally least hazardous -0.25) is executed.
    policy.predict_next_speed = lambda candidates, *rest: 45.0 + 10.0 * candidates[:, :, THROTTLE]
    policy.predict_crash = lambda candidates, *rest: 0.1 + (candidates[:, :, THROTTLE] + 0.25).abs()
    policy.reset(1)
    executed = policy.act(random_obs(np.random.default_rng(3), size=1))
    assert executed[0, THROTTLE] == pytest.approx(-0.5)


def test_online_crash_probability_reads_this_steps_observation_and_the_candidate():
    algo = make_algo(hazard_horizon=5, hazard_guard=0.999)
    policy = algo.policy()
    recorded = []
    original = policy.predict_crash

    def recording(candidates, features):
        recorded.append(original(candidates, features))
        return recorded[-1]

    policy.predict_crash = recording
    policy.reset(2, target_return=20.0, cost_budget=1.0)
    rng = np.random.default_rng(5)
    for _ in range(3):
        obs = random_obs(rng)
        action = policy.act(obs)
        policy.observe(np.zeros(2), np.zeros(2))
    model = algo.model
    with torch.no_grad():
        normalized = model.normalizer({m: torch.as_tensor(obs[m]) for m in ("state", "lidar")})
        expected = torch.sigmoid(
            model.crash_logit(model.hazard_features(normalized), torch.as_tensor(action))
        )
    torch.testing.assert_close(recorded[-1][:, 0], expected, atol=1e-6, rtol=1e-6)
