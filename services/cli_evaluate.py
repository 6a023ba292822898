"""Placeholder for `rig evaluate` (being written)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Nothing yet."""
    del app
