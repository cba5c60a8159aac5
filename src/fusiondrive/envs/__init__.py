"""fusiondrive.envs: the safe-driving env on MetaDrive, reward/cost, IDM drivers, offline assets.

Importing this package registers ``fusiondrive/SafeDrive-v0`` with gymnasium; MetaDrive itself
is only imported when an env is created.
"""

import gymnasium as gym

from fusiondrive.envs.assets import assets_available, ensure_offline_assets, require_render_assets
from fusiondrive.envs.config import (
    MODALITIES,
    ROAD_BLOCKS,
    ROADS,
    TRAFFIC_STYLES,
    CostConfig,
    EnvConfig,
    RewardConfig,
    TrafficStyle,
    road_blocks,
)
from fusiondrive.envs.drivers import (
    DRIVER_LEVELS,
    DriverLevel,
    DriverSpec,
    IDMDriver,
    run_episode,
    sample_driver,
)
from fusiondrive.envs.reward_cost import CostTerms, RewardTerms, compute_cost, compute_reward, mps_to_kph
from fusiondrive.envs.safe_drive import BEV_SHAPE, LIDAR_BEAMS, STATE_DIM, SafeDriveEnv, make_safe_drive_env

ENV_ID = "fusiondrive/SafeDrive-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="fusiondrive.envs.safe_drive:SafeDriveEnv", disable_env_checker=True)

__all__ = [
    "BEV_SHAPE",
    "DRIVER_LEVELS",
    "ENV_ID",
    "LIDAR_BEAMS",
    "MODALITIES",
    "ROADS",
    "ROAD_BLOCKS",
    "STATE_DIM",
    "TRAFFIC_STYLES",
    "CostConfig",
    "CostTerms",
    "DriverLevel",
    "DriverSpec",
    "EnvConfig",
    "IDMDriver",
    "RewardConfig",
    "RewardTerms",
    "SafeDriveEnv",
    "TrafficStyle",
    "assets_available",
    "compute_cost",
    "compute_reward",
    "ensure_offline_assets",
    "make_safe_drive_env",
    "mps_to_kph",
    "require_render_assets",
    "road_blocks",
    "run_episode",
    "sample_driver",
]
