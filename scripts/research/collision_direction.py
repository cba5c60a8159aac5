"""Where did the collisions come from? For each episode that ends in a collision: the ego's speed
at the crash and a second before it, its last throttles, the gap ahead a second before, and the
direction of the nearest lidar return at the crash (front: the ego ran into something ahead;
rear: something ran into it; left or right: a merge, a lane change or a crossing vehicle).

    python scripts/research/collision_direction.py RUN --setting dynamics-mismatch --density-factor 2 \
        --roads curve,ramp,roundabout --episodes 30 [--start-seed 2000000] [--act KEY=VALUE ...] \
        [--episode-summary] [--last-steps 12]
    python scripts/research/collision_direction.py expert:cautious --data DATA ...

``--episode-summary`` adds a line per episode (outcome, length, top and mean speed, the share of
steps at full throttle); ``--last-steps N`` the last N steps before each collision (speed,
steering, throttle, the lane's leader).

Validation scenario seeds only (from 2,000,000): the question is asked to choose what to try next.
"""

from __future__ import annotations

import argparse
import collections
import statistics

import numpy as np
from _drive import drive

from fusiondrive.spec import (
    ACTION_COMPONENTS,
    LIDAR_BEAMS,
    LIDAR_RANGE_M,
    VALIDATION_SEED_START,
    front_gap_m,
    leader_closing_mps,
    leader_gap_m,
    leader_present,
)

THROTTLE = ACTION_COMPONENTS.index("throttle")
STEERING = ACTION_COMPONENTS.index("steering")
FULL_THROTTLE = 0.9
# Sectors of the nearest lidar return, in degrees clockwise from the heading.
SECTORS = (("front", -30, 30), ("right", 30, 150), ("rear", 150, 210), ("left", 210, 330))


def sector(beam: int) -> str:
    angle = beam * 360.0 / LIDAR_BEAMS
    for name, low, high in SECTORS:
        if low <= angle < high or low <= angle - 360 < high:
            return name
    return "front"


def episode_line(seed: int, road: str, steps: list, speeds: list[float], throttles: list[float]) -> str:
    last = steps[-1].info
    outcome = "collision" if last.get("collision") else "arrived" if last.get("success") else "other"
    full = statistics.mean(t > FULL_THROTTLE for t in throttles)
    return (
        f"  episode {road:<11} seed {seed} {outcome:<9} {len(steps):>4} steps, "
        f"top {max(speeds):5.1f} km/h, mean {statistics.mean(speeds):5.1f} km/h, "
        f"full throttle on {full:.0%} of steps"
    )


def step_line(step) -> str:
    leader = np.asarray(step.obs["leader"])
    if leader_present(leader):
        gap, closing = float(leader_gap_m(leader)), float(leader_closing_mps(leader))
        ahead = f"leader {gap:4.1f} m closing {closing:+.1f} m/s"
    else:
        ahead = "no leader in the lane"
    speed, steering, throttle = float(step.info["speed_kph"]), step.action[STEERING], step.action[THROTTLE]
    return f"    {speed:5.1f} km/h, steering {steering:+.2f}, throttle {throttle:+.2f}, {ahead}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("target", help="a run directory or expert:<level>")
    parser.add_argument("--data", help="the dataset (for an expert)")
    parser.add_argument("--setting", default="dynamics-mismatch")
    parser.add_argument("--density-factor", type=float)
    parser.add_argument("--roads", default="curve,ramp,roundabout")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--start-seed", type=int, default=VALIDATION_SEED_START)
    parser.add_argument("--act", action="append", default=[], help="acting setting KEY=VALUE")
    parser.add_argument("--episode-summary", action="store_true", help="a line per episode")
    parser.add_argument("--last-steps", type=int, default=0, help="print the last N steps of each collision")
    args = parser.parse_args()
    acting = {k: float(v) for k, v in (item.split("=", 1) for item in args.act)}
    crashes, counts = [], collections.Counter()
    episodes = drive(
        args.target,
        setting=args.setting,
        roads=tuple(args.roads.split(",")),
        episodes=args.episodes,
        density_factor=args.density_factor,
        start_seed=args.start_seed,
        data=args.data,
        acting=acting,
        extra_modalities=("leader",) if args.last_steps else (),
    )
    for seed, road, steps, _ in episodes:
        speeds = [float(step.info["speed_kph"]) for step in steps]
        throttles = [float(step.action[THROTTLE]) for step in steps]
        gaps = [float(front_gap_m(step.next_obs["lidar"])) for step in steps]
        counts[road] += 1
        if args.episode_summary:
            print(episode_line(seed, road, steps, speeds, throttles))
        if steps[-1].info.get("collision"):
            if args.last_steps:
                print(f"  last steps before the collision, {road} seed {seed}:")
                for step in steps[-args.last_steps :]:
                    print(step_line(step))
            lidar = np.asarray(steps[-1].next_obs["lidar"])
            beam = int(lidar.argmin())
            crashes.append(
                {
                    "seed": seed,
                    "road": road,
                    "step": len(speeds),
                    "speed": speeds[-1],
                    "speed_1s_before": speeds[-11] if len(speeds) > 10 else speeds[0],
                    "throttle_last5": statistics.mean(throttles[-5:]),
                    "lowest_throttle_1s": min(throttles[-10:]),
                    "front_gap_1s_before": gaps[-11] if len(gaps) > 10 else gaps[0],
                    "sector": sector(beam),
                    "distance_m": float(lidar[beam]) * LIDAR_RANGE_M,
                }
            )
    print(f"{args.target} | {args.setting} x{args.density_factor or ''} | seeds {args.start_seed}..")
    for c in crashes:
        print(
            f"  {c['road']:<11} seed {c['seed']} step {c['step']:>4}: {c['speed']:5.1f} km/h "
            f"(1 s before {c['speed_1s_before']:5.1f}), throttle {c['throttle_last5']:+.2f} "
            f"(lowest in 1 s {c['lowest_throttle_1s']:+.2f}), front gap 1 s before "
            f"{c['front_gap_1s_before']:4.1f} m, nearest {c['sector']:<5} {c['distance_m']:4.1f} m"
        )
    for road, n in sorted(counts.items()):
        here = [c for c in crashes if c["road"] == road]
        sectors = collections.Counter(c["sector"] for c in here)
        print(f"{road:<11} {len(here)}/{n} collisions: {dict(sectors)}")


if __name__ == "__main__":
    main()
