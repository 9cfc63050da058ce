"""backend.demo and ``rehab demo``: history produced through the real engine path shows a progression."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import func, select

from backend import reports
from backend.cli import main
from backend.demo import seed
from sessions_db.db import Database
from sessions_db.models import AuditLog, BlockMetric, Patient, TelemetryChunkRow

NOW = dt.datetime(2026, 3, 2, 12, tzinfo=dt.UTC)


def test_demo_seed_through_engine_shows_progression(tmp_path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'demo.sqlite3'}")
    db.upgrade()
    info = seed(db, now=NOW, weeks=1, password_hash=lambda pw: "$argon2id$test-only")
    assert info.password and info.runs == 9
    with db.read_session() as s:
        patients = list(s.scalars(select(Patient).order_by(Patient.code)))
        assert [p.code for p in patients] == ["DEMO-01", "DEMO-02", "DEMO-03"]
        reps = [reports.progress(s, p, NOW) for p in patients]
        # every session ran on the engine's loop code: full-rate telemetry and per-block metrics stored
        assert s.scalar(select(func.count()).select_from(TelemetryChunkRow)) > 9 * 20
        assert s.scalar(select(func.count()).select_from(BlockMetric)) >= 9 * 3
        accepted = s.scalar(
            select(func.count()).select_from(AuditLog).where(AuditLog.action == "plan_version.accept")
        )
    a = reps[0]
    assert [x["status"] for x in a["sessions"]] == ["completed"] * 3
    assert [x["version"] for x in a["sessions"]] == [1, 1, 2]  # the rule fired after 2 good sessions
    assert a["range"]["gain_deg"] >= 2.9 and accepted >= 1
    assert all(r["sessions"][0]["rmse_deg"] is not None for r in reps)
    assert seed(db, now=NOW, weeks=1).password is None  # idempotent; the password is printed only once
    db.dispose()


def test_rehab_demo_seed_only_prints_credentials_once(tmp_path, capsys) -> None:
    args = ["demo", "--data-dir", str(tmp_path / "d"), "--weeks", "1", "--seed-only", "--port", "8123"]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "password" in first and "http://127.0.0.1:8123/docs" in first
    assert main(args) == 0
    second = capsys.readouterr().out
    assert "already seeded" in second and first.split("password ")[1].split()[0] not in second
