"""Memory of the sampler on a large dataset (synthetic, real format). Run by hand:

    .venv/bin/python benchmarks/sampler_memory.py [--steps 100000] [--dir /tmp/large]

Writes (once) a synthetic dataset of about --steps steps with state, lidar and BEV, then prints
the process's resident memory before opening it, after OfflineDataset() (vector data in RAM,
BEV on disk), and after drawing batches of H=20 windows through a 2-worker DataLoader, with the
per-100k-steps figures so the paper-size dataset (>= 400k steps) can be extrapolated.
"""

from __future__ import annotations

import argparse
import resource
from pathlib import Path


def rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--dir", type=Path, default=Path("/tmp/fusiondrive-large-synthetic"))
    parser.add_argument("--batches", type=int, default=50)
    args = parser.parse_args()
    import torch

    from fusiondrive.data.sampler import OfflineDataset, SequenceSampler
    from fusiondrive.data.synthetic import SyntheticSpec, write_synthetic_dataset

    episodes = max(1, args.steps // 500)
    if not (args.dir / "manifest.json").exists():
        print(f"writing {episodes} synthetic episodes (~{args.steps} steps) to {args.dir} ...")
        write_synthetic_dataset(
            args.dir, SyntheticSpec(episodes=episodes, min_length=300, max_length=700, episodes_per_shard=8)
        )
    before = rss_mb()
    dataset = OfflineDataset(args.dir)
    loaded = rss_mb()
    sampler = SequenceSampler(dataset, 20)
    loader = torch.utils.data.DataLoader(sampler, batch_size=64, shuffle=True, num_workers=2)
    for index, _ in enumerate(loader):
        if index + 1 >= args.batches:
            break
    after = rss_mb()
    per_100k = (loaded - before) / dataset.num_steps * 100_000
    print(f"dataset: {dataset.num_steps} steps, {dataset.num_episodes} episodes")
    print(
        f"RSS before open {before:.0f} MB, after OfflineDataset {loaded:.0f} MB, after {args.batches} "
        f"batches of 64x20 {after:.0f} MB (main process; each loader worker holds a copy-on-write view)"
    )
    print(f"in-RAM data: {per_100k:.0f} MB per 100k steps -> ~{per_100k * 4.5 / 1024:.2f} GB at 450k steps")


if __name__ == "__main__":
    main()
