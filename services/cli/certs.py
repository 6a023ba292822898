"""``rig certs init DIR``: a lab CA and certificates, keys and passwords for the router and each service."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    """Add ``rig certs``."""
    certs_app = typer.Typer(help="Certificates and credentials of a secure rig network.", no_args_is_help=True)
    app.add_typer(certs_app, name="certs")

    @certs_app.command("init")
    def init_cmd(
        directory: Annotated[Path, typer.Argument(help="Directory to write (created; existing files are kept).")],
        host: Annotated[
            list[str] | None,
            typer.Option("--host", help="Host name or IP address clients use to reach the router (repeatable; "
                         "default localhost, 127.0.0.1, ::1 and this host's name)."),
        ] = None,
        identity: Annotated[
            list[str] | None,
            typer.Option("--identity", help="Identities to make (repeatable; default router, sim, imu, vision, "
                         "fusion, viewer, operator)."),
        ] = None,
        force: Annotated[bool, typer.Option("--force", help="Replace everything, the CA included.")] = False,
    ) -> None:
        """Make a lab CA (ca.crt, ca.key) and NAME.crt, NAME.key, NAME.password per identity, plus the router's
        users.txt; the router's certificate names the --host addresses. Keys and passwords are mode 0600."""
        from services.runtime.certs import DEFAULT_IDENTITIES, init_certs

        report = init_certs(directory, identities=tuple(identity) if identity else DEFAULT_IDENTITIES,
                            router_hosts=tuple(host) if host else None, force=force)
        typer.echo(f"rig certs: {len(report.written)} file(s) written, {len(report.kept)} kept in {directory}")
        typer.echo("  give each machine ca.crt and its own NAME.crt, NAME.key, NAME.password; the router also "
                   "router.crt, router.key and users.txt; keep ca.key on this machine only")
