"""Failed log-ins, stored so that every station of one database sees them (table ``login_throttle``).

A key (``a:<address>``, ``u:<user name>|a:<address>``) is free for its first ``free`` failures; each
failure from there on blocks the key for ``base_s * 2**(failures - free)`` seconds, at most ``cap_s``.
A key that has not failed for ``forget_after_s`` starts again from zero. Nothing is ever locked for good,
and nothing here blocks another address: the right password from another client address is never refused
for failures made elsewhere.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from dataclasses import dataclass

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from sessions_db.models import LoginThrottle

KEY_MAX = 128


@dataclass(frozen=True)
class Rule:
    """How many failures of a key are free, and the delays after that [s]."""

    free: int
    base_s: float = 1.0
    cap_s: float = 900.0

    def delay_s(self, failures: int) -> float:
        if failures < self.free:
            return 0.0
        return min(self.cap_s, self.base_s * 2.0 ** min(failures - self.free, 40))


def wait_s(session: Session, keys: Iterable[str], now: dt.datetime, forget_after_s: float) -> float:
    """Seconds before ``keys`` may be tried again (0: now)."""
    keys = [k[:KEY_MAX] for k in keys]
    rows = session.scalars(select(LoginThrottle).where(LoginThrottle.key.in_(keys)))
    waits = [
        (r.blocked_until - now).total_seconds()
        for r in rows
        if (now - r.last_failed_at).total_seconds() < forget_after_s
    ]
    return max([0.0, *waits])


def record_failure(
    session: Session, rules: dict[str, Rule], now: dt.datetime, forget_after_s: float
) -> float:
    """Count one failure on each key of ``rules``; the longest wait it sets [s]. Old keys are pruned."""
    session.execute(
        delete(LoginThrottle).where(LoginThrottle.last_failed_at < now - dt.timedelta(seconds=forget_after_s))
    )
    longest = 0.0
    for key, rule in rules.items():
        key = key[:KEY_MAX]
        _insert_missing(session, key, now)
        row = session.scalars(
            select(LoginThrottle)
            .where(LoginThrottle.key == key)
            .with_for_update()
            .execution_options(populate_existing=True)
        ).one()
        row.failures += 1
        row.last_failed_at = now
        delay = rule.delay_s(row.failures)
        row.blocked_until = now + dt.timedelta(seconds=delay)
        longest = max(longest, delay)
    session.flush()
    return longest


def _insert_missing(session: Session, key: str, now: dt.datetime) -> None:
    """The key's row, inserted unless there is one: two stations failing the same key at once both count
    (no duplicate-key error), the row then locked for the update on PostgreSQL."""
    if session.get_bind().dialect.name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        from sqlalchemy.dialects.sqlite import insert  # type: ignore[assignment]
    values = {"key": key, "failures": 0, "last_failed_at": now, "blocked_until": now}
    session.execute(insert(LoginThrottle).values(**values).on_conflict_do_nothing(index_elements=["key"]))


def clear(session: Session, key: str) -> None:
    session.execute(delete(LoginThrottle).where(LoginThrottle.key == key[:KEY_MAX]))
