"""The paper's reward and cost as pure functions, each term returned separately."""

from __future__ import annotations

from dataclasses import dataclass

from fusiondrive.envs.config import CostConfig, RewardConfig

KPH_PER_MPS = 3.6


def mps_to_kph(speed_mps: float) -> float:
    """MetaDrive's ``info["velocity"]`` / ``vehicle.speed`` are m/s; the speed limit is km/h."""
    return float(speed_mps) * KPH_PER_MPS


@dataclass(frozen=True)
class RewardTerms:
    progress: float
    speed: float
    arrival: float

    @property
    def total(self) -> float:
        return self.progress + self.speed + self.arrival


@dataclass(frozen=True)
class CostTerms:
    collision: float
    out_of_road: float
    overspeed: float

    @property
    def total(self) -> float:
        return self.collision + self.out_of_road + self.overspeed


def compute_reward(
    distance_now_m: float, distance_before_m: float, speed_mps: float, arrived: bool, config: RewardConfig
) -> RewardTerms:
    """r_t = w1 (d_t - d_{t-1}) + w2 v_t + w3 1[goal]; d in metres along the route, v in m/s."""
    return RewardTerms(
        progress=config.progress_weight * (float(distance_now_m) - float(distance_before_m)),
        speed=config.speed_weight * float(speed_mps),
        arrival=config.arrival_weight * float(bool(arrived)),
    )


def compute_cost(collision: bool, out_of_road: bool, speed_kph: float, config: CostConfig) -> CostTerms:
    """c_t = 1[collision] + 1[out of road] + 0.02 max(0, v_kph - 40), with configurable weights."""
    return CostTerms(
        collision=config.collision_weight * float(bool(collision)),
        out_of_road=config.out_of_road_weight * float(bool(out_of_road)),
        overspeed=config.overspeed_weight * max(0.0, float(speed_kph) - config.speed_limit_kph),
    )
