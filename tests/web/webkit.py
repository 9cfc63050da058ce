"""Helpers of the browser tests (imported as ``webkit``: the test directories are not packages).

* :func:`seed` writes the test data with the data functions (``sessions_db``), before the server starts:
  two clinicians (``alice`` and ``bob``), a patient of bob's that alice must not reach, and a patient of
  alice's with ``history`` past sessions (rows as the writer stores them) for the progress report.
* :class:`LiveServer` runs ``rehab serve`` (the real app: engine on the simulated arm, viser, clinical API,
  the dashboard at ``/``) in a subprocess on free loopback ports with a temporary data directory, and stops
  it completely (SIGINT, then SIGKILL after a bound; the ports are checked free afterwards).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

CHROMIUM = Path(os.environ.get("REHAB_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
PASSWORD = "correct horse battery staple"
STATION = "web-test"


def _morning_offset_hours(now_utc: dt.datetime) -> int:
    """A whole-hour UTC offset (-12 … +11) at which it is now about 08:00."""
    return (8 - now_utc.hour + 12) % 24 - 12


# The dashboard works in the browser's local day (today's sessions, the schedule's day view), and the
# tests book sessions minutes to hours ahead. In UTC, a run of the suite in the evening crossed midnight
# and the booked session was no longer "today". The browser therefore runs where it is morning now,
# with the whole day ahead; the tests compute local times with LOCAL_TZ.
BROWSER_UTC_OFFSET_H = _morning_offset_hours(dt.datetime.now(dt.UTC))
LOCAL_TZ = dt.timezone(dt.timedelta(hours=BROWSER_UTC_OFFSET_H))
# IANA's Etc/GMT zones count the other way round (Etc/GMT-10 is UTC+10)
BROWSER_TIMEZONE_ID = "UTC" if BROWSER_UTC_OFFSET_H == 0 else f"Etc/GMT{-BROWSER_UTC_OFFSET_H:+d}"


def local_now() -> dt.datetime:
    """Now, in the browser's time zone."""
    return dt.datetime.now(LOCAL_TZ)


REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = Path(os.environ.get("REHAB_ARTIFACTS", REPO / "artifacts"))

