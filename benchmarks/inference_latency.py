"""Per-action latency of the online FUSION policy (Algorithm 2) at batch 1 on one CPU thread, H = 20.

Run by hand: ``python benchmarks/inference_latency.py``. Uses the paper preset's model size.
Targets: <= 2 ms per action with state+lidar, <= 4 ms with BEV. The context is filled first
(H steps), so the numbers are the steady state an evaluator sees.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from _fusion_bench import build, random_obs

CASES = {"state+lidar": ("state", "lidar"), "state+lidar+bev": ("state", "lidar", "bev")}
TARGET_MS = {"state+lidar": 2.0, "state+lidar+bev": 4.0}


def latency_ms(name: str, modalities: tuple[str, ...], preset: str, steps: int) -> tuple[float, float, float]:
    """(median wall ms, p90 wall ms, median CPU ms). On a shared machine the wall time includes
    waiting for a core; the thread's CPU time is what the action costs on an idle one."""
    torch.manual_seed(0)
    algo, config, spec = build(name, preset, "cpu", modalities=modalities, context_length=20)
    policy = algo.policy()
    rng = np.random.default_rng(0)
    observations = [random_obs(spec, 1, rng) for _ in range(steps + config.context_length)]
    policy.reset(1)
    times, cpu_times = [], []
    for t, obs in enumerate(observations):
        start, cpu_start = time.perf_counter(), time.thread_time()
        policy.act(obs)
        elapsed, cpu = time.perf_counter() - start, time.thread_time() - cpu_start
        policy.observe(np.ones(1), np.zeros(1))
        if t >= config.context_length:  # steady state: full context
            times.append(elapsed * 1e3)
            cpu_times.append(cpu * 1e3)
    return statistics.median(times), float(np.percentile(times, 90)), statistics.median(cpu_times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"threads={torch.get_num_threads()} preset={args.preset} H=20 batch=1 loadavg={os.getloadavg()}")
    for name in ("fusion", "dt"):
        for label, modalities in CASES.items():
            median, p90, cpu = latency_ms(name, modalities, args.preset, args.steps)
            verdict = "ok" if median <= TARGET_MS[label] else "MISSED"
            print(
                f"{name:7s} {label:16s} wall median {median:6.2f} ms  p90 {p90:6.2f} ms  "
                f"cpu median {cpu:6.2f} ms  (target <= {TARGET_MS[label]:.0f} ms wall: {verdict})"
            )


if __name__ == "__main__":
    main()
