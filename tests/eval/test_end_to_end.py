"""End to end through the CLI: smoke data -> a few training steps -> evaluate -> report."""

from __future__ import annotations

import json

import pytest

from fusiondrive.cli import main

# The smallest FUSION that still has every part (CEWM, CBL, the causal transformer).
TINY_FUSION = [
    "--set",
    "embed_dim=16",
    "--set",
    "n_layers=1",
    "--set",
    "n_heads=2",
    "--set",
    "batch_size=4",
    "--set",
    "context_length=4",
    "--set",
    "feature_dim=16",
    "--set",
    "latent_dim=16",
    "--set",
    "encoder_hidden=16",
]


@pytest.mark.metadrive
def test_collect_train_evaluate_report_through_the_cli(tmp_path, capsys):
    data, run, evals, report = tmp_path / "data", tmp_path / "run", tmp_path / "evals", tmp_path / "report"
    assert main(["collect", "--preset", "smoke", "--episodes", "2", "--out", str(data), "--quiet"]) == 0
    assert (
        main(
            [
                "train",
                "fusion",
                "--data",
                str(data),
                "--out",
                str(run),
                "--steps",
                "2",
                "--device",
                "cpu",
                "--log-every",
                "1",
                *TINY_FUSION,
            ]
        )
        == 0
    )
    # Overlapping seeds are refused with exit code 2 and no output.
    assert (
        main(["evaluate", str(run), "--episodes", "1", "--start-seed", "0", "--out", str(evals / "x.json")])
        == 2
    )
    assert "training dataset" in capsys.readouterr().err
    assert not (evals / "x.json").exists()
    out = evals / "fusion.json"
    assert (
        main(
            [
                "evaluate",
                str(run),
                "--setting",
                "dynamics-mismatch",
                "--episodes",
                "2",
                "--start-seed",
                "5000",
                "--record-frames",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    result = json.loads(out.read_text())
    assert len(result["episodes"]) == 2
    assert result["config"]["method"] == "fusion" and result["config"]["training_seed"] == 0
    assert result["config"]["checkpoint_fingerprint"].startswith("sha256:")
    assert result["config"]["traffic_density"] == pytest.approx(
        1.5 * result["config"]["dataset_traffic_density"]
    )
    assert main(["report", str(run), str(evals), "--out", str(report), "--attention-windows", "2"]) == 0
    for name in (
        "index.md",
        "table1.md",
        "table2.csv",
        "radar_dynamics-mismatch.png",
        "attention.png",
        "learning_curves.png",
    ):
        assert (report / name).is_file(), name
    assert list((report / "case_study").glob("*.gif"))
