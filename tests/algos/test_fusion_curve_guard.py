"""FUSION's curve guard (``curve_guard_lateral_mps2``): no faster through a bend than its radius
allows, and slow enough before one to reach that speed."""

import math

import numpy as np
import pytest
import torch

from fusiondrive.algos.fusion import GUARD_THROTTLES, THROTTLE, FusionConfig
from fusiondrive.spec import (
    ROUTE_DIM,
    ROUTE_LANES,
    ROUTE_RANGE_M,
    STATE_SPEED_INDEX,
    STEP_SECONDS,
    route_bends,
    route_vector,
)
from tests.algos.helpers_fusion import (
    check_guard_needs_its_observation,
    check_settings_refused,
    guard_policy,
)

LATERAL, DECEL = 3.0, 2.0
STRAIGHT = float("inf")


def make_policy(**overrides):
    return guard_policy(**{"curve_guard_lateral_mps2": LATERAL, "curve_guard_decel_mps2": DECEL, **overrides})


def state_at(speed_kph):
    state = np.zeros((1, 19), np.float32)
    state[0, STATE_SPEED_INDEX] = (speed_kph + 1.0) / 81.0
    return state


def situation(policy, bends, speed_kph):
    return policy._route_situation({"route": route_vector(bends)[None], "state": state_at(speed_kph)})


def test_the_route_vector_keeps_the_lanes_in_range_and_decodes_back():
    bends = [(12.0, 0.0), (STRAIGHT, 8.5), (40.0, 31.0), (7.0, 45.0)]
    vector = route_vector(bends)
    assert vector.shape == (ROUTE_DIM,) and vector.dtype == np.float32
    assert vector.min() >= 0.0 and vector.max() <= 1.0
    decoded = route_bends(vector)
    assert decoded["radius"].shape == decoded["distance"].shape == (ROUTE_LANES,)
    np.testing.assert_allclose(decoded["radius"], [12.0, STRAIGHT, 40.0], rtol=1e-5)
    np.testing.assert_allclose(decoded["distance"], [0.0, 8.5, 31.0], atol=1e-4)
    # A lane at or past the range reads as straight and out of range, like an empty slot.
    far = route_bends(route_vector([(STRAIGHT, 0.0), (9.0, ROUTE_RANGE_M)]))
    assert np.all(np.isinf(far["radius"])) and far["distance"][1] == pytest.approx(ROUTE_RANGE_M)


def test_a_candidate_passes_exactly_when_every_bend_leaves_room_at_its_next_speed():
    policy = make_policy()
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(300):
        bends = [(float(rng.choice([STRAIGHT, rng.uniform(5, 60)])), 0.0)]
        ahead = np.sort(rng.uniform(1, 45, 2))
        bends += [(float(rng.choice([STRAIGHT, rng.uniform(5, 60)])), float(d)) for d in ahead]
        now_kph, next_kph = rng.uniform(0, 40, 2)
        now, nxt = now_kph / 3.6, next_kph / 3.6
        left = [0.0] + [max(d - STEP_SECONDS * (now + nxt) / 2, 0.0) for _, d in bends[1:]]
        margins = [LATERAL * r + 2 * DECEL * d - nxt**2 for (r, _), d in zip(bends, left, strict=True)]
        finite = [abs(m) for m in margins if math.isfinite(m)]
        if finite and min(finite) < 1e-2:
            continue  # too close to the boundary for float32 to decide
        passes = bool(policy.keeps_curve_speed(torch.tensor([[next_kph]]), situation(policy, bends, now_kph)))
        assert passes == all(m >= 0 for m in margins), (bends, now_kph, next_kph)
        checked += 1
    assert checked > 250


