"""Training throughput of every baseline (and FUSION as the reference), measured in one run.

For each algorithm: build its quick-preset config and its sampler on the same dataset, then
time ``update`` on pre-drawn batches (batch loading, ``sampler.batch``, is timed separately and
printed as its own column). Prints updates/s, samples/s (timesteps per second:
batch size x context length for sequence methods) and the ratio to FUSION's samples/s.

    .venv/bin/python benchmarks/baselines_throughput.py                 # synthetic, quick-shaped
    .venv/bin/python benchmarks/baselines_throughput.py --data DIR      # a collected dataset
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fusiondrive.algos.presets import build_config
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.algos.trainer import build_sampler, timesteps_per_update
from fusiondrive.spec import DataSpec

ALGORITHMS = ("fusion", "bc-safe", "bcq-lag", "bear-lag", "cpq", "icil", "bnn", "gsa", "cdt", "fisor")


def _dataset(data_dir: str | None, episodes: int):
    from fusiondrive.data import OfflineDataset

    if data_dir is not None:
        return OfflineDataset(Path(data_dir)), None
    from fusiondrive.data.synthetic import SyntheticSpec, write_synthetic_dataset

    tmp = tempfile.TemporaryDirectory(prefix="baselines-throughput-")
    # Quick-dataset shapes: 19-dim state, 240 lidar beams, no BEV, long episodes.
    spec = SyntheticSpec(episodes=episodes, min_length=100, max_length=400, modalities=("state", "lidar"))
    write_synthetic_dataset(Path(tmp.name) / "data", spec)
    return OfflineDataset(Path(tmp.name) / "data"), tmp


def measure(name: str, dataset, preset: str, updates: int, warmup: int, seed: int) -> dict[str, float]:
    entry = get_algorithm(name)
    config = build_config(entry, preset)
    spec = DataSpec.from_dataset(dataset, tuple(config.modalities))
    sampler = build_sampler(dataset, entry.cls, config, None)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    algo = entry.cls(config, spec, "cpu")
    start = time.perf_counter()
    batches = [
        sampler.batch_type.from_sampler(sampler.batch(rng.integers(0, len(sampler), config.batch_size)))
        for _ in range(warmup + updates)
    ]
    load_s = (time.perf_counter() - start) / len(batches)
    for step, batch in enumerate(batches[:warmup]):
        algo.update(batch, step)
    start = time.perf_counter()
    for step, batch in enumerate(batches[warmup:], start=warmup):
        algo.update(batch, step)
    update_s = (time.perf_counter() - start) / updates
    per_update = timesteps_per_update(entry.cls, config)
    return {
        "updates_per_s": 1.0 / update_s,
        "samples_per_s": per_update / update_s,
        "batch_load_ms": 1000 * load_s,
        "samples_per_update": per_update,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="dataset directory (default: a synthetic one)")
    parser.add_argument("--episodes", type=int, default=40, help="synthetic dataset size")
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--updates", type=int, default=30, help="timed updates per algorithm")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--algos", default=",".join(ALGORITHMS))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    dataset, tmp = _dataset(args.data, args.episodes)
    try:
        names = args.algos.split(",")
        results = {name: measure(name, dataset, args.preset, args.updates, args.warmup, 0) for name in names}
    finally:
        if tmp is not None:
            tmp.cleanup()
    reference = results.get("fusion", next(iter(results.values())))["samples_per_s"]
    print(
        f"dataset: {dataset.num_episodes} episodes, {dataset.num_steps} steps; preset {args.preset}; "
        f"{args.threads} torch threads; {args.updates} timed updates each"
    )
    print(
        f"{'algorithm':<10} {'updates/s':>10} {'samples/s':>11} {'x fusion':>9} "
        f"{'samples/upd':>12} {'load ms':>8}"
    )
    for name, r in results.items():
        print(
            f"{name:<10} {r['updates_per_s']:>10.1f} {r['samples_per_s']:>11.0f} "
            f"{r['samples_per_s'] / reference:>9.2f} {r['samples_per_update']:>12d} "
            f"{r['batch_load_ms']:>8.1f}"
        )


if __name__ == "__main__":
    main()
