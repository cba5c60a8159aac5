"""A trained run's own held-out windows (``run.json`` ``validation_episodes``, never test
scenarios), batched as in training: what the research probes feed a model; and the one-step
comparison the world-model probes share (``one_step_columns``)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fusiondrive.algos.fusion import THROTTLE
from fusiondrive.algos.runs import load_algorithm
from fusiondrive.algos.trainer import build_sampler, open_dataset

BATCH = 256


@dataclass
class HeldOut:
    algo: Any
    dataset: Any
    sampler: Any
    episodes: np.ndarray

    def batches(self) -> Iterator[Any]:
        """Every held-out window once, ``BATCH`` at a time, in the sampler's order."""
        for start in range(0, len(self.sampler), BATCH):
            items = np.arange(start, min(start + BATCH, len(self.sampler)))
            yield self.sampler.batch_type.from_sampler(self.sampler.batch(items))


def held_out(run: Path) -> HeldOut:
    algo = load_algorithm(run, "cpu")
    record = json.loads((run / "run.json").read_text())
    dataset = open_dataset(record["dataset"]["path"])
    episodes = np.asarray(record["validation_episodes"], dtype=np.int64)
    if not len(episodes):
        raise SystemExit(f"{run} has no held-out episodes; train it with --val-fraction")
    return HeldOut(algo, dataset, build_sampler(dataset, type(algo), algo.config, episodes), episodes)


def with_last_throttle(batch: Any, value: float) -> Any:
    """``batch`` with the throttle of each window's last action set to ``value``."""
    actions = batch.actions.clone()
    actions[:, -1, THROTTLE] = value
    return dataclasses.replace(batch, actions=actions)


def one_step_columns(
    windows: HeldOut,
    observed: Callable[[dict[str, torch.Tensor]], np.ndarray],
    predicted: Callable[[Any, Any], np.ndarray],
) -> dict[str, np.ndarray]:
    """At every held-out window's last step: the real next value (``observed(batch.next_obs)``),
    the current one (``stays``: the predictor "nothing changes"), the world model's prediction
    (``predicted(model, batch)``: ``head``), and that prediction with the last action's throttle
    at full throttle (``full``) and at full brake (``brake``)."""
    model = windows.algo.model.eval()
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("true", "stays", "head", "full", "brake")}
    with torch.no_grad():
        for batch in windows.batches():
            columns["true"].append(observed(batch.next_obs))
            columns["stays"].append(observed(batch.obs))
            columns["head"].append(predicted(model, batch))
            columns["full"].append(predicted(model, with_last_throttle(batch, 1.0)))
            columns["brake"].append(predicted(model, with_last_throttle(batch, -1.0)))
    return {k: np.concatenate(c) for k, c in columns.items()}
