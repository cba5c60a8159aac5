"""Training throughput of FUSION (all losses) vs a plain decision transformer of equal size.

Run by hand: ``python benchmarks/train_throughput.py [--device cpu|cuda] [--presets quick paper]``.
Prints timesteps/s (batch x H per update / update time) per algorithm and preset, and the
FUSION/DT step-time ratio measured side by side in this run (target: <= 1.2).
"""

from __future__ import annotations

import argparse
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


def step_times(preset: str, device: str, repeats: int, warmup: int) -> dict[str, tuple[float, int]]:
    """Median update time per variant; the variants take turns so machine load drifts hit all alike."""
    runs = {}
    for label, name, overrides in VARIANTS:
        torch.manual_seed(0)
        algo, config, spec = build(name, preset, device, **overrides)
        batch = sequence_batch(spec, config.batch_size, config.context_length, device)
        for step in range(warmup):
            algo.update(batch, step)
        runs[label] = (algo, batch, config.batch_size * config.context_length, [])
    for step in range(warmup, warmup + repeats):
        for algo, batch, _, times in runs.values():
            sync(device)
            start = time.perf_counter()
            algo.update(batch, step)
            sync(device)
            times.append(time.perf_counter() - start)
    return {label: (statistics.median(times), n) for label, (_, _, n, times) in runs.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--presets", nargs="+", default=["quick", "paper"])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"device={args.device} threads={torch.get_num_threads()} torch={torch.__version__}")
    for preset in args.presets:
        repeats = args.repeats if preset == "quick" or args.device == "cuda" else max(3, args.repeats // 3)
        results = step_times(preset, args.device, repeats, warmup=2)
        for label, (seconds, timesteps) in results.items():
            print(
                f"{preset:6s} {label:14s} {seconds * 1e3:9.1f} ms/update "
                f"{timesteps / seconds:10.0f} timesteps/s"
            )
        fusion = results["fusion"][0]
        print(f"{preset:6s} fusion / dt        step time: {fusion / results['dt'][0]:.2f}x (target <= 1.2x)")
        print(
            f"{preset:6s} fusion / fusion-bc step time: {fusion / results['fusion-bc'][0]:.2f}x (losses only)"
        )


if __name__ == "__main__":
    main()
