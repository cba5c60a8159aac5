"""The cheaper kernels of a training update compute what the plain formulas compute."""

import math

import pytest
import torch

from fusiondrive.models.distributions import gaussian_log_prob
from fusiondrive.models.dropout import Dropout, dropout, dropout_multiplier
from fusiondrive.models.heads import GaussianHead, joint_forward
from fusiondrive.models.transformer import CausalTransformer


@pytest.mark.parametrize("p", [0.1, 0.5])
def test_dropout_drops_at_rate_p_and_is_unbiased(p):
    torch.manual_seed(0)
    multiplier = dropout_multiplier(torch.Size([400, 1000]), p, torch.device("cpu"), torch.float32)
    dropped = (multiplier == 0).float().mean().item()
    assert abs(dropped - p) < 0.005  # 400k draws: the standard error is below 0.001
    assert torch.unique(multiplier).tolist() == [0.0, pytest.approx(1 / (1 - p), rel=1e-4)]
    assert abs(multiplier.mean().item() - 1.0) < 0.01


def test_dropout_masks_differ_between_calls_and_follow_the_torch_seed():
    shape = torch.Size([64, 80])
    torch.manual_seed(3)
    first = dropout_multiplier(shape, 0.1, torch.device("cpu"), torch.float32)
    second = dropout_multiplier(shape, 0.1, torch.device("cpu"), torch.float32)
    torch.manual_seed(3)
    again = dropout_multiplier(shape, 0.1, torch.device("cpu"), torch.float32)
    assert not torch.equal(first, second) and torch.equal(first, again)


def test_dropout_gradient_is_the_same_mask_and_eval_is_identity():
    x = torch.randn(50, 30, requires_grad=True)
    out = dropout(x, 0.3, training=True)
    out.backward(torch.ones_like(out))
    kept = out != 0
    assert torch.allclose(out[kept], x[kept] / 0.7, rtol=1e-4)
    assert torch.equal(x.grad != 0, kept) and torch.allclose(x.grad[kept], torch.full_like(x[kept], 1 / 0.7))
    layer = Dropout(0.3).eval()
    assert layer(x) is x
    assert torch.equal(dropout(x, 1.0, training=True), torch.zeros_like(x))
    with pytest.raises(ValueError, match="dropout probability"):
        Dropout(1.5)


@pytest.mark.parametrize(
    "shapes",
    [((4, 5, 3), (4, 5, 3), (4, 5, 3)), ((4, 5, 3), (4, 5, 3), (4, 5, 1)), ((3,), (3,), (7, 3))],
)
def test_gaussian_log_prob_matches_the_formula_and_its_gradients(shapes):
    torch.manual_seed(0)
    mean, log_std, value = (torch.randn(s, dtype=torch.float64, requires_grad=True) for s in shapes)
    z = (value - mean) * torch.exp(-log_std)
    formula = (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    assert torch.allclose(gaussian_log_prob(mean, log_std, value), formula)
    assert torch.autograd.gradcheck(gaussian_log_prob, (mean, log_std, value))


def test_joint_heads_equal_each_head_alone():
    torch.manual_seed(0)
    heads = [GaussianHead(16, 1), GaussianHead(16, 1), GaussianHead(16, 7)]
    for head in heads:  # away from the near-zero initialization, so every weight matters
        torch.nn.init.normal_(head.linear.weight)
    x = torch.randn(4, 5, 16)
    for (mean, log_std), head in zip(joint_forward(heads, x), heads, strict=True):
        alone_mean, alone_log_std = head(x)
        assert torch.allclose(mean, alone_mean, atol=1e-6)
        assert torch.allclose(log_std, alone_log_std, atol=1e-6)


def test_training_attention_path_matches_the_fused_kernel():
    """In training with attention dropout the scores go through the explicit path (additive mask,
    softmax, dropout); with a dropout too small to drop anything it equals eval mode's fused SDPA."""
    torch.manual_seed(0)
    model = CausalTransformer(width=16, layers=2, heads=2, dropout=0.1)
    tokens = torch.randn(3, 12, 16)
    key_mask = torch.ones(3, 12, dtype=torch.bool)
    key_mask[0, :5] = False
    fused, _, _ = model.eval()(tokens, key_mask)
    model.train()
    for module in model.modules():
        if isinstance(module, Dropout):
            module.p = 0.0
    for block in model.blocks:
        block.attn.dropout = 1e-12  # > 0: the explicit path; rounds to no dropped level
    explicit, _, _ = model(tokens, key_mask)
    assert torch.allclose(fused, explicit, atol=1e-5)


def test_masks_cached_while_acting_serve_a_later_grad_tracked_pass():
    from fusiondrive.models.transformer import causal_bias, causal_mask

    causal_mask.cache_clear()
    causal_bias.cache_clear()
    torch.manual_seed(0)
    model = CausalTransformer(width=16, layers=2, heads=2, dropout=0.1).eval()
    tokens = torch.randn(2, 7, 16)
    with torch.inference_mode():  # as the online policy does: the cache fills here first
        model.infer(tokens[:, :5], keep_last=1)
    head, _ = model.infer(tokens[:, :5], keep_last=1)  # grad-tracked: the same cached mask
    head.sum().backward()  # raised "Inference tensors cannot be saved for backward" before
    assert all(p.grad is not None for p in model.blocks[-1].attn.qkv.parameters())
