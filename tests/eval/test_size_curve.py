"""`report --size-curve`: success and cost against dataset size from several study registries."""

from __future__ import annotations

import json
import math

import pytest

from fusiondrive.cli import main
from fusiondrive.errors import UserError
from fusiondrive.eval.registry import GENERATED_MARKER, RESULTS_JSONL, STUDY_FILE
from fusiondrive.eval.size_curve import build_size_curve, size_points, widest

SETTINGS = ("policy-mismatch", "dynamics-mismatch")


def _row(method, setting, seed, size, success, cost, episodes=30, start=1_000_000):
    return {
        "method": method,
        "setting": setting,
        "training_seed": seed,
        "dataset_episodes": size,
        "episodes": episodes,
        "success_rate_mean": success,
        "success_rate_std": 0.3,
        "cost_mean": cost,
        "cost_std": 0.5,
        "eval_seed_start": start,
    }


def _study(root, name, rows, commands=("fusiondrive study run spec.yaml --out x",)):
    study = root / name
    study.mkdir()
    (study / STUDY_FILE).write_text(json.dumps({"spec": {"name": name}, "commands": list(commands)}))
    (study / RESULTS_JSONL).write_text("".join(json.dumps(r) + "\n" for r in rows))
    return study


def _learned(size, fusion, bc, episodes=30):
    """FUSION and Safe-BC rows on one dataset size: three seeds each, success given per seed."""
    rows = []
    for setting in SETTINGS:
        for seed in range(3):
            rows.append(_row("fusion", setting, seed, size, fusion[seed], 0.2, episodes))
            rows.append(_row("bc-safe", setting, seed, size, bc[seed], 0.4, episodes))
    return rows


@pytest.fixture
def studies(tmp_path):
    small = _learned(180, (0.5, 0.6, 0.7), (0.7, 0.7, 0.7))
    small += [_row("expert:cautious", s, None, 180, 0.9, 0.1) for s in SETTINGS]
    # The second study evaluated on 60 test episodes, its expert too.
    big = _learned(720, (0.9, 0.9, 0.9), (0.8, 0.8, 0.8), episodes=60)
    big += [_row("expert:cautious", s, None, 720, 0.85, 0.15, episodes=60) for s in SETTINGS]
    return [_study(tmp_path, "s180", small), _study(tmp_path, "s720", big)]


def test_points_are_seed_means_with_standard_errors_over_seeds(studies):
    points, references = size_points(studies)
    by_key = {(p.method, p.setting, p.size): p for p in points}
    small = by_key[("fusion", "policy-mismatch", 180)]
    assert small.success == pytest.approx(0.6)
    assert small.success_se == pytest.approx(0.1 / math.sqrt(3))  # sample std 0.1 over 3 seeds
    assert small.seeds == 3 and small.cost == pytest.approx(0.2) and small.cost_se == pytest.approx(0.0)
    assert by_key[("bc-safe", "dynamics-mismatch", 720)].success == pytest.approx(0.8)
    assert len(points) == 2 * 2 * 2
    # one reference per expert evaluation (its test seeds), SE over its episodes
    assert sorted((r.setting, r.episodes, r.success) for r in references) == [
        ("dynamics-mismatch", 30, 0.9), ("dynamics-mismatch", 60, 0.85),
        ("policy-mismatch", 30, 0.9), ("policy-mismatch", 60, 0.85),
    ]
    wide = next(r for r in references if r.episodes == 60)
    assert wide.success_se == pytest.approx(0.3 / math.sqrt(59))
    assert widest(references, "expert:cautious", "policy-mismatch").episodes == 60


