"""Progress reports of one patient: JSON, CSV and a printable HTML page.

Everything comes from three queries (the runs with their denormalised summary, the safety events and the
usable robot assessments), so a patient with hundreds of sessions reports in a few milliseconds. Trends are least-squares slopes per
session over the completed (and interrupted) runs, in the unit of the quantity per session.
"""

from __future__ import annotations

import csv
import datetime as dt
import html
import io
import math
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from sessions_db import assessments as assessment_data
from sessions_db.models import Patient, PlanVersion, SafetyEvent, ScheduledSession, SessionRun

COLUMNS = (
    "run_id",
    "started_at",
    "status",
    "plan_id",
    "version",
    "duration_s",
    "range_min_deg",
    "range_max_deg",
    "rmse_deg",
    "steady_state_error_deg",
    "assistance_share",
    "peak_pressure_bar",
    "samples",
    "samples_lost",
    "telemetry_complete",
)
MEASURED = ("completed", "interrupted", "stopped", "stopped_by_safety")


def _slope(values: list[float | None]) -> float | None:
    pts = [(i, v) for i, v in enumerate(values) if v is not None and math.isfinite(v)]
    if len(pts) < 2:
        return None
    x = np.array([p[0] for p in pts], float)
    y = np.array([p[1] for p in pts], float)
    return float(np.polyfit(x, y, 1)[0])


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else round(float(x), nd)


def _fmt(x: Any, unit: str = "°") -> str:
    return "?" if x is None else f"{float(x):.0f}{unit}"


def assessment_summary(kind: str, findings: list[dict[str, Any]]) -> str:
    """A robot assessment's result in a therapist's words."""
    by = {f.get("quantity"): f for f in findings if isinstance(f, dict)}
    if kind == "prom":
        fl, ex, rg = (by.get(f"prom_{q}_deg", {}) for q in ("flexion", "extension", "range"))
        if not fl or not ex:
            return "no passive range found"
        out = f"passive range {_fmt(ex.get('value'))}-{_fmt(fl.get('value'))} ({_fmt(rg.get('value'))})"
        ends = [n for n, f in (("extension", ex), ("flexion", fl)) if f.get("limited_by") == "limit"]
        if ends:
            out += f"; {' and '.join(ends)} stopped at the allowed limit"
        return out
    slope = by.get("stretch_slope_nms_per_rad", {}).get("value")
    if slope is None:
        return "no resistance to stretch found"
    out = f"velocity-dependent resistance {float(slope):.2f} N·m·s/rad"
    thr = by.get("stretch_threshold_deg_s", {}).get("value")
    if thr is not None:
        out += f" above {_fmt(thr, '°/s')}"
    catch = by.get("stretch_catch_deg", {}).get("value")
    out += f"; catch at {_fmt(catch)}" if catch is not None else "; no catch"
    return out


def assessment_trend(session: Session, patient_id: int) -> dict[str, list[dict[str, Any]]]:
    """Each assessment kind's usable results over time, oldest first: version, when, the values and
    their uncertainties by quantity, the result in words."""
    out: dict[str, list[dict[str, Any]]] = {k: [] for k in assessment_data.KINDS}
    for row in assessment_data.trend(session, patient_id):
        findings = [f for f in (row.findings or []) if isinstance(f, dict)]
        out.setdefault(row.kind, []).append(
            {
                "version": row.version,
                "at": row.created_at.isoformat(),
                "values": {str(f.get("quantity")): f.get("value") for f in findings},
                "uncertainty": {str(f.get("quantity")): f.get("uncertainty") for f in findings},
                "summary": assessment_summary(row.kind, findings),
            }
        )
    return out


