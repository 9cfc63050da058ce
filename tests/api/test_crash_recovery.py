"""Crash safety (Data, FLT-1): ``kill -9`` of a real server process during a run.

Loses at most about the last second of telemetry and nothing acknowledged; at restart the run is
``interrupted`` with metrics computed from what was saved, and the engine comes up idle and vented.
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
from pathlib import Path

import httpx
import pytest
from argon2 import PasswordHasher
from sqlalchemy import select

from sessions_db.clinicians import create_clinician
from sessions_db.db import Database
from sessions_db.models import Patient, SafetyEvent, SessionRun
from sessions_db.patients import create_patient
from sessions_db.plans import create_plan
from sessions_db.schedule import create_scheduled

# real time on a shared 2-core machine: a test that lost the CPU is retried (reported as R), never skipped
pytestmark = pytest.mark.flaky(reruns=2)

PASSWORD = "crash test password"
SERVER = (
    "import sys, uvicorn\n"
    "from backend.settings import Settings\n"
    "from backend.app import create_app\n"
    "s = Settings(data_dir=sys.argv[1], port=int(sys.argv[2]), viser_port=0, station='st-1')\n"
    "uvicorn.run(create_app(s), host='127.0.0.1', port=s.port, log_level='warning')\n"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(predicate, timeout_s: float, what: str):  # noqa: ANN001, ANN202
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            value = predicate()
        except httpx.HTTPError:
            value = None
        if value:
            return value
        time.sleep(0.05)  # polling a real process for a condition (not a timed wait)
    raise AssertionError(f"timed out waiting for {what}")


class Server:
    def __init__(self, data_dir: Path) -> None:
        self.data_dir, self.port = data_dir, _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env.pop("REHAB_DATABASE_URL", None)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", SERVER, str(self.data_dir), str(self.port)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        _wait_for(
            lambda: httpx.get(f"{self.url}/api/health", timeout=1.0).status_code == 200,
            120.0,
            "the server to start",
        )

    def kill9(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def _seed(data_dir: Path) -> int:
    db = Database(f"sqlite:///{(data_dir / 'rehab.sqlite3').resolve()}")
    db.upgrade()
    now = dt.datetime.now(dt.UTC)
    with db.transaction() as s:
        c = create_clinician(
            s,
            username="alice",
            display_name="A",
            password_hash=PasswordHasher(time_cost=1, memory_cost=1024, parallelism=1).hash(PASSWORD),
        )
        p = create_patient(
            s,
            c,
            {
                "code": "K9",
                "display_name": "x",
                "affected_side": "left",
                "theta_min_deg": -5.0,
                "theta_max_deg": 40.0,
                "speed_limit_deg_s": 120.0,
                "p_max_bar": 5.0,
            },
        )
        plan = create_plan(
            s,
            c,
            p,
            name="long",
            progression=None,
            blocks=[
                {"kind": "hold", "angle_deg": 0.2, "duration_s": 1.0},
                {"kind": "convex", "low_deg": 0.2, "high_deg": 16.0, "period_s": 9.0, "cycles": 10},
            ],
        )
        sched = create_scheduled(
            s, c, p, plan.versions[0], station="st-1", starts_at=now, duration_s=600, now=now
        )
        sid = sched.id
    db.dispose()
    return sid


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX signals")
def test_Data_FLT_1_kill_9_during_a_run_marks_it_interrupted(tmp_path) -> None:
    sid = _seed(tmp_path)
    server = Server(tmp_path)
    server.start()
    stack = contextlib.ExitStack()
    try:
        c = stack.enter_context(httpx.Client(base_url=server.url, timeout=10.0))
        tok = c.post("/api/auth/token", json={"username": "alice", "password": PASSWORD}).json()[
            "access_token"
        ]
        c.headers["Authorization"] = f"Bearer {tok}"
        c.post("/api/engine/heartbeat")
        r = c.post("/api/runs", json={"scheduled_session_id": sid})
        assert r.status_code == 201, r.text
        run_id = r.json()["id"]

        def acknowledged_samples() -> int | None:
            c.post("/api/engine/heartbeat")  # the supervising client is alive (WDG-4)
            run = c.get(f"/api/runs/{run_id}").json()
            assert run["status"] == "running", (run["status"], run["fault_record"])
            return run["samples"] if run["samples"] >= 2000 else None

        try:
            acked = _wait_for(acknowledged_samples, 120.0, "2 s of stored telemetry")
        except AssertionError:
            raise AssertionError(
                f"no telemetry stored: run {c.get(f'/api/runs/{run_id}').json()}, "
                f"engine {c.get('/api/engine').json()}"
            ) from None
        live = c.get(f"/api/runs/{run_id}").json()["live"]
        live_t = live["plan_t_s"] or 0.0  # seconds into the plan (the stored rows also hold the approach)
        server.kill9()
    finally:
        stack.close()
        server.stop()

    db = Database(f"sqlite:///{(tmp_path / 'rehab.sqlite3').resolve()}")
    with db.read_session() as s:
        run = s.get(SessionRun, run_id)
        assert run.status == "running" and run.samples >= acked  # nothing acknowledged was lost
        stored_s = run.samples / 1000.0
    db.dispose()
    assert stored_s >= live_t - 2.0, (stored_s, live_t)  # at most ~1 s chunk (+ the one in flight) lost

    server = Server(tmp_path)
    server.start()
    stack = contextlib.ExitStack()
    try:
        c = stack.enter_context(httpx.Client(base_url=server.url, timeout=10.0))
        tok = c.post("/api/auth/token", json={"username": "alice", "password": PASSWORD}).json()[
            "access_token"
        ]
        c.headers["Authorization"] = f"Bearer {tok}"
        run = c.get(f"/api/runs/{run_id}").json()
        assert run["status"] == "interrupted" and run["samples"] >= acked
        assert run["range_max_deg"] is not None and run["rmse_deg"] is not None  # metrics from what was saved
        assert c.get(f"/api/runs/{run_id}/metrics").json()
        engine = c.get("/api/engine").json()
        assert engine["state"] == "idle" and engine["run_id"] is None  # vented and disarmed, nothing resumed
    finally:
        stack.close()
        server.stop()
    db = Database(f"sqlite:///{(tmp_path / 'rehab.sqlite3').resolve()}")
    with db.read_session() as s:
        kinds = list(s.scalars(select(SafetyEvent.kind).where(SafetyEvent.run_id == run_id)))
        assert kinds == ["interrupted"]
        assert s.scalar(select(Patient.code)) == "K9"
    db.dispose()
