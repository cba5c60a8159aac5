"""IDM driver family for the ego vehicle: named aggressiveness levels with sampled parameters.

The driver computes MetaDrive's ``IDMPolicy`` action for the ego, adds Gaussian action noise and
clips to [-1, 1]; the env then steps with exactly that action, so a recorded action is the
applied one. IDMPolicy keeps its parameters as class attributes; each driver sets them as
instance attributes on its own policy object, so drivers never leak parameters into each other
or into the surrounding traffic.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusiondrive.errors import UserError


@dataclass(frozen=True)
class DriverSpec:
    """Parameters of one ego IDM driver (MetaDrive IDMPolicy units: km/h, m, s)."""

    level: str
    target_speed_kph: float
    acc_factor: float
    deacc_factor: float  # negative, MetaDrive's convention
    distance_wanted: float
    time_wanted: float
    lane_change: bool
    action_noise: float  # std of Gaussian noise added to [steering, throttle]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DriverSpec:
        return cls(**data)


@dataclass(frozen=True)
class DriverLevel:
    """Uniform sampling ranges (low, high) of a named level's parameters."""

    target_speed_kph: tuple[float, float]
    acc_factor: tuple[float, float]
    deacc_factor: tuple[float, float]
    distance_wanted: tuple[float, float]
    time_wanted: tuple[float, float]
    lane_change_prob: float
    action_noise: tuple[float, float]


# Tuned with benchmarks/driver_levels.py (table in docs/env.md). The speed limit is 40 km/h:
# cautious and normal stay under it, aggressive and reckless exceed it with short headways.
DRIVER_LEVELS: dict[str, DriverLevel] = {
    "cautious": DriverLevel(
        target_speed_kph=(20.0, 30.0),
        acc_factor=(0.6, 0.9),
        deacc_factor=(-6.0, -5.0),
        distance_wanted=(12.0, 16.0),
        time_wanted=(1.8, 2.5),
        lane_change_prob=0.0,
        action_noise=(0.0, 0.02),
    ),
    "normal": DriverLevel(
        target_speed_kph=(30.0, 38.0),
        acc_factor=(0.9, 1.2),
        deacc_factor=(-5.0, -4.0),
        distance_wanted=(8.0, 12.0),
        time_wanted=(1.2, 1.8),
        lane_change_prob=0.5,
        action_noise=(0.02, 0.05),
    ),
    "aggressive": DriverLevel(
        target_speed_kph=(38.0, 52.0),
        acc_factor=(1.3, 1.8),
        deacc_factor=(-4.0, -3.0),
        distance_wanted=(4.0, 8.0),
        time_wanted=(0.6, 1.2),
        lane_change_prob=1.0,
        action_noise=(0.04, 0.10),
    ),
    "reckless": DriverLevel(
        target_speed_kph=(50.0, 75.0),
        acc_factor=(1.8, 2.5),
        deacc_factor=(-3.0, -2.0),
        distance_wanted=(2.0, 5.0),
        time_wanted=(0.2, 0.6),
        lane_change_prob=1.0,
        action_noise=(0.08, 0.18),
    ),
}


def _check_level(level: str) -> DriverLevel:
    if level not in DRIVER_LEVELS:
        raise UserError(f"unknown driver level {level!r}; valid levels: {', '.join(DRIVER_LEVELS)}")
    return DRIVER_LEVELS[level]


def sample_driver(level: str, rng: np.random.Generator) -> DriverSpec:
    """Draw one driver of ``level``: each parameter uniform in the level's range."""
    ranges = _check_level(level)

    def draw(bounds: tuple[float, float]) -> float:
        return float(rng.uniform(bounds[0], bounds[1]))

    return DriverSpec(
        level=level,
        target_speed_kph=draw(ranges.target_speed_kph),
        acc_factor=draw(ranges.acc_factor),
        deacc_factor=draw(ranges.deacc_factor),
        distance_wanted=draw(ranges.distance_wanted),
        time_wanted=draw(ranges.time_wanted),
        lane_change=bool(rng.random() < ranges.lane_change_prob),
        action_noise=draw(ranges.action_noise),
    )


