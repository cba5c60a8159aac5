"""Suite-wide collection rules.

``bash run.sh test`` spreads the tests over one pytest-xdist worker per core (``--dist
loadgroup``). Tests that start a local Ray instance share one group, so two workers never start
two Ray heads on this machine at once.

The workers take tests in collection order, so the longest files go first (longest-first keeps
one worker from starting a two-minute test while the other has nothing left). The order is by
``PYTEST_ADDOPTS=--durations=40 bash run.sh test``; a file missing from it only runs later.
"""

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
