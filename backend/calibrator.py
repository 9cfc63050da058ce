"""The calibrator: one worker thread that turns ended runs into calibrations and assessments, and checks
later sessions.

Neither the control loop nor the telemetry writer waits on it. The writer tells it when a run's outcome is
stored (``notify``); the calibrator then, on its own thread:

- a calibration run: estimates the arm from the run's stored telemetry
  (``control_core.calibration.estimate``) and stores the patient's next calibration version, usable or not
  (``Calibration.unusable_reason``); a run that did not complete, or whose telemetry has a gap, stores no
  calibration and its run says why;
- an assessment run: analyses the run's stored telemetry
  (``control_core.station_assessments.analyse``) with the plan the run noted at its start, and stores the
  patient's next assessment version, usable or not; a run that did not complete, or whose telemetry has
  a gap, stores no assessment and its run says why;
- a therapy session run with a calibration's controller: compares the session with that calibration
  (``check_session``) and, when the arm no longer behaves as calibrated, records the warning the dashboard
  shows.

At start-up it picks up what a restart left undone (runs that ended but were not estimated, analysed or
checked).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any

from sessions_db import assessments as asm
from sessions_db import calibrations as cals
from sessions_db import runs
from sessions_db.db import Database
from sessions_db.models import Calibration as CalibrationRow
from sessions_db.models import SessionRun

log = logging.getLogger("rehab.calibrator")

WHY_NOT = {
    "stopped": "the calibration was stopped before it ended",
    "stopped_by_safety": "a safety stop ended the calibration",
    "aborted": "the calibration was aborted before the arm moved",
    "interrupted": "the server stopped during the calibration",
}
WHY_NO_ASSESSMENT = {
    "stopped": "the assessment was stopped before it ended",
    "stopped_by_safety": "a safety stop ended the assessment",
    "aborted": "the assessment was aborted before the arm moved",
    "interrupted": "the server stopped during the assessment",
}


def _why_not(status: str, fault: dict[str, Any], table: dict[str, str], what: str) -> str:
    cause = fault.get("cause")
    reason = table.get(status, f"the {what} ended {status}")
    if cause and status in ("stopped_by_safety", "aborted"):
        reason += f" ({fault.get('safety_id') or ''} {cause})".replace("( ", "(")
    return reason + f": no {what} was stored"


def mismatch_message(row: CalibrationRow, check: dict[str, Any]) -> str:
    """The therapist's warning for a session that no longer matched the calibration ``row``."""
    worst = max(
        range(len(check["angles_deg"])),
        key=lambda i: abs(check["session_nm"][i] - check["calibration_nm"][i]),
    )
    return (
        f"the arm no longer matches this patient's calibration from {row.created_at:%Y-%m-%d} "
        f"(version {row.version}): holding the arm took {check['session_nm'][worst]:.2f} N·m at "
        f"{check['angles_deg'][worst]:.0f}° where the calibration found "
        f"{check['calibration_nm'][worst]:.2f} N·m. Calibrate again before the next session"
    )


