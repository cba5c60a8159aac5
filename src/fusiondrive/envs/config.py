"""Typed configuration of the safe-driving context (road, traffic, reward, cost, episode rules).

Every MetaDrive behaviour that changes results is a field here, set on purpose; docs/env.md
explains each choice.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from fusiondrive.errors import UserError

ROADS = ("straight", "curve", "ramp", "intersection", "t-junction", "roundabout")
# MetaDrive procedural block IDs (S straight, C curve, r in-ramp merge, X, T, O).
ROAD_BLOCKS = {
    "straight": "S",
    "curve": "C",
    "ramp": "r",
    "intersection": "X",
    "t-junction": "T",
    "roundabout": "O",
}
# A multi-block route joins road names with "+", e.g. "straight+roundabout" -> blocks "SO".
ROUTE_SEPARATOR = "+"
MODALITIES = ("state", "lidar", "leader", "traffic", "route", "bev")
# What an env computes unless asked for less or more: "traffic" and "route" are computed only when
# asked for (the evaluator asks for them for a policy that reads them), so default configs stay as
# recorded.
DEFAULT_MODALITIES = ("state", "lidar", "leader", "bev")
TRAFFIC_MODES = ("continuous", "trigger")
# MetaDrive's traffic_density is the probability that a spawn slot holds a vehicle.
MIN_TRAFFIC_DENSITY = 0.0  # exclusive: an empty road is not a traffic context
MAX_TRAFFIC_DENSITY = 1.0


@dataclass(frozen=True)
class TrafficStyle:
    """IDM parameters of the surrounding vehicles (MetaDrive IDMPolicy attribute names)."""

    target_speed_kph: float
    acc_factor: float
    deacc_factor: float
    distance_wanted: float
    time_wanted: float


TRAFFIC_STYLES: dict[str, TrafficStyle] = {
    "calm": TrafficStyle(
        target_speed_kph=25.0, acc_factor=0.8, deacc_factor=-5.0, distance_wanted=12.0, time_wanted=2.0
    ),
    # MetaDrive's IDMPolicy defaults.
    "normal": TrafficStyle(
        target_speed_kph=30.0, acc_factor=1.0, deacc_factor=-5.0, distance_wanted=10.0, time_wanted=1.5
    ),
    "aggressive": TrafficStyle(
        target_speed_kph=40.0, acc_factor=1.5, deacc_factor=-6.0, distance_wanted=6.0, time_wanted=1.0
    ),
}


def road_blocks(road: str) -> str:
    """MetaDrive block sequence of a road name or a '+'-joined route; UserError if unknown."""
    parts = road.split(ROUTE_SEPARATOR)
    for part in parts:
        if part not in ROAD_BLOCKS:
            raise UserError(
                f"unknown road {part!r} in {road!r}; valid roads: {', '.join(ROADS)} "
                f"(join several with '{ROUTE_SEPARATOR}' for a multi-block route)"
            )
    return "".join(ROAD_BLOCKS[part] for part in parts)


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"{name} must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class RewardConfig:
    """r_t = progress_weight * (d_t - d_{t-1}) + speed_weight * v_t + arrival_weight * 1[goal].

    d_t is the distance travelled along the route in metres, v_t the speed in m/s. At 10 m/s a
    0.1 s step earns 1.0 for progress and 0.2 for speed; arriving earns 10.
    """

    progress_weight: float = 1.0
    speed_weight: float = 0.02
    arrival_weight: float = 10.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _finite(f"reward.{f.name}", getattr(self, f.name))


@dataclass(frozen=True)
class CostConfig:
    """c_t = collision_weight * 1[collision] + out_of_road_weight * 1[out of road]
    + overspeed_weight * max(0, v_kph - speed_limit_kph)."""

    collision_weight: float = 1.0
    out_of_road_weight: float = 1.0
    overspeed_weight: float = 0.02
    speed_limit_kph: float = 40.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if _finite(f"cost.{f.name}", getattr(self, f.name)) < 0:
                raise UserError(f"cost.{f.name} must be >= 0, got {getattr(self, f.name)!r}")


@dataclass(frozen=True)
class EnvConfig:
    """The context of the C^2-MDP plus the episode rules; see docs/env.md for each field."""

    roads: tuple[str, ...] = ROADS
    traffic_density: float = 0.15
    traffic_style: str = "normal"
    horizon: int = 1000
    modalities: tuple[str, ...] = DEFAULT_MODALITIES
    reward: RewardConfig = field(default_factory=RewardConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    # --- MetaDrive behaviours set on purpose (docs/env.md, "MetaDrive behaviours") ---
    traffic_mode: str = "continuous"
    accident_prob: float = 0.0
    crash_object_done: bool = True
    continuous_line_is_out_of_road: bool = True
    random_spawn_lane: bool = True
    random_lane_width: bool = False
    random_lane_num: bool = False
    lane_width: float = 3.5
    lane_num: int = 3
    idm_lane_change_for_traffic: bool = True

    def __post_init__(self) -> None:
        # Accept lists (from YAML/JSON) but store tuples so the config stays hashable and frozen.
        object.__setattr__(self, "roads", tuple(self.roads))
        object.__setattr__(self, "modalities", tuple(self.modalities))
        if not self.roads:
            raise UserError(f"roads must name at least one road; valid roads: {', '.join(ROADS)}")
        for road in self.roads:
            road_blocks(road)
        density = _finite("traffic_density", self.traffic_density)
        if not MIN_TRAFFIC_DENSITY < density <= MAX_TRAFFIC_DENSITY:
            raise UserError(
                f"traffic_density must be in ({MIN_TRAFFIC_DENSITY}, {MAX_TRAFFIC_DENSITY}], "
                f"got {density!r}; "
                "it is the probability that a spawn slot holds a vehicle (0.15 is typical)"
            )
        if self.traffic_style not in TRAFFIC_STYLES:
            raise UserError(
                f"unknown traffic_style {self.traffic_style!r}; valid: {', '.join(TRAFFIC_STYLES)}"
            )
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon <= 0:
            raise UserError(f"horizon must be a positive integer number of steps, got {self.horizon!r}")
        if not self.modalities:
            raise UserError(f"modalities must not be empty; choose from {', '.join(MODALITIES)}")
        unknown = [m for m in self.modalities if m not in MODALITIES]
        if unknown or len(set(self.modalities)) != len(self.modalities):
            raise UserError(
                f"modalities {list(self.modalities)} must be distinct names from {', '.join(MODALITIES)}"
            )
        if self.traffic_mode not in TRAFFIC_MODES:
            raise UserError(f"unknown traffic_mode {self.traffic_mode!r}; valid: {', '.join(TRAFFIC_MODES)}")
        accident_prob = _finite("accident_prob", self.accident_prob)
        if not 0.0 <= accident_prob <= 1.0:
            raise UserError(f"accident_prob must be in [0, 1], got {accident_prob!r}")
        if not 2.0 <= _finite("lane_width", self.lane_width) <= 6.0:
            raise UserError(f"lane_width must be in [2, 6] metres, got {self.lane_width!r}")
        if (
            isinstance(self.lane_num, bool)
            or not isinstance(self.lane_num, int)
            or not 1 <= self.lane_num <= 4
        ):
            raise UserError(f"lane_num must be an integer in [1, 4], got {self.lane_num!r}")

    def road_for_seed(self, seed: int) -> str:
        """The default road of a scenario seed: roads[seed % len(roads)]."""
        return self.roads[seed % len(self.roads)]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON/YAML-friendly dict (tuples become lists)."""
        data = dataclasses.asdict(self)
        data["roads"] = list(self.roads)
        data["modalities"] = list(self.modalities)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EnvConfig:
        """Inverse of ``to_dict``; unknown keys are a UserError (a typo must not be ignored)."""
        if not isinstance(data, dict):
            raise UserError(f"env config must be a mapping, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise UserError(f"unknown env config keys {unknown}; valid keys: {', '.join(sorted(known))}")
        values = dict(data)
        if "reward" in values and isinstance(values["reward"], dict):
            values["reward"] = _sub_from_dict(RewardConfig, values["reward"], "reward")
        if "cost" in values and isinstance(values["cost"], dict):
            values["cost"] = _sub_from_dict(CostConfig, values["cost"], "cost")
        return cls(**values)


def _sub_from_dict(cls, data: dict[str, Any], name: str):
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise UserError(f"unknown {name} config keys {unknown}; valid keys: {', '.join(sorted(known))}")
    return cls(**data)
