"""Commands of this subpackage (filled in by its owner)."""

import typer


def register(app: typer.Typer) -> None:
    """Add this subpackage's commands to the root app."""
