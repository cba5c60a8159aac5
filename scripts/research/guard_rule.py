"""The numbers an acting-setting adoption rule reads (docs/research/evals/*/RULE.md), from the
files of ``acting_check.sh``: the same runs evaluated with a setting (tag A) and without it (tag B)
on the same scenario seeds.

    python scripts/research/guard_rule.py OUT A B [--also OUT2 ...] [--kappa 1]

``--also`` adds the files of more folders (another sample of runs or scenarios) to the same
pairs. Prints, per setting and pooled over every (folder, run, setting, scenario) pair: success with and
without, the paired success gain and its standard error (std of the per-pair differences over
sqrt(pairs)); each run's mean cost with the setting; and the timeouts on each side.
"""

from __future__ import annotations

import argparse
import math
import re
from collections import defaultdict
from pathlib import Path

from fusiondrive.eval import load_evaluation

SETTINGS = ("pm", "dm", "st")


def episodes(path: Path) -> dict[int, dict]:
    return {int(e["seed"]): e for e in load_evaluation(path)["episodes"]}


def paired(diffs: list[float]) -> tuple[float, float]:
    n = len(diffs)
    mean = sum(diffs) / n
    var = sum((d - mean) ** 2 for d in diffs) / (n - 1)
    return mean, math.sqrt(var / n)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("with_tag")
    parser.add_argument("without_tag")
    parser.add_argument("--also", type=Path, nargs="*", default=[], help="more folders of the same files")
    parser.add_argument("--kappa", type=float, default=1.0)
    args = parser.parse_args()
    name = re.compile(rf"^{re.escape(args.with_tag)}-(.+)-({'|'.join(SETTINGS)})\.json$")
    found = []
    for folder in [args.out, *args.also]:
        files = sorted((m.group(1), m.group(2)) for p in folder.iterdir() if (m := name.match(p.name)))
        if not files:
            raise SystemExit(f"no {args.with_tag}-RUN-SETTING.json files in {folder}")
        found += [(folder, run, setting) for run, setting in files]
    pooled: list[float] = []
    by_setting: dict[str, list[tuple[float, float]]] = defaultdict(list)  # (with, without) per pair
    timeouts = [0, 0]
    costs = []
    for folder, run, setting in found:
        partner = folder / f"{args.without_tag}-{run}-{setting}.json"
        if not partner.exists():
            raise SystemExit(f"{partner} is missing: evaluate the run without the setting first")
        a, b = episodes(folder / f"{args.with_tag}-{run}-{setting}.json"), episodes(partner)
        if set(a) != set(b):
            raise SystemExit(f"{run} {setting}: the two files hold different scenario seeds")
        for seed in sorted(a):
            pair = float(a[seed]["success"]), float(b[seed]["success"])
            pooled.append(pair[0] - pair[1])
            by_setting[setting].append(pair)
            timeouts[0] += a[seed]["timeout"]
            timeouts[1] += b[seed]["timeout"]
        costs.append((run, setting, sum(e["cost"] for e in a.values()) / len(a)))
    tags = f"success with {args.with_tag} | without ({args.without_tag})"
    print(f"| setting | pairs | {tags} | paired gain ± SE |")
    print("|---|---|---|---|---|")
    for setting in SETTINGS:
        if setting not in by_setting:
            continue
        pairs = by_setting[setting]
        n = len(pairs)
        gain, se = paired([w - wo for w, wo in pairs])
        with_rate, without_rate = sum(w for w, _ in pairs) / n, sum(wo for _, wo in pairs) / n
        print(f"| {setting} | {n} | {with_rate:.3f} | {without_rate:.3f} | {gain:+.3f} ± {se:.3f} |")
    gain, se = paired(pooled)
    print(f"| pooled | {len(pooled)} | | | {gain:+.4f} ± {se:.4f} |")
    print(f"timeouts with / without: {timeouts[0]} / {timeouts[1]}")
    worst = max(costs, key=lambda c: c[2])
    over = [c for c in costs if c[2] > args.kappa]
    print(f"highest mean cost with {args.with_tag}: {worst[2]:.3f} ({worst[0]}, {worst[1]})")
    print(f"runs x settings over kappa {args.kappa:g}: {len(over)}")


if __name__ == "__main__":
    main()
