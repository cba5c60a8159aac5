"""Bad input through the CLI: one line on stderr, exit code 2, nothing written."""

from __future__ import annotations

import pytest

from fusiondrive.cli import main


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["evaluate", "{missing}", "--episodes", "2"], "does not exist"),
        (["evaluate", "expert:normal", "--episodes", "2"], "--data"),
        (["evaluate", "expert:superhuman", "--data", "{tmp}"], "unknown expert level"),
        (["evaluate", "expert:normal", "--setting", "sideways", "--data", "{tmp}"], "unknown setting"),
        (["evaluate", "expert:normal", "--backend", "mpi", "--data", "{tmp}"], "unknown backend"),
        (["evaluate", "expert:normal", "--episodes", "0", "--data", "{tmp}"], "--episodes"),
        (["evaluate", "expert:normal", "--cost-budget", "0,,1", "--data", "{tmp}"], "--cost-budget"),
        (["evaluate", "expert:normal", "--target-return", "1,x", "--data", "{tmp}"], "--target-return"),
        (["evaluate", "expert:normal", "--act", "cost_budget=2", "--data", "{tmp}"], "is an expert"),
        (["evaluate", "expert:normal", "--act", "cost_budget", "--data", "{tmp}"], "--act expects"),
        (["report", "{missing}", "--out", "{tmp}/report"], "does not exist"),
        (["demo", "--workers", "0", "--out", "{tmp}/demo"], "--workers"),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, argv, message):
    argv = [a.format(missing=tmp_path / "missing", tmp=tmp_path) for a in argv]
    before = sorted(tmp_path.iterdir())
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err
    assert "\n" not in err
    assert sorted(tmp_path.iterdir()) == before
