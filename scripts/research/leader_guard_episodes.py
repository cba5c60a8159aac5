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

from _drive import drive

from fusiondrive.spec import ACTION_COMPONENTS, leader_closing_mps, leader_gap_m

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
    episodes = drive(
        args.run,
        setting="dynamics-mismatch",
        roads=tuple(args.roads.split(",")),
        episodes=args.episodes,
        density_factor=args.density_factor,
        acting=acting,
        extra_modalities=("leader",),  # shown even when the guard is off
    )
    for seed, road, steps, policy in episodes:
        acted = int(sum(bool(step[0]) for step in policy.guard_trace))
        last = " ".join(
            f"{leader_gap_m(s.obs['leader']):.0f}/{leader_closing_mps(s.obs['leader']):+.1f}/{s.action[THROTTLE]:+.1f}"
            for s in steps[-12::2]
        )
        print(
            f"{road:<12} {seed} steps {len(steps):4d} collision {bool(steps[-1].info['collision'])!s:<5} "
            f"guard acted {acted:3d} | last 1.2 s gap/closing/throttle: {last}",
            flush=True,
        )


if __name__ == "__main__":
    main()
