"""Table I / Table II form: methods x {policy, dynamics mismatch} x {reward, cost, success}.

A cell is mean ± std over training seeds (each seed's episode mean); a method with a single
seed (e.g. the IDM expert) shows the std over its episodes instead, marked with a dagger. The
best mean of each row is bold (highest reward and success, lowest cost; ties all bold).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from fusiondrive.eval.evaluate import SETTINGS
from fusiondrive.eval.expert import EXPERT_PREFIX
from fusiondrive.policy import DEFAULT_ENSEMBLE_ACTION, ENSEMBLE_ACTIONS

TABLE_METRICS = (
    ("reward", "Reward (↑)", "max"),
    ("cost", "Cost (↓)", "min"),
    ("success_rate", "Succ. Rate (↑)", "max"),
)
SETTING_LABELS = {
    "policy-mismatch": "Policy",
    "dynamics-mismatch": "Dynamics",
    # The study's held-out shifts (fusiondrive.pipeline, docs/study.md).
    "stress": "Stress (2× traffic)",
    "road-shift": "Road shift",
    "style-shift": "Style shift",
}
# A registry row of an ensemble of independently trained runs is the method "<algorithm>-ensemble"
# under the default rule and "<algorithm>-ensemble-<rule>" under any other (ensemble_method).
ENSEMBLE_SUFFIX = "-ensemble"
# Paper display names; algorithms not listed show their registry name.
DISPLAY_NAMES = {
    "bc-safe": "Safe BC",
    "icil": "ICIL",
    "bnn": "BNN",
    "gsa": "GSA",
    "bear-lag": "BEAR-Lag",
    "bcq-lag": "BCQ-Lag",
    "cpq": "CPQ",
    "fisor": "FISOR",
    "dt": "DT",
    "cdt": "CDT",
    "fusion-short": "FUSION Short",
    "fusion-no-cewm": "FUSION w/o CEWM",
    "fusion-no-cbl": "FUSION w/o CBL",
    "fusion-paper": "FUSION (paper text)",
    "fusion": "FUSION",
}
# Column order of Table I (the paper's: IL baselines, safe RL baselines, FUSION last; FISOR,
# not in the paper, after the safe RL baselines).
TABLE_ONE_ORDER = (
    "bc-safe", "icil", "bnn", "gsa", "bear-lag", "bcq-lag", "cpq", "fisor", "dt", "cdt", "fusion"
)
TABLE_TWO_ORDER = ("dt", "fusion-paper", "fusion-short", "fusion-no-cewm", "fusion-no-cbl", "fusion")


def ensemble_method(algorithm: str, rule: str | None) -> str:
    """The registry method of an ensemble of ``algorithm``'s runs combined by ``rule``; the
    default rule keeps the plain name, so a study's rows and job ids do not change with it."""
    rule = rule or DEFAULT_ENSEMBLE_ACTION
    suffix = ENSEMBLE_SUFFIX if rule == DEFAULT_ENSEMBLE_ACTION else f"{ENSEMBLE_SUFFIX}-{rule}"
    return algorithm + suffix


def display_name(method: str) -> str:
    if method.startswith(EXPERT_PREFIX):
        return f"Expert Policy ({method[len(EXPERT_PREFIX) :]})"
    for rule in ENSEMBLE_ACTIONS:  # an ensemble of runs (evaluate RUN_A,RUN_B,...), named by ensemble_method
        suffix = ensemble_method("", rule)
        if method.endswith(suffix):
            label = "ensemble" if rule == DEFAULT_ENSEMBLE_ACTION else f"ensemble, {rule}"
            return f"{display_name(method.removesuffix(suffix))} ({label})"
    return DISPLAY_NAMES.get(method, method)


def order_methods(methods: Sequence[str], preferred: Sequence[str]) -> list[str]:
    """``preferred`` order first (a name repeated there, as when two tables' orders are joined,
    counts once), then any other learned method alphabetically, experts last."""
    present = set(methods)
    ordered = [m for m in dict.fromkeys(preferred) if m in present]
    rest = sorted(m for m in present if m not in ordered and not m.startswith(EXPERT_PREFIX))
    experts = sorted(m for m in present if m.startswith(EXPERT_PREFIX))
    # Keep FUSION as the last learned column, as in the paper.
    learned = [m for m in ordered if m != "fusion"] + rest + [m for m in ordered if m == "fusion"]
    return learned + experts


@dataclass
class Cell:
    mean: float
    std: float
    seeds: int
    episodes: int
    std_over: str

    def text(self) -> str:
        if math.isnan(self.mean):
            return "–"
        dagger = "†" if self.std_over == "episodes" else ""
        return f"{self.mean:.2f} ± {self.std:.2f}{dagger}"


