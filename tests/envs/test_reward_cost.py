import math

import pytest

from fusiondrive.envs.config import CostConfig, RewardConfig
from fusiondrive.envs.reward_cost import compute_cost, compute_reward, mps_to_kph


def test_mps_to_kph_hand_values():
    assert mps_to_kph(10.0) == pytest.approx(36.0)
    assert mps_to_kph(12.5) == pytest.approx(45.0)
    assert mps_to_kph(0.0) == 0.0


def test_default_reward_terms_by_hand():
    # 1.5 m of progress, 10 m/s, no arrival: 1.0*1.5 + 0.02*10 + 0.
    terms = compute_reward(101.5, 100.0, 10.0, False, RewardConfig())
    assert terms.progress == pytest.approx(1.5)
    assert terms.speed == pytest.approx(0.2)
    assert terms.arrival == 0.0
    assert terms.total == pytest.approx(1.7)


def test_arrival_and_custom_weights():
    config = RewardConfig(progress_weight=2.0, speed_weight=0.5, arrival_weight=7.0)
    terms = compute_reward(10.0, 9.0, 4.0, True, config)
    assert (terms.progress, terms.speed, terms.arrival) == pytest.approx((2.0, 2.0, 7.0))
    assert terms.total == pytest.approx(11.0)


def test_backward_motion_gives_negative_progress():
    assert compute_reward(5.0, 6.0, 1.0, False, RewardConfig()).progress == pytest.approx(-1.0)


def test_cost_overspeed_from_mps():
    # 12.5 m/s = 45 km/h: 5 km/h over the 40 km/h limit -> 0.02 * 5 = 0.1.
    terms = compute_cost(False, False, mps_to_kph(12.5), CostConfig())
    assert terms.overspeed == pytest.approx(0.1)
    assert terms.collision == 0.0 and terms.out_of_road == 0.0
    assert terms.total == pytest.approx(0.1)


def test_cost_below_limit_is_zero_not_negative():
    # 10 m/s = 36 km/h, under the limit; a naive m/s comparison would also give 0, so check 11.2 m/s too.
    assert compute_cost(False, False, mps_to_kph(10.0), CostConfig()).total == 0.0
    assert compute_cost(False, False, mps_to_kph(11.2), CostConfig()).overspeed == pytest.approx(0.02 * 0.32)


def test_cost_all_terms_and_custom_limit():
    config = CostConfig(
        collision_weight=2.0, out_of_road_weight=3.0, overspeed_weight=0.1, speed_limit_kph=30.0
    )
    terms = compute_cost(True, True, 50.0, config)
    assert (terms.collision, terms.out_of_road, terms.overspeed) == pytest.approx((2.0, 3.0, 2.0))
    assert math.isclose(terms.total, 7.0)
