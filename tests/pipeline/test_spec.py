"""Study specs: every mistake is one line before any job runs; budgets resolve per method."""

from __future__ import annotations

import pytest
import yaml

from fusiondrive.cli import main
from fusiondrive.errors import UserError
from fusiondrive.pipeline import load_spec, make_plan, parse_spec
from fusiondrive.pipeline.spec import TEST_SEED_START
from fusiondrive.spec import HIGH_DATA_SEED_START, VALIDATION_SEED_START
from tests.pipeline.helpers import spec_with


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"methods": ["bc-safe", "no-such-algo"]}, "unknown method 'no-such-algo'"),
        ({"methods": ["expert:sleepy"]}, "unknown expert 'expert:sleepy'"),
        ({"evaluate__settings": ["policy-mismatch", "rain"]}, "unknown setting 'rain'"),
        ({"evaluate__episodes": -2}, "evaluate.episodes must be an integer >= 1"),
        ({"seeds": [0, -1]}, "each training seed must be an integer >= 0"),
        ({"train__steps": -5}, "train.steps must be an integer >= 1"),
        ({"curves": {"checkpoints": -1}}, "curves.checkpoints must be an integer >= 0"),
        ({"dataset__episodes": 0}, "dataset.episodes must be an integer >= 1"),
        ({"seeds": [0, 0]}, "repeat a seed"),
        ({"evaluate__start_seed": 5}, "overlaps the data seeds"),
        ({"evaluate__start_seed": HIGH_DATA_SEED_START - 1}, "reach the data seeds of collection seeds 10"),
        (
            {"curves": {"checkpoints": 2, "episodes": 10, "start_seed": HIGH_DATA_SEED_START - 5}},
            "curves seeds 9999995..10000004 overlap the data seeds",
        ),
        (
            {"curves": {"checkpoints": 2, "episodes": 10, "start_seed": TEST_SEED_START + 1}},
            "curves seeds 1000001..1000010 overlap the test seeds 1000000..1000001",
        ),
        ({"train__methods": {"bc-safe": {"overrides": {"no_such_field": 1}}}}, "training config of bc-safe"),
        ({"bogus": 1}, "unknown key(s) ['bogus']"),
        (
            {"calibrate": {"methods": ["bc-safe"]}},
            "calibrate.methods names 'bc-safe', which is not a budget-conditioned learned method",
        ),
        (
            {"methods": ["dt"], "calibrate": {"methods": ["dt"]}},
            "names 'dt', which is not a budget-conditioned",  # a plain DT has no cost token
        ),
        (
            {"methods": ["fusion"], "calibrate": {"methods": ["fusion"], "start_seed": TEST_SEED_START}},
            "calibrate.start_seed 1000000 is below the validation range",
        ),
        (
            {"methods": ["fusion"], "calibrate": {"methods": ["fusion"], "budgets": [1]}},
            "calibrate.budgets must list at least two budgets >= 0",
        ),
        (
            {
                "methods": ["fusion"],
                "evaluate__start_seed": VALIDATION_SEED_START,
                "calibrate": {"methods": ["fusion"], "start_seed": VALIDATION_SEED_START + 1},
            },
            "calibrate seeds 2000001..2000020 overlap the test seeds 2000000..2000001",
        ),
        ({"train__methods": {"bc-safe": {"preset": "cpu"}}}, "unknown train.methods.bc-safe.preset 'cpu'"),
    ],
)
def test_bad_specs_are_refused_in_one_line_before_any_job(tmp_path, capsys, changes, message):
    spec_file = tmp_path / "spec.yaml"
    spec_file.write_text(yaml.safe_dump(spec_with(**changes)))
    out = tmp_path / "study"
    assert main(["study", "run", str(spec_file), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: study spec") and message in err, err
    assert err.count("\n") == 1  # one line
    assert not out.exists()  # nothing ran, not even a directory


def test_unknown_builtin_and_missing_file_are_one_line_errors(tmp_path):
    with pytest.raises(UserError, match="neither a built-in"):
        load_spec(str(tmp_path / "absent.yaml"))


def test_a_method_may_train_at_its_own_preset(tmp_path):
    spec = parse_spec(
        spec_with(methods=["fusion", "bc-safe"], train={"methods": {"fusion": {"preset": "cpu"}}})
    )
    assert spec.budgets["fusion"].preset == "cpu" and spec.budgets["bc-safe"].preset == "quick"
    assert spec.budgets["fusion"].config["lr_decay"] == "cosine"  # the cpu preset's own value
    plan = {j.id: j for j in make_plan(spec, tmp_path)}
    assert plan["train.fusion-seed0"].params["preset"] == "cpu"


def test_a_field_added_later_leaves_the_config_hash_alone_at_its_default(monkeypatch):
    """A finished study stays finished when an algorithm gains a switch listed in its
    ``added_fields``: the hash at the switch's default is the hash of the config without it, the
    one recorded before the switch existed; set to anything else it is part of the inputs."""
    import hashlib
    import json

    from fusiondrive.algos.fusion import FusionAlgorithm

    field = "speed_guard_margin_kph"  # stands in for a new field: None (off) at the quick preset
    monkeypatch.setattr(FusionAlgorithm, "added_fields", (field,))
    plain = parse_spec(spec_with(methods=["fusion"])).budgets["fusion"]
    before = {k: v for k, v in plain.config.items() if k != field}  # the config of the older code
    recorded = hashlib.sha256(
        json.dumps({"method": "fusion", "config": before}, sort_keys=True, default=str).encode()
    ).hexdigest()[:16]
    assert plain.config[field] is None and plain.config_hash == recorded
    changed = parse_spec(spec_with(methods=["fusion"], train__overrides={field: 2.0}))
    assert changed.budgets["fusion"].config_hash != recorded
    monkeypatch.setattr(FusionAlgorithm, "added_fields", ())
    assert parse_spec(spec_with(methods=["fusion"])).budgets["fusion"].config_hash != recorded


def test_a_changed_budget_changes_only_that_methods_config_hash():
    before = parse_spec(spec_with(methods=["bc-safe", "gsa"]))
    after = parse_spec(spec_with(methods=["bc-safe", "gsa"], train__methods={"gsa": {"steps": 9}}))
    assert before.budgets["bc-safe"].config_hash == after.budgets["bc-safe"].config_hash
    assert before.budgets["gsa"].config_hash != after.budgets["gsa"].config_hash
    assert after.budgets["gsa"].steps == 9


def test_an_experts_key_beside_a_method_list_adds_those_experts():
    listed = parse_spec(spec_with(methods=["bc-safe", "expert:normal"]))
    assert listed.experts == ("expert:normal",)  # a list alone names its own experts
    added = parse_spec(spec_with(methods=["bc-safe"], experts=["expert:cautious"]))
    assert added.methods == ("bc-safe",) and added.experts == ("expert:cautious",)
    both = parse_spec(
        spec_with(methods=["bc-safe", "expert:cautious"], experts=["expert:cautious", "expert:normal"])
    )
    assert both.experts == ("expert:cautious", "expert:normal")  # once each
    with pytest.raises(UserError, match="unknown expert 'expert:sleepy'"):
        parse_spec(spec_with(methods=["bc-safe"], experts=["expert:sleepy"]))
