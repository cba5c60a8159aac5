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

pytestmark = pytest.mark.metadrive

EXPECTED = {
    "state": ((STATE_DIM,), np.float32),
    "lidar": ((LIDAR_BEAMS,), np.float32),
    "bev": (BEV_SHAPE, np.uint8),
}


@pytest.mark.parametrize(
    "modalities", [("state",), ("lidar",), ("bev",), ("state", "lidar"), ("state", "lidar", "bev")]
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
