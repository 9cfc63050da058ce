"""sessions_db.schedule / runs / outcomes / writer on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import queue
import threading
from types import SimpleNamespace

import dbkit  # noqa: E402
import numpy as np
import pytest
from dbkit import NOW, load, setup_patient
from sqlalchemy import func, select

from sessions_db import runs
from sessions_db.db import Database
from sessions_db.errors import Conflict, Invalid
from sessions_db.models import BlockMetric, SafetyEvent, ScheduledSession, SessionRun
from sessions_db.outcomes import TripEvents, apply_outcome, recover_interrupted, store_alarm
from sessions_db.plans import active_version, build_sequence
from sessions_db.schedule import cancel_scheduled, create_scheduled, list_scheduled
from sessions_db.writer import TelemetryWriter

# the db / sqlite_db fixtures (see dbkit for why they are not in a conftest.py)
db, sqlite_db = dbkit.db, dbkit.sqlite_db


def _book(db: Database, ids: tuple[int, int, int], at: dt.datetime, station: str = "st-1") -> int:
    with db.transaction() as s:
        c, p, plan = load(s, *ids)
        return create_scheduled(
            s, c, p, active_version(s, plan), station=station, starts_at=at, duration_s=600, now=NOW
        ).id


def test_overlaps_refused_on_both_databases(db: Database) -> None:
    a = setup_patient(db, code="A")
    b = setup_patient(db, code="B")
    _book(db, a, NOW + dt.timedelta(hours=1))
    with pytest.raises(Conflict) as e:
        _book(db, b, NOW + dt.timedelta(hours=1, minutes=5))
    assert e.value.field == "station"
    with pytest.raises(Conflict) as e:
        _book(db, a, NOW + dt.timedelta(hours=1, minutes=9), station="st-2")
    assert e.value.field == "patient_id"
    _book(db, b, NOW + dt.timedelta(hours=1, minutes=10))
    with pytest.raises(Invalid):
        _book(db, b, NOW - dt.timedelta(hours=1))
    with db.read_session() as s:
        c, _, _ = load(s, *a)
        assert len(list_scheduled(s, c)) == 2
        assert len(list_scheduled(s, c, patient_id=a[1])) == 1


@pytest.mark.parametrize(
    ("run_status", "freed"),
    [
        ("aborted", True),
        ("stopped", True),
        ("stopped_by_safety", True),
        ("interrupted", True),
        ("completed", False),
        ("running", False),
    ],
)
def test_a_session_whose_run_did_not_take_place_frees_its_slot(
    db: Database, run_status: str, freed: bool
) -> None:
    a = setup_patient(db, code="A")
    b = setup_patient(db, code="B")
    at = NOW + dt.timedelta(hours=1)
    sid = _book(db, a, at)
    with db.transaction() as s:
        run = runs.start_run(s, None, s.get(ScheduledSession, sid), now=NOW)
        if run_status != "running":
            runs.finish_run(s, run, status=run_status, ended_at=NOW + dt.timedelta(minutes=2))
    later = at + dt.timedelta(minutes=5)  # inside the booked slot [at, at + 10 min)
    if freed:  # the same patient again (a redo) and another patient on the station
        again = _book(db, a, at, station="st-2")
        _book(db, b, later)
        with db.read_session() as s:
            assert s.get(ScheduledSession, sid).status == "started"  # the record stays as it was
            assert s.get(ScheduledSession, again).status == "scheduled"
        return
    state = "completed" if run_status == "completed" else "running now"
    for ids, station, field in ((a, "st-2", "patient_id"), (b, "st-1", "station")):
        with pytest.raises(Conflict) as e:
            _book(db, ids, later, station=station)
        assert e.value.field == field
        assert f"overlaps scheduled session {sid} (" in str(e.value) and state in str(e.value)


def test_a_cancelled_session_frees_its_slot(db: Database) -> None:
    a = setup_patient(db, code="A")
    at = NOW + dt.timedelta(hours=1)
    sid = _book(db, a, at)
    with pytest.raises(Conflict) as e:
        _book(db, a, at)
    assert "booked" in str(e.value)
    with db.transaction() as s:
        c, _, _ = load(s, *a)
        cancel_scheduled(s, c, s.get(ScheduledSession, sid))
    _book(db, a, at)


def test_concurrent_bookings_of_one_slot_from_two_stations_one_wins(db: Database) -> None:
    a = setup_patient(db, code="A")
    b = setup_patient(db, code="B")
    at = NOW + dt.timedelta(hours=2)
    barrier = threading.Barrier(2)
    results: list[str] = []

    def book(ids: tuple[int, int, int]) -> None:
        barrier.wait()
        try:
            _book(db, ids, at, station="shared")
            results.append("ok")
        except Conflict:
            results.append("conflict")

    threads = [threading.Thread(target=book, args=(x,)) for x in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(results) == ["conflict", "ok"]
    with db.read_session() as s:
        assert s.scalar(select(func.count()).select_from(ScheduledSession)) == 1


class _Outcome:
    def __init__(self, run_id: str, status: str) -> None:
        self.run_id, self.status = run_id, status
        self.timing_summary = {"p99_us": float("nan"), "n": 3}
        self.cmac_weights = np.ones((2, 3))
        self.fault_record = None


class _Chunk:
    def __init__(self, run_id: str, t0: float, channels: dict) -> None:
        self.run_id, self.t0_s, self.channels = run_id, t0, channels

    def __len__(self) -> int:
        return len(self.channels["t_s"])


def _chunks(seq, run_id: str, seconds: float) -> list[_Chunk]:  # noqa: ANN001
    out = []
    for k in range(int(seconds)):
        t = k + np.arange(1000) / 1000.0
        thd, dthd, _ = seq.evaluate(t)
        out.append(
            _Chunk(
                run_id,
                float(k),
                {
                    "t_s": t,
                    "theta_d_deg": thd,
                    "theta_deg": thd + 0.1,
                    "dtheta_d_deg_s": dthd,
                    "p1_cmd_bar": np.full(1000, 1.0),
                    "p2_cmd_bar": np.full(1000, 1.0),
                    "plan_t_s": t,
                },
            )
        )
    return out


def test_writer_drains_telemetry_then_applies_the_outcome(db: Database) -> None:
    ids = setup_patient(db)
    sid = _book(db, ids, NOW + dt.timedelta(hours=1))
    with db.transaction() as s:
        run = runs.start_run(s, None, s.get(ScheduledSession, sid), now=NOW)
        run_id, blocks = run.id, active_version(s, s.get(type(load(s, *ids)[2]), ids[2])).blocks
    seq = build_sequence(blocks)
    source: queue.Queue = queue.Queue()
    writer = TelemetryWriter(db, source, station="st-1", poll_s=0.02)
    writer.start()
    try:
        for ch in _chunks(seq, str(run_id), 18):
            source.put(ch)
        source.put(_Chunk("not-a-run", 0.0, {"t_s": np.zeros(3)}))
        writer.on_outcome(_Outcome(str(run_id), "completed"))
        assert writer.flush(20.0)
    finally:
        writer.stop()
    assert writer.chunks_written == 18 and writer.chunks_dropped == 1 and writer.errors == 0
    with db.read_session() as s:
        run = s.get(SessionRun, run_id)
        assert run.status == "completed" and run.samples == 18_000
        assert run.timing_summary == {"p99_us": None, "n": 3}  # non-finite -> null, JSON-safe on PostgreSQL
        assert run.rmse_deg == pytest.approx(0.1, abs=1e-3)
        assert (
            s.scalar(select(func.count()).select_from(BlockMetric).where(BlockMetric.run_id == run_id)) == 2
        )
        tel = runs.load_telemetry(s, run_id)
    assert tel["t_s"].size == 18_000 and np.all(np.diff(tel["t_s"]) > 0)


def test_ALM_1_a_trip_reported_as_alarm_and_outcome_is_one_event_even_after_a_rollback(db: Database) -> None:
    ids = setup_patient(db)
    sid = _book(db, ids, NOW + dt.timedelta(hours=1))
    with db.transaction() as s:
        run_id = runs.start_run(s, None, s.get(ScheduledSession, sid), now=NOW).id
    alarm = SimpleNamespace(
        id=3,
        priority="high",
        utc="2026-03-02T09:00:01.500+00:00",
        code="sensor_stale",
        safety_id="WDG-3",
        run_id=str(run_id),
        message="sensor_stale (value 4)",
    )
    trips = TripEvents()
    with pytest.raises(RuntimeError), db.transaction() as s:  # stored, then rolled back: not stored
        assert store_alarm(s, alarm, station="st-1", trips=trips) is not None
        raise RuntimeError("the writer's transaction failed")
    with db.transaction() as s:
        assert store_alarm(s, alarm, station="st-1", trips=trips) is not None
    with db.transaction() as s:
        assert store_alarm(s, alarm, station="st-1", trips=trips) is None  # the same alarm again
    outcome = _Outcome(str(run_id), "stopped_by_safety")
    outcome.alarm = alarm  # type: ignore[attr-defined]
    with db.transaction() as s:
        apply_outcome(s, outcome, station="st-1", trips=trips)
    with db.read_session() as s:
        rows = s.execute(
            select(SafetyEvent.kind, SafetyEvent.run_id, SafetyEvent.cause_code, SafetyEvent.message)
        ).all()
        at = s.scalar(select(SafetyEvent.at))
    assert [tuple(r) for r in rows] == [
        ("stopped_by_safety", run_id, "sensor_stale", "WDG-3 sensor_stale (value 4)")
    ]
    assert at == dt.datetime(2026, 3, 2, 9, 0, 1, 500_000, tzinfo=dt.UTC)


def test_recover_interrupted_computes_metrics_from_saved_telemetry(db: Database) -> None:
    ids = setup_patient(db)
    sid = _book(db, ids, NOW + dt.timedelta(hours=1))
    with db.transaction() as s:
        run = runs.start_run(s, None, s.get(ScheduledSession, sid), now=NOW)
        run_id = run.id
        seq = build_sequence(active_version(s, load(s, *ids)[2]).blocks)
        for k, ch in enumerate(_chunks(seq, str(run_id), 5)):
            runs.add_telemetry(s, run_id, k, ch.t0_s, ch.channels)
    with db.transaction() as s:
        assert recover_interrupted(s, "st-1") == [run_id]
    with db.read_session() as s:
        run = s.get(SessionRun, run_id)
        assert run.status == "interrupted" and run.samples == 5000 and run.rmse_deg is not None
        assert s.scalar(select(SafetyEvent.kind).where(SafetyEvent.run_id == run_id)) == "interrupted"
    with db.transaction() as s:
        assert recover_interrupted(s, "st-1") == []  # idempotent


def test_station_runs_one_session_at_a_time(db: Database) -> None:
    a = setup_patient(db, code="A")
    b = setup_patient(db, code="B")
    s1 = _book(db, a, NOW + dt.timedelta(hours=1))
    s2 = _book(db, b, NOW + dt.timedelta(hours=2))
    with db.transaction() as s:
        runs.start_run(s, None, s.get(ScheduledSession, s1), now=NOW)
    with pytest.raises(Conflict), db.transaction() as s:
        runs.start_run(s, None, s.get(ScheduledSession, s2), now=NOW)


def test_ALM_1_an_estop_while_idle_is_a_station_event_not_the_last_runs_patient(db: Database) -> None:
    ids = setup_patient(db)
    sid = _book(db, ids, NOW + dt.timedelta(hours=1))
    with db.transaction() as s:
        run = runs.start_run(s, None, s.get(ScheduledSession, sid), now=NOW)
        run_id = run.id
        runs.finish_run(s, run, status="completed", ended_at=NOW + dt.timedelta(minutes=10))

    def alarm(n: int, at: dt.datetime) -> SimpleNamespace:
        return SimpleNamespace(
            id=n,
            priority="high",
            utc=at.isoformat(),
            code="estop",
            safety_id="STOP-1",
            run_id=str(run_id),
            message="e-stop",
        )

    with db.transaction() as s:
        during = store_alarm(s, alarm(1, NOW + dt.timedelta(minutes=5)), station="st-1")
        idle = store_alarm(s, alarm(2, NOW + dt.timedelta(minutes=30)), station="st-1")
        assert during is not None and idle is not None
        during_id, idle_id = during.id, idle.id
    with db.read_session() as s:
        d, i = s.get(SafetyEvent, during_id), s.get(SafetyEvent, idle_id)
        assert (d.run_id, d.patient_id) == (run_id, ids[1])
        assert (i.run_id, i.patient_id, i.station, i.cause_code) == (None, None, "st-1", "estop")


def test_an_interrupted_run_ends_at_its_last_sample_not_at_the_restart(db: Database) -> None:
    ids = setup_patient(db)
    sid = _book(db, ids, NOW + dt.timedelta(hours=1))
    with db.transaction() as s:
        run = runs.start_run(s, None, s.get(ScheduledSession, sid), now=NOW)
        run_id = run.id
        seq = build_sequence(active_version(s, load(s, *ids)[2]).blocks)
        for k, ch in enumerate(_chunks(seq, str(run_id), 3)):
            runs.add_telemetry(s, run_id, k, ch.t0_s, ch.channels)
    with db.transaction() as s:  # the restart, an hour later
        assert recover_interrupted(s, "st-1") == [run_id]
    with db.read_session() as s:
        run = s.get(SessionRun, run_id)
        assert run.ended_at == NOW + dt.timedelta(seconds=2.999)
        assert run.samples_expected is None and run.telemetry_complete is None  # not known


def test_a_run_records_samples_expected_and_a_gap_is_not_complete(db: Database) -> None:
    ids = setup_patient(db)
    sid = _book(db, ids, NOW + dt.timedelta(hours=1))
    with db.transaction() as s:
        run = runs.start_run(s, None, s.get(ScheduledSession, sid), now=NOW)
        run_id = run.id
        seq = build_sequence(active_version(s, load(s, *ids)[2]).blocks)
        for k, ch in enumerate(_chunks(seq, str(run_id), 4)):
            if k != 1:  # one second of telemetry never stored
                runs.add_telemetry(s, run_id, k, ch.t0_s, ch.channels)
    outcome = _Outcome(str(run_id), "completed")
    outcome.timing_summary = {"periods": 4000, "rate_hz": 1000.0}
    with db.transaction() as s:
        apply_outcome(s, outcome, station="st-1")
    with db.read_session() as s:
        run = s.get(SessionRun, run_id)
        assert (run.status, run.samples, run.samples_expected, run.samples_lost) == (
            "completed",
            3000,
            4000,
            1000,
        )
        assert run.telemetry_complete is False
        assert run.ended_at == NOW + dt.timedelta(seconds=4)  # the loop's 4000 periods at 1 kHz
