"""SQLAlchemy 2 typed models of the clinical records.

All timestamps are UTC (stored naive-UTC, returned timezone-aware by :class:`UTCDateTime`). Strings have
explicit lengths; nullability is explicit on every column. The schema itself is created by the Alembic
migrations in ``sessions_db/migrations`` (never by ``create_all`` in production); a test checks that the
migrated schema and these models agree.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

ROLES = ("clinician", "admin")
SIDES = ("left", "right")
RUN_STATUSES = ("scheduled", "running", "completed", "aborted", "stopped", "stopped_by_safety", "interrupted")
FINAL_RUN_STATUSES = ("completed", "aborted", "stopped", "stopped_by_safety", "interrupted")
SCHEDULE_STATUSES = ("scheduled", "cancelled", "started")
VERSION_STATUSES = ("active", "proposed", "superseded", "rejected")
RUN_KINDS = ("therapy", "calibration", "assessment")


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """Timezone-aware UTC in Python, naive UTC in the database (same on SQLite and PostgreSQL)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        return value.astimezone(dt.UTC).replace(tzinfo=None)

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        return None if value is None else value.replace(tzinfo=dt.UTC)


class Base(DeclarativeBase):
    type_annotation_map = {dt.datetime: UTCDateTime(), dict[str, Any]: JSON, list[Any]: JSON}

    def __repr__(self) -> str:
        cols = ", ".join(
            f"{c.key}={getattr(self, c.key)!r}"
            for c in self.__table__.columns
            if c.key in ("id", "status", "version")
        )
        return f"{type(self).__name__}({cols})"


class Clinician(Base):
    __tablename__ = "clinicians"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    username: Mapped[str] = mapped_column(String(64), unique=True, nullable=False)
    display_name: Mapped[str] = mapped_column(String(128), nullable=False)
    password_hash: Mapped[str] = mapped_column(String(255), nullable=False)
    role: Mapped[str] = mapped_column(String(16), nullable=False, default="clinician")
    active: Mapped[bool] = mapped_column(Boolean, nullable=False, default=True)
    created_at: Mapped[dt.datetime] = mapped_column(nullable=False, default=utcnow)


class AuthSession(Base):
    """A revocable server-side login: a browser cookie session or an API bearer token."""

    __tablename__ = "auth_sessions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True, nullable=False)
    csrf_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    kind: Mapped[str] = mapped_column(String(16), nullable=False)  # cookie | bearer
    clinician_id: Mapped[int] = mapped_column(ForeignKey("clinicians.id"), nullable=False)
    created_at: Mapped[dt.datetime] = mapped_column(nullable=False)
    last_seen_at: Mapped[dt.datetime] = mapped_column(nullable=False)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)

    clinician: Mapped[Clinician] = relationship(lazy="joined")


class Patient(Base):
    __tablename__ = "patients"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    clinician_id: Mapped[int] = mapped_column(ForeignKey("clinicians.id"), nullable=False, index=True)
    code: Mapped[str] = mapped_column(String(32), unique=True, nullable=False)  # pseudonymous clinic code
    display_name: Mapped[str] = mapped_column(String(128), nullable=False)  # identifying: never logged
    affected_side: Mapped[str] = mapped_column(String(8), nullable=False)
    notes: Mapped[str] = mapped_column(Text, nullable=False, default="")  # may identify: never logged
    theta_min_deg: Mapped[float] = mapped_column(Float, nullable=False)
    theta_max_deg: Mapped[float] = mapped_column(Float, nullable=False)
    speed_limit_deg_s: Mapped[float] = mapped_column(Float, nullable=False)
    p_max_bar: Mapped[float] = mapped_column(Float, nullable=False)
    created_at: Mapped[dt.datetime] = mapped_column(nullable=False, default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(nullable=False, default=utcnow)


class Plan(Base):
    __tablename__ = "plans"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), nullable=False, index=True)
    name: Mapped[str] = mapped_column(String(128), nullable=False)
    created_at: Mapped[dt.datetime] = mapped_column(nullable=False, default=utcnow)

    versions: Mapped[list[PlanVersion]] = relationship(
        back_populates="plan", order_by="PlanVersion.version", lazy="selectin"
    )


