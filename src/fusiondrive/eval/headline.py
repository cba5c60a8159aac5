"""The README's headline table, generated from one study's results registry.

README.md shows a single table: the recommended FUSION, the strongest of the paper's
baselines and the IDM experts, success and cost in both paper settings. It is written by
``fusiondrive report STUDY --readme README.md`` between two marker comments and nowhere else,
so the page cannot drift from the registry (a test regenerates it and compares). The start
marker records which study the table came from (relative to the README), which is what lets
that test, and the next regeneration, find the registry again.

Which rows: the headline method (``fusion``, at whatever preset the study ran it); the
``STRONGEST_BASELINES`` of the paper's baselines (Table I's methods, not FUSION's ablations)
with the highest mean success over both settings among those whose mean cost stays within
kappa in both, so a fast but unsafe method is not called strong; then every expert.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError
from fusiondrive.eval.expert import EXPERT_PREFIX
from fusiondrive.eval.registry import (
    PAPER_SETTINGS,
    RESULTS_JSONL,
    STUDY_FILE,
    combined_cells,
    is_study_dir,
    read_jsonl,
)
from fusiondrive.eval.tables import SETTING_LABELS, TABLE_ONE_ORDER, Cell, display_name
from fusiondrive.fsio import write_bytes_atomic
from fusiondrive.spec import COST_LIMIT

HEADLINE_METHOD = "fusion"
STRONGEST_BASELINES = 3
START_MARKER = "<!-- headline:start source={source} -->"
END_MARKER = "<!-- headline:end -->"
_START_PATTERN = re.compile(r"<!-- headline:start source=(?P<source>\S+) -->")
# (metric, column title, better) of each setting's two columns.
_COLUMNS = (("success_rate", "success", "max"), ("cost", "cost", "min"))


def _cell(entry: dict[str, Any] | None, metric: str) -> Cell | None:
    if entry is None:
        return None
    value = entry[metric]
    return Cell(value["mean"], value["std"], entry["seeds"], entry["episodes"], entry["std_over"])


def choose_methods(
    combined: dict[tuple[str, str], dict[str, Any]],
    method: str = HEADLINE_METHOD,
    baselines: int = STRONGEST_BASELINES,
    cost_limit: float = COST_LIMIT,
) -> list[str]:
    """The headline method, its strongest baselines (best first), then the experts."""
    if not all((method, s) in combined for s in PAPER_SETTINGS):
        raise UserError(
            f"the registry holds no `{method}` rows in both {' and '.join(PAPER_SETTINGS)}; "
            "the headline table needs a study that evaluated it in both settings"
        )
    present = {m for m, _ in combined}

    def mean_success(name: str) -> float:
        return sum(combined[(name, s)]["success_rate"]["mean"] for s in PAPER_SETTINGS) / len(PAPER_SETTINGS)

    eligible = [
        m
        for m in TABLE_ONE_ORDER
        if m != method
        and m in present
        and all((m, s) in combined and combined[(m, s)]["cost"]["mean"] <= cost_limit for s in PAPER_SETTINGS)
    ]
    strongest = sorted(eligible, key=lambda m: (-mean_success(m), m))[:baselines]
    experts = sorted(m for m in present if m.startswith(EXPERT_PREFIX))
    return [method, *strongest, *experts]


def _presets(rows: Sequence[dict[str, Any]], method: str) -> str:
    presets = sorted({str(r["preset"]) for r in rows if r["method"] == method and r.get("preset")})
    return ", ".join(f"`{p}`" for p in presets) or "–"


def _span(values: Sequence[int]) -> str:
    low, high = min(values), max(values)
    return f"{low}" if low == high else f"{low}-{high}"


def headline_table(
    rows: Sequence[dict[str, Any]],
    source: str,
    readme_name: str = "README.md",
    method: str = HEADLINE_METHOD,
    baselines: int = STRONGEST_BASELINES,
    cost_limit: float = COST_LIMIT,
) -> str:
    """The markdown between the markers: a caption line and the table, from registry rows.

    ``source`` is the study directory as the README names it (the regeneration command uses it).
    """
    rows = [r for r in rows if r["setting"] in PAPER_SETTINGS]
    combined = combined_cells(rows)
    methods = choose_methods(combined, method, baselines, cost_limit)
    chosen = [r for r in rows if r["method"] in methods]
    header = ["method", "preset", "seeds"]
    for setting in PAPER_SETTINGS:
        header += [f"{SETTING_LABELS[setting].lower()} mismatch: {title}" for _, title, _ in _COLUMNS]
    best: dict[tuple[str, str], float] = {}
    for setting in PAPER_SETTINGS:
        for metric, _, better in _COLUMNS:
            means = [
                round(combined[(m, setting)][metric]["mean"], 2) for m in methods if (m, setting) in combined
            ]
            best[(setting, metric)] = max(means) if better == "max" else min(means)
    lines = [
        f"Success rate and mean episodic cost on {_span([int(r['episodes']) for r in chosen])} test "
        f"episodes per setting (scenario seeds {min(int(r['eval_seed_start']) for r in chosen)}.."
        f"{max(int(r['eval_seed_end']) for r in chosen)}), mean ± std over training seeds "
        "(†: one run, std over its episodes); bold: best in the column. Baselines: the "
        f"{baselines} of the paper's baselines with the highest mean success whose mean cost is within "
        f"kappa = {cost_limit:g} in both settings. Generated from `{source}/{RESULTS_JSONL}` by "
        f"`fusiondrive report {source} --readme {readme_name}`; do not edit by hand.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for name in methods:
        label = f"**{display_name(name)}**" if name == method else display_name(name)
        seeds = {combined[(name, s)]["seeds"] for s in PAPER_SETTINGS if (name, s) in combined}
        texts = [label, _presets(chosen, name), "/".join(str(s) for s in sorted(seeds))]
        for setting in PAPER_SETTINGS:
            for metric, _, _ in _COLUMNS:
                cell = _cell(combined.get((name, setting)), metric)
                if cell is None or math.isnan(cell.mean):
                    texts.append("n/a")
                    continue
                text = cell.text()
                texts.append(f"**{text}**" if round(cell.mean, 2) == best[(setting, metric)] else text)
        lines.append("| " + " | ".join(texts) + " |")
    return "\n".join(lines) + "\n"


def _marker_spans(text: str, readme: Path) -> tuple[re.Match[str], int]:
    """The start marker's match and the end marker's offset; a one-line error unless exactly one
    pair is there, start before end."""
    starts = list(_START_PATTERN.finditer(text))
    ends = [m.start() for m in re.finditer(re.escape(END_MARKER), text)]
    if len(starts) != 1 or len(ends) != 1 or ends[0] < starts[0].end():
        raise UserError(
            f"--readme {readme} needs exactly one `{START_MARKER.format(source='STUDY_DIR')}` line followed "
            f"by one `{END_MARKER}` line (found {len(starts)} and {len(ends)}); add them where the table goes"
        )
    return starts[0], ends[0]


def readme_headline_source(readme: str | Path) -> Path:
    """The study directory the README's headline table was generated from."""
    readme = Path(readme)
    start, _ = _marker_spans(readme.read_text(), readme)
    return readme.parent / start.group("source")


