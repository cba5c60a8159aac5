"""The safe imitation baselines share one safe-episode selection, switchable off."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from fusiondrive.algos.presets import build_config
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.algos.safe_imitation import SafeEpisodeSelection
from fusiondrive.errors import UserError

SAFE_IMITATION = ("bc-safe", "icil", "bnn", "gsa")


@pytest.mark.parametrize("name", SAFE_IMITATION)
def test_safe_imitation_methods_share_the_selection_and_can_turn_it_off(name):
    entry = get_algorithm(name)
    assert issubclass(entry.cls, SafeEpisodeSelection)
    costs = np.array([0.0, 0.5, 1.0, 3.0, 0.2])
    dataset = SimpleNamespace(manifest={"cost_limit": 1.0}, episode_costs=costs)
    quick = build_config(entry, "quick")
    assert quick.safe_episodes_only is True  # the quick preset trains on safe episodes
    np.testing.assert_array_equal(entry.cls.select_episodes(dataset, quick, np.arange(5)), [0, 1, 4])
    # A held-out split is respected: only the given episodes are considered.
    np.testing.assert_array_equal(entry.cls.select_episodes(dataset, quick, np.array([1, 2, 3])), [1])
    everything = build_config(entry, "quick", overrides={"safe_episodes_only": False})
    np.testing.assert_array_equal(entry.cls.select_episodes(dataset, everything, np.arange(5)), np.arange(5))
    # A value that is not a bool is a one-line error (``--set safe_episodes_only=yes``) ...
    with pytest.raises(UserError, match="safe_episodes_only"):
        build_config(entry, "quick", overrides={"safe_episodes_only": "yes"})
    # ... also for a config built in code, when the trainer asks for the episodes.
    not_a_bool = dataclasses.replace(quick, safe_episodes_only="yes")
    with pytest.raises(UserError, match="safe_episodes_only must be true or false"):
        entry.cls.select_episodes(dataset, not_a_bool, np.arange(5))
