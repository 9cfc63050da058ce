"""The ``rehab`` command. Each subcommand lives in its own module with ``register(subparsers)``, listed
once in :data:`SUBCOMMANDS`.

Subcommand modules import their heavy dependencies (numba, scipy, matplotlib, the web stack) inside their
handlers, so ``rehab --help`` stays fast and ``rehab study`` never loads the web stack. Every refusal, of
an argument or of the work itself, is one line ``rehab COMMAND: error: ...`` and exit code 2
(:mod:`backend.cli.failures` names what is wrong for the errors the libraries raise).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

from backend import __version__

# Order is the order shown in --help.
SUBCOMMANDS = (
    "study",
    "simulate",
    "calibrate",
    "assess",
    "plants",
    "identify",
    "tune",
    "bench",
    "serve",
    "demo",
    "device_emulator",
    "admin",
    "db",
    "config",
)


@functools.cache
def _help_width() -> int:
    import shutil

    return max(40, shutil.get_terminal_size().columns - 2)


class Parser(argparse.ArgumentParser):
    """argparse with its refusals on one line (``rehab serve: error: ...``), exit code 2, and the
    terminal's width read once (argparse asks for it on every ``add_argument``: most of --help's time)."""

    def _get_formatter(self) -> argparse.HelpFormatter:
        return self.formatter_class(prog=self.prog, width=_help_width())  # type: ignore[call-arg]

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr, flush=True)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="rehab", description="Antagonistic-PAM elbow rehabilitation platform")
    parser.add_argument("--version", action="version", version=f"rehab {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=Parser)
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"backend.cli.{name}")
        except ModuleNotFoundError as exc:  # a subcommand not built yet must not break the others
            if exc.name != f"backend.cli.{name}":
                raise
            continue
        module.register(sub)
    return parser


def _line_buffered() -> None:
    """Progress and result lines reach a pipe (a log, ``tee``) as they are printed."""
    for stream in (sys.stdout, sys.stderr):
        reconfigure: Any = getattr(stream, "reconfigure", None)
        if reconfigure is not None:
            with contextlib.suppress(ValueError, OSError):  # a replaced or closed stream (tests)
                reconfigure(line_buffering=True)


def main(argv: Sequence[str] | None = None) -> int:
    _line_buffered()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.handler(args)
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    except SystemExit:
        raise
    except Exception as exc:
        from backend.cli.failures import describe

        line = describe(exc)
        if line is None:
            raise
        print(f"rehab {args.command}: error: {line}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    return int(result or 0)
