"""`fusiondrive calibrate`: a run's default C0 chosen on validation seeds only, by a fixed rule."""

from __future__ import annotations

import dataclasses
import json

import pytest

from fusiondrive.errors import UserError
from fusiondrive.eval.calibrate import calibrate, choose_budget
from fusiondrive.spec import CALIBRATION_FILE, VALIDATION_SEED_START
from tests.eval.fakes import make_budget_policy, make_fake_env
from tests.eval.test_evaluate import fake_target


def row(budget, cost, success):
    return {"cost_budget": budget, "cost": cost, "success_rate": success}


def test_rule_prefers_success_within_kappa_then_lower_cost():
    rows = [row(0.0, 0.4, 0.85), row(0.5, 0.9, 0.90), row(1.0, 1.3, 0.95)]
    assert choose_budget(rows, 1.0)["cost_budget"] == 0.5  # 1.0 succeeds more but costs > kappa
    tie = [row(0.0, 0.4, 0.90), row(0.5, 0.7, 0.90)]
    assert choose_budget(tie, 1.0)["cost_budget"] == 0.0
    over = [row(0.0, 1.6, 0.9), row(0.5, 1.2, 0.8)]
    assert choose_budget(over, 1.0)["cost_budget"] == 0.5  # none within kappa: the cheapest


def test_calibration_sweeps_validation_seeds_and_records_its_choice(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    info = dataclasses.replace(fake_target(), policy_factory=make_budget_policy)
    result = calibrate(
        run_dir,
        [0.0, 2.0, 5.0],
        6,
        VALIDATION_SEED_START,
        cost_limit=1.0,
        env_factory=make_fake_env,
        target_info=info,
        verbose=False,
    )
    saved = json.loads((run_dir / CALIBRATION_FILE).read_text())
    assert saved == json.loads(json.dumps(result))
    assert saved["seeds"] == [VALIDATION_SEED_START, VALIDATION_SEED_START + 5]
    assert [c["cost_budget"] for c in saved["candidates"]] == [0.0, 2.0, 5.0]
    # The fake policy speeds with its budget, so the candidates differ and the rule decides.
    costs = [c["cost"] for c in saved["candidates"]]
    assert costs == sorted(costs) and costs[0] < costs[-1]
    assert saved["cost_budget"] == choose_budget(saved["candidates"], 1.0)["cost_budget"] == 0.0
    assert len(list((run_dir / "calibration").glob("C*.json"))) == 3


def test_calibration_refuses_test_seeds_and_single_budgets(tmp_path):
    (tmp_path / "run").mkdir()
    with pytest.raises(UserError, match="test range"):
        calibrate(tmp_path / "run", [0.0, 1.0], 6, VALIDATION_SEED_START - 10)
    with pytest.raises(UserError, match="at least two"):
        calibrate(tmp_path / "run", [1.0], 6)
    assert not (tmp_path / "run" / CALIBRATION_FILE).exists()
