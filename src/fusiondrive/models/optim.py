"""Optimizer helpers every algorithm shares: AdamW, linear warmup, gradient clipping.

The learning rate is a pure function of the step (``warmup_lr``), so resuming from a checkpoint
needs no scheduler state and lands on exactly the rate an uninterrupted run would use.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import nn


def adamw(params: Iterable[nn.Parameter], lr: float, weight_decay: float = 1e-4) -> torch.optim.AdamW:
    """AdamW over ``params``. The fused kernel updates each element on its own, so CPU results do not
    depend on the thread count (as with ``foreach=False``), at a quarter of its time."""
    return torch.optim.AdamW(list(params), lr=lr, weight_decay=weight_decay, fused=True)


def warmup_lr(base_lr: float, step: int, warmup_steps: int) -> float:
    """Linear warmup from ``base_lr / warmup_steps`` to ``base_lr`` over ``warmup_steps``, then constant."""
    if warmup_steps <= 0:
        return base_lr
    return base_lr * min(1.0, (step + 1) / warmup_steps)


def scheduled_lr(base_lr: float, step: int, warmup_steps: int, total_steps: int, decay: str) -> float:
    """``warmup_lr``, then for ``decay == "cosine"`` a cosine from ``base_lr`` down to a tenth of
    it at ``total_steps`` (the authors drop their lr about 10x late in training)."""
    lr = warmup_lr(base_lr, step, warmup_steps)
    if decay == "none" or step < warmup_steps:
        return lr
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return base_lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress)))


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


def clip_and_step(optimizer: torch.optim.Optimizer, max_grad_norm: float) -> float:
    """Clip the gradients of the optimizer's parameters, step, zero them; returns the pre-clip norm."""
    params = [p for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
    norm = 0.0
    if params:
        if max_grad_norm > 0:
            norm = float(torch.nn.utils.clip_grad_norm_(params, max_grad_norm))
        else:
            norm = float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params])))
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return norm


def minimize(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """One plain gradient step on ``loss``: zero the grads, backward, step (no clipping)."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
