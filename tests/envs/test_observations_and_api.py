"""Observation modalities and the gymnasium API; each test owns (and closes) its env."""

import gymnasium
import numpy as np
import pytest

import fusiondrive.envs  # noqa: F401  (registers fusiondrive/SafeDrive-v0)
from fusiondrive.envs import (
    BEV_SHAPE,
    ENV_ID,
    LIDAR_BEAMS,
    STATE_DIM,
    EnvConfig,
    IDMDriver,
    SafeDriveEnv,
    sample_driver,
)
from fusiondrive.spec import (
    LEADER_DIM,
    ROUTE_DIM,
    ROUTE_RANGE_M,
    STEP_SECONDS,
    TRAFFIC_DIM,
    TRAFFIC_RANGE_M,
    front_gap_m,
    leader_closing_mps,
    leader_gap_m,
    leader_present,
    route_bends,
    traffic_neighbors,
)

pytestmark = pytest.mark.metadrive

EXPECTED = {
    "state": ((STATE_DIM,), np.float32),
    "lidar": ((LIDAR_BEAMS,), np.float32),
    "leader": ((LEADER_DIM,), np.float32),
    "bev": (BEV_SHAPE, np.uint8),
}


@pytest.mark.parametrize(
    "modalities",
    [("state",), ("lidar",), ("bev",), ("state", "lidar"), ("state", "lidar", "leader", "bev")],
)
def test_observation_keys_shapes_and_dtypes(modalities):
    env = SafeDriveEnv(EnvConfig(modalities=modalities, roads=("straight",)))
    try:
        obs, _ = env.reset(seed=3)
        lidar_min = 1.0
        for _ in range(40):
            obs, *_ = env.step(np.array([0.0, 0.6], dtype=np.float32))
            lidar_min = min(lidar_min, float(obs["lidar"].min())) if "lidar" in obs else lidar_min
        assert set(obs) == set(modalities) == set(env.observation_space.spaces)
        for key, value in obs.items():
            shape, dtype = EXPECTED[key]
            assert value.shape == shape and value.dtype == dtype
        assert env.observation_space.contains(obs)
        if "lidar" in obs:
            assert obs["lidar"].min() >= 0.0 and obs["lidar"].max() <= 1.0
            assert lidar_min < 1.0, "lidar must see the traffic on this scenario"
        if "bev" in obs:
            bev = obs["bev"]
            assert bev[..., 0].max() > 0, "road channel must show the road"
            assert bev[..., 1].max() > 0, "ego history channel must show past positions"
    finally:
        env.close()


def test_leader_is_the_vehicle_ahead_in_the_lane_and_its_closing_speed_moves_the_gap():
    """The gap shrinks by the closing speed times the step (STEP_SECONDS), and on a straight road the
    lidar's front return (bumper to bumper, any lane) is never farther than the leader (centre to
    centre, own lane)."""
    env = SafeDriveEnv(EnvConfig(modalities=("lidar", "leader"), roads=("straight",), traffic_density=0.3))
    try:
        obs, _ = env.reset(seed=3)
        driver = IDMDriver(sample_driver("normal", np.random.default_rng(0)), seed=0)
        driver.reset(env)
        leaders, fronts = [obs["leader"]], [front_gap_m(obs["lidar"])]
        md_config = env.metadrive.config
        step_seconds = md_config["physics_world_step_size"] * md_config["decision_repeat"]
        for _ in range(120):
            obs, _, terminated, truncated, _ = env.step(driver.act(env))
            leaders.append(obs["leader"])
            fronts.append(front_gap_m(obs["lidar"]))
            if terminated or truncated:
                break
    finally:
        env.close()
    leader = np.array(leaders)
    present = leader_present(leader)
    assert 10 < present.sum() < len(leader), "this scenario has a leader for part of the drive"
    assert np.all(leader[~present] == [1.0, 0.5, 0.0])
    gap = leader_gap_m(leader)
    closing = leader_closing_mps(leader)
    both = present[:-1] & present[1:]
    predicted_change = -STEP_SECONDS * (closing[:-1] + closing[1:]) / 2
    np.testing.assert_allclose((gap[1:] - gap[:-1])[both], predicted_change[both], atol=0.05)
    assert np.all(np.array(fronts)[present] <= gap[present])
    assert step_seconds == pytest.approx(STEP_SECONDS)


