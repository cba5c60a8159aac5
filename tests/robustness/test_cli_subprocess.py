"""The installed entry point, run as a subprocess (issue 11 item 6): usage errors print typer's
short message and exit 2, and the error path imports nothing undeclared (click, ray).

CI also runs this file in a virtual environment holding only the base dependencies."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ENTRY_POINT = Path(sys.executable).parent / "fusiondrive"
ENV = {**os.environ, "SDL_AUDIODRIVER": "dummy", "OMP_NUM_THREADS": "1"}

# Runs the CLI with `click` and `ray` made unimportable, as on an install without the ray extra.
BLOCKED = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("click", "ray"):
            raise ModuleNotFoundError(f"No module named {name!r}")
sys.meta_path.insert(0, Block())
from fusiondrive.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _run(args: list[str], blocked: bool = False) -> subprocess.CompletedProcess:
    command = [sys.executable, "-c", BLOCKED, *args] if blocked else [str(ENTRY_POINT), *args]
    return subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=120)


USAGE_ERRORS = [
    (["collect", "--preset", "smoke", "--out", "x", "--episode", "2"], "No such option: --episode"),
    (["collect", "--preset", "smoke", "--out", "x", "--episodes", "two"], "Invalid value for '--episodes'"),
    (["collect", "--out", "x"], "Missing option '--preset'"),
    (["train", "--data", "d", "--out", "o"], "Missing argument"),
    (["no-such-command"], "No such command"),
]


@pytest.mark.skipif(not ENTRY_POINT.exists(), reason="the fusiondrive entry point is not installed")
@pytest.mark.parametrize(("args", "message"), USAGE_ERRORS)
def test_usage_errors_are_short(tmp_path: Path, args: list[str], message: str) -> None:
    result = _run(args)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.splitlines()) <= 6
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(("args", "message"), USAGE_ERRORS[:2])
def test_usage_errors_without_click_or_ray(args: list[str], message: str) -> None:
    result = _run(args, blocked=True)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr


def test_user_error_without_click_or_ray(tmp_path: Path) -> None:
    result = _run(["collect", "--preset", "huge", "--out", str(tmp_path / "x")], blocked=True)
    assert result.returncode == 2
    assert result.stderr.strip().startswith("error: unknown collect preset 'huge'")
    assert len(result.stderr.strip().splitlines()) == 1


def test_import_fusiondrive_registers_the_env() -> None:
    code = "import fusiondrive, gymnasium; print(fusiondrive.ENV_ID in gymnasium.registry)"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=120
    )
    assert result.stdout.strip() == "True", result.stderr
