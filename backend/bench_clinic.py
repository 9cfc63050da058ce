"""Sessions on a station's networked device the way a clinic starts them: through the clinical API.

The engine-only server starts plans on the simulated arm only (``POST /api/engine/demo-run``); a plan
reaches a networked device only as a patient's accepted plan, booked on the station and started as a
run. ``rehab bench sessions --arm udp`` therefore drives a whole station (``rehab serve`` with the
clinical API, on a ``rehab device-emulator``) as a clinic would:

1. before the server starts, its first administrator is created with ``rehab admin create
   --password-stdin`` (:func:`create_admin`, a new random password, never printed);
2. the administrator logs in (``POST /api/auth/token``) and creates a clinician account
   (``POST /api/clinicians``); the clinician logs in, and every later request is theirs;
3. the station must be talking to its device: the engine holds the device's claim and its data is
   fresh (:meth:`Clinic.wait_for_device`), else the bench stops with one line naming the device;
4. the clinician creates a patient whose allowed limits are the benchmark's (``bench_loop.LIMITS``)
   and a plan of the benchmark's session (``bench_sessions.session_plan``), active at once;
5. each session is booked on the station (``POST /api/schedule``, from now or from the end of the
   previous booking, whichever is later: a completed session keeps its slot) and started
   (``POST /api/runs``); the dashboard's heartbeat (WDG-4) comes from the load's live-stream clients;
6. once the engine reports the session ended, the run's stored record (``GET /api/runs/{id}``: its
   status, samples, cause) and its alarms (``GET /api/events``) are read back.

Any refusal on the way is a :class:`backend.bench_device.BenchError` naming the step and the server's
answer (one line on the command line).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import os
import secrets
import subprocess
import sys
import time
from typing import Any

from backend.bench_device import BenchError

REHAB = "import sys; from backend.cli import main; sys.exit(main(sys.argv[1:]))"
STATION = "bench"
ADMIN = "bench-admin"
CLINICIAN = "bench-clinician"
PATIENT_CODE = "BENCH-001"
#: how long the device's data may take to become fresh after the server answers [s]
DEVICE_TIMEOUT_S = 15.0
#: how long the run's stored record may take to settle after the engine ended it [s]
RECORD_TIMEOUT_S = 30.0


def create_admin(env: dict[str, str], data_dir: str) -> str:
    """``rehab admin create ADMIN --password-stdin`` on the station's settings (``env``); the password."""
    password = secrets.token_urlsafe(24)
    try:
        done = subprocess.run(
            [sys.executable, "-c", REHAB, "admin", "create", ADMIN, "--password-stdin"],
            input=password + "\n",
            env=env,
            capture_output=True,
            text=True,
            timeout=180.0,
            cwd=os.getcwd(),
        )
    except subprocess.TimeoutExpired:
        raise BenchError(
            f"rehab admin create did not finish within 180 s (data directory {data_dir})"
        ) from None
    if done.returncode != 0:
        lines = (done.stderr or done.stdout).strip().splitlines()
        raise BenchError(f"rehab admin create failed: {lines[-1] if lines else f'exit {done.returncode}'}")
    return password


def _detail(r: Any) -> str:
    try:
        body = r.json()
    except ValueError:
        return r.text[:200]
    detail = body.get("detail", body) if isinstance(body, dict) else body
    return str(detail)[:300]


def _expect(r: Any, status: int, step: str) -> dict[str, Any]:
    if r.status_code != status:
        raise BenchError(f"{step}: the server answered {r.status_code}: {_detail(r)}")
    out = r.json()
    return out if isinstance(out, dict) else {"items": out}


