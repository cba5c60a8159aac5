"""Steps/s of SafeDriveEnv vs raw MetaDrive, same obs config and IDM ego, side by side in one run.

    .venv/bin/python benchmarks/env_throughput.py --steps 1500

Raw = MetaDriveEnv with the ego driven by MetaDrive's own IDMPolicy (agent_policy) and the same
map, traffic, episode flags and observation computation (lidar+state vector; lidar+state plus
the 84x84x5 top-down view). Ours = SafeDriveEnv with IDMDriver computing the same IDM action
outside and our reward/cost/info. Both use MetaDrive's "trigger" traffic so the simulated
scene is the same; our default "continuous" traffic is also timed (it has more moving cars, so
it measures the scene, not the wrapper). Rounds alternate raw/ours to even out machine load.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from fusiondrive.envs import EnvConfig, IDMDriver, SafeDriveEnv, ensure_offline_assets
from fusiondrive.envs.drivers import DriverSpec
from fusiondrive.envs.safe_drive import (
    BEV_FRAME_SKIP,
    BEV_RANGE_M,
    BEV_SHAPE,
    BEV_TRAFFIC_FRAMES,
    metadrive_config,
)

ROAD = "intersection"
METADRIVE_DEFAULT_IDM = DriverSpec(
    level="normal",
    target_speed_kph=30.0,
    acc_factor=1.0,
    deacc_factor=-5.0,
    distance_wanted=10.0,
    time_wanted=1.5,
    lane_change=True,
    action_noise=0.0,
)


def _raw_env(config: EnvConfig):
    from metadrive.envs.metadrive_env import MetaDriveEnv
    from metadrive.obs.observation_base import BaseObservation
    from metadrive.obs.state_obs import LidarStateObservation
    from metadrive.obs.top_down_obs_multi_channel import TopDownMultiChannel
    from metadrive.policy.idm_policy import IDMPolicy

    with_bev = "bev" in config.modalities

    class RawLidarStateBev(BaseObservation):
        def __init__(self, md_config):
            super().__init__(md_config)
            self.vector = LidarStateObservation(md_config)
            self.bev = TopDownMultiChannel(
                md_config["vehicle_config"],
                onscreen=False,
                clip_rgb=True,
                frame_stack=BEV_TRAFFIC_FRAMES,
                frame_skip=BEV_FRAME_SKIP,
                resolution=BEV_SHAPE[:2],
                max_distance=BEV_RANGE_M,
            )

        @property
        def observation_space(self):
            return self.vector.observation_space

        def reset(self, env, vehicle=None):
            self.vector.reset(env, vehicle)
            self.bev.reset(env, vehicle)

        def observe(self, vehicle):
            return self.vector.observe(vehicle), self.bev.observe(vehicle)

    md = metadrive_config(config)
    for key in ("fusion_modalities", "fusion_traffic_style", "fusion_traffic_mode", "enable_idm_lane_change"):
        md.pop(key)
    md.update(num_scenarios=1000, agent_policy=IDMPolicy, map="X")
    if with_bev:
        md["agent_observation"] = RawLidarStateBev
    return MetaDriveEnv(md)


def _time_raw(config: EnvConfig, steps: int, seeds) -> float:
    env = _raw_env(config)
    try:
        env.reset(seed=0)  # engine start-up is not stepping
        done, seed_iter, start = 0, iter(seeds), time.perf_counter()
        while done < steps:
            env.reset(seed=next(seed_iter))
            while done < steps:
                _, _, terminated, truncated, _ = env.step([0.0, 0.0])
                done += 1
                if terminated or truncated:
                    break
        return done / (time.perf_counter() - start)
    finally:
        env.close()


def _time_ours(config: EnvConfig, steps: int, seeds) -> float:
    env = SafeDriveEnv(config)
    driver = IDMDriver(METADRIVE_DEFAULT_IDM, seed=0)
    try:
        env.reset(seed=0, options={"road": ROAD})
        done, seed_iter, start = 0, iter(seeds), time.perf_counter()
        while done < steps:
            env.reset(seed=next(seed_iter), options={"road": ROAD})
            driver.reset(env)
            while done < steps:
                _, _, terminated, truncated, _ = env.step(driver.act(env))
                done += 1
                if terminated or truncated:
                    break
        return done / (time.perf_counter() - start)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500, help="steps per timed phase")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    ensure_offline_assets()
    seeds = range(1, 10_000)
    cases = {
        "lidar+state": ("state", "lidar"),
        "lidar+state+bev": ("state", "lidar", "bev"),
    }
    print(f"road {ROAD}, density 0.15, {args.steps} steps per phase, {args.rounds} rounds (median)")
    for name, modalities in cases.items():
        trigger = EnvConfig(modalities=modalities, traffic_mode="trigger")
        raw, ours, ours_continuous = [], [], []
        for _ in range(args.rounds):
            raw.append(_time_raw(trigger, args.steps, seeds))
            ours.append(_time_ours(trigger, args.steps, seeds))
            ours_continuous.append(_time_ours(EnvConfig(modalities=modalities), args.steps, seeds))
        raw_sps, ours_sps = float(np.median(raw)), float(np.median(ours))
        print(
            f"{name:<16} raw {raw_sps:7.1f} steps/s | ours {ours_sps:7.1f} steps/s"
            f" | ratio {ours_sps / raw_sps:5.2f}x"
            f" | ours with continuous traffic {float(np.median(ours_continuous)):7.1f} steps/s"
        )


if __name__ == "__main__":
    main()
