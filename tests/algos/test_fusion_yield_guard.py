"""FUSION's yield guard (``yield_guard_horizon_s``): slow down for traffic about to cross the ego's path."""

import numpy as np
import pytest
import torch

from fusiondrive.algos.fusion import GUARD_THROTTLES, THROTTLE, FusionConfig
from fusiondrive.errors import UserError
from fusiondrive.spec import (
    STATE_SPEED_INDEX,
    TRAFFIC_DIM,
    TRAFFIC_NEIGHBORS,
    TRAFFIC_RANGE_M,
    traffic_neighbors,
    traffic_vector,
)
from tests.algos.helpers_fusion import (
    check_guard_needs_its_observation,
    check_settings_refused,
    guard_policy,
)

HORIZON_S, RADIUS_M = 1.5, 3.0


def make_policy(**overrides):
    return guard_policy(**{"yield_guard_horizon_s": HORIZON_S, "yield_guard_radius_m": RADIUS_M, **overrides})


def traffic_of(*objects):
    """The "traffic" observation of objects (x, y, vx, vy) in the ego's frame, batch 1."""
    return traffic_vector(np.array(objects, dtype=np.float64).reshape(-1, 4))[None]


def closest_by_search(obj, ego_mps, horizon=HORIZON_S, steps=20001):
    """The smallest centre distance over a fine time grid: the ego at ego_mps along x, the object
    at its velocity."""
    x, y, vx, vy = obj
    t = np.linspace(0.0, horizon, steps)
    return float(np.hypot(x + (vx - ego_mps) * t, y + vy * t).min())


def test_the_traffic_vector_keeps_the_nearest_objects_within_range_and_decodes_back():
    rng = np.random.default_rng(0)
    objects = np.column_stack([rng.uniform(-60, 60, (20, 2)), rng.uniform(-20, 20, (20, 2))])
    vector = traffic_vector(objects)
    assert vector.shape == (TRAFFIC_DIM,) and vector.dtype == np.float32
    assert vector.min() >= 0.0 and vector.max() <= 1.0
    decoded = traffic_neighbors(vector)
    distance = np.hypot(objects[:, 0], objects[:, 1])
    inside = np.argsort(distance)[: min(TRAFFIC_NEIGHBORS, int((distance < TRAFFIC_RANGE_M).sum()))]
    assert decoded["present"].sum() == len(inside)
    np.testing.assert_allclose(decoded["x"][: len(inside)], objects[inside, 0], atol=1e-4)
    np.testing.assert_allclose(decoded["vy"][: len(inside)], objects[inside, 3], atol=1e-4)
    empty = traffic_neighbors(traffic_vector(np.zeros((0, 4))))
    assert not empty["present"].any() and np.all(empty["x"] == 0.0)


def test_a_candidate_passes_exactly_when_the_closest_approach_stays_outside_the_radius():
    policy = make_policy()
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(200):
        obj = (rng.uniform(0, 25), rng.uniform(-15, 15), rng.uniform(-12, 12), rng.uniform(-12, 12))
        ego = rng.uniform(0, 12)
        nearest = closest_by_search(obj, ego)
        if abs(nearest - RADIUS_M) < 0.01:
            continue  # too close to the boundary for the grid search to decide
        situation = policy._traffic_situation({"traffic": traffic_of(obj)})
        passes = bool(policy.clears_traffic(torch.tensor([[ego * 3.6]]), situation))
        assert passes == (nearest >= RADIUS_M), (obj, ego, nearest)
        checked += 1
    assert checked > 150


def test_objects_behind_the_ego_and_parallel_traffic_in_the_next_lane_do_not_stop_it():
    policy = make_policy()
    fast = torch.tensor([[40.0]])
    behind_closing = policy._traffic_situation({"traffic": traffic_of((-6.0, 0.0, 15.0, 0.0))})
    beside = ((4.0, 3.5, 8.0, 0.0), (-3.0, -3.5, 12.0, 0.0))
    next_lane = policy._traffic_situation({"traffic": traffic_of(*beside)})
    assert bool(policy.clears_traffic(fast, behind_closing))
    assert bool(policy.clears_traffic(fast, next_lane))


