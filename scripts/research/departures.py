"""How episodes that leave the road end: speed, steering and the road geometry the state shows
over the last seconds before the departure, for a run or an expert, on validation scenarios.

    python scripts/research/departures.py TARGET [--roads roundabout] [--episodes 30] \\
        [--setting policy-mismatch] [--act KEY=VALUE ...] [--data DATASET]

Per departing episode: its seed, length, and every 5th step of the last 2 s: speed (km/h), the
executed steering and throttle, the distances to the left/right road edge (m, from state 0/1),
the heading against the lane (state 2) and the next checkpoint's bend radius / direction (state
11/12, MetaDrive's normalized navigation fields). Then the mean speed at the departure against
the arrivals' mean speed on the same road. Validation scenario seeds only (from 2,000,000).
"""

from __future__ import annotations

import argparse

import numpy as np
from _drive import drive

from fusiondrive.spec import speed_kph_from_state

LAST_STEPS = 20  # 2 s at 10 decisions per second


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("target", help="a run directory or expert:<level>")
    parser.add_argument("--roads", default="roundabout")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--setting", default="policy-mismatch")
    parser.add_argument("--data", default=None, help="the dataset whose env an expert drives in")
    parser.add_argument("--act", action="append", default=[], help="KEY=VALUE acting override")
    args = parser.parse_args()
    import yaml

    acting = {k: yaml.safe_load(v) for k, v in (a.split("=", 1) for a in args.act)}
    departed_speeds, arrived_speeds = [], []
    for seed, road, steps, _ in drive(
        args.target,
        setting=args.setting,
        roads=tuple(args.roads.split(",")),
        episodes=args.episodes,
        data=args.data,
        acting=acting,
    ):
        speeds = [float(speed_kph_from_state(s.obs["state"][3])) for s in steps]
        last = steps[-1].info
        if last.get("arrival"):
            arrived_speeds.append(np.mean(speeds))
        if not last.get("out_of_road"):
            continue
        departed_speeds.append(speeds[-1])
        print(f"seed {seed} {road}: out of road after {len(steps)} steps")
        for i in range(max(0, len(steps) - LAST_STEPS), len(steps), 5):
            s = steps[i]
            state = s.obs["state"]
            print(
                f"  t-{len(steps) - i:2d}: {speeds[i]:5.1f} km/h steer {s.action[0]:+.2f}"
                f" throttle {s.action[1]:+.2f}"
                f" edges {state[0]:.3f}/{state[1]:.3f} heading {state[2]:.3f} bend r {state[11]:.3f}"
                f" dir {state[12]:.2f}"
            )
    departed = np.mean(departed_speeds) if departed_speeds else float("nan")
    arrived = np.mean(arrived_speeds) if arrived_speeds else float("nan")
    print(
        f"{len(departed_speeds)} departures, speed at departure {departed:.1f} km/h;"
        f" {len(arrived_speeds)} arrivals, their mean speed {arrived:.1f} km/h"
    )


if __name__ == "__main__":
    main()
