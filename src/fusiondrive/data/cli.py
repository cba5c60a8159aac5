"""``fusiondrive collect`` and ``drive``, and ``fusiondrive dataset info|export|import|merge``."""

from __future__ import annotations

import json
import shlex
from pathlib import Path
from typing import Annotated

import typer

from fusiondrive.errors import UserError

# The env options `collect` and `drive` share.
RoadsOption = Annotated[
    str | None, typer.Option("--roads", help="comma-separated roads, e.g. straight,roundabout")
]
DensityOption = Annotated[float | None, typer.Option("--density", help="traffic density in (0, 1]")]
TrafficStyleOption = Annotated[
    str | None, typer.Option("--traffic-style", help="surrounding traffic: calm, normal or aggressive")
]
BevOption = Annotated[
    bool | None, typer.Option("--bev/--no-bev", help="record the 84x84x5 BEV (default: the preset's)")
]
LeaderOption = Annotated[
    bool | None,
    typer.Option(
        "--leader/--no-leader",
        help="record the vehicle ahead in the ego's lane: gap, closing speed (default: the preset's)",
    ),
]


def _split(value: str | None, flag: str = "--roads") -> list[str] | None:
    if value is None:
        return None
    parts = [part.strip() for part in value.split(",")]
    if any(parts) and not all(parts):
        raise UserError(f"{flag} {value!r} has an empty name; give a comma-separated list such as a,b")
    return parts


def collect_command(
    preset: Annotated[
        str, typer.Option("--preset", help="smoke (seconds), quick (minutes, 2 cores) or paper")
    ],
    out: Annotated[
        Path, typer.Option("--out", help="dataset directory (created; re-run the same command to resume)")
    ],
    episodes: Annotated[
        int | None, typer.Option("--episodes", help="number of episodes (default: the preset's)")
    ] = None,
    roads: RoadsOption = None,
    density: DensityOption = None,
    traffic_style: TrafficStyleOption = None,
    workers: Annotated[
        int | None, typer.Option("--workers", help="simulator processes (default: the preset's)")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="collection seed 0..99 (default 0)")] = None,
    bev: BevOption = None,
    leader: LeaderOption = None,
    levels: Annotated[
        str | None, typer.Option("--levels", help="comma-separated driver levels (equal shares)")
    ] = None,
    backend: Annotated[str, typer.Option("--backend", help="local (process pool) or ray")] = "local",
    address: Annotated[
        str | None, typer.Option("--address", help="Ray cluster address (with --backend ray)")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="no progress bar")] = False,
) -> None:
    """Collect a dataset with IDM drivers of mixed quality (parallel, deterministic, resumable)."""
    from fusiondrive.data.collect import build_spec, collect, load_preset
    from fusiondrive.executor import ExecutorConfig

    spec = build_spec(
        preset,
        episodes=episodes,
        roads=_split(roads),
        density=density,
        traffic_style=traffic_style,
        seed=seed,
        bev=bev,
        levels=_split(levels, "--levels"),
        leader=leader,
    )
    workers = load_preset(preset).workers if workers is None else workers
    executor = ExecutorConfig(backend=backend, workers=workers, address=address)
    executor.validate()
    command = ["fusiondrive", "collect", "--preset", preset, "--out", str(out)]
    for flag, value in (
        ("--episodes", episodes),
        ("--roads", roads),
        ("--density", density),
        ("--traffic-style", traffic_style),
        ("--seed", seed),
        ("--levels", levels),
    ):
        if value is not None:
            command += [flag, str(value)]
    if bev is not None:
        command.append("--bev" if bev else "--no-bev")
    if leader is not None:
        command.append("--leader" if leader else "--no-leader")
    result = collect(spec, out, executor=executor, created_by=shlex.join(command), progress=not quiet)
    manifest = result.manifest
    if result.units_run == 0:
        typer.echo(
            f"{out} already holds this complete dataset ({manifest['num_episodes']} episodes); nothing to do"
        )
    else:
        resumed = f", resumed past {result.units_skipped} finished units" if result.units_skipped else ""
        typer.echo(
            f"wrote {manifest['num_episodes']} episodes / {manifest['num_steps']} steps to {out} "
            f"({result.steps_per_second:.0f} steps/s{resumed}); inspect with: fusiondrive dataset info {out}"
        )
    for retry in result.retries:
        typer.echo(
            f"note: unit {retry.task_index} was re-run after its worker died ({retry.reason})", err=True
        )


