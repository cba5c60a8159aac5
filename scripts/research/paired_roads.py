"""Where does a method lose to another? Per road, over the scenario seeds both evaluated: each
side's success rate, how many (run, seed) pairs A failed where B arrived and the reverse, and
A's failure kinds there (collision, off road, timeout).

    python scripts/research/paired_roads.py "A-s?.json" B.json
    python scripts/research/paired_roads.py "first60/A-*.json,next120/A-*.json" "B-first.json,B-next.json"

Every A run is paired with B seed by seed (B is usually an expert, evaluated once). Either side
may be a comma-separated list of files or quoted globs: a run's episodes may be split over several
files (seed ranges), which are joined by the training seed their configs record.
"""

from __future__ import annotations

import argparse
import glob
from collections import Counter

from fusiondrive.errors import UserError
from fusiondrive.eval import load_evaluation
from fusiondrive.eval.metrics import episode_outcome


def _paths(spec: str) -> list[str]:
    paths = [p for part in spec.split(",") if part.strip() for p in sorted(glob.glob(part.strip()))]
    if not paths:
        raise UserError(f"no file matches {spec!r}")
    return paths


def runs_by_training_seed(spec: str) -> list[dict[int, dict]]:
    """Per run (training seed), its episodes by scenario seed, joined over the files of ``spec``."""
    runs: dict[object, dict[int, dict]] = {}
    for path in _paths(spec):
        evaluation = load_evaluation(path)
        run = runs.setdefault(evaluation["config"].get("training_seed"), {})
        for episode in evaluation["episodes"]:
            if episode["seed"] in run:
                raise UserError(f"scenario seed {episode['seed']} appears twice for one run ({path})")
            run[episode["seed"]] = episode
    return list(runs.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("method", help="A's evaluation files (quoted globs, comma-separated)")
    parser.add_argument("against", help="B's evaluation files (one run or expert)")
    args = parser.parse_args()
    runs = runs_by_training_seed(args.method)
    others = runs_by_training_seed(args.against)
    if len(others) != 1:
        raise UserError(f"{args.against!r} holds {len(others)} runs; B is one run or expert")
    other = others[0]
    rows: dict[str, Counter] = {}
    for run in runs:
        for seed in sorted(set(run) & set(other)):
            a, b = run[seed], other[seed]
            row = rows.setdefault(a["road"], Counter())
            row["pairs"] += 1
            row["a_success"] += a["success"]
            row["b_success"] += b["success"]
            if b["success"] and not a["success"]:
                row["a_lost"] += 1
                row["lost_" + episode_outcome(a)] += 1
            if a["success"] and not b["success"]:
                row["a_won"] += 1
    print(f"A = {args.method} ({len(runs)} runs), B = {args.against}")
    print(f"{'road':<13}{'pairs':>6}{'A success':>11}{'B success':>11}{'A lost':>8}{'A won':>7}  A's losses")
    for road, row in rows.items():
        kinds = ", ".join(f"{k[5:]} {v}" for k, v in sorted(row.items()) if k.startswith("lost_"))
        print(
            f"{road:<13}{row['pairs']:>6}{row['a_success'] / row['pairs']:>11.2f}"
            f"{row['b_success'] / row['pairs']:>11.2f}{row['a_lost']:>8}{row['a_won']:>7}  {kinds}"
        )


if __name__ == "__main__":
    try:
        main()
    except UserError as err:
        raise SystemExit(f"error: {err}") from None
