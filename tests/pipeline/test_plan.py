"""The plan of a study: job ids, dependencies, shifted datasets, calibration order, the dry run."""

from __future__ import annotations

import pytest

from fusiondrive.cli import main
from fusiondrive.errors import UserError
from fusiondrive.pipeline import BUILTIN_SPECS, load_spec, make_plan, parse_spec
from fusiondrive.pipeline.spec import TEST_SEED_START
from fusiondrive.spec import VALIDATION_SEED_START
from tests.pipeline.helpers import spec_with


def test_builtin_specs_parse_and_plan(tmp_path):
    from fusiondrive.algos.registry import list_algorithms

    for name in BUILTIN_SPECS:
        spec = load_spec(name)
        assert spec.name == name
        jobs = make_plan(spec, tmp_path / name)
        trained = {j.params["method"] for j in jobs if j.kind == "train"}
        assert trained == set(list_algorithms())  # every registered algorithm, by default
        evaluated = {j.params["method"] for j in jobs if j.kind == "evaluate"}
        assert {"expert:cautious", "expert:normal"} <= evaluated
        for job in jobs:
            if job.kind == "evaluate":
                assert TEST_SEED_START <= job.params["start_seed"] < VALIDATION_SEED_START
            if job.kind == "curve":
                assert job.params["start_seed"] >= VALIDATION_SEED_START
    quick = load_spec("quick")
    assert quick.seeds == (0, 1, 2) and quick.episodes == 60 and quick.dataset["episodes"] == 720
    assert set(load_spec("paper").settings) == {
        "policy-mismatch",
        "dynamics-mismatch",
        "stress",
        "road-shift",
        "style-shift",
    }


def test_plan_ids_dependencies_and_shift_settings(tmp_path):
    spec = parse_spec(
        spec_with(
            evaluate__settings=["policy-mismatch", "stress", "road-shift", "style-shift"],
            curves={"methods": ["bc-safe"], "checkpoints": 2, "episodes": 3},
        )
    )
    jobs = {j.id: j for j in make_plan(spec, tmp_path)}
    assert {"collect.main", "collect.road-shift", "collect.style-shift"} <= set(jobs)
    road = jobs["collect.road-shift"].params["collection"]
    assert road["env_config"]["roads"] == ["straight", "curve", "ramp", "intersection"]
    style = jobs["collect.style-shift"].params["collection"]
    assert "cautious" not in style["level_mixture"]
    shifted = jobs["evaluate.bc-safe-seed1.road-shift"]
    assert shifted.deps == ("train.bc-safe-seed1-road-shift",)
    assert shifted.params["roads"] == ["t-junction", "roundabout"]  # the roads it never trained on
    assert shifted.params["density_factor"] == 1.0
    stress = jobs["evaluate.bc-safe-seed0.stress"]
    assert (stress.params["evaluate_setting"], stress.params["density_factor"]) == ("dynamics-mismatch", 2.0)
    assert jobs["evaluate.expert-normal.style-shift"].deps == ("collect.style-shift",)
    assert jobs["train.bc-safe-seed0"].params["checkpoints"] == [2, 4]
    assert jobs["curve.bc-safe-seed0.step2"].params["start_seed"] == VALIDATION_SEED_START


def test_calibrated_methods_are_evaluated_after_their_calibration_job(tmp_path):
    spec = parse_spec(
        spec_with(
            methods=["fusion", "cdt", "dt", "bc-safe", "expert:normal"],
            calibrate={"methods": "all", "budgets": [0, 1], "episodes": 4},
        )
    )
    assert spec.calibrate_methods == ("fusion", "cdt")  # "all": the budget-conditioned ones
    jobs = {j.id: j for j in make_plan(spec, tmp_path)}
    calibration = jobs["calibrate.fusion-seed1"]
    assert calibration.deps == ("train.fusion-seed1",)
    assert calibration.params["run_dir"] == jobs["train.fusion-seed1"].params["run_dir"]
    assert calibration.params["start_seed"] >= VALIDATION_SEED_START
    assert (calibration.params["budgets"], calibration.params["episodes"]) == ([0.0, 1.0], 4)
    assert jobs["evaluate.fusion-seed1.policy-mismatch"].deps == ("calibrate.fusion-seed1",)
    assert jobs["evaluate.cdt-seed0.policy-mismatch"].deps == ("calibrate.cdt-seed0",)
    assert jobs["evaluate.dt-seed0.policy-mismatch"].deps == ("train.dt-seed0",)
    assert jobs["evaluate.bc-safe-seed0.policy-mismatch"].deps == ("train.bc-safe-seed0",)
    assert not any(j.startswith("calibrate.dt") or j.startswith("calibrate.bc-safe") for j in jobs)