def drive_command(
    out: Annotated[
        Path, typer.Option("--out", help="dataset directory (created; re-run the same command to resume)")
    ],
    driver: Annotated[str, typer.Option("--driver", help="your name, kept in every episode you drive")],
    episodes: Annotated[
        int, typer.Option("--episodes", help="episodes the dataset should hold (quit any time: Esc)")
    ] = 20,
    preset: Annotated[
        str, typer.Option("--preset", help="collect preset whose env settings to use (roads, horizon, BEV)")
    ] = "quick",
    roads: RoadsOption = None,
    density: DensityOption = None,
    traffic_style: TrafficStyleOption = None,
    seed: Annotated[
        int | None, typer.Option("--seed", help="scenario seed block 0..99, as for collect (default 0)")
    ] = None,
    bev: BevOption = None,
    leader: LeaderOption = None,
) -> None:
    """Drive the env yourself (arrow keys or WASD; a gamepad's left stick) and record every episode."""
    from fusiondrive.data.human import (
        build_drive_spec,
        check_driver_name,
        check_episode_count,
        drive,
        outcome_text,
    )
    from fusiondrive.envs.manual import DriveWindow, ManualInput, first_gamepad

    spec = build_drive_spec(
        preset,
        roads=_split(roads),
        density=density,
        traffic_style=traffic_style,
        seed=seed,
        bev=bev,
        leader=leader,
    )
    check_driver_name(driver)
    check_episode_count(episodes)
    command = ["fusiondrive", "drive", "--out", str(out), "--driver", driver, "--episodes", str(episodes)]
    command += ["--preset", preset]
    for flag, value in (
        ("--roads", roads),
        ("--density", density),
        ("--traffic-style", traffic_style),
        ("--seed", seed),
    ):
        if value is not None:
            command += [flag, str(value)]
    if bev is not None:
        command.append("--bev" if bev else "--no-bev")
    if leader is not None:
        command.append("--leader" if leader else "--no-leader")
    # Open the window before the simulator: SafeDriveEnv defaults SDL to its dummy (headless) driver.
    window = DriveWindow()
    gamepad = first_gamepad()
    if gamepad is not None:
        typer.echo(f"gamepad {gamepad.get_name()}: left stick steers, forward/back is throttle/brake")
    typer.echo("drive with the arrow keys or WASD; Esc or closing the window quits (finished episodes kept)")

    def report(index: int, record) -> None:
        typer.echo(f"episode {index}: {outcome_text(record)}, {record.length} steps (saved)")

    try:
        result = drive(
            spec,
            out,
            driver=driver,
            episodes=episodes,
            controls=ManualInput(gamepad=gamepad),
            window=window,
            created_by=shlex.join(command),
            on_episode=report,
        )
    finally:
        window.close()
    if not result.driven and not result.quit:
        typer.echo(f"{out} already holds all {episodes} episodes of this drive; raise --episodes for more")
        return
    quit_note = (
        f"you quit during episode {result.discarded}, which was not saved"
        if result.discarded is not None
        else "you quit before the next episode started"
    )
    quit_note += ": re-run the same command to drive the rest"
    if result.finished == 0:
        typer.echo(f"no episode was finished, so {out} holds none yet; {quit_note}")
        return
    message = f"kept {result.finished} finished episodes in {out} ({len(result.driven)} driven now)"
    if result.quit:
        message += f"; {quit_note}"
    typer.echo(f"{message}; inspect with: fusiondrive dataset info {out}")


dataset_app = typer.Typer(help="Inspect, validate, export, import and merge datasets.", no_args_is_help=True)


