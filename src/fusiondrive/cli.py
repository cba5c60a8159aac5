"""The ``fusiondrive`` command line.

The root app lives here; each subpackage adds its own commands through ``register(app)`` so a
reader finds a command next to the code it drives.
"""

from __future__ import annotations

import os
import sys

import typer

from fusiondrive.errors import UserError

# pygame (MetaDrive's top-down renderer) prints ALSA errors on machines without sound.
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

app = typer.Typer(
    name="fusiondrive",
    help="Offline safe RL for driving: collect data, train FUSION and baselines, evaluate, report.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register_commands() -> None:
    from fusiondrive import pipeline
    from fusiondrive.algos import cli as algos_cli
    from fusiondrive.data import cli as data_cli
    from fusiondrive.eval import cli as eval_cli

    data_cli.register(app)
    algos_cli.register(app)
    eval_cli.register(app)
    pipeline.register(app)  # the top floor: `study run`, `study status`, `demo`


_register_commands()


def _is_click_error(err: BaseException) -> bool:
    # typer >= 0.20 bundles its own copy of click (typer._click), older typer uses click itself;
    # match either by class name so this path imports nothing (click is not a dependency).
    return any(cls.__name__ == "ClickException" for cls in type(err).__mro__) and hasattr(err, "show")


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app, turning ``UserError`` into a one-line message and exit code 2.

    Usage errors print typer's short message and exit 2; Ctrl-C exits 130 with one line saying
    what was kept (``Interrupted``); a write the file system refused exits 1 (``WriteFailure``).
    """
    from fusiondrive.errors import Interrupted
    from fusiondrive.executor import WorkerCrashError

    try:
        result = app(args=argv, standalone_mode=False)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return err.exit_code
    except Interrupted as err:
        print(f"interrupted: {err}", file=sys.stderr)
        return err.exit_code
    except WorkerCrashError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except typer.Exit as exit_:
        return exit_.exit_code
    except typer.Abort:
        print("aborted", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # click's usage errors come through here
        if _is_click_error(err):
            err.show()  # type: ignore[attr-defined]
            return int(getattr(err, "exit_code", 2))
        raise
    # In non-standalone mode typer returns the exit code of a Ctrl-C (130) or ctx.exit(n).
    if isinstance(result, int) and not isinstance(result, bool):
        if result == 130:
            print("interrupted", file=sys.stderr)
        return result
    return 0


if __name__ == "__main__":
    sys.exit(main())
