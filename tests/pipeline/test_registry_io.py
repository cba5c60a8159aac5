"""The registry: rows give the tables' cells, and `study import` builds one from evaluations run
by hand, and the report from it."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from fusiondrive.errors import UserError
from fusiondrive.eval.metrics import EpisodeRecord, aggregate, combine_seeds
from fusiondrive.eval.registry import (
    RESULTS_JSONL,
    build_study_report,
    combine_rows,
    read_jsonl,
    registry_csv,
    registry_row,
)
from fusiondrive.pipeline import import_evaluations
from tests.eval.test_evaluate import run


def _records(seed_offset: int, n: int) -> list[EpisodeRecord]:
    rng = np.random.default_rng(seed_offset)
    roads = ("straight", "curve", "roundabout")
    out = []
    for i in range(n):
        length = int(rng.integers(5, 40))
        out.append(
            EpisodeRecord(
                seed=1_000_000 + i,
                road=roads[i % 3],
                reward=float(rng.normal(10, 3)),
                cost=float(rng.uniform(0, 2)),
                cost_collision=0.0,
                cost_out_of_road=0.0,
                cost_overspeed=0.0,
                length=length,
                success=bool(rng.random() < 0.5),
                arrival=bool(rng.random() < 0.6),
                collision=bool(rng.random() < 0.3),
                out_of_road=bool(rng.random() < 0.2),
                overspeed_steps=int(rng.integers(0, length)),
                timeout=False,
            )
        )
    return out


def _evaluation(records, seed):
    return {
        "config": {
            "method": "bc-safe",
            "training_seed": seed,
            "setting": "policy-mismatch",
            "traffic_density": 0.15,
            "roads": ["straight", "curve", "roundabout"],
            "seeds": [r.seed for r in records],
            "horizon": 1000,
        },
        "aggregates": aggregate(records, 1000),
    }


@pytest.mark.parametrize("seeds", [1, 3])
def test_registry_rows_give_the_same_cells_as_pooling_the_episodes(seeds):
    per_seed = [_records(s, 7 + 2 * s) for s in range(seeds)]  # unequal episode counts per seed
    rows = [registry_row(_evaluation(r, s), "policy-mismatch", {}) for s, r in enumerate(per_seed)]
    from_rows = combine_rows(rows)
    from_episodes = combine_seeds(per_seed, 1000)
    for key in ("reward", "cost", "success_rate"):
        assert from_rows[key]["mean"] == pytest.approx(from_episodes[key]["mean"])
        assert from_rows[key]["std"] == pytest.approx(from_episodes[key]["std"])
    assert from_rows["std_over"] == from_episodes["std_over"]
    for road, metrics in from_episodes["safety_per_road"].items():
        for name, value in metrics.items():
            assert from_rows["safety_per_road"][road][name] == pytest.approx(value)
    csv_text = registry_csv(rows)
    assert "roundabout.AR" in csv_text.splitlines()[0] and len(csv_text.splitlines()) == seeds + 1


def test_imported_evaluations_fill_the_registry_and_the_tables(tmp_path):
    evals = tmp_path / "evals"
    for setting in ("policy-mismatch", "dynamics-mismatch"):
        run(tmp_path, setting=setting, out=evals / f"{setting}.json")
    (evals / "notes.txt").write_text("not an evaluation")  # ignored: only *.json is read
    assert import_evaluations([str(evals)], tmp_path / "registry") == 2
    rows = read_jsonl(tmp_path / "registry" / RESULTS_JSONL)
    assert sorted(r["setting"] for r in rows) == ["dynamics-mismatch", "policy-mismatch"]
    assert all(r["method"] == "fake-algo" and r["episodes"] == 6 and r["training_seed"] == 3 for r in rows)
    study = json.loads((tmp_path / "registry" / "study.json").read_text())
    assert any(c.startswith("fusiondrive evaluate") for c in study["commands"])
    docs = tmp_path / "docs" / "results.md"
    docs.parent.mkdir()
    build_study_report(tmp_path / "registry", tmp_path / "report", docs=docs)
    text = docs.read_text()
    assert "Table I form" in text and "fusiondrive study import" in text
    # Importing again into the same registry replaces it; it never writes into other directories.
    assert import_evaluations([str(evals / "policy-mismatch.json")], tmp_path / "registry") == 1
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("mine")
    with pytest.raises(UserError, match="not an imported registry"):
        import_evaluations([str(evals)], tmp_path / "other")
    assert (tmp_path / "other" / "keep.txt").read_text() == "mine"
    with pytest.raises(UserError, match="does not exist"):
        import_evaluations([str(tmp_path / "missing.json")], tmp_path / "new")


def test_a_study_directory_contributes_its_rows_as_they_are(tmp_path):
    """Hand-run evaluations beside a finished study's rows, in one registry (e.g. a preset
    trained outside the study against the study's baselines)."""
    from fusiondrive.eval.registry import STUDY_FILE

    evals = tmp_path / "evals"
    for setting in ("policy-mismatch", "dynamics-mismatch"):
        run(tmp_path, setting=setting, out=evals / f"{setting}.json")
    study = tmp_path / "study"
    import_evaluations([str(evals)], study)
    rows = read_jsonl(study / RESULTS_JSONL)
    for row in rows:  # as if a study had measured another method with these rows
        row["method"] = "baseline"
    (study / RESULTS_JSONL).write_text("".join(json.dumps(r) + "\n" for r in rows))
    combined = tmp_path / "combined"
    assert import_evaluations([str(evals), str(study)], combined) == 4
    merged = read_jsonl(combined / RESULTS_JSONL)
    assert sorted(r["method"] for r in merged) == ["baseline", "baseline", "fake-algo", "fake-algo"]
    kept = [r for r in merged if r["method"] == "baseline"]
    assert kept == rows  # provenance included, untouched
    commands = json.loads((combined / STUDY_FILE).read_text())["commands"]
    assert any(c.endswith(f"--out {study}") for c in commands)  # the study's own commands come along
    assert commands[-1].endswith(f"--out {combined}")
    # The same (method, seed, setting) twice is refused; --methods selects the study's rows.
    duplicate = f"two rows for baseline seed 3 policy-mismatch: study {study} and study"
    with pytest.raises(UserError, match=duplicate):
        import_evaluations([str(evals), str(tmp_path / "study"), str(combined)], tmp_path / "dup")
    assert not (tmp_path / "dup").exists()
    assert import_evaluations([str(evals), str(combined)], tmp_path / "picked", methods=["baseline"]) == 4
    with pytest.raises(UserError, match="no study among the inputs has rows of gsa"):
        import_evaluations([str(evals), str(combined)], tmp_path / "none", methods=["gsa"])
    with pytest.raises(UserError, match="--methods selects rows of study directories"):
        import_evaluations([str(evals)], tmp_path / "none", methods=["baseline"])
    with pytest.raises(UserError, match="is --out itself"):
        import_evaluations([str(combined)], combined)


