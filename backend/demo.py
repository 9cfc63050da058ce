"""Demo seeding: a demo clinician and three patients with weeks of history from the real engine path.

Every seeded session is scheduled, started (``sessions_db.runs.start_run``), run through
``backend.engine.run_plan_offline`` (the live loop's code on a simulated arm against a virtual clock, so
much faster than real time) with the CMAC weights the patient's previous session learned, and stored
exactly like a live run: its telemetry chunks through ``add_telemetry`` and its outcome through
``apply_outcome`` (metrics, safety events, progression rule). The simulated patient improves a little
from session to session (lower impairment); when the plan's progression rule proposes a wider range, the
demo accepts it in the demo clinician's name (audited), so the reports show a real progression.
"""

from __future__ import annotations

import datetime as dt
import secrets
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import select

from sessions_db import audit
from sessions_db.clinicians import create_clinician
from sessions_db.db import Database
from sessions_db.models import Clinician, Patient, Plan
from sessions_db.outcomes import apply_outcome, weights_from_bytes
from sessions_db.patients import create_patient
from sessions_db.plans import active_version, build_sequence, create_plan, decide_version
from sessions_db.runs import add_telemetry, last_cmac_weights, start_run
from sessions_db.schedule import create_scheduled

DEMO_USER = "demo"


@dataclass(frozen=True)
class DemoPatient:
    code: str
    name: str
    side: str
    preset: str  # control_core.patient preset
    improvement_per_session: float
    limits: tuple[float, float, float, float]  # theta_min, theta_max, speed, p_max
    blocks: list[dict[str, Any]]
    rule: dict[str, Any]


DEMO_PATIENTS = (
    DemoPatient(
        "DEMO-01",
        "Demo Patient A (mild)",
        "right",
        "mild",
        0.02,
        (0.0, 45.0, 90.0, 5.0),
        [
            {"kind": "hold", "angle_deg": 0.2, "duration_s": 1.0},
            {
                "kind": "range_extension",
                "low_deg": 0.2,
                "base_high_deg": 16.0,
                "extended_high_deg": 19.0,
                "period_s": 9.0,
                "cycles_per_step": 2,
            },
            {"kind": "hold", "angle_deg": 0.2, "duration_s": 1.0},
        ],
        {
            "after_sessions": 2,
            "max_steady_state_error_deg": 1.0,
            "max_assistance_share": 0.6,
            "extend_deg": 3.0,
        },
    ),
    DemoPatient(
        "DEMO-02",
        "Demo Patient B (moderate)",
        "left",
        "moderate",
        0.015,
        (0.0, 35.0, 90.0, 5.0),
        [
            {"kind": "hold", "angle_deg": 0.2, "duration_s": 1.0},
            {
                "kind": "convex",
                "low_deg": 0.2,
                "high_deg": 14.0,
                "period_s": 9.0,
                "cycles": 3,
                "hold_fraction": 0.25,
            },
            {"kind": "hold", "angle_deg": 0.2, "duration_s": 1.0},
        ],
        {
            "after_sessions": 3,
            "max_steady_state_error_deg": 1.0,
            "max_assistance_share": 0.6,
            "extend_deg": 2.0,
        },
    ),
    DemoPatient(
        "DEMO-03",
        "Demo Patient C (severe)",
        "right",
        "severe",
        0.01,
        (0.0, 25.0, 60.0, 4.5),
        [
            {"kind": "hold", "angle_deg": 3.0, "duration_s": 1.0},
            {
                "kind": "stepped_square",
                "low_deg": 3.0,
                "levels_deg": [6.0, 9.0, 12.0],
                "hold_s": 2.0,
                "speed_limit_deg_s": 30.0,
            },
            {"kind": "hold", "angle_deg": 3.0, "duration_s": 1.0},
        ],
        {
            "after_sessions": 4,
            "max_steady_state_error_deg": 1.0,
            "max_assistance_share": 0.6,
            "extend_deg": 1.5,
        },
    ),
)


@dataclass
class DemoInfo:
    username: str
    password: str | None  # None when the data was seeded before (the password was printed then)
    patients: list[str] = field(default_factory=list)
    runs: int = 0
    versions: dict[str, int] = field(default_factory=dict)


