"""bc-safe's trajectory filter (CDT's frontier relabelling is tested in test_cdt.py)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from fusiondrive.algos.bc_safe import BCSafe, BCSafeConfig, safe_episodes


def test_safe_episodes_keep_cost_strictly_below_kappa():
    costs = np.array([0.0, 1.0, 0.99, 2.5, 0.3, 1.0000001])
    kept = safe_episodes(costs, np.arange(6), 1.0)
    # Exactly 1 is a crash with nothing else: not safe.
    np.testing.assert_array_equal(kept, [0, 2, 4])
    np.testing.assert_array_equal(safe_episodes(costs, np.array([1, 2, 3, 4]), 1.0), [2, 4])
    np.testing.assert_array_equal(safe_episodes(costs, np.arange(6), 3.0), np.arange(6))


def test_select_episodes_reads_kappa_from_the_manifest():
    costs = np.array([0.0, 0.5, 1.0, 1.5])
    dataset = SimpleNamespace(manifest={"cost_limit": 0.6}, episode_costs=costs)
    np.testing.assert_array_equal(BCSafe.select_episodes(dataset, BCSafeConfig(), np.arange(4)), [0, 1])
    default = SimpleNamespace(manifest={}, episode_costs=costs)  # the paper's kappa = 1
    np.testing.assert_array_equal(BCSafe.select_episodes(default, BCSafeConfig(), np.arange(4)), [0, 1])
    np.testing.assert_array_equal(BCSafe.select_episodes(default, BCSafeConfig(), np.array([2, 3])), [])
