"""Budget sweeps: one evaluation per target on the same seeds, a summary, a figure, resume."""

from __future__ import annotations

import dataclasses

import pytest

from fusiondrive.errors import UserError
from fusiondrive.eval.sweep import load_sweep, parse_values, run_sweep, spearman
from tests.eval.fakes import make_budget_policy, make_fake_env
from tests.eval.test_evaluate import fake_target


def sweep(tmp_path, budgets, returns=(None,), **target_changes):
    info = dataclasses.replace(fake_target(), policy_factory=make_budget_policy, **target_changes)
    return run_sweep(
        "fake-run",
        "policy-mismatch",
        6,
        100,
        list(budgets),
        list(returns),
        tmp_path / "sweep",
        workers=1,
        env_factory=make_fake_env,
        target_info=info,
        verbose=False,
    )


def test_a_budget_list_runs_one_evaluation_per_budget_on_the_same_seeds(tmp_path):
    summary = sweep(tmp_path, [0.0, 2.0, 5.0, 10.0])
    rows = summary["rows"]
    assert [r["cost_budget"] for r in rows] == [0.0, 2.0, 5.0, 10.0]
    assert all(r["episodes"] == 6 for r in rows)
    costs = [r["cost"] for r in rows]
    assert costs == sorted(costs) and costs[0] < costs[-1]  # the fake policy speeds with its budget
    assert summary["spearman_cost_vs_cost_budget"] == pytest.approx(1.0)
    assert load_sweep(tmp_path / "sweep" / "sweep.json")["rows"] == rows
    assert (tmp_path / "sweep" / "sweep.png").stat().st_size > 0
    assert sorted(p.name for p in (tmp_path / "sweep").glob("C*.json")) == [
        "C0_Rdefault.json",
        "C10_Rdefault.json",
        "C2_Rdefault.json",
        "C5_Rdefault.json",
    ]


def test_an_interrupted_sweep_keeps_its_finished_points(tmp_path):
    sweep(tmp_path, [0.0, 2.0])
    first = (tmp_path / "sweep" / "C0_Rdefault.json").stat().st_mtime_ns
    summary = sweep(tmp_path, [0.0, 2.0, 5.0])
    assert (tmp_path / "sweep" / "C0_Rdefault.json").stat().st_mtime_ns == first
    assert len(summary["rows"]) == 3


@pytest.mark.parametrize(
    "first, second, field",
    [
        ({}, {"checkpoint_fingerprint": "sha256:retrained"}, "checkpoint_fingerprint"),
        ({"members": [0, 1]}, {"members": [0, 2]}, "members"),
        (
            {"members": [0, 1], "ensemble_action": "mean"},
            {"members": [0, 1], "ensemble_action": "cautious"},
            "ensemble_action",
        ),
    ],
)
def test_a_sweep_refuses_to_keep_another_policys_point(tmp_path, first, second, field):
    sweep(tmp_path, [0.0], **first)
    kept = (tmp_path / "sweep" / "C0_Rdefault.json").read_bytes()
    with pytest.raises(UserError, match=f"holds another evaluation \\({field} "):
        sweep(tmp_path, [0.0, 2.0], **second)
    assert (tmp_path / "sweep" / "C0_Rdefault.json").read_bytes() == kept  # nothing overwritten


def test_one_acting_member_matches_however_the_ensemble_combines(tmp_path):
    sweep(tmp_path, [0.0], members=[1], ensemble_action="mean")
    summary = sweep(tmp_path, [0.0, 2.0], members=[1], ensemble_action="cautious")
    assert len(summary["rows"]) == 2


def test_spearman_matches_hand_computed_ranks():
    assert spearman([0, 1, 2, 3], [1.0, 3.0, 2.0, 4.0]) == pytest.approx(0.8)
    assert spearman([0, 1, 2], [5.0, 5.0, 5.0]) is None
    assert spearman([0, 1, 2, 3], [1.0, 2.0, 2.0, 3.0]) == pytest.approx(0.9486832980505138)


@pytest.mark.parametrize("text", ["0,,1", "1,two", "1,1", "nan"])
def test_bad_budget_lists_are_one_line_errors(text):
    with pytest.raises(UserError):
        parse_values(text, "--cost-budget")
    assert parse_values("0, 0.5,10", "--cost-budget") == [0.0, 0.5, 10.0]
    assert parse_values(None, "--cost-budget") == [None]
