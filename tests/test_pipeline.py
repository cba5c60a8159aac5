"""The study runner without a simulator: spec checks, the plan, the registry's numbers, styles."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from fusiondrive.cli import main
from fusiondrive.errors import UserError
from fusiondrive.eval.evaluate import setting_env_config
from fusiondrive.eval.metrics import EpisodeRecord, aggregate, combine_seeds
from fusiondrive.eval.registry import combine_rows, registry_csv, registry_row
from fusiondrive.pipeline import (
    BUILTIN_SPECS,
    TEST_SEED_START,
    VALIDATION_SEED_START,
    _run_evaluate,
    load_spec,
    make_plan,
    parse_spec,
)
from fusiondrive.spec import CALIBRATION_FILE
from tests.eval.test_evaluate import run as run_fake_evaluation

BASE = {
    "name": "t",
    "dataset": {"preset": "smoke"},
    "methods": ["bc-safe", "expert:normal"],
    "seeds": [0, 1],
    "train": {"preset": "quick", "steps": 4},
    "evaluate": {"settings": ["policy-mismatch"], "episodes": 2},
}


def spec_with(**changes):
    data = copy.deepcopy(BASE)
    for dotted, value in changes.items():
        target = data
        keys = dotted.split("__")
        for key in keys[:-1]:
            target = target.setdefault(key, {})
        target[keys[-1]] = value
    return data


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


def test_an_uncalibrated_budget_method_refuses_a_leftover_calibration(tmp_path):
    # Calibrated once, then taken out of calibrate.methods: its evaluations depend on the train
    # job again, and a calibration.json left in the run must not silently set their C0.
    calibrated = {
        j.id: j
        for j in make_plan(
            parse_spec(spec_with(methods=["fusion", "bc-safe"], calibrate={"methods": "all"})), tmp_path
        )
    }
    plain = {j.id: j for j in make_plan(parse_spec(spec_with(methods=["fusion", "bc-safe"])), tmp_path)}
    assert "uncalibrated" not in calibrated["evaluate.fusion-seed0.policy-mismatch"].params
    assert "uncalibrated" not in plain["evaluate.bc-safe-seed0.policy-mismatch"].params  # no C0 at all
    job = plain["evaluate.fusion-seed0.policy-mismatch"]
    assert job.params["uncalibrated"] is True and job.deps == ("train.fusion-seed0",)
    run = Path(job.params["target"])
    run.mkdir(parents=True)
    (run / CALIBRATION_FILE).write_text('{"cost_budget": 0.5}')
    with pytest.raises(UserError, match="left from an earlier calibration of fusion"):
        _run_evaluate(job, {"threads": 1}, resume=False)
    assert (run / CALIBRATION_FILE).is_file()  # refused, nothing deleted


def test_a_method_may_train_at_its_own_preset(tmp_path):
    spec = parse_spec(
        spec_with(methods=["fusion", "bc-safe"], train={"methods": {"fusion": {"preset": "cpu"}}})
    )
    assert spec.budgets["fusion"].preset == "cpu" and spec.budgets["bc-safe"].preset == "quick"
    assert spec.budgets["fusion"].config["lr_decay"] == "cosine"  # the cpu preset's own value
    plan = {j.id: j for j in make_plan(spec, tmp_path)}
    assert plan["train.fusion-seed0"].params["preset"] == "cpu"


def test_a_changed_budget_changes_only_that_methods_config_hash():
    before = parse_spec(spec_with(methods=["bc-safe", "gsa"]))
    after = parse_spec(spec_with(methods=["bc-safe", "gsa"], train__methods={"gsa": {"steps": 9}}))
    assert before.budgets["bc-safe"].config_hash == after.budgets["bc-safe"].config_hash
    assert before.budgets["gsa"].config_hash != after.budgets["gsa"].config_hash
    assert after.budgets["gsa"].steps == 9


def test_dry_run_prints_the_plan_and_an_estimate(tmp_path, capsys):
    assert main(["study", "run", "paper", "--out", str(tmp_path / "p"), "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "curve.fusion-seed4.step100000" in printed
    assert "estimated wall time with 16 workers" in printed
    assert not (tmp_path / "p").exists()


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


def test_every_method_has_its_own_style_and_fusion_stands_out():
    from fusiondrive.algos.registry import list_algorithms
    from fusiondrive.eval.plots import method_style

    methods = list(list_algorithms()) + ["expert:cautious", "expert:normal", "expert:aggressive"]
    assert len(methods) >= 16
    styles = {m: method_style(m) for m in methods}
    colours = [s["color"] for s in styles.values()]
    assert len(set(colours)) == len(colours)  # no colour shared (matplotlib's cycle repeats at 10)
    assert all(method_style(m) == styles[m] for m in methods)  # fixed, not positional
    widths = {m: s["linewidth"] for m, s in styles.items()}
    assert widths["fusion"] > max(w for m, w in widths.items() if m != "fusion")


def test_radar_with_16_methods_keeps_the_legend_off_the_axes(tmp_path):
    from fusiondrive.eval.plots import radar

    safety = {
        m: {road: {k: 0.5 for k in ("AR", "NS", "IT", "CF", "SL")} for road in ("straight", "curve")}
        for m in [f"method-{i}" for i in range(15)] + ["fusion"]
    }
    paths = radar(safety, "policy-mismatch", tmp_path / "radar")
    assert all(p.is_file() for p in paths)


def test_density_factor_scales_traffic_and_needs_dynamics_mismatch():
    base = {"roads": ["straight"], "traffic_density": 0.2, "traffic_style": "normal", "horizon": 100}
    assert setting_env_config(base, "dynamics-mismatch", None, 2.0)["traffic_density"] == pytest.approx(0.4)
    assert setting_env_config(base, "dynamics-mismatch", None)["traffic_density"] == pytest.approx(0.3)
    with pytest.raises(UserError, match="needs --setting dynamics-mismatch"):
        setting_env_config(base, "policy-mismatch", None, 2.0)
    with pytest.raises(UserError, match="positive"):
        setting_env_config(base, "dynamics-mismatch", None, -1.0)


def test_in_process_evaluation_gives_the_executors_records(tmp_path):
    pooled = run_fake_evaluation(tmp_path, episodes=7, out=tmp_path / "pool.json")
    inline = run_fake_evaluation(tmp_path, episodes=7, out=tmp_path / "inline.json", in_process=True)
    assert inline["episodes"] == pooled["episodes"]
    assert inline["aggregates"] == pooled["aggregates"]
    with pytest.raises(UserError, match="workers=1"):
        run_fake_evaluation(tmp_path, episodes=2, workers=2, in_process=True)
