import math

import pytest
import torch

from fusiondrive.models.distributions import TanhGaussian
from fusiondrive.models.heads import (
    GaussianHead,
    bisimulation_distance,
    bisimulation_loss,
    wasserstein2_diag,
)
from fusiondrive.models.optim import warmup_lr


def test_tanh_gaussian_log_prob_matches_numeric_change_of_variables():
    # p_a(a) = p_u(atanh a) * |d atanh(a) / da|, derivative taken numerically.
    mean = torch.tensor([[0.3, -1.2]], dtype=torch.float64)
    log_std = torch.tensor([[-0.5, 0.2]], dtype=torch.float64)
    dist = TanhGaussian(mean, log_std)
    action = torch.tensor([[0.7, -0.95]], dtype=torch.float64)
    eps = 1e-6
    normal = torch.distributions.Normal(mean, log_std.exp())
    numeric = 0.0
    for i in range(2):
        a = action[0, i].item()
        jac = (math.atanh(a + eps) - math.atanh(a - eps)) / (2 * eps)
        numeric += normal.log_prob(torch.atanh(action))[0, i].item() + math.log(jac)
    assert abs(dist.log_prob(action).item() - numeric) < 1e-6


def test_tanh_gaussian_density_integrates_to_one():
    dist = TanhGaussian(torch.tensor([[0.4]]), torch.tensor([[-0.3]]))
    grid = torch.linspace(-1 + 1e-4, 1 - 1e-4, 20001).view(-1, 1)
    density = dist.log_prob(grid).exp()
    total = torch.trapezoid(density, grid.squeeze(1)).item()
    assert abs(total - 1.0) < 1e-3


def test_w2_known_cases():
    mean = torch.tensor([[1.0, 2.0]])
    std = torch.tensor([[0.5, 0.5]])
    assert wasserstein2_diag(mean, std, mean, std).item() < 1e-5
    # Same spread, shifted by (3, 4): W2 is the shift's length.
    shifted = mean + torch.tensor([[3.0, 4.0]])
    torch.testing.assert_close(wasserstein2_diag(mean, std, shifted, std), torch.tensor([5.0]))
    # Same mean: W2 = ||std1 - std2||.
    torch.testing.assert_close(
        wasserstein2_diag(mean, std, mean, torch.tensor([[1.5, 0.5]])), torch.tensor([1.0])
    )


def test_w2_matches_monte_carlo_in_one_dimension():
    # In 1-D the optimal coupling is the quantile (sorted) coupling.
    torch.manual_seed(0)
    m1, s1, m2, s2 = 0.5, 1.3, -1.0, 0.4
    x = torch.sort(m1 + s1 * torch.randn(400_000)).values
    y = torch.sort(m2 + s2 * torch.randn(400_000)).values
    monte_carlo = (x - y).pow(2).mean().sqrt()
    closed = wasserstein2_diag(torch.tensor([m1]), torch.tensor([s1]), torch.tensor([m2]), torch.tensor([s2]))
    assert abs(closed.item() - monte_carlo.item()) < 0.01


def test_bisim_distance_pairs_each_sample_with_its_permuted_partner():
    rewards = torch.tensor([1.0, 3.0, 0.0])
    costs = torch.tensor([0.0, 1.0, 0.5])
    mean = torch.tensor([[0.0], [3.0], [0.0]])
    std = torch.ones(3, 1)
    perm = torch.tensor([1, 2, 0])
    d = bisimulation_distance(rewards, costs, mean, std, perm, cost_weight=2.0, dynamics_weight=0.5)
    expected = torch.tensor(
        [
            abs(1 - 3) + 2 * abs(0 - 1) + 0.5 * 3.0,
            abs(3 - 0) + 2 * abs(1 - 0.5) + 0.5 * 3.0,
            abs(0 - 1) + 2 * abs(0.5 - 0) + 0.5 * 0.0,
        ]
    )
    torch.testing.assert_close(d, expected)
    assert torch.allclose(
        bisimulation_distance(rewards, costs, None, None, perm, 2.0, 0.0),
        expected - torch.tensor([1.5, 1.5, 0.0]),
    )


