"""How one episode of ``SafeDriveEnv`` becomes an ``EpisodeRecord``, whoever drives it.

The collector (IDM drivers) and ``fusiondrive drive`` (a person) both feed every step through
an ``EpisodeRecorder``, so a human episode is stored exactly like an IDM one: row ``t`` holds
the observation before the action, the applied action and what the step returned.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fusiondrive.data import schema
from fusiondrive.data.storage import EpisodeRecord

# The step fields copied from the env's info dict (``costs`` is info["cost"]).
_INFO_STEP_FIELDS = {
    "costs": "cost",
    "cost_collision": "cost_collision",
    "cost_out_of_road": "cost_out_of_road",
    "cost_overspeed": "cost_overspeed",
    "speed_kph": "speed_kph",
}


class EpisodeRecorder:
    """Collects one episode step by step: ``step(...)`` after every ``env.step``, then ``finish``."""

    def __init__(self, first_observation: dict[str, np.ndarray]):
        self._obs = first_observation
        self._modalities = list(first_observation)
        self._observations: dict[str, list[np.ndarray]] = {m: [] for m in self._modalities}
        self._columns: dict[str, list[Any]] = {name: [] for name in schema.STEP_FIELDS}
        self._overspeed_steps = 0
        self._last_info: dict[str, Any] | None = None
        self.cost_so_far = 0.0
        self.return_so_far = 0.0

    @property
    def length(self) -> int:
        return len(self._columns["rewards"])

    def step(
        self,
        action: Any,
        obs: dict[str, np.ndarray],
        reward: float,
        terminated: bool,
        truncated: bool,
        info: dict[str, Any],
    ) -> bool:
        """Record one ``env.step(action)`` and its result; True when the episode has ended."""
        for m in self._modalities:
            self._observations[m].append(self._obs[m])
        self._obs = obs
        self._columns["actions"].append(info.get("action", action))
        self._columns["rewards"].append(reward)
        for name, key in _INFO_STEP_FIELDS.items():
            self._columns[name].append(info[key])
        self._columns["terminals"].append(terminated)
        self._columns["timeouts"].append(truncated)
        self._overspeed_steps += int(info["overspeed"])
        self._last_info = info
        self.cost_so_far += float(info["cost"])
        self.return_so_far += float(reward)
        return bool(terminated or truncated)

    def finish(self, episode_fields: dict[str, Any]) -> EpisodeRecord:
        """The finished episode; ``episode_fields`` are who drove it and where (index, seeds,
        roads, levels, sources, drivers, driver parameters). The outcome comes from the last step."""
        if self._last_info is None:
            raise ValueError("an episode needs at least one step")
        info = self._last_info
        steps = {
            name: np.asarray(values, dtype=schema.STEP_FIELDS[name].dtype)
            for name, values in self._columns.items()
        }
        outcome = {
            "success": bool(info["success"]),
            "arrival": bool(info["arrival"]),
            "collision": bool(info["collision"]),
            "out_of_road": bool(info["out_of_road"]),
            "overspeed_steps": self._overspeed_steps,
            "route_completion": float(info["route_completion"]),
        }
        return EpisodeRecord(
            observations={m: np.stack(rows) for m, rows in self._observations.items()},
            final_observation={m: np.asarray(self._obs[m]) for m in self._modalities},
            steps=steps,
            info={**episode_fields, **outcome},
        )