def progress(session: Session, patient: Patient, now: dt.datetime) -> dict[str, Any]:
    q = (
        select(SessionRun, PlanVersion.plan_id, PlanVersion.version)
        .join(PlanVersion, SessionRun.plan_version_id == PlanVersion.id)
        .where(SessionRun.patient_id == patient.id, SessionRun.kind == "therapy")  # not calibrations
        .order_by(SessionRun.started_at, SessionRun.id)
    )
    sessions: list[dict[str, Any]] = []
    for run, plan_id, version in session.execute(q):
        dur = (run.ended_at - run.started_at).total_seconds() if run.ended_at and run.started_at else None
        sessions.append(
            {
                "run_id": run.id,
                "started_at": run.started_at.isoformat() if run.started_at else None,
                "status": run.status,
                "plan_id": plan_id,
                "version": version,
                "duration_s": _r(dur, 1),
                "range_min_deg": _r(run.range_min_deg),
                "range_max_deg": _r(run.range_max_deg),
                "rmse_deg": _r(run.rmse_deg),
                "steady_state_error_deg": _r(run.steady_state_error_deg),
                "assistance_share": _r(run.assistance_share),
                "peak_pressure_bar": _r(run.peak_pressure_bar),
                "samples": run.samples,
                "samples_lost": run.samples_lost,
                # false: samples were lost, whatever the status says (never a clean "completed")
                "telemetry_complete": run.telemetry_complete,
            }
        )
    measured = [s for s in sessions if s["status"] in MEASURED and s["range_max_deg"] is not None]
    # range progression: sessions that ran their plan to the end (a stopped run covers only part of it)
    full = [s for s in measured if s["status"] == "completed"]
    ranges = [s["range_max_deg"] - s["range_min_deg"] for s in full]
    scheduled_past = (
        session.scalar(
            select(func.count())
            .select_from(ScheduledSession)
            .where(
                ScheduledSession.patient_id == patient.id,
                ScheduledSession.status != "cancelled",
                ScheduledSession.starts_at <= now,
            )
        )
        or 0
    )
    completed = sum(1 for s in sessions if s["status"] == "completed")
    ev_rows = list(
        session.execute(
            select(SafetyEvent.kind, SafetyEvent.acknowledged_at).where(SafetyEvent.patient_id == patient.id)
        )
    )
    by_kind: dict[str, int] = {}
    unack = 0
    for kind, acked in ev_rows:
        by_kind[kind] = by_kind.get(kind, 0) + 1
        unack += acked is None
    return {
        "patient": {
            "id": patient.id,
            "code": patient.code,
            "affected_side": patient.affected_side,
            "limits": {
                "theta_min_deg": patient.theta_min_deg,
                "theta_max_deg": patient.theta_max_deg,
                "speed_limit_deg_s": patient.speed_limit_deg_s,
                "p_max_bar": patient.p_max_bar,
            },
        },
        "generated_at": now.isoformat(),
        "sessions": sessions,
        "range": {
            "first_max_deg": measured[0]["range_max_deg"] if measured else None,
            "last_max_deg": measured[-1]["range_max_deg"] if measured else None,
            "best_max_deg": max((s["range_max_deg"] for s in measured), default=None),
            "gain_deg": _r(measured[-1]["range_max_deg"] - measured[0]["range_max_deg"])
            if measured
            else None,
            "span_trend_deg_per_session": _r(_slope(ranges), 4),
        },
        "error": {
            "rmse_trend_deg_per_session": _r(_slope([s["rmse_deg"] for s in measured]), 5),
            "steady_state_trend_deg_per_session": _r(
                _slope([s["steady_state_error_deg"] for s in measured]), 5
            ),
            "last_rmse_deg": measured[-1]["rmse_deg"] if measured else None,
        },
        "assistance": {
            "trend_per_session": _r(_slope([s["assistance_share"] for s in measured]), 5),
            "first": measured[0]["assistance_share"] if measured else None,
            "last": measured[-1]["assistance_share"] if measured else None,
        },
        "adherence": {
            "scheduled_to_date": int(scheduled_past),
            "completed": completed,
            "rate": _r(completed / scheduled_past if scheduled_past else None),
        },
        "safety_events": {"total": len(ev_rows), "unacknowledged": int(unack), "by_kind": by_kind},
        "assessments": assessment_trend(session, patient.id),
    }


