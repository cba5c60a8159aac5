"""Training throughput of FUSION (all losses) vs a plain decision transformer of equal size.

Run by hand: ``python benchmarks/train_throughput.py [--device cpu|cuda] [--presets quick paper]``.
Prints timesteps/s (batch x H per update / update time) per algorithm and preset, and the
FUSION/DT step-time ratio measured side by side in this run (target: <= 1.2).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from _fusion_bench import build, sequence_batch

# (label, registered name, config overrides). "fusion-bc" has FUSION's four tokens per step but
# only the action loss: fusion / fusion-bc isolates what the CEWM and CBL losses cost, while
# fusion / dt also includes the extra cost-to-go token (4 vs 3 tokens per step).
VARIANTS = (
    ("dt", "dt", {}),
    ("fusion-bc", "fusion", {"use_cewm": False, "use_cbl": False}),
    ("fusion-no-cbl", "fusion-no-cbl", {}),
    ("fusion", "fusion", {}),
)


def sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def step_times(preset: str, device: str, repeats: int, warmup: int) -> dict[str, tuple[float, float, int]]:
    """(median wall s, median process CPU s, timesteps) per variant. The variants take turns so
    machine-load drift hits all alike; on a shared CPU the CPU time (all torch threads summed) is
    the steadier measure of the work itself."""
    runs = {}
    for label, name, overrides in VARIANTS:
        torch.manual_seed(0)
        algo, config, spec = build(name, preset, device, **overrides)
        batch = sequence_batch(spec, config.batch_size, config.context_length, device)
        for step in range(warmup):
            algo.update(batch, step)
        runs[label] = (algo, batch, config.batch_size * config.context_length, [], [])
    for step in range(warmup, warmup + repeats):
        for algo, batch, _, times, cpu_times in runs.values():
            sync(device)
            start, cpu_start = time.perf_counter(), time.process_time()
            algo.update(batch, step)
            sync(device)
            times.append(time.perf_counter() - start)
            cpu_times.append(time.process_time() - cpu_start)
    return {
        label: (statistics.median(times), statistics.median(cpu), n)
        for label, (_, _, n, times, cpu) in runs.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--presets", nargs="+", default=["quick", "paper"])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(
        f"device={args.device} threads={torch.get_num_threads()} torch={torch.__version__} "
        f"loadavg={os.getloadavg()}"
    )
    for preset in args.presets:
        repeats = args.repeats if preset == "quick" or args.device == "cuda" else max(3, args.repeats // 3)
        results = step_times(preset, args.device, repeats, warmup=2)
        for label, (seconds, cpu, timesteps) in results.items():
            print(
                f"{preset:6s} {label:14s} wall {seconds * 1e3:9.1f} ms/update "
                f"{timesteps / seconds:8.0f} timesteps/s   "
                f"cpu {cpu * 1e3:9.1f} ms/update {timesteps / cpu:8.0f} timesteps/s"
            )
        for other in ("dt", "fusion-bc"):
            wall = results["fusion"][0] / results[other][0]
            cpu = results["fusion"][1] / results[other][1]
            print(
                f"{preset:6s} fusion / {other:9s} step time: wall {wall:.2f}x  cpu {cpu:.2f}x "
                "(target vs dt <= 1.2x)"
            )


if __name__ == "__main__":
    main()
