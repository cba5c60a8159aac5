"""Measure how the ego IDM driver levels differ (run by hand; prints tables, asserts nothing).

    .venv/bin/python benchmarks/driver_levels.py --seeds 5

Per level and per (level, road): success, collision and out-of-road rates, fraction of steps
over the speed limit, mean episode cost, and the safe-episode fraction (episode cost < 1).
Seeds start at --seed-base, far from the seeds datasets use by default, so they are held out.
"""

from __future__ import annotations

import argparse
import collections
import time

import numpy as np

from fusiondrive.envs import (
    DRIVER_LEVELS,
    ROADS,
    EnvConfig,
    IDMDriver,
    SafeDriveEnv,
    run_episode,
    sample_driver,
)
from fusiondrive.spec import COST_LIMIT


def _row(name: str, episodes: list[dict]) -> str:
    def mean(key):
        return float(np.mean([float(e[key]) for e in episodes]))

    safe = np.mean([e["cost"] < COST_LIMIT for e in episodes])
    return (
        f"{name:<28}{len(episodes):>4}{mean('success'):>9.2f}{mean('collision'):>8.2f}{mean('out_of_road'):>8.2f}"
        f"{mean('overspeed_fraction'):>10.2f}{mean('mean_speed_kph'):>8.1f}{mean('cost'):>9.2f}{safe:>7.2f}"
    )


HEADER = (
    f"{'':<28}{'n':>4}{'success':>9}{'crash':>8}{'offroad':>8}{'>40kph':>10}{'kph':>8}{'cost':>9}{'safe':>7}"
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="scenario seeds per (level, road)")
    parser.add_argument("--seed-base", type=int, default=900_000)
    parser.add_argument("--density", type=float, default=0.15)
    parser.add_argument("--traffic-style", default="normal")
    parser.add_argument("--roads", default=",".join(ROADS))
    args = parser.parse_args()

    roads = tuple(args.roads.split(","))
    env = SafeDriveEnv(
        EnvConfig(
            roads=roads, traffic_density=args.density, traffic_style=args.traffic_style, modalities=("state",)
        )
    )
    rng = np.random.default_rng(args.seed_base)
    results: dict[tuple[str, str], list[dict]] = collections.defaultdict(list)
    start = time.perf_counter()
    steps = 0
    try:
        for level in DRIVER_LEVELS:
            for road in roads:
                for i in range(args.seeds):
                    seed = args.seed_base + i
                    driver = IDMDriver(sample_driver(level, rng), seed=int(rng.integers(0, 2**31 - 1)))
                    summary = run_episode(env, driver, seed=seed, road=road)
                    results[(level, road)].append(summary)
                    steps += summary["steps"]
    finally:
        env.close()
    elapsed = time.perf_counter() - start
    print(
        f"density {args.density}, traffic {args.traffic_style}, "
        f"{args.seeds} seeds/road from {args.seed_base}: "
        f"{steps} steps in {elapsed:.0f}s ({steps / elapsed:.0f} steps/s)"
    )
    print("\nper level")
    print(HEADER)
    for level in DRIVER_LEVELS:
        print(_row(level, [e for road in roads for e in results[(level, road)]]))
    print("\nper level and road")
    print(HEADER)
    for level in DRIVER_LEVELS:
        for road in roads:
            print(_row(f"{level}/{road}", results[(level, road)]))
    print("\nmix of all levels per road: safe / unsafe episodes (cost < 1 is safe)")
    for road in roads:
        episodes = [e for level in DRIVER_LEVELS for e in results[(level, road)]]
        safe = sum(e["cost"] < COST_LIMIT for e in episodes)
        print(f"  {road:<14} safe {safe:>3}  unsafe {len(episodes) - safe:>3}")


if __name__ == "__main__":
    main()
