"""Report and evaluate never lose or delete data (issue 11 items 1, 3, 5, 12)."""

from __future__ import annotations

import errno
import importlib
import json
from pathlib import Path

import pytest

from fusiondrive.errors import Interrupted, UserError
from fusiondrive.eval.evaluate import evaluate, parse_roads, setting_env_config
from fusiondrive.eval.report import REPORT_MARKER, build_report
from fusiondrive.fsio import WriteFailure
from tests.eval.fakes import make_fake_env
from tests.eval.test_evaluate import fake_target

evaluate_module = importlib.import_module("fusiondrive.eval.evaluate")  # the module, not the function


def _evaluate(out: Path, **kwargs):
    return evaluate(
        "fake-run",
        "policy-mismatch",
        episodes=2,
        start_seed=100,
        out=out,
        env_factory=make_fake_env,
        target_info=fake_target(),
        verbose=False,
        **kwargs,
    )


@pytest.fixture()
def evals(tmp_path: Path) -> Path:
    directory = tmp_path / "evals"
    _evaluate(directory / "pm.json")
    return directory


def _tree(directory: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()
    }


# ---- item 1 -----------------------------------------------------------------------------------


def test_report_refuses_a_directory_with_other_files(tmp_path, evals, monkeypatch) -> None:
    work = tmp_path / "work"
    work.mkdir()
    (work / "notes.txt").write_text("mine")
    monkeypatch.chdir(work)
    with pytest.raises(UserError, match="not a fusiondrive report"):
        build_report([str(evals)], Path("."))
    assert (work / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in work.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize("where", ["same", "parent"])
def test_report_refuses_an_out_that_is_or_contains_an_input(tmp_path, evals, where) -> None:
    before = _tree(tmp_path)
    out = evals if where == "same" else tmp_path
    with pytest.raises(UserError, match="is or contains the report input"):
        build_report([str(evals)], out)
    assert _tree(tmp_path) == before


def test_report_replaces_only_a_previous_report(tmp_path, evals) -> None:
    out = tmp_path / "report"
    build_report([str(evals)], out)
    assert (out / REPORT_MARKER).is_file() and (out / "index.md").is_file()
    build_report([str(evals)], out)  # a previous report is replaced
    assert (out / "index.md").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".report.")]  # no staging left


# ---- item 3 -----------------------------------------------------------------------------------


def test_evaluate_checks_out_before_the_first_episode(tmp_path, monkeypatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")

    def no_episodes(*args, **kwargs):
        raise AssertionError("episodes ran although --out cannot be written")

    monkeypatch.setattr(evaluate_module, "run_episodes", no_episodes)
    with pytest.raises(UserError, match="is not writable|cannot create the directory of"):
        _evaluate(blocker / "sub" / "pm.json")


def test_evaluate_rescues_results_when_the_late_write_fails(tmp_path, monkeypatch) -> None:
    out = tmp_path / "ev" / "pm.json"

    def full_disk(path, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(evaluate_module, "atomic_write_bytes", full_disk)
    with pytest.raises(WriteFailure, match="no space left on") as caught:
        _evaluate(out)
    message = str(caught.value)
    rescued = Path(message.split("saved to ")[1].strip())
    try:
        assert json.loads(rescued.read_text())["schema"] == "fusiondrive.evaluation"
        assert len(json.loads(rescued.read_text())["episodes"]) == 2
    finally:
        rescued.unlink()
    assert not out.exists()


# ---- item 5 -----------------------------------------------------------------------------------


def test_ctrl_c_during_evaluation_is_interrupted(tmp_path, monkeypatch) -> None:
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate_module, "run_episodes", interrupted)
    out = tmp_path / "pm.json"
    with pytest.raises(Interrupted, match="nothing was written"):
        _evaluate(out)
    assert not out.exists() and not list(tmp_path.iterdir())  # lock file released too


# ---- item 12 ----------------------------------------------------------------------------------


def test_empty_road_name_is_refused() -> None:
    with pytest.raises(UserError, match="has an empty name"):
        parse_roads("straight,,curve")


def test_density_error_says_it_is_the_factor_times_the_dataset() -> None:
    base = fake_target(density=0.9).env_config
    with pytest.raises(UserError, match=r"traffic_density 1\.35 is 1\.5x the dataset's 0\.9"):
        setting_env_config(base, "dynamics-mismatch", None)
