"""The ``rehab`` command. Each subcommand lives in its own module with ``register(subparsers)``.

Subcommand modules import their heavy dependencies inside their handlers, so ``rehab --help`` and the
offline tools stay fast and ``rehab study`` never loads the web stack.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# Order is the order shown in --help.
SUBCOMMANDS = (
    "study",
    "simulate",
    "calibrate",
    "plants",
    "identify",
    "tune",
    "bench",
    "serve",
    "demo",
    "device_emulator",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rehab", description="Antagonistic-PAM elbow rehabilitation platform"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"backend.cli.{name}")
        except ModuleNotFoundError as exc:  # a subcommand not built yet must not break the others
            if exc.name != f"backend.cli.{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.handler(args)
    except (ValueError, FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        print(f"rehab {args.command}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    return int(result or 0)
