"""How well does a FUSION run's world model (CEWM's "state" dynamics head) predict the next speed?

    python scripts/research/speed_prediction.py RUN [RUN ...]

For every step of the run's own held-out episodes (``run.json`` ``validation_episodes``, never
test scenarios), the window ending there goes through the model as in training and the dynamics
head's mean next speed at the last step is compared with the real next speed, beside the
predictor "the speed stays" (the current speed). "throttle response" is the predicted next speed
at full throttle minus at full brake, the rest of the window unchanged: a head that ignores the
action cannot tell a speed guard which throttle keeps the limit (``speed_guard_margin_kph``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _held_out import held_out, one_step_columns

from fusiondrive.spec import STATE_SPEED_INDEX, speed_kph_from_state


def next_speed(model, batch) -> np.ndarray:
    """The dynamics head's next speed (km/h) at each window's last step."""
    state = model.normalizer.forward_some({"state": batch.obs["state"][:, -1]})["state"]
    return model.next_speed_kph(model(batch).action_out[:, -1], state).numpy()


def last_speed_kph(obs) -> np.ndarray:
    """The real ego speed (km/h) at each window's last step of ``obs`` (current or next)."""
    return speed_kph_from_state(obs["state"][:, -1, STATE_SPEED_INDEX]).numpy()


def probe(run: Path) -> None:
    windows = held_out(run)
    algo = windows.algo
    v = one_step_columns(windows, last_speed_kph, next_speed)
    print(f"{run}  (dynamics_target: {algo.config.dynamics_target}, {len(v['true'])} held-out steps)")
    print(
        f"  {'steps':<22}{'n':>7}{'head |err|':>12}{'stays |err|':>13}{'head bias':>11}{'throttle resp.':>16}"
    )
    groups = {
        "all": np.ones_like(v["true"], dtype=bool),
        "next speed 35-40 km/h": (v["true"] > 35) & (v["true"] <= 40),
        "next speed > 40 km/h": v["true"] > 40,
    }
    for name, rows in groups.items():
        if not rows.any():
            continue
        head, stays = v["head"][rows] - v["true"][rows], v["stays"][rows] - v["true"][rows]
        response = (v["full"][rows] - v["brake"][rows]).mean()
        print(
            f"  {name:<22}{rows.sum():>7}{np.abs(head).mean():>12.2f}{np.abs(stays).mean():>13.2f}"
            f"{head.mean():>+11.2f}{response:>+16.2f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    for run in parser.parse_args().runs:
        probe(run)


if __name__ == "__main__":
    main()