def test_an_ensemble_of_each_methods_seeds_is_one_more_evaluation_per_setting(tmp_path):
    from fusiondrive.pipeline.jobs import job_inputs

    spec = parse_spec(
        spec_with(
            methods=["cdt", "bc-safe", "expert:normal"],
            calibrate={"methods": ["cdt"], "budgets": [0, 1], "episodes": 4},
            ensembles={"methods": "all", "action": "mean"},
        )
    )
    assert (spec.ensemble_methods, spec.ensemble_actions) == (("cdt", "bc-safe"), ("mean",))
    jobs = {j.id: j for j in make_plan(spec, tmp_path)}
    # A rule other than the default (cautious) is named in the job, its output and its registry method.
    ensemble = jobs["evaluate.cdt-ensemble-mean.policy-mismatch"]
    assert ensemble.deps == ("calibrate.cdt-seed0", "calibrate.cdt-seed1")  # each member at its C0
    runs = [jobs[f"train.cdt-seed{s}"].params["run_dir"] for s in (0, 1)]
    assert ensemble.params["target"] == ",".join(runs) and ensemble.params["ensemble_action"] == "mean"
    assert ensemble.params["training_seed"] is None and ensemble.params["out"].endswith(
        "evals/cdt-ensemble-mean/policy-mismatch.json"
    )
    bc_deps = jobs["evaluate.bc-safe-ensemble-mean.policy-mismatch"].deps
    assert bc_deps == ("train.bc-safe-seed0", "train.bc-safe-seed1")
    # Its inputs hold every member's weights and C0, so retraining or recalibrating one reruns it.
    outputs = [{"checkpoint_fingerprint": f"w{i}", "cost_budget": i} for i in range(2)]
    states = {dep: {"output": output} for dep, output in zip(ensemble.deps, outputs, strict=True)}
    inputs = job_inputs(ensemble, states)
    assert (inputs["targets"], inputs["cost_budgets"]) == (["w0", "w1"], [0, 1])
    assert inputs["ensemble_action"] == "mean"
    plain = parse_spec(spec_with(methods=["cdt", "bc-safe"]))
    assert plain.ensemble_methods == () and not any("ensemble" in j.id for j in make_plan(plain, tmp_path))


def test_a_list_of_rules_evaluates_each_ensemble_once_per_rule_on_the_same_runs(tmp_path):
    from fusiondrive.pipeline.jobs import job_inputs

    both = {"methods": ["bc-safe"], "action": ["cautious", "mean"]}
    spec = parse_spec(spec_with(methods=["bc-safe"], ensembles=both))
    assert spec.ensemble_actions == ("cautious", "mean")
    jobs = {j.id: j for j in make_plan(spec, tmp_path)}
    cautious = jobs["evaluate.bc-safe-ensemble.policy-mismatch"]  # the default rule keeps the plain id
    mean = jobs["evaluate.bc-safe-ensemble-mean.policy-mismatch"]
    assert cautious.deps == mean.deps and cautious.params["target"] == mean.params["target"]
    assert (cautious.params["ensemble_action"], mean.params["ensemble_action"]) == ("cautious", "mean")
    assert cautious.params["out"] != mean.params["out"]
    states = {dep: {"output": {"checkpoint_fingerprint": dep}} for dep in cautious.deps}
    assert job_inputs(cautious, states) != job_inputs(mean, states)
    assert sum("ensemble" in job_id for job_id in jobs) == 2 * len(spec.settings)


@pytest.mark.parametrize(
    "ensembles, message",
    [
        ({"methods": ["fusion"]}, "not a learned method of this study"),
        ({"methods": ["bc-safe"], "action": "max"}, "ensembles.action must be one of"),
        ({"methods": ["bc-safe"], "action": ["mean", "max"]}, "ensembles.action must be one of"),
        ({"methods": ["bc-safe"], "action": []}, "at least one rule"),
        ({"methods": ["bc-safe"], "action": ["mean", "mean"]}, "names a rule twice"),
        ({"methods": ["bc-safe"], "rule": "mean"}, "unknown key"),
    ],
)
def test_a_bad_ensembles_section_is_a_one_line_error(ensembles, message):
    with pytest.raises(UserError, match=message):
        parse_spec(spec_with(ensembles=ensembles))
    with pytest.raises(UserError, match="needs >= 2 seeds"):
        parse_spec(spec_with(seeds=[0], ensembles={"methods": ["bc-safe"]}))


def test_dry_run_prints_the_plan_and_an_estimate(tmp_path, capsys):
    assert main(["study", "run", "paper", "--out", str(tmp_path / "p"), "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "curve.fusion-seed4.step100000" in printed
    assert "estimated wall time with 16 workers" in printed
    assert not (tmp_path / "p").exists()