@dataset_app.command("info")
def info_command(
    directory: Annotated[Path, typer.Argument(help="dataset directory")],
    as_json: Annotated[bool, typer.Option("--json", help="print the summary and validation as JSON")] = False,
) -> None:
    """Validate a dataset fully; print statistics per road, driver level and source (IDM or person)."""
    from fusiondrive.data.info import format_summary, summarize, validate_dataset
    from fusiondrive.data.sampler import OfflineDataset

    problems = validate_dataset(directory)
    summary = None
    if not problems:
        summary = summarize(OfflineDataset(directory))
    if as_json:
        typer.echo(json.dumps({"valid": not problems, "problems": problems, "summary": summary}, indent=2))
    elif summary is not None:
        typer.echo(format_summary(summary))
        typer.echo(
            "\nvalidation: OK (schema, shapes, dtypes, NaN/inf, episode index, checksums of every shard)"
        )
    if problems:
        more = f" (and {len(problems) - 1} more problems; see --json)" if len(problems) > 1 else ""
        raise UserError(
            f"dataset {directory} is invalid: {problems[0]}{more}; re-run the same `fusiondrive collect` "
            "command (the manifest's created_by) to re-collect the damaged shards"
        )


@dataset_app.command("export")
def export_command(
    directory: Annotated[Path, typer.Argument(help="dataset directory")],
    fmt: Annotated[str, typer.Option("--format", help="dsrl (one flat HDF5 file) or minari")],
    out: Annotated[
        Path, typer.Option("--out", help="output file (dsrl) or directory (minari); must not exist")
    ],
) -> None:
    """Export a dataset as a flat D4RL/DSRL HDF5 file or a Minari dataset."""
    from fusiondrive.data.export import export_dataset

    path = export_dataset(directory, fmt, out)
    typer.echo(f"exported {directory} as {fmt} to {path}")


@dataset_app.command("import")
def import_command(
    source: Annotated[Path, typer.Argument(help="a DSRL-layout .h5 file or a Minari dataset directory")],
    fmt: Annotated[str, typer.Option("--format", help="dsrl (one flat HDF5 file) or minari")],
    out: Annotated[Path, typer.Option("--out", help="dataset directory to create; must not exist")],
) -> None:
    """Import a DSRL-layout HDF5 file or a Minari dataset as a dataset (the inverse of export)."""
    from fusiondrive.data.imports import import_dataset

    command = shlex.join(["fusiondrive", "dataset", "import", str(source), "--format", fmt])
    command += f" --out {shlex.quote(str(out))}"
    result = import_dataset(source, fmt, out, created_by=command)
    manifest = result.manifest
    typer.echo(
        f"imported {manifest['num_episodes']} episodes / {manifest['num_steps']} steps from {source} "
        f"to {out} "
        f"(fingerprint {manifest['fingerprint']})"
    )
    if result.same_as_source is not None:
        typer.echo(
            "same fingerprint as the exported dataset: the shards are byte-identical"
            if result.same_as_source
            else f"note: the exported dataset had fingerprint {result.source_fingerprint}; the episodes are "
            "the same but the shards differ (it was written by another schema version)"
        )


@dataset_app.command("merge")
def merge_command(
    inputs: Annotated[list[Path], typer.Argument(help="two or more dataset directories")],
    out: Annotated[Path, typer.Option("--out", help="dataset directory to create; must not exist")],
    modalities: Annotated[
        str | None,
        typer.Option("--modalities", help="observations to keep when the inputs differ, e.g. state,lidar"),
    ] = None,
    env_config_from: Annotated[
        Path | None,
        typer.Option("--env-config-from", help="the input whose env config to keep when the inputs differ"),
    ] = None,
) -> None:
    """Merge datasets (e.g. IDM + human) into one; every episode keeps its source, driver and seeds."""
    from fusiondrive.data.merge import merge_datasets

    command = ["fusiondrive", "dataset", "merge", *map(str, inputs), "--out", str(out)]
    if modalities is not None:
        command += ["--modalities", modalities]
    if env_config_from is not None:
        command += ["--env-config-from", str(env_config_from)]
    manifest = merge_datasets(
        inputs,
        out,
        modalities=_split(modalities, "--modalities"),
        env_config_from=env_config_from,
        created_by=shlex.join(command),
    )
    sources = manifest["collection"]["merged_from"]
    parts = ", ".join(f"{entry['episodes']} from {entry['path']}" for entry in sources)
    typer.echo(
        f"merged {manifest['num_episodes']} episodes ({parts}) into {out} "
        f"(fingerprint {manifest['fingerprint']}); inspect with: fusiondrive dataset info {out}"
    )


def register(app: typer.Typer) -> None:
    """Add this subpackage's commands to the root app."""
    app.command("collect")(collect_command)
    app.command("drive")(drive_command)
    app.add_typer(dataset_app, name="dataset")
