"""GPT-style pre-LayerNorm causal transformer over the token sequence of a trajectory window.

Training runs ``scaled_dot_product_attention``; ``return_attention=True`` takes an explicit path
that also returns each layer's weights ``[B, heads, L, L]`` (rows = queries). Online inference
feeds tokens in chunks with a key/value cache (``past``) so a chunk attends to everything
before it exactly as one full causal pass would.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import nn

from fusiondrive.models.dropout import Dropout, dropout

KVCache = list[tuple[torch.Tensor, torch.Tensor]]


@functools.lru_cache(maxsize=64)
def causal_mask(query_len: int, key_len: int, device: torch.device) -> torch.Tensor:
    """Bool ``[query_len, key_len]``: the queries are the last ``query_len`` of ``key_len`` positions.
    Cached: online inference asks for the same few shapes every step. Built outside inference
    mode, so a mask first asked for while acting can still serve a training step later."""
    with torch.inference_mode(False):
        offset = key_len - query_len
        rows = torch.arange(query_len, device=device)[:, None] + offset
        return torch.arange(key_len, device=device)[None, :] <= rows


@functools.lru_cache(maxsize=64)
def causal_bias(query_len: int, key_len: int, device: torch.device) -> torch.Tensor:
    """``causal_mask`` as an additive float mask (0 where attended, -inf where hidden); cached and
    built outside inference mode like it."""
    with torch.inference_mode(False):
        return additive(causal_mask(query_len, key_len, device))


def additive(mask: torch.Tensor) -> torch.Tensor:
    """A bool attention mask (True = attend) as the float mask added to the scores: adding it and
    filling the hidden scores with -inf give the same softmax, and the addition is the cheaper op."""
    return torch.where(mask, 0.0, float("-inf"))


class CausalSelfAttention(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} is not divisible by heads {heads}")
        self.heads, self.head_dim, self.dropout = heads, width // heads, dropout
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.resid_drop = Dropout(dropout)

    def forward(
        self,
        x: torch.Tensor,
        bias: torch.Tensor | None,
        past: tuple[torch.Tensor, torch.Tensor] | None,
        return_attention: bool,
        rows: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, tuple[torch.Tensor, torch.Tensor]]:
        """``bias``: the additive attention mask (``additive``), ``[B or 1, 1, L, past + L]``; None
        means plain causal attention."""
        batch, length, width = x.shape
        q, k, v = self.qkv(x).view(batch, length, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        if rows is not None:
            # Only these query rows are wanted, against every key (and the matching mask rows).
            if bias is None:
                bias = causal_bias(length, past_length(past) + length, x.device)
            q, bias, length = q[:, :, rows], bias[..., rows, :], len(rows)
        if past is not None:
            k = torch.cat([past[0], k], dim=2)
            v = torch.cat([past[1], v], dim=2)
        weights = None
        if return_attention or (self.training and self.dropout > 0):
            # Explicit attention: CPU's fused kernels take no dropout, and their fallback costs more
            # ops than this (mask conversions, NaN guards) for the same weights.
            if bias is None:
                bias = causal_bias(length, k.shape[2], x.device)
            scores = (q * (1.0 / math.sqrt(self.head_dim))) @ k.transpose(-2, -1)
            weights = scores.add_(bias).softmax(-1)
            out = dropout(weights, self.dropout, self.training) @ v
            weights = weights if return_attention else None
        elif bias is None:
            out = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        else:
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        out = out.transpose(1, 2).reshape(batch, length, width)
        return self.resid_drop(self.proj(out)), weights, (k, v)


def past_length(past: tuple[torch.Tensor, torch.Tensor] | None) -> int:
    return 0 if past is None else past[0].shape[2]


class Block(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        self.ln1 = nn.LayerNorm(width)
        self.attn = CausalSelfAttention(width, heads, dropout)
        self.ln2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width),
            nn.GELU(approximate="tanh"),
            nn.Linear(4 * width, width),
            Dropout(dropout),
        )

    def forward(self, x, bias, past, return_attention, rows=None):
        attended, weights, cache = self.attn(self.ln1(x), bias, past, return_attention, rows)
        if rows is not None:
            x = x[:, rows]
        x = x + attended
        return x + self.mlp(self.ln2(x)), weights, cache


class CausalTransformer(nn.Module):
    """``forward(tokens [B, L, W])`` -> ``(outputs [B, L, W], attention or None, cache)``."""

    def __init__(self, width: int, layers: int, heads: int, dropout: float):
        super().__init__()
        self.drop = Dropout(dropout)
        self.blocks = nn.ModuleList(Block(width, heads, dropout) for _ in range(layers))
        self.ln_f = nn.LayerNorm(width)

    def forward(
        self,
        tokens: torch.Tensor,
        key_mask: torch.Tensor | None = None,
        past: KVCache | None = None,
        return_attention: bool = False,
        last_rows: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, list[torch.Tensor] | None, KVCache]:
        """``key_mask`` [B, L] bool (True = real token) hides left padding; ``past`` prepends cached
        keys/values of earlier tokens. Every token always sees itself, so padded rows stay finite.
        ``last_rows`` (positions) returns only those outputs and skips the final layer's work for
        the other rows (the model reads only its state and action tokens); the cache stays complete."""
        if last_rows is not None and return_attention:
            raise ValueError("attention maps need every row; drop last_rows")
        length = tokens.shape[1]
        past_len = past_length(past[0]) if past else 0
        mask = None
        if key_mask is not None or past_len or return_attention:
            mask = causal_mask(length, past_len + length, tokens.device)
            if key_mask is not None:
                if past_len:
                    raise ValueError("key_mask with a cache is not supported (online contexts are unpadded)")
                mask = mask & key_mask[:, None, None, :]
                mask = mask | torch.eye(length, dtype=torch.bool, device=tokens.device)
        bias = None if mask is None else additive(mask)  # once for every layer
        x = self.drop(tokens)
        attention: list[torch.Tensor] = []
        cache: KVCache = []
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            rows = last_rows if i == last else None
            x, weights, kv = block(x, bias, past[i] if past else None, return_attention, rows)
            cache.append(kv)
            if weights is not None:
                attention.append(weights)
        return self.ln_f(x), (attention if return_attention else None), cache

    def infer(
        self, tokens: torch.Tensor, past: KVCache | None = None, keep_last: int | None = None
    ) -> tuple[torch.Tensor, KVCache]:
        """``forward`` in eval mode for unpadded online contexts, through functional calls.

        At batch 1 the ``nn.Module`` call machinery costs more than the arithmetic, so online
        inference takes this path; ``tests/models`` checks it equals ``forward``.
        """
        x = tokens
        batch, width = x.shape[0], x.shape[2]
        cache: KVCache = []
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            attn, ln1, ln2 = block.attn, block.ln1, block.ln2
            h = F.layer_norm(x, ln1.normalized_shape, ln1.weight, ln1.bias, ln1.eps)
            length = h.shape[1]
            qkv = F.linear(h, attn.qkv.weight, attn.qkv.bias)
            q, k, v = qkv.view(batch, length, 3, attn.heads, attn.head_dim).permute(2, 0, 3, 1, 4)
            if past:
                k = torch.cat([past[i][0], k], dim=2)
                v = torch.cat([past[i][1], v], dim=2)
            cache.append((k, v))
            rows = keep_last if (i == last and keep_last is not None) else length
            q, x = q[:, :, -rows:], x[:, -rows:]
            if k.shape[2] == rows:
                out = F.scaled_dot_product_attention(q, k, v, is_causal=True)
            else:
                out = F.scaled_dot_product_attention(
                    q, k, v, attn_mask=causal_bias(rows, k.shape[2], x.device)
                )
            x = x + F.linear(
                out.transpose(1, 2).reshape(batch, rows, width), attn.proj.weight, attn.proj.bias
            )
            h = F.layer_norm(x, ln2.normalized_shape, ln2.weight, ln2.bias, ln2.eps)
            fc1, fc2 = block.mlp[0], block.mlp[2]
            x = x + F.linear(
                F.gelu(F.linear(h, fc1.weight, fc1.bias), approximate="tanh"), fc2.weight, fc2.bias
            )
        return F.layer_norm(
            x, self.ln_f.normalized_shape, self.ln_f.weight, self.ln_f.bias, self.ln_f.eps
        ), cache
