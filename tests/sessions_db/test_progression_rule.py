"""sessions_db.progression: how each block grows, when the rule fires, within the patient's range."""

from __future__ import annotations

import datetime as dt

import dbkit  # noqa: E402
from dbkit import CONVEX, NOW, load, setup_patient
from sqlalchemy import select

from sessions_db.db import Database
from sessions_db.models import PlanVersion, SessionRun
from sessions_db.plans import active_version
from sessions_db.progression import evaluate, extend_blocks

# the db / sqlite_db fixtures (see dbkit for why they are not in a conftest.py)
db, sqlite_db = dbkit.db, dbkit.sqlite_db


def test_extend_blocks_raises_each_kinds_upper_bound_within_the_maximum() -> None:
    blocks = [
        {"kind": "convex", "low_deg": 0.2, "high_deg": 16.0},
        {"kind": "trapezoid", "low_deg": 0.0, "high_deg": 20.0},
        {"kind": "saturated_sinusoid", "low_deg": 0.0, "high_deg": 39.0},
        {"kind": "range_extension", "low_deg": 0.2, "base_high_deg": 16.0, "extended_high_deg": 19.0},
        {"kind": "stepped_square", "low_deg": 3.0, "levels_deg": [8.0, 12.0]},
        {"kind": "sinusoid", "center_deg": 10.0, "amplitude_deg": 5.0},
        {"kind": "hold", "angle_deg": 0.2, "duration_s": 1.0},
    ]
    out = extend_blocks(blocks, 3.0, 40.0)
    assert out[0]["high_deg"] == 19.0 and out[1]["high_deg"] == 23.0
    assert out[2]["high_deg"] == 40.0  # clipped at the patient's maximum
    assert (out[3]["base_high_deg"], out[3]["extended_high_deg"]) == (19.0, 22.0)  # paper §5.2 (3)
    assert out[4]["levels_deg"] == [8.0, 12.0, 15.0]
    assert (
        out[5]["center_deg"] - out[5]["amplitude_deg"] == 5.0
        and out[5]["center_deg"] + out[5]["amplitude_deg"] == 18.0
    )
    assert out[6] == blocks[6]
    assert (
        extend_blocks([{"kind": "convex", "low_deg": 0.0, "high_deg": 40.0}], 3.0, 40.0)[0]["high_deg"]
        == 40.0
    )


def _completed_run(
    db: Database, patient_id: int, version_id: int, sse: float, assist: float, day: int
) -> None:

    with db.transaction() as s:
        at = NOW + dt.timedelta(days=day)
        s.add(
            SessionRun(
                patient_id=patient_id,
                plan_version_id=version_id,
                station="st",
                status="completed",
                started_at=at,
                ended_at=at,
                samples=1,
                steady_state_error_deg=sse,
                assistance_share=assist,
            )
        )


def test_rule_fires_after_k_good_sessions_and_waits_for_a_decision(db: Database) -> None:
    cid, pid, plan_id = setup_patient(db)
    with db.read_session() as s:
        vid = active_version(s, load(s, cid, pid, plan_id)[2]).id
    with db.transaction() as s:
        assert "0 of 2" in evaluate(s, load(s, cid, pid, plan_id)[2]).reason
    _completed_run(db, pid, vid, 0.5, 0.5, 1)
    _completed_run(db, pid, vid, 1.5, 0.5, 2)  # too much steady-state error
    with db.transaction() as s:
        d = evaluate(s, load(s, cid, pid, plan_id)[2])
        assert d.proposed is None and "steady-state" in d.reason
    _completed_run(db, pid, vid, 0.5, 0.5, 3)
    _completed_run(db, pid, vid, 0.4, 0.7, 4)
    with db.transaction() as s:
        d = evaluate(s, load(s, cid, pid, plan_id)[2])
        assert d.proposed is not None and d.proposed.version == 2
        assert d.proposed.blocks[0]["high_deg"] == CONVEX["high_deg"] + 3.0
    with db.transaction() as s:
        d = evaluate(s, load(s, cid, pid, plan_id)[2])
        assert d.proposed.version == 2 and "awaits" in d.reason  # no second proposal
    with db.read_session() as s:
        assert [v.status for v in s.scalars(select(PlanVersion).order_by(PlanVersion.version))] == [
            "active",
            "proposed",
        ]


def test_rule_never_leaves_the_patients_range(db: Database) -> None:
    cid, pid, plan_id = setup_patient(db, theta_max_deg=16.0)
    with db.read_session() as s:
        vid = active_version(s, load(s, cid, pid, plan_id)[2]).id
    for d in (1, 2):
        _completed_run(db, pid, vid, 0.1, 0.1, d)
    with db.transaction() as s:
        d = evaluate(s, load(s, cid, pid, plan_id)[2])
    assert d.proposed is None and "maximum" in d.reason
