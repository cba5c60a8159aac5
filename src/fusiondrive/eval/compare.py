"""Paired comparison of two methods on the same scenario seeds (``fusiondrive compare``).

Tables of means over training seeds cannot say whether a gap of 0.01-0.03 in success is real:
with 60 episodes a success rate has a standard error of about 0.05. Every method of a study is
evaluated on the same scenario seeds, so episodes can be paired by seed: for each scenario seed
``s``, ``d_s = a_s - b_s`` where ``a_s`` is method A's outcome on ``s`` averaged over its training
seeds (its evaluation files) and ``b_s`` the same for B. The mean of ``d_s`` is the gap and its
standard error ``std(d) / sqrt(n)`` is over scenarios, for these trained models: the scenarios
two methods share cancel out of it, which makes it much tighter than comparing two unpaired
means. The spread over training seeds is reported beside it (one mean per evaluation run).
"""

from __future__ import annotations

import glob
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusiondrive.errors import UserError
from fusiondrive.eval.metrics import EPISODE_OUTCOMES, ordered_roads
from fusiondrive.eval.registry import EPISODE_LABELS, EPISODE_METRICS, ordered_settings
from fusiondrive.eval.report import collect_inputs
from fusiondrive.eval.tables import display_name

METRICS = EPISODE_METRICS  # success (0/1), cost, reward
Z_95 = 1.959964  # two-sided 95% normal quantile


@dataclass(frozen=True)
class Side:
    """One method's episodes of one setting: ``runs[run][scenario_seed] = episode``, a run being
    a training seed and, for an ensemble, the members that acted (``run_key``)."""

    method: str
    setting: str
    runs: dict[Any, dict[int, dict[str, Any]]]
    env_config: Any
    density_factor: Any


@dataclass(frozen=True)
class MetricGap:
    metric: str
    mean_a: float
    mean_b: float
    gap: float  # mean over scenarios of a_s - b_s
    standard_error: float
    per_run_a: list[float]  # one mean per training seed of A
    per_run_b: list[float]

    @property
    def ci95(self) -> tuple[float, float]:
        return self.gap - Z_95 * self.standard_error, self.gap + Z_95 * self.standard_error


@dataclass(frozen=True)
class Comparison:
    method_a: str
    method_b: str
    setting: str
    scenarios: int
    seed_range: tuple[int, int]
    gaps: list[MetricGap]


def load_evaluations(spec: str, option: str) -> list[dict[str, Any]]:
    """The evaluations named by a comma-separated list of evaluation files, quoted glob patterns
    or directories (searched the way `fusiondrive report` searches its inputs)."""
    items: list[str] = []
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        if any(ch in item for ch in "*?["):
            matched = sorted(glob.glob(item))
            if not matched:
                raise UserError(f"{option}: the pattern {item!r} matches no file")
            items.extend(matched)
        else:
            items.append(item)
    evaluations, _ = collect_inputs(items, command=f"compare {option}")
    if not evaluations:
        raise UserError(f"{option} names no evaluation file")
    return evaluations


def run_key(config: dict[str, Any]) -> tuple[Any, tuple[int, ...] | None]:
    """What makes two evaluations two runs: the training seed, and an ensemble's acting members
    (``evaluate --members``), so members of one ensemble compare as separate runs."""
    members = config.get("members")
    return config.get("training_seed"), None if members is None else tuple(int(m) for m in members)


def _describe(key: tuple[Any, tuple[int, ...] | None]) -> str:
    seed, members = key
    return f"training seed {seed}" + ("" if members is None else f" (members {list(members)})")


def driven_config(env_config: Any) -> Any:
    """What an evaluation's env config says of the driving: everything but the observation
    modalities, which change no dynamics (methods observing different sensors, or a policy that
    reads an extra observation, ``Policy.extra_modalities``, drive the same scenarios)."""
    if not isinstance(env_config, dict):
        return env_config
    return {k: v for k, v in env_config.items() if k != "modalities"}