def seed(
    db: Database,
    *,
    now: dt.datetime | None = None,
    weeks: int = 4,
    sessions_per_week: int = 3,
    station: str = "demo",
    password_hash: Any = None,
    seed_value: int = 0,
) -> DemoInfo:
    """Seed the demo (idempotent: returns at once when the demo clinician exists)."""
    from backend.auth import hash_password
    from backend.engine import PatientLimits, run_plan_offline
    from control_core.patient import load_patient
    from control_core.plant import PlantParams

    hasher = password_hash or hash_password
    now = now or dt.datetime.now(dt.UTC)
    with db.read_session() as s:
        if s.scalar(select(Clinician.id).where(Clinician.username == DEMO_USER)) is not None:
            return DemoInfo(DEMO_USER, None, [p.code for p in DEMO_PATIENTS])
    password = secrets.token_urlsafe(12)
    with db.transaction() as s:
        clinician = create_clinician(
            s, username=DEMO_USER, display_name="Demo Clinician", password_hash=hasher(password), role="admin"
        )
        for dp in DEMO_PATIENTS:
            lo, hi, v, p = dp.limits
            patient = create_patient(
                s,
                clinician,
                {
                    "code": dp.code,
                    "display_name": dp.name,
                    "affected_side": dp.side,
                    "notes": "demo data",
                    "theta_min_deg": lo,
                    "theta_max_deg": hi,
                    "speed_limit_deg_s": v,
                    "p_max_bar": p,
                },
            )
            create_plan(
                s,
                clinician,
                patient,
                name=f"{dp.preset} progressive plan",
                blocks=dp.blocks,
                progression=dp.rule,
                note="demo",
            )
        clinician_id = clinician.id
    info = DemoInfo(DEMO_USER, password, [p.code for p in DEMO_PATIENTS])
    n_sessions = weeks * sessions_per_week
    start_day = (now - dt.timedelta(weeks=weeks)).replace(hour=9, minute=0, second=0, microsecond=0)
    for pi, dp in enumerate(DEMO_PATIENTS):
        for k in range(n_sessions):
            at = start_day + dt.timedelta(
                days=7 * (k // sessions_per_week) + 2 * (k % sessions_per_week), hours=pi
            )
            with db.transaction() as s:
                actor = s.get(Clinician, clinician_id)
                patient = s.scalars(select(Patient).where(Patient.code == dp.code)).one()
                plan = s.scalars(select(Plan).where(Plan.patient_id == patient.id)).one()
                version = active_version(s, plan)
                assert version is not None
                sched = create_scheduled(
                    s,
                    actor,
                    patient,
                    version,
                    station=station,
                    starts_at=at,
                    duration_s=600.0,
                    now=at,
                    allow_past=True,
                )
                started = start_run(s, actor, sched, now=at)
                run_id, blocks = started.id, version.blocks
                lo, hi, v, p = dp.limits
                limits = PatientLimits(lo, hi, v, p)
                weights = weights_from_bytes(last_cmac_weights(s, patient.id))
            sim_patient = load_patient(dp.preset).improved(dp.improvement_per_session * k)
            result = run_plan_offline(
                str(run_id),
                build_sequence(blocks),
                limits,
                plant_params=PlantParams(patient=sim_patient),
                cmac_weights=weights,
                seed=seed_value + 1000 * pi + k,
            )
            with db.transaction() as s:
                for seq, chunk in enumerate(result.chunks):
                    add_telemetry(s, run_id, seq, float(chunk.t0_s), chunk.channels)
            with db.transaction() as s:
                finished = apply_outcome(s, result.outcome, station=station)
                assert finished is not None
                finished.ended_at = at + dt.timedelta(
                    seconds=float(sum(len(c) for c in result.chunks)) / 1000.0
                )
                plan = s.scalars(select(Plan).join(Patient).where(Patient.code == dp.code)).one()
                proposed = [pv for pv in plan.versions if pv.status == "proposed"]
                if proposed:
                    decider = s.get(Clinician, clinician_id)
                    assert decider is not None
                    decide_version(s, decider, plan, proposed[-1].version, accept=True)
                    audit.record(
                        s,
                        actor_id=clinician_id,
                        action="demo.accept_proposal",
                        entity="plan",
                        entity_id=plan.id,
                        new={"version": proposed[-1].version},
                    )
            info.runs += 1
        with db.read_session() as s:
            plan = s.scalars(select(Plan).join(Patient).where(Patient.code == dp.code)).one()
            info.versions[dp.code] = max(pv.version for pv in plan.versions)
    return info
