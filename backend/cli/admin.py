"""``rehab admin create|list|reset-password|deactivate``: staff accounts from the command line.

The first administrator of a new station is created here (the API's ``POST /api/clinicians`` needs an
administrator). A password is asked twice on the terminal (never echoed) or read from the first line of
standard input with ``--password-stdin``; it is never printed, logged or audited (LOG-3). Each change is
written to the audit log with no acting user (a command-line change).
"""

from __future__ import annotations

import argparse
import getpass
import sys

from backend.cli.common import add_settings_options, open_database, settings_from

PASSWORD_MIN = 10  # as the API's (backend/api/schemas.py, Password)
PASSWORD_MAX = 256


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "admin",
        help="staff accounts: create (the first administrator), list, reset-password, deactivate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    create = actions.add_parser("create", help="create an account (an administrator by default)")
    create.add_argument("username", help="log-in name (1-64 characters)")
    create.add_argument(
        "--display-name", default=None, help="name shown in the dashboard (default: username)"
    )
    create.add_argument("--role", choices=["admin", "clinician"], default="admin", help="default admin")
    create.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    add_settings_options(create)
    create.set_defaults(handler=run_create)
    ls = actions.add_parser("list", help="list the accounts")
    add_settings_options(ls)
    ls.set_defaults(handler=run_list)
    reset = actions.add_parser("reset-password", help="set a new password (ends the account's log-ins)")
    reset.add_argument("username")
    reset.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    add_settings_options(reset)
    reset.set_defaults(handler=run_reset)
    off = actions.add_parser("deactivate", help="deactivate an account (ends its log-ins)")
    off.add_argument("username")
    add_settings_options(off)
    off.set_defaults(handler=run_deactivate)


def _check_password(password: str) -> str:
    if not PASSWORD_MIN <= len(password) <= PASSWORD_MAX:
        raise ValueError(f"the password must have {PASSWORD_MIN}-{PASSWORD_MAX} characters")
    if password.strip() != password:
        raise ValueError("the password must not start or end with white space")
    return password


def read_password(from_stdin: bool) -> str:
    if from_stdin:
        line = sys.stdin.readline()
        return _check_password(line[:-1] if line.endswith("\n") else line)
    if not sys.stdin.isatty():
        raise ValueError("no terminal to ask the password on: give it on stdin with --password-stdin")
    first = _check_password(getpass.getpass("New password: "))
    if getpass.getpass("Repeat it: ") != first:
        raise ValueError("the two passwords differ")
    return first


def _check_username(username: str) -> str:
    if not 1 <= len(username) <= 64 or username.strip() != username or not username.isprintable():
        raise ValueError(f"username {username!r} must have 1-64 printable characters, no edge spaces")
    return username


def _find(session: object, username: str) -> object:
    from sessions_db.clinicians import get_by_username

    c = get_by_username(session, username)  # type: ignore[arg-type]
    if c is None:
        raise ValueError(f"no account {username!r} (rehab admin list)")
    return c


def run_create(args: argparse.Namespace) -> int:
    from backend.auth import hash_password
    from sessions_db.clinicians import create_clinician

    username = _check_username(args.username)
    display = args.display_name if args.display_name is not None else username
    if not 1 <= len(display) <= 128:
        raise ValueError("--display-name must have 1-128 characters")
    settings = settings_from(args)
    password = read_password(args.password_stdin)
    db = open_database(settings, report=print)
    try:
        with db.transaction() as s:
            c = create_clinician(
                s,
                username=username,
                display_name=display,
                password_hash=hash_password(password),
                role=args.role,
            )
            cid = c.id
    finally:
        db.dispose()
    print(f"created {args.role} {username!r} (id {cid})")
    return 0


def run_list(args: argparse.Namespace) -> int:
    from sessions_db.clinicians import list_clinicians

    db = open_database(settings_from(args), report=print)
    try:
        with db.read_session() as s:
            rows = [
                (str(c.id), c.username, c.display_name, c.role, "yes" if c.active else "no")
                for c in list_clinicians(s)
            ]
    finally:
        db.dispose()
    if not rows:
        print("no accounts yet: rehab admin create USERNAME")
        return 0
    table = [("id", "username", "display name", "role", "active"), *rows]
    widths = [max(len(r[i]) for r in table) for i in range(5)]
    for r in table:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip())
    return 0


def run_reset(args: argparse.Namespace) -> int:
    from backend.auth import hash_password
    from sessions_db.clinicians import update_clinician

    settings = settings_from(args)
    password = read_password(args.password_stdin)
    db = open_database(settings, report=print)
    try:
        with db.transaction() as s:
            c = _find(s, args.username)
            update_clinician(s, c, {"password_hash": hash_password(password)}, actor_id=None)  # type: ignore[arg-type]
    finally:
        db.dispose()
    print(f"new password set for {args.username!r}; its log-ins were ended")
    return 0


def run_deactivate(args: argparse.Namespace) -> int:
    from sqlalchemy import func, select

    from sessions_db.clinicians import update_clinician
    from sessions_db.models import Clinician

    db = open_database(settings_from(args), report=print)
    try:
        with db.transaction() as s:
            c = _find(s, args.username)
            if not c.active:  # type: ignore[attr-defined]
                print(f"{args.username!r} is already inactive")
                return 0
            admins = s.scalar(
                select(func.count()).select_from(Clinician).where(Clinician.role == "admin", Clinician.active)
            )
            if c.role == "admin" and admins == 1:  # type: ignore[attr-defined]
                raise ValueError(f"{args.username!r} is the last active administrator: create another first")
            update_clinician(s, c, {"active": False}, actor_id=None)  # type: ignore[arg-type]
    finally:
        db.dispose()
    print(f"deactivated {args.username!r}; its log-ins were ended")
    return 0