def load_sides(evaluations: list[dict[str, Any]], option: str, label: str | None = None) -> dict[str, Side]:
    """One method's evaluations, grouped by setting; episodes of one training seed may be split
    over several files (seed ranges), but a scenario seed may appear once per run."""
    methods = sorted({str(e["config"].get("method")) for e in evaluations})
    if len(methods) != 1:
        raise UserError(f"{option} mixes methods {methods}; give one method's evaluation files")
    sides: dict[str, Side] = {}
    sources: dict[tuple[str, Any, int], str] = {}  # (setting, run key, scenario seed) -> file
    for evaluation in evaluations:
        config = evaluation["config"]
        setting = str(config["setting"])
        driven = driven_config(config.get("env_config"))
        side = sides.setdefault(
            setting,
            Side(label or methods[0], setting, {}, driven, config.get("density_factor")),
        )
        if driven != side.env_config or config.get("density_factor") != side.density_factor:
            raise UserError(
                f"{option}: {evaluation['path']} was evaluated with another env config than the other "
                f"{setting} files; compare evaluations of one env config"
            )
        this_run = run_key(config)
        run = side.runs.setdefault(this_run, {})
        for episode in evaluation["episodes"]:
            key = (setting, this_run, int(episode["seed"]))
            if key in sources:
                raise UserError(
                    f"{option}: scenario seed {key[2]} of {_describe(key[1])} ({setting}) is in both "
                    f"{sources[key]} and {evaluation['path']}; give each episode once"
                )
            sources[key] = evaluation["path"]
            run[int(episode["seed"])] = episode
    return sides


def _values(side: Side, seeds: list[int], metric: str) -> np.ndarray:
    """[training seeds, scenarios] of one metric (success as 0/1)."""
    return np.array([[float(run[s][metric]) for s in seeds] for run in side.runs.values()], np.float64)


def compare_sides(a: Side, b: Side, shared_seeds: bool = False) -> Comparison:
    """``shared_seeds``: pair on the scenario seeds every run of both sides has (e.g. 60 episodes
    against the first 60 of 180) instead of refusing runs whose seeds differ."""
    if a.env_config != b.env_config or a.density_factor != b.density_factor:
        raise UserError(
            f"{a.method} and {b.method} were evaluated with different env configs in {a.setting}; "
            "a paired comparison needs one env config and one cost"
        )
    # A list, not a dict keyed by name: both sides may be runs of one method and training seed
    # (two presets, or a run with and without an acting setting).
    seed_sets = [
        (f"{side.method} training seed {k}", set(run)) for side in (a, b) for k, run in side.runs.items()
    ]
    common = set.intersection(*(seeds for _, seeds in seed_sets))
    for name, seeds in seed_sets:
        extra = sorted(seeds - common)
        if extra and not shared_seeds:
            raise UserError(
                f"{name} ({a.setting}) has scenario seeds the others lack ({extra[0]}..., "
                f"{len(extra)} in all); evaluate every run on the same seeds, or pass --shared-seeds "
                "to pair on the seeds all of them have"
            )
    seeds = sorted(common)
    if len(seeds) < 2:
        raise UserError(f"{a.setting}: at least 2 shared scenario seeds are needed, got {len(seeds)}")
    gaps = []
    for metric in METRICS:
        values_a, values_b = _values(a, seeds, metric), _values(b, seeds, metric)
        diff = values_a.mean(0) - values_b.mean(0)
        gaps.append(
            MetricGap(
                metric=metric,
                mean_a=float(values_a.mean()),
                mean_b=float(values_b.mean()),
                gap=float(diff.mean()),
                standard_error=float(diff.std(ddof=1) / math.sqrt(len(seeds))),
                per_run_a=[float(v) for v in values_a.mean(1)],
                per_run_b=[float(v) for v in values_b.mean(1)],
            )
        )
    return Comparison(a.method, b.method, a.setting, len(seeds), (seeds[0], seeds[-1]), gaps)


