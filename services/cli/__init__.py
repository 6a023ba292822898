"""The `rig` command line: one typer app; each command group lives in its own module of this package
(parsing and printing only; the work is done in ``services.nodes``, ``services.io`` and ``services.runtime``).

Every module exposes ``register(app)``. Bad input anywhere raises :class:`fusion.errors.RigInputError`
(or an ``OSError`` for unreadable files); :func:`main` turns it into one ``rig: error: ...`` line and
exit code 2, never a traceback.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
from typing import TYPE_CHECKING, Any

from fusion.errors import RigInputError

if TYPE_CHECKING:
    import typer

__all__ = ["app", "build_app", "main"]

_MODULES = ("net", "record", "simulate", "vision", "reference", "fuse", "evaluate", "imu", "calibrate", "certs")
"""The command modules, in the order of `rig --help`."""
_ONLY_MODULE = frozenset({"simulate", "vision", "reference", "fuse", "evaluate", "imu", "calibrate", "certs"})
"""Commands (or groups) registered by the module of the same name alone: ``rig <command>`` imports only that
module (a batch tool such as ``rig fuse`` should not pay the start-up of zenoh, the renderer or scipy it never
uses)."""


def build_app(modules: tuple[str, ...] = _MODULES) -> typer.Typer:
    """The `rig` typer app with the commands of ``modules`` (``services.cli.<name>``) registered."""
    import typer

    _flags_without_type()
    rig = typer.Typer(
        name="rig",
        help="attitude-rig: vision + IMU attitude fusion for dynamic wind-tunnel rigs, over Eclipse Zenoh.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )
    for name in modules:
        importlib.import_module(f"services.cli.{name}").register(rig)
    if len(modules) == 1:
        # (typer runs a lone command without its name; a group callback keeps `rig <command> ...`)
        rig.callback()(lambda: None)
    return rig


_APP: typer.Typer | None = None


def __getattr__(name: str) -> Any:
    """``app``: every command (built on first use)."""
    global _APP  # noqa: PLW0603
    if name != "app":
        raise AttributeError(f"module 'services.cli' has no attribute {name!r}")
    if _APP is None:
        _APP = build_app()
    return _APP


_FLAGS_ADJUSTED: list[bool] = []


def _flags_without_type() -> None:
    """typer's help shows a value type after every option, ``<bool>`` also after on/off flags, which take no
    value: show nothing there (options with a value keep ``<float>``, ``<path>``, ...). Once, when an app is built
    (`rig fuse` with plain options imports no typer: :func:`_run_fuse_directly`)."""
    if _FLAGS_ADJUSTED:
        return
    _FLAGS_ADJUSTED.append(True)
    from typer.core import TyperOption

    if not hasattr(TyperOption, "display_type_rich"):  # another typer: nothing to adjust
        return
    shown = TyperOption.display_type_rich

    def display_type_rich(self: TyperOption, ctx: Any) -> str | None:
        return None if self.is_flag else shown(self, ctx)

    TyperOption.display_type_rich = display_type_rich  # type: ignore[method-assign]


def _run_fuse_directly(argv: list[str]) -> int | None:
    """`rig fuse` with plain options (:func:`services.cli.fuse.fast_args`) run without typer (its import and its
    parse's pydantic validators cost more start-up than the options need), the exit code as typer's runner would
    give; None: typer parses (help, every message)."""
    import errno
    import gc

    # A batch run that exits when done: Python's cyclic collector would re-scan the imported modules' and the
    # filter's objects ~60 times (~0.03 s of CPU) to free next to nothing.
    gc_was_enabled = gc.isenabled()
    gc.disable()
    from services.cli import fuse

    kw = fuse.fast_args(argv)
    if kw is None:
        if gc_was_enabled:
            gc.enable()
        return None
    try:  # (what typer's runner does with these)
        fuse.run(**kw)
    except EOFError as exc:
        import typer

        typer.echo(file=sys.stderr)
        raise typer.Abort() from exc
    except KeyboardInterrupt:
        return 130
    except OSError as exc:
        if exc.errno != errno.EPIPE:
            raise
        from typer._click.utils import PacifyFlushWrapper

        sys.stdout = PacifyFlushWrapper(sys.stdout)
        sys.stderr = PacifyFlushWrapper(sys.stderr)
        return 1
    return 0


_RUN_UNTIL_STOPPED = frozenset({"router", "listen", "up", "record", "replay", "view", "service"})
"""Commands that run until stopped, SIGTERM being their normal stop. While one runs, its node (or supervisor)
handles SIGTERM as a clean stop; :func:`main` makes a SIGTERM before that (imports, start-up) or after it (the
node closed, the interpreter exiting) a clean exit too, code 0, instead of a kill by the signal (-15): a
supervisor or a test that stops a process still starting, or one that has just finished, sees the same stop."""


def _exit_cleanly(_signum: int, _frame: object) -> None:
    raise SystemExit(0)


def main() -> None:
    """Console entry point `rig`."""
    from services.runtime.parent import die_with_parent

    command = sys.argv[1] if len(sys.argv) > 1 else ""
    if command in _RUN_UNTIL_STOPPED:
        import signal

        signal.signal(signal.SIGTERM, _exit_cleanly)
    die_with_parent()  # a child of `rig up` must not outlive it
    try:
        rc = _run_fuse_directly(sys.argv[2:]) if command == "fuse" else None
        if rc is not None:
            # A batch run that is done (its files written and closed): exit without tearing the interpreter
            # down — freeing the ~250 MB of tables and every module object costs ~0.05 s of a ~1 s run.
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(OSError):
                    stream.flush()
            os._exit(rc)
        else:
            rig = build_app((command,)) if command in _ONLY_MODULE else build_app()
            rc = rig(standalone_mode=False)
    except RigInputError as exc:
        print(f"rig: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        print(f"rig: error: {exc.strerror}: {exc.filename}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)
    except Exception as exc:
        _exit_on_typer_error(exc)  # (typer's exceptions exist only once typer is imported)
        raise
    sys.exit(rc if isinstance(rc, int) else 0)


def _exit_on_typer_error(exc: Exception) -> None:
    """Exit as `rig` does on typer's usage errors (bad option, missing argument: one ``rig: error:`` line, or the
    help for a group without a command; code 2) and on its abort (130); anything else returns."""
    typer = sys.modules.get("typer")
    if typer is None:
        return
    if isinstance(exc, typer.TyperException):  # bad option / missing argument (typer's click usage errors)
        message = exc.format_message()
        if not message.strip() or "\n" in message:  # `rig`, or a group without a command: typer shows the help
            if message.strip():
                print(message, file=sys.stderr)
        else:  # one line, like every other input error
            ctx = getattr(exc, "ctx", None)
            where = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
            print(f"rig: error: {message}{where}", file=sys.stderr)
        sys.exit(2)
    if isinstance(exc, typer.Abort):
        sys.exit(130)
