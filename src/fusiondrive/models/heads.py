"""Prediction heads of the CEWM and the pieces of the CBL loss.

- ``GaussianHead``: diagonal Gaussian (mean, soft-clamped log-std), used for the reward and
  cost critics and for each factorized dynamics component.
- ``joint_forward``: several ``GaussianHead``s on one input in one matrix product.
- ``PolicyHead``: tanh-squashed Gaussian over actions.
- ``wasserstein2_diag``: closed-form W2 between diagonal Gaussians.
- ``bisimulation_loss``: ``(||z1 - sg(z2)||_1 - d)^2`` for permutation pairs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from fusiondrive.models.distributions import LOG_STD_MAX, LOG_STD_MIN, TanhGaussian, clamp_log_std

# The raw log-std that clamp_log_std maps to 0 (std 1).
_UNIT_STD_RAW = math.atanh(2.0 * (0.0 - LOG_STD_MIN) / (LOG_STD_MAX - LOG_STD_MIN) - 1.0)


class GaussianHead(nn.Module):
    """``x [..., width]`` -> ``(mean, log_std)`` each ``[..., dim]``."""

    def __init__(self, width: int, dim: int):
        super().__init__()
        self.dim = dim
        self.linear = nn.Linear(width, 2 * dim)
        # Start near N(0, 1): a default-initialized layer's raw log-std of about +-1 maps to stds
        # from 0.015 to 4 through the soft clamp, giving NLLs in the thousands on the first steps.
        with torch.no_grad():
            self.linear.weight.mul_(0.01)
            self.linear.bias.zero_()
            self.linear.bias[dim:] = _UNIT_STD_RAW

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.linear(x).chunk(2, dim=-1)
        return mean, clamp_log_std(log_std)

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Just the mean (online inference), without computing the log-std half."""
        return nn.functional.linear(x, self.linear.weight[: self.dim], self.linear.bias[: self.dim])


def joint_forward(heads: Sequence[GaussianHead], x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Every head's ``(mean, log_std)`` on the same input through one matrix product: the same numbers
    as calling each head, with one large product in place of several small ones (and their backward)."""
    weight = torch.cat([head.linear.weight for head in heads])
    bias = torch.cat([head.linear.bias for head in heads])
    outputs = nn.functional.linear(x, weight, bias).split([2 * head.dim for head in heads], dim=-1)
    pairs = []
    for output in outputs:
        mean, log_std = output.chunk(2, dim=-1)
        pairs.append((mean, clamp_log_std(log_std)))
    return pairs


class PolicyHead(nn.Module):
    def __init__(self, width: int, action_dim: int):
        super().__init__()
        self.gaussian = GaussianHead(width, action_dim)

    def forward(self, x: torch.Tensor) -> TanhGaussian:
        return TanhGaussian(*self.gaussian(x))

    def mode(self, x: torch.Tensor) -> torch.Tensor:
        """``tanh(mean)``, the deterministic evaluation action."""
        return torch.tanh(self.gaussian.mean(x))


def wasserstein2_diag(
    mean1: torch.Tensor, std1: torch.Tensor, mean2: torch.Tensor, std2: torch.Tensor
) -> torch.Tensor:
    """W2 between N(mean1, diag std1^2) and N(mean2, diag std2^2) over the last dimension:
    ``sqrt(||mean1 - mean2||^2 + ||std1 - std2||^2)`` (the diagonal covariances commute)."""
    squared = (mean1 - mean2).pow(2).sum(-1) + (std1 - std2).pow(2).sum(-1)
    # The sqrt's gradient is infinite at 0; the inputs are detached in CBL, this only guards misuse.
    return squared.clamp_min(1e-12).sqrt()


def bisimulation_distance(
    rewards: torch.Tensor,
    costs: torch.Tensor,
    next_mean: torch.Tensor,
    next_std: torch.Tensor,
    permutation: torch.Tensor,
    cost_weight: float,
    dynamics_weight: float,
) -> torch.Tensor:
    """Target ``d(s1, s2) = |r1 - r2| + lambda |c1 - c2| + gamma W2(p(.|s1,a1), p(.|s2,a2))``
    for pairs ``(i, permutation[i])``; everything detached (it is a regression target)."""
    rewards, costs = rewards.detach(), costs.detach()
    d = (rewards - rewards[permutation]).abs() + cost_weight * (costs - costs[permutation]).abs()
    if dynamics_weight:
        mean, std = next_mean.detach(), next_std.detach()
        d = d + dynamics_weight * wasserstein2_diag(mean, std, mean[permutation], std[permutation])
    return d


def bisimulation_loss(
    latent: torch.Tensor, permutation: torch.Tensor, target: torch.Tensor, mean_over_dims: bool = False
) -> torch.Tensor:
    """``mean_i (||z_i - sg(z_perm[i])||_1 - d_i)^2``: gradient reaches phi only through z_i.
    ``mean_over_dims`` divides the L1 norm by the latent width."""
    gap = (latent - latent[permutation].detach()).abs()
    distance = gap.mean(-1) if mean_over_dims else gap.sum(-1)
    return (distance - target).pow(2).mean()
