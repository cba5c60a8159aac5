"""Success and cost against dataset size, from study registries (``report --size-curve``).

Each input is a study directory (``fusiondrive study run``) whose registry rows record the
number of episodes of the dataset behind them (``dataset_episodes``). Rows are grouped by
(method, setting, dataset size): a point is the mean over training seeds of each seed's episode
mean, with its standard error over seeds (over episodes for a single row, e.g. an ensemble).
The IDM experts drive without the data, so each distinct evaluation of an expert (its test
seeds) is a reference that holds at every size; the figure draws each expert flat at its
evaluation with the most test episodes.

The page says, per setting and size, FUSION's gap to every other method (difference of the
two means, ± the root of the summed squared standard errors: unpaired over training seeds);
against an expert, its evaluation on the same test seeds as FUSION's point where there is one.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError
from fusiondrive.eval.expert import EXPERT_PREFIX
from fusiondrive.eval.registry import (
    GENERATED_MARKER,
    RESULTS_JSONL,
    STUDY_FILE,
    STUDY_SETTINGS,
    check_docs_target,
    check_report_out,
    commands_root,
    is_study_dir,
    publish_report,
    read_jsonl,
    relative_command,
)
from fusiondrive.eval.tables import SETTING_LABELS, TABLE_ONE_ORDER, display_name, order_methods
from fusiondrive.spec import COST_LIMIT

FIGURE_STEM = "size_curve"
FUSION = "fusion"


@dataclass(frozen=True)
class SizePoint:
    """One (method, setting, dataset size): mean ± standard error of success and cost."""

    method: str
    setting: str
    size: int
    seeds: int
    episodes: int  # test episodes per training seed
    success: float
    success_se: float
    cost: float
    cost_se: float
    eval_seed_start: int
    study: str

    def text(self) -> str:
        return f"{self.success:.2f} ± {self.success_se:.2f} / {self.cost:.2f} ± {self.cost_se:.2f}"


def _mean_se(rows: Sequence[dict[str, Any]], name: str) -> tuple[float, float]:
    """Mean of the rows' episode means and its standard error: over training seeds for several
    rows, over the episodes of a single row."""
    values = [float(r[f"{name}_mean"]) for r in rows]
    mean = sum(values) / len(values)
    if len(rows) == 1:
        episodes = int(rows[0]["episodes"])
        return mean, float(rows[0][f"{name}_std"]) / math.sqrt(max(episodes - 1, 1))
    variance = sum((v - mean) ** 2 for v in values) / (len(values) - 1)
    return mean, math.sqrt(variance / len(values))


def _point(rows: list[dict[str, Any]], size: int, study: str) -> SizePoint:
    success, success_se = _mean_se(rows, "success_rate")
    cost, cost_se = _mean_se(rows, "cost")
    return SizePoint(
        method=rows[0]["method"],
        setting=rows[0]["setting"],
        size=size,
        seeds=len(rows),
        episodes=min(int(r["episodes"]) for r in rows),
        success=success,
        success_se=success_se,
        cost=cost,
        cost_se=cost_se,
        eval_seed_start=min(int(r["eval_seed_start"]) for r in rows),
        study=study,
    )


def _study_rows(study_dirs: Sequence[Path]) -> list[tuple[Path, dict[str, Any]]]:
    pairs: list[tuple[Path, dict[str, Any]]] = []
    for study_dir in study_dirs:
        if not is_study_dir(study_dir):
            raise UserError(
                f"{study_dir} is not a study directory (no {STUDY_FILE}); --size-curve takes the "
                "directories of `fusiondrive study run`, one or more per dataset size"
            )
        rows = read_jsonl(study_dir / RESULTS_JSONL)
        if not rows:
            raise UserError(f"{study_dir / RESULTS_JSONL} holds no results yet; finish the study first")
        missing = [r for r in rows if r.get("dataset_episodes") is None]
        if missing:
            raise UserError(
                f"{study_dir}'s registry does not record dataset sizes (rows written before they "
                f"were, e.g. {missing[0]['method']}); rebuild it with `fusiondrive study run SPEC "
                f"--out {study_dir}` (finished jobs are not rerun)"
            )
        pairs.extend((study_dir, row) for row in rows)
    return pairs


def size_points(
    study_dirs: Sequence[str | Path], methods: Sequence[str] | None = None
) -> tuple[list[SizePoint], list[SizePoint]]:
    """The learned methods' points and the experts' reference points of the studies."""
    pairs = _study_rows([Path(d) for d in study_dirs])
    present = {row["method"] for _, row in pairs}
    if methods is not None:
        unknown = [m for m in methods if m not in present]
        if unknown:
            raise UserError(f"--methods: no study among the inputs has rows of {unknown[0]}")
        pairs = [(d, r) for d, r in pairs if r["method"] in methods]
    learned: dict[tuple[str, str, int], list[dict[str, Any]]] = defaultdict(list)
    where: dict[tuple[str, str, int], Path] = {}
    experts: dict[tuple[str, str, int, int], tuple[Path, dict[str, Any]]] = {}
    seen: dict[tuple[Any, ...], Path] = {}
    for study_dir, row in pairs:
        size = int(row["dataset_episodes"])
        key = (row["method"], row["setting"], size)
        if row["method"].startswith(EXPERT_PREFIX):
            # One reference per test-seed range: two studies' evaluations of it are the same episodes.
            seeds = (int(row["eval_seed_start"]), int(row["episodes"]))
            experts.setdefault((row["method"], row["setting"], *seeds), (study_dir, row))
            continue
        seed_key = (*key, row.get("training_seed"))
        if seed_key in seen:
            raise UserError(
                f"{row['method']} seed {row.get('training_seed')} {row['setting']} on {size} episodes "
                f"is in both {seen[seed_key]} and {study_dir}; pass one study per dataset size "
                "(--methods selects methods)"
            )
        seen[seed_key] = study_dir
        learned[key].append(row)
        where[key] = study_dir
    sizes = {size for _, _, size in learned}
    if len(sizes) < 2:
        raise UserError(
            f"the studies hold {len(sizes)} dataset size(s) "
            f"({', '.join(map(str, sorted(sizes))) or 'none'}); "
            "a curve needs studies on at least two sizes"
        )
    points = [_point(rows, key[2], str(where[key])) for key, rows in learned.items()]
    references = [
        _point([row], int(row["dataset_episodes"]), str(study_dir)) for study_dir, row in experts.values()
    ]
    return points, references


def widest(references: Sequence[SizePoint], method: str, setting: str) -> SizePoint | None:
    """The expert's evaluation with the most test episodes: what the figure draws."""
    mine = [r for r in references if r.method == method and r.setting == setting]
    return max(mine, key=lambda r: r.episodes) if mine else None


