"""sessions_db.throttle: growing delays per key, forgotten after a quiet day, on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt

import dbkit  # noqa: E402
from dbkit import NOW

from sessions_db import throttle
from sessions_db.db import Database

db, sqlite_db = dbkit.db, dbkit.sqlite_db
RULE = throttle.Rule(free=2, base_s=1.0, cap_s=8.0)
FORGET = 3600.0


def test_rule_doubles_after_the_free_failures_up_to_the_cap() -> None:
    assert [RULE.delay_s(n) for n in range(1, 8)] == [0.0, 1.0, 2.0, 4.0, 8.0, 8.0, 8.0]


def test_failures_count_per_key_and_block_with_growing_waits(db: Database) -> None:
    waits = []
    for k in range(4):
        at = NOW + dt.timedelta(seconds=k)
        with db.transaction() as s:
            waits.append(
                throttle.record_failure(s, {"u:a|a:1": RULE, "a:1": throttle.Rule(free=10)}, at, FORGET)
            )
    assert waits == [0.0, 1.0, 2.0, 4.0]
    with db.read_session() as s:
        assert throttle.wait_s(s, ["u:a|a:1"], NOW + dt.timedelta(seconds=3), FORGET) == 4.0
        assert throttle.wait_s(s, ["u:a|a:2", "a:2"], NOW, FORGET) == 0.0  # another address: free
        assert throttle.wait_s(s, ["u:a|a:1"], NOW + dt.timedelta(seconds=3 + FORGET), FORGET) == 0.0
    with db.transaction() as s:
        throttle.clear(s, "u:a|a:1")
    with db.read_session() as s:
        assert throttle.wait_s(s, ["u:a|a:1"], NOW + dt.timedelta(seconds=3), FORGET) == 0.0


def test_a_quiet_key_starts_again_from_zero(db: Database) -> None:
    for k in range(3):
        with db.transaction() as s:
            throttle.record_failure(s, {"a:9": RULE}, NOW + dt.timedelta(seconds=k), FORGET)
    later = NOW + dt.timedelta(seconds=2 * FORGET)
    with db.transaction() as s:
        assert throttle.record_failure(s, {"a:9": RULE}, later, FORGET) == 0.0  # pruned, then counted once