# a short plan that the simulated arm completes in about 7 s (hold, one convex move, hold)
SHORT_PLAN = [
    {"kind": "hold", "angle_deg": 2.5, "duration_s": 1.0},
    {"kind": "convex", "low_deg": 2.5, "high_deg": 12.0, "period_s": 4.0, "cycles": 1},
    {"kind": "hold", "angle_deg": 2.5, "duration_s": 1.0},
]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_free(port: int) -> bool:
    """No socket listens on ``port`` (connections left in TIME_WAIT do not count)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


@dataclass
class Seeded:
    ids: dict[str, int] = field(default_factory=dict)


def seed(database_url: str, *, history: int = 200) -> Seeded:
    """Clinicians, patients, a plan and ``history`` finished sessions (data functions + rows)."""
    from backend.auth import hash_password
    from sessions_db.clinicians import create_clinician
    from sessions_db.db import Database
    from sessions_db.models import Clinician, PlanVersion, SafetyEvent, ScheduledSession, SessionRun
    from sessions_db.patients import create_patient
    from sessions_db.plans import add_version, create_plan

    out = Seeded()
    db = Database(database_url)
    try:
        db.upgrade()
        with db.transaction() as s:
            pw = hash_password(PASSWORD)
            alice = create_clinician(s, username="alice", display_name="Dr Alice Ames", password_hash=pw)
            bob = create_clinician(s, username="bob", display_name="Dr Bob Berg", password_hash=pw)
            limits = {
                "theta_min_deg": 0.0,
                "theta_max_deg": 40.0,
                "speed_limit_deg_s": 90.0,
                "p_max_bar": 5.0,
            }
            hist = create_patient(
                s,
                alice,
                {
                    "code": "HIST-200",
                    "display_name": "History Patient",
                    "affected_side": "right",
                    "notes": "",
                    **limits,
                },
            )
            other = create_patient(
                s,
                bob,
                {
                    "code": "BOB-01",
                    "display_name": "Bob's Patient",
                    "affected_side": "left",
                    "notes": "",
                    **limits,
                },
            )
            plan = create_plan(
                s,
                alice,
                hist,
                name="convex range plan",
                blocks=[{"kind": "convex", "low_deg": 1.0, "high_deg": 14.0, "period_s": 9.0, "cycles": 3}],
                progression={
                    "after_sessions": 3,
                    "max_steady_state_error_deg": 1.0,
                    "max_assistance_share": 0.6,
                    "extend_deg": 2.0,
                },
                note="seed",
            )
            out.ids.update(alice=alice.id, bob=bob.id, hist=hist.id, other=other.id, hist_plan=plan.id)
            # a patient whose plan has a progression proposal waiting for the clinician
            prog = create_patient(
                s,
                alice,
                {
                    "code": "PROG-01",
                    "display_name": "Proposal Patient",
                    "affected_side": "left",
                    "notes": "",
                    **limits,
                },
            )
            pplan = create_plan(
                s,
                alice,
                prog,
                name="range extension plan",
                blocks=[{"kind": "convex", "low_deg": 1.0, "high_deg": 14.0, "period_s": 9.0, "cycles": 3}],
                progression=None,
                note="seed",
            )
            add_version(
                s,
                None,
                pplan,
                blocks=[{"kind": "convex", "low_deg": 1.0, "high_deg": 16.0, "period_s": 9.0, "cycles": 3}],
                progression=None,
                note="progression: 3 sessions under both thresholds",
                status="proposed",
            )
            out.ids.update(prog=prog.id, prog_plan=pplan.id)
        with db.transaction() as s:
            v = s.query(PlanVersion).filter_by(plan_id=out.ids["hist_plan"]).one()
            t0 = dt.datetime.now(dt.UTC).replace(hour=9, minute=0, second=0, microsecond=0) - dt.timedelta(
                days=history // 2 + 1
            )
            for i in range(history):
                at = t0 + dt.timedelta(days=i // 2, hours=2 * (i % 2))
                sch = ScheduledSession(
                    patient_id=out.ids["hist"],
                    plan_version_id=v.id,
                    station=STATION,
                    starts_at=at,
                    ends_at=at + dt.timedelta(minutes=10),
                    status="started",
                )
                s.add(sch)
                s.flush()
                bad = i % 25 == 0
                s.add(
                    SessionRun(
                        scheduled_session_id=sch.id,
                        patient_id=out.ids["hist"],
                        plan_version_id=v.id,
                        station=STATION,
                        status="stopped_by_safety" if bad else "completed",
                        started_at=at,
                        ended_at=at + dt.timedelta(minutes=9),
                        samples=540_000,
                        range_min_deg=0.8 + 0.002 * (i % 7),
                        range_max_deg=10 + 0.04 * i + 0.3 * ((i * 7) % 5) / 5,
                        rmse_deg=1.6 - 0.005 * i + 0.05 * ((i * 3) % 4),
                        steady_state_error_deg=0.9 - 0.003 * i,
                        assistance_share=0.72 - 0.0015 * i,
                        peak_pressure_bar=3.0,
                        timing_summary={
                            "periods": 540_000,
                            "rate_hz": 1000.0,
                            "lateness_p50_us": 2.0,
                            "lateness_p99_us": 350.0 if i % 40 == 7 else 20.0,
                            "lateness_max_us": 900.0,
                            "missed_periods": 2 if i % 40 == 7 else 0,
                        },
                    )
                )
                if bad:
                    s.add(
                        SafetyEvent(
                            patient_id=out.ids["hist"],
                            station=STATION,
                            at=at,
                            kind="stopped_by_safety",
                            priority="high",
                            cause_code="speed_above_limit",
                            message="LIM-3 speed_above_limit",
                            acknowledged_at=at + dt.timedelta(minutes=5),
                            acknowledged_by=out.ids["alice"],
                        )
                    )
        # a patient whose sessions went below the allowed minimum once (-1.1 deg against 0 deg)
        with db.transaction() as s:
            low = create_patient(
                s,
                s.get(Clinician, out.ids["alice"]),
                {
                    "code": "LOW-01",
                    "display_name": "Low Range Patient",
                    "affected_side": "left",
                    "notes": "",
                    "theta_min_deg": 0.0,
                    "theta_max_deg": 25.0,
                    "speed_limit_deg_s": 60.0,
                    "p_max_bar": 4.0,
                },
            )
            lplan = create_plan(
                s,
                s.get(Clinician, out.ids["alice"]),
                low,
                name="low range plan",
                blocks=[{"kind": "convex", "low_deg": 1.0, "high_deg": 12.0, "period_s": 9.0, "cycles": 3}],
                progression=None,
                note="seed",
            )
            s.flush()
            lv = s.query(PlanVersion).filter_by(plan_id=lplan.id).one()
            t0 = dt.datetime.now(dt.UTC).replace(hour=9, minute=0, second=0, microsecond=0)
            for i, lo in enumerate((0.4, -1.1, 0.2, 0.1)):
                at = t0 - dt.timedelta(days=4 - i)
                sch = ScheduledSession(
                    patient_id=low.id,
                    plan_version_id=lv.id,
                    station=STATION,
                    starts_at=at,
                    ends_at=at + dt.timedelta(minutes=10),
                    status="started",
                )
                s.add(sch)
                s.flush()
                s.add(
                    SessionRun(
                        scheduled_session_id=sch.id,
                        patient_id=low.id,
                        plan_version_id=lv.id,
                        station=STATION,
                        status="completed",
                        started_at=at,
                        ended_at=at + dt.timedelta(minutes=9),
                        samples=540_000,
                        range_min_deg=lo,
                        range_max_deg=11.0 + 0.2 * i,
                        rmse_deg=1.2,
                        steady_state_error_deg=0.6,
                        assistance_share=0.6,
                        peak_pressure_bar=2.5,
                        # the last run kept every period but had one outage of the loop (35 ms)
                        # as the engine records them: outages, the longest, their total, the budget
                        timing_summary={
                            "periods": 540_000,
                            "missed_periods": 0,
                            "lateness_p99_us": 20.0,
                            "outages": 1 if i == 3 else 0,
                            "longest_outage_ms": 35.0 if i == 3 else 0.0,
                            "outage_total_ms": 35.0 if i == 3 else 0.0,
                            "outage_budget_ms": 48.0,
                        },
                    )
                )
            out.ids.update(low=low.id, low_plan=lplan.id)
    finally:
        db.dispose()
    return out


class LiveServer:
    """``rehab serve`` in a subprocess: the whole app on loopback, stopped completely by :meth:`stop`."""

    def __init__(self, data_dir: Path, log_path: Path):
        self.data_dir = data_dir
        self.port = free_port()
        self.viser_port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.database_url = f"sqlite:///{(data_dir / 'rehab.sqlite3').resolve()}"
        self.log_path = log_path
        self.proc: subprocess.Popen[bytes] | None = None
        self.startup_s = 0.0
        self.clients: list[httpx.Client] = []
        self._operator: httpx.Client | None = None

    def start(self, timeout_s: float = 240.0) -> None:
        env = dict(os.environ)
        env.update(
            REHAB_DATA_DIR=str(self.data_dir),
            REHAB_HOST="127.0.0.1",
            REHAB_PORT=str(self.port),
            REHAB_VISER_PORT=str(self.viser_port),
            REHAB_STATION=STATION,
            # the tests book sessions up to ten hours ahead (one robot: slots must not overlap) and
            # start them at once
            REHAB_EARLY_START_MIN="720",
            PYTHONUNBUFFERED="1",
        )
        env.pop("REHAB_DATABASE_URL", None)
        log = self.log_path.open("wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from backend.cli import main; raise SystemExit(main(['serve']))"],
            cwd=REPO,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        t0 = time.monotonic()
        client: httpx.Client | None = None
        while time.monotonic() - t0 < timeout_s:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the server exited ({self.proc.returncode}): {self.log_tail()}")
            with contextlib.suppress(httpx.HTTPError):
                # the health probe needs no log-in; the loop's state is behind it
                if client is None and httpx.get(f"{self.url}/api/health", timeout=2.0).status_code == 200:
                    client = self.api()
                if client is not None:
                    r = client.get("/api/engine", timeout=2.0)
                    if r.status_code != 200:
                        self.stop()
                        raise RuntimeError(f"GET /api/engine answered {r.status_code}: {r.text}")
                    if r.json().get("loop", {}).get("running"):
                        self.startup_s = time.monotonic() - t0
                        return
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"the server did not start in {timeout_s:.0f} s: {self.log_tail()}")

    def engine(self) -> dict[str, Any]:
        """``GET /api/engine`` as alice (the engine's state needs a log-in)."""
        r = self.operator().get("/api/engine", timeout=5.0)
        r.raise_for_status()
        return r.json()  # type: ignore[no-any-return]

    def operator(self) -> httpx.Client:
        """One logged-in client kept for the engine's commands (stop, re-arm) the tests send."""
        if self._operator is None:
            self._operator = self.api()
        return self._operator

    def log_tail(self, n: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def stop(self) -> None:
        for c in self.clients:
            c.close()
        self.clients.clear()
        self._operator = None
        proc = self.proc
        if proc is None:
            return
        self.proc = None
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # uvicorn's graceful shutdown: lifespan stops engine, viser, db
            try:
                proc.wait(30.0)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10.0)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not (port_free(self.port) and port_free(self.viser_port)):
            time.sleep(0.1)

    def api(self, user: str = "alice") -> httpx.Client:
        """An API client logged in with a bearer token (no CSRF needed)."""
        c = httpx.Client(base_url=self.url, timeout=10.0)
        self.clients.append(c)
        r = c.post("/api/auth/token", json={"username": user, "password": PASSWORD})
        r.raise_for_status()
        c.headers["Authorization"] = f"Bearer {r.json()['access_token']}"
        return c


def console_guard(page: Any, sink: list[str]) -> None:
    """Record console errors and uncaught exceptions of ``page`` (and its frames) into ``sink``."""

    def on_console(msg: Any) -> None:
        if msg.type == "error":
            loc = msg.location or {}
            sink.append(f"console.error: {msg.text} @ {loc.get('url', '')}:{loc.get('lineNumber', '')}")

    page.on("console", on_console)
    page.on("pageerror", lambda exc: sink.append(f"pageerror: {exc}"))


def wait_js(page: Any, expression: str, timeout_s: float = 15.0) -> Any:
    """Poll ``expression`` (a JS function source) until it returns a truthy value. Playwright's
    ``wait_for_function`` evaluates its predicate with eval, which the dashboard's CSP refuses, while
    ``page.evaluate`` runs through the DevTools protocol."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = page.evaluate(expression)
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{expression} stayed falsy for {timeout_s} s")
        page.wait_for_timeout(50)