def test_the_page_and_figure_show_every_size_and_fusions_gaps(studies, tmp_path):
    docs = tmp_path / "docs" / "sizes.md"
    docs.parent.mkdir()
    index = build_size_curve(studies, tmp_path / "curve", docs=docs)
    page = index.read_text()
    assert GENERATED_MARKER in page
    assert (tmp_path / "curve" / "size_curve.png").stat().st_size > 0
    assert (tmp_path / "curve" / "size_curve.svg").is_file()
    assert "| method | 180 episodes | 720 episodes |" in page
    assert "| FUSION | 0.60 ± 0.06 / 0.20 ± 0.00 | 0.90 ± 0.00 / 0.20 ± 0.00 |" in page
    # FUSION - Safe-BC at 180: 0.6 - 0.7, SE = hypot(0.0577, 0)
    assert "| Safe BC | -0.100 ± 0.058 | +0.100 ± 0.000 |" in page
    # against the expert's evaluation on the same test seeds: 0.9 on 30 episodes at 180 (SE 0.056),
    # 0.85 on 60 at 720 (SE 0.039)
    assert "| Expert Policy (cautious) | -0.300 ± 0.080 | +0.050 ± 0.039 |" in page
    assert "| Expert Policy (cautious) (no data; 60 test episodes from 1000000) |" in page
    assert "fusiondrive study run spec.yaml --out x" in page
    # the docs copy links the figure relative to itself
    assert "](../curve/size_curve.png)" in docs.read_text()


def test_methods_selects_what_is_drawn(studies, tmp_path):
    points, references = size_points(studies, methods=["fusion"])
    assert {p.method for p in points} == {"fusion"} and references == []
    with pytest.raises(UserError, match="no study among the inputs has rows of cdt"):
        size_points(studies, methods=["fusion", "cdt"])


def test_refusals_come_before_anything_is_written(studies, tmp_path):
    with pytest.raises(UserError, match="at least two sizes"):
        build_size_curve(studies[:1], tmp_path / "one")
    assert not (tmp_path / "one").exists()
    same = _study(tmp_path, "again720", _learned(720, (0.1, 0.1, 0.1), (0.1, 0.1, 0.1)))
    with pytest.raises(UserError, match="is in both"):
        size_points([*studies, same])
    unsized = {**_row("fusion", "policy-mismatch", 0, 1, 0.5, 0.1), "dataset_episodes": None}
    old = _study(tmp_path, "old", [unsized])
    with pytest.raises(UserError, match="does not record dataset sizes.*study run SPEC --out"):
        size_points([*studies, old])
    with pytest.raises(UserError, match="not a study directory"):
        size_points([*studies, tmp_path])
    handwritten = tmp_path / "notes.md"
    handwritten.write_text("# my notes\n")
    with pytest.raises(UserError, match="was not generated"):
        build_size_curve(studies, tmp_path / "curve", docs=handwritten)
    assert handwritten.read_text() == "# my notes\n" and not (tmp_path / "curve").exists()
    # a directory holding a study, even one that looks like a report, is never replaced
    (tmp_path / "index.md").write_text("# an old report\n")
    with pytest.raises(UserError, match="holds the study directory"):
        build_size_curve(studies, tmp_path)
    assert all(s.is_dir() for s in studies)
    with pytest.raises(UserError, match="is the study directory itself"):
        build_size_curve(studies, studies[0])
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "mine.txt").write_text("x")
    with pytest.raises(UserError, match="not a report directory"):
        build_size_curve(studies, tmp_path / "busy")


def test_the_command_line(studies, tmp_path, capsys):
    out = tmp_path / "cli-curve"
    argv = ["report", *map(str, studies), "--size-curve", "--out", str(out), "--methods", "fusion,bc-safe"]
    assert main(argv) == 0
    page = (out / "index.md").read_text()
    assert "Expert Policy" not in page and "| Safe BC |" in page
    assert "--size-curve" in page  # the page names the command that made it
    capsys.readouterr()
    for argv, message in (
        (["report", str(studies[0]), "--methods", "fusion"], "--methods is an option of --size-curve"),
        (["report", *map(str, studies), "--size-curve", "--methods", ","], "--methods is empty"),
        (["report", *map(str, studies), "--size-curve", "--readme", "README.md"], "--readme takes a single"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and message in err and "\n" not in err
