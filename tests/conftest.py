"""Suite-wide collection rules.

``bash run.sh test`` spreads the tests over one pytest-xdist worker per core (``--dist
loadgroup``). Tests that start a local Ray instance share one group, so two workers never start
two Ray heads on this machine at once.
"""

import pytest


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("ray"):
            item.add_marker(pytest.mark.xdist_group("ray"))
