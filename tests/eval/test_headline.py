"""The README's headline table: generated from a registry, written only between its markers."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest

from fusiondrive.cli import main
from fusiondrive.errors import UserError
from fusiondrive.eval.headline import (
    END_MARKER,
    START_MARKER,
    headline_table,
    readme_headline_source,
    render_readme_headline,
    replace_headline,
)
from fusiondrive.eval.metrics import SAFETY_METRICS
from fusiondrive.eval.registry import PAPER_SETTINGS, RESULTS_JSONL, STUDY_FILE, write_jsonl

REPO = Path(__file__).resolve().parents[2]

# (method, preset, per-seed success, per-seed cost); the same numbers in both settings, except
# that "gsa" succeeds most of all and costs more than kappa, and "icil" is the weakest safe one.
FAKE = [
    ("fusion", "cpu-ensemble", (0.9, 0.8), (0.2, 0.4)),
    ("fusion-no-cbl", "quick", (0.99, 0.99), (0.0, 0.0)),  # an ablation, not a baseline
    ("bc-safe", "quick", (0.7, 0.6), (0.3, 0.5)),
    ("bcq-lag", "quick", (0.8, 0.8), (0.9, 0.7)),
    ("icil", "quick", (0.5, 0.5), (0.1, 0.1)),
    ("gsa", "quick", (0.95, 0.95), (1.5, 1.7)),  # over kappa = 1: not a strong baseline
    ("bear-lag", "quick", (0.6, 0.7), (0.2, 0.2)),
    ("expert:cautious", None, (0.83,), (0.15,)),
]


def fake_rows() -> list[dict]:
    rows = []
    for method, preset, successes, costs in FAKE:
        for seed, (success, cost) in enumerate(zip(successes, costs, strict=True)):
            for setting in PAPER_SETTINGS:
                row = {
                    "method": method,
                    "preset": preset,
                    "training_seed": None if method.startswith("expert:") else seed,
                    "setting": setting,
                    "episodes": 4,
                    "eval_seed_start": 100,
                    "eval_seed_end": 103,
                    "per_road": {"straight": {"episodes": 4, **dict.fromkeys(SAFETY_METRICS, success)}},
                }
                for name in ("reward", "cost_collision", "cost_out_of_road", "cost_overspeed"):
                    row[f"{name}_mean"], row[f"{name}_std"] = 0.0, 0.0
                row["success_rate_mean"], row["success_rate_std"] = success, 0.5
                row["cost_mean"], row["cost_std"] = cost, 0.25
                rows.append(row)
    return rows


def table_lines(block: str) -> dict[str, list[str]]:
    """Row label -> its cells, from the markdown table of a headline block."""
    out = {}
    for line in block.splitlines():
        if line.startswith("| ") and not line.startswith("| method"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            out[cells[0].strip("*")] = cells[1:]
    return out


def test_the_table_holds_fusion_the_strongest_safe_baselines_and_the_experts():
    block = headline_table(fake_rows(), "studies/fake")
    rows = table_lines(block)
    # FUSION first, then the three safe baselines by mean success (gsa is over kappa, icil fourth,
    # the ablation is no baseline), then the expert.
    assert list(rows) == ["FUSION", "BCQ-Lag", "Safe BC", "BEAR-Lag", "Expert Policy (cautious)"]
    fusion = rows["FUSION"]
    assert fusion[:2] == ["`cpu-ensemble`", "2"]
    mean = statistics.mean((0.9, 0.8))
    std = statistics.pstdev((0.9, 0.8))
    cost_mean, cost_std = statistics.mean((0.2, 0.4)), statistics.pstdev((0.2, 0.4))
    assert fusion[2:] == [
        f"**{mean:.2f} ± {std:.2f}**",
        f"{cost_mean:.2f} ± {cost_std:.2f}",
    ] * 2
    # A single run shows its std over episodes, marked with a dagger; it has no preset.
    expert = rows["Expert Policy (cautious)"]
    assert expert[:2] == ["–", "1"]
    assert expert[2] == "0.83 ± 0.50†"
    # The lowest cost of each setting is bold: the expert's 0.15, not BEAR-Lag's 0.20.
    assert expert[3] == "**0.15 ± 0.25†**"
    assert rows["BEAR-Lag"][3] == "0.20 ± 0.00"
    assert "4 test episodes per setting (scenario seeds 100..103)" in block
    assert "`fusiondrive report studies/fake --readme README.md`" in block


def test_a_registry_without_the_headline_method_is_refused():
    rows = [r for r in fake_rows() if r["method"] != "fusion"]
    with pytest.raises(UserError, match="no `fusion` rows"):
        headline_table(rows, "studies/fake")


def test_only_the_text_between_the_markers_changes(tmp_path):
    readme = tmp_path / "README.md"
    head = "# title\n\nsome text with <!-- other comment -->\n"
    tail = "\nmore text\n<!-- headline:end of something else? no -->\n"
    text = head + START_MARKER.format(source="old/study") + "\nold table\n" + END_MARKER + tail
    new = replace_headline(text, "new table\n", "studies/fake", readme)
    assert new == head + START_MARKER.format(source="studies/fake") + "\nnew table\n" + END_MARKER + tail


@pytest.mark.parametrize(
    "text",
    [
        "no markers at all\n",
        START_MARKER.format(source="a") + "\n",
        END_MARKER + "\n" + START_MARKER.format(source="a") + "\n",
        (START_MARKER.format(source="a") + "\n" + END_MARKER + "\n") * 2,
    ],
)
def test_missing_or_broken_markers_are_refused(tmp_path, text):
    readme = tmp_path / "README.md"
    with pytest.raises(UserError, match="needs exactly one"):
        replace_headline(text, "table\n", "studies/fake", readme)


def fake_study(tmp_path: Path) -> Path:
    study = tmp_path / "studies" / "fake"
    study.mkdir(parents=True)
    (study / STUDY_FILE).write_text(json.dumps({"spec": {"name": "fake"}, "commands": []}))
    write_jsonl(study / RESULTS_JSONL, fake_rows())
    return study


def test_report_readme_rewrites_the_block_and_nothing_else(tmp_path, capsys):
    study = fake_study(tmp_path)
    readme = tmp_path / "README.md"
    readme.write_text("# fake\n\n" + START_MARKER.format(source="nowhere") + "\n" + END_MARKER + "\nend\n")
    assert main(["report", str(study), "--out", str(tmp_path / "report"), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("# fake\n\n" + START_MARKER.format(source="studies/fake") + "\n")
    assert text.endswith(END_MARKER + "\nend\n")
    assert readme_headline_source(readme) == tmp_path / "studies" / "fake"
    assert text == render_readme_headline(study, readme)  # regenerating changes nothing
    assert (tmp_path / "report" / "index.md").is_file()


def test_report_readme_without_markers_exits_2_and_writes_nothing(tmp_path, capsys):
    study = fake_study(tmp_path)
    readme = tmp_path / "README.md"
    readme.write_text("# no markers\n")
    assert main(["report", str(study), "--out", str(tmp_path / "report"), "--readme", str(readme)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --readme") and "\n" not in err
    assert readme.read_text() == "# no markers\n"
    assert not (tmp_path / "report").exists()


def test_report_readme_needs_a_study_directory(tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_text(START_MARKER.format(source="a") + "\n" + END_MARKER + "\n")
    assert main(["report", str(tmp_path), "--readme", str(readme)]) == 2
    assert "--readme needs a single study directory" in capsys.readouterr().err


def test_the_committed_readme_table_is_what_its_registry_gives():
    readme = REPO / "README.md"
    study = readme_headline_source(readme)
    assert (study / RESULTS_JSONL).is_file(), f"the README's headline names {study}, which has no registry"
    assert readme.read_text() == render_readme_headline(study, readme), (
        "README.md's headline table differs from its registry; regenerate it with "
        f"`fusiondrive report {study.relative_to(REPO)} --readme README.md`"
    )
