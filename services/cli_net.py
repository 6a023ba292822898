"""Placeholder: the `net` commands are being built (see the open issue); replaced by the real module."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Register a command that says it is not yet available."""

    @app.command("net-pending", hidden=True)
    def _pending() -> None:
        typer.echo("not yet available", err=True)
        raise typer.Exit(2)
