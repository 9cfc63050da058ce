"""``rehab config sample|check``: the settings' commented sample file, and a check of a config file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "config",
        help="print a commented sample config file, or check one",
        description="sample: a TOML config file with every setting commented out at its default, its "
        "description and its REHAB_* variable. check: load the settings as `rehab serve` would (flags > "
        "environment > file > defaults) and print them, or the one line naming what is wrong.",
    )
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    sample = actions.add_parser("sample", help="print the sample config file")
    sample.add_argument("--out", type=Path, default=None, help="write it to this file instead")
    sample.set_defaults(handler=run_sample)
    check = actions.add_parser("check", help="load and print the settings")
    check.add_argument(
        "--config", type=Path, default=None, help="TOML or JSON settings file (or REHAB_CONFIG)"
    )
    check.set_defaults(handler=run_check)


def run_sample(args: argparse.Namespace) -> int:
    from backend.settings import sample_config

    text = sample_config()
    if args.out is None:
        sys.stdout.write(text)
        return 0
    from backend.cli.failures import check_writable_file

    check_writable_file(args.out)
    if args.out.exists():
        raise ValueError(f"{args.out} exists; not overwritten")
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


def run_check(args: argparse.Namespace) -> int:
    from backend.settings import load_settings

    settings = load_settings(args.config)
    for name, value in settings.model_dump().items():
        shown = value
        if name == "database_url" and value:
            from sqlalchemy.engine import make_url

            shown = make_url(value).render_as_string(hide_password=True)
        print(f"{name} = {shown}")
    return 0
