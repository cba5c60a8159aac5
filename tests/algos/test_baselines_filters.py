"""bc-safe's trajectory filter and CDT's return relabelling."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from fusiondrive.algos.bc_safe import BCSafe, BCSafeConfig, safe_episodes
from fusiondrive.algos.cdt import relabel_infeasible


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


def test_relabelling_keeps_targets_feasible():
    gen = torch.Generator().manual_seed(0)
    size, horizon, max_return = 64, 5, 3.0
    rtg = torch.rand(size, horizon, generator=gen).cumsum(1).flip(1) * 0.5  # decreasing like a suffix sum
    ctg = torch.rand(size, horizon, generator=gen).round().cumsum(1).flip(1)
    mask = torch.ones(size, horizon, dtype=torch.bool)
    mask[:8, :2] = False  # left padding
    rtg, ctg = rtg * mask, ctg * mask
    new_rtg, relabelled = relabel_infeasible(rtg, ctg, mask, max_return, prob=1.0, generator=gen)
    assert relabelled.any()
    r_last, c_last = rtg[:, -1], ctg[:, -1]
    for i in torch.nonzero(relabelled).flatten().tolist():
        # The behaviour shown is the best return reached within this window's cost target ...
        within_budget = c_last <= c_last[i]
        assert r_last[within_budget].max() == r_last[i]
        # ... and its target pair asks at least that return, at most the dataset's best.
        assert r_last[i] <= new_rtg[i, -1] <= max_return + 1e-6
    # Cost targets are never touched; returns only in relabelled windows, by one shift, padding stays 0.
    untouched = ~relabelled
    torch.testing.assert_close(new_rtg[untouched], rtg[untouched])
    shift = new_rtg - rtg
    torch.testing.assert_close(
        shift[relabelled][:, -1:].expand(-1, horizon) * mask[relabelled], shift[relabelled]
    )
    assert (new_rtg[~mask] == 0).all()


def test_relabelling_probability_zero_changes_nothing():
    rtg = torch.rand(10, 3)
    ctg = torch.rand(10, 3)
    mask = torch.ones(10, 3, dtype=torch.bool)
    new_rtg, relabelled = relabel_infeasible(rtg, ctg, mask, 5.0, prob=0.0)
    assert not relabelled.any()
    torch.testing.assert_close(new_rtg, rtg)
