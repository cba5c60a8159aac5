"""Report files from evaluation outputs of several methods and seeds; attention entropy."""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import numpy as np
import pytest

from fusiondrive.errors import UserError
from fusiondrive.eval.attention import attention_entropy, summarize_attention, window_items
from fusiondrive.eval.evaluate import evaluate
from fusiondrive.eval.plots import attention_grid, bev_to_rgb
from fusiondrive.eval.report import build_report
from tests.eval.fakes import make_fake_env
from tests.eval.test_evaluate import fake_target

METHODS = {"fusion": (0, 1), "fusion-no-cewm": (0, 1), "bc-safe": (0, 1), "expert:normal": (None,)}


@pytest.fixture(scope="module")
def eval_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("evals")
    for method, seeds in METHODS.items():
        for seed in seeds:
            for setting in ("policy-mismatch", "dynamics-mismatch"):
                info = dataclasses.replace(
                    fake_target(),
                    method=method,
                    training_seed=seed,
                    kind="expert" if method.startswith("expert") else "run",
                )
                # Different seeds give different start seeds, so per-seed means differ.
                evaluate(
                    method,
                    setting,
                    episodes=4,
                    start_seed=100 + 10 * (seed or 0),
                    out=root / f"{method}_{seed}_{setting}.json",
                    env_factory=make_fake_env,
                    target_info=info,
                    verbose=False,
                    record_frames=method == "fusion" and seed == 0,
                )
    return root


def test_report_writes_tables_figures_and_index(eval_dir, tmp_path):
    out = tmp_path / "report"
    index = build_report([str(eval_dir)], out)
    assert index == out / "index.md"
    for name in (
        "table1.md",
        "table1.csv",
        "table1.tex",
        "table2.md",
        "table2.csv",
        "table2.tex",
        "radar_policy-mismatch.png",
        "radar_policy-mismatch.svg",
        "radar_dynamics-mismatch.png",
    ):
        assert (out / name).is_file(), name
    gifs = sorted(p.name for p in (out / "case_study").iterdir())
    assert gifs == ["curve.gif", "roundabout.gif", "straight.gif"]

    table1 = (out / "table1.md").read_text().splitlines()
    header = table1[0]
    assert "Safe BC" in header and "FUSION w/o CEWM" in header and "Expert Policy (normal)" in header
    assert header.rstrip(" |").endswith("Expert Policy (normal)")  # experts after learned methods
    body = [line for line in table1[2:] if line]
    assert len(body) == 6  # 2 settings x 3 metrics
    assert all(line.count("**") >= 2 for line in body)  # a best cell in every row

    rows = list(csv.DictReader((out / "table1.csv").open()))
    assert {r["method"] for r in rows} == set(METHODS)
    assert {r["setting"] for r in rows} == {"policy-mismatch", "dynamics-mismatch"}
    fusion_reward = [
        r
        for r in rows
        if r["method"] == "fusion" and r["metric"] == "reward" and r["setting"] == "policy-mismatch"
    ][0]
    assert fusion_reward["std_over"] == "training seeds" and fusion_reward["seeds"] == "2"
    expert = [r for r in rows if r["method"] == "expert:normal"][0]
    assert expert["std_over"] == "episodes"
    # Best flags: exactly the maximum mean reward per setting is marked.
    for setting in ("policy-mismatch", "dynamics-mismatch"):
        reward_rows = [r for r in rows if r["metric"] == "reward" and r["setting"] == setting]
        best = max(round(float(r["mean"]), 2) for r in reward_rows)
        assert all((r["best"] == "1") == (round(float(r["mean"]), 2) == best) for r in reward_rows)

    table2 = (out / "table2.md").read_text()
    assert "Safe BC" not in table2 and "FUSION" in table2 and "Expert Policy" in table2
    assert "\\multirow{3}{*}{Policy}" in (out / "table1.tex").read_text()

    text = index.read_text()
    assert "fusiondrive evaluate" in text  # the commands behind the numbers
    assert "radar_policy-mismatch.png" in text and "case_study/straight.gif" in text
    assert not list(tmp_path.glob(".report.partial.*"))


