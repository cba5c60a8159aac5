"""Training-step time of our `cdt` against OSRL's CDT at equal shape, measured side by side.

Run by hand, with OSRL's package installed next to ours (its wheel has no extra code we need;
its declared dependencies pull in wandb and the DSRL datasets, hence ``--no-deps``)::

    pip install --no-deps osrl-lib==0.1.0
    python benchmarks/cdt_vs_osrl.py [--threads 1] [--repeats 20]

OSRL's module imports ``fsrl.utils`` for its loggers only; when ``fsrl`` is not installed a
do-nothing logger stands in for it (nothing is logged in a benchmark). Both models read the
same 259-d observation (a 19-d state vector and a 240-beam lidar): OSRL embeds it with one
linear layer, ours runs the state encoder every method here shares (`models/encoders.py`,
lidar as a 1-d convolution by default, or an MLP with ``lidar_encoder: mlp``). Each row is
the median CPU time of one update (forward, all losses, backward, clipping, optimizer and
temperature steps); the variants take turns so drifting machine load hits all alike, and the
ratio is ours / OSRL's.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import types

import torch

from _fusion_bench import shape_update

# (label, batch, context, width, layers, heads): the quick preset's transformer and OSRL's own
# MetaDrive size (its batch is 2048 there; 256 keeps one update near a second on this CPU).
SHAPES = (
    ("quick-size", 64, 20, 64, 2, 2),
    ("osrl-size", 256, 10, 128, 3, 8),
)
STATE_DIM, LIDAR_DIM, ACTION_DIM = 19, 240, 2


def import_osrl():
    try:
        import fsrl.utils  # noqa: F401
    except ImportError:
        stub = types.ModuleType("fsrl.utils")

        class NullLogger:
            def __init__(self, *args, **kwargs):
                pass

            def store(self, *args, **kwargs):
                pass

        stub.DummyLogger = stub.WandbLogger = NullLogger
        sys.modules["fsrl"] = types.ModuleType("fsrl")
        sys.modules["fsrl.utils"] = stub
    try:
        from osrl.algorithms.cdt import CDT, CDTTrainer
    except ImportError as err:
        raise SystemExit(
            f"OSRL is not importable ({err}); install it with `pip install --no-deps osrl-lib==0.1.0`"
        ) from None
    return CDT, CDTTrainer


def osrl_step(shape, generator):
    """One OSRL CDT (its MetaDrive recipe: stochastic head, cost token 50 - C, cat_cost_feat,
    cost classification weight 0.02) and a closure running one ``train_one_step``."""
    CDT, CDTTrainer = import_osrl()
    _, batch, horizon, width, layers, heads = shape
    model = CDT(
        state_dim=STATE_DIM + LIDAR_DIM,
        action_dim=ACTION_DIM,
        max_action=1.0,
        seq_len=horizon,
        episode_len=1000,
        embedding_dim=width,
        num_layers=layers,
        num_heads=heads,
        attention_dropout=0.1,
        residual_dropout=0.1,
        embedding_dropout=0.1,
        use_rew=True,
        use_cost=True,
        cost_transform=True,
        cat_cost_feat=True,
        stochastic=True,
        init_temperature=0.1,
        target_entropy=-ACTION_DIM,
    )
    trainer = CDTTrainer(
        model,
        env=None,
        learning_rate=1e-4,
        weight_decay=1e-4,
        clip_grad=0.25,
        lr_warmup_steps=500,
        reward_scale=0.1,
        cost_scale=1.0,
        loss_cost_weight=0.02,
    )
    states = torch.rand(batch, horizon, STATE_DIM + LIDAR_DIM, generator=generator)
    actions = torch.rand(batch, horizon, ACTION_DIM, generator=generator) * 1.8 - 0.9
    returns = torch.rand(batch, horizon, generator=generator)
    costs_return = torch.rand(batch, horizon, generator=generator) * 10
    time_steps = torch.arange(horizon).repeat(batch, 1)
    mask = torch.ones(batch, horizon)
    mask[: batch // 4, : horizon // 2] = 0  # some padding, like episode starts
    episode_cost = costs_return[:, 0]
    costs = (torch.rand(batch, horizon, generator=generator) < 0.1).float()

    def step(_: int) -> None:
        trainer.train_one_step(states, actions, returns, costs_return, time_steps, mask, episode_cost, costs)

    return step


def ours_step(shape, lidar_encoder: str):
    return shape_update("cdt", "quick", shape, lidar_encoder=lidar_encoder)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    import_osrl()  # fail before any timing when OSRL is missing
    print(f"torch {torch.__version__}, {args.threads} thread(s), median CPU ms per update of {args.repeats}")
    print("| shape | OSRL CDT | ours, conv lidar | ours, mlp lidar |")
    print("|---|---|---|---|")
    for shape in SHAPES:
        torch.manual_seed(0)
        steps = {
            "osrl": osrl_step(shape, torch.Generator().manual_seed(0)),
            "conv": ours_step(shape, "conv"),
            "mlp": ours_step(shape, "mlp"),
        }
        for step in range(args.warmup):
            for run in steps.values():
                run(step)
        times: dict[str, list[float]] = {k: [] for k in steps}
        for step in range(args.warmup, args.warmup + args.repeats):
            for label, run in steps.items():
                start = time.process_time()
                run(step)
                times[label].append(time.process_time() - start)
        ms = {k: 1e3 * statistics.median(v) for k, v in times.items()}
        label, batch, horizon, width, layers, heads = shape
        print(
            f"| {label}: B {batch}, H {horizon}, width {width}, {layers} layers, {heads} heads "
            f"| {ms['osrl']:.0f} | {ms['conv']:.0f} ({ms['conv'] / ms['osrl']:.2f}x) "
            f"| {ms['mlp']:.0f} ({ms['mlp'] / ms['osrl']:.2f}x) |"
        )


if __name__ == "__main__":
    main()
