"""What did the data's drivers do when something was close ahead? Over the steps whose front gap
is under ``--gap`` metres at more than ``--speed`` km/h: how many there are, per driver level, in
the clean and the costly episodes, and the throttle the drivers applied there (mean, and the share
below -0.3: braking). The gap is read two ways where the dataset records the lane's leader
(``collect --leader``): the nearest lidar return within 15 degrees of the heading (any lane, bumper
to bumper), and the leader vector's gap (own lane, centre to centre, so about 2.5 m longer).

    python scripts/research/closing_in_actions.py DATA [--gap 8] [--speed 25] [--clean-below 0.05]

A policy that imitates the clean episodes learns its answer to "something is close ahead" from
exactly these steps.
"""

from __future__ import annotations

import argparse

import numpy as np

from fusiondrive.data import OfflineDataset
from fusiondrive.spec import (
    ACTION_COMPONENTS,
    STATE_SPEED_INDEX,
    front_gap_m,
    leader_gap_m,
    speed_kph_from_state,
)

THROTTLE = ACTION_COMPONENTS.index("throttle")
LEVELS = ("cautious", "normal", "aggressive", "reckless")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--gap", type=float, default=8.0, help="front gap under this (m)")
    parser.add_argument("--speed", type=float, default=25.0, help="ego speed above this (km/h)")
    parser.add_argument("--clean-below", type=float, default=0.05, help="episode cost under this: clean")
    args = parser.parse_args()
    data = OfflineDataset(args.data)
    gaps = {"lidar front return": front_gap_m(data.observations["lidar"])}
    if "leader" in data.modalities:
        gaps["lane leader"] = leader_gap_m(data.observations["leader"])
    speed = speed_kph_from_state(data.observations["state"][:, STATE_SPEED_INDEX])
    throttle = np.asarray(data.steps["actions"])[:, THROTTLE]
    cost = np.asarray(data.episode_costs)[data.step_episode]
    level = np.asarray(data.episode_levels)[data.step_episode]
    for signal, gap in gaps.items():
        print(f"== the gap ahead read from the {signal}")
        close = (gap < args.gap) & (speed > args.speed)
        for name, part in (("clean", cost < args.clean_below), ("costly", cost >= args.clean_below)):
            here = close & part
            if not here.any():
                print(f"{name}: {part.sum()} steps, none closing in")
                continue
            braking = np.mean(throttle[here] < -0.3)
            print(
                f"{name}: {part.sum()} steps, {here.sum()} closing in ({here.sum() / part.sum():.4f}); "
                f"throttle there: mean {throttle[here].mean():+.2f}, braking (< -0.3) {braking:.2f}"
            )
            for driver in LEVELS:
                mine = here & (level == driver)
                if mine.any():
                    print(
                        f"   {driver:<10} {mine.sum():5d} steps, throttle mean {throttle[mine].mean():+.2f}, "
                        f"braking {np.mean(throttle[mine] < -0.3):.2f}"
                    )


if __name__ == "__main__":
    main()
