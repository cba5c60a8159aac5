"""Where does a method lose to another? Per road, over the scenario seeds both evaluated: each
side's success rate, how many (run, seed) pairs A failed where B arrived and the reverse, and
A's failure kinds there (collision, off road, timeout).

    python scripts/research/paired_roads.py "A-s?.json" B.json

Every A file is paired with B seed by seed (B is usually an expert, evaluated once).
"""

from __future__ import annotations

import argparse
import glob
from collections import Counter

from fusiondrive.errors import UserError
from fusiondrive.eval import load_evaluation
from fusiondrive.eval.metrics import episode_outcome


def episodes_by_seed(path: str) -> dict[int, dict]:
    return {e["seed"]: e for e in load_evaluation(path)["episodes"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("method", help="A's evaluation files (a quoted glob)")
    parser.add_argument("against", help="B's evaluation file")
    args = parser.parse_args()
    runs = [episodes_by_seed(p) for p in sorted(glob.glob(args.method))]
    if not runs:
        raise SystemExit(f"error: no file matches {args.method!r}")
    other = episodes_by_seed(args.against)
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
