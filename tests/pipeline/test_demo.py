"""The demo pipeline at smoke size: every stage runs, and a rerun skips every finished stage."""

from __future__ import annotations

import json

import pytest

from fusiondrive.eval.evaluate import SCHEMA_NAME
from fusiondrive.pipeline import DemoConfig, DemoPaths, demo_verdict, run_demo

SMOKE_DEMO = DemoConfig(
    collect_preset="smoke",
    collect_episodes=2,
    train_preset="quick",
    train_steps=2,
    train_overrides={
        "embed_dim": 16,
        "n_layers": 1,
        "n_heads": 2,
        "batch_size": 4,
        "context_length": 4,
        "feature_dim": 16,
        "latent_dim": 16,
        "encoder_hidden": 16,
    },
    baseline_steps=2,
    episodes_per_road=1,
    eval_roads=("straight",),
)


@pytest.mark.metadrive
def test_demo_runs_every_stage_then_reuses_them(tmp_path, capsys):
    index = run_demo(tmp_path / "demo", workers=1, config=SMOKE_DEMO)
    assert index.is_file() and "Table I form" in index.read_text()
    paths = DemoPaths(tmp_path / "demo")
    evaluations = sorted(p.name for p in paths.evals.glob("*.json"))
    assert evaluations == [
        "bc-safe_dynamics-mismatch.json",
        "bc-safe_policy-mismatch.json",
        "expert_dynamics-mismatch.json",
        "expert_policy-mismatch.json",
        "fusion_dynamics-mismatch.json",
        "fusion_policy-mismatch.json",
    ]
    first = json.loads((paths.evals / "fusion_policy-mismatch.json").read_text())
    capsys.readouterr()

    run_demo(tmp_path / "demo", workers=1, config=SMOKE_DEMO)
    printed = capsys.readouterr().out
    assert "already complete" in printed and printed.count("already trained") == 2
    assert printed.count("(already done)") == 6
    # The verdict line compares FUSION with Safe-BC in both settings.
    verdict = next(line for line in printed.splitlines() if line.startswith("FUSION vs bc-safe:"))
    assert "policy-mismatch success" in verdict and "dynamics-mismatch success" in verdict
    assert json.loads((paths.evals / "fusion_policy-mismatch.json").read_text()) == first  # not re-run
    assert "the report is at" in printed


def write_overall(paths: DemoPaths, name: str, setting: str, success: float, cost: float) -> None:
    """An evaluation file holding only what the verdict reads."""
    overall = {"success_rate": {"mean": success}, "cost": {"mean": cost}}
    paths.evals.mkdir(parents=True, exist_ok=True)
    record = {"schema": SCHEMA_NAME, "aggregates": {"overall": overall}}
    (paths.evals / f"{name}_{setting}.json").write_text(json.dumps(record))


@pytest.mark.parametrize("fusion_dynamics_success, trails", [(0.5, True), (0.9, False)])
def test_the_verdict_points_to_the_preset_that_leads_only_when_fusion_trails(
    tmp_path, fusion_dynamics_success, trails
):
    paths = DemoPaths(tmp_path)
    write_overall(paths, "fusion", "policy-mismatch", 0.9, 0.2)
    write_overall(paths, "fusion", "dynamics-mismatch", fusion_dynamics_success, 0.3)
    for setting in ("policy-mismatch", "dynamics-mismatch"):
        write_overall(paths, "bc-safe", setting, 0.8, 0.25)
    verdict = demo_verdict(paths)
    assert verdict.startswith("FUSION vs bc-safe: policy-mismatch success 0.90 (cost 0.20) vs 0.80")
    assert f"dynamics-mismatch success {fusion_dynamics_success:.2f}" in verdict
    assert ("trails bc-safe" in verdict) is trails
    assert ("--preset cpu-safe" in verdict) is trails