def build_table(
    combined: dict[tuple[str, str], dict[str, Any]],
    methods: Sequence[str],
    settings: Sequence[str] = SETTINGS,
) -> dict[str, Any]:
    """``combined[(method, setting)]`` (``metrics.combine_seeds`` output) -> rows of cells + best flags."""
    rows = []
    for setting in settings:
        if not any((m, setting) in combined for m in methods):
            continue
        for key, label, best in TABLE_METRICS:
            cells: dict[str, Cell | None] = {}
            for method in methods:
                entry = combined.get((method, setting))
                cells[method] = (
                    None
                    if entry is None
                    else Cell(
                        entry[key]["mean"],
                        entry[key]["std"],
                        entry["seeds"],
                        entry["episodes"],
                        entry["std_over"],
                    )
                )
            means = [round(c.mean, 2) for c in cells.values() if c is not None and not math.isnan(c.mean)]
            target = (max(means) if best == "max" else min(means)) if means else None
            bold = {
                m: c is not None and target is not None and round(c.mean, 2) == target
                for m, c in cells.items()
            }
            rows.append({"setting": setting, "metric": key, "label": label, "cells": cells, "bold": bold})
    return {"methods": list(methods), "rows": rows}


def to_markdown(table: dict[str, Any]) -> str:
    methods = table["methods"]
    lines = [
        "| Mismatch | Metric | " + " | ".join(display_name(m) for m in methods) + " |",
        "|---|---|" + "---|" * len(methods),
    ]
    for row in table["rows"]:
        texts = []
        for method in methods:
            cell = row["cells"][method]
            text = "n/a" if cell is None else cell.text()
            texts.append(f"**{text}**" if row["bold"][method] else text)
        lines.append(f"| {SETTING_LABELS[row['setting']]} | {row['label']} | " + " | ".join(texts) + " |")
    return "\n".join(lines) + "\n"


def to_csv(table: dict[str, Any]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["setting", "metric", "method", "mean", "std", "std_over", "seeds", "episodes", "best"])
    for row in table["rows"]:
        for method in table["methods"]:
            cell = row["cells"][method]
            if cell is None:
                continue
            writer.writerow(
                [
                    row["setting"],
                    row["metric"],
                    method,
                    f"{cell.mean:.6g}",
                    f"{cell.std:.6g}",
                    cell.std_over,
                    cell.seeds,
                    cell.episodes,
                    int(row["bold"][method]),
                ]
            )
    return buffer.getvalue()


def _latex_escape(text: str) -> str:
    return text.replace("&", r"\&").replace("%", r"\%").replace("_", r"\_").replace("#", r"\#")


def to_latex(table: dict[str, Any], caption: str, label: str) -> str:
    methods = table["methods"]
    header = " & ".join(r"\textbf{" + _latex_escape(display_name(m)) + "}" for m in methods)
    arrows = {
        "reward": r"Reward~($\uparrow$)",
        "cost": r"Cost~($\downarrow$)",
        "success_rate": r"Succ. Rate~($\uparrow$)",
    }
    lines = [
        r"\begin{table*}[t]",
        r"  \centering",
        f"  \\caption{{{_latex_escape(caption)}}}",
        f"  \\label{{{label}}}",
        f"  \\begin{{tabular}}{{c | c | {' '.join('c' for _ in methods)}}} \\toprule",
        f"    \\textbf{{Mismatch}} & \\textbf{{Metrics}} & {header} \\\\ \\midrule",
    ]
    settings = [r["setting"] for r in table["rows"]]
    for index, row in enumerate(table["rows"]):
        first = index == 0 or settings[index - 1] != row["setting"]
        lead = (
            f"\\multirow{{{settings.count(row['setting'])}}}{{*}}{{{SETTING_LABELS[row['setting']]}}}"
            if first
            else ""
        )
        texts = []
        for method in methods:
            cell = row["cells"][method]
            if cell is None or math.isnan(cell.mean):
                texts.append("--")
                continue
            dagger = r"$^\dagger$" if cell.std_over == "episodes" else ""
            text = f"{cell.mean:.2f}\\scriptsize{{$\\pm${cell.std:.2f}}}{dagger}"
            texts.append(f"\\textbf{{{text}}}" if row["bold"][method] else text)
        last_of_setting = index == len(settings) - 1 or settings[index + 1] != row["setting"]
        end = r" \\ \midrule" if last_of_setting and index != len(settings) - 1 else r" \\"
        lines.append(f"    {lead} & {arrows[row['metric']]} & " + " & ".join(texts) + end)
    lines += [r"  \bottomrule", r"  \end{tabular}", r"\end{table*}"]
    return "\n".join(lines) + "\n"
