"""Wire schemas of the clinical API (families XBase / XCreate / XUpdate / XPublic, kept apart from the tables).

Every numeric field has explicit bounds. Limits a clinician sets accept a *plausible* range here (so a
value above the device's engineering cap reaches the data layer, is refused with 422 naming the field and
is audited, LIM-4); the caps themselves are in ``sessions_db.limits``.
"""

from __future__ import annotations

import datetime as dt
import re
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    AwareDatetime,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    field_validator,
)

from sessions_db.limits import PLAUSIBLE_ANGLE_DEG, PLAUSIBLE_PRESSURE_BAR, PLAUSIBLE_SPEED_DEG_S

MAX_ID = 2**31 - 1
Id = Annotated[int, Field(ge=1, le=MAX_ID)]
Angle = Annotated[float, Field(ge=-PLAUSIBLE_ANGLE_DEG, le=PLAUSIBLE_ANGLE_DEG, description="deg")]
Speed = Annotated[float, Field(gt=0, le=PLAUSIBLE_SPEED_DEG_S, description="deg/s")]
Pressure = Annotated[float, Field(gt=0, le=PLAUSIBLE_PRESSURE_BAR, description="bar")]
Station = Annotated[str, Field(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_.\-]+$")]
#: Dates and times the API takes are within these years: arithmetic on them (a day's end, a booking's end,
#: a time zone's offset) never leaves Python's date range.
FIRST_DAY, LAST_DAY = dt.date(1970, 1, 1), dt.date(9998, 12, 31)
_ISO_DAY = re.compile(r"^\d{4}-\d{2}-\d{2}$")


def _iso_day(v: Any) -> Any:
    if isinstance(v, dt.date):
        return v
    if not isinstance(v, str) or not _ISO_DAY.match(v):
        raise ValueError("must be a day written YYYY-MM-DD")
    return v


def _utc_time(v: dt.datetime) -> dt.datetime:
    try:
        utc = v.astimezone(dt.UTC)
    except OverflowError:
        raise ValueError("is out of range") from None
    if not FIRST_DAY <= utc.date() <= LAST_DAY:
        raise ValueError(f"must be between {FIRST_DAY} and {LAST_DAY}")
    return utc


#: A UTC day (``YYYY-MM-DD`` only: no timestamps, no other forms), 1970-01-01 to 9998-12-31.
Day = Annotated[dt.date, BeforeValidator(_iso_day), Field(ge=FIRST_DAY, le=LAST_DAY)]
#: A time with its UTC offset, returned in UTC, 1970-01-01 to 9998-12-31.
UtcTime = Annotated[AwareDatetime, Field(strict=False), AfterValidator(_utc_time)]


def _no_nul(value: Any) -> Any:
    if isinstance(value, str):
        if "\x00" in value:
            raise ValueError("must not contain NUL characters")
    elif isinstance(value, list | tuple):
        for v in value:
            _no_nul(v)
    elif isinstance(value, dict):
        for k, v in value.items():
            _no_nul(k)
            _no_nul(v)
    return value


class Strict(BaseModel):
    """Every request body: unknown fields refused, no conversions (no booleans or strings as numbers, no
    numbers as booleans; times are the one exception, as JSON has no time type), no NUL in any text."""

    model_config = ConfigDict(extra="forbid", strict=True)

    @field_validator("*", mode="after")
    @classmethod
    def _text_without_nul(cls, value: Any) -> Any:
        return _no_nul(value)


class Public(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# -- auth ------------------------------------------------------------------------------------------------


class LoginRequest(Strict):
    username: str = Field(min_length=1, max_length=64)
    password: str = Field(min_length=1, max_length=256)


class PasswordChange(Strict):
    current_password: str = Field(min_length=1, max_length=256)
    new_password: str = Field(
        min_length=1,
        max_length=256,
        description="10 to 256 characters, not the user name, not a few characters repeated, not a common one",
    )


class ClinicianPublic(Public):
    id: int
    username: str
    display_name: str
    role: str
    active: bool
    created_at: dt.datetime


class LoginResponse(BaseModel):
    user: ClinicianPublic
    csrf_token: str = Field(description="echo in the X-CSRF-Token header on state-changing requests")
    inactivity_logout_s: float


class TokenResponse(BaseModel):
    access_token: str
    token_type: Literal["bearer"] = "bearer"
    user: ClinicianPublic
    inactivity_logout_s: float


# -- clinicians ------------------------------------------------------------------------------------------

Username = Annotated[str, Field(min_length=3, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]
Password = Annotated[str, Field(min_length=10, max_length=256)]


class ClinicianBase(Strict):
    username: Username
    display_name: str = Field(min_length=1, max_length=128)
    role: Literal["clinician", "admin"] = "clinician"


class ClinicianCreate(ClinicianBase):
    password: Password


class ClinicianUpdate(Strict):
    display_name: str | None = Field(None, min_length=1, max_length=128)
    role: Literal["clinician", "admin"] | None = None
    active: bool | None = None
    password: Password | None = None


# -- patients --------------------------------------------------------------------------------------------


class PatientBase(Strict):
    code: str = Field(
        min_length=1,
        max_length=32,
        pattern=r"^[A-Za-z0-9_.\-]+$",
        description="pseudonymous clinic code (the only patient reference in logs)",
    )
    display_name: str = Field(min_length=1, max_length=128)
    affected_side: Literal["left", "right"]
    notes: str = Field("", max_length=4000)
    theta_min_deg: Angle
    theta_max_deg: Angle
    speed_limit_deg_s: Speed
    p_max_bar: Pressure


class PatientCreate(PatientBase):
    clinician_id: Id | None = Field(None, description="admin only; default: the caller")


class PatientUpdate(Strict):
    code: str | None = Field(None, min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_.\-]+$")
    display_name: str | None = Field(None, min_length=1, max_length=128)
    affected_side: Literal["left", "right"] | None = None
    notes: str | None = Field(None, max_length=4000)
    theta_min_deg: Angle | None = None
    theta_max_deg: Angle | None = None
    speed_limit_deg_s: Speed | None = None
    p_max_bar: Pressure | None = None
    clinician_id: Id | None = None


class PatientPublic(Public):
    id: int
    clinician_id: int
    code: str
    display_name: str
    affected_side: str
    notes: str
    theta_min_deg: float
    theta_max_deg: float
    speed_limit_deg_s: float
    p_max_bar: float
    created_at: dt.datetime
    updated_at: dt.datetime


class PatientRowPublic(Public):
    """A patient in the list: their last and next session and what needs doing (``status``: attention = a
    safety event not acknowledged, new = never treated, active = treated in the last 30 days or booked,
    inactive = neither)."""

    patient: PatientPublic
    last_run_at: dt.datetime | None
    last_run_status: str | None
    next_session_at: dt.datetime | None
    runs_recent: int = Field(description="sessions started in the last 30 days")
    open_alarms: int = Field(description="safety events not yet acknowledged")
    status: Literal["attention", "new", "active", "inactive"]


class PatientOverview(BaseModel):
    total: int = Field(description="patients matching the filters (the page holds at most `limit`)")
    items: list[PatientRowPublic]


# -- plan blocks (the wire vocabulary of control_core.trajectories) --------------------------------------

Freq = Annotated[float, Field(ge=1e-3, le=10.0, description="Hz")]
Cycles = Annotated[int, Field(ge=1, le=1000)]
Reps = Annotated[int, Field(ge=1, le=1000)]
BlockSpeed = Annotated[float, Field(gt=0, le=600.0, description="deg/s")]
Duration = Annotated[float, Field(ge=1e-3, le=3600.0, description="s")]


class _Block(Strict):
    repetitions: Reps | None = None
    speed_limit_deg_s: BlockSpeed | None = None


class SinusoidBlock(_Block):
    kind: Literal["sinusoid"]
    center_deg: Angle
    amplitude_deg: float = Field(ge=0, le=PLAUSIBLE_ANGLE_DEG)
    frequency_hz: Freq
    cycles: Cycles | None = None


class SaturatedSinusoidBlock(_Block):
    kind: Literal["saturated_sinusoid"]
    low_deg: Angle
    high_deg: Angle
    frequency_hz: Freq
    cycles: Cycles | None = None
    saturation: float | None = Field(None, ge=1.0, le=100.0)


class TrapezoidBlock(_Block):
    kind: Literal["trapezoid"]
    low_deg: Angle
    high_deg: Angle
    frequency_hz: Freq
    cycles: Cycles | None = None
    ramp_fraction: float | None = Field(None, ge=0.01, le=0.5)


class SteppedSquareBlock(_Block):
    kind: Literal["stepped_square"]
    low_deg: Angle
    levels_deg: list[Angle] = Field(min_length=1, max_length=100)
    hold_s: float | None = Field(None, ge=0.0, le=3600.0)


class ConvexBlock(_Block):
    kind: Literal["convex"]
    low_deg: Angle
    high_deg: Angle
    period_s: float = Field(ge=0.1, le=3600.0)
    cycles: Cycles | None = None
    hold_fraction: float | None = Field(None, ge=0.0, le=0.45)


class RangeExtensionBlock(_Block):
    kind: Literal["range_extension"]
    low_deg: Angle
    base_high_deg: Angle
    extended_high_deg: Angle
    period_s: float = Field(ge=0.1, le=3600.0)
    cycles_per_step: Cycles | None = None


class HoldBlock(_Block):
    kind: Literal["hold"]
    angle_deg: Angle
    duration_s: Duration


Block = Annotated[
    SinusoidBlock
    | SaturatedSinusoidBlock
    | TrapezoidBlock
    | SteppedSquareBlock
    | ConvexBlock
    | RangeExtensionBlock
    | HoldBlock,
    Field(discriminator="kind"),
]
Blocks = Annotated[list[Block], Field(min_length=1, max_length=100)]


class ProgressionRule(Strict):
    """After ``after_sessions`` completed sessions of the active version whose steady-state error and
    assistance share stay under the thresholds, propose a version whose upper bound is ``extend_deg`` higher
    (never beyond the patient's allowed range)."""

    after_sessions: int = Field(3, ge=1, le=50)
    max_steady_state_error_deg: float = Field(2.0, gt=0, le=30.0)
    max_assistance_share: float = Field(0.6, gt=0, le=1.0)
    extend_deg: float = Field(3.0, ge=0.1, le=20.0)


class PlanVersionCreate(Strict):
    blocks: Blocks
    progression: ProgressionRule | None = None
    note: str = Field("", max_length=500)


class PlanCreate(PlanVersionCreate):
    patient_id: Id
    name: str = Field(min_length=1, max_length=128)


class PlanUpdate(Strict):
    name: str = Field(min_length=1, max_length=128)


class PlanVersionPublic(Public):
    version: int
    status: str
    blocks: list[dict[str, Any]]
    progression: dict[str, Any] | None
    note: str
    created_by: int | None
    created_at: dt.datetime


class PlanPublic(Public):
    id: int
    patient_id: int
    name: str
    created_at: dt.datetime
    active_version: int | None
    versions: list[PlanVersionPublic]


class PreviewRequest(Strict):
    version: Annotated[int, Field(ge=1, le=MAX_ID)] | None = Field(
        None, description="default: the active one"
    )
    blocks: Blocks | None = Field(None, description="preview these blocks instead of a stored version")
    dt_s: float = Field(
        0.05, ge=0.001, le=10.0, description="sample step [s] (coarsened to at most 20000 points)"
    )


LimitsSource = Literal["patient", "engineering_caps"]


class PlanPreviewRequest(PlanVersionCreate):
    """The body of ``POST /api/plans`` (only ``blocks`` required), previewed without storing anything."""

    patient_id: Id | None = Field(
        None, description="check against this patient's limits; default: the device's engineering caps"
    )
    name: str | None = Field(None, min_length=1, max_length=128, description="ignored (a plan body's name)")
    dt_s: float = Field(
        0.05, ge=0.001, le=10.0, description="sample step [s] (coarsened to at most 20000 points)"
    )


class PreviewResponse(BaseModel):
    duration_s: float
    dt_s: float
    t_s: list[float]
    theta_deg: list[float]
    dtheta_deg_s: list[float]
    block_index: list[int]
    range_deg: list[float] = Field(min_length=2, max_length=2, description="[lowest, highest] angle [deg]")
    peak_speed_deg_s: float
    within_limits: bool
    problem: str | None = Field(description="the first limit the plan breaks, naming the block and field")
    problem_field: str | None = Field(
        None, description="where the problem is, e.g. blocks[1].high_deg or blocks[0].speed_limit_deg_s"
    )
    patient_limits: dict[str, float] = Field(description="the limits checked against (see limits_source)")
    limits_source: LimitsSource = Field(
        "patient", description="the patient's limits, or the device's engineering caps (no patient given)"
    )


class ProgressionDecision(BaseModel):
    proposed: PlanVersionPublic | None
    reason: str


# -- schedule --------------------------------------------------------------------------------------------


class ScheduledBase(Strict):
    patient_id: Id
    plan_id: Id
    version: Annotated[int, Field(ge=1, le=MAX_ID)] | None = Field(
        None, description="default: the active one"
    )
    station: Station
    starts_at: UtcTime
    duration_s: float | None = Field(None, ge=10.0, le=4 * 3600.0, description="default: the plan's + 60 s")


class ScheduledCreate(ScheduledBase):
    pass


class ScheduledPublic(Public):
    id: int
    patient_id: int
    plan_version_id: int
    plan_id: int
    version: int
    station: str
    starts_at: dt.datetime
    ends_at: dt.datetime
    status: str
    created_by: int | None


# -- runs ------------------------------------------------------------------------------------------------


class RunCreate(Strict):
    scheduled_session_id: Id


class RunStop(Strict):
    reason: Literal["clinician", "api", "other"] = "clinician"


class RunPublic(Public):
    id: int
    scheduled_session_id: int | None
    patient_id: int
    plan_version_id: int | None = Field(
        description="the plan version played; null: a calibration or assessment run"
    )
    kind: Literal["therapy", "calibration", "assessment"] = Field(
        "therapy",
        description="a therapy session, a calibration of the arm for the patient or a robot assessment "
        "of the patient (neither of the last two plays a plan)",
    )
    calibration_note: dict[str, Any] | None = Field(
        None,
        description="a calibration run: {stored, version | reason}; a therapy session run with a "
        "calibration's controller: {calibration_id, version, check, warning}; an assessment run: "
        "{assessment, limits, settings} and, once answered, {stored, assessment_id, version | reason}",
    )
    station: str
    status: str
    started_at: dt.datetime | None
    ended_at: dt.datetime | None = Field(
        description="when the run's data ends (an interrupted run: its last sample)"
    )
    samples: int = Field(description="samples stored")
    samples_expected: int | None = Field(
        None, description="samples the loop recorded (one per period); null: not known (an interrupted run)"
    )
    samples_lost: int | None = Field(None, description="samples recorded but not stored; null: not known")
    telemetry_complete: bool | None = Field(
        None, description="every recorded sample stored; false: the run's data has a gap, whatever its status"
    )
    range_min_deg: float | None
    range_max_deg: float | None
    rmse_deg: float | None
    steady_state_error_deg: float | None
    assistance_share: float | None
    peak_pressure_bar: float | None
    timing_summary: dict[str, Any] | None
    fault_record: dict[str, Any] | None
    live: dict[str, Any] | None = None


class BlockMetricPublic(Public):
    block_index: int
    repetition: int | None
    kind: str
    samples: int
    range_min_deg: float | None
    range_max_deg: float | None
    rmse_deg: float | None
    steady_state_error_deg: float | None
    rise_time_s: float | None
    overshoot_pct: float | None
    peak_pressure_bar: float | None
    assistance_share: float | None


class SafetyEventPublic(Public):
    id: int
    run_id: int | None
    patient_id: int | None
    station: str
    at: dt.datetime
    kind: str
    priority: str
    cause_code: str
    message: str
    acknowledged_at: dt.datetime | None
    acknowledged_by: int | None


class AuditPublic(Public):
    id: int
    at: dt.datetime
    actor_id: int | None
    action: str
    entity: str
    entity_id: int | None
    old: dict[str, Any] | None
    new: dict[str, Any] | None


class ProgressSession(BaseModel):
    run_id: int
    started_at: str | None
    status: str
    plan_id: int
    version: int
    duration_s: float | None
    range_min_deg: float | None
    range_max_deg: float | None
    rmse_deg: float | None
    steady_state_error_deg: float | None
    assistance_share: float | None
    peak_pressure_bar: float | None
    samples: int
    samples_lost: int | None
    telemetry_complete: bool | None = Field(description="false: samples were lost, whatever the status")


class ProgressAssessment(BaseModel):
    """One usable robot assessment in the progress report's trend."""

    version: int
    at: str
    values: dict[str, float | None] = Field(description="the value of each quantity")
    uncertainty: dict[str, float | None] = Field(description="each value's standard deviation")
    summary: str = Field(description="the result in a therapist's words")


class ProgressReport(BaseModel):
    """A patient's progress over their sessions (``GET /api/patients/{id}/progress``; .csv and .html too)."""

    patient: dict[str, Any] = Field(description="id, code, affected_side, limits")
    generated_at: str
    sessions: list[ProgressSession]
    range: dict[str, float | None]
    error: dict[str, float | None]
    assistance: dict[str, float | None]
    adherence: dict[str, float | int | None]
    safety_events: dict[str, Any]
    assessments: dict[str, list[ProgressAssessment]] = Field(
        description="each robot assessment kind's usable results, oldest first (the trend)"
    )


class StorageHealth(BaseModel):
    ok: bool = Field(description="the clinical record can be written")
    error: str | None = Field(None, description="why not: the last storage error, or too little free space")
    failing_for_s: float | None = Field(None, description="how long writes have been failing [s]")
    pending_chunks: int = Field(0, description="telemetry chunks waiting to be stored")
    pending_outcomes: int = Field(0, description="run outcomes and alarms waiting to be stored")
    free_bytes: int | None = Field(None, description="free space for the SQLite file (null: PostgreSQL)")


class Health(BaseModel):
    """200 when the station can record a session; 503 (same body) when it cannot."""

    status: Literal["ok", "degraded"]
    database: str
    engine: str | None
    station: str
    telemetry: dict[str, float] | None = None
    storage: StorageHealth | None = None


# -- calibrations ------------------------------------------------------------------------------------------


class CalibrationPublic(Public):
    """One calibration of the arm for a patient (an immutable version)."""

    id: int
    patient_id: int
    version: int = Field(description="1, 2, ... per patient")
    station: str
    run_id: int = Field(description="the calibration run it came from")
    created_by: int | None = Field(description="the clinician who started the calibration")
    created_at: dt.datetime
    usable: bool = Field(description="false: the sessions do not use it (see reason)")
    reason: str = Field(description="why it is not usable (empty when it is)")
    estimates: dict[str, Any] = Field(
        description="the estimates and their standard errors (control_core.calibration.Calibration)"
    )
    summary: dict[str, str] = Field(description="the calibration in a therapist's words")


class CalibrationRunPublic(BaseModel):
    """The patient's last calibration run and what it gave."""

    id: int
    status: str
    started_at: dt.datetime | None
    ended_at: dt.datetime | None
    estimating: bool = Field(description="the run ended and its estimate is being computed")
    stored: bool | None = Field(description="it gave a calibration; null: not known yet")
    version: int | None = Field(None, description="the calibration version it gave")
    reason: str | None = Field(None, description="why it gave no calibration")


class CalibrationWarning(BaseModel):
    run_id: int = Field(description="the session that no longer matched")
    at: dt.datetime | None
    message: str


class CalibrationStatus(BaseModel):
    """A patient's calibration at a glance (the dashboard's Calibration section)."""

    patient_id: int
    latest: CalibrationPublic | None = Field(description="the newest calibration, usable or not")
    in_use: CalibrationPublic | None = Field(
        description="the newest usable calibration: the one the patient's sessions use"
    )
    last_run: CalibrationRunPublic | None
    warning: CalibrationWarning | None = Field(
        description="a session after the calibration in use no longer matched it: calibrate again"
    )


# -- assessments -------------------------------------------------------------------------------------------


class AssessmentSettings(Strict):
    """What a clinician may set for an assessment (each optional; the allowed ranges are checked with the
    plan, control_core.station_assessments.StationSettings)."""

    speed_deg_s: float | None = Field(
        None, description="the slow moves' peak speed [deg/s], 1-30, default 10"
    )
    stop_torque_nm: float | None = Field(
        None, description="passive range: the resistance that marks an end [N·m], 0.1-5, default 1"
    )
    speeds_deg_s: list[float] | None = Field(
        None, description="stretch: the stretch speeds [deg/s] (those above 90 % of the speed cap left out)"
    )
    catch_torque_nm: float | None = Field(
        None, description="stretch: the resistance above the elastic torque that marks the catch [N·m]"
    )
    limb_mass_kg: float | None = Field(
        None, description="the patient's forearm and hand [kg], 0-10 (0: not modelled, its weight counts)"
    )
    limb_com_m: float | None = Field(
        None, description="their centre of mass from the elbow [m], default 0.15"
    )
    limb_inertia_kgm2: float | None = Field(
        None, description="their inertia about the elbow [kg·m²] (default: mass × centre²)"
    )


class AssessmentStart(Strict):
    """Start a robot assessment of the patient on this station."""

    kind: Literal["prom", "stretch"] = Field(
        description="prom: passive range of motion; stretch: resistance to stretch"
    )
    settings: AssessmentSettings | None = None


class AssessmentFinding(BaseModel):
    quantity: str
    value: float | None = Field(description="null: not found (e.g. no catch)")
    unit: str
    uncertainty: float | None = Field(description="the value's standard deviation; null: not known")
    limited_by: str | None = Field(None, description="a range end: 'resistance' or 'limit'")


class AssessmentPublic(Public):
    """One robot assessment of a patient (an immutable version)."""

    id: int
    patient_id: int
    version: int = Field(description="1, 2, ... per patient (every kind together)")
    kind: Literal["prom", "stretch"]
    station: str
    run_id: int = Field(description="the assessment run it came from")
    created_by: int | None = Field(description="the clinician who started the assessment")
    created_at: dt.datetime
    settings: dict[str, Any] = Field(description="the patient's limits and the settings the plan used")
    findings: list[AssessmentFinding]
    notes: list[str]
    usable: bool = Field(description="false: the progress report's trend leaves it out (see reason)")
    reason: str = Field(description="why it is not usable (empty when it is)")
    summary: str = Field(description="the result in a therapist's words")


class AssessmentRunPublic(BaseModel):
    """The patient's last assessment run of a kind and what it gave."""

    id: int
    kind: Literal["prom", "stretch"]
    status: str
    started_at: dt.datetime | None
    ended_at: dt.datetime | None
    analysing: bool = Field(description="the run ended and its record is being analysed")
    stored: bool | None = Field(description="it gave an assessment; null: not known yet")
    version: int | None = Field(None, description="the assessment version it gave")
    reason: str | None = Field(None, description="why it gave no assessment")


class AssessmentStatus(BaseModel):
    """A patient's assessments at a glance (the dashboard's Assessments section)."""

    patient_id: int
    latest: dict[str, AssessmentPublic] = Field(description="the newest assessment of each kind done")
    last_runs: dict[str, AssessmentRunPublic] = Field(description="the last assessment run of each kind")
