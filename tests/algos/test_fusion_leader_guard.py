"""FUSION's leader guard (``leader_guard_decel_mps2``): brake for the vehicle ahead in the lane."""


import numpy as np
import pytest
import torch

from fusiondrive.algos.fusion import GUARD_THROTTLES, THROTTLE, FusionConfig
from fusiondrive.spec import STATE_SPEED_INDEX, STEP_SECONDS, leader_vector
from tests.algos.helpers_fusion import (
    check_guard_needs_its_observation,
    check_settings_refused,
    guard_policy,
)

DECEL, STANDSTILL = 4.0, 7.0


def make_policy(**overrides):
    fields = {"leader_guard_decel_mps2": DECEL, "leader_guard_standstill_m": STANDSTILL}
    return guard_policy(**{**fields, **overrides})


def situation(policy, gap_m, ego_mps, leader_mps, present=True):
    leader = leader_vector(gap_m if present else None, ego_mps - leader_mps)
    state = np.zeros((1, 19), np.float32)
    state[0, STATE_SPEED_INDEX] = (ego_mps * 3.6 + 1.0) / 81.0  # as MetaDrive writes the speed
    return policy._leader_situation({"state": state, "leader": leader[None]})


def closest_approach(gap_m, ego_mps, leader_mps, next_mps, decel, dt=1e-4):
    """The smallest gap of a kinematic simulation: one env step at the constant acceleration that
    takes the ego from ``ego_mps`` to ``next_mps``, the leader holding its speed, then braking at
    ``decel`` until the ego is no faster than the leader."""
    gap, speed, t = gap_m, ego_mps, 0.0
    accel = (next_mps - ego_mps) / STEP_SECONDS
    smallest = gap
    while t < STEP_SECONDS - dt / 2:
        new_speed = speed + accel * dt
        gap -= ((speed + new_speed) / 2 - leader_mps) * dt
        speed, t = new_speed, t + dt
        smallest = min(smallest, gap)
    while speed > leader_mps:
        new_speed = max(speed - decel * dt, leader_mps)
        gap -= ((speed + new_speed) / 2 - leader_mps) * dt
        speed = new_speed
        smallest = min(smallest, gap)
    return smallest


def test_a_candidate_passes_exactly_when_braking_from_the_next_step_stops_short_of_the_standstill_gap():
    policy = make_policy()
    rng = np.random.default_rng(0)

    def passes(gap, ego, leader, next_mps):
        speed_kph = torch.tensor([[next_mps * 3.6]])
        return bool(policy.keeps_stopping_gap(speed_kph, situation(policy, gap, ego, leader)))

    for _ in range(40):
        ego, leader = rng.uniform(0.5, 14), rng.uniform(0, 14)
        next_mps = max(0.0, ego + rng.uniform(-0.8, 0.4))
        if next_mps <= leader:  # not closing after the step: passes however close
            assert passes(STANDSTILL / 2, ego, leader, next_mps)
            continue
        # The simulated approach shrinks the gap by the same distance whatever the gap: the gap
        # at which the ego just stops STANDSTILL short is STANDSTILL plus that distance.
        boundary = STANDSTILL + 50.0 - closest_approach(50.0, ego, leader, next_mps, DECEL)
        assert passes(boundary + 0.01, ego, leader, next_mps), (ego, leader, next_mps, boundary)
        assert not passes(boundary - 0.01, ego, leader, next_mps), (ego, leader, next_mps, boundary)


def test_no_leader_in_range_lets_every_candidate_through():
    policy = make_policy()
    far = situation(policy, 0.0, 14.0, 0.0, present=False)
    assert bool(policy.keeps_stopping_gap(torch.tensor([[60.0, 80.0]]), far).all())


def test_the_guard_brakes_for_a_close_leader_and_leaves_the_mode_alone_without_one():
    policy = make_policy()
    # A made-up world model: next speed (km/h) = 36 + 3.6 * throttle, i.e. 10 m/s +- 1 m/s.
    policy.predict_next_speed = lambda candidates, *rest: 36.0 + 3.6 * candidates[:, :, THROTTLE]
    rng = np.random.default_rng(3)
    lidar = rng.random((1, 240), np.float32)

    def act(gap, leader_mps, present=True):
        state = np.zeros((1, 19), np.float32)
        state[0, STATE_SPEED_INDEX] = (36.0 + 1.0) / 81.0
        leader = leader_vector(gap if present else None, 10.0 - leader_mps)
        obs = {"state": state, "lidar": lidar, "leader": leader[None]}
        policy.reset(1)
        action = policy.act(obs)
        policy.observe(np.zeros(1), np.zeros(1))
        return action[0], bool(policy.guard_trace[-1][0])

    mode, fired = act(0.0, 0.0, present=False)
    assert not fired
    # The leader stopped 16 m ahead: only the throttles whose next speed leaves a stopping gap pass.
    executed, fired = act(16.0, 0.0)
    situation_now = situation(policy, 16.0, 10.0, 0.0)
    ladder = [float(mode[THROTTLE])] + [min(float(mode[THROTTLE]), t) for t in GUARD_THROTTLES]
    passing = [
        t for t in ladder if bool(policy.keeps_stopping_gap(torch.tensor([[36.0 + 3.6 * t]]), situation_now))
    ]
    assert fired == (passing[:1] != ladder[:1])
    assert executed[THROTTLE] == pytest.approx(passing[0] if passing else -1.0)
    assert executed[0] == pytest.approx(mode[0])  # steering untouched
    # Nothing keeps the gap at 8 m: the one predicted slowest, full brake.
    executed, fired = act(8.0, 0.0)
    assert fired and executed[THROTTLE] == pytest.approx(-1.0)


def test_the_guard_asks_for_the_leader_observation_and_says_so_when_it_is_missing():
    check_guard_needs_its_observation(make_policy, "leader", leader_guard_decel_mps2=None)
    assert make_policy().extra_modalities == ("leader",)


def test_leader_guard_settings_are_checked():
    check_settings_refused(
        FusionConfig,
        [
            ({"leader_guard_decel_mps2": 0.0}, "leader_guard_decel_mps2 must be > 0"),
            ({"leader_guard_decel_mps2": 4.0, "use_cewm": False}, "leader_guard_decel_mps2 needs use_cewm"),
            ({"leader_guard_standstill_m": -1.0}, "leader_guard_standstill_m must be >= 0"),
        ],
    )
