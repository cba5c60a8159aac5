"""Where one FUSION training update's time goes, on a real dataset: sampler, forward (all
losses), backward, optimizer steps; and the same forward + backward under bf16 autocast.

Run by hand: ``python benchmarks/update_breakdown.py --data DATASET [--preset cpu] [--threads 1]``.
Prints the median wall and CPU milliseconds of each phase and its share of the update, then
the bf16/fp32 ratio of forward + backward measured in the same run (interleaved, so machine
load drifts hit both alike). The phases are the ones ``FusionAlgorithm.update`` runs, timed
one by one; the sum is one update of ``fusiondrive train``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from torch.utils.data import DataLoader

from fusiondrive.algos.presets import build_config
from fusiondrive.algos.registry import get_algorithm
from fusiondrive.algos.trainer import StepBatchSampler, build_sampler, item_weights, open_dataset
from fusiondrive.models.optim import clip_and_step, scheduled_lr, set_lr
from fusiondrive.spec import DataSpec, manifest_cost_limit


class Clock:
    def __init__(self) -> None:
        self.wall: dict[str, list[float]] = {}
        self.cpu: dict[str, list[float]] = {}

    def timed(self, phase: str, fn, *args):
        start, cpu_start = time.perf_counter(), time.process_time()
        result = fn(*args)
        self.wall.setdefault(phase, []).append(time.perf_counter() - start)
        self.cpu.setdefault(phase, []).append(time.process_time() - cpu_start)
        return result

    def median_ms(self, phase: str) -> tuple[float, float]:
        return 1e3 * statistics.median(self.wall[phase]), 1e3 * statistics.median(self.cpu[phase])


def total_loss(algo, batch, with_bisim: bool, bf16: bool) -> torch.Tensor:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        return algo.compute_losses(batch, with_bisim=with_bisim, augment=True)["total"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="a dataset from `fusiondrive collect`")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--updates", type=int, default=60)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    entry = get_algorithm("fusion")
    config = build_config(entry, args.preset)
    dataset = open_dataset(args.data)
    kappa = manifest_cost_limit(getattr(dataset, "manifest", None))
    spec = DataSpec.from_dataset(dataset, tuple(config.modalities), cost_limit=kappa)
    episodes = np.asarray(entry.cls.select_episodes(dataset, config, np.arange(dataset.num_episodes)))
    train_set = build_sampler(dataset, entry.cls, config, episodes)
    weights = item_weights(dataset, entry.cls, config, train_set)
    total = args.warmup + args.updates
    loader = iter(
        DataLoader(
            train_set,
            batch_sampler=StepBatchSampler(len(train_set), config.batch_size, 0, 0, total, weights),
        )
    )
    algo = entry.cls(config, spec, "cpu")
    algo.model.train()
    clock, bf16 = Clock(), Clock()
    for step in range(total):
        clock_now = clock if step >= args.warmup else Clock()
        raw = clock_now.timed("sampler (DataLoader batch)", next, loader)
        batch = clock_now.timed(
            "to typed batch", lambda r: train_set.batch_type.from_sampler(r).to("cpu"), raw
        )
        lr = scheduled_lr(config.lr, step, config.warmup_steps, config.steps, config.lr_decay)
        set_lr(algo.opt_theta, lr)
        set_lr(
            algo.opt_phi,
            scheduled_lr(algo.encoder_lr, step, config.warmup_steps, config.steps, config.lr_decay),
        )
        with_bisim = config.use_cbl and step % config.bisim_every == 0

        # bf16 forward + backward on the same batch first; its gradients are thrown away.
        if step >= args.warmup:
            loss16 = bf16.timed("forward", total_loss, algo, batch, with_bisim, True)
            bf16.timed("backward", loss16.backward)
        algo.opt_theta.zero_grad(set_to_none=True)
        algo.opt_phi.zero_grad(set_to_none=True)

        loss = clock_now.timed("forward (all losses)", total_loss, algo, batch, with_bisim, False)
        clock_now.timed("backward", loss.backward)
        clock_now.timed("optimizer (clip + AdamW, theta)", clip_and_step, algo.opt_theta, config.grad_clip)
        clock_now.timed("optimizer (clip + AdamW, phi)", clip_and_step, algo.opt_phi, config.grad_clip)

    phases = list(clock.wall)
    total_cpu = sum(clock.median_ms(p)[1] for p in phases)
    print(
        f"FUSION preset {args.preset}: batch {config.batch_size}, H {config.context_length}, "
        f"width {config.embed_dim}, {config.n_layers} layers, {'+'.join(config.modalities)}; "
        f"{args.updates} updates, {args.threads} thread(s)"
    )
    print(f"{'phase':38s} {'wall ms':>8s} {'CPU ms':>8s} {'CPU share':>9s}")
    for phase in phases:
        wall, cpu = clock.median_ms(phase)
        print(f"{phase:38s} {wall:8.1f} {cpu:8.1f} {cpu / total_cpu:9.0%}")
    print(f"{'one update (sum of medians)':38s} {'':8s} {total_cpu:8.1f}")
    fp32 = clock.median_ms("forward (all losses)")[1] + clock.median_ms("backward")[1]
    half = bf16.median_ms("forward")[1] + bf16.median_ms("backward")[1]
    print(
        f"forward + backward, CPU ms: fp32 {fp32:.1f}, bf16 autocast {half:.1f} "
        f"(bf16/fp32 {half / fp32:.2f}x)"
    )


if __name__ == "__main__":
    main()
