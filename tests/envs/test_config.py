import math

import pytest

from fusiondrive.envs.config import ROADS, CostConfig, EnvConfig, RewardConfig, road_blocks
from fusiondrive.errors import UserError


def test_six_roads_map_to_metadrive_blocks():
    assert [road_blocks(r) for r in ROADS] == ["S", "C", "r", "X", "T", "O"]
    assert road_blocks("straight+roundabout") == "SO"


def test_unknown_road_lists_valid_names():
    with pytest.raises(UserError) as err:
        EnvConfig(roads=("highway",))
    message = str(err.value)
    assert "highway" in message and all(r in message for r in ROADS) and "\n" not in message
    with pytest.raises(UserError, match="roundabou"):
        road_blocks("straight+roundabou")


@pytest.mark.parametrize("density", [0.0, -0.1, 1.5, math.nan, math.inf, "0.1", True])
def test_bad_density_rejected(density):
    with pytest.raises(UserError, match="traffic_density"):
        EnvConfig(traffic_density=density)


def test_mismatch_density_is_accepted():
    assert EnvConfig(traffic_density=0.15 * 1.5).traffic_density == pytest.approx(0.225)


@pytest.mark.parametrize("horizon", [0, -5, 2.5, True])
def test_bad_horizon_rejected(horizon):
    with pytest.raises(UserError, match="horizon"):
        EnvConfig(horizon=horizon)


@pytest.mark.parametrize("modalities", [(), ("camera",), ("state", "state")])
def test_bad_modalities_rejected(modalities):
    with pytest.raises(UserError, match="modalities"):
        EnvConfig(modalities=modalities)


def test_other_validation_errors():
    with pytest.raises(UserError, match="traffic_style"):
        EnvConfig(traffic_style="wild")
    with pytest.raises(UserError, match="traffic_mode"):
        EnvConfig(traffic_mode="respawn")
    with pytest.raises(UserError, match="roads"):
        EnvConfig(roads=())
    with pytest.raises(UserError, match="cost.speed_limit_kph"):
        CostConfig(speed_limit_kph=-1.0)
    with pytest.raises(UserError, match="reward.speed_weight"):
        RewardConfig(speed_weight=math.nan)


def test_round_trip_and_lists_become_tuples():
    config = EnvConfig(
        roads=["curve", "straight+roundabout"],
        traffic_density=0.3,
        traffic_style="aggressive",
        modalities=["state"],
        reward=RewardConfig(arrival_weight=3.0),
        cost=CostConfig(speed_limit_kph=50.0),
    )
    assert config.roads == ("curve", "straight+roundabout")
    data = config.to_dict()
    assert data["roads"] == ["curve", "straight+roundabout"] and data["cost"]["speed_limit_kph"] == 50.0
    assert EnvConfig.from_dict(data) == config


def test_from_dict_rejects_unknown_keys():
    with pytest.raises(UserError, match="trafic_density"):
        EnvConfig.from_dict({"trafic_density": 0.1})
    with pytest.raises(UserError, match="limit"):
        EnvConfig.from_dict({"cost": {"limit": 1.0}})


def test_unknown_render_mode_is_a_user_error():
    from fusiondrive.envs.safe_drive import SafeDriveEnv

    with pytest.raises(UserError, match="render_mode"):
        SafeDriveEnv(EnvConfig(), render_mode="movie")


def test_default_road_per_seed():
    config = EnvConfig(roads=("straight", "curve", "ramp"))
    assert [config.road_for_seed(s) for s in range(5)] == ["straight", "curve", "ramp", "straight", "curve"]