def to_csv(report: dict[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for s in report["sessions"]:
        w.writerow(["" if s[c] is None else s[c] for c in COLUMNS])
    return buf.getvalue()


def _svg_series(
    values: list[float | None], width: int = 640, height: int = 160, color: str = "#1f5fa8"
) -> str:
    pts = [(i, v) for i, v in enumerate(values) if v is not None]
    if len(pts) < 2:
        return "<p>Not enough sessions for a chart.</p>"
    lo = min(v for _, v in pts)
    hi = max(v for _, v in pts)
    span = (hi - lo) or 1.0
    n = max(len(values) - 1, 1)
    coords = " ".join(
        f"{10 + i / n * (width - 20):.1f},{height - 10 - (v - lo) / span * (height - 20):.1f}" for i, v in pts
    )
    return (
        f'<svg width="{width}" height="{height}" viewBox="0 0 {width} {height}" role="img">'
        f'<polyline fill="none" stroke="{color}" stroke-width="2" points="{coords}"/>'
        f'<text x="10" y="12" font-size="10">{hi:.2f}</text>'
        f'<text x="10" y="{height - 1}" font-size="10">{lo:.2f}</text></svg>'
    )


OUTSIDE_DEG = 0.05  # a range end beyond the allowed limit by more than this (the 0.1 deg the report shows)


def _outside(s: dict[str, Any], lim: dict[str, float]) -> str:
    """How a session's measured range left the allowed range ("" when it stayed inside)."""
    out = []
    lo, hi = s["range_min_deg"], s["range_max_deg"]
    if lo is not None and lo < lim["theta_min_deg"] - OUTSIDE_DEG:
        out.append(f"went to {lo:.1f} deg, below the allowed minimum {lim['theta_min_deg']:g} deg")
    if hi is not None and hi > lim["theta_max_deg"] + OUTSIDE_DEG:
        out.append(f"went to {hi:.1f} deg, above the allowed maximum {lim['theta_max_deg']:g} deg")
    return "; ".join(out)


ASSESSMENT_CHARTS = (
    ("prom", "prom_range_deg", "Passive range of motion per assessment [deg]"),
    ("stretch", "stretch_slope_nms_per_rad", "Velocity-dependent resistance per assessment [N·m·s/rad]"),
)


def _assessments_html(trend: dict[str, list[dict[str, Any]]]) -> str:
    e = html.escape
    points = [(k, p) for k, pts in trend.items() for p in pts]
    if not points:
        return "<h2>Robot assessments</h2>\n<p>None.</p>"
    points.sort(key=lambda kp: kp[1]["version"])
    rows = "".join(
        f"<tr><td>{p['version']}</td><td>{e(p['at'][:16].replace('T', ' '))}</td><td>{e(k)}</td>"
        f'<td style="text-align:left">{e(p["summary"])}</td></tr>'
        for k, p in points
    )
    charts = "".join(
        f"<h3>{e(title)}</h3>\n{_svg_series([p['values'].get(q) for p in trend.get(kind, [])])}"
        for kind, q, title in ASSESSMENT_CHARTS
        if trend.get(kind)
    )
    return (
        "<h2>Robot assessments</h2>\n<table><thead><tr><th>version</th><th>at</th><th>kind</th>"
        f"<th>result</th></tr></thead><tbody>{rows}</tbody></table>\n{charts}"
    )


def to_html(report: dict[str, Any], patient_name: str) -> str:
    e = html.escape
    p = report["patient"]
    lim = p["limits"]
    measured = [s for s in report["sessions"] if s["status"] in MEASURED]
    outside = {s["run_id"]: _outside(s, lim) for s in measured}
    outside = {k: v for k, v in outside.items() if v}

    def cell(s: dict[str, Any], c: str) -> str:
        if c == "status" and s.get("telemetry_complete") is False:
            return e(f"{s[c]} (telemetry gap: {s['samples_lost']} samples lost)")
        x = s[c]
        if c == "started_at" and x:
            x = x[:16].replace("T", " ")
        return e("" if x is None else str(x))

    rows = "".join(
        (f'<tr class="outside" title="{e(outside[s["run_id"]])}">' if s["run_id"] in outside else "<tr>")
        + "".join(f"<td>{cell(s, c)}</td>" for c in COLUMNS)
        + "</tr>"
        for s in report["sessions"]
    )
    outside_list = (
        "<ul>"
        + "".join(
            f"<li>run {rid} ({e(cell(s, 'started_at'))}): {e(outside[rid])}</li>"
            for s in report["sessions"]
            if (rid := s["run_id"]) in outside
        )
        + "</ul>"
        if outside
        else "<p>None.</p>"
    )
    rng, err, asst, adh, ev = (
        report[k] for k in ("range", "error", "assistance", "adherence", "safety_events")
    )

    def v(x: Any) -> str:
        return e("–" if x is None else str(x))

    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Progress report {e(p["code"])}</title>
<link rel="icon" href="data:,">
<style>
body{{font-family:system-ui,sans-serif;margin:2em;color:#111}} h1{{font-size:1.4em}}
table{{border-collapse:collapse;font-size:.8em;width:100%}} td,th{{border:1px solid #bbb;padding:2px 4px;text-align:right;overflow-wrap:anywhere}}
th{{font-weight:600;vertical-align:bottom}} .kv{{width:auto}} .kv td:first-child{{text-align:left}} svg{{max-width:100%;height:auto}}
tr.outside td{{background:#fde1de}} thead{{display:table-header-group}} tr{{break-inside:avoid}}
@page{{margin:1cm}} @media print{{body{{margin:0}} table{{font-size:7.5pt}} .noprint{{display:none}}}}
</style></head><body>
<h1>Elbow rehabilitation: progress report</h1>
<p><b>{e(patient_name)}</b> ({e(p["code"])}), affected side {e(p["affected_side"])}.
Allowed range {lim["theta_min_deg"]:g} to {lim["theta_max_deg"]:g} deg, speed ≤ {lim["speed_limit_deg_s"]:g} deg/s,
pressure ≤ {lim["p_max_bar"]:g} bar. Generated {e(report["generated_at"])}.</p>
<h2>Summary</h2>
<table class="kv">
<tr><td>Sessions recorded</td><td>{len(report["sessions"])}</td></tr>
<tr><td>Upper range: first / last / best [deg]</td><td>{v(rng["first_max_deg"])} / {v(rng["last_max_deg"])} / {v(rng["best_max_deg"])}</td></tr>
<tr><td>Range gain [deg]</td><td>{v(rng["gain_deg"])}</td></tr>
<tr><td>RMSE trend [deg/session]</td><td>{v(err["rmse_trend_deg_per_session"])}</td></tr>
<tr><td>Steady-state error trend [deg/session]</td><td>{v(err["steady_state_trend_deg_per_session"])}</td></tr>
<tr><td>Assistance share first / last</td><td>{v(asst["first"])} / {v(asst["last"])}</td></tr>
<tr><td>Adherence (completed / scheduled to date)</td><td>{adh["completed"]} / {adh["scheduled_to_date"]} ({v(adh["rate"])})</td></tr>
<tr><td>Safety events (unacknowledged)</td><td>{ev["total"]} ({ev["unacknowledged"]})</td></tr>
<tr><td>Sessions outside the allowed range</td><td>{len(outside)}</td></tr>
</table>
<h2>Sessions outside the allowed range</h2>
{outside_list}
<h2>Upper bound of the range achieved per session [deg]</h2>
{_svg_series([s["range_max_deg"] for s in measured])}
<h2>Lower bound of the range achieved per session [deg]</h2>
{_svg_series([s["range_min_deg"] for s in measured], color="#7aa6d6")}
<h2>Tracking RMSE per session [deg]</h2>
{_svg_series([s["rmse_deg"] for s in measured], color="#a81f1f")}
<h2>Assistance share per session</h2>
{_svg_series([s["assistance_share"] for s in measured], color="#1fa85a")}
{_assessments_html(report.get("assessments") or {})}
<h2>Sessions</h2>
<table><thead><tr>{"".join(f"<th>{e(c.replace('_', ' '))}</th>" for c in COLUMNS)}</tr></thead>
<tbody>{rows}</tbody></table>
</body></html>
"""
