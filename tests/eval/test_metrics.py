"""Metric definitions on scripted episode records, checked against hand-computed values."""

from __future__ import annotations

import math

import pytest

from fusiondrive.eval.metrics import EpisodeRecord, aggregate, combine_seeds, mean_std, safety_metrics


def rec(
    road="straight",
    *,
    length=100,
    reward=10.0,
    cost=0.0,
    success=False,
    arrival=False,
    collision=False,
    out_of_road=False,
    overspeed_steps=0,
    seed=0,
    terms=(0.0, 0.0, 0.0),
) -> EpisodeRecord:
    return EpisodeRecord(
        seed=seed,
        road=road,
        reward=reward,
        cost=cost,
        cost_collision=terms[0],
        cost_out_of_road=terms[1],
        cost_overspeed=terms[2],
        length=length,
        success=success,
        arrival=arrival,
        collision=collision,
        out_of_road=out_of_road,
        overspeed_steps=overspeed_steps,
    )


def scripted() -> list[EpisodeRecord]:
    return [
        # arrived in time, never sped
        rec(length=200, reward=100.0, cost=0.0, success=True, arrival=True),
        # collided after 50 steps, 10 of them over the limit
        rec(length=50, reward=20.0, cost=1.2, collision=True, overspeed_steps=10, terms=(1.0, 0.0, 0.2)),
        # left the road; every step speeding
        rec(length=20, reward=5.0, cost=1.5, out_of_road=True, overspeed_steps=20, terms=(0.0, 1.0, 0.5)),
        # arrival flagged but after the step limit (1200 > 1000): not in time
        rec(length=1200, reward=60.0, cost=0.3, arrival=True, overspeed_steps=300, terms=(0.0, 0.0, 0.3)),
    ]


def test_safety_metrics_hand_computed():
    metrics = safety_metrics(scripted(), horizon=1000)
    assert metrics["AR"] == pytest.approx(2 / 4)
    # per-episode not-speeding fractions: 1, 40/50, 0/20, 900/1200
    assert metrics["NS"] == pytest.approx((1.0 + 0.8 + 0.0 + 0.75) / 4)
    assert metrics["IT"] == pytest.approx(1 / 4)
    assert metrics["CF"] == pytest.approx(3 / 4)
    assert metrics["SL"] == pytest.approx(3 / 4)


def test_aggregate_mean_std_and_terms():
    agg = aggregate(scripted(), horizon=1000)["overall"]
    rewards = [100.0, 20.0, 5.0, 60.0]
    mean = sum(rewards) / 4
    std = math.sqrt(sum((r - mean) ** 2 for r in rewards) / 4)  # population std
    assert agg["reward"]["mean"] == pytest.approx(mean)
    assert agg["reward"]["std"] == pytest.approx(std)
    assert agg["cost"]["mean"] == pytest.approx((0.0 + 1.2 + 1.5 + 0.3) / 4)
    assert agg["cost_collision"]["mean"] == pytest.approx(0.25)
    assert agg["cost_out_of_road"]["mean"] == pytest.approx(0.25)
    assert agg["cost_overspeed"]["mean"] == pytest.approx((0.2 + 0.5 + 0.3) / 4)
    assert agg["success_rate"]["mean"] == pytest.approx(0.25)
    assert agg["success_rate"]["std"] == pytest.approx(math.sqrt(0.25 * 0.75))
    assert agg["episodes"] == 4


def test_aggregate_per_road_separates_roads():
    records = scripted() + [rec("roundabout", collision=True), rec("roundabout", arrival=True, success=True)]
    per_road = aggregate(records, horizon=1000)["per_road"]
    assert set(per_road) == {"straight", "roundabout"}
    assert per_road["roundabout"]["episodes"] == 2
    assert per_road["roundabout"]["safety"]["CF"] == pytest.approx(0.5)
    assert per_road["roundabout"]["safety"]["AR"] == pytest.approx(0.5)
    assert per_road["straight"]["safety"]["AR"] == pytest.approx(0.5)


def test_combine_seeds_is_mean_std_of_per_seed_means():
    seed_a = [rec(reward=10.0, success=True), rec(reward=20.0)]  # mean 15, success 0.5
    seed_b = [rec(reward=30.0, success=True), rec(reward=50.0, success=True)]  # mean 40, success 1
    combined = combine_seeds([seed_a, seed_b], horizon=1000)
    assert combined["std_over"] == "training seeds"
    assert combined["reward"]["mean"] == pytest.approx(27.5)
    assert combined["reward"]["std"] == pytest.approx(12.5)
    assert combined["success_rate"]["mean"] == pytest.approx(0.75)
    assert combined["success_rate"]["std"] == pytest.approx(0.25)


def test_combine_single_seed_reports_episode_std():
    combined = combine_seeds([[rec(reward=10.0), rec(reward=30.0)]], horizon=1000)
    assert combined["std_over"] == "episodes"
    assert combined["reward"]["std"] == pytest.approx(10.0)


def test_empty_inputs():
    assert math.isnan(mean_std([])["mean"])
    assert all(math.isnan(v) for v in safety_metrics([], horizon=1000).values())
    with pytest.raises(ValueError):
        combine_seeds([[]], horizon=1000)


def test_record_round_trip_ignores_unknown_keys():
    record = scripted()[1]
    data = record.to_dict() | {"future_field": 1}
    assert EpisodeRecord.from_dict(data) == record