def compare(
    method_spec: str,
    against_spec: str,
    labels: tuple[str, str] | None = None,
    shared_seeds: bool = False,
) -> list[Comparison]:
    """Every setting both sides were evaluated in, in the paper's order; ``labels`` name A and B
    (default: their methods, e.g. when both are `fusion` runs of two presets); ``shared_seeds``:
    see ``compare_sides``."""
    sides_a = load_sides(load_evaluations(method_spec, "--method"), "--method", labels[0] if labels else None)
    sides_b = load_sides(
        load_evaluations(against_spec, "--against"), "--against", labels[1] if labels else None
    )
    shared = [s for s in sides_a if s in sides_b]
    if not shared:
        raise UserError(
            f"no setting in common: --method has {sorted(sides_a)}, --against has {sorted(sides_b)}"
        )
    return [compare_sides(sides_a[s], sides_b[s], shared_seeds) for s in ordered_settings(shared)]


def _runs(values: list[float]) -> str:
    return " / ".join(f"{v:.2f}" for v in values)


def format_comparisons(comparisons: list[Comparison]) -> str:
    """Markdown: one row per setting and metric."""
    first = comparisons[0]
    lines = [
        f"A = {first.method_a}, B = {first.method_b}; gap = mean over scenario seeds of "
        "(A's outcome averaged over its runs) - (B's); SE over scenarios, for these trained models.",
        "",
        "| setting | scenarios | metric | A | B | gap A - B | SE | 95% CI | A per run | B per run |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in comparisons:
        for g in c.gaps:
            low, high = g.ci95
            lines.append(
                f"| {c.setting} | {c.scenarios} ({c.seed_range[0]}..{c.seed_range[1]}) | {g.metric} | "
                f"{g.mean_a:.3f} | {g.mean_b:.3f} | {g.gap:+.3f} | {g.standard_error:.3f} | "
                f"[{low:+.3f}, {high:+.3f}] | {_runs(g.per_run_a)} | {_runs(g.per_run_b)} |"
            )
    return "\n".join(lines)


# ============================================================================================
# paired comparisons from a registry's episodes.jsonl (the study report)


def sides_from_registry(entries: list[dict[str, Any]]) -> dict[tuple[str, str], Side]:
    """A registry's per-episode outcomes (``registry.episode_rows``) as one ``Side`` per (method,
    study setting): each row is a run (its training seed; an ensemble's single row is one run).
    The env config compared is the one the rows record: evaluate setting, traffic density,
    density factor, roads and horizon."""
    sides: dict[tuple[str, str], Side] = {}
    for entry in entries:
        env = (entry["evaluate_setting"], entry["traffic_density"], tuple(entry["roads"]), entry["horizon"])
        key = (entry["method"], entry["setting"])
        side = sides.setdefault(key, Side(*key, {}, env, entry["density_factor"]))
        if side.env_config != env or side.density_factor != entry["density_factor"]:
            continue  # a second env config under one setting name: not comparable, keep the first
        run = side.runs.setdefault((entry["training_seed"], None), {})
        labels = [label for label in EPISODE_LABELS if label in entry]  # older entries have none
        for i, seed in enumerate(entry["seeds"]):
            run[int(seed)] = {name: entry[name][i] for name in (*METRICS, *labels)}
    return sides


def _cell(gap: MetricGap, digits: int) -> str:
    means = f"{gap.mean_a:.{digits}f} / {gap.mean_b:.{digits}f}"
    return f"{means} | {gap.gap:+.{digits}f} ± {gap.standard_error:.{digits}f}"


def paired_section(entries: list[dict[str, Any]], reference: str, others: list[str]) -> list[str]:
    """Markdown lines: ``reference`` against each of ``others`` in every setting both were
    evaluated in, paired by scenario seed (``compare_sides``): success and cost of each, the gap
    and its standard error over scenarios. A pair whose runs do not share their scenario seeds
    is left out with the reason."""
    sides = sides_from_registry(entries)
    settings = ordered_settings(s for m, s in sides if m == reference)
    lines: list[str] = []
    for setting in settings:
        rows, skipped = [], []
        for other in others:
            if (other, setting) not in sides:
                continue
            try:
                comparison = compare_sides(sides[(reference, setting)], sides[(other, setting)])
            except UserError as err:
                skipped.append(f"{display_name(other)}: {err}")
                continue
            gaps = {g.metric: g for g in comparison.gaps}
            rows.append(
                f"| {display_name(other)} | {len(comparison.gaps[0].per_run_b)} | {comparison.scenarios} "
                f"| {_cell(gaps['success'], 3)} | {_cell(gaps['cost'], 2)} |"
            )
        if not rows and not skipped:
            continue
        lines += [
            f"### {setting}",
            "",
            f"| B | runs of B | scenarios | success {display_name(reference)} / B | success gap ± SE "
            f"| cost {display_name(reference)} / B | cost gap ± SE |",
            "|---|---|---|---|---|---|---|",
            *rows,
            "",
            *(f"Not paired: {reason}" for reason in skipped),
        ]
        if skipped:
            lines.append("")
    return lines


def outcome_section(entries: list[dict[str, Any]], methods: list[str]) -> list[str]:
    """Markdown lines: per setting, how each of ``methods``' episodes ended (``EPISODE_OUTCOMES``,
    pooled over its runs) with the share that drove over the speed limit at some step, then per
    road the shares of success, collision and leaving the road: where a method loses, and to
    what. A method whose registry entries predate these labels is named instead."""
    sides = sides_from_registry(entries)
    settings = ordered_settings(s for _, s in sides)
    lines: list[str] = []
    for setting in settings:
        pooled = {
            m: [e for run in sides[(m, setting)].runs.values() for e in run.values()]
            for m in methods
            if (m, setting) in sides
        }
        unlabeled = [m for m, episodes in pooled.items() if any("outcome" not in e for e in episodes)]
        pooled = {m: episodes for m, episodes in pooled.items() if m not in unlabeled and episodes}
        if not pooled and not unlabeled:
            continue
        lines += [f"### {setting}", ""]
        if pooled:
            kinds = " | ".join(EPISODE_OUTCOMES)
            lines += [
                f"| method | runs | episodes | {kinds} | over the limit |",
                "|---|---|---|" + "---|" * (len(EPISODE_OUTCOMES) + 1),
            ]
            for m, episodes in pooled.items():
                n = len(episodes)
                shares = " | ".join(
                    f"{sum(e['outcome'] == kind for e in episodes) / n:.3f}" for kind in EPISODE_OUTCOMES
                )
                speeding = sum(e["overspeed_steps"] > 0 for e in episodes) / n
                runs = len(sides[(m, setting)].runs)
                lines.append(f"| {display_name(m)} | {runs} | {n} | {shares} | {speeding:.3f} |")
            roads = ordered_roads({e["road"] for episodes in pooled.values() for e in episodes})
            lines += [
                "",
                "Per road: success / collision / out of road, shares of that road's episodes.",
                "",
                "| method | " + " | ".join(roads) + " |",
                "|---|" + "---|" * len(roads),
            ]
            for m, episodes in pooled.items():
                cells = []
                for road in roads:
                    here = [e["outcome"] for e in episodes if e["road"] == road]
                    cells.append(
                        " / ".join(f"{here.count(k) / len(here):.2f}" for k in EPISODE_OUTCOMES[:3])
                        if here
                        else "-"
                    )
                lines.append(f"| {display_name(m)} | " + " | ".join(cells) + " |")
            lines.append("")
        if unlabeled:
            names = ", ".join(display_name(m) for m in unlabeled)
            lines += [f"Not counted (their entries predate per-episode outcomes): {names}.", ""]
    return lines
