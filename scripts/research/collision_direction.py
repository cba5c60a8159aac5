"""Where did the collisions come from? For each episode that ends in a collision: the ego's speed
at the crash and a second before it, its last throttles, the gap ahead a second before, and the
direction of the nearest lidar return at the crash (front: the ego ran into something ahead;
rear: something ran into it; left or right: a merge, a lane change or a crossing vehicle).

    python scripts/research/collision_direction.py RUN --setting dynamics-mismatch --density-factor 2 \
        --roads curve,ramp,roundabout --episodes 30 [--start-seed 2000000] [--act KEY=VALUE ...]
    python scripts/research/collision_direction.py expert:cautious --data DATA ...

Validation scenario seeds only (from 2,000,000): the question is asked to choose what to try next.
"""

from __future__ import annotations

import argparse
import collections
import statistics

import numpy as np

from fusiondrive.envs.safe_drive import make_safe_drive_env
from fusiondrive.eval.evaluate import plan_episodes, resolve_target, setting_env_config
from fusiondrive.spec import ACTION_COMPONENTS, LIDAR_BEAMS, LIDAR_RANGE_M, front_gap_m

VALIDATION_START = 2_000_000
THROTTLE = ACTION_COMPONENTS.index("throttle")
# Sectors of the nearest lidar return, in degrees clockwise from the heading.
SECTORS = (("front", -30, 30), ("right", 30, 150), ("rear", 150, 210), ("left", 210, 330))


def sector(beam: int) -> str:
    angle = beam * 360.0 / LIDAR_BEAMS
    for name, low, high in SECTORS:
        if low <= angle < high or low <= angle - 360 < high:
            return name
    return "front"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("target", help="a run directory or expert:<level>")
    parser.add_argument("--data", help="the dataset (for an expert)")
    parser.add_argument("--setting", default="dynamics-mismatch")
    parser.add_argument("--density-factor", type=float)
    parser.add_argument("--roads", default="curve,ramp,roundabout")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--start-seed", type=int, default=VALIDATION_START)
    parser.add_argument("--act", action="append", default=[], help="acting setting KEY=VALUE")
    args = parser.parse_args()
    if args.start_seed < VALIDATION_START:
        raise SystemExit(f"--start-seed must be a validation seed (>= {VALIDATION_START})")
    acting = {k: float(v) for k, v in (item.split("=", 1) for item in args.act)}
    info = resolve_target(args.target, args.data, None, acting or None)
    roads = tuple(args.roads.split(","))
    config = setting_env_config(info.env_config, args.setting, roads, args.density_factor)
    env, policy = make_safe_drive_env(config), info.policy_factory()
    crashes, counts = [], collections.Counter()
    for seed, road in plan_episodes(args.start_seed, args.episodes, config["roads"]):
        obs, _ = env.reset(seed=seed, options={"road": road})
        policy.reset(1, envs=[env])
        speeds, throttles, gaps, done, info_step = [], [], [], False, {}
        while not done:
            action = policy.act({k: np.asarray(v)[None] for k, v in obs.items()})
            obs, reward, terminated, truncated, info_step = env.step(np.asarray(action, np.float32)[0])
            policy.observe(np.array([reward], np.float32), np.array([info_step["cost"]], np.float32))
            speeds.append(float(info_step["speed_kph"]))
            throttles.append(float(action[0, THROTTLE]))
            gaps.append(float(front_gap_m(obs["lidar"])))
            done = terminated or truncated or bool(info_step["collision"])
        counts[road] += 1
        if info_step.get("collision"):
            lidar = np.asarray(obs["lidar"])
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
    env.close()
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
