"""Action and prediction distributions shared by FUSION and the baselines.

Actions live in [-1, 1]; policies are tanh-squashed diagonal Gaussians. Their log-probability
needs the change-of-variables term ``-sum log(1 - tanh(u)^2)``, which public implementations
often drop or compute unstably; it is written once here.

Fitting a tanh-squashed Gaussian to *data* actions by maximum likelihood measures the error in
pre-tanh space, where an action on the clip (the IDM drivers' throttle is exactly 1 on 8% of the
safe steps of a quick dataset) sits at atanh(1 - 1e-6) = 7.3 while a typical throttle sits near
0.1: a few saturated steps drag the mean far up, and the mode speeds. ``BoundedGaussian``
measures the error on the action itself (its mean is squashed into [-1, 1]); its mode is the
conditional mean that MSE behaviour cloning learns. ``ACTION_LIKELIHOODS`` names the two.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from fusiondrive.errors import UserError

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
_LOG_2PI = math.log(2.0 * math.pi)
# atanh is infinite at +-1; data actions are clipped to [-1, 1], so pull them just inside.
_ATANH_EPS = 1e-6


# "action": BoundedGaussian (the error on the action); "pre-tanh": TanhGaussian (on atanh(a)).
ACTION_LIKELIHOODS = ("action", "pre-tanh")


def clamp_log_std(log_std: torch.Tensor) -> torch.Tensor:
    """Soft-clamp a raw log-std into [LOG_STD_MIN, LOG_STD_MAX] (tanh keeps gradients alive)."""
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1.0)


class _GaussianLogProb(torch.autograd.Function):
    """``sum_d(-z^2 / 2 - log_std - log(2 pi) / 2)``, ``z = (value - mean) exp(-log_std)``, with its
    gradients written out (d/dmean = z exp(-log_std) = -d/dvalue, d/dlog_std = z^2 - 1): a third
    of the ops autograd records for the same formula, on the largest tensors of a FUSION update
    (the 240-beam lidar dynamics)."""

    @staticmethod
    def forward(ctx, mean: torch.Tensor, log_std: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        inv_std = torch.exp(-log_std)
        z = (value - mean) * inv_std
        z_squared = z * z
        ctx.save_for_backward(z, inv_std, z_squared)
        ctx.shapes = (mean.shape, log_std.shape, value.shape)
        return (z_squared * -0.5 - log_std).sum(-1) - 0.5 * _LOG_2PI * z.shape[-1]

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        z, inv_std, z_squared = ctx.saved_tensors
        mean_shape, log_std_shape, value_shape = ctx.shapes
        grad = grad.unsqueeze(-1)
        grad_mean = grad_log_std = grad_value = None
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[2]:
            toward_value = grad * z * inv_std  # d/dmean
            if ctx.needs_input_grad[0]:
                grad_mean = toward_value.sum_to_size(mean_shape)
            if ctx.needs_input_grad[2]:
                grad_value = (-toward_value).sum_to_size(value_shape)
        if ctx.needs_input_grad[1]:
            grad_log_std = (grad * (z_squared - 1.0)).sum_to_size(log_std_shape)
        return grad_mean, grad_log_std, grad_value


def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """Log density of a diagonal Gaussian, summed over the last dimension (inputs broadcast)."""
    return _GaussianLogProb.apply(mean, log_std, value)


def gaussian_nll(mean: torch.Tensor, log_std: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of ``value`` under a diagonal Gaussian, summed over the last dim."""
    return -gaussian_log_prob(mean, log_std, value)


def _log_one_minus_tanh_sq(pre_tanh: torch.Tensor) -> torch.Tensor:
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), exact and stable for large |u|.
    return 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))


class TanhGaussian:
    """``a = tanh(u)``, ``u ~ N(mean, exp(log_std)^2)`` per action dimension."""

    def __init__(self, mean: torch.Tensor, log_std: torch.Tensor):
        self.mean = mean
        self.log_std = log_std

    @property
    def std(self) -> torch.Tensor:
        return self.log_std.exp()

    def rsample(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterized sample; returns ``(action, pre_tanh)``."""
        pre_tanh = self.mean + self.std * torch.randn_like(self.mean)
        return torch.tanh(pre_tanh), pre_tanh

    def sample_with_log_prob(self) -> tuple[torch.Tensor, torch.Tensor]:
        action, pre_tanh = self.rsample()
        return action, self.log_prob(action, pre_tanh=pre_tanh)

    def log_prob(self, action: torch.Tensor, pre_tanh: torch.Tensor | None = None) -> torch.Tensor:
        """Log-density of a squashed action, summed over action dims.

        Pass ``pre_tanh`` when the action was sampled here (exact); otherwise it is recovered
        with atanh of the action pulled just inside (-1, 1).
        """
        if pre_tanh is None:
            clipped = action.clamp(-1.0 + _ATANH_EPS, 1.0 - _ATANH_EPS)
            pre_tanh = torch.atanh(clipped)
        return gaussian_log_prob(self.mean, self.log_std, pre_tanh) - _log_one_minus_tanh_sq(pre_tanh).sum(-1)

    def mode(self) -> torch.Tensor:
        """Deterministic action used at evaluation: ``tanh(mean)``."""
        return torch.tanh(self.mean)

    def at_noise(self, noise: torch.Tensor) -> torch.Tensor:
        """The action a reparameterized draw gives at standard-normal ``noise`` (broadcast
        against the mean): ``tanh(mean + std * noise)``; fixed noise gives fixed candidates."""
        return torch.tanh(self.mean + self.std * noise)


class BoundedGaussian:
    """A diagonal Gaussian over the action itself: ``a ~ N(mean, exp(log_std)^2)`` with
    ``mean`` in [-1, 1]; acting takes the mean. For imitation by likelihood (see the module
    docstring), not for sampling policies whose actions must stay inside [-1, 1]."""

    def __init__(self, mean: torch.Tensor, log_std: torch.Tensor):
        self.mean = mean
        self.log_std = log_std

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        return gaussian_log_prob(self.mean, self.log_std, action)

    def mode(self) -> torch.Tensor:
        return self.mean

    def at_noise(self, noise: torch.Tensor) -> torch.Tensor:
        """The action at standard-normal ``noise`` (broadcast against the mean), clipped into the
        action box: ``clip(mean + std * noise, -1, 1)``."""
        return (self.mean + self.log_std.exp() * noise).clamp(-1.0, 1.0)


def check_action_likelihood(likelihood: str) -> None:
    """A config's ``action_likelihood`` names one of ``ACTION_LIKELIHOODS`` (one-line UserError)."""
    if likelihood not in ACTION_LIKELIHOODS:
        raise UserError(
            f"action_likelihood must be one of {', '.join(ACTION_LIKELIHOODS)}, got {likelihood!r}"
        )


def action_distribution(likelihood: str, raw_mean: torch.Tensor, log_std: torch.Tensor):
    """The distribution an imitation head's raw outputs define under ``likelihood``."""
    if likelihood == "action":
        return BoundedGaussian(torch.tanh(raw_mean), log_std)
    if likelihood == "pre-tanh":
        return TanhGaussian(raw_mean, log_std)
    raise ValueError(f"action_likelihood must be one of {', '.join(ACTION_LIKELIHOODS)}, got {likelihood!r}")
