"""FISOR's own pieces on hand-made numbers: the reversed expectile pulls V_h to the lower tail of
Q_h, the HJ backup, the feasible/infeasible weighting rule, and acting by the lowest Q_h. The
interface (training, acting, checkpoint round trip, the trainer) is covered with every other
algorithm in test_baselines.py and test_baselines_trainer.py; the safe choice on a constrained
toy in test_constrained_toy.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fusiondrive.algos.fisor import (
    FISORConfig,
    constraint_signal,
    expectile_loss,
    feasibility_target,
    policy_weights,
    reversed_expectile_loss,
)
from fusiondrive.algos.registry import get_algorithm, list_algorithms
from fusiondrive.errors import UserError
from fusiondrive.models.distributions import BoundedGaussian, TanhGaussian
from tests.algos.helpers_baselines import batch_for, imitation_data, make_algorithm

torch.set_num_threads(1)


def test_registered_as_a_transition_method():
    assert "fisor" in list_algorithms()
    entry = get_algorithm("fisor")
    assert entry.sampler_kind == "transition" and entry.family == "fisor"


def _fit_scalar(loss_fn, samples: torch.Tensor, expectile: float) -> float:
    """The V minimizing ``mean(loss(samples - V))``, by gradient descent from the mean."""
    v = samples.mean().clone().requires_grad_(True)
    optimizer = torch.optim.SGD([v], lr=0.2)
    for _ in range(2000):
        optimizer.zero_grad()
        loss_fn(samples - v, expectile).mean().backward()
        optimizer.step()
    return float(v.detach())


def test_reversed_expectile_pulls_v_to_the_lower_tail_and_plain_to_the_upper():
    # Q_h of the actions the data shows at one state: most stay safe (-1), a few violate.
    q_h = torch.tensor([-1.0, -1.0, -0.8, -0.5, 0.0, 2.0, 5.0, 10.0])
    mean = float(q_h.mean())
    low = _fit_scalar(reversed_expectile_loss, q_h, 0.9)
    lower = _fit_scalar(reversed_expectile_loss, q_h, 0.99)
    high = _fit_scalar(expectile_loss, q_h, 0.9)
    assert q_h.min() < lower < low < mean < high < q_h.max()
    assert lower < -0.5  # at tau = 0.99 close to the smallest values
    # tau = 0.5 is the mean for both (the squared loss).
    assert _fit_scalar(reversed_expectile_loss, q_h, 0.5) == pytest.approx(mean, abs=1e-4)
    # The asymmetry itself: V above Q (u = Q - V < 0) costs tau in the reversed loss.
    u = torch.tensor([-1.0, 1.0])
    torch.testing.assert_close(reversed_expectile_loss(u, 0.9), torch.tensor([0.9, 0.1]))
    torch.testing.assert_close(expectile_loss(u, 0.9), torch.tensor([0.1, 0.9]))


def test_constraint_signal_and_hj_backup():
    h = constraint_signal(torch.tensor([0.0, 0.02, 1.0, 0.3]), violation_cost=0.0, violation_h=25.0)
    torch.testing.assert_close(h, torch.tensor([-1.0, 25.0, 25.0, 25.0]))
    h_crash_only = constraint_signal(torch.tensor([0.0, 0.02, 1.0, 0.3]), 0.5, 25.0)
    torch.testing.assert_close(h_crash_only, torch.tensor([-1.0, -1.0, 25.0, -1.0]))

    gamma = 0.9
    h = torch.tensor([-1.0, -1.0, 25.0, -1.0])
    next_v_h = torch.tensor([-1.0, 10.0, -1.0, 10.0])
    dones = torch.tensor([0.0, 0.0, 0.0, 1.0])
    expected = torch.tensor(
        [
            -1.0,  # safe now and after: stays at -1
            0.1 * -1.0 + 0.9 * 10.0,  # safe now, a violation ahead: its discounted value
            0.1 * 25.0 + 0.9 * 25.0,  # violating now: the max keeps the current violation
            -1.0,  # terminal: h alone, nothing is owed after
        ]
    )
    torch.testing.assert_close(feasibility_target(h, next_v_h, dones, gamma), expected)


def test_policy_weights_follow_the_feasible_and_infeasible_rule():
    c = FISORConfig(
        reward_temperature=3.0, cost_temperature=5.0, reward_weight_max=100.0, cost_weight_max=150.0
    )
    # Rows: feasible state, action keeps it, advantage 0.2 | feasible, action leaves it (Q_h > 0)
    # | infeasible, action lowers the risk by 0.5 | infeasible, action riskier than V_h |
    # feasible, huge advantage (clipped) | infeasible, huge risk reduction (clipped) |
    # on the boundary V_h = 0 (feasible), negative advantage.
    q_r = torch.tensor([1.2, 5.0, -3.0, 9.0, 50.0, 0.0, 0.0])
    v_r = torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    q_h = torch.tensor([-0.8, 0.3, 1.5, 3.0, -1.0, -1.0, -1.0])
    v_h = torch.tensor([-0.5, -0.5, 2.0, 2.0, -1.0, 20.0, 0.0])
    weights = policy_weights(q_r, v_r, q_h, v_h, c)
    expected = torch.tensor(
        [math.exp(3.0 * 0.2), 0.0, math.exp(5.0 * 0.5), 1.0, 100.0, 150.0, math.exp(-3.0)]
    )
    torch.testing.assert_close(weights, expected)
    # Outside the feasible region the reward does not count; inside, the risk only as the gate.
    other_q_r = q_r.clone()
    other_q_r[2:4] = torch.tensor([40.0, -40.0])
    torch.testing.assert_close(policy_weights(other_q_r, v_r, q_h, v_h, c)[2:4], expected[2:4])
    assert torch.isfinite(policy_weights(q_r * 1e6, v_r, q_h, v_h * 1e6, c)).all()


def test_a_few_updates_are_finite_and_move_every_trained_network():
    torch.manual_seed(0)
    data = imitation_data(seed=0)
    algo = make_algorithm("fisor", data)
    trained = ("actor", "reward_critic", "feasibility_critic", "reward_value", "feasibility_value")
    targets = ("reward_critic_target", "feasibility_critic_target")
    before = {k: [p.detach().clone() for p in algo.modules()[k].parameters()] for k in trained + targets}
    rng = np.random.default_rng(0)
    for step in range(3):
        metrics = algo.update(batch_for("fisor", algo, data, rng), step)
        assert all(np.isfinite(v) for v in metrics.values()), metrics
    for name, params in before.items():
        after = list(algo.modules()[name].parameters())
        assert any(not torch.equal(b, a) for b, a in zip(params, after, strict=True)), name
    assert 0.0 <= metrics["feasible_fraction"] <= 1.0
    # The toy's cost is 1 when the throttle exceeds 0.5: a share of the batch violates.
    assert 0.0 < metrics["violation_fraction"] < 1.0


def test_acts_with_the_candidate_of_lowest_feasibility_value():
    torch.manual_seed(1)
    data = imitation_data(seed=1)
    algo = make_algorithm("fisor", data, act_candidates=6)
    rng = np.random.default_rng(1)
    for step in range(3):
        algo.update(batch_for("fisor", algo, data, rng), step)
    obs = {m: torch.as_tensor(v[:4]) for m, v in data.obs.items()}
    with torch.no_grad():
        features = algo.encoder(obs)
        dist = algo.actor(features)
        chosen = algo.act(obs)
        for row in range(4):
            candidates = dist.mean[row] + dist.log_std[row].exp() * algo.act_noise  # "action" likelihood
            candidates = candidates.clamp(-1.0, 1.0)
            f = features[row : row + 1].expand(len(candidates), -1)
            q_h = algo.feasibility_critic_target(f, candidates).max(0).values
            torch.testing.assert_close(chosen[row], candidates[q_h.argmin()])
        torch.testing.assert_close(algo.act_noise[0], torch.zeros(2))  # candidate 0 is the mode
        algo.act_noise = algo.act_noise[:1]
        torch.testing.assert_close(algo.act(obs), dist.mode())


def test_distributions_give_their_action_at_fixed_noise():
    mean, log_std = torch.tensor([[0.5, -0.9]]), torch.tensor([[0.0, -1.0]])
    noise = torch.tensor([[0.0, 0.0], [0.2, 0.1], [2.0, -1.0]])
    bounded = BoundedGaussian(mean, log_std).at_noise(noise)
    expected = torch.tensor([[0.5, -0.9], [0.7, -0.9 + 0.1 * math.exp(-1.0)], [1.0, -1.0]])  # clipped
    torch.testing.assert_close(bounded, expected)
    squashed = TanhGaussian(mean, log_std)
    torch.testing.assert_close(squashed.at_noise(noise[:1]), squashed.mode())
    torch.testing.assert_close(squashed.at_noise(noise[1:2]), torch.tanh(mean + log_std.exp() * noise[1:2]))


@pytest.mark.parametrize(
    "field, value",
    [("feasibility_expectile", 0.3), ("reward_expectile", 1.0), ("violation_h", 0.0), ("act_candidates", 0),
     ("action_likelihood", "laplace")],
)  # fmt: skip
def test_bad_config_is_a_user_error(field, value):
    with pytest.raises(UserError, match=field):
        FISORConfig(**{field: value})
