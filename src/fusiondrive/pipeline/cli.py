"""The commands of the top floor: ``study run``, ``study import``, ``study status`` and ``demo``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from fusiondrive.eval.cli import methods_option
from fusiondrive.pipeline.demo import run_demo
from fusiondrive.pipeline.registry_io import import_evaluations
from fusiondrive.pipeline.spec import BUILTIN_SPECS
from fusiondrive.pipeline.study import run_study, study_status


def register(app: Any) -> None:
    """Add ``study run``, ``study import``, ``study status`` and ``demo`` to the root app."""
    study_app = typer.Typer(
        help="Studies: every method x seed x setting, resumable, into a results registry.",
        no_args_is_help=True,
    )
    app.add_typer(study_app, name="study")
    study_app.command("run")(study_run_command)
    study_app.command("import")(study_import_command)
    study_app.command("status")(study_status_command)
    app.command("demo")(demo_command)


def study_run_command(
    spec: Annotated[
        str, typer.Argument(help=f"A built-in spec ({', '.join(BUILTIN_SPECS)}) or a YAML file.")
    ],
    out: Annotated[Path, typer.Option(help="Study directory (jobs, runs, evaluations, registry, report).")],
    workers: Annotated[int | None, typer.Option(help="Jobs run at once (default: the spec's).")] = None,
    backend: Annotated[str, typer.Option(help="local (processes) or ray.")] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray).")] = None,
    threads: Annotated[int, typer.Option(help="Torch threads per training job.")] = 1,
    device: Annotated[str, typer.Option(help="Training device: cpu, cuda or auto.")] = "cpu",
    dry_run: Annotated[bool, typer.Option(help="Print the plan and a time estimate; run nothing.")] = False,
    train_gpus: Annotated[
        float | None,
        typer.Option(
            help="GPUs per training job on Ray (it trains on cuda); default: 1 if the cluster has a GPU."
        ),
    ] = None,
    methods: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated: run only these methods' jobs; the registry keeps the others' rows."
        ),
    ] = None,
) -> None:
    """Run (or resume) a study: collect -> train every (method, seed) -> evaluate -> report."""
    chosen = methods_option(methods, "name at least one of the study's methods")
    result = run_study(
        spec,
        out,
        workers=workers,
        backend=backend,
        address=address,
        threads=threads,
        device=device,
        dry_run=dry_run,
        train_gpus=train_gpus,
        methods=chosen,
    )
    if result is not None and result.exit_code:
        raise typer.Exit(result.exit_code)


def study_import_command(
    inputs: Annotated[
        list[str], typer.Argument(help="Evaluation JSON files, directories of them, or study directories.")
    ],
    out: Annotated[Path, typer.Option(help="Registry directory to write (new, or a previous import).")],
    name: Annotated[
        str | None, typer.Option(help="Name shown in the report (default: --out's name).")
    ] = None,
    method_from_run: Annotated[
        bool, typer.Option(help="Name each run's rows after its directory, not its algorithm.")
    ] = False,
    methods: Annotated[
        str | None,
        typer.Option(help="Comma-separated: keep only these methods' rows of the study directories."),
    ] = None,
) -> None:
    """A results registry from evaluations run by hand; then `fusiondrive report DIR`."""
    chosen = methods_option(methods, "name at least one method")
    count = import_evaluations(inputs, out, name, method_from_run, chosen)
    print(f"imported {count} evaluations into {out}; build the tables with `fusiondrive report {out}`")


def study_status_command(out: Annotated[Path, typer.Argument(help="A study directory.")]) -> None:
    """The job table of a study: done / running / failed / blocked / to do, with times."""
    print(study_status(out))


def demo_command(
    out: Annotated[Path, typer.Option(help="Directory for every stage's output.")] = Path("demo"),
    workers: Annotated[int, typer.Option(help="Simulator processes for collection and evaluation.")] = 2,
) -> None:
    """The whole quick pipeline: collect -> train FUSION and Safe-BC -> evaluate both settings
    beside the IDM expert -> report."""
    run_demo(out, workers=workers)