def replace_headline(text: str, block: str, source: str, readme: Path) -> str:
    """``text`` with the markers' contents replaced by ``block``; nothing outside them changes."""
    start, end = _marker_spans(text, readme)
    return text[: start.start()] + START_MARKER.format(source=source) + "\n" + block + text[end:]


def check_readme_target(readme: str | Path) -> None:
    """Refuse, before any work, a README that is missing or has no (or broken) markers."""
    readme = Path(readme)
    if not readme.is_file():
        raise UserError(f"--readme {readme} is not a file; name the README that holds the headline markers")
    _marker_spans(readme.read_text(), readme)


def render_readme_headline(study_dir: str | Path, readme: str | Path) -> str:
    """``readme``'s text with its headline table regenerated from ``study_dir``'s registry.

    Every refusal (no study, no markers, no headline rows) happens here, before anything is written.
    """
    study_dir, readme = Path(study_dir), Path(readme)
    if not is_study_dir(study_dir):
        raise UserError(
            f"{study_dir} is not a study directory (no {STUDY_FILE}); run `fusiondrive study run`"
        )
    check_readme_target(readme)
    rows = read_jsonl(study_dir / RESULTS_JSONL)
    source = Path(os.path.relpath(study_dir.resolve(), readme.resolve().parent)).as_posix()
    block = headline_table(rows, source, readme.name)
    return replace_headline(readme.read_text(), block, source, readme)


def write_readme_headline(readme: str | Path, text: str) -> Path:
    """Write what ``render_readme_headline`` returned, atomically."""
    write_bytes_atomic(readme, text.encode())
    return Path(readme)
