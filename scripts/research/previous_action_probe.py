"""Does a trained FUSION run copy its previous action? The mode throttle at the last step of
windows of its training data, fed with the previous throttle changed in the state (entry 6, the
last throttle applied) or in the previous action token, from full brake to full throttle.

    python scripts/research/previous_action_probe.py RUN [--episodes 20]

And, over those windows' data, how much of the throttle's and the steering's variance the
previous action explains (linear R^2) against the rest of the state. The windows come from the
run's own training episodes (a sensitivity, not a generalization, question): no scenario seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from fusiondrive.algos.fusion import THROTTLE
from fusiondrive.algos.runs import load_algorithm
from fusiondrive.algos.trainer import build_sampler, open_dataset

BATCH = 256
LAST_THROTTLE = 6  # state entry: (last throttle applied + 1) / 2 (docs/env.md)
PREVIOUS_ACTION = (4, 5, 6)  # steering held, last steering, last throttle


def with_state_entry(batch, index: int, value: float):
    state = batch.obs["state"].clone()
    state[:, -1, index] = value
    return dataclasses.replace(batch, obs={**batch.obs, "state": state})


def with_previous_token_throttle(batch, value: float):
    actions = batch.actions.clone()
    actions[:, -2, THROTTLE] = value
    return dataclasses.replace(batch, actions=actions)


def r_squared(x: np.ndarray, y: np.ndarray) -> float:
    design = np.c_[x, np.ones(len(x))]
    fit = design @ np.linalg.lstsq(design, y, rcond=None)[0]
    return float(1 - ((fit - y) ** 2).mean() / y.var())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--episodes", type=int, default=20, help="training episodes drawn (seed 0)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    algo = load_algorithm(args.run, "cpu")
    model = algo.model.eval()
    dataset = open_dataset(json.loads((args.run / "run.json").read_text())["dataset"]["path"])
    episodes = np.sort(np.random.default_rng(0).choice(dataset.num_episodes, args.episodes, replace=False))
    sampler = build_sampler(dataset, type(algo), algo.config, episodes)

    def throttle(batch) -> np.ndarray:
        return model.policy(model(batch), batch).mode()[:, -1, THROTTLE].numpy()

    columns: dict[str, list[np.ndarray]] = {}
    states, actions = [], []
    with torch.no_grad():
        for start in range(0, len(sampler), BATCH):
            items = np.arange(start, min(start + BATCH, len(sampler)))
            batch = sampler.batch_type.from_sampler(sampler.batch(items))
            has_previous = batch.mask[:, -2].numpy()
            only_last = torch.zeros_like(batch.mask)
            only_last[:, -1] = batch.mask[:, -1]
            alone = dataclasses.replace(batch, mask=only_last)
            values = {
                "as is": throttle(batch),
                "state +1": throttle(with_state_entry(batch, LAST_THROTTLE, 1.0)),
                "state -1": throttle(with_state_entry(batch, LAST_THROTTLE, 0.0)),
                "token +1": throttle(with_previous_token_throttle(batch, 1.0)),
                "token -1": throttle(with_previous_token_throttle(batch, -1.0)),
                "no history, state +1": throttle(with_state_entry(alone, LAST_THROTTLE, 1.0)),
                "no history, state -1": throttle(with_state_entry(alone, LAST_THROTTLE, 0.0)),
            }
            for key, value in values.items():
                columns.setdefault(key, []).append(value[has_previous])
            states.append(batch.obs["state"][:, -1].numpy()[has_previous])
            actions.append(batch.actions[:, -1].numpy()[has_previous])
    v = {k: np.concatenate(c) for k, c in columns.items()}
    state, action = np.concatenate(states), np.concatenate(actions)
    rest = np.delete(state, PREVIOUS_ACTION, axis=1)
    print(
        f"{args.run}: {len(state)} windows of {len(episodes)} training episodes; "
        f"mode throttle as is {v['as is'].mean():.3f}"
    )
    for label, up, down in (
        ("last throttle in the state", "state +1", "state -1"),
        ("previous action token", "token +1", "token -1"),
        ("last throttle in the state, no history", "no history, state +1", "no history, state -1"),
    ):
        print(
            f"  {label}: full throttle {v[up].mean():.3f}, full brake {v[down].mean():.3f}, "
            f"effect {(v[up] - v[down]).mean():+.3f}"
        )
    for name, column in (("steering", 0), ("throttle", THROTTLE)):
        from_previous = r_squared(state[:, list(PREVIOUS_ACTION)], action[:, column])
        from_rest = r_squared(rest, action[:, column])
        print(f"  data {name}: R^2 from the previous action {from_previous:.2f}, the rest {from_rest:.2f}")


if __name__ == "__main__":
    main()