class Calibrator:
    def __init__(self, db: Database, station: str, clock: Any) -> None:
        self.db, self.station, self.clock = db, station, clock
        self._q: queue.Queue[int | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._idle = threading.Condition()
        self._busy = False
        self.errors = 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="calibrator", daemon=True)
        self._thread.start()
        with self.db.read_session() as s:
            left = sorted(
                cals.runs_to_estimate(s, self.station)
                + asm.runs_to_analyse(s, self.station)
                + cals.runs_to_check(s, self.station)
            )
        for run_id in left:
            self._q.put(run_id)

    def stop(self, timeout_s: float = 10.0) -> None:
        self._q.put(None)
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def notify(self, outcome: Any) -> None:
        """The writer's ``on_outcome_applied``: the run's outcome and telemetry are stored."""
        try:
            self._q.put(int(outcome.run_id))
        except (TypeError, ValueError, AttributeError):
            return

    def flush(self, timeout_s: float = 30.0) -> bool:
        """Wait until every run handed over is processed (tests, shutdown)."""
        deadline = time.monotonic() + timeout_s
        with self._idle:
            while self._busy or not self._q.empty():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._idle.wait(min(left, 0.05))
        return True

    def _run(self) -> None:
        while True:
            run_id = self._q.get()
            if run_id is None:
                return
            with self._idle:
                self._busy = True
            try:
                self.process(run_id)
            except Exception:  # noqa: BLE001 - one bad record must not stop the calibrator
                self.errors += 1
                log.exception("could not process run %s", run_id)
            finally:
                with self._idle:
                    self._busy = False
                    self._idle.notify_all()

    # -- work ---------------------------------------------------------------------------------------------

    def process(self, run_id: int) -> None:
        with self.db.read_session() as s:
            run = s.get(SessionRun, run_id)
            if run is None or run.status == "running":
                return
            kind, note, status = run.kind, run.calibration_note, run.status
        if kind == "calibration" and note is None:
            self._estimate(run_id)
        elif kind == "assessment" and not (isinstance(note, dict) and "stored" in note):
            self._assess(run_id)
        elif (
            kind == "therapy"
            and status == "completed"  # a stopped session may have moved too little to tell
            and isinstance(note, dict)
            and "calibration_id" in note
            and note.get("check") is None
        ):
            self._check(run_id)

    def _estimate(self, run_id: int) -> None:
        from control_core.calibration import data_from_channels, estimate
        from control_core.controllers.joint import ControllerParams

        with self.db.read_session() as s:
            run = s.get(SessionRun, run_id)
            assert run is not None
            status, complete, fault = run.status, run.telemetry_complete, run.fault_record or {}
            tel = runs.load_telemetry(s, run_id) if status == "completed" and complete is not False else None
        estimates: dict[str, Any] | None = None
        reason = ""
        usable = False
        if status != "completed":
            reason = _why_not(status, fault, WHY_NOT, "calibration")
        elif complete is False:
            reason = "part of the calibration's telemetry was not stored: no calibration was stored"
        else:
            try:
                cal = estimate(data_from_channels(tel or {}), ControllerParams().elbow)
            except ValueError as exc:
                reason = f"the calibration's record could not be estimated ({exc}): no calibration was stored"
            else:
                estimates = cal.to_dict()
                why = cal.unusable_reason()
                usable, reason = why is None, why or ""
        with self.db.transaction() as s:
            run = s.get(SessionRun, run_id)
            assert run is not None
            if run.calibration_note is not None:  # another station's calibrator was first
                return
            if estimates is None:
                cals.no_calibration(s, run, reason, now=self.clock())
            else:
                cals.store_calibration(s, run, estimates, usable=usable, reason=reason, now=self.clock())

    def _assess(self, run_id: int) -> None:
        from control_core.controllers.joint import ControllerParams
        from control_core.station_assessments import analyse, plan_from_note

        with self.db.read_session() as s:
            run = s.get(SessionRun, run_id)
            assert run is not None
            status, complete, fault = run.status, run.telemetry_complete, run.fault_record or {}
            note = dict(run.calibration_note or {})
            cal = cals.latest(s, run.patient_id, usable_only=True)
            latency = float((cal.estimates or {}).get("sensor_latency_s") or 0.0) if cal is not None else 0.0
            tel = runs.load_telemetry(s, run_id) if status == "completed" and complete is not False else None
        result = None
        if status != "completed":
            reason = _why_not(status, fault, WHY_NO_ASSESSMENT, "assessment")
        elif complete is False:
            reason = "part of the assessment's telemetry was not stored: no assessment was stored"
        else:
            try:
                plan = plan_from_note(note)
                model = plan.settings.torque_model(ControllerParams().elbow, latency)
                result = analyse(plan, tel or {}, model)
            except ValueError as exc:
                reason = f"the assessment's record could not be analysed ({exc}): no assessment was stored"
        with self.db.transaction() as s:
            run = s.get(SessionRun, run_id)
            assert run is not None
            if "stored" in (run.calibration_note or {}):  # another station's calibrator was first
                return
            if result is None:
                asm.no_assessment(s, run, reason, now=self.clock())
            else:
                asm.store_assessment(
                    s,
                    run,
                    list(result.findings),
                    usable=result.usable,
                    reason=result.reason,
                    notes=list(result.notes),
                    now=self.clock(),
                )

    def _check(self, run_id: int) -> None:
        from control_core.calibration import Calibration, check_session
        from control_core.controllers.joint import ControllerParams

        with self.db.read_session() as s:
            run = s.get(SessionRun, run_id)
            assert run is not None
            note = dict(run.calibration_note or {})
            row = s.get(CalibrationRow, note.get("calibration_id"))
            if row is None:
                return
            s.expunge(row)
            tel = runs.load_telemetry(s, run_id)
        try:
            cal = Calibration.from_dict(dict(row.estimates))
        except (TypeError, ValueError) as exc:
            check: dict[str, Any] = {
                "checked": False,
                "mismatch": False,
                "reason": f"unreadable calibration ({exc})",
            }
        else:
            check = check_session(cal, tel, ControllerParams().elbow).to_dict()
        warning = mismatch_message(row, check) if check.get("mismatch") else None
        with self.db.transaction() as s:
            run = s.get(SessionRun, run_id)
            assert run is not None
            if (run.calibration_note or {}).get("check") is not None:
                return
            cals.record_check(s, run, check, warning, now=self.clock())