def test_the_guard_yields_to_a_crossing_vehicle_and_leaves_the_mode_alone_without_one():
    policy = make_policy()
    # A made-up world model: next speed (km/h) = 36 + 18 * throttle, 5 to 15 m/s.
    policy.predict_next_speed = lambda candidates, *rest: 36.0 + 18.0 * candidates[:, :, THROTTLE]
    rng = np.random.default_rng(3)
    lidar = rng.random((1, 240), np.float32)

    def act(*objects):
        state = np.zeros((1, 19), np.float32)
        state[0, STATE_SPEED_INDEX] = (36.0 + 1.0) / 81.0
        policy.reset(1)
        action = policy.act({"state": state, "lidar": lidar, "traffic": traffic_of(*objects)})
        policy.observe(np.zeros(1), np.zeros(1))
        return action[0], bool(policy.guard_trace[-1][0])

    mode, fired = act()
    assert not fired
    # A vehicle 12 m ahead crossing from the right at 8 m/s: it reaches the ego's line in 1.25 s.
    crossing = (12.0, -10.0, 0.0, 8.0)
    executed, fired = act(crossing)
    situation = policy._traffic_situation({"traffic": traffic_of(crossing)})
    ladder = [float(mode[THROTTLE])] + [min(float(mode[THROTTLE]), t) for t in GUARD_THROTTLES]
    passing = [t for t in ladder if bool(policy.clears_traffic(torch.tensor([[36.0 + 18.0 * t]]), situation))]
    assert passing and passing[0] < ladder[0], "this crossing must stop the mode and let a slower action by"
    assert fired and executed[THROTTLE] == pytest.approx(passing[0])
    assert executed[0] == pytest.approx(mode[0])  # steering untouched


def test_the_clearest_fallback_keeps_the_throttle_that_stays_farthest_when_none_clears():
    lidar = np.random.default_rng(4).random((1, 240), np.float32)
    # A vehicle crossing from the right 8 m ahead; with a 30 m radius no candidate clears it.
    crossing = (8.0, -9.0, 0.0, 7.0)

    def act(fallback, objects, **fields):
        policy = make_policy(yield_guard_radius_m=30.0, yield_guard_fallback=fallback, **fields)
        # A made-up world model: next speed (km/h) = 36 + 18 * throttle, 5 to 15 m/s.
        policy.predict_next_speed = lambda candidates, *rest: 36.0 + 18.0 * candidates[:, :, THROTTLE]
        state = np.zeros((1, 19), np.float32)
        state[0, STATE_SPEED_INDEX] = (36.0 + 1.0) / 81.0
        policy.reset(1)
        action = policy.act({"state": state, "lidar": lidar, "traffic": traffic_of(*objects)})
        policy.observe(np.zeros(1), np.zeros(1))
        return action[0], policy

    mode, policy = act("clearest", ())
    own = float(mode[THROTTLE])
    ladder = [own] + [min(own, t) for t in GUARD_THROTTLES]
    speeds = torch.tensor([[36.0 + 18.0 * t for t in ladder]])
    situation = policy._traffic_situation({"traffic": traffic_of(crossing)})
    assert not bool(policy.clears_traffic(speeds, situation).any()), "nothing may clear this crossing"
    clearance = policy.traffic_clearance_sq(speeds, situation)[0]
    assert len(set(clearance.tolist())) > 1, "the candidates must differ in how close they come"
    slowest, _ = act("slowest", (crossing,))
    assert slowest[THROTTLE] == pytest.approx(min(ladder))  # the default: the slowest candidate
    clearest, _ = act("clearest", (crossing,))
    assert clearest[THROTTLE] == pytest.approx(ladder[int(clearance.argmax())])
    assert clearest[THROTTLE] != pytest.approx(slowest[THROTTLE]) and clearest[0] == pytest.approx(mode[0])
    # Only candidates every other guard accepts are kept: under the speed guard's limit (40 - 3.9
    # km/h, which the mode's 36.1 km/h exceeds) the clearest of those within it.
    capped, _ = act("clearest", (crossing,), speed_guard_margin_kph=3.9)
    within = [k for k, t in enumerate(ladder) if 36.0 + 18.0 * t <= 40.0 - 3.9]
    assert 0 < len(within) < len(ladder)
    assert capped[THROTTLE] == pytest.approx(ladder[max(within, key=lambda k: float(clearance[k]))])
    assert capped[THROTTLE] < clearest[THROTTLE]
    with pytest.raises(UserError, match="yield_guard_fallback"):
        FusionConfig(modalities=("state",), yield_guard_fallback="nearest")


def test_the_guard_asks_for_the_traffic_observation_and_says_so_when_it_is_missing():
    check_guard_needs_its_observation(make_policy, "traffic", yield_guard_horizon_s=None)
    assert make_policy().extra_modalities == ("traffic",)
    assert make_policy(leader_guard_decel_mps2=4.0).extra_modalities == ("leader", "traffic")


def test_yield_guard_settings_are_checked():
    check_settings_refused(
        FusionConfig,
        [
            ({"yield_guard_horizon_s": 0.0}, "yield_guard_horizon_s must be > 0"),
            ({"yield_guard_horizon_s": 1.5, "use_cewm": False}, "yield_guard_horizon_s needs use_cewm"),
            ({"yield_guard_radius_m": 0.0}, "yield_guard_radius_m must be > 0"),
        ],
    )
