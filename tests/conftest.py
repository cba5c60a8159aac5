"""Suite-wide collection rules.

``bash run.sh test`` spreads the tests over one pytest-xdist worker per core (``--dist
loadgroup``). Tests that start a local Ray instance share one group, so two workers never start
two Ray heads on this machine at once.

The workers take tests in collection order, so the longest files go first (longest-first keeps
one worker from starting a two-minute test while the other has nothing left). The order is by
``PYTEST_ADDOPTS=--durations=40 bash run.sh test``; a file missing from it only runs later.
"""

import os
import secrets
import shutil
import tempfile
from pathlib import Path

import pytest

LONGEST_FIRST = (
    "tests/pipeline/test_study.py",  # its first test builds the finished study two others share
    "tests/pipeline/test_demo.py",
    "tests/eval/test_baselines_drive.py",
    "tests/pipeline/test_study_golden.py",
    "tests/data/test_collect.py",
    "tests/algos/test_constrained_toy.py",
    "tests/eval/test_end_to_end.py",
    "tests/test_executor.py",
    "tests/eval/test_ray_backend.py",
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("ray"):
            item.add_marker(pytest.mark.xdist_group("ray"))

    def rank(item) -> int:
        path = item.nodeid.split("::", 1)[0]
        return LONGEST_FIRST.index(path) if path in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: the tests of one file keep their order


_ray_token_dir: str | None = None


def pytest_configure(config):
    """One Ray authentication token for this test process, in a temporary file. From Ray 2.61 on,
    token authentication is the default: a bare ``ray.init()`` writes a token to ~/.ray/auth_token
    and ``ray start --head`` refuses to start without one, so the local-cluster test failed on a
    machine where no earlier test had written that file. With the token named here every Ray the
    suite starts (in process or ``ray start``) uses the same one, and nothing is written to the
    home directory. Older Rays ignore the variable; a token the user set is kept."""
    global _ray_token_dir
    if "RAY_AUTH_TOKEN" in os.environ or "RAY_AUTH_TOKEN_PATH" in os.environ:
        return
    _ray_token_dir = tempfile.mkdtemp(prefix="fusiondrive-ray-token-")
    token = Path(_ray_token_dir) / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)


def pytest_unconfigure(config):
    if _ray_token_dir is not None:
        os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        shutil.rmtree(_ray_token_dir, ignore_errors=True)
