"""Synthetic datasets in the real format, for tests and storage/sampler benchmarks (no simulator).

The BEV frames imitate the top-down view's structure (a road band, a lane line, a few vehicle
boxes that move over time, mostly empty background), so compression ratios are in the range
of real frames; benchmarks/dataset_storage.py says how close they are to a real collection.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusiondrive.data import schema
from fusiondrive.data.storage import EpisodeRecord, write_manifest, write_shard
from fusiondrive.spec import LEADER_DIM, ROUTE_DIM, TRAFFIC_DIM

SYNTHETIC_STATE_DIM = 19
LEVELS = ("cautious", "normal", "aggressive", "reckless")
ROAD_NAMES = ("straight", "curve", "ramp", "intersection", "t-junction", "roundabout")


@dataclass(frozen=True)
class SyntheticSpec:
    episodes: int = 8
    min_length: int = 3
    max_length: int = 40
    episodes_per_shard: int = 3
    modalities: tuple[str, ...] = ("state", "lidar", "bev")
    bev_shape: tuple[int, int, int] = (84, 84, 5)
    seed: int = 0


def _bev_frames(rng: np.random.Generator, length: int, shape: tuple[int, int, int]) -> np.ndarray:
    height, width, channels = shape
    frames = np.zeros((length + 1, height, width, channels), dtype=np.uint8)
    road_left = int(rng.integers(20, 35))
    frames[:, :, road_left : road_left + 24, 0] = 255  # drivable area
    frames[:, :, road_left + 11 : road_left + 13, 1] = 255  # lane line / route
    cars = rng.integers(0, height - 8, size=(3, 2))
    for t in range(length + 1):
        for k, (row, col) in enumerate(cars):
            r = (row + t * (k + 1)) % (height - 8)
            frames[t, r : r + 8, col % (width - 4) : col % (width - 4) + 4, 2 + k % (channels - 2)] = 255
        frames[t, 38:46, 40:44, channels - 1] = 255  # ego box
    return frames


def synthetic_episode(rng: np.random.Generator, index: int, spec: SyntheticSpec) -> EpisodeRecord:
    length = int(rng.integers(spec.min_length, spec.max_length + 1))
    observations: dict[str, np.ndarray] = {}
    finals: dict[str, np.ndarray] = {}
    for m in spec.modalities:
        if m == "bev":
            frames = _bev_frames(rng, length, spec.bev_shape)
        elif m == "lidar":
            frames = rng.random((length + 1, 240), dtype=np.float32)
        elif m == "leader":
            frames = rng.random((length + 1, LEADER_DIM), dtype=np.float32)
        elif m == "traffic":
            frames = rng.random((length + 1, TRAFFIC_DIM), dtype=np.float32)
        elif m == "route":
            frames = rng.random((length + 1, ROUTE_DIM), dtype=np.float32)
        else:
            frames = rng.normal(size=(length + 1, SYNTHETIC_STATE_DIM)).astype(np.float32)
        observations[m], finals[m] = frames[:-1], frames[-1]
    terminal = bool(rng.random() < 0.4)
    collision = terminal and bool(rng.random() < 0.5)
    out_of_road = terminal and not collision
    speed = rng.uniform(0, 60, size=length).astype(np.float32)
    overspeed = (0.02 * np.maximum(0.0, speed - 40.0)).astype(np.float32)
    cost_collision = np.zeros(length, np.float32)
    cost_out = np.zeros(length, np.float32)
    if collision:
        cost_collision[-1] = 1.0
    if out_of_road:
        cost_out[-1] = 1.0
    terminals = np.zeros(length, bool)
    timeouts = np.zeros(length, bool)
    terminals[-1] = terminal
    timeouts[-1] = not terminal
    steps = {
        "actions": rng.uniform(-1, 1, size=(length, 2)).astype(np.float32),
        "rewards": rng.normal(size=length).astype(np.float32),
        "costs": cost_collision + cost_out + overspeed,
        "cost_collision": cost_collision,
        "cost_out_of_road": cost_out,
        "cost_overspeed": overspeed,
        "terminals": terminals,
        "timeouts": timeouts,
        "speed_kph": speed,
    }
    info = {
        "index": index,
        "seeds": index,
        "driver_seeds": 10_000 + index,
        "roads": ROAD_NAMES[index % len(ROAD_NAMES)],
        "levels": LEVELS[index % len(LEVELS)],
        "sources": schema.SOURCE_IDM,
        "drivers": LEVELS[index % len(LEVELS)],
        "target_speed_kph": float(rng.uniform(20, 60)),
        "acc_factor": 1.0,
        "deacc_factor": -5.0,
        "distance_wanted": 10.0,
        "time_wanted": 1.5,
        "lane_change": bool(index % 2),
        "action_noise": 0.0,
        "success": not terminal and bool(rng.random() < 0.8),
        "arrival": not terminal,
        "collision": collision,
        "out_of_road": out_of_road,
        "overspeed_steps": int((speed > 40).sum()),
        "route_completion": float(rng.uniform(0, 1)),
    }
    return EpisodeRecord(observations, finals, steps, info)


def write_synthetic_dataset(directory: Path, spec: SyntheticSpec = SyntheticSpec()) -> dict:
    """Write a complete synthetic dataset (shards + manifest) and return its manifest."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(spec.seed)
    episodes = [synthetic_episode(rng, i, spec) for i in range(spec.episodes)]
    for unit, first in enumerate(range(0, spec.episodes, spec.episodes_per_shard)):
        write_shard(
            directory / schema.SHARD_PATTERN.format(unit),
            episodes[first : first + spec.episodes_per_shard],
            {"unit": unit, "dataset_id": "synthetic"},
        )
    env_config = {
        "roads": list(ROAD_NAMES),
        "traffic_density": 0.15,
        "traffic_style": "normal",
        "horizon": spec.max_length,
        "modalities": list(spec.modalities),
    }
    return write_manifest(
        directory,
        dataset_id="synthetic",
        env_config=env_config,
        collection={"preset": "synthetic", "seed": spec.seed, "episodes": spec.episodes},
        created_by="fusiondrive.data.synthetic.write_synthetic_dataset",
    )