def test_method_from_run_names_rows_after_their_run_directory(tmp_path):
    from fusiondrive.eval.evaluate import load_evaluation

    path = tmp_path / "evals" / "pm.json"
    run(tmp_path, out=path)
    evaluation = load_evaluation(path)
    evaluation["config"]["run_dir"] = str(tmp_path / "runs" / "B-tokens")  # as a real run records it
    path.write_text(json.dumps(evaluation))
    seeded = tmp_path / "evals" / "seeded.json"
    evaluation["config"]["run_dir"] = str(tmp_path / "runs" / "cpu-s3")  # training seed 3: pooled as cpu
    seeded.write_text(json.dumps(evaluation))
    import_evaluations([str(path), str(seeded)], tmp_path / "ladder", method_from_run=True)
    rows = read_jsonl(tmp_path / "ladder" / RESULTS_JSONL)
    assert sorted(r["method"] for r in rows) == ["B-tokens", "cpu"]
    assert all(r["algorithm"] == "fake-algo" for r in rows)


def test_report_docs_replaces_only_a_generated_page(tmp_path):
    evals = tmp_path / "evals"
    run(tmp_path, setting="policy-mismatch", out=evals / "pm.json")
    import_evaluations([str(evals)], tmp_path / "registry")
    handwritten = tmp_path / "notes.md"
    handwritten.write_text("# my notes\n")
    with pytest.raises(UserError, match="was not generated by `fusiondrive report`"):
        build_study_report(tmp_path / "registry", tmp_path / "report", docs=handwritten)
    assert handwritten.read_text() == "# my notes\n"
    assert not (tmp_path / "report").exists()  # refused before any work
    generated = tmp_path / "results.md"
    build_study_report(tmp_path / "registry", tmp_path / "report", docs=generated)
    build_study_report(tmp_path / "registry", tmp_path / "report", docs=generated)  # its own page: replaced
    assert "Table I form" in generated.read_text()