def test_combined_numbers_match_the_eval_files(eval_dir, tmp_path):
    build_report([str(eval_dir)], tmp_path / "r")
    rows = list(csv.DictReader((tmp_path / "r" / "table1.csv").open()))
    per_seed = []
    for seed in (0, 1):
        data = json.loads((eval_dir / f"bc-safe_{seed}_dynamics-mismatch.json").read_text())
        per_seed.append(np.mean([e["cost"] for e in data["episodes"]]))
    row = [
        r
        for r in rows
        if r["method"] == "bc-safe" and r["metric"] == "cost" and r["setting"] == "dynamics-mismatch"
    ]
    assert float(row[0]["mean"]) == pytest.approx(np.mean(per_seed), rel=1e-5)
    assert float(row[0]["std"]) == pytest.approx(np.std(per_seed), rel=1e-5, abs=1e-9)


def test_mixed_schema_versions_refused_and_nothing_written(eval_dir, tmp_path):
    source = json.loads(next(eval_dir.glob("fusion_0_*.json")).read_text())
    source["schema_version"] = 999
    odd = tmp_path / "old.json"
    odd.write_text(json.dumps(source))
    with pytest.raises(UserError, match="schema versions"):
        build_report([str(eval_dir), str(odd)], tmp_path / "report")
    assert not (tmp_path / "report").exists()
    assert not list(tmp_path.glob(".report*"))


def test_report_bad_inputs(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        build_report([str(tmp_path / "missing")], tmp_path / "r")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no evaluation outputs"):
        build_report([str(tmp_path / "empty")], tmp_path / "r")
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(UserError, match="not a fusiondrive evaluation"):
        build_report([str(tmp_path / "x.json")], tmp_path / "r")


def test_attention_entropy_on_known_matrices():
    L = 5
    assert attention_entropy(np.eye(L)) == pytest.approx(0.0, abs=1e-9)
    causal_uniform = np.tril(np.ones((L, L)))
    causal_uniform /= causal_uniform.sum(axis=1, keepdims=True)
    assert attention_entropy(causal_uniform) == pytest.approx(np.mean([math.log(k) for k in range(1, L + 1)]))
    half = np.array([[0.5, 0.5], [1.0, 0.0]])
    assert attention_entropy(half) == pytest.approx(math.log(2) / 2)
    # unnormalized rows are normalized; all-zero (padding) rows are skipped
    assert attention_entropy(np.array([[2.0, 2.0], [0.0, 0.0]])) == pytest.approx(math.log(2))


def test_entropy_uses_per_window_maps_not_their_average():
    # Two one-hot windows attending to different keys: each is sparse (entropy 0), the average is not.
    a = np.zeros((2, 1, 2, 2))
    a[0, 0, :, 0] = 1.0
    a[1, 0, :, 1] = 1.0
    summary = summarize_attention("fusion", [a], "run")
    assert summary.entropy[0][0] == pytest.approx(0.0, abs=1e-9)
    assert summary.layers[0][0] == pytest.approx(np.full((2, 2), 0.5))
    assert summary.windows == 2


def test_attention_figures(tmp_path):
    rng = np.random.default_rng(0)

    def layer():
        raw = np.tril(rng.random((30, 2, 6, 6)))
        return raw / raw.sum(axis=-1, keepdims=True)

    summaries = [
        summarize_attention("fusion", [layer(), layer(), layer()], "a"),
        summarize_attention("fusion-no-cewm", [layer(), layer(), layer()], "b"),
    ]
    paths = attention_grid(summaries, tmp_path / "attention", per_head=True)
    assert [p.suffix for p in paths] == [".png", ".svg"] and all(p.stat().st_size > 0 for p in paths)
    assert "entropy" in paths[1].read_text()


def test_window_items_pick_one_window_per_episode():
    starts, lengths = np.array([0, 10, 13]), np.array([10, 3, 40])
    step_indices = np.arange(53)
    items = window_items(starts, lengths, step_indices, horizon=5, count=30)
    assert items == [4, 12, 17]  # ends at min(length, H) - 1 of each episode


def test_bev_to_rgb_paints_channels():
    bev = np.zeros((4, 4, 5), dtype=np.uint8)
    bev[0, 0, 2] = 255  # a vehicle now
    rgb = bev_to_rgb(bev)
    assert rgb.shape == (4, 4, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0, 0] > 200 and rgb[0, 0, 1] < 100  # red
    assert (rgb[1, 1] < 40).all()  # background stays dark


def test_the_produced_by_line_names_no_directory_of_this_machine(eval_dir, tmp_path):
    out = tmp_path / "r"
    index = build_report([str(eval_dir)], out)  # absolute paths, outside any repository
    text = index.read_text()
    produced_by = text.split("```")[1]
    assert "fusiondrive report" in produced_by and "--out ." in produced_by  # relative to the report
    assert str(tmp_path) not in text and str(eval_dir) not in text
