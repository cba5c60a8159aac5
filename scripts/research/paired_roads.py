"""Where does a method lose to another? Per road, over the scenario seeds both evaluated: each
side's success rate, how many (run, seed) pairs A failed where B arrived and the reverse, and
A's failure kinds there (collision, off road, timeout).

    python scripts/research/paired_roads.py "A-s?.json" B.json
    python scripts/research/paired_roads.py "first60/A-*.json,next120/A-*.json" "B-first.json,B-next.json"

Every A run is paired with B seed by seed (B is usually an expert, evaluated once). Either side
may be a comma-separated list of files or quoted globs: a run's episodes may be split over several
files (seed ranges), joined per run and setting the way `fusiondrive compare` joins them.
"""

from __future__ import annotations

import argparse
from collections import Counter

from fusiondrive.errors import UserError
from fusiondrive.eval.compare import load_evaluations, load_sides
from fusiondrive.eval.metrics import episode_outcome


def pair_roads(runs: list[dict[int, dict]], other: dict[int, dict]) -> dict[str, Counter]:
    """Per road: pairs, each side's arrivals, and the pairs A lost (by A's failure kind) and won."""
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
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("method", help="A's evaluation files (quoted globs, comma-separated)")
    parser.add_argument("against", help="B's evaluation files (one run or expert)")
    args = parser.parse_args()
    # `fusiondrive compare`'s loading: files joined per run (training seed, acting members) and
    # setting, a scenario seed refused if it appears twice for one run.
    sides_a = load_sides(load_evaluations(args.method, "method"), "method")
    sides_b = load_sides(load_evaluations(args.against, "against"), "against")
    for setting, side in sides_a.items():
        if setting not in sides_b:
            raise UserError(f"{args.against!r} has no {setting} evaluation to pair with")
        others = list(sides_b[setting].runs.values())
        if len(others) != 1:
            raise UserError(f"{args.against!r} holds {len(others)} {setting} runs; B is one run")
        runs = list(side.runs.values())
        rows = pair_roads(runs, others[0])
        print(f"A = {args.method} ({len(runs)} runs), B = {args.against}, {setting}")
        header = f"{'road':<13}{'pairs':>6}{'A success':>11}{'B success':>11}{'A lost':>8}{'A won':>7}"
        print(f"{header}  A's losses")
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