def test_bisim_loss_gradient_only_through_the_first_side():
    z = torch.tensor([[1.0, 0.0], [0.0, 2.0], [4.0, 1.0]], requires_grad=True)
    perm = torch.tensor([1, 2, 0])
    target = torch.tensor([1.0, 0.5, 2.0])
    bisimulation_loss(z, perm, target).backward()
    # Analytic gradient with z[perm] held constant: 2 (|z_i - z_p|_1 - d_i) sign(z_i - z_p) / N.
    zd = z.detach()
    diff = zd - zd[perm]
    expected = 2 * (diff.abs().sum(-1, keepdim=True) - target[:, None]) * diff.sign() / 3
    torch.testing.assert_close(z.grad, expected)


def test_bisim_loss_per_dim_scale_uses_the_mean_absolute_gap():
    z = torch.tensor([[1.0, 0.0], [0.0, 2.0], [4.0, 1.0]])
    perm = torch.tensor([1, 2, 0])
    target = torch.tensor([1.0, 0.5, 2.0])
    # Gaps |z_i - z_perm[i]|: [1, 2], [4, 1], [3, 1] -> means 1.5, 2.5, 2.0.
    expected = ((torch.tensor([1.5, 2.5, 2.0]) - target) ** 2).mean()
    torch.testing.assert_close(bisimulation_loss(z, perm, target, mean_over_dims=True), expected)
    # The per-dim W2 equals the plain W2 of mean and std divided by sqrt(D).
    m1, m2, s1, s2 = torch.randn(4), torch.randn(4), torch.rand(4) + 0.1, torch.rand(4) + 0.1
    torch.testing.assert_close(
        wasserstein2_diag(m1 / 2, s1 / 2, m2 / 2, s2 / 2), wasserstein2_diag(m1, s1, m2, s2) / 2
    )


def test_gaussian_head_starts_near_unit_std_and_warmup_is_linear():
    head = GaussianHead(8, 3)
    _, log_std = head(torch.randn(4, 8))
    assert log_std.abs().max() < 0.1
    assert warmup_lr(1.0, 0, 4) == 0.25 and warmup_lr(1.0, 3, 4) == 1.0 and warmup_lr(1.0, 100, 4) == 1.0


def test_mean_only_paths_match_the_full_heads():
    from fusiondrive.models.heads import PolicyHead

    x = torch.randn(5, 8)
    head = GaussianHead(8, 3)
    torch.nn.init.normal_(head.linear.weight)
    torch.testing.assert_close(head.mean(x), head(x)[0])
    policy = PolicyHead(8, 2)
    torch.testing.assert_close(policy.mode(x), policy(x).mode())


def test_saturated_data_actions_drag_a_pre_tanh_fit_but_not_an_action_space_fit():
    """Why bnn and gsa fit their Gaussians on the action itself: in one ambiguous state the data
    throttle is 0.1 on 90% of the steps and exactly 1 (the clip) on 10%. The likelihood fit on
    the action recovers their mean (0.19); the pre-tanh fit puts the clipped steps at atanh(1 -
    1e-6) = 7.3 and its mode drives at two thirds throttle."""
    from fusiondrive.models.distributions import action_distribution

    actions = torch.tensor([[0.1]] * 90 + [[1.0]] * 10)
    modes = {}
    for likelihood in ("action", "pre-tanh"):
        raw_mean = torch.zeros(1, requires_grad=True)
        raw_log_std = torch.zeros(1, requires_grad=True)
        optimizer = torch.optim.Adam([raw_mean, raw_log_std], lr=0.05)
        for _ in range(1500):
            dist = action_distribution(likelihood, raw_mean.expand(100, 1), raw_log_std.expand(100, 1))
            loss = -dist.log_prob(actions).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        modes[likelihood] = float(action_distribution(likelihood, raw_mean, raw_log_std).mode())
    assert abs(modes["action"] - 0.19) < 0.02, modes
    assert modes["pre-tanh"] > 0.6, modes


def test_an_unknown_action_likelihood_is_a_one_line_error():
    from fusiondrive.errors import UserError
    from fusiondrive.models.distributions import check_action_likelihood

    with pytest.raises(UserError, match="action_likelihood must be one of action, pre-tanh"):
        check_action_likelihood("laplace")
