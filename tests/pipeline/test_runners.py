"""What the job runners do without a study around them: evaluation settings and refusals."""

from __future__ import annotations

from pathlib import Path

import pytest

from fusiondrive.errors import UserError
from fusiondrive.eval.evaluate import setting_env_config
from fusiondrive.pipeline import make_plan, parse_spec
from fusiondrive.pipeline.runners import run_evaluate
from fusiondrive.spec import CALIBRATION_FILE
from tests.eval.test_evaluate import run as run_fake_evaluation
from tests.pipeline.helpers import spec_with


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
        run_evaluate(job, {"threads": 1}, resume=False)
    assert (run / CALIBRATION_FILE).is_file()  # refused, nothing deleted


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