def _reference_for(references: Sequence[SizePoint], method: str, point: SizePoint) -> SizePoint | None:
    """The expert's evaluation on ``point``'s test seeds if there is one, else its widest."""
    for ref in references:
        if (ref.method, ref.setting, ref.eval_seed_start, ref.episodes) == (
            method, point.setting, point.eval_seed_start, point.episodes
        ):
            return ref
    return widest(references, method, point.setting)


def _settings(points: Sequence[SizePoint]) -> list[str]:
    present = {p.setting for p in points}
    return [s for s in STUDY_SETTINGS if s in present] + sorted(present - set(STUDY_SETTINGS))


def _page(
    points: list[SizePoint], references: list[SizePoint], studies: Sequence[Path], command: str
) -> str:
    settings = _settings(points)
    sizes = sorted({p.size for p in points})
    methods = order_methods(sorted({p.method for p in points}), TABLE_ONE_ORDER)
    cell = {(p.method, p.setting, p.size): p for p in points}
    root = commands_root(studies[0])
    commands: list[str] = []
    for study_dir in studies:
        commands += json.loads((study_dir / STUDY_FILE).read_text()).get("commands", [])
    commands.append(command)
    lines = [
        "# Success and cost against dataset size",
        "",
        f"{GENERATED_MARKER} from the registries of {len(studies)} studies "
        f"({', '.join(f'`{relative_command(str(s), root)}`' for s in studies)}); do not edit by hand. "
        "Produced by:",
        "",
        "```",
        *dict.fromkeys(relative_command(c, root) for c in commands),
        "```",
        "",
        "A cell is success / cost: the mean over training seeds of each seed's episode mean, ± its "
        "standard error over the seeds. The IDM experts drive without the data: each evaluation of "
        "an expert (a row per test-seed range) holds at every size, and the figure draws the expert "
        "flat (dashed) at its evaluation with the most test episodes. "
        f"The dotted line of the cost panels is kappa = {COST_LIMIT:g}.",
        "",
        f"![success and cost against dataset size]({{FIG}}{FIGURE_STEM}.png)",
        "",
    ]
    for setting in settings:
        lines += [
            f"## {SETTING_LABELS.get(setting, setting)}",
            "",
            "| method | " + " | ".join(f"{n} episodes" for n in sizes) + " |",
            "|---|" + "---|" * len(sizes),
        ]
        for method in methods:
            texts = [cell[(method, setting, n)].text() if (method, setting, n) in cell else "–"
                     for n in sizes]
            lines.append(f"| {display_name(method)} | " + " | ".join(texts) + " |")
        here = sorted((r for r in references if r.setting == setting), key=lambda r: (r.method, r.episodes))
        for ref in here:
            lines.append(
                f"| {display_name(ref.method)} (no data; {ref.episodes} test episodes from "
                f"{ref.eval_seed_start}) | " + " | ".join(ref.text() for _ in sizes) + " |"
            )
        lines.append("")
        experts = list(dict.fromkeys(r.method for r in here))
        others = [m for m in methods if m != FUSION] + experts
        if FUSION in methods and others:
            lines += [
                "FUSION's success gap to each method (unpaired over training seeds: difference of "
                "the means ± the root of the summed squared standard errors; against an expert, "
                "its evaluation on the same test seeds as FUSION's point where there is one):",
                "",
                "| against | " + " | ".join(f"{n}" for n in sizes) + " |",
                "|---|" + "---|" * len(sizes),
            ]
            for other in others:
                gaps = []
                for n in sizes:
                    mine = cell.get((FUSION, setting, n))
                    if mine is None:
                        gaps.append("–")
                        continue
                    theirs = (
                        _reference_for(references, other, mine)
                        if other in experts
                        else cell.get((other, setting, n))
                    )
                    if theirs is None:
                        gaps.append("–")
                        continue
                    gap = mine.success - theirs.success
                    se = math.hypot(mine.success_se, theirs.success_se)
                    gaps.append(f"{gap:+.3f} ± {se:.3f}")
                lines.append(f"| {display_name(other)} | " + " | ".join(gaps) + " |")
            lines.append("")
    lines += [
        "## Provenance",
        "",
        "| dataset episodes | method | setting | training seeds | test episodes per seed | "
        "first test seed | study |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in sorted(points, key=lambda p: (p.size, p.method, p.setting)) + references:
        size = "– (no data)" if p in references else p.size
        lines.append(
            f"| {size} | {display_name(p.method)} | {p.setting} | {p.seeds} | {p.episodes} "
            f"| {p.eval_seed_start} | `{relative_command(p.study, root)}` |"
        )
    lines.append("")
    return "\n".join(lines)


def build_size_curve(
    study_dirs: Sequence[str | Path],
    out: str | Path,
    docs: str | Path | None = None,
    methods: Sequence[str] | None = None,
    command: str | None = None,
) -> Path:
    """Write ``out/index.md`` and the figure (and ``docs`` with links relative to it); returns
    the index. Every refusal comes before anything is written."""
    from fusiondrive.eval import plots

    studies = [Path(d) for d in study_dirs]
    out = Path(out)
    check_report_out(out, studies)
    if docs is not None:
        check_docs_target(Path(docs))
    points, references = size_points(studies, methods)
    command = command or (
        "fusiondrive report " + " ".join(map(str, studies)) + f" --size-curve --out {out}"
        + (f" --docs {docs}" if docs is not None else "")
        + (f" --methods {','.join(methods)}" if methods is not None else "")
    )
    body = _page(points, references, studies, command)

    def build(staging: Path) -> str:
        flat = {(r.method, r.setting) for r in references}
        drawn = [widest(references, method, setting) for method, setting in sorted(flat)]
        plots.size_curve(points, drawn, _settings(points), COST_LIMIT, staging / FIGURE_STEM)
        return body

    return publish_report(out, docs, build)
