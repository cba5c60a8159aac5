"""Dropout with a cheaper mask: the same Bernoulli keep/drop law as ``nn.Dropout``, other random bits.

On CPU, ``torch.bernoulli_`` draws one 32-bit number per element and was the largest single op of
a FUSION update (14 % of its CPU time at the quick shape). Here one 64-bit draw gives four 16-bit
uniforms: an element is dropped when its uniform falls in the lowest ``round(p * 2^16)`` of the
2^16 values, and a kept element is scaled by the inverse of the exact keep probability, so the
output is unbiased as with ``nn.Dropout`` (the drop probability differs from ``p`` by less than
``2^-17``). The multiplier (0 or that scale) is built with float arithmetic, since boolean masks
(``masked_fill``, ``where``) cost several times a multiply on this CPU; it is the one tensor kept
for the backward pass.
"""

from __future__ import annotations

import torch
from torch import nn

_LEVELS = 1 << 16
_INT16_MIN = -(1 << 15)
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1


def dropout_multiplier(shape: torch.Size, p: float, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """A tensor of ``shape`` holding 0 with probability ``round(p * 2^16) / 2^16``, else ``1 / keep
    probability`` (independently per element)."""
    dropped_levels = round(p * _LEVELS)
    count = shape.numel()
    words = torch.empty((count + 3) // 4, dtype=torch.int64, device=device).random_(_INT64_MIN, _INT64_MAX)
    uniforms = words.view(torch.int16)[:count].view(shape).to(torch.float32)
    # Integers u >= threshold become 1, the others 0: u - (threshold - 1) clamped to [0, 1].
    keep = uniforms.sub_(_INT16_MIN + dropped_levels - 1).clamp_(0.0, 1.0)
    return keep.mul_(_LEVELS / (_LEVELS - dropped_levels)).to(dtype)


class _Dropout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, p: float) -> torch.Tensor:
        multiplier = dropout_multiplier(x.shape, p, x.device, x.dtype)
        ctx.save_for_backward(multiplier)
        return x * multiplier

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (multiplier,) = ctx.saved_tensors
        return grad * multiplier, None


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """``F.dropout``'s contract (identity unless training with ``p > 0``) with the cheaper mask."""
    if not training or p <= 0.0:
        return x
    if p >= 1.0:
        return torch.zeros_like(x)
    return _Dropout.apply(x, p)


class Dropout(nn.Module):
    """``nn.Dropout`` with the cheaper mask (``dropout`` above); the same ``p`` and train/eval switch."""

    def __init__(self, p: float = 0.5):
        super().__init__()
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"dropout probability must be in [0, 1], got {p}")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)

    def extra_repr(self) -> str:
        return f"p={self.p}"
