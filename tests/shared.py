"""Expensive read-only test inputs (a collected dataset, a finished study) made once per test
session and shared by both pytest-xdist workers of ``bash run.sh test``."""

from __future__ import annotations

import fcntl
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest


def built_once(tmp_path_factory: pytest.TempPathFactory, name: str, build: Callable[[Path], None]) -> Path:
    """``build(path)`` (``path`` does not exist yet) run once per test session, under a lock in
    the temporary root the workers share; the others wait and get the same ``path``. Tests only
    read what it holds (copy it to change it). A build that failed midway is redone by the next
    caller, since its marker is written only after it returned."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # each worker's basetemp is a sibling under the session's root
    target = root / f"shared-{name}"
    built = root / f"shared-{name}.built"
    with (root / f"shared-{name}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not built.exists():
            if target.exists():
                shutil.rmtree(target)
            build(target)
            built.touch()
    return target
