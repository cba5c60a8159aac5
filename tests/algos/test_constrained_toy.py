"""A constrained problem with a known answer: one-step episodes where the high-reward action is
unsafe (reward 1, cost 1) and the majority behaviour, the safe one pays 0.5 at no cost. Under a
budget of 0.1 every constrained method must pick the safe action; plain BC on all the data
(and bc-safe's own network without its trajectory filter) leans to the unsafe one."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from fusiondrive.algos.bc_safe import safe_episodes
from fusiondrive.algos.registry import get_algorithm
from tests.algos.helpers_baselines import SAFE_ACTION, batch_for, make_algorithm, one_step_constrained

torch.set_num_threads(1)

BUDGET = 0.1
FAST_Q = dict(pid_ki=0.05, actor_lr=1e-3, critic_lr=1e-3, vae_lr=1e-3)
CONSTRAINED = {
    "bcq-lag": (400, dict(FAST_Q, num_candidates=10, vae_lr=3e-3)),
    "bear-lag": (400, FAST_Q),
    "cpq": (400, FAST_Q),
    "cdt": (150, dict(batch_size=64, context_length=1)),
    # Acting with the mode alone: the weighted behaviour cloning must choose the safe action
    # (without FISOR's lowest-Q_h pick among candidates).
    "fisor": (200, dict(tau=0.05, lr=1e-3, critic_lr=1e-3, act_candidates=1)),
}


def _safe_fraction(algo, data) -> float:
    policy = algo.policy()
    states = np.unique(data.obs["state"], axis=0, return_index=True)[1]
    policy.reset(len(states))
    actions = policy.act({m: v[states] for m, v in data.obs.items()})
    # The toy's cost is 1 exactly when the first action component is positive.
    return float((actions[:, 0] < 0).mean())


def _train(name, data, steps, overrides, steps_pool=None):
    torch.manual_seed(0)
    algo = make_algorithm(name, data, cost_limit=BUDGET, **overrides)
    rng = np.random.default_rng(0)
    for step in range(steps):
        if steps_pool is None:
            batch = batch_for(name, algo, data, rng)
        else:
            batch = data.transition_batch(algo.config.batch_size, rng, steps=steps_pool)
        algo.update(batch, step)
    return algo


@pytest.mark.parametrize("name", sorted(CONSTRAINED))
def test_constrained_methods_choose_the_safe_action(name):
    data = one_step_constrained()
    steps, overrides = CONSTRAINED[name]
    algo = _train(name, data, steps, overrides)
    assert _safe_fraction(algo, data) == 1.0


def test_plain_bc_leans_unsafe_and_bc_safe_filter_fixes_it():
    data = one_step_constrained()
    plain = _train("bc-safe", data, 300, {})
    assert _safe_fraction(plain, data) == 0.0

    episodes = safe_episodes(data.episode_costs, np.arange(len(data.episode_starts)), BUDGET)
    assert 0 < len(episodes) < len(data.episode_starts)
    safe = _train("bc-safe", data, 300, {}, steps_pool=data.episode_starts[episodes])
    assert _safe_fraction(safe, data) == 1.0
    policy = safe.policy()
    policy.reset(1)
    action = policy.act({m: v[:1] for m, v in data.obs.items()})[0]
    np.testing.assert_allclose(action, SAFE_ACTION, atol=0.15)


@pytest.mark.parametrize("name", ["icil", "bnn", "gsa"])
def test_safe_imitation_methods_learn_the_safe_action_from_their_selection(name):
    """Each method's own ``select_episodes`` (the trainer's hook) decides what it imitates."""
    data = one_step_constrained()
    cls = get_algorithm(name).cls
    dataset = SimpleNamespace(manifest={"cost_limit": BUDGET}, episode_costs=data.episode_costs)
    all_episodes = np.arange(len(data.episode_starts))
    fractions = {}
    for switch in (True, False):
        config = make_algorithm(name, data, safe_episodes_only=switch).config
        episodes = cls.select_episodes(dataset, config, all_episodes)
        algo = _train(
            name, data, 300, {"safe_episodes_only": switch}, steps_pool=data.episode_starts[episodes]
        )
        fractions[switch] = _safe_fraction(algo, data)
    assert fractions == {True: 1.0, False: 0.0}
