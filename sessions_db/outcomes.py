"""What happens when a run ends (engine outcome) or is found interrupted at start-up.

Both paths compute the metrics from the telemetry that was saved, store them with the run summary, record
a safety event when the run was stopped by safety or aborted, and (completed runs) evaluate the plan's
progression rule. Each caller runs this in one short write transaction.
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from sessions_db import runs
from sessions_db.models import Patient, Plan, PlanVersion, SessionRun, TelemetryChunkRow, utcnow
from sessions_db.plans import build_sequence
from sessions_db.session_metrics import compute
from sessions_db.telemetry import ENCODING, encode_chunk

POST_MORTEM_SEQ = -1  # the fault record's last seconds of loop data (FLT-3)


def weights_to_bytes(w: Any) -> bytes | None:
    if w is None:
        return None
    buf = io.BytesIO()
    np.save(buf, np.asarray(w), allow_pickle=False)
    return buf.getvalue()


def weights_from_bytes(b: bytes | None) -> np.ndarray | None:
    if not b:
        return None
    return np.load(io.BytesIO(b), allow_pickle=False)


def jsonable(x: Any) -> Any:
    """JSON-safe copy (non-finite floats -> None, numpy scalars -> Python, arrays dropped)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items() if not isinstance(v, np.ndarray)}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _fault_dict(fr: Any) -> dict[str, Any] | None:
    if fr is None:
        return None
    if isinstance(fr, dict):
        return jsonable(fr)
    keys = ("cause", "safety_id", "value", "t_s", "utc", "periods_to_vent")
    return jsonable({k: getattr(fr, k, None) for k in keys})


def compute_and_store_metrics(session: Session, run: SessionRun) -> None:
    v = session.get(PlanVersion, run.plan_version_id)
    patient = session.get(Patient, run.patient_id)
    assert v is not None and patient is not None
    tel = runs.load_telemetry(session, run.id)
    try:
        seq = build_sequence(v.blocks)
    except ValueError:
        seq = None
    blocks, summary = compute(tel, seq, patient.p_max_bar)
    runs.store_metrics(session, run, blocks, summary)


def apply_outcome(session: Session, outcome: Any, *, station: str) -> SessionRun | None:
    """Store an engine ``SessionOutcome`` for the run it names; None if that run is unknown here."""
    try:
        run_id = int(outcome.run_id)
    except (TypeError, ValueError):
        return None
    run = session.get(SessionRun, run_id)
    if run is None or run.status != "running":
        return None
    fr = getattr(outcome, "fault_record", None)
    runs.finish_run(
        session,
        run,
        status=outcome.status,
        ended_at=utcnow(),
        timing_summary=jsonable(dict(outcome.timing_summary or {})),
        cmac_weights=weights_to_bytes(getattr(outcome, "cmac_weights", None)),
        fault_record=_fault_dict(fr),
    )
    channels = getattr(fr, "channels", None)
    if channels:
        data, n = encode_chunk({k: np.asarray(v) for k, v in channels.items()})
        session.add(
            TelemetryChunkRow(
                run_id=run.id,
                seq=POST_MORTEM_SEQ,
                t0_s=float(getattr(fr, "t_s", 0.0) or 0.0),
                n_samples=n,
                encoding=ENCODING,
                data=data,
            )
        )
    session.flush()
    compute_and_store_metrics(session, run)
    if outcome.status in ("stopped_by_safety", "aborted"):
        fd = run.fault_record or {}
        runs.add_safety_event(
            session,
            station=station,
            kind=outcome.status,
            priority="high",
            cause_code=str(fd.get("cause") or outcome.status),
            message=f"{fd.get('safety_id') or ''} {fd.get('cause') or ''}".strip(),
            run_id=run.id,
            patient_id=run.patient_id,
        )
    if outcome.status == "completed":
        from sessions_db.progression import evaluate

        plan = session.get(Plan, v_plan_id(session, run))
        if plan is not None:
            evaluate(session, plan)
    return run


def v_plan_id(session: Session, run: SessionRun) -> int | None:
    v = session.get(PlanVersion, run.plan_version_id)
    return v.plan_id if v else None


def recover_interrupted(session: Session, station: str | None) -> list[int]:
    """Start-up: runs a crash left ``running`` become ``interrupted``, with metrics from the saved telemetry."""
    ids = runs.mark_interrupted(session, station)
    for run_id in ids:
        run = session.get(SessionRun, run_id)
        assert run is not None
        compute_and_store_metrics(session, run)
        runs.add_safety_event(
            session,
            station=run.station,
            kind="interrupted",
            priority="medium",
            cause_code="server_restart",
            message="the server stopped while the run was active",
            run_id=run.id,
            patient_id=run.patient_id,
        )
    return ids


def store_alarm(session: Session, alarm: Any, *, station: str) -> None:
    """An engine ``Alarm`` (priority, UTC time, cause code, run) as a safety event (ALM-1)."""
    import datetime as dt

    run_id = patient_id = None
    try:
        run = session.get(SessionRun, int(alarm.run_id)) if alarm.run_id is not None else None
    except (TypeError, ValueError):
        run = None
    if run is not None:
        run_id, patient_id = run.id, run.patient_id
    try:
        at = dt.datetime.fromisoformat(str(alarm.utc).replace("Z", "+00:00"))
        at = at if at.tzinfo else at.replace(tzinfo=dt.UTC)
    except ValueError:
        at = utcnow()
    runs.add_safety_event(
        session,
        station=station,
        kind="alarm",
        priority=str(alarm.priority)[:8],
        cause_code=str(alarm.code),
        message=f"{alarm.safety_id} {alarm.message}".strip(),
        run_id=run_id,
        patient_id=patient_id,
        at=at,
    )
