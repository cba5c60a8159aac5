"""`study import`: a results registry from evaluations run by hand, and the report built from it."""

from __future__ import annotations

import json

import pytest

from fusiondrive.errors import UserError
from fusiondrive.eval.registry import RESULTS_JSONL, build_study_report, read_jsonl
from fusiondrive.pipeline import import_evaluations
from tests.eval.test_evaluate import run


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
