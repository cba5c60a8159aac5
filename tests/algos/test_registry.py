"""The registry imports every listed algorithm module; a missing one is an error, not a gap."""

from __future__ import annotations

import pytest

from fusiondrive.algos import registry


def test_a_missing_algorithm_module_fails_loudly(monkeypatch):
    monkeypatch.setattr(
        registry, "ALGORITHM_MODULES", (*registry.ALGORITHM_MODULES, "fusiondrive.algos.nope")
    )
    with pytest.raises(ModuleNotFoundError, match="fusiondrive.algos.nope"):
        registry.list_algorithms()
