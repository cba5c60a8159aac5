"""Building a training batch: the samplers' batched path against one window at a time, in one run.

The trainer asks the sampler for each step's whole batch (``sampler.batch(indices)``: array
indexing over the in-RAM episode arrays). Before (up to 3e7e885), a ``DataLoader`` built every
window alone and ``default_collate`` stacked them; with no loader workers (the default) that cost
sat on every update's critical path. That per-window builder is kept below as the baseline (in-RAM
modalities only, as here); both paths are timed on the same index draws, interleaved, and checked
to give the same bytes.

    .venv/bin/python benchmarks/sampler_speed.py --data DIR      # a collected dataset (state, lidar)
    .venv/bin/python benchmarks/sampler_speed.py                 # synthetic, quick-shaped
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from fusiondrive.data import OfflineDataset, SequenceSampler, TransitionSampler

# (name, sampler factory, batch size): FUSION/CDT's quick shape and the transition baselines'.
SHAPES = (
    ("SequenceSampler H 20, B 64 (fusion, cdt quick)", lambda d, m: SequenceSampler(d, 20, m), 64),
    ("SequenceSampler H 10, B 256 (the larger shape)", lambda d, m: SequenceSampler(d, 10, m), 256),
    ("TransitionSampler B 256 (bc-safe, bcq-lag quick)", lambda d, m: TransitionSampler(d, m), 256),
)


def _window_before(sampler: SequenceSampler | TransitionSampler, item: int) -> dict[str, torch.Tensor]:
    """One window (or transition) the way the samplers built it up to 3e7e885."""
    ds = sampler.dataset
    if isinstance(sampler, TransitionSampler):
        step = int(sampler.step_indices[item])
        episode = int(ds.step_episode[step])
        end = int(ds.episode_starts[episode] + ds.episode_lengths[episode] - 1)
        out = {}
        for m in sampler.modalities:
            rows = ds.observations[m]
            out[f"obs/{m}"] = torch.from_numpy(np.ascontiguousarray(rows[step]))
            following = rows[step + 1] if step < end else ds.final_observations[m][episode]
            out[f"next_obs/{m}"] = torch.from_numpy(np.ascontiguousarray(following))
        out["actions"] = torch.from_numpy(ds.steps["actions"][step].copy())
        for key, name in (
            ("rewards", "rewards"),
            ("costs", "costs"),
            ("dones", "terminals"),
            ("timeouts", "timeouts"),
        ):
            out[key] = torch.tensor(ds.steps[name][step])
        return out
    H = sampler.horizon
    last = int(sampler.step_indices[item])
    episode = int(ds.step_episode[last])
    start = int(ds.episode_starts[episode])
    end = start + int(ds.episode_lengths[episode]) - 1
    first = max(start, last - H + 1)
    pad = H - (last - first + 1)
    steps = np.arange(first, last + 1)

    def padded(values: np.ndarray, dtype=None) -> torch.Tensor:
        values = np.asarray(values) if dtype is None else np.asarray(values, dtype=dtype)
        out = np.zeros((H, *values.shape[1:]), dtype=values.dtype)
        out[pad:] = values
        return torch.from_numpy(out)

    out = {}
    for m in sampler.modalities:
        rows = (
            ds.observations[m][first : last + 2]
            if last < end
            else np.concatenate(
                [ds.observations[m][first : last + 1], ds.final_observations[m][episode][None]]
            )
        )
        out[f"obs/{m}"], out[f"next_obs/{m}"] = padded(rows[:-1]), padded(rows[1:])
    is_last = steps == end
    following = np.minimum(steps + 1, end)
    out["actions"] = padded(ds.steps["actions"][steps])
    out["rewards"] = padded(ds.steps["rewards"][steps])
    out["costs"] = padded(ds.steps["costs"][steps])
    out["rtg"] = padded(ds.reward_to_go[steps] * sampler.reward_scale, np.float32)
    out["ctg"] = padded(ds.cost_to_go[steps] * sampler.cost_scale, np.float32)
    out["next_rtg"] = padded(
        np.where(is_last, 0.0, ds.reward_to_go[following] * sampler.reward_scale), np.float32
    )
    out["next_ctg"] = padded(
        np.where(is_last, 0.0, ds.cost_to_go[following] * sampler.cost_scale), np.float32
    )
    out["timesteps"] = padded(steps - start, np.int64)
    out["mask"] = padded(np.ones(len(steps), dtype=bool))
    out["dones"] = padded(ds.steps["terminals"][steps])
    out["timeouts"] = padded(ds.steps["timeouts"][steps])
    out["steps_to_crash"] = padded(ds.steps_to_crash[steps])
    out["episode_return"] = torch.tensor(float(ds.episode_returns[episode]), dtype=torch.float32)
    out["episode_cost"] = torch.tensor(float(ds.episode_costs[episode]), dtype=torch.float32)
    return out


def _dataset(data_dir: str | None) -> tuple[OfflineDataset, tempfile.TemporaryDirectory | None]:
    if data_dir is not None:
        return OfflineDataset(Path(data_dir)), None
    from fusiondrive.data.synthetic import SyntheticSpec, write_synthetic_dataset

    tmp = tempfile.TemporaryDirectory(prefix="sampler-speed-")
    spec = SyntheticSpec(episodes=60, min_length=100, max_length=400, modalities=("state", "lidar"))
    write_synthetic_dataset(Path(tmp.name) / "data", spec)
    return OfflineDataset(Path(tmp.name) / "data"), tmp


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", help="a collected dataset (default: a synthetic quick-shaped one)")
    parser.add_argument("--repeats", type=int, default=40, help="batches per path and shape")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset, _tmp = _dataset(args.data)
    modalities = tuple(m for m in ("state", "lidar") if m in dataset.modalities)
    rng = np.random.default_rng(args.seed)
    source = args.data or "synthetic"
    print(f"dataset: {source} ({dataset.num_steps} steps, {', '.join(modalities)}); one thread")
    print(f"{'shape':<50} {'before: per window ms':>22} {'batched ms':>11} {'ratio':>7}")
    for name, make, batch_size in SHAPES:
        sampler = make(dataset, modalities)
        per_window, batched = [], []
        for _ in range(args.repeats):
            items = rng.integers(0, len(sampler), size=batch_size)
            began = time.perf_counter()
            one_by_one = default_collate([_window_before(sampler, int(i)) for i in items])
            per_window.append(time.perf_counter() - began)
            began = time.perf_counter()
            at_once = sampler.batch(items)
            batched.append(time.perf_counter() - began)
            for key, value in at_once.items():
                before = one_by_one[key]
                if value.dtype != before.dtype or value.numpy().tobytes() != before.numpy().tobytes():
                    raise SystemExit(f"error: {name}: the two paths differ in {key}")
        slow, fast = 1e3 * np.median(per_window), 1e3 * np.median(batched)
        print(f"{name:<50} {slow:>22.2f} {fast:>11.2f} {fast / slow:>6.3f}x")


if __name__ == "__main__":
    main()
