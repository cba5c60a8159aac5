"""Attention maps of a trained causal transformer, averaged over dataset windows.

``attention_entropy`` is the sparsity number printed on each panel: the Shannon entropy (nats)
of each query row's attention distribution, averaged over rows and windows. It is computed on
the per-window maps, before averaging, because averaging many sparse maps looks dense. Lower =
sparser (a one-hot row has entropy 0; a uniform row over k keys has log k).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Windows whose episode has at least this many steps fill the context; shorter ones are padded.
DEFAULT_WINDOWS = 30


def attention_entropy(attention: np.ndarray, eps: float = 1e-12) -> float:
    """Mean row entropy of ``[..., L, L]`` attention (rows = queries); rows summing to 0 are skipped."""
    attention = np.asarray(attention, dtype=np.float64)
    rows = attention.reshape(-1, attention.shape[-1])
    totals = rows.sum(axis=1)
    rows = rows[totals > eps] / totals[totals > eps, None]
    if len(rows) == 0:
        return float("nan")
    entropy = -(rows * np.log(np.clip(rows, eps, None))).sum(axis=1)
    return float(entropy.mean())


@dataclass
class AttentionSummary:
    method: str
    run_dir: str
    layers: list[np.ndarray]  # per layer, [heads, L, L], averaged over windows
    entropy: list[list[float]]  # [layer][head], from the per-window maps
    windows: int


def window_items(
    starts: np.ndarray, lengths: np.ndarray, step_indices: np.ndarray, horizon: int, count: int
) -> list[int]:
    """Sampler items of ``count`` windows from ``count`` episodes spread over the dataset.

    Each window ends at step ``min(length, horizon) - 1`` of its episode: as full a context as
    the episode allows, starting at the episode start (the same part of every trajectory).
    """
    episodes = np.unique(np.linspace(0, len(starts) - 1, num=min(count, len(starts))).round().astype(int))
    lookup = {int(step): item for item, step in enumerate(step_indices)}
    items = []
    for episode in episodes:
        last = int(starts[episode]) + min(int(lengths[episode]), horizon) - 1
        if last in lookup:
            items.append(lookup[last])
    return items


def summarize_attention(method: str, layers: list[np.ndarray], run_dir: str) -> AttentionSummary:
    """Per-window maps ``[B, heads, L, L]`` per layer -> averaged maps and per-head entropies."""
    averaged = [np.asarray(layer, dtype=np.float64).mean(axis=0) for layer in layers]
    entropy = [
        [attention_entropy(np.asarray(layer)[:, h]) for h in range(np.asarray(layer).shape[1])]
        for layer in layers
    ]
    return AttentionSummary(method, run_dir, averaged, entropy, int(np.asarray(layers[0]).shape[0]))


def run_attention(run_dir: str | Path, windows: int = DEFAULT_WINDOWS) -> AttentionSummary | None:
    """Attention of a trained run on ``windows`` windows of its own dataset; None if it has none."""
    from fusiondrive.algos import load_algorithm
    from fusiondrive.algos.base import SequenceConfig
    from fusiondrive.algos.runs import open_run_dataset, read_run_info
    from fusiondrive.algos.trainer import build_sampler

    algo = load_algorithm(run_dir, device="cpu")
    config = algo.config
    if not isinstance(config, SequenceConfig):
        return None
    info = read_run_info(run_dir)
    dataset = open_run_dataset(info)  # "moved or missing" when the recorded path is gone
    horizon = config.context_length
    # The training sampler's windows, with whatever per-episode inputs the algorithm reads.
    sampler = build_sampler(dataset, type(algo), config, None)
    items = window_items(
        dataset.episode_starts, dataset.episode_lengths, sampler.step_indices, horizon, windows
    )
    batch = sampler.batch_type.from_sampler(sampler.batch(items))
    layers = [np.asarray(layer) for layer in algo.attention_maps(batch.to(algo.device))]
    if not layers:  # the base's no-op: a sequence model without attention
        return None
    return summarize_attention(info.algo, layers, str(run_dir))
