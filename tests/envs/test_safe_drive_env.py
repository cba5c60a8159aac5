"""SafeDriveEnv on MetaDrive: one env for the whole module (one engine per process)."""

import numpy as np
import pytest

from fusiondrive.envs import (
    ROADS,
    TRAFFIC_STYLES,
    EnvConfig,
    IDMDriver,
    SafeDriveEnv,
    mps_to_kph,
    run_episode,
    sample_driver,
)
from fusiondrive.envs.drivers import DriverSpec
from fusiondrive.errors import UserError

pytestmark = pytest.mark.metadrive

CONTRACT_INFO_KEYS = {
    "cost",
    "cost_collision",
    "cost_out_of_road",
    "cost_overspeed",
    "collision",
    "out_of_road",
    "arrival",
    "success",
    "speed_kph",
    "overspeed",
    "route_completion",
    "road",
    "seed",
}


@pytest.fixture(scope="module")
def env():
    environment = SafeDriveEnv(EnvConfig(modalities=("state", "lidar"), traffic_style="aggressive"))
    yield environment
    environment.close()


def _normal_driver(seed=0):
    return IDMDriver(
        DriverSpec(
            level="normal",
            target_speed_kph=30.0,
            acc_factor=1.0,
            deacc_factor=-5.0,
            distance_wanted=10.0,
            time_wanted=1.5,
            lane_change=True,
            action_noise=0.0,
        ),
        seed=seed,
    )


@pytest.mark.parametrize("road", ROADS)
def test_each_road_runs_an_episode_that_ends_for_a_documented_reason(env, road):
    env.reset(seed=5, options={"road": road})
    driver = _normal_driver()
    driver.reset(env)
    steps = 0
    while True:
        steps += 1
        _, reward, terminated, truncated, info = env.step(driver.act(env))
        assert info.keys() >= CONTRACT_INFO_KEYS
        assert info["road"] == road and info["seed"] == 5
        assert info["cost"] == pytest.approx(
            info["cost_collision"] + info["cost_out_of_road"] + info["cost_overspeed"]
        )
        assert info["speed_kph"] == pytest.approx(mps_to_kph(env.vehicle.speed))
        assert info["overspeed"] == (info["speed_kph"] > 40.0)
        assert np.isfinite(reward)
        if terminated or truncated:
            break
    assert terminated == (info["collision"] or info["out_of_road"] or info["arrival"])
    assert truncated == (not terminated and steps == env.config.horizon)
    assert info["success"] == (info["arrival"] and not info["collision"] and not info["out_of_road"])
    if info["success"]:
        assert info["route_completion"] > 0.8
    assert info["cost_collision"] == float(info["collision"])
    assert info["cost_out_of_road"] == float(info["out_of_road"])


def test_default_road_follows_seed_and_options_select_it(env):
    _, info = env.reset(seed=8)
    assert info["road"] == ROADS[8 % len(ROADS)] and env.road == info["road"]
    _, info = env.reset(seed=8, options={"road": "roundabout"})
    assert info["road"] == "roundabout"
    _, info = env.reset(seed=2, options={"road": "straight+roundabout"})
    assert info["road"] == "straight+roundabout"
    block_ids = [block.ID for block in env.metadrive.current_map.blocks]
    assert block_ids[1:] == ["S", "O"]


def test_bad_reset_arguments_are_user_errors(env):
    with pytest.raises(UserError, match="highway"):
        env.reset(seed=1, options={"road": "highway"})
    with pytest.raises(UserError, match="weather"):
        env.reset(seed=1, options={"weather": "rain"})
    with pytest.raises(UserError, match="seed"):
        env.reset(seed=-3)


def _rollout(env, seed, road, actions):
    obs, _ = env.reset(seed=seed, options={"road": road})
    trajectory = [obs]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        trajectory.append({**obs, "reward": np.float64(reward), "cost": np.float64(info["cost"])})
        if terminated or truncated:
            break
    return trajectory


def test_same_seed_road_and_actions_give_the_same_trajectory(env):
    actions = np.random.default_rng(0).uniform(-0.3, 1.0, size=(80, 2)).astype(np.float32)
    first = _rollout(env, 4, "intersection", actions)
    _rollout(env, 9, "curve", actions[:30])  # another scenario in between must not matter
    second = _rollout(env, 4, "intersection", actions)
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    other_seed = _rollout(env, 5, "intersection", actions)
    assert any(not np.array_equal(a["lidar"], b["lidar"]) for a, b in zip(first, other_seed, strict=False))


def test_driver_levels_behave_differently_on_the_same_scenario(env):
    rng = np.random.default_rng(7)
    cautious = run_episode(env, IDMDriver(sample_driver("cautious", rng), seed=1), seed=3, road="straight")
    reckless = run_episode(env, IDMDriver(sample_driver("reckless", rng), seed=1), seed=3, road="straight")
    assert cautious["mean_speed_kph"] < 35.0 < reckless["mean_speed_kph"]
    assert cautious["overspeed_fraction"] == 0.0 < reckless["overspeed_fraction"]
    assert reckless["cost"] > cautious["cost"]


def test_driver_parameters_stay_per_instance_and_traffic_gets_its_style(env):
    from metadrive.policy.idm_policy import IDMPolicy

    class_speed = IDMPolicy.NORMAL_SPEED
    env.reset(seed=6, options={"road": "straight"})
    slow = IDMDriver(sample_driver("cautious", np.random.default_rng(0)), seed=0)
    fast = IDMDriver(sample_driver("reckless", np.random.default_rng(0)), seed=0)
    slow.reset(env)
    fast.reset(env)
    assert slow.spec.target_speed_kph == slow._policy.NORMAL_SPEED
    assert fast._policy.NORMAL_SPEED == fast.spec.target_speed_kph != slow.spec.target_speed_kph
    assert fast.spec.time_wanted == fast._policy.TIME_WANTED
    assert class_speed == IDMPolicy.NORMAL_SPEED
    manager = env.metadrive.engine.traffic_manager
    traffic = manager._traffic_vehicles
    assert traffic, "density 0.15 should place traffic on a straight road"
    style = TRAFFIC_STYLES["aggressive"]
    for vehicle in traffic:
        policy = env.metadrive.engine.get_policy(vehicle.name)
        assert style.target_speed_kph == policy.NORMAL_SPEED and style.time_wanted == policy.TIME_WANTED


def test_env_applies_exactly_the_returned_clipped_action(env):
    env.reset(seed=3, options={"road": "curve"})
    driver = IDMDriver(sample_driver("reckless", np.random.default_rng(2)), seed=4)
    driver.reset(env)
    for _ in range(10):
        action = driver.act(env)
        assert action.dtype == np.float32 and np.all(np.abs(action) <= 1.0)
        _, _, terminated, truncated, info = env.step(action)
        np.testing.assert_allclose(env.vehicle.last_current_action[-1], action, atol=1e-6)
        np.testing.assert_array_equal(info["action"], action)
        if terminated or truncated:
            break
    _, _, _, _, info = env.step(np.array([5.0, -7.0]))
    np.testing.assert_array_equal(info["action"], [1.0, -1.0])


def test_driver_act_before_reset_is_an_error(env):
    env.reset(seed=1, options={"road": "straight"})
    with pytest.raises(RuntimeError, match="reset"):
        _normal_driver().act(env)