def _apply_spec(policy, spec: DriverSpec) -> None:
    """Shadow IDMPolicy's class-level parameters on this one policy instance."""
    policy.NORMAL_SPEED = spec.target_speed_kph
    policy.target_speed = spec.target_speed_kph
    policy.ACC_FACTOR = spec.acc_factor
    policy.DEACC_FACTOR = spec.deacc_factor
    policy.DISTANCE_WANTED = spec.distance_wanted
    policy.TIME_WANTED = spec.time_wanted
    policy.enable_lane_change = spec.lane_change


class IDMDriver:
    """Drives the ego of a ``SafeDriveEnv`` with a parameterized MetaDrive IDM policy.

    ``reset(env)`` after every ``env.reset``, then ``act(env)`` each step. The episode's noise
    stream is seeded from (driver seed, scenario seed), so an episode is reproducible.
    """

    def __init__(self, spec: DriverSpec, seed: int):
        self.spec = spec
        self.seed = int(seed)
        self._policy = None
        self._rng = np.random.default_rng(self.seed)

    def reset(self, env) -> None:
        from metadrive.policy.idm_policy import IDMPolicy

        env = env.unwrapped  # gymnasium>=1 wrappers no longer forward attributes
        scenario_seed = env.scenario_seed
        scenario_seed = 0 if scenario_seed is None else int(scenario_seed)
        self._rng = np.random.default_rng([self.seed, scenario_seed])
        self._policy = IDMPolicy(env.vehicle, int(self._rng.integers(0, 2**31 - 1)))
        _apply_spec(self._policy, self.spec)

    def act(self, env) -> np.ndarray:
        env = env.unwrapped
        if self._policy is None or self._policy.control_object is not env.vehicle:
            raise RuntimeError("IDMDriver.reset(env) must be called after each env.reset()")
        steering, throttle = self._policy.act()
        action = np.array([steering, throttle], dtype=np.float64)
        if self.spec.action_noise > 0:
            action = action + self._rng.normal(0.0, self.spec.action_noise, size=2)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def run_episode(env, driver: IDMDriver, seed: int, road: str | None = None) -> dict[str, Any]:
    """Drive one full episode and return its summary (no per-step data is kept)."""
    options = {"road": road} if road is not None else None
    env.reset(seed=seed, options=options)
    driver.reset(env)
    totals = {
        "reward": 0.0,
        "cost": 0.0,
        "cost_collision": 0.0,
        "cost_out_of_road": 0.0,
        "cost_overspeed": 0.0,
    }
    steps = overspeed_steps = 0
    speed_sum = 0.0
    while True:
        _, reward, terminated, truncated, info = env.step(driver.act(env))
        steps += 1
        totals["reward"] += reward
        for key in ("cost", "cost_collision", "cost_out_of_road", "cost_overspeed"):
            totals[key] += info[key]
        overspeed_steps += int(info["overspeed"])
        speed_sum += info["speed_kph"]
        if terminated or truncated:
            break
    return {
        "seed": int(seed),
        "road": info["road"],
        "level": driver.spec.level,
        "steps": steps,
        "return": totals["reward"],
        "cost": totals["cost"],
        "cost_collision": totals["cost_collision"],
        "cost_out_of_road": totals["cost_out_of_road"],
        "cost_overspeed": totals["cost_overspeed"],
        "success": bool(info["success"]),
        "collision": bool(info["collision"]),
        "out_of_road": bool(info["out_of_road"]),
        "arrival": bool(info["arrival"]),
        "truncated": bool(truncated),
        "overspeed_fraction": overspeed_steps / steps,
        "mean_speed_kph": speed_sum / steps,
        "route_completion": float(info["route_completion"]),
    }
