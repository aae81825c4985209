"""The ``sarp`` command line. Each subcommand lives in its own module in ``sarpdsl.cli.commands``.

A command module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
Any `SarpError` is printed as a clean message (no traceback) and exits with status 2,
unless the command maps it to another status. Ctrl-C exits 130 after the command's clean-up;
SIGTERM takes the same path (`sarpdsl.interrupts`) and exits 143.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import signal
import sys
from collections.abc import Sequence

from sarpdsl import __version__
from sarpdsl.cli import commands
from sarpdsl.errors import SarpError, SpecError
from sarpdsl.interrupts import Terminated, sigterm_as_interrupt, terminated

__all__ = ["main"]


def _command_modules() -> list[object]:
    mods: list[object] = []
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            mods.append(importlib.import_module(f"{commands.__name__}.{info.name}"))
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sarp", description="Safety-aware repair and certification of learned robot policies."
    )
    parser.add_argument("--version", action="version", version=f"sarp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _command_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)  # type: ignore[attr-defined]
        mod.add_arguments(p)  # type: ignore[attr-defined]
        p.set_defaults(_run=mod.run)  # type: ignore[attr-defined]
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "_run"):
        parser.print_help()
        return 2
    try:
        with sigterm_as_interrupt():  # SIGTERM: the same clean-up, message and resumability as Ctrl-C
            status = _run(args)
    except KeyboardInterrupt:  # one that arrived after the command's own handling
        print("interrupted", file=sys.stderr)
        status = 130
    # 128 + the signal's number, as a shell reports a process the signal ended
    return 128 + signal.SIGTERM if status == 130 and terminated() else status


def _run(args: argparse.Namespace) -> int:
    try:
        return int(args._run(args))
    except SarpError as exc:
        text = str(exc)
        # spec errors already read "path:line:col: error: ..." (see sarpdsl.language.diagnostics)
        print(text if isinstance(exc, SpecError) and ": error: " in text else f"error: {text}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print(f"interrupted{' (SIGTERM)' if isinstance(exc, Terminated) else ''}", file=sys.stderr)
        return 130
    except OSError as exc:  # safety net: a file the checks before the work could not foresee
        print(f"error: {_os_error_text(exc)}", file=sys.stderr)
        return 2


def _os_error_text(exc: OSError) -> str:
    """One line naming the path(s) of an OSError: ``PATH: reason``."""
    from sarpdsl.files import plain_message

    reason = exc.strerror or plain_message(exc)
    paths = [str(f) for f in (exc.filename, exc.filename2) if f is not None]
    return f"{' -> '.join(paths)}: {reason}" if paths else f"{type(exc).__name__}: {reason}"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
