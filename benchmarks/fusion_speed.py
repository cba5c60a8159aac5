"""FUSION's training update and online step against OSRL's CDT, measured side by side in one run.

Run by hand, with OSRL's package installed next to ours (see ``cdt_vs_osrl.py``)::

    pip install --no-deps osrl-lib==0.1.0
    python benchmarks/fusion_speed.py [--threads 1] [--repeats 30]

Rows, per shape (the quick/cpu model, and OSRL's MetaDrive width at batch 256):
- OSRL CDT: one ``train_one_step`` of its MetaDrive recipe;
- fusion (fp32) and fusion (``train_precision: bf16``): one ``update`` with every FUSION loss
  (CEWM, CBL), the ``cpu`` preset's recipe at that shape;
- ensemble: the K = 3 members of ``cpu-ensemble`` trained on one batch each (K updates), against
  one member's update;
- acting: one online step (batch 1, full H = 20 context) of the 3-member ensemble against one model;
- with ``--paper``: the paper preset's update (BEV, width 128), fp32 and bf16.
Each number is the median process CPU time (one thread: the work itself, not the wait for a core);
the variants take turns, so machine-load drift hits all alike, and the ratios are taken in this run.
``--src`` is not needed: run it with ``PYTHONPATH=<other checkout>/src`` to time another version
(a version without ``train_precision`` skips that row).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np
import torch

from _fusion_bench import build, random_obs, sequence_batch, shape_update
from cdt_vs_osrl import SHAPES, import_osrl, osrl_step


def fusion_step(shape, **overrides):
    return shape_update("fusion", "cpu", shape, **overrides)


def paper_step(precision: str):
    overrides = {"train_precision": precision} if precision != "fp32" else {}
    algo, config, spec = build("fusion", "paper", "cpu", **overrides)
    data = sequence_batch(spec, config.batch_size, config.context_length, "cpu")
    return lambda step: algo.update(data, step)


def ensemble_step(shape, size: int):
    """``size`` members, each trained once (one update per member, as one step of every member)."""
    run = fusion_step(shape, ensemble_size=size)
    return lambda step: [run(step * size + k) for k in range(size)]


def acting_step(preset: str):
    algo, _, spec = build("fusion", preset, "cpu")
    policy = algo.policy()
    rng = np.random.default_rng(0)
    observations = [random_obs(spec, 1, rng) for _ in range(64)]
    policy.reset(1)

    def step(index: int) -> None:
        policy.act(observations[index % len(observations)])
        policy.observe(np.ones(1), np.zeros(1))

    for index in range(25):  # fill the H = 20 context: the steady state an evaluator sees
        step(index)
    return step


def has_field(name: str) -> bool:
    from fusiondrive.algos.fusion import FusionConfig

    return name in {f.name for f in dataclasses.fields(FusionConfig)}


def timed(steps: dict, repeats: int, warmup: int) -> dict[str, float]:
    for step in range(warmup):
        for run in steps.values():
            run(step)
    times: dict[str, list[float]] = {k: [] for k in steps}
    for step in range(warmup, warmup + repeats):
        for label, run in steps.items():
            start = time.process_time()
            run(step)
            times[label].append(time.process_time() - start)
    return {k: 1e3 * statistics.median(v) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--paper", action="store_true", help="also time the paper preset (about a minute)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    import_osrl()
    import fusiondrive

    print(f"fusiondrive from {fusiondrive.__file__}; torch {torch.__version__}, {args.threads} thread(s)")
    print(f"median CPU ms of {args.repeats}, interleaved\n")
    print("| shape | OSRL CDT | fusion fp32 | fusion bf16 | 3 members (3 updates) |")
    print("|---|---|---|---|---|")
    for shape in SHAPES:
        torch.manual_seed(0)
        steps = {"osrl": osrl_step(shape, torch.Generator().manual_seed(0)), "fp32": fusion_step(shape)}
        if has_field("train_precision"):
            steps["bf16"] = fusion_step(shape, train_precision="bf16")
        steps["ensemble"] = ensemble_step(shape, 3)
        ms = timed(steps, args.repeats, args.warmup)
        label, batch, horizon, width, layers, heads = shape

        cells = [f"{ms[k]:.0f} ({ms[k] / ms['osrl']:.2f}x)" if k in ms else "-" for k in ("fp32", "bf16")]
        ensemble = f"{ms['ensemble']:.0f} ({ms['ensemble'] / ms['fp32']:.2f}x one)"
        print(
            f"| {label}: B {batch}, H {horizon}, width {width}, {layers} layers | {ms['osrl']:.0f} "
            f"| {cells[0]} | {cells[1]} | {ensemble} |"
        )
    if args.paper:
        # The paper preset itself (B 64, H 20, width 128, 3 layers, state + lidar + BEV): its
        # updates per second on this CPU and what 100k of them would take.
        steps = {"fp32": paper_step("fp32")}
        if has_field("train_precision"):
            steps["bf16"] = paper_step("bf16")
        for label, ms in timed(steps, 6, 2).items():
            hours = ms * 1e5 / 3.6e6
            print(f"paper preset, {label}: {ms / 1e3:.2f} s CPU per update, 100k updates ~ {hours:.1f} h")
    acting = timed({"one": acting_step("cpu"), "three": acting_step("cpu-ensemble")}, 200, 10)
    print(
        f"\nacting, batch 1, H 20, cpu model: one {acting['one']:.2f} ms, 3-member ensemble "
        f"{acting['three']:.2f} ms ({acting['three'] / acting['one']:.2f}x)"
    )


if __name__ == "__main__":
    main()
