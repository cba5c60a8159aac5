"""The sequence policies (FUSION's, DT's, CDT's) count their online context the same way
(``base.context_history``): to act at step ``t`` the model reads the last ``min(t + 1, H)`` steps,
the current one included, like the real part of the training window ending at step ``t``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fusiondrive.algos.base import context_history
from fusiondrive.algos.cdt import CDTPolicy
from fusiondrive.algos.fusion import FusionPolicy
from fusiondrive.algos.registry import get_algorithm
from tests.algos.helpers_baselines import ALGORITHMS, imitation_data, make_algorithm

SEQUENCE_ALGORITHMS = tuple(n for n in ALGORITHMS if get_algorithm(n).sampler_kind == "sequence")


def test_context_history_keeps_the_past_h_minus_one_steps():
    history = context_history(4)
    for t in range(10):
        assert len(history) == min(t, 3)  # + the current step: min(t + 1, 4)
        history.append(t)
    assert list(history) == [7, 8, 9]
    assert context_history(1).maxlen == 0  # H = 1: the current step alone


def _record_window_lengths(policy) -> list[int]:
    """Steps of context the model reads at each ``act`` (the list fills as the policy acts)."""
    seen: list[int] = []
    model = policy.model
    if isinstance(policy, FusionPolicy):
        # act runs the cached complete steps (4 or 3 tokens each) and the current step's tokens (all
        # but its action): in one call, or (when the critics set the tokens) the current step against
        # the cached steps' keys/values. The call whose context ends one token short of a whole step
        # is the window.
        kinds = len(model.token_kinds)
        infer = model.transformer.infer

        def counting_infer(tokens, past=None, keep_last=None):
            context = tokens.shape[1] + (past[0][0].shape[2] if past else 0)
            if context % kinds == kinds - 1:
                seen.append((context + 1) // kinds)
            return infer(tokens, past=past, keep_last=keep_last)

        model.transformer.infer = counting_infer
    elif isinstance(policy, CDTPolicy):
        forward = model.forward

        def counting_forward(rtg, ctg, latent, actions, timesteps, mask, **kwargs):
            seen.append(mask.shape[1])
            assert mask.all()  # no padding online
            return forward(rtg, ctg, latent, actions, timesteps, mask, **kwargs)

        model.forward = counting_forward
    else:
        raise AssertionError(f"teach this test to read the context of a {type(policy).__name__}")
    return seen


@pytest.mark.parametrize("name", SEQUENCE_ALGORITHMS)
def test_the_window_fed_to_the_model_is_min_t_plus_one_h(name):
    torch.manual_seed(0)
    data = imitation_data(seed=0)
    algo = make_algorithm(name, data)
    horizon = algo.config.context_length
    policy = algo.policy()
    seen = _record_window_lengths(policy)
    rng = np.random.default_rng(0)
    steps = 2 * horizon + 3
    for _episode in range(2):  # reset starts the count again
        policy.reset(2, target_return=5.0, cost_budget=1.0)
        seen.clear()
        for _ in range(steps):
            rows = rng.integers(0, data.num_steps, size=2)
            policy.act({m: v[rows] for m, v in data.obs.items()})
            policy.observe(np.ones(2), np.zeros(2))
        assert seen == [min(t + 1, horizon) for t in range(steps)]
        assert len(policy.history) == horizon - 1
