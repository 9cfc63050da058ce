"""The progression rule (the paper's progressive scheme, §5.2 (3)): extend the range step by step.

A plan version may carry a rule ``{after_sessions: K, max_steady_state_error_deg, max_assistance_share,
extend_deg: Δ}``. When the last K *completed* runs of the active version all kept their steady-state error
and their assistance share under the thresholds, :func:`evaluate` stores a *proposed* next version whose
upper bound is Δ higher (never above the patient's allowed maximum); the clinician accepts, rejects or
edits it (a new version). Proposals and decisions are versioned and audited like every plan change.

How each block's upper bound grows by Δ:
convex, trapezoid, saturated_sinusoid: ``high_deg``;  range_extension: the extension becomes the base
(``base_high_deg = extended_high_deg``) and ``extended_high_deg`` grows (0.2-16° then 16-19°, next
0.2-19° then 19-22°);  stepped_square: one more level Δ above the highest;  sinusoid: the crest rises by Δ
with the trough fixed;  hold: unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from sessions_db.errors import Invalid
from sessions_db.models import Patient, Plan, PlanVersion, SessionRun
from sessions_db.patients import limits_of
from sessions_db.plans import active_version, add_version, validate_blocks


@dataclass(frozen=True)
class Decision:
    proposed: PlanVersion | None
    reason: str


def _r(x: float) -> float:
    return round(float(x), 3)


def extend_blocks(blocks: list[dict[str, Any]], delta_deg: float, max_deg: float) -> list[dict[str, Any]]:
    out = []
    for b in blocks:
        b = dict(b)
        kind = b.get("kind")
        if kind in ("convex", "trapezoid", "saturated_sinusoid"):
            b["high_deg"] = _r(min(b["high_deg"] + delta_deg, max_deg))
        elif kind == "range_extension":
            new_ext = _r(min(b["extended_high_deg"] + delta_deg, max_deg))
            if new_ext > b["extended_high_deg"]:
                b["base_high_deg"], b["extended_high_deg"] = b["extended_high_deg"], new_ext
        elif kind == "stepped_square":
            top = max(b["levels_deg"])
            new = _r(min(top + delta_deg, max_deg))
            if new > top and len(b["levels_deg"]) < 100:
                b["levels_deg"] = [*b["levels_deg"], new]
        elif kind == "sinusoid":
            crest = b["center_deg"] + b["amplitude_deg"]
            new_crest = min(crest + delta_deg, max_deg)
            grow = max(0.0, new_crest - crest)
            b["center_deg"] = _r(b["center_deg"] + grow / 2)
            b["amplitude_deg"] = _r(b["amplitude_deg"] + grow / 2)
        out.append(b)
    return out


def evaluate(session: Session, plan: Plan) -> Decision:
    """Apply the active version's rule now; store and return a proposal when it fires."""
    v = active_version(session, plan)
    if v is None:
        return Decision(None, "the plan has no active version")
    pending = session.scalar(
        select(PlanVersion).where(
            PlanVersion.plan_id == plan.id, PlanVersion.status == "proposed", PlanVersion.version > v.version
        )
    )
    if pending is not None:
        return Decision(pending, f"version {pending.version} is already proposed and awaits a decision")
    rule = v.progression
    if not rule:
        return Decision(None, f"version {v.version} has no progression rule")
    k = int(rule["after_sessions"])
    runs = list(
        session.scalars(
            select(SessionRun)
            .where(SessionRun.plan_version_id == v.id, SessionRun.status == "completed")
            .order_by(SessionRun.ended_at.desc(), SessionRun.id.desc())
            .limit(k)
        )
    )
    if len(runs) < k:
        return Decision(None, f"{len(runs)} of {k} completed sessions on version {v.version}")
    sse_max, assist_max = float(rule["max_steady_state_error_deg"]), float(rule["max_assistance_share"])
    for run in runs:
        if run.steady_state_error_deg is None or run.steady_state_error_deg > sse_max:
            return Decision(
                None,
                f"run {run.id}: steady-state error {run.steady_state_error_deg} deg is not under "
                f"{sse_max:g} deg",
            )
        if run.assistance_share is None or run.assistance_share > assist_max:
            return Decision(
                None, f"run {run.id}: assistance share {run.assistance_share} is not under {assist_max:g}"
            )
    patient = session.get(Patient, plan.patient_id)
    assert patient is not None
    new_blocks = extend_blocks(v.blocks, float(rule["extend_deg"]), patient.theta_max_deg)
    if new_blocks == v.blocks:
        return Decision(
            None, f"the upper bound is already at the patient's maximum {patient.theta_max_deg:g} deg"
        )
    try:
        validate_blocks(new_blocks, limits_of(patient))
    except Invalid as exc:
        return Decision(None, f"the extended plan would not be valid: {exc.message}")
    proposed = add_version(
        session,
        None,
        plan,
        blocks=new_blocks,
        progression=rule,
        status="proposed",
        note=f"proposed by the progression rule after {k} sessions (+{rule['extend_deg']:g} deg)",
    )
    return Decision(
        proposed, f"the last {k} sessions met the thresholds: upper bound +{rule['extend_deg']:g} deg"
    )
