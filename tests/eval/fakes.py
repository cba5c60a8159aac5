"""Small stand-ins for the simulator and a policy, importable by spawned executor workers.

The fake env's episode is a pure function of (seed, road, traffic density, action), so two runs
of the same seeds must give identical records, and its lengths differ a lot between seeds.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from fusiondrive.policy import Policy

SPEED_LIMIT_KPH = 40.0


def fake_episode_length(seed: int) -> int:
    """Very different lengths: 3 steps up to 200 steps."""
    return (3, 200, 7, 120, 40)[seed % 5] + seed % 3


class FakeEnv:
    """Gymnasium-like: reset(seed, options) / step(action) with the info keys SafeDriveEnv promises."""

    def __init__(self, env_config: dict[str, Any], crash_flag: str | None = None):
        self.env_config = env_config
        self.crash_flag = crash_flag
        self.seed = 0
        self.road = ""
        self.t = 0

    def _obs(self) -> dict[str, np.ndarray]:
        obs = {"state": np.full(4, self.t, dtype=np.float32)}
        if "bev" in self.env_config["modalities"]:
            obs["bev"] = np.full((84, 84, 5), self.t % 255, dtype=np.uint8)
        return obs

    def reset(self, seed: int, options: dict[str, Any] | None = None):
        self.seed, self.road, self.t = seed, (options or {})["road"], 0
        self.length = fake_episode_length(seed)
        return self._obs(), {}

    def step(self, action: np.ndarray):
        if self.crash_flag is not None and self.t == 2 and Path(self.crash_flag).exists():
            Path(self.crash_flag).unlink()  # crash exactly once: the retry must succeed
            os._exit(3)
        self.t += 1
        # Speed alternates around the limit so overspeed steps depend on the step index.
        speed = SPEED_LIMIT_KPH + (5.0 if self.t % 3 == 0 else -10.0) + float(action[1])
        overspeed = speed > SPEED_LIMIT_KPH
        density = float(self.env_config["traffic_density"])
        last = self.t >= self.length
        collision = last and self.seed % 4 == 1
        out_of_road = last and self.seed % 4 == 2
        arrival = last and self.seed % 4 in (0, 3)
        horizon = int(self.env_config["horizon"])
        truncated = self.t >= horizon and not last
        cost_overspeed = 0.02 * max(0.0, speed - SPEED_LIMIT_KPH)
        info = {
            "cost_collision": float(collision),
            "cost_out_of_road": float(out_of_road),
            "cost_overspeed": cost_overspeed,
            "collision": collision,
            "out_of_road": out_of_road,
            "arrival": arrival,
            "success": arrival and self.seed % 4 == 0,
            "speed_kph": speed,
            "overspeed": overspeed,
            "route_completion": self.t / self.length,
            "road": self.road,
            "seed": self.seed,
            "traffic_density": density,
        }
        info["cost"] = info["cost_collision"] + info["cost_out_of_road"] + cost_overspeed
        reward = 1.0 + density + 0.01 * self.seed
        return self._obs(), reward, last, truncated, info


def make_fake_env(env_config: dict[str, Any], crash_flag: str | None = None) -> FakeEnv:
    return FakeEnv(env_config, crash_flag)


class ConstantPolicy(Policy):
    def __init__(self, throttle: float = 0.5, forbidden_key: str | None = None):
        self.throttle = throttle
        self.forbidden_key = forbidden_key
        self.observed = 0

    def reset(self, batch_size=1, *, target_return=None, cost_budget=None, envs=None) -> None:
        self.batch_size = batch_size
        self.observed = 0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.forbidden_key in obs:
            raise AssertionError(f"the policy was shown {self.forbidden_key!r}, which it was not trained on")
        batch = next(iter(obs.values())).shape[0]
        return np.tile(np.array([0.0, self.throttle], dtype=np.float32), (batch, 1))

    def observe(self, rewards: np.ndarray, costs: np.ndarray) -> None:
        self.observed += 1


def make_constant_policy() -> Policy:
    return ConstantPolicy()


def make_state_only_policy() -> Policy:
    return ConstantPolicy(forbidden_key="bev")


class BudgetPolicy(ConstantPolicy):
    """Throttle grows with the cost budget C0: the fake env's overspeed cost then does too."""

    def reset(self, batch_size=1, *, target_return=None, cost_budget=None, envs=None) -> None:
        super().reset(batch_size)
        self.throttle = 0.0 if cost_budget is None else float(cost_budget)


def make_budget_policy() -> Policy:
    return BudgetPolicy()


class EnsembleBudgetPolicy(BudgetPolicy):
    """A fake ensemble whose member 1 speeds: the throttle is C0, plus 5 when member 1 acts."""

    def __init__(self, members: list[int] | None):
        super().__init__()
        self.members = [0, 1, 2] if members is None else list(members)
        self.member_indices = tuple(self.members)

    def reset(self, batch_size=1, *, target_return=None, cost_budget=None, envs=None) -> None:
        super().reset(batch_size, cost_budget=cost_budget)
        self.throttle += self.members_offset()

    def members_offset(self) -> float:
        """The throttle the acting members add to C0."""
        return 5.0 if 1 in self.members else 0.0


def make_ensemble_budget_policy(members: list[int] | None) -> Policy:
    return EnsembleBudgetPolicy(members)


class CheckingEnsemblePolicy(EnsembleBudgetPolicy):
    """A fake ensemble whose members check each other: alone, members 0 and 2 speed (throttle
    C0 + 5) and member 1 drives near the limit (C0 + 0.5); acting together the slowest member sets
    the throttle (as the cautious rule does) and each further member brakes by one more unit."""

    OFFSETS = (5.0, 0.5, 5.0)

    def members_offset(self) -> float:
        return min(self.OFFSETS[m] for m in self.members) - (len(self.members) - 1)


def make_checking_ensemble_policy(members: list[int] | None) -> Policy:
    return CheckingEnsemblePolicy(members)
