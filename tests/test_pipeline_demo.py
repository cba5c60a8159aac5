"""The demo pipeline at smoke size: every stage runs, and a rerun skips every finished stage."""

from __future__ import annotations

import json

import pytest

from fusiondrive.pipeline import DemoConfig, DemoPaths, run_demo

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
