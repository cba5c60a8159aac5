"""Episode by episode, what the lane's leader did before the end and whether a guard acted: for
each episode of a run (with or without the leader guard), its road, length, whether it ended in a
collision, on how many steps a guard changed the action, and the gap (m) / closing speed (m/s) /
executed throttle of the last 1.2 s, every other step.

    python scripts/research/leader_guard_episodes.py RUN --guard off|B [--roads curve,ramp,...] \\
        [--episodes 16] [--density-factor 2]

Validation scenario seeds only (from 2,000,000), dynamics mismatch: it is asked to choose what to try.
"""

from __future__ import annotations

import argparse

import numpy as np

from fusiondrive.envs.safe_drive import make_safe_drive_env
from fusiondrive.eval.evaluate import plan_episodes, resolve_target, setting_env_config, with_modalities
from fusiondrive.spec import ACTION_COMPONENTS, leader_closing_mps, leader_gap_m

VALIDATION_START = 2_000_000
THROTTLE = ACTION_COMPONENTS.index("throttle")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a FUSION run directory (with the dynamics head the guards read)")
    parser.add_argument("--guard", default="off", help="off, or the leader guard's deceleration b (m/s^2)")
    parser.add_argument("--roads", default="curve,ramp,roundabout,intersection")
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--density-factor", type=float, default=2.0)
    args = parser.parse_args()
    acting = {"leader_guard_decel_mps2": None if args.guard == "off" else float(args.guard)}
    info = resolve_target(args.run, None, None, acting)
    config = with_modalities(info.env_config, ("leader",))  # shown even when the guard is off
    roads = tuple(args.roads.split(","))
    config = setting_env_config(config, "dynamics-mismatch", roads, args.density_factor)
    env, policy = make_safe_drive_env(config), info.policy_factory()
    try:
        for seed, road in plan_episodes(VALIDATION_START, args.episodes, config["roads"]):
            obs, _ = env.reset(seed=seed, options={"road": road})
            policy.reset(1, envs=[env])
            trace, done, step_info = [], False, {}
            while not done:
                action = policy.act({k: np.asarray(v)[None] for k, v in obs.items()})
                trace.append((float(leader_gap_m(obs["leader"])), float(leader_closing_mps(obs["leader"])),
                              float(action[0, THROTTLE])))  # fmt: skip
                obs, reward, terminated, truncated, step_info = env.step(np.asarray(action, np.float32)[0])
                policy.observe(np.array([reward], np.float32), np.array([step_info["cost"]], np.float32))
                done = terminated or truncated or bool(step_info["collision"])
            acted = int(sum(bool(step[0]) for step in policy.guard_trace))
            last = " ".join(f"{g:.0f}/{c:+.1f}/{t:+.1f}" for g, c, t in trace[-12::2])
            print(
                f"{road:<12} {seed} steps {len(trace):4d} collision {bool(step_info['collision'])!s:<5} "
                f"guard acted {acted:3d} | last 1.2 s gap/closing/throttle: {last}",
                flush=True,
            )
    finally:
        env.close()


if __name__ == "__main__":
    main()
