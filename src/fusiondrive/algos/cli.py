"""``fusiondrive train`` and ``fusiondrive algos``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer


def register(app: typer.Typer) -> None:
    """Add this subpackage's commands to the root app."""

    @app.command("train")
    def train_command(
        name: Annotated[str, typer.Argument(help="Algorithm name (see `fusiondrive algos`).")],
        data: Annotated[Path, typer.Option("--data", help="Dataset directory (from `fusiondrive collect`).")],
        out: Annotated[Path, typer.Option("--out", help="Run directory to create (or continue, --resume).")],
        preset: Annotated[str, typer.Option(help="quick, paper, or its own (fusion: cpu).")] = "quick",
        steps: Annotated[int | None, typer.Option(help="Gradient updates (default: the preset's).")] = None,  # noqa: UP045 - typer needs Optional
        seed: Annotated[int, typer.Option(help="Seed of weights, batches and dropout.")] = 0,
        device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
        resume: Annotated[
            bool, typer.Option(help="Continue the run in --out from its last checkpoint.")
        ] = False,
        overrides: Annotated[
            Optional[list[str]],  # noqa: UP045 - typer needs Optional
            typer.Option(
                "--set", help="Config override KEY=VALUE (repeatable), e.g. --set context_length=5."
            ),
        ] = None,
        workers: Annotated[int, typer.Option(help="DataLoader worker processes.")] = 0,
        val_fraction: Annotated[
            float, typer.Option(help="Hold out this fraction of trajectories for a validation loss.")
        ] = 0.0,
        log_every: Annotated[int, typer.Option(help="Log every N updates.")] = 50,
        checkpoint_every: Annotated[int, typer.Option(help="Checkpoint every N updates.")] = 1000,
        threads: Annotated[
            Optional[int],  # noqa: UP045 - typer needs Optional
            typer.Option(help="torch CPU threads (default: torch's choice; 1 is fastest on a busy machine)."),
        ] = None,
    ) -> None:
        """Train an algorithm offline on a dataset; writes run.json, checkpoints, metrics.jsonl, tb/."""
        from fusiondrive.algos.presets import parse_overrides
        from fusiondrive.algos.trainer import train

        run_dir = train(
            name,
            data,
            out,
            preset=preset,
            steps=steps,
            seed=seed,
            device=device,
            resume=resume,
            overrides=parse_overrides(overrides or []),
            num_workers=workers,
            val_fraction=val_fraction,
            log_every=log_every,
            checkpoint_every=checkpoint_every,
            threads=threads,
        )
        typer.echo(f"trained {name}: {run_dir}")

    @app.command("algos")
    def algos_command() -> None:
        """List the registered algorithms with one-line descriptions."""
        from fusiondrive.algos.registry import list_algorithms

        entries = list_algorithms()
        width = max((len(n) for n in entries), default=0)
        for name, entry in entries.items():
            typer.echo(f"{name.ljust(width)}  {entry.description}")
