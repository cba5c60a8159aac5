"""A trained run's own held-out windows (``run.json`` ``validation_episodes``, never test
scenarios), batched as in training: what the research probes feed a model."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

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
            items = [self.sampler[i] for i in range(start, min(start + BATCH, len(self.sampler)))]
            yield self.sampler.batch_type.collate(items)


def held_out(run: Path) -> HeldOut:
    algo = load_algorithm(run, "cpu")
    record = json.loads((run / "run.json").read_text())
    dataset = open_dataset(record["dataset"]["path"])
    episodes = np.asarray(record["validation_episodes"], dtype=np.int64)
    if not len(episodes):
        raise SystemExit(f"{run} has no held-out episodes; train it with --val-fraction")
    return HeldOut(algo, dataset, build_sampler(dataset, type(algo), algo.config, episodes), episodes)
