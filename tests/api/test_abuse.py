"""Abuse against a real server with a session running: a flood of failed log-ins with spoofed
X-Forwarded-For headers, oversized bodies and collections, date overflows, unauthenticated engine reads.
The session keeps every sample, no clinician write fails, and the right password still logs in from
another address. (Storage trouble is tested in test_api_hardening.py: filling a disk needs privileges.)"""

from __future__ import annotations

import datetime as dt
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from argon2 import PasswordHasher
from sqlalchemy import select

from sessions_db.clinicians import create_clinician
from sessions_db.db import Database
from sessions_db.models import LoginThrottle
from sessions_db.patients import create_patient
from sessions_db.plans import create_plan
from sessions_db.schedule import create_scheduled

pytestmark = pytest.mark.flaky(reruns=2)  # real time on a shared 2-core machine

PASSWORD = "abuse test passphrase"
SERVER = (
    "import sys\n"
    "from backend.settings import Settings\n"
    "from backend.app import create_app, run_server\n"
    "s = Settings(data_dir=sys.argv[1], port=int(sys.argv[2]), viser_port=0, station='st-1')\n"
    "run_server(create_app(s), '127.0.0.1', s.port, log_level='warning')\n"
)
PATIENT = {
    "display_name": "x",
    "affected_side": "left",
    "theta_min_deg": -5.0,
    "theta_max_deg": 40.0,
    "speed_limit_deg_s": 120.0,
    "p_max_bar": 5.0,
}


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _seed(data_dir: Path) -> tuple[str, int]:
    db = Database(f"sqlite:///{(data_dir / 'rehab.sqlite3').resolve()}")
    db.upgrade()
    now = dt.datetime.now(dt.UTC)
    with db.transaction() as s:
        c = create_clinician(
            s, username="alice", display_name="A", password_hash=PasswordHasher().hash(PASSWORD)
        )
        p = create_patient(s, c, {"code": "AB1", **PATIENT})
        plan = create_plan(
            s,
            c,
            p,
            name="ten seconds",
            progression=None,
            blocks=[
                {"kind": "hold", "angle_deg": 0.2, "duration_s": 1.0},
                {"kind": "convex", "low_deg": 0.2, "high_deg": 16.0, "period_s": 9.0, "cycles": 1},
            ],
        )
        sid = create_scheduled(
            s, c, p, plan.versions[0], station="st-1", starts_at=now, duration_s=600, now=now
        ).id
    db.dispose()
    return str(data_dir / "rehab.sqlite3"), sid


def test_a_session_keeps_every_sample_and_writes_go_on_under_abuse(tmp_path: Path) -> None:
    db_file, sid = _seed(tmp_path)
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("REHAB_DATABASE_URL", None)
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVER, str(tmp_path), str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    stop = threading.Event()
    threads: list[threading.Thread] = []
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                if httpx.get(f"{url}/api/health", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "the server did not start"
            time.sleep(0.1)  # polling a real process
        c = httpx.Client(base_url=url, timeout=30.0)
        tok = c.post("/api/auth/token", json={"username": "alice", "password": PASSWORD}).json()[
            "access_token"
        ]
        c.headers["Authorization"] = f"Bearer {tok}"
        assert c.post("/api/engine/heartbeat").status_code == 202
        results: dict[str, list[Any]] = {"login": [], "write": [], "heartbeat": []}

        def heartbeat() -> None:
            with httpx.Client(base_url=url, timeout=5.0, headers=dict(c.headers)) as h:
                while not stop.is_set():
                    results["heartbeat"].append(h.post("/api/engine/heartbeat").status_code)
                    stop.wait(0.25)

        def flood(i: int) -> None:
            with httpx.Client(base_url=url, timeout=60.0) as f:
                n = 0
                while not stop.is_set():
                    n += 1
                    r = f.post(
                        "/api/auth/token",
                        json={"username": "alice" if i % 2 else f"nobody{i}", "password": "wrong guess"},
                        headers={"X-Forwarded-For": f"203.0.113.{(i * 31 + n) % 250}"},
                    )
                    results["login"].append(r.status_code)
                    if r.status_code == 429:  # this test's client shares the CPUs with the server
                        stop.wait(0.02)

        def writes() -> None:
            with httpx.Client(base_url=url, timeout=30.0, headers=dict(c.headers)) as w:
                k = 0
                while not stop.is_set():
                    k += 1
                    t0 = time.monotonic()
                    r = w.post("/api/patients", json={"code": f"W{k}", **PATIENT})
                    results["write"].append((r.status_code, time.monotonic() - t0))
                    stop.wait(0.3)

        threads = [threading.Thread(target=heartbeat, daemon=True)]
        threads[0].start()
        r = c.post("/api/runs", json={"scheduled_session_id": sid})
        assert r.status_code == 201, r.text
        run_id = r.json()["id"]
        threads += [threading.Thread(target=flood, args=(i,), daemon=True) for i in range(8)]
        threads.append(threading.Thread(target=writes, daemon=True))
        for t in threads[1:]:
            t.start()
        # bodies and collections bounded, dates checked, the engine's state closed to strangers
        big = c.post(
            "/api/patients", content=b"x" * (10 * 1024 * 1024), headers={"Content-Type": "application/json"}
        )
        assert big.status_code == 413
        t0 = time.monotonic()
        hold = {"kind": "hold", "angle_deg": 1.0, "duration_s": 1.0}
        many = c.post("/api/engine/demo-run", json={"plan": {"blocks": [hold] * 5000}})
        assert many.status_code == 422 and time.monotonic() - t0 < 5.0
        assert c.get("/api/schedule", params={"day": "9999-12-31"}).status_code == 422
        assert httpx.get(f"{url}/api/engine").status_code == 401
        run = c.get(f"/api/runs/{run_id}").json()
        deadline = time.monotonic() + 90
        while run["status"] == "running" and time.monotonic() < deadline:
            time.sleep(0.2)  # a real-time run: poll its state
            run = c.get(f"/api/runs/{run_id}").json()
        stop.set()
        for t in threads:
            t.join(60)
        assert run["status"] == "completed", (run["status"], run["fault_record"])
        assert run["telemetry_complete"] is True and run["samples_lost"] == 0, run
        assert results["write"] and all(s == 201 for s, _ in results["write"]), results["write"]
        assert all(s == 202 for s in results["heartbeat"])
        assert results["login"] and set(results["login"]) <= {401, 429}, set(results["login"])
        # the right password, from another address of this machine, is not locked out
        with httpx.Client(
            base_url=url, timeout=60.0, transport=httpx.HTTPTransport(local_address="127.0.0.2")
        ) as other:
            assert (
                other.post("/api/auth/token", json={"username": "alice", "password": PASSWORD}).status_code
                == 200
            )
        db = Database(f"sqlite:///{db_file}")
        with db.read_session() as s:
            rows = {r.key: r.failures for r in s.scalars(select(LoginThrottle))}
        db.dispose()
        # every failure counted against the real peer, whatever address each try claimed to come from
        assert rows and all(k.endswith("a:127.0.0.1") for k in rows), rows
        assert rows["a:127.0.0.1"] == results["login"].count(401)
    finally:
        stop.set()
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
