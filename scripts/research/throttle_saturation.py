"""How often each driver level of a dataset drives at full throttle, and what its episodes cost
and return (the facts behind docs/research/speeding-cause.md).

    python scripts/research/throttle_saturation.py DATASET

Per driver level (and over the safe episodes, cost < 1): steps, the share of steps at the
throttle clip (+1) and at full brake (-1), the median throttle, and the mean episodic cost,
return and success of its episodes.
"""

from __future__ import annotations

import argparse

import numpy as np

from fusiondrive.data import OfflineDataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset")
    args = parser.parse_args()
    ds = OfflineDataset(args.dataset)
    throttle = ds.steps["actions"][:, 1]
    safe_episodes = ds.episode_costs < 1.0
    print(f"{args.dataset}: {ds.num_episodes} episodes, {ds.num_steps} steps")
    print("| level | steps | throttle +1 | throttle -1 | median throttle | episode cost | return | success |")
    print("|---|---|---|---|---|---|---|---|")
    rows = [(str(level), ds.episode_levels == level) for level in np.unique(ds.episode_levels)]
    rows += [("all", np.ones(ds.num_episodes, bool)), ("safe (cost < 1)", safe_episodes)]
    for name, episodes in rows:
        steps = episodes[ds.step_episode]
        print(
            f"| {name} | {steps.sum()} | {np.mean(throttle[steps] >= 1.0):.3f} | "
            f"{np.mean(throttle[steps] <= -1.0):.3f} | {np.median(throttle[steps]):.3f} | "
            f"{ds.episode_costs[episodes].mean():.2f} | {ds.episode_returns[episodes].mean():.1f} | "
            f"{ds.episodes['success'][episodes].mean():.2f} |"
        )


if __name__ == "__main__":
    main()
