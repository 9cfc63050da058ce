"""One running run per station, enforced by the database (migration 0003_engine), on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt

import dbkit  # noqa: E402
import pytest
from dbkit import NOW, load, setup_patient
from sqlalchemy import select

from sessions_db import runs
from sessions_db.db import Database
from sessions_db.errors import Conflict
from sessions_db.models import ScheduledSession, SessionRun
from sessions_db.plans import active_version
from sessions_db.schedule import create_scheduled

db, sqlite_db = dbkit.db, dbkit.sqlite_db


def _book(db: Database, ids: tuple[int, int, int], at: dt.datetime) -> int:
    with db.transaction() as s:
        c, p, plan = load(s, *ids)
        return create_scheduled(
            s, c, p, active_version(s, plan), station="st-1", starts_at=at, duration_s=600, now=NOW
        ).id


def test_FLT_4_a_second_running_run_on_a_station_is_refused_by_the_database(
    db: Database, monkeypatch
) -> None:
    """Two servers' checks can both find the station free before either inserts: the index refuses the
    second insert, and start_run answers it as a conflict with the transaction still usable."""
    a = setup_patient(db, code="A")
    b = setup_patient(db, code="B")
    first = _book(db, a, NOW + dt.timedelta(hours=1))
    second = _book(db, b, NOW + dt.timedelta(hours=2))
    with db.transaction() as s:
        runs.start_run(s, None, s.get(ScheduledSession, first), now=NOW)
    monkeypatch.setattr(runs, "running_on", lambda session, station: None)  # the other server's check
    with db.transaction() as s:
        with pytest.raises(Conflict) as e:
            runs.start_run(s, None, s.get(ScheduledSession, second), now=NOW)
        assert e.value.field == "station"
        assert s.get(ScheduledSession, second).status == "scheduled"
        s.scalars(select(SessionRun)).all()  # the transaction is still usable
    with db.read_session() as s:
        running = s.scalars(select(SessionRun).where(SessionRun.status == "running")).all()
        assert [r.scheduled_session_id for r in running] == [first]
    # a run that ended frees the station: the index covers running runs only
    with db.transaction() as s:
        s.get(SessionRun, running[0].id).status = "completed"
    with db.transaction() as s:
        runs.start_run(s, None, s.get(ScheduledSession, second), now=NOW)
