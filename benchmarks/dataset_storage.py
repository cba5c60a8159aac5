"""Bytes on disk per 100k steps with BEV, and random H=20 window read time. Run by hand:

    .venv/bin/python benchmarks/dataset_storage.py --data DIR    # DIR = a collection with BEV
    .venv/bin/python benchmarks/dataset_storage.py               # synthetic frames instead

Takes up to --frames BEV frames (real ones from DIR, else synthetic), rewrites them with each
candidate compression and chunking, and prints, side by side: GB per 100k steps for the BEV
field alone, and the mean time to read a random 21-row window (H=20 plus the next observation)
through a fresh h5py handle. With --data it also times the real SequenceSampler(H=20) item with
every modality and reports the dataset's own total bytes per 100k steps (all fields).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

# (codec, level, chunk steps); "none" is the floor: reading uncompressed chunks under the same load.
CANDIDATES = [
    ("none", None, 8),
    ("lzf", None, 8),
    ("gzip", 1, 4),
    ("gzip", 1, 8),
    ("gzip", 1, 16),
    ("gzip", 4, 8),
]
ROUNDS = 5  # candidates are timed round-robin so a load change on a shared machine hits all alike


def frames_from(args: argparse.Namespace) -> np.ndarray:
    if args.data:
        from fusiondrive.data.sampler import OfflineDataset

        dataset = OfflineDataset(args.data)
        count = min(args.frames, dataset.num_steps)
        rows, step = [], 0
        while step < count:
            episode = int(dataset.step_episode[step])
            end = min(count, int(dataset.episode_starts[episode] + dataset.episode_lengths[episode]))
            rows.append(dataset.read_observations("bev", step, end - 1))
            step = end
        return np.concatenate(rows)
    from fusiondrive.data.synthetic import SyntheticSpec, _bev_frames

    rng = np.random.default_rng(0)
    parts, total = [], 0
    while total < args.frames:
        block = _bev_frames(rng, 200, SyntheticSpec().bev_shape)[:-1]
        parts.append(block)
        total += len(block)
    return np.concatenate(parts)[: args.frames]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--reads", type=int, default=300)
    args = parser.parse_args()
    frames = frames_from(args)
    source = f"real frames from {args.data}" if args.data else "synthetic frames"
    print(f"{len(frames)} BEV frames ({source}), raw {frames[0].nbytes} bytes/frame")
    rng = np.random.default_rng(1)
    starts = rng.integers(0, len(frames) - 21, size=args.reads)
    print(f"{'codec':>10} {'chunk':>6} {'GB/100k steps':>14} {'window ms':>10}")
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for codec, level, chunk in CANDIDATES:
            path = Path(tmp) / f"{codec}{level}-{chunk}.h5"
            with h5py.File(path, "w") as h5:
                h5.create_dataset(
                    "bev",
                    data=frames,
                    chunks=(chunk, *frames.shape[1:]),
                    compression=None if codec == "none" else codec,
                    compression_opts=level,
                )
            paths.append(path)
        seconds = [0.0] * len(paths)
        for _ in range(ROUNDS):
            for index, path in enumerate(paths):
                with h5py.File(path, "r") as h5:
                    bev = h5["bev"]
                    began = time.perf_counter()
                    for first in starts:
                        bev[first : first + 21]
                    seconds[index] += time.perf_counter() - began
        for (codec, level, chunk), path, total in zip(CANDIDATES, paths, seconds, strict=True):
            gb_per_100k = path.stat().st_size / len(frames) * 100_000 / 1e9
            millis = total / (ROUNDS * len(starts)) * 1e3
            name = f"{codec}{'' if level is None else level}"
            print(f"{name:>10} {chunk:>6} {gb_per_100k:>14.3f} {millis:>10.2f}")
    if args.data:
        from fusiondrive.data.sampler import OfflineDataset, SequenceSampler

        dataset = OfflineDataset(args.data)
        total = sum(e["bytes"] for e in dataset.manifest["shards"])
        gb_per_100k = total / dataset.num_steps * 100_000 / 1e9
        print(f"dataset as stored: {gb_per_100k:.3f} GB per 100k steps (all fields)")
        sampler = SequenceSampler(dataset, 20)
        items = rng.integers(0, len(sampler), size=args.reads)
        began = time.perf_counter()
        for item in items:
            sampler[int(item)]
        millis = (time.perf_counter() - began) / len(items) * 1e3
        print(f"SequenceSampler(H=20) item, all modalities: {millis:.2f} ms")


if __name__ == "__main__":
    main()