def test_traffic_holds_the_lane_leader_where_the_leader_vector_sees_it():
    """The "traffic" slots are objects in the ego's frame: while there is a leader in the lane on a
    straight road, within TRAFFIC_RANGE_M, one slot lies straight ahead at the leader's centre gap,
    moving at the leader's speed (the ego's less the closing speed); and it is computed only when
    asked for."""
    env = SafeDriveEnv(
        EnvConfig(modalities=("state", "leader", "traffic"), roads=("straight",), traffic_density=0.5)
    )
    try:
        obs, _ = env.reset(seed=3)
        assert obs["traffic"].shape == (TRAFFIC_DIM,) and obs["traffic"].dtype == np.float32
        driver = IDMDriver(sample_driver("normal", np.random.default_rng(0)), seed=0)
        driver.reset(env)
        matched = 0
        for _ in range(300):
            obs, _, terminated, truncated, info = env.step(driver.act(env))
            assert obs["traffic"].min() >= 0.0 and obs["traffic"].max() <= 1.0
            if leader_present(obs["leader"]) and leader_gap_m(obs["leader"]) < TRAFFIC_RANGE_M - 1:
                slots = traffic_neighbors(obs["traffic"])
                ahead = slots["present"] & (np.abs(slots["y"]) < 1.0) & (slots["x"] > 0)
                assert ahead.any(), "the lane's leader must be among the objects around the ego"
                nearest = np.flatnonzero(ahead)[0]
                assert slots["x"][nearest] == pytest.approx(float(leader_gap_m(obs["leader"])), abs=0.5)
                leader_mps = info["speed_kph"] / 3.6 - float(leader_closing_mps(obs["leader"]))
                assert slots["vx"][nearest] == pytest.approx(leader_mps, abs=0.5)
                matched += 1
            if terminated or truncated:
                break
        assert matched > 10, "this scenario has a leader for part of the drive"
    finally:
        env.close()
    assert "traffic" not in EnvConfig().modalities


def test_route_holds_the_radius_of_the_ego_lane_and_the_distance_to_the_next_one():
    """The "route" slots: the ego's own lane first (its radius, inf when straight), then the lane
    it continues into on its route, as far ahead as the rest of the ego's lane; through the
    roundabout the ego drives curved lanes, and sees a bend ahead before it enters one; and it is
    computed only when asked for."""
    env = SafeDriveEnv(EnvConfig(modalities=("state", "route"), roads=("roundabout",), traffic_density=0.05))
    try:
        obs, _ = env.reset(seed=11)
        assert obs["route"].shape == (ROUTE_DIM,) and obs["route"].dtype == np.float32
        driver = IDMDriver(sample_driver("cautious", np.random.default_rng(0)), seed=0)
        driver.reset(env)
        curved = bend_ahead = checked = 0
        for _ in range(400):
            obs, _, terminated, truncated, _ = env.step(driver.act(env))
            bends = route_bends(obs["route"])
            lane = env.vehicle.lane
            radius = float(lane.radius) if type(lane).__name__ == "CircularLane" else np.inf
            assert bends["radius"][0] == pytest.approx(radius, rel=1e-4)
            assert bends["distance"][0] == 0.0
            left = float(lane.length - lane.local_coordinates(env.vehicle.position)[0])
            route = list(env.vehicle.navigation.checkpoints)
            roads = list(zip(route[:-1], route[1:], strict=True))
            continues = tuple(lane.index[:2]) in roads[:-1]  # the route goes on after this road
            if continues and 0.0 < left < ROUTE_RANGE_M - 1:
                assert bends["distance"][1] == pytest.approx(left, abs=0.05)
                checked += 1
            curved += np.isfinite(radius)
            bend_ahead += bool(np.isinf(radius) and np.isfinite(bends["radius"][1:]).any())
            if terminated or truncated:
                break
        assert curved > 10 and bend_ahead > 5 and checked > 20, (curved, bend_ahead, checked)
    finally:
        env.close()
    assert "route" not in EnvConfig().modalities


def test_gymnasium_make_reset_options_step_and_truncation():
    env = gymnasium.make(ENV_ID, config=EnvConfig(modalities=("state",), horizon=15))
    try:
        obs, info = env.reset(seed=2, options={"road": "ramp"})
        assert info["road"] == "ramp" and obs["state"].shape == (STATE_DIM,)
        steps = 0
        while steps < 100:
            steps += 1
            result = env.step(np.zeros(2, dtype=np.float32))  # standing still: no arrival, no crash
            assert len(result) == 5
            _, _, terminated, truncated, info = result
            if terminated or truncated:
                break
        assert (steps, terminated, truncated) == (15, False, True)
        assert info["success"] is False
        # A driver works through gymnasium's wrappers too.
        driver = IDMDriver(sample_driver("normal", np.random.default_rng(0)), seed=0)
        env.reset(seed=3, options={"road": "straight"})
        driver.reset(env)
        _, _, _, _, info = env.step(driver.act(env))
        assert info["road"] == "straight"
    finally:
        env.close()


def test_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    env = SafeDriveEnv(EnvConfig(modalities=("state", "lidar"), roads=("curve",)))
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_rgb_array_render_is_the_headless_top_down_view():
    env = SafeDriveEnv(EnvConfig(modalities=("state",)), render_mode="rgb_array")
    try:
        env.reset(seed=1, options={"road": "roundabout"})
        env.step(np.array([0.0, 0.5], dtype=np.float32))
        frame = env.render()
        assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
        assert frame.min() < frame.max(), "the frame must show something"
    finally:
        env.close()
