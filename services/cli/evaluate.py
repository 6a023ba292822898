"""`rig evaluate`: per-axis error statistics of an attitude estimate against truth."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from fusion.formats import read_attitude_csv
from fusion.metrics import align, attitude_errors, format_report
from fusion.plots import plot_alignment

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    """Add `rig evaluate`."""

    @app.command("evaluate")
    def evaluate(
        truth: Annotated[Path, typer.Option(help="Truth attitude CSV (README: File formats), e.g. RUN/truth.csv.")],
        estimate: Annotated[Path, typer.Option(help="Estimated attitude CSV (vision.csv, fused.csv, ...).")],
        plot: Annotated[Path | None, typer.Option(help="Write a PNG of angles vs truth and errors.")] = None,
        as_json: Annotated[bool, typer.Option("--json", help="Print the figures as one JSON object.")] = False,
        t_from: Annotated[
            float | None, typer.Option("--from", help="Ignore estimate samples before this time (s).")
        ] = None,
        t_to: Annotated[float | None, typer.Option("--to", help="Ignore estimate samples after this time (s).")] = None,
    ) -> None:
        """Per-axis RMS, mean, max |error| and [min, max] error range: angles in degrees, Euler rates in rad/s.

        Truth is interpolated at the estimate's times. Rates come from the estimate's rate columns when present,
        otherwise from its angles by central differences.
        """
        truth_table = read_attitude_csv(truth)
        est_table = read_attitude_csv(estimate)
        report = attitude_errors(truth_table, est_table, t_from_s=t_from, t_to_s=t_to)
        if as_json:
            typer.echo(json.dumps(report.to_dict(), indent=2))
        else:
            typer.echo(format_report(report))
        if plot is not None:
            plot_alignment(
                align(truth_table, est_table, t_from_s=t_from, t_to_s=t_to),
                plot,
                title=f"{estimate.name} vs {truth.name}",
            )
            if not as_json:
                typer.echo(f"plot written to {plot}")
