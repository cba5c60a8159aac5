"""Per (tag, run) of an acting-check folder (``TAG-...seedK-SETTING.json``, acting_check.sh):
success per setting, the highest mean cost over the settings, the pace (mean length in steps of
the straight-road arrivals) and success by road.

    python scripts/research/pace_summary.py FOLDER
"""

from __future__ import annotations

import re
import sys
from collections import defaultdict
from pathlib import Path

from fusiondrive.eval import load_evaluation

SETTINGS = ("pm", "dm", "st")
NAME = re.compile(rf"^(.+)-(seed\d+)-({'|'.join(SETTINGS)})\.json$")


def main(folder: Path) -> None:
    files: dict[tuple[str, str], dict[str, list[dict]]] = defaultdict(dict)
    for path in sorted(folder.iterdir()):
        if match := NAME.match(path.name):
            tag, run, setting = match.groups()
            files[(tag, run)][setting] = load_evaluation(path)["episodes"]
    for (tag, run), by_setting in sorted(files.items()):
        episodes = [e for setting in by_setting.values() for e in setting]
        straight = [e["length"] for e in episodes if e["road"] == "straight" and e["arrival"]]
        success = " ".join(
            f"{s} {sum(e['success'] for e in by_setting[s]) / len(by_setting[s]):.3f}"
            for s in SETTINGS
            if s in by_setting
        )
        worst_cost = max(sum(e["cost"] for e in eps) / len(eps) for eps in by_setting.values())
        roads: dict[str, list[bool]] = defaultdict(list)
        for e in episodes:
            roads[e["road"]].append(e["success"])
        by_road = " ".join(f"{r} {sum(v) / len(v):.2f}" for r, v in sorted(roads.items()))
        pace = f"{sum(straight) / len(straight):.0f}" if straight else "-"
        print(f"{tag} {run} | {success} | max cost {worst_cost:.2f} | straight {pace} steps | {by_road}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
