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
def test_demo_runs_every_stage_then_reuses_them(tmp_path, capfd):
    # Two workers: FUSION trains in one while the other trains and evaluates Safe-BC and the expert.
    index = run_demo(tmp_path / "demo", workers=2, config=SMOKE_DEMO)
    assert index.is_file() and "Table I form" in index.read_text()
    printed = capfd.readouterr().out  # the file descriptor: the two workers print there too
    # FUSION trains alone on both threads, then everything else runs on the two workers.
    assert "== train fusion (quick preset on 2 torch threads)" in printed
    assert "== then Safe-BC, evaluate fusion in policy-mismatch, " in printed
    assert "on 2 workers (one torch thread each)" in printed
    # In a worker, training reports whole lines (no bars), and the evaluations their outcome.
    assert "   bc-safe: 2/2 updates\n" in printed
    assert "evaluate expert policy-mismatch: " in printed and "(success " in printed
    assert "evaluate fusion dynamics-mismatch: " in printed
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

    # One worker runs the same stages in this process, one after another: here all of them are done.
    run_demo(tmp_path / "demo", workers=1, config=SMOKE_DEMO)
    printed = capfd.readouterr().out
    assert "already complete" in printed and printed.count("already trained") == 2
    assert printed.count("(already done)") == 6
    # The verdict line compares FUSION with Safe-BC and the cautious expert in both settings.
    verdict = next(line for line in printed.splitlines() if line.startswith("FUSION (quick) vs bc-safe"))
    assert "and expert:cautious, 1 test episodes per setting:" in verdict
    assert "policy-mismatch success" in verdict and "dynamics-mismatch success" in verdict
    assert json.loads((paths.evals / "fusion_policy-mismatch.json").read_text()) == first  # not re-run
    assert "the report is at" in printed


def write_overall(paths: DemoPaths, name: str, setting: str, success: float, cost: float) -> None:
    """An evaluation file holding only what the verdict reads."""
    overall = {"success_rate": {"mean": success}, "cost": {"mean": cost}, "episodes": 18}
    paths.evals.mkdir(parents=True, exist_ok=True)
    record = {"schema": SCHEMA_NAME, "aggregates": {"overall": overall}}
    (paths.evals / f"{name}_{setting}.json").write_text(json.dumps(record))


@pytest.mark.parametrize(
    "fusion_dynamics_success, behind",
    [
        (0.5, "bc-safe and expert:cautious in dynamics-mismatch"),
        (0.8, "expert:cautious in dynamics-mismatch"),
        (0.9, None),
    ],
)
def test_the_verdict_names_every_comparison_fusion_trails(tmp_path, fusion_dynamics_success, behind):
    paths = DemoPaths(tmp_path)
    write_overall(paths, "fusion", "policy-mismatch", 0.9, 0.2)
    write_overall(paths, "fusion", "dynamics-mismatch", fusion_dynamics_success, 0.3)
    for setting in ("policy-mismatch", "dynamics-mismatch"):
        write_overall(paths, "bc-safe", setting, 0.7, 0.25)
        write_overall(paths, "expert", setting, 0.85, 0.15)
    verdict = demo_verdict(paths, "cpu-safe", "expert:cautious")
    assert verdict.startswith(
        "FUSION (cpu-safe) vs bc-safe and expert:cautious, 18 test episodes per setting: "
        "policy-mismatch success 0.90 (cost 0.20), bc-safe 0.70 (0.25), expert:cautious 0.85 (0.15); "
        f"dynamics-mismatch success {fusion_dynamics_success:.2f} (cost 0.30)"
    )
    if behind is None:
        assert "trails" not in verdict
    else:
        assert f"FUSION trails {behind} on these few episodes" in verdict
        assert "docs/research/speeding-cause.md" in verdict
