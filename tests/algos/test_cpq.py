"""CPQ's cost backup and its config checks (the driving behaviour: tests/eval/test_baselines_drive.py)."""

from __future__ import annotations

import pytest
import torch

from fusiondrive.algos.cpq import CPQConfig
from fusiondrive.errors import UserError
from tests.algos.helpers_baselines import imitation_data, make_algorithm


def _constant_target_critics(algo, values: tuple[float, float]) -> None:
    """Each target cost critic outputs its constant: last layer zeroed, bias set."""
    with torch.no_grad():
        for head, value in zip(algo.cost_critic_target.heads, values, strict=True):
            last = [m for m in head.modules() if isinstance(m, torch.nn.Linear)][-1]
            last.weight.zero_()
            last.bias.fill_(value)


@pytest.mark.parametrize(("reduce", "expected"), [("min", 0.05), ("max", 0.5)])
def test_the_backup_reduces_the_twin_target_cost_critics(reduce, expected):
    """The max over the twins is the pessimistic variant that kept Q_c above the threshold on
    every state at the quick scale; the default is the min."""
    algo = make_algorithm("cpq", imitation_data(), cost_target_reduce=reduce)
    _constant_target_critics(algo, (0.05, 0.5))
    features = torch.randn(7, algo.cost_critic_target.heads[0][0].in_features - 2)
    actions = torch.zeros(7, 2)
    torch.testing.assert_close(algo.target_cost_value(features, actions), torch.full((7,), expected))


def test_cpq_defaults_and_config_check():
    config = CPQConfig()
    assert config.cost_target_reduce == "min" and config.vae_kl_weight == 0.01
    with pytest.raises(UserError, match="cost_target_reduce"):
        CPQConfig(cost_target_reduce="mean")
