"""Does a FUSION run's world model (CEWM's "lidar" dynamics head) see a vehicle ahead closing in?

    python scripts/research/lidar_prediction.py RUN [RUN ...]

A collision guard in the manner of the speed guard (``speed_guard_margin_kph``) would need the
world model to predict, for a candidate action, how the gap to the vehicle ahead changes. For
every step of the run's own held-out episodes (never test scenarios) this compares the head's
mean next lidar with the real next lidar on the nearest return in front (the beams within 15
degrees of the heading, in metres), beside the predictor "the gap stays". "closing corr." is the
correlation between the predicted and the real one-step change of that gap; "throttle resp." is
the predicted next gap at full throttle minus at full brake (negative: throttle closes the gap).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _held_out import held_out, one_step_columns

from fusiondrive.spec import front_gap_m


def predicted_gap_m(model, batch) -> np.ndarray:
    """The head's mean next lidar at each window's last step, back in raw units, as a front gap."""
    normalizer = model.normalizer
    mean = model.dynamics_heads["lidar"].mean(model(batch).action_out[:, -1])
    if model.config.dynamics_target == "delta":
        mean = mean + normalizer.forward_some({"lidar": batch.obs["lidar"][:, -1]})["lidar"]
    return front_gap_m((mean * normalizer.std_lidar + normalizer.mean_lidar).numpy())


def last_front_gap_m(obs) -> np.ndarray:
    """The real gap ahead (m) at each window's last step of ``obs`` (current or next)."""
    return front_gap_m(obs["lidar"][:, -1].numpy())


def probe(run: Path) -> None:
    windows = held_out(run)
    model = windows.algo.model
    v = one_step_columns(windows, last_front_gap_m, predicted_gap_m)
    print(f"{run}  (dynamics_target: {model.config.dynamics_target}, {len(v['true'])} held-out steps)")
    print(
        f"  {'steps':<30}{'n':>7}{'head |err| m':>14}{'stays |err| m':>15}{'closing corr.':>15}"
        f"{'throttle resp. m':>18}"
    )
    closing_true, closing_head = v["stays"] - v["true"], v["stays"] - v["head"]
    groups = {
        "all": np.ones_like(v["true"], dtype=bool),
        "gap ahead < 20 m": v["stays"] < 20,
        "gap ahead < 10 m": v["stays"] < 10,
        "closing > 0.3 m/step, < 15 m": (closing_true > 0.3) & (v["stays"] < 15),
    }
    for name, rows in groups.items():
        if rows.sum() < 3:
            continue
        head, stays = v["head"][rows] - v["true"][rows], v["stays"][rows] - v["true"][rows]
        corr = np.corrcoef(closing_true[rows], closing_head[rows])[0, 1]
        response = (v["full"][rows] - v["brake"][rows]).mean()
        print(
            f"  {name:<30}{rows.sum():>7}{np.abs(head).mean():>14.2f}{np.abs(stays).mean():>15.2f}"
            f"{corr:>+15.2f}{response:>+18.3f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    for run in parser.parse_args().runs:
        probe(run)


if __name__ == "__main__":
    main()
