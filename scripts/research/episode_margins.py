"""How much room did the data's clean drivers keep? Per road and driver level, over the episodes
that paid (almost) no cost: the 5th percentile over each episode's steps of the front gap (the
nearest lidar return within 15 degrees of the heading) and of the nearest return in any
direction, in metres, and the share of those episodes whose driver may change lanes.

    python scripts/research/episode_margins.py DATA [--clean-below 0.05]

A FUSION model imitates exactly these episodes (``imitate_below_cost``); the question is
whether the ones it copies on a road kept the margins that denser traffic needs.
"""

from __future__ import annotations

import argparse

import numpy as np

from fusiondrive.data import OfflineDataset
from fusiondrive.spec import LIDAR_RANGE_M

LEVELS = ("cautious", "normal", "aggressive", "reckless")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument(
        "--clean-below", type=float, default=0.05, help="episode cost below which it counts as clean"
    )
    args = parser.parse_args()
    data = OfflineDataset(args.data)
    lidar = data.observations["lidar"] * LIDAR_RANGE_M
    starts, lengths = np.asarray(data.episode_starts), np.asarray(data.episode_lengths)
    front = data.episode_front_gaps_m()
    nearest = np.array(
        [np.percentile(lidar[s : s + n].min(1), 5) for s, n in zip(starts, lengths, strict=True)]
    )
    roads, levels = np.asarray(data.episode_roads), np.asarray(data.episode_levels)
    clean = np.asarray(data.episodes["costs"]) < args.clean_below
    lane_change = np.asarray(data.episodes["lane_change"], dtype=float)
    print(f"{args.data}: clean = cost < {args.clean_below}")
    print("  per level: clean episodes: front gap p5 (m) / nearest p5 (m) / share that may change lanes")
    for road in dict.fromkeys(roads):
        cells = []
        for level in LEVELS:
            rows = (roads == road) & (levels == level) & clean
            if rows.any():
                gaps = f"{front[rows].mean():.1f} / {nearest[rows].mean():.1f}"
                cells.append(f"{level} {rows.sum()}: {gaps} / {lane_change[rows].mean():.2f}")
        print(f"  {road:<13}" + " | ".join(cells))


if __name__ == "__main__":
    main()