class PlanVersion(Base):
    """An immutable version of a plan: ordered blocks and a progression rule (JSON, validated on the way in)."""

    __tablename__ = "plan_versions"
    __table_args__ = (UniqueConstraint("plan_id", "version", name="uq_plan_versions_plan_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    plan_id: Mapped[int] = mapped_column(ForeignKey("plans.id"), nullable=False)
    version: Mapped[int] = mapped_column(Integer, nullable=False)
    status: Mapped[str] = mapped_column(String(16), nullable=False)
    blocks: Mapped[list[Any]] = mapped_column(nullable=False)
    progression: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)
    note: Mapped[str] = mapped_column(String(500), nullable=False, default="")
    created_by: Mapped[int | None] = mapped_column(ForeignKey("clinicians.id"), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(nullable=False, default=utcnow)

    plan: Mapped[Plan] = relationship(back_populates="versions")


class ScheduledSession(Base):
    __tablename__ = "scheduled_sessions"
    __table_args__ = (Index("ix_scheduled_sessions_station_start", "station", "starts_at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), nullable=False, index=True)
    plan_version_id: Mapped[int] = mapped_column(ForeignKey("plan_versions.id"), nullable=False)
    station: Mapped[str] = mapped_column(String(32), nullable=False)
    starts_at: Mapped[dt.datetime] = mapped_column(nullable=False)
    ends_at: Mapped[dt.datetime] = mapped_column(nullable=False)
    status: Mapped[str] = mapped_column(String(16), nullable=False, default="scheduled")
    created_by: Mapped[int | None] = mapped_column(ForeignKey("clinicians.id"), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(nullable=False, default=utcnow)

    @property
    def duration_s(self) -> float:
        return (self.ends_at - self.starts_at).total_seconds()


class SessionRun(Base):
    __tablename__ = "session_runs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    scheduled_session_id: Mapped[int | None] = mapped_column(
        ForeignKey("scheduled_sessions.id"), nullable=True, unique=True
    )
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), nullable=False, index=True)
    # None: a calibration run, which plays no plan
    plan_version_id: Mapped[int | None] = mapped_column(ForeignKey("plan_versions.id"), nullable=True)
    # "therapy" (a scheduled session), "calibration" (the arm calibrated for the patient) or "assessment"
    # (a robot assessment of the patient); neither of the last two is therapy: reports, progress and
    # progression leave them out
    kind: Mapped[str] = mapped_column(String(16), nullable=False, default="therapy", server_default="therapy")
    # a calibration run: {"stored": bool, "version": n | "reason": text}; a therapy session: the calibration
    # its controller came from and how the session compared with it ({"calibration_id", "version",
    # "check": {...}, "warning": text | None}); an assessment run: its plan ({"assessment", "limits",
    # "settings"}), then what it gave ("stored": bool, "assessment_id", "version" | "reason"); None: neither
    calibration_note: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)
    station: Mapped[str] = mapped_column(String(32), nullable=False)
    status: Mapped[str] = mapped_column(String(24), nullable=False)
    started_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    ended_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    started_by: Mapped[int | None] = mapped_column(ForeignKey("clinicians.id"), nullable=True)
    timing_summary: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)
    fault_record: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)
    cmac_weights: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)  # npy bytes
    # Session summary (denormalised from the block metrics so that reports stay one query).
    samples: Mapped[int] = mapped_column(Integer, nullable=False, default=0)
    # Samples the loop recorded for the run (its periods): more than ``samples`` means telemetry was lost.
    # None: not known (a run that ended without the loop's count: interrupted by a restart).
    samples_expected: Mapped[int | None] = mapped_column(Integer, nullable=True)
    range_min_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    range_max_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    rmse_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    steady_state_error_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    assistance_share: Mapped[float | None] = mapped_column(Float, nullable=True)
    peak_pressure_bar: Mapped[float | None] = mapped_column(Float, nullable=True)

    # one running run per station, enforced by the database (two servers on one PostgreSQL database)
    __table_args__ = (
        Index(
            "ux_session_runs_station_running",
            "station",
            unique=True,
            sqlite_where=text("status = 'running'"),
            postgresql_where=text("status = 'running'"),
        ),
    )

    @property
    def samples_lost(self) -> int | None:
        """Samples the loop recorded for the run that were not stored (None: not known)."""
        if self.samples_expected is None:
            return None
        return max(0, self.samples_expected - self.samples)

    @property
    def telemetry_complete(self) -> bool | None:
        """Whether every sample the loop recorded was stored (None: not known, e.g. interrupted)."""
        lost = self.samples_lost
        return None if lost is None else lost == 0


