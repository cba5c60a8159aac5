"""The IDM expert as a ``Policy`` (``expert:<level>``), so Table II's expert row is evaluated by
the same code path as every learned policy.

It is privileged: it drives from the simulator state (``envs`` passed to ``reset``), not from
the observation. Each level uses one fixed driver spec (drawn once with a fixed generator), so
every episode of ``expert:normal`` is driven by the same driver.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from fusiondrive.errors import UserError
from fusiondrive.policy import Policy

EXPERT_PREFIX = "expert:"
# Fixes each level's driver spec and the driver's noise seed; part of what "expert:<level>" means.
EXPERT_SPEC_SEED = 0


def expert_levels() -> tuple[str, ...]:
    from fusiondrive.envs import DRIVER_LEVELS

    return tuple(DRIVER_LEVELS)


def parse_expert_target(target: str) -> str | None:
    """The level of an ``expert:<level>`` target, None for any other target; UserError if unknown."""
    if not target.startswith(EXPERT_PREFIX):
        return None
    level = target[len(EXPERT_PREFIX) :]
    levels = expert_levels()
    if level not in levels:
        raise UserError(
            f"unknown expert level {level!r}; use one of {', '.join(EXPERT_PREFIX + lv for lv in levels)}"
        )
    return level


def expert_spec(level: str) -> Any:
    from fusiondrive.envs import sample_driver

    return sample_driver(level, np.random.default_rng(EXPERT_SPEC_SEED))


class ExpertPolicy(Policy):
    """Drives each env with an ``IDMDriver`` of the level's fixed spec."""

    def __init__(self, level: str):
        self.level = level
        self.spec = expert_spec(level)
        self._envs: list[Any] = []
        self._drivers: list[Any] = []

    def _driver(self, index: int) -> Any:
        from fusiondrive.envs import IDMDriver

        # IDMDriver seeds its action noise from (this seed, the env's scenario seed) on each
        # reset, so an episode is reproducible wherever it runs.
        while len(self._drivers) <= index:
            self._drivers.append(IDMDriver(self.spec, EXPERT_SPEC_SEED))
        return self._drivers[index]

    def reset(
        self,
        batch_size: int = 1,
        *,
        target_return: float | None = None,
        cost_budget: float | None = None,
        envs: Sequence[Any] | None = None,
    ) -> None:
        if envs is None or len(envs) != batch_size:
            raise ValueError(
                "the IDM expert drives from the simulator: pass one env per batch entry as envs="
            )
        self._envs = list(envs)
        for index, env in enumerate(self._envs):
            self._driver(index).reset(env)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.stack(
            [
                np.asarray(driver.act(env), dtype=np.float32)
                for driver, env in zip(self._drivers, self._envs, strict=True)
            ]
        )


def make_expert_policy(level: str) -> Policy:
    """Picklable policy factory for the executor's workers."""
    return ExpertPolicy(level)
