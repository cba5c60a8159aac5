"""Per-episode records -> the paper's metrics.

Definitions (also in docs/evaluation.md):

- reward, cost, cost terms, length: episode sums (length in env steps); reported as mean and
  std over episodes.
- success rate: fraction of episodes with ``success`` (arrived without collision or leaving the
  road, within the step limit).
- per road, the five safety metrics of the paper's radar figure, each in [0, 1], higher = safer:
  AR  arrival rate: fraction of episodes that reached the destination;
  NS  not speeding: mean over episodes of the fraction of the episode's steps with speed at or
      below the limit (40 km/h), i.e. ``1 - overspeed_steps / length``;
  IT  in time: fraction of episodes that arrived within the step limit (``length <= horizon``);
  CF  collision-free: fraction of episodes without any collision;
  SL  stayed on road: fraction of episodes that never left the road.

All stds are population stds (``ddof=0``), so one value has std 0. When several evaluation
files of one method (one per training seed) are combined, each seed contributes its episode
mean and the combined value is mean and std of those per-seed means.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from fusiondrive.envs.config import ROADS

SAFETY_METRICS = ("AR", "NS", "IT", "CF", "SL")
SAFETY_METRIC_NAMES = {
    "AR": "arrival",
    "NS": "not speeding",
    "IT": "in time",
    "CF": "collision-free",
    "SL": "stayed on road",
}
# How an episode ended, first matching kind: a success, else what stopped it (a collision ends it,
# leaving the road ends it), else the step limit, else it ended without arriving (e.g. stuck).
EPISODE_OUTCOMES = ("success", "collision", "out of road", "timeout", "no arrival")
# Episode sums reported as mean and std over episodes.
SUMMED_QUANTITIES = ("reward", "cost", "cost_collision", "cost_out_of_road", "cost_overspeed", "length")


@dataclass
class EpisodeRecord:
    """What one evaluated episode produced; everything the metrics need, nothing timing-dependent."""

    seed: int
    road: str
    reward: float
    cost: float
    cost_collision: float
    cost_out_of_road: float
    cost_overspeed: float
    length: int
    success: bool
    arrival: bool
    collision: bool
    out_of_road: bool
    overspeed_steps: int
    timeout: bool = False
    retries: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EpisodeRecord:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


def episode_outcome(episode: Mapping[str, Any]) -> str:
    """The ``EPISODE_OUTCOMES`` kind of one episode (an ``EpisodeRecord`` as a dict)."""
    if episode["success"]:
        return "success"
    if episode["collision"]:
        return "collision"
    if episode["out_of_road"]:
        return "out of road"
    return "timeout" if episode.get("timeout") else "no arrival"


def ordered_roads(roads: Iterable[str]) -> list[str]:
    """The paper's road order (straight ... roundabout), then routes and other names alphabetically."""
    unique = set(roads)
    return [r for r in ROADS if r in unique] + sorted(unique - set(ROADS))


def mean_std(values: Sequence[float]) -> dict[str, float]:
    """``{"mean", "std"}`` of ``values`` (population std); NaN for an empty sequence."""
    if len(values) == 0:
        return {"mean": math.nan, "std": math.nan}
    arr = np.asarray(values, dtype=np.float64)
    return {"mean": float(arr.mean()), "std": float(arr.std())}


def safety_metrics(records: Sequence[EpisodeRecord], horizon: int) -> dict[str, float]:
    """AR, NS, IT, CF, SL over ``records`` (see the module docstring)."""
    if not records:
        return dict.fromkeys(SAFETY_METRICS, math.nan)
    n = len(records)
    not_speeding = [1.0 - r.overspeed_steps / r.length if r.length > 0 else 1.0 for r in records]
    return {
        "AR": sum(r.arrival for r in records) / n,
        "NS": float(np.mean(not_speeding)),
        "IT": sum(r.arrival and r.length <= horizon for r in records) / n,
        "CF": sum(not r.collision for r in records) / n,
        "SL": sum(not r.out_of_road for r in records) / n,
    }


def _overall(records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    out: dict[str, Any] = {"episodes": len(records)}
    for name in SUMMED_QUANTITIES:
        out[name] = mean_std([getattr(r, name) for r in records])
    out["success_rate"] = mean_std([float(r.success) for r in records])
    out["retries"] = int(sum(r.retries for r in records))
    return out


def aggregate(records: Iterable[EpisodeRecord], horizon: int) -> dict[str, Any]:
    """Aggregates of one evaluation: overall quantities, the safety metrics, and the same per road."""
    records = list(records)
    overall = _overall(records)
    overall["safety"] = safety_metrics(records, horizon)
    per_road: dict[str, Any] = {}
    for road in ordered_roads(r.road for r in records):
        subset = [r for r in records if r.road == road]
        per_road[road] = _overall(subset)
        per_road[road]["safety"] = safety_metrics(subset, horizon)
    return {"overall": overall, "per_road": per_road}


def combine_seeds(per_seed_records: Sequence[Sequence[EpisodeRecord]], horizon: int) -> dict[str, Any]:
    """Mean ± std over training seeds: each inner sequence is one seed's episodes.

    With a single seed the std is over that seed's episodes instead (there is nothing to vary),
    and ``std_over`` says which one a reader is looking at.
    """
    per_seed = [list(records) for records in per_seed_records if records]
    if not per_seed:
        raise ValueError("combine_seeds needs at least one non-empty seed")
    pooled = [r for records in per_seed for r in records]
    out: dict[str, Any] = {"seeds": len(per_seed), "episodes": len(pooled)}
    if len(per_seed) == 1:
        out["std_over"] = "episodes"
        overall = _overall(pooled)
        for name in (
            "reward",
            "cost",
            "success_rate",
            "cost_collision",
            "cost_out_of_road",
            "cost_overspeed",
        ):
            out[name] = overall[name]
    else:
        out["std_over"] = "training seeds"
        for name in ("reward", "cost", "cost_collision", "cost_out_of_road", "cost_overspeed"):
            out[name] = mean_std([float(np.mean([getattr(r, name) for r in rs])) for rs in per_seed])
        out["success_rate"] = mean_std([float(np.mean([r.success for r in rs])) for rs in per_seed])
    # The radar plot pools every seed's episodes per road: the rates are episode frequencies.
    out["safety_per_road"] = {
        road: safety_metrics([r for r in pooled if r.road == road], horizon)
        for road in ordered_roads(r.road for r in pooled)
    }
    return out