class Calibration(Base):
    """One calibration of the arm for a patient: an immutable version (1, 2, ... per patient), from a
    completed calibration run. ``estimates``: ``control_core.calibration.Calibration.to_dict()``;
    ``usable`` False (with ``reason``): the sessions do not use it. Never updated, never deleted: a new
    calibration is a new version."""

    __tablename__ = "calibrations"
    __table_args__ = (UniqueConstraint("patient_id", "version", name="uq_calibrations_patient_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), nullable=False, index=True)
    version: Mapped[int] = mapped_column(Integer, nullable=False)
    station: Mapped[str] = mapped_column(String(32), nullable=False)
    run_id: Mapped[int] = mapped_column(ForeignKey("session_runs.id"), nullable=False, unique=True)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("clinicians.id"), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(nullable=False)
    estimates: Mapped[dict[str, Any]] = mapped_column(nullable=False)
    usable: Mapped[bool] = mapped_column(Boolean, nullable=False)
    reason: Mapped[str] = mapped_column(String(300), nullable=False, default="")


class AssessmentRow(Base):
    """One robot assessment of a patient: an immutable version (1, 2, ... per patient, all kinds
    together), from the completed assessment run it came from. ``kind``: ``prom`` (passive range of
    motion) or ``stretch`` (resistance to stretch); ``settings``: what the plan and the analysis used
    (``control_core.station_assessments.StationSettings`` and the patient's limits); ``findings``: a list
    of ``{quantity, value, unit, uncertainty}``; ``usable`` False (with ``reason``): the progress report
    leaves it out of the trend. Never updated, never deleted: a new assessment is a new version."""

    __tablename__ = "assessments"
    __table_args__ = (UniqueConstraint("patient_id", "version", name="uq_assessments_patient_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), nullable=False, index=True)
    version: Mapped[int] = mapped_column(Integer, nullable=False)
    kind: Mapped[str] = mapped_column(String(16), nullable=False)
    station: Mapped[str] = mapped_column(String(32), nullable=False)
    run_id: Mapped[int] = mapped_column(ForeignKey("session_runs.id"), nullable=False, unique=True)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("clinicians.id"), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(nullable=False)
    settings: Mapped[dict[str, Any]] = mapped_column(nullable=False)
    findings: Mapped[list[Any]] = mapped_column(JSON, nullable=False)
    notes: Mapped[list[Any]] = mapped_column(JSON, nullable=False)
    usable: Mapped[bool] = mapped_column(Boolean, nullable=False)
    reason: Mapped[str] = mapped_column(String(300), nullable=False, default="")


class BlockMetric(Base):
    """Metrics of one repetition of one block (``repetition`` None: the whole block)."""

    __tablename__ = "block_metrics"
    __table_args__ = (Index("ix_block_metrics_run", "run_id", "block_index", "repetition"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("session_runs.id"), nullable=False)
    block_index: Mapped[int] = mapped_column(Integer, nullable=False)
    repetition: Mapped[int | None] = mapped_column(Integer, nullable=True)
    kind: Mapped[str] = mapped_column(String(32), nullable=False)
    samples: Mapped[int] = mapped_column(Integer, nullable=False)
    range_min_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    range_max_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    rmse_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    steady_state_error_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    rise_time_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    overshoot_pct: Mapped[float | None] = mapped_column(Float, nullable=True)
    peak_pressure_bar: Mapped[float | None] = mapped_column(Float, nullable=True)
    assistance_share: Mapped[float | None] = mapped_column(Float, nullable=True)


class TelemetryChunkRow(Base):
    """Full-rate telemetry, one row per engine chunk (≤ 1 s), channels encoded as in docs/data.md."""

    __tablename__ = "telemetry_chunks"
    __table_args__ = (UniqueConstraint("run_id", "seq", name="uq_telemetry_chunks_run_seq"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("session_runs.id"), nullable=False)
    seq: Mapped[int] = mapped_column(Integer, nullable=False)
    t0_s: Mapped[float] = mapped_column(Float, nullable=False)
    n_samples: Mapped[int] = mapped_column(Integer, nullable=False)
    encoding: Mapped[str] = mapped_column(String(16), nullable=False)
    data: Mapped[bytes] = mapped_column(LargeBinary, nullable=False)


class SafetyEvent(Base):
    """Safety events and alarms (stops, e-stops, trips) with their acknowledgement."""

    __tablename__ = "safety_events"
    __table_args__ = (Index("ix_safety_events_patient_at", "patient_id", "at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("session_runs.id"), nullable=True)
    patient_id: Mapped[int | None] = mapped_column(ForeignKey("patients.id"), nullable=True)
    station: Mapped[str] = mapped_column(String(32), nullable=False)
    at: Mapped[dt.datetime] = mapped_column(nullable=False)
    kind: Mapped[str] = mapped_column(String(32), nullable=False)
    priority: Mapped[str] = mapped_column(String(8), nullable=False)  # low | medium | high
    cause_code: Mapped[str] = mapped_column(String(64), nullable=False)
    message: Mapped[str] = mapped_column(String(500), nullable=False, default="")
    acknowledged_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    acknowledged_by: Mapped[int | None] = mapped_column(ForeignKey("clinicians.id"), nullable=True)


class AuditLog(Base):
    """Append-only (LOG-1): database triggers refuse UPDATE and DELETE on this table."""

    __tablename__ = "audit_log"
    __table_args__ = (Index("ix_audit_log_entity", "entity", "entity_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(nullable=False)
    actor_id: Mapped[int | None] = mapped_column(ForeignKey("clinicians.id"), nullable=True)
    action: Mapped[str] = mapped_column(String(64), nullable=False)
    entity: Mapped[str] = mapped_column(String(32), nullable=False)
    entity_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    old: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)
    new: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)


class RecordGeneration(Base):
    """One row whose ``n`` SQLite triggers move on every change to a clinical record: every table but the
    telemetry chunks, the logins and the audit log, and every session_runs column but ``samples``
    (migration 0002). A
    cached read (backend/api/read_cache.py) stays valid while ``n`` stays put."""

    __tablename__ = "record_generation"
    __table_args__ = (CheckConstraint("id = 1", name="ck_record_generation_one_row"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    n: Mapped[int] = mapped_column(Integer, nullable=False)


class SessionNote(Base):
    """The therapist's note of one therapy session: pain and fatigue (0-10, as the patient rates them) and a
    comment. Tied to the patient and, where the session was run, to its run."""

    __tablename__ = "session_notes"
    __table_args__ = (
        Index("ix_session_notes_patient_at", "patient_id", "at"),
        CheckConstraint("pain IS NULL OR (pain >= 0 AND pain <= 10)", name="ck_session_notes_pain"),
        CheckConstraint(
            "fatigue IS NULL OR (fatigue >= 0 AND fatigue <= 10)", name="ck_session_notes_fatigue"
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), nullable=False)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("session_runs.id"), nullable=True)
    clinician_id: Mapped[int] = mapped_column(ForeignKey("clinicians.id"), nullable=False)
    at: Mapped[dt.datetime] = mapped_column(nullable=False)
    pain: Mapped[int | None] = mapped_column(Integer, nullable=True)
    fatigue: Mapped[int | None] = mapped_column(Integer, nullable=True)
    comment: Mapped[str] = mapped_column(Text, nullable=False, default="")
    updated_at: Mapped[dt.datetime] = mapped_column(nullable=False)


class TherapyGoal(Base):
    """A therapy goal scaled for goal attainment scaling (GAS): what each level from -2 (much less than
    expected) to +2 (much more than expected) means for this patient, and the goal's weight."""

    __tablename__ = "therapy_goals"
    __table_args__ = (
        Index("ix_therapy_goals_patient", "patient_id"),
        CheckConstraint("weight >= 1 AND weight <= 10", name="ck_therapy_goals_weight"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), nullable=False)
    clinician_id: Mapped[int] = mapped_column(ForeignKey("clinicians.id"), nullable=False)
    title: Mapped[str] = mapped_column(String(200), nullable=False)
    levels: Mapped[dict[str, Any]] = mapped_column(nullable=False)  # {"-2": text, ..., "2": text}
    weight: Mapped[int] = mapped_column(Integer, nullable=False, default=1)
    status: Mapped[str] = mapped_column(
        String(16), nullable=False, default="active"
    )  # active | achieved | dropped
    created_at: Mapped[dt.datetime] = mapped_column(nullable=False)
    updated_at: Mapped[dt.datetime] = mapped_column(nullable=False)
    ratings: Mapped[list[GoalRating]] = relationship(order_by="GoalRating.at", cascade="all", lazy="selectin")


class GoalRating(Base):
    """One rating of a goal's attainment (-2 … +2) by a therapist, at a date, optionally after a run."""

    __tablename__ = "goal_ratings"
    __table_args__ = (
        Index("ix_goal_ratings_goal_at", "goal_id", "at"),
        CheckConstraint("score >= -2 AND score <= 2", name="ck_goal_ratings_score"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    goal_id: Mapped[int] = mapped_column(ForeignKey("therapy_goals.id"), nullable=False)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("session_runs.id"), nullable=True)
    clinician_id: Mapped[int] = mapped_column(ForeignKey("clinicians.id"), nullable=False)
    at: Mapped[dt.datetime] = mapped_column(nullable=False)
    score: Mapped[int] = mapped_column(Integer, nullable=False)
    comment: Mapped[str] = mapped_column(Text, nullable=False, default="")


class LoginThrottle(Base):
    """Failed log-ins per key (``a:<address>`` and ``u:<user name>|a:<address>``), shared by every station
    of one database: each failure past a key's free allowance doubles the wait before the next try."""

    __tablename__ = "login_throttle"
    key: Mapped[str] = mapped_column(String(128), primary_key=True)
    failures: Mapped[int] = mapped_column(Integer, nullable=False, default=0)
    last_failed_at: Mapped[dt.datetime] = mapped_column(nullable=False)
    blocked_until: Mapped[dt.datetime] = mapped_column(nullable=False)