class Clinic:
    """A clinician at the station, on ``client`` (an ``httpx.AsyncClient`` on the server's base URL).

    ``server``: the server's process (its early exit ends the waits with its log's last line),
    ``log_path``: that log."""

    def __init__(self, client: Any, server: Any = None, log_path: str | None = None) -> None:
        self.c = client
        self.server = server
        self.log_path = log_path
        self.headers: dict[str, str] = {}
        self.patient_id: int | None = None
        self.plan_id: int | None = None
        self.plan_s = 0.0
        self.next_free: dt.datetime | None = None

    def _check_server(self) -> None:
        if self.server is not None and self.server.poll() is not None:
            last = ""
            if self.log_path:
                try:
                    with open(self.log_path) as f:
                        lines = [ln.strip() for ln in f if ln.strip()]
                    last = lines[-1] if lines else ""
                except OSError:
                    pass
            raise BenchError(f"the server exited ({self.server.returncode}): {last or 'no output'}")

    async def wait_up(self, timeout_s: float = 180.0) -> None:
        """Until the server answers ``GET /api/health`` (before a login: the station's health is public)."""
        from backend.bench_loop import wait_up

        await wait_up(self.c, timeout_s, "/api/health", self._check_server)

    async def log_in(self, username: str, password: str) -> dict[str, str]:
        r = await self.c.post("/api/auth/token", json={"username": username, "password": password})
        tok = _expect(r, 200, f"log-in of {username}")
        return {"Authorization": f"Bearer {tok['access_token']}"}

    async def set_up(self, admin_password: str) -> None:
        """The administrator creates the clinician, who logs in (their login on every later request)."""
        admin = await self.log_in(ADMIN, admin_password)
        password = secrets.token_urlsafe(24)
        r = await self.c.post(
            "/api/clinicians",
            json={"username": CLINICIAN, "display_name": "Bench clinician", "password": password},
            headers=admin,
        )
        _expect(r, 201, "creating the clinician")
        self.headers = await self.log_in(CLINICIAN, password)
        self.c.headers.update(self.headers)

    async def wait_for_device(self, timeout_s: float | None = None) -> dict[str, Any]:
        """The engine holds the device and its data is fresh (younger than the link's allowance) within
        ``timeout_s`` (default :data:`DEVICE_TIMEOUT_S`); the device link as ``GET /api/engine`` shows it.
        Otherwise a BenchError naming the device and the link's state."""
        timeout_s = DEVICE_TIMEOUT_S if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        link: dict[str, Any] = {}
        while True:
            self._check_server()
            r = await self.c.get("/api/engine")
            snap = _expect(r, 200, "reading the engine")
            link = snap.get("device_link") or {}
            age, allowance = link.get("data_age_ms"), link.get("age_allowance_ms")
            if link.get("claim") == "held" and age is not None and allowance and age < allowance:
                return link
            if time.monotonic() > deadline:
                shown = f"{age:g} ms old" if isinstance(age, int | float) else "none yet"
                raise BenchError(
                    f"the station got no fresh data from the device {link.get('device') or '(no device link)'} "
                    f"within {timeout_s:g} s (claim {link.get('claim')}, data {shown}): is the device "
                    "answering?"
                )
            await asyncio.sleep(0.1)

    async def add_patient_and_plan(self, plan: dict[str, Any], limits: dict[str, float]) -> None:
        """A patient allowed ``limits`` and the session ``plan`` (its blocks) for them, active."""
        from control_core.trajectories import sequence_from_dict

        r = await self.c.post(
            "/api/patients",
            json={
                "code": PATIENT_CODE,
                "display_name": "Bench patient",
                "affected_side": "left",
                "notes": "",
                **limits,
            },
        )
        self.patient_id = int(_expect(r, 201, "creating the patient")["id"])
        r = await self.c.post(
            "/api/plans",
            json={"patient_id": self.patient_id, "name": "bench session", "blocks": plan["blocks"]},
        )
        created = _expect(r, 201, "creating the plan")
        self.plan_id = int(created["id"])
        self.plan_s = float(sequence_from_dict(plan).duration_s)

    async def start(self) -> tuple[str, float]:
        """Book the next session on the station and start its run: (the engine's run id, the plan [s])."""
        now = dt.datetime.now(dt.UTC)
        starts = now if self.next_free is None or self.next_free < now else self.next_free
        r = await self.c.post(
            "/api/schedule",
            json={
                "patient_id": self.patient_id,
                "plan_id": self.plan_id,
                "station": STATION,
                "starts_at": starts.isoformat(),
            },
        )
        booking = _expect(r, 201, "booking the session")
        self.next_free = dt.datetime.fromisoformat(str(booking["ends_at"]).replace("Z", "+00:00"))
        r = await self.c.post("/api/runs", json={"scheduled_session_id": booking["id"]})
        run = _expect(r, 201, "starting the session")
        return str(run["id"]), self.plan_s

    async def record(self, run_id: str, timeout_s: float = RECORD_TIMEOUT_S) -> dict[str, Any]:
        """The run's stored record once it is no longer ``running`` (the data thread wrote its end)."""
        deadline = time.monotonic() + timeout_s
        while True:
            run = _expect(await self.c.get(f"/api/runs/{run_id}"), 200, f"reading run {run_id}")
            if run.get("status") != "running":
                return run
            if time.monotonic() > deadline:
                raise BenchError(f"run {run_id} is still recorded as running {timeout_s:g} s after it ended")
            await asyncio.sleep(0.1)

    async def alarms(self, run_id: str) -> list[dict[str, Any]]:
        """The run's safety events and alarms (``GET /api/events``), oldest first."""
        r = await self.c.get("/api/events", params={"limit": 1000})
        events = _expect(r, 200, "reading the alarms")["items"]
        return [
            {k: e.get(k) for k in ("kind", "priority", "cause_code", "message", "at")}
            for e in reversed(events)
            if str(e.get("run_id")) == run_id
        ]


def link_figures(before: dict[str, Any], after: dict[str, Any], ages_ms: list[float]) -> dict[str, Any]:
    """The device link's figures over the sessions: frame counters' growth (``arm_*`` in the engine's
    ``counters``, ``before`` -> ``after``) and the data's age (WDG-3's measure of the link's latency) at
    the probe's polls in sessions."""
    import numpy as np

    def grew(name: str) -> int | None:
        a, b = before.get(f"arm_{name}"), after.get(f"arm_{name}")
        return int(b - a) if isinstance(a, int) and isinstance(b, int) else None

    received, missing = grew("rx_ok"), grew("rx_missing")
    malformed = [grew(k) for k in ("rx_short", "rx_magic", "rx_version", "rx_type", "rx_length", "rx_crc")]
    out: dict[str, Any] = {
        "link_frames_sent": grew("tx"),
        "link_frames_received": received,
        "link_frames_missing": missing,
        "link_frames_stale": grew("rx_stale"),
        "link_frames_malformed": sum(m for m in malformed if m is not None)
        if any(m is not None for m in malformed)
        else None,
        "link_loss_pct": round(100.0 * missing / (missing + received), 4)
        if received is not None and missing is not None and missing + received > 0
        else None,
        "link_age_polls": len(ages_ms),
    }
    for q in (50, 99):
        out[f"link_age_p{q}_ms"] = round(float(np.percentile(ages_ms, q)), 3) if ages_ms else None
    out["link_age_max_ms"] = round(max(ages_ms), 3) if ages_ms else None
    return out