def test_the_study_report_shows_whether_each_constraint_binds(tmp_path):
    from fusiondrive.eval import plots
    from fusiondrive.eval.registry import _constraint_section, constraint_trace

    run_dir = tmp_path / "runs" / "bcq-lag-seed0"
    run_dir.mkdir(parents=True)
    rows = [
        {"step": s, "q_cost": 0.05 + 0.01 * s, "cost_threshold": 0.1, "lagrangian": 0.2 * s, "loss": 1.0}
        for s in range(1, 6)
    ]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    unconstrained = tmp_path / "runs" / "bc-safe-seed0"
    unconstrained.mkdir()
    (unconstrained / "metrics.jsonl").write_text(json.dumps({"step": 1, "loss": 0.3}) + "\n")
    traces = constraint_trace("bcq-lag", 0, run_dir / "metrics.jsonl")
    assert constraint_trace("bc-safe", 0, unconstrained / "metrics.jsonl") == []
    assert constraint_trace("cpq", 0, tmp_path / "runs" / "gone" / "metrics.jsonl") == []
    assert len(traces) == 5 and "loss" not in traces[0]  # only the constraint's fields
    lines = _constraint_section(list(reversed(traces)), tmp_path, plots)  # order does not matter
    table = [line for line in lines if line.startswith("| BCQ-Lag")]
    assert table == ["| BCQ-Lag | 0 | 5 | 0.100 | 0.100 | 1.000 | met |"]
    assert not any(line.startswith("| BC-Safe") for line in lines)
    assert (tmp_path / "constraint_curves.png").is_file()


ABSOLUTE_PATH = re.compile(r"(?:^|[\s=`(])/[\w.-]+/")


def test_commands_are_recorded_and_shown_without_this_machines_directories(tmp_path):
    """A study inside a repository records its commands relative to the repository; its
    generated page shows them so, and shows an older record's absolute paths relative too."""
    repo = tmp_path / "checkout"
    (repo / ".git").mkdir(parents=True)  # a work tree, as far as the registry can tell
    outside = tmp_path / "exp" / "evals"
    run(tmp_path, out=outside / "policy-mismatch.json")
    study = repo / "studies" / "mine"
    import_evaluations([str(outside)], study)
    commands = json.loads((study / "study.json").read_text())["commands"]
    assert commands[-1] == "fusiondrive study import ../exp/evals --out studies/mine"
    assert not any(ABSOLUTE_PATH.search(c) for c in commands), commands
    # A record from before: the study run from another checkout, by absolute paths.
    record = json.loads((study / "study.json").read_text())
    record["commands"] += [f"fusiondrive study run quick --out {study}", "fusiondrive collect --out=/data/x"]
    (study / "study.json").write_text(json.dumps(record))
    docs = repo / "docs" / "results.md"
    build_study_report(study, study / "report", docs=docs)
    for page in (docs, study / "report" / "index.md"):
        text = page.read_text()
        produced_by = text.split("```")[1]
        assert "fusiondrive study run quick --out studies/mine" in produced_by
        assert f"fusiondrive report {study.relative_to(repo)}" in produced_by
        assert "--out=" in produced_by and not ABSOLUTE_PATH.search(text), produced_by


def test_outside_a_repository_the_page_is_relative_to_the_study_directory(tmp_path):
    evals = tmp_path / "evals"
    run(tmp_path, out=evals / "policy-mismatch.json")
    study = tmp_path / "study"
    import_evaluations([str(evals)], study)
    # Outside a repository the record keeps the paths as given; the page does not show them.
    assert json.loads((study / "study.json").read_text())["commands"][-1].endswith(f"--out {study}")
    index = build_study_report(study, study / "report")
    produced_by = index.read_text().split("```")[1]
    assert "fusiondrive study import ../evals --out ." in produced_by
    assert str(tmp_path) not in index.read_text()


def test_a_rows_dataset_size_is_read_from_the_datasets_manifest(tmp_path):
    from fusiondrive.data import schema
    from fusiondrive.pipeline.registry_io import manifest_episodes

    data = tmp_path / "data"
    data.mkdir()
    manifest = {"format": schema.FORMAT_NAME, "schema_version": schema.SCHEMA_VERSION, "num_episodes": 7}
    (data / schema.MANIFEST_NAME).write_text(json.dumps(manifest))
    assert manifest_episodes(data) == 7
    # a dataset that is not there to read (a clone without it, an evaluation naming none): no size
    assert manifest_episodes(tmp_path / "gone") is None and manifest_episodes(None) is None