def test_straight_lanes_bound_nothing_and_a_far_bend_does_not_slow_the_car():
    policy = make_policy()
    fast = torch.tensor([[39.0]])
    assert bool(policy.keeps_curve_speed(fast, situation(policy, [(STRAIGHT, 0.0)], 39.0)))
    # 39 km/h is 10.8 m/s; a 10 m bend 45 m ahead leaves room to brake at 2 m/s^2 (30 + 180 > 117).
    assert bool(policy.keeps_curve_speed(fast, situation(policy, [(STRAIGHT, 0.0), (10.0, 45.0)], 39.0)))
    # In that bend itself the car may go sqrt(3 * 10) = 5.5 m/s = 19.7 km/h.
    inside = situation(policy, [(10.0, 0.0)], 20.0)
    assert bool(policy.keeps_curve_speed(torch.tensor([[19.5]]), inside))
    assert not bool(policy.keeps_curve_speed(torch.tensor([[20.0]]), inside))


def test_the_guard_slows_for_a_tight_bend_and_leaves_the_mode_alone_on_a_straight():
    policy = make_policy()
    rng = np.random.default_rng(3)
    lidar = rng.random((1, 240), np.float32)

    def act(bends):
        policy.reset(1)
        obs = {"state": state_at(25.0), "lidar": lidar, "route": route_vector(bends)[None]}
        action = policy.act(obs)
        policy.observe(np.zeros(1), np.zeros(1))
        return action[0], bool(policy.guard_trace[-1][0]), obs

    # A made-up world model: the mode leads to 30 km/h, each unit of throttle less to 10 km/h less.
    policy.predict_next_speed = lambda candidates, *rest: 30.0 + 10.0 * candidates[:, :, THROTTLE]
    mode, fired, _ = act([(STRAIGHT, 0.0)])
    assert not fired
    mode_throttle = float(mode[THROTTLE])
    def relative_model(candidates, *rest):
        return 30.0 + 10.0 * (candidates[:, :, THROTTLE] - mode_throttle)

    policy.predict_next_speed = relative_model
    # A 12 m exit bend 6 m ahead: at most sqrt(3 * 12 + 2 * 2 * ~5.3) = 7.6 m/s = 27 km/h, so
    # the mode's 30 km/h fails and full braking's 10-20 km/h passes.
    executed, fired, obs = act([(STRAIGHT, 0.0), (12.0, 6.0)])
    route = policy._route_situation(obs)
    ladder = [mode_throttle] + [min(mode_throttle, t) for t in GUARD_THROTTLES]
    speeds = [30.0 + 10.0 * (t - mode_throttle) for t in ladder]
    passes = [bool(policy.keeps_curve_speed(torch.tensor([[v]]), route)) for v in speeds]
    passing = [t for t, ok in zip(ladder, passes, strict=True) if ok]
    assert passing and passing[0] < ladder[0], "this bend must stop the mode and let a slower action by"
    assert fired and executed[THROTTLE] == pytest.approx(passing[0])
    assert executed[0] == pytest.approx(mode[0])  # steering untouched
    # In a 5 m bend nothing above sqrt(15) = 3.9 m/s = 13.9 km/h passes: the one predicted slowest.
    executed, fired, _ = act([(5.0, 0.0)])
    assert fired and executed[THROTTLE] == pytest.approx(min(mode_throttle, -1.0))


def test_the_guard_asks_for_the_route_observation_and_says_so_when_it_is_missing():
    check_guard_needs_its_observation(make_policy, "route", curve_guard_lateral_mps2=None)
    assert make_policy().extra_modalities == ("route",)
    assert make_policy(yield_guard_horizon_s=1.5).extra_modalities == ("traffic", "route")


def test_curve_guard_settings_are_checked():
    check_settings_refused(
        FusionConfig,
        [
            ({"curve_guard_lateral_mps2": 0.0}, "curve_guard_lateral_mps2 must be > 0"),
            ({"curve_guard_lateral_mps2": 3.0, "use_cewm": False}, "curve_guard_lateral_mps2 needs use_cewm"),
            ({"curve_guard_decel_mps2": 0.0}, "curve_guard_decel_mps2 must be > 0"),
        ],
    )
