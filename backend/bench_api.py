"""``rehab bench api``: REST read latency under load while a session runs, report time, telemetry cost.

Starts a real server process (``backend.app.create_app`` with the live engine on the simulated arm, its own
temporary data directory), seeds a patient with 200 finished sessions and starts a live session for
another patient, then, while that session runs at full rate:

read_p99_ms        p99 latency of authenticated reads (patient, run status, schedule of the day, plans)
                   sent open-loop at a fixed 500 requests/s for LOAD_S seconds over keep-alive connections
rps                the rate of successful reads actually achieved (a read over TIMEOUT_S is an error)
capacity_rps       closed loop (8 clients back to back): the read rate the server sustains
report_ms          median time of the 200-session progress report (JSON) seen by the client
telemetry_cpu_pct  CPU time of the telemetry writer thread (encode + commit) per wall second, % of one core
db_mb_per_30min    database file growth per second of session telemetry (checkpointed WAL) x 1800, MB

Targets (docs/data.md): p99 <= 20 ms at 500 req/s, report <= 200 ms, telemetry <= 5 %, <= 40 MB per 30 min.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from backend.bench_http import ERRORS, Conn, get_requests, measuring_switch_interval

RATE = 500.0
LOAD_S = 10.0
TIMEOUT_S = 2.0  # a read slower than this counts as an error (keeps an overloaded run bounded)
CAPACITY_S = 3.0
CAPACITY_WORKERS = 8
IN_FLIGHT = 32
REPORT_SESSIONS = 200
PASSWORD = "bench password 123"
SERVER = (
    "import sys\n"
    "from backend.settings import Settings\n"
    "from backend.app import create_app, run_server\n"
    "s = Settings(data_dir=sys.argv[1], port=int(sys.argv[2]), viser_port=0, station='bench')\n"
    "run_server(create_app(s), '127.0.0.1', s.port, log_level='warning', access_log=False)\n"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _seed(data_dir: Path) -> dict[str, int]:
    from sqlalchemy import select

    from backend.auth import hash_password
    from sessions_db.clinicians import create_clinician
    from sessions_db.db import Database
    from sessions_db.models import PlanVersion, ScheduledSession, SessionRun
    from sessions_db.patients import create_patient
    from sessions_db.plans import create_plan
    from sessions_db.schedule import create_scheduled

    db = Database(f"sqlite:///{(data_dir / 'rehab.sqlite3').resolve()}")
    db.upgrade()
    now = dt.datetime.now(dt.UTC)
    limits = {
        "affected_side": "left",
        "theta_min_deg": -5.0,
        "theta_max_deg": 40.0,
        "speed_limit_deg_s": 120.0,
        "p_max_bar": 5.0,
    }
    with db.transaction() as s:
        c = create_clinician(s, username="bench", display_name="Bench", password_hash=hash_password(PASSWORD))
        hist = create_patient(s, c, {"code": "HIST", "display_name": "History", **limits})
        live = create_patient(s, c, {"code": "LIVE", "display_name": "Live", **limits})
        blocks = [
            {"kind": "hold", "angle_deg": 0.2, "duration_s": 1.0},
            {"kind": "convex", "low_deg": 0.2, "high_deg": 16.0, "period_s": 9.0, "cycles": 40},
        ]
        hplan = create_plan(s, c, hist, name="history", blocks=blocks, progression=None)
        lplan = create_plan(s, c, live, name="live", blocks=blocks, progression=None)
        s.flush()
        v = s.scalars(select(PlanVersion).where(PlanVersion.plan_id == hplan.id)).one()
        t0 = now - dt.timedelta(days=REPORT_SESSIONS)
        for i in range(REPORT_SESSIONS):
            at = t0 + dt.timedelta(days=i)
            sch = ScheduledSession(
                patient_id=hist.id,
                plan_version_id=v.id,
                station="bench",
                starts_at=at,
                ends_at=at + dt.timedelta(minutes=30),
                status="started",
            )
            s.add(sch)
            s.flush()
            s.add(
                SessionRun(
                    scheduled_session_id=sch.id,
                    patient_id=hist.id,
                    plan_version_id=v.id,
                    station="bench",
                    status="completed",
                    started_at=at,
                    ended_at=at + dt.timedelta(minutes=30),
                    samples=1_800_000,
                    range_min_deg=0.2,
                    range_max_deg=10 + 0.05 * i,
                    rmse_deg=1 - 0.002 * i,
                    steady_state_error_deg=0.5,
                    assistance_share=0.5,
                    peak_pressure_bar=3.0,
                )
            )
        sched = create_scheduled(
            s, c, live, lplan.versions[0], station="bench", starts_at=now, duration_s=3600, now=now
        )
        ids = {"hist": hist.id, "live": live.id, "plan": lplan.id, "scheduled": sched.id}
    db.dispose()
    return ids


def _run_samples(db_file: Path, run_id: int) -> int:
    import sqlite3

    con = sqlite3.connect(db_file)
    try:
        row = con.execute(
            "SELECT SUM(n_samples) FROM telemetry_chunks WHERE run_id = ?", (run_id,)
        ).fetchone()
        return int(row[0] or 0)
    finally:
        con.close()


def _db_bytes(db_file: Path) -> int:
    import sqlite3

    con = sqlite3.connect(db_file)
    try:
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        return int(
            con.execute("PRAGMA page_count").fetchone()[0] * con.execute("PRAGMA page_size").fetchone()[0]
        )
    finally:
        con.close()


async def _load(
    host: str, port: int, headers: dict[str, str], urls: list[str], rate: float, seconds: float
) -> tuple[list[float], int, float]:
    """Open loop at ``rate``: request i is due at start + i / rate; its latency counts from that due time
    (so queueing in the client or the server is measured, no coordinated omission). At most IN_FLIGHT
    requests are outstanding, one per keep-alive connection; a request that waits for a connection is
    still timed from its due time."""
    reqs = get_requests(f"{host}:{port}", headers, urls)
    pool: asyncio.Queue[Conn] = asyncio.Queue()
    for _ in range(IN_FLIGHT):
        pool.put_nowait(await Conn.open(host, port))
    lat: list[float] = []
    errors = 0

    async def one(req: bytes, due: float) -> None:
        nonlocal errors
        conn = await pool.get()
        try:
            if await asyncio.wait_for(conn.get(req), TIMEOUT_S) != 200:
                errors += 1
            pool.put_nowait(conn)
        except ERRORS:
            errors += 1
            conn.close()
            pool.put_nowait(await Conn.open(host, port))
        lat.append((time.perf_counter() - due) * 1000.0)

    for r in reqs:  # warm the server's caches
        await one(r, time.perf_counter())
    lat.clear()
    errors = 0
    n = int(rate * seconds)
    tasks = []
    start = time.perf_counter()
    for i in range(n):
        due = start + i / rate
        delay = due - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(reqs[i % len(reqs)], due)))
    await asyncio.gather(*tasks)
    elapsed = time.perf_counter() - start
    while not pool.empty():
        pool.get_nowait().close()
    return lat, errors, elapsed


async def _capacity(host: str, port: int, headers: dict[str, str], urls: list[str]) -> float:
    """Closed loop: CAPACITY_WORKERS clients back to back for CAPACITY_S; the request rate the server sustains."""
    reqs = get_requests(f"{host}:{port}", headers, urls)
    done = 0
    stop = time.perf_counter() + CAPACITY_S

    async def worker(k: int) -> None:
        nonlocal done
        conn = await Conn.open(host, port)
        i = k
        try:
            while time.perf_counter() < stop:
                if await asyncio.wait_for(conn.get(reqs[i % len(reqs)]), TIMEOUT_S) == 200:
                    done += 1
                i += 1
        finally:
            conn.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(worker(k) for k in range(CAPACITY_WORKERS)))
    return done / (time.perf_counter() - t0)


class _Heartbeat(threading.Thread):
    """POST /api/engine/heartbeat every 0.25 s, as the dashboard does, on its own keep-alive connection
    (stdlib http.client: cheap, so it does not slow the load generator's event loop in this process)."""

    def __init__(self, base: str, headers: dict[str, str]) -> None:
        super().__init__(name="bench-heartbeat", daemon=True)
        self.base, self.headers = base, headers
        self.max_ms = 0.0
        self._stop_event = threading.Event()

    def run(self) -> None:
        import http.client
        from urllib.parse import urlsplit

        u = urlsplit(self.base)
        conn = http.client.HTTPConnection(u.hostname or "127.0.0.1", u.port or 80, timeout=5.0)
        try:
            while not self._stop_event.is_set():
                t0 = time.perf_counter()
                try:
                    conn.request("POST", "/api/engine/heartbeat", headers=self.headers)
                    conn.getresponse().read()
                except (OSError, http.client.HTTPException):  # a lost beat shows as a WDG-4 stop
                    conn.close()
                self.max_ms = max(self.max_ms, (time.perf_counter() - t0) * 1000.0)
                self._stop_event.wait(0.25)
        finally:
            conn.close()

    def stop(self) -> None:
        self._stop_event.set()
        self.join(10.0)


def _settled_telemetry(c: Any, run_id: int, timeout_s: float = 15.0) -> dict[str, Any]:
    """The writer's counters once the run has ended and no chunk arrived for 0.5 s."""
    deadline = time.monotonic() + timeout_s
    last: dict[str, Any] | None = None
    while time.monotonic() < deadline:
        status = c.get(f"/api/runs/{run_id}").json()["status"]
        tel = c.get("/api/health").json()["telemetry"]
        if status != "running" and last is not None and tel["chunks"] == last["chunks"]:
            return dict(tel)
        last = tel
        time.sleep(0.5)
    raise RuntimeError(f"the bench run {run_id} did not end within {timeout_s} s of its stop")


def measure(rate: float = RATE) -> dict[str, Any]:
    import httpx

    from backend.warmup import compile_kernels

    # compiled here first, so the server loads its kernels from the cache: a changed build's compile
    # (tens of seconds) neither outlasts the start-up wait nor lands in a figure
    compile_kernels()
    with tempfile.TemporaryDirectory(prefix="rehab-bench-api-") as tmp:
        data_dir = Path(tmp)
        ids = _seed(data_dir)
        port = _free_port()
        base = f"http://127.0.0.1:{port}"
        env = {k: v for k, v in os.environ.items() if k != "REHAB_DATABASE_URL"}
        proc = subprocess.Popen(
            [sys.executable, "-c", SERVER, str(data_dir), str(port)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            with httpx.Client(base_url=base, timeout=10.0) as c:
                deadline = time.monotonic() + 120
                while True:
                    try:
                        if c.get("/api/health").status_code == 200:
                            break
                    except httpx.HTTPError:
                        pass
                    if time.monotonic() > deadline or proc.poll() is not None:
                        raise RuntimeError("the bench server did not start")
                    time.sleep(0.1)
                tok = c.post("/api/auth/token", json={"username": "bench", "password": PASSWORD}).json()
                headers = {"Authorization": f"Bearer {tok['access_token']}"}
                c.headers.update(headers)
                c.post("/api/engine/heartbeat")
                bytes0 = _db_bytes(data_dir / "rehab.sqlite3")  # before the run: all its rows count
                r = c.post("/api/runs", json={"scheduled_session_id": ids["scheduled"]})
                if r.status_code != 201:
                    raise RuntimeError(f"could not start the bench session: {r.text}")
                run_id = r.json()["id"]
                beat = _Heartbeat(base, headers)  # the dashboard's, through every phase (WDG-4)
                beat.start()
                h0 = c.get("/api/health").json()["telemetry"]
                wall0 = time.perf_counter()
                day = dt.datetime.now(dt.UTC).date().isoformat()
                urls = [
                    f"/api/patients/{ids['live']}",
                    f"/api/runs/{run_id}",
                    f"/api/schedule?day={day}",
                    f"/api/plans/{ids['plan']}",
                    "/api/health",
                ]

                with measuring_switch_interval():  # the heartbeat thread must not delay reading replies
                    lat, errors, elapsed = asyncio.run(_load("127.0.0.1", port, headers, urls, rate, LOAD_S))
                status_after_load = c.get(f"/api/runs/{run_id}").json()["status"]
                capacity = asyncio.run(_capacity("127.0.0.1", port, headers, urls))
                report = []
                for _ in range(10):
                    t0 = time.perf_counter()
                    rr = c.get(f"/api/patients/{ids['hist']}/progress")
                    report.append((time.perf_counter() - t0) * 1000.0)
                    assert rr.status_code == 200 and len(rr.json()["sessions"]) == REPORT_SESSIONS
                run = c.get(f"/api/runs/{run_id}").json()
                beat.stop()
                c.post(f"/api/runs/{run_id}/stop", json={})
                # the stop flushes the run's last chunk(s): count samples and bytes after it, together
                h1 = _settled_telemetry(c, run_id)
                wall1 = time.perf_counter()
                bytes1 = _db_bytes(data_dir / "rehab.sqlite3")
                run_samples = _run_samples(data_dir / "rehab.sqlite3", run_id)
        finally:
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
    lat.sort()
    # growth of the file over the whole run (every row it wrote) per second of the run's stored samples
    seconds_of_telemetry = max(1, run_samples) / 1000.0
    written_s = max(1, h1["samples"] - h0["samples"]) / 1000.0
    return {
        "read_p99_ms": round(lat[int(0.99 * (len(lat) - 1))], 2),
        "read_p50_ms": round(statistics.median(lat), 2),
        "rps": round((len(lat) - errors) / elapsed, 1),
        "offered_rps": rate,
        "capacity_rps": round(capacity, 1),
        "read_errors": errors,
        "report_ms": round(statistics.median(report), 2),
        "telemetry_cpu_pct": round(100.0 * (h1["cpu_s"] - h0["cpu_s"]) / (wall1 - wall0), 3),
        "db_mb_per_30min": round((bytes1 - bytes0) / seconds_of_telemetry * 1800 / 1e6, 2),
        # the encoded chunks alone (the file also grows by row and page overhead)
        "telemetry_blob_mb_per_30min": round((h1["bytes"] - h0["bytes"]) / written_s * 1800 / 1e6, 2),
        "telemetry_chunks": h1["chunks"] - h0["chunks"],
        "telemetry_seconds": round(seconds_of_telemetry, 1),
        "run_status_after_load": status_after_load,
        "run_status_at_end": run["status"],
        "heartbeat_max_ms": round(beat.max_ms, 1),
        "run_stop_cause": (run.get("fault_record") or {}).get("cause"),
        "loadavg_1min": round(os.getloadavg()[0], 2),  # other processes on the machine skew every figure
        "telemetry_dropped": h1["dropped"],
        "targets": {
            "read_p99_ms": 20.0,
            "rps": rate,
            "report_ms": 200.0,
            "telemetry_cpu_pct": 5.0,
            "db_mb_per_30min": 40.0,
        },
    }


def run(json_path: str | None = None, rate: float = RATE) -> dict[str, Any]:
    figures = measure(rate)
    for k, v in figures.items():
        if k != "targets":
            print(f"{k:24s} {v}")
    if json_path:
        Path(json_path).write_text(json.dumps(figures, indent=2))
    return figures
