"""Collector throughput vs raw simulator stepping, and 1 vs 2 worker scaling. Run by hand:

    .venv/bin/python benchmarks/collect_throughput.py [--episodes 12] [--horizon 300] [--no-bev]

Part 1 (per worker, one process, same episodes): "raw" = SafeDriveEnv + IDMDriver stepping with
the same observation config and nothing recorded; "collector" = the collector's own episode loop
(drive_episode: keeps every step) plus writing the shard. Both run the same episode plans, so
the ratio is the collector's per-worker overhead. Part 2: the full `collect()` (process start,
simulator start, shards, manifest) with 1 and with 2 workers, wall-clock steps/s.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("SDL_AUDIODRIVER", "dummy")


def main() -> None:
    from fusiondrive.data.collect import build_spec, collect, drive_episode, plan_episode
    from fusiondrive.data.storage import write_shard
    from fusiondrive.envs import DriverSpec, IDMDriver, make_safe_drive_env
    from fusiondrive.executor import ExecutorConfig

    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--horizon", type=int, default=300)
    parser.add_argument("--no-bev", action="store_true")
    args = parser.parse_args()
    spec = build_spec("quick", episodes=args.episodes, bev=not args.no_bev)
    spec = dataclasses.replace(spec, env_config={**spec.env_config, "horizon": args.horizon})
    plans = [plan_episode(spec, i) for i in range(args.episodes)]
    env = make_safe_drive_env(spec.env_config)
    env.reset(seed=10**6, options={"road": "straight"})  # warm-up outside the timings

    # Interleave raw and collector runs per episode so machine load affects both alike.
    raw_steps = raw_time = col_steps = col_time = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for plan in plans:
            start = time.perf_counter()
            driver = IDMDriver(DriverSpec.from_dict(plan.driver), plan.driver_seed)
            env.reset(seed=plan.scenario_seed, options={"road": plan.road})
            driver.reset(env)
            while True:
                _, _, terminated, truncated, _ = env.step(driver.act(env))
                raw_steps += 1
                if terminated or truncated:
                    break
            raw_time += time.perf_counter() - start
            start = time.perf_counter()
            record = drive_episode(env, plan)
            write_shard(Path(tmp) / f"unit-{plan.index:05d}.h5", [record], {"unit": plan.index})
            col_time += time.perf_counter() - start
            col_steps += record.length
    env.close()
    raw_rate, col_rate = raw_steps / raw_time, col_steps / col_time
    modalities = "+".join(spec.env_config["modalities"])
    print(f"observations: {modalities}; {args.episodes} episodes, horizon {args.horizon}")
    print(f"raw stepping      {raw_rate:8.1f} steps/s  ({int(raw_steps)} steps)")
    print(f"collector (1 proc){col_rate:8.1f} steps/s  ({int(col_steps)} steps)")
    print(f"ratio collector/raw per worker: {col_rate / raw_rate:.3f}  (target >= 0.9)")

    # One episode per unit so 2 workers can balance the load (2 big units would leave one idle).
    spec = dataclasses.replace(spec, episodes_per_unit=1)
    rates = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            result = collect(spec, Path(tmp) / "d", executor=ExecutorConfig(workers=workers), progress=False)
            rates[workers] = result.manifest["num_steps"] / result.seconds
            print(
                f"collect() with {workers} worker(s): {rates[workers]:8.1f} steps/s wall-clock "
                f"({result.manifest['num_steps']} steps in {result.seconds:.1f} s, incl. start-up)"
            )
    print(f"scaling 2 vs 1 workers: {rates[2] / rates[1]:.2f}x  (ideal 2.0 on 2 free cores)")


if __name__ == "__main__":
    main()
