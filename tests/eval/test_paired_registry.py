"""Per-episode outcomes in the registry (episodes.jsonl) and the study report's paired section:
the same gaps as `fusiondrive compare` on the evaluation files, kept when those files are gone."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from fusiondrive.eval.compare import (
    compare,
    compare_sides,
    outcome_section,
    paired_section,
    sides_from_registry,
)
from fusiondrive.eval.registry import (
    EPISODES_JSONL,
    build_study_report,
    episode_rows,
    read_jsonl,
    write_registry,
)
from fusiondrive.pipeline import import_evaluations
from tests.eval.test_compare import _write
from tests.eval.test_evaluate import fake_target, run

SEEDS = list(range(1_000_000, 1_000_030))


def _row(path, method, seed, setting="policy-mismatch"):
    """The registry columns episodes.jsonl keeps, for an evaluation file written by ``_write``."""
    return {
        "method": method,
        "training_seed": seed,
        "setting": setting,
        "evaluate_setting": setting,
        "density_factor": 1.0,
        "traffic_density": 0.1,
        "roads": ["straight"],
        "horizon": 100,
        "eval_file": str(path),
    }


@pytest.fixture()
def two_methods(tmp_path):
    rng = np.random.default_rng(3)
    fusion = rng.random((3, len(SEEDS))) < 0.85
    expert = rng.random(len(SEEDS)) < 0.7
    expert_cost = rng.random(len(SEEDS))
    rows = []
    for k in range(3):
        path = _write(tmp_path / f"fusion-{k}.json", "fusion", k, "policy-mismatch", SEEDS, fusion[k])
        rows.append(_row(path, "fusion", k))
    path = _write(
        tmp_path / "expert.json", "expert:cautious", None, "policy-mismatch", SEEDS, expert, expert_cost
    )
    rows.append(_row(path, "expert:cautious", None))
    return rows, fusion, expert, expert_cost


def test_episode_rows_hold_every_episode_and_pair_like_compare(two_methods, tmp_path):
    rows, fusion, expert, expert_cost = two_methods
    entries = episode_rows(rows)
    assert [e["seeds"] for e in entries] == [SEEDS] * 4
    assert entries[0]["success"] == [int(v) for v in fusion[0]] and entries[3]["cost"] == pytest.approx(
        expert_cost
    )
    sides = sides_from_registry(entries)
    from_registry = compare_sides(
        sides[("fusion", "policy-mismatch")], sides[("expert:cautious", "policy-mismatch")]
    )
    (from_files,) = compare(f"{tmp_path}/fusion-*.json", str(tmp_path / "expert.json"))
    for mine, theirs in zip(from_registry.gaps, from_files.gaps, strict=True):
        assert mine.gap == pytest.approx(theirs.gap) and mine.standard_error == pytest.approx(
            theirs.standard_error
        )
    diff = fusion.mean(0) - expert
    assert from_registry.gaps[0].gap == pytest.approx(diff.mean())
    assert from_registry.gaps[0].standard_error == pytest.approx(diff.std(ddof=1) / math.sqrt(len(SEEDS)))
    text = "\n".join(paired_section(entries, "fusion", ["expert:cautious"]))
    assert f"| Expert Policy (cautious) | 1 | {len(SEEDS)} |" in text
    assert f"{diff.mean():+.3f} ± {diff.std(ddof=1) / math.sqrt(len(SEEDS)):.3f}" in text


def test_the_outcome_section_counts_how_each_episode_ended_per_road(tmp_path):
    # Two runs of one method, six scenarios on two roads: each (run, scenario) ends in a known way.
    ends = {
        0: ["success", "collision", "out of road", "success", "timeout", "no arrival"],
        1: ["success", "success", "collision", "collision", "success", "out of road"],
    }
    roads = ["curve", "curve", "curve", "roundabout", "roundabout", "roundabout"]
    flags = {
        "success": {},
        "collision": {"collision": True},
        "out of road": {"out_of_road": True},
        "timeout": {"timeout": True},
        "no arrival": {},
    }
    rows = []
    for k, kinds in ends.items():
        details = [
            {"road": road, "collision": False, "overspeed_steps": 3 * (k == 1 and i == 0), **flags[kind]}
            for i, (road, kind) in enumerate(zip(roads, kinds, strict=True))
        ]
        success = [kind == "success" for kind in kinds]
        path = _write(tmp_path / f"f{k}.json", "fusion", k, "stress", SEEDS[:6], success, details=details)
        rows.append(_row(path, "fusion", k, "stress"))
    entries = episode_rows(rows)
    assert entries[0]["outcome"] == ends[0] and entries[1]["road"] == roads
    lines = outcome_section(entries, ["fusion"])
    # 12 episodes: 5 successes, 3 collisions, 2 off the road, 1 timeout, 1 neither; 1 speeding.
    assert "| FUSION | 2 | 12 | 0.417 | 0.250 | 0.167 | 0.083 | 0.083 | 0.083 |" in lines
    # curve: 3 successes, 2 collisions, 1 off road of 6; roundabout: 2 / 1 / 1 of 6.
    assert "| FUSION | 0.50 / 0.33 / 0.17 | 0.33 / 0.17 / 0.17 |" in lines
    # Entries written before the labels existed are named, not counted as something else.
    old = [{k: v for k, v in e.items() if k not in ("road", "outcome", "overspeed_steps")} for e in entries]
    text = "\n".join(outcome_section(old, ["fusion"]))
    assert "Not counted (their entries predate per-episode outcomes): FUSION." in text
    assert "| 12 |" not in text


def test_a_pair_on_different_scenarios_is_named_not_paired(tmp_path):
    rows = [_row(_write(tmp_path / "a.json", "fusion", 0, "policy-mismatch", SEEDS, [1] * 30), "fusion", 0)]
    other = _write(
        tmp_path / "b.json",
        "bc-safe",
        0,
        "policy-mismatch",
        SEEDS[:20] + [5_000_000 + i for i in range(10)],
        [0] * 30,
    )
    rows.append(_row(other, "bc-safe", 0))
    text = "\n".join(paired_section(episode_rows(rows), "fusion", ["bc-safe"]))
    assert "Not paired: Safe BC:" in text and "scenario seeds the others lack" in text


def test_a_rebuilt_registry_keeps_the_episodes_of_rows_whose_files_are_gone(two_methods, tmp_path):
    rows, *_ = two_methods
    study = tmp_path / "study"
    study.mkdir()
    write_registry(study, rows)
    before = read_jsonl(study / EPISODES_JSONL)
    assert len(before) == 4
    (tmp_path / "fusion-1.json").unlink()  # a clone: the evaluation files are not there
    write_registry(study, rows)
    assert read_jsonl(study / EPISODES_JSONL) == before
    rows.append(_row(tmp_path / "never-written.json", "bc-safe", 0))
    write_registry(study, rows)  # a row with neither its file nor an earlier entry has none
    assert {(e["method"], e["training_seed"]) for e in read_jsonl(study / EPISODES_JSONL)} == {
        ("fusion", 0),
        ("fusion", 1),
        ("fusion", 2),
        ("expert:cautious", None),
    }


def test_the_study_report_pairs_fusion_with_every_other_method(tmp_path):
    evals = tmp_path / "evals"
    for method, seed in (("fusion", 0), ("fusion", 1), ("bc-safe", 0), ("dt", 0)):
        target = dataclasses.replace(fake_target(), method=method, training_seed=seed)
        run(tmp_path, target_info=target, episodes=8, out=evals / f"{method}-{seed}.json")
    registry = tmp_path / "registry"
    assert import_evaluations([str(evals)], registry) == 4
    entries = read_jsonl(registry / EPISODES_JSONL)
    assert sorted((e["method"], e["training_seed"], len(e["seeds"])) for e in entries) == [
        ("bc-safe", 0, 8),
        ("dt", 0, 8),
        ("fusion", 0, 8),
        ("fusion", 1, 8),
    ]
    text = build_study_report(registry, tmp_path / "report").read_text()
    section = text.split("## FUSION against every other method, paired by scenario")[1].split("\n## ")[0]
    # The fake policy drives every run alike, so every gap is exactly zero.
    assert "| Safe BC | 1 | 8 |" in section and "+0.000 ± 0.000" in section
    assert section.count("| DT | 1 | 8 |") == 1  # in both tables' method orders, listed once
    ended = text.split("## How the episodes ended, per setting and road")[1].split("\n## ")[0]
    assert "| FUSION | 2 | 16 |" in ended and "| Safe BC | 1 | 8 |" in ended
    # An import of that registry, once the evaluation files are gone, still carries the episodes.
    for path in evals.glob("*.json"):
        path.unlink()
    assert import_evaluations([str(registry)], tmp_path / "again") == 4
    assert read_jsonl(tmp_path / "again" / EPISODES_JSONL) == entries
    (registry / EPISODES_JSONL).unlink()  # a registry written before episodes.jsonl existed
    text = build_study_report(registry, tmp_path / "report").read_text()
    assert "No per-episode outcomes in this registry" in text
    json.loads((registry / "study.json").read_text())  # the registry itself is untouched
