"""`fusiondrive calibrate`: a run's default C0 chosen on validation seeds only, by a fixed rule."""

from __future__ import annotations

import dataclasses
import functools
import importlib
import json

import pytest

from fusiondrive.errors import UserError
from fusiondrive.eval import calibrate as calibrate_module
from fusiondrive.eval.calibrate import calibrate, choose_budget, choose_member_set, choose_members
from fusiondrive.spec import CALIBRATION_FILE, VALIDATION_SEED_START
from tests.eval.fakes import (
    make_budget_policy,
    make_checking_ensemble_policy,
    make_ensemble_budget_policy,
    make_fake_env,
)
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


def test_member_rule_keeps_members_within_kappa_else_the_cheapest():
    rows = [{"member": 0, "cost": 0.4}, {"member": 1, "cost": 11.0}, {"member": 2, "cost": 1.0}]
    assert choose_members(rows, 1.0) == [0, 2]
    over = [{"member": 0, "cost": 3.0}, {"member": 1, "cost": 2.0}]
    assert choose_members(over, 1.0) == [1]


def test_member_set_rule_prefers_success_within_kappa_then_lower_cost_then_the_screened_set():
    screened = {"members": [1], "cost": 0.2, "success_rate": 0.85}
    better = {"members": [0, 1, 2], "cost": 0.1, "success_rate": 0.90}
    assert choose_member_set([screened, better], 1.0)["members"] == [0, 1, 2]
    over = dict(better, cost=1.5)  # succeeds more, but breaks kappa
    assert choose_member_set([screened, over], 1.0)["members"] == [1]
    tie = dict(better, success_rate=0.85, cost=0.2)
    assert choose_member_set([screened, tie], 1.0)["members"] == [1]
    both_over = [dict(screened, cost=3.0), dict(better, cost=2.0)]
    assert choose_member_set(both_over, 1.0)["members"] == [0, 1, 2]  # none within: the cheaper


def _fake_ensemble(monkeypatch, policy_factory):
    """Resolve every target to a fake three-member cautious ensemble; returns the members asked for."""
    asked: list = []

    def fake_resolve(target, data=None, members=None, acting=None, ensemble_action=None):
        asked.append(members)
        factory = functools.partial(policy_factory, members)
        changes = dict(members=members, ensemble_size=3, ensemble_action="cautious")
        return dataclasses.replace(fake_target(), policy_factory=factory, **changes)

    # fusiondrive.eval re-exports the function `evaluate`, which hides the module's name.
    evaluate_module = importlib.import_module("fusiondrive.eval.evaluate")
    monkeypatch.setattr(evaluate_module, "resolve_target", fake_resolve)
    monkeypatch.setattr(calibrate_module, "resolve_target", fake_resolve)
    monkeypatch.setattr(importlib.import_module("fusiondrive.eval.sweep"), "resolve_target", fake_resolve)
    return asked


def test_calibration_screens_ensemble_members_then_chooses_the_budget_for_the_kept_ones(
    tmp_path, monkeypatch
):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    asked = _fake_ensemble(monkeypatch, make_ensemble_budget_policy)
    result = calibrate(run_dir, [0.0, 5.0], 6, cost_limit=3.0, env_factory=make_fake_env, verbose=False)
    # The run itself, each member alone at C0 = 0, the kept pair and all three at C0 = 0 (the
    # member-set choice), then the kept pair's sweep: its C0 = 0 point is reused (the pair is
    # resolved once to check that the point is its own), and C0 = 5 is evaluated.
    assert asked == [None, [0], [1], [2], [0, 2], [0, 1, 2], [0, 2], [0, 2]]
    member_costs = {row["member"]: row["cost"] for row in result["member_candidates"]}
    assert member_costs[1] > 3.0 >= max(member_costs[0], member_costs[2])
    sets = {tuple(row["members"]): row["cost"] for row in result["member_set_candidates"]}
    assert sets[(0, 1, 2)] > 3.0 >= sets[(0, 2)]  # the fake's speeding member speeds in any company
    assert result["screened_members"] == result["members"] == [0, 2] and result["cost_budget"] == 0.0
    assert json.loads((run_dir / CALIBRATION_FILE).read_text())["members"] == [0, 2]
    assert sorted(p.name for p in (run_dir / "calibration").iterdir()) == [
        "member0",
        "member1",
        "member2",
        "members-0-1-2-cautious",
        "members-0-2-cautious",
    ]


def test_calibration_acts_with_all_members_when_they_beat_the_screened_one_on_validation(
    tmp_path, monkeypatch
):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    asked = _fake_ensemble(monkeypatch, make_checking_ensemble_policy)
    result = calibrate(run_dir, [0.0, 5.0], 6, cost_limit=4.0, env_factory=make_fake_env, verbose=False)
    alone = {row["member"]: row["cost"] for row in result["member_candidates"]}
    assert alone[1] <= 4.0 < min(alone[0], alone[2])  # screening alone keeps member 1 only
    sets = {tuple(row["members"]): row for row in result["member_set_candidates"]}
    assert set(sets) == {(1,), (0, 1, 2)}
    # The lone member's row is its screening point, not a second evaluation of the same thing.
    assert sets[(1,)]["cost"] == alone[1] and asked.count([1]) == 1
    assert sets[(0, 1, 2)]["cost"] < sets[(1,)]["cost"]  # together they brake earlier
    assert result["screened_members"] == [1] and result["members"] == [0, 1, 2]
    # The budget is then chosen for the members that act, in their own sweep directory.
    assert asked[-1] == [0, 1, 2] and result["cost_budget"] == 0.0
    assert (run_dir / "calibration" / "members-0-1-2-cautious").is_dir()
    assert not (run_dir / "calibration" / "members-1").exists()
