"""Does a trained FUSION run follow its cost token, or the driver its state and history show?

    python scripts/research/token_probe.py RUN [RUN ...]

For every step of the run's own held-out episodes (``run.json`` ``validation_episodes``, never
test scenarios), the window ending there is fed four ways and the policy's mode throttle at its
last step is compared with the data's throttle, by the episode's driver level:
1. as in the data (the episode's own tokens, the whole window);
2. the same window asked for a zero budget (C token 0 at every step);
3. only the current step (as at t = 0: no history to copy), the episode's own tokens;
4. only the current step, asked for a zero budget.
If the token carried the decision, (2) and (4) would fall to the careful drivers' throttle on
the fast drivers' states; if the state carries it, they stay at the fast drivers' throttle.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch
from _held_out import held_out


def throttles(model, batch) -> np.ndarray:
    return model.policy(model(batch), batch).mode()[:, -1, 1].numpy()


def probe(run: Path) -> None:
    windows = held_out(run)
    algo, dataset, sampler = windows.algo, windows.dataset, windows.sampler
    model = algo.model.eval()
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("data", "as is", "C=0", "1 step", "1 step, C=0")}
    with torch.no_grad():
        for batch in windows.batches():
            zero = dataclasses.replace(batch, ctg=torch.zeros_like(batch.ctg))
            alone = batch.mask.clone()
            alone[:, :-1] = False
            columns["data"].append(batch.actions[:, -1, 1].numpy())
            columns["as is"].append(throttles(model, batch))
            columns["C=0"].append(throttles(model, zero))
            columns["1 step"].append(throttles(model, dataclasses.replace(batch, mask=alone)))
            columns["1 step, C=0"].append(throttles(model, dataclasses.replace(zero, mask=alone)))
    values = {k: np.concatenate(v) for k, v in columns.items()}
    levels = dataset.episode_levels[dataset.step_episode[sampler.step_indices]]
    config = algo.config
    print(
        f"\n{run}: action_likelihood={config.action_likelihood}, "
        f"imitate_below_cost={config.imitate_below_cost}; {len(windows.episodes)} held-out episodes, "
        f"{len(levels)} steps; mean throttle (share above 0.9)"
    )
    print("| level | steps | " + " | ".join(values) + " |")
    print("|---|---|" + "---|" * len(values))
    for level in [*np.unique(levels), "all"]:
        rows = np.ones(len(levels), bool) if level == "all" else levels == level
        cells = [f"{v[rows].mean():.3f} ({np.mean(v[rows] > 0.9):.2f})" for v in values.values()]
        print(f"| {level} | {rows.sum()} | " + " | ".join(cells) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run in args.runs:
        probe(run)


if __name__ == "__main__":
    main()
