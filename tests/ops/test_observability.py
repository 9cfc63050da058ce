"""Observability: /api/health answers 503 when a dependency is down, /metrics, logging from settings."""

from __future__ import annotations

import io
import json
import logging
import queue
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from sqlalchemy.exc import OperationalError

with warnings.catch_warnings():  # starlette 1.x deprecates its httpx-based TestClient at import
    warnings.filterwarnings("ignore", message="Using `httpx` with")
    from fastapi.testclient import TestClient

from backend import logs
from backend.app import create_app
from backend.settings import load_settings


class StubEngine:
    """What the app's lifespan, /api/health and /metrics read of an engine (no loop thread)."""

    def __init__(self) -> None:
        self.telemetry: queue.Queue[Any] = queue.Queue()
        self.alarm_listeners: list[Any] = []
        self.state, self.run_id = "idle", None
        self.broken = False

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def add_session_listener(self, fn: Any) -> None: ...

    def add_alarm_listener(self, fn: Any) -> None:
        self.alarm_listeners.append(fn)

    def submit(self, cmd: Any) -> None: ...

    def progress(self) -> Any:
        if self.broken:
            raise RuntimeError("loop thread gone")
        return SimpleNamespace(state=self.state, run_id=self.run_id)

    def snapshot(self) -> Any:
        timing = {"periods": 12345, "missed_periods": 2, "lateness_p50_us": 40.0, "lateness_p99_us": 180.0,
                  "lateness_max_us": 900.0}  # fmt: skip
        counters = {"telemetry_dropped_chunks": 3, "ring_overruns": 1}
        return SimpleNamespace(state=self.state, run_id=self.run_id, timing=timing, counters=counters)


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[TestClient, StubEngine]]:
    engine = StubEngine()
    settings = load_settings(data_dir=tmp_path, viser_port=0, stop_port=-1)
    app = create_app(settings, engine_factory=lambda _s: engine, viewer=False)
    with TestClient(app) as client:
        yield client, engine


def test_health_is_200_while_up_and_503_when_the_database_is_down(
    served: tuple[TestClient, StubEngine], monkeypatch: pytest.MonkeyPatch
) -> None:
    client, engine = served
    r = client.get("/api/health")
    assert r.status_code == 200 and r.json()["status"] == "ok" and r.json()["database"] == "ok"

    def down() -> None:
        raise OperationalError("SELECT 1", {}, Exception("connection refused"))

    monkeypatch.setattr(client.app.state.clinical.db, "ping", down)  # type: ignore[attr-defined]
    r = client.get("/api/health")
    assert r.status_code == 503
    assert r.json()["status"] == "degraded" and r.json()["database"] == "error: OperationalError"
    monkeypatch.undo()
    engine.broken = True
    r = client.get("/api/health")
    assert r.status_code == 503 and r.json()["engine"] == "unknown"


def _value(text: str, name: str, **labels: str) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    pattern = re.escape(name) + (r"\{" + re.escape(want) + r"\}" if labels else "") + r" (\S+)"
    m = re.search(r"^" + pattern + r"$", text, re.M)
    assert m is not None, f"{name}{{{want}}} not in /metrics"
    return float(m.group(1))


def test_metrics_report_loop_trips_api_latency_backlog_and_drops(
    served: tuple[TestClient, StubEngine],
) -> None:
    client, engine = served
    for _ in range(3):
        assert client.get("/api/health").status_code == 200
    assert client.get("/api/patients/5").status_code in (401, 403)
    client.app.state.metrics.on_alarm(SimpleNamespace(code="missed_deadline", safety_id="WDG-1"))  # type: ignore[attr-defined]
    assert any(fn == client.app.state.metrics.on_alarm for fn in engine.alarm_listeners)  # type: ignore[attr-defined]
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    labels = {"method": "GET", "route": "/api/health", "status": "200"}
    assert _value(text, "rehab_api_request_duration_seconds_count", **labels) == 3
    # a route's template, never its raw path (bounded label values)
    assert 'route="/api/patients/{patient_id}"' in text and "/api/patients/5" not in text
    assert _value(text, "rehab_safety_trips_total", code="missed_deadline", safety_id="WDG-1") == 1
    assert _value(text, "rehab_loop_periods_total") == 12345
    assert _value(text, "rehab_loop_missed_periods_total") == 2
    assert _value(text, "rehab_loop_lateness_seconds", quantile="0.99") == pytest.approx(180e-6)
    assert _value(text, "rehab_engine_state", state="idle") == 1
    assert _value(text, "rehab_telemetry_writer_backlog_chunks") >= 0
    assert _value(text, "rehab_telemetry_dropped_chunks_total", where="publisher") == 3
    assert _value(text, "rehab_telemetry_dropped_chunks_total", where="ring") == 1
    assert _value(text, "rehab_database_up") == 1
    assert "/metrics" not in client.get("/openapi.json").json()["paths"]


def test_metrics_can_be_turned_off(tmp_path: Path) -> None:
    app = create_app(load_settings(data_dir=tmp_path, viser_port=0, metrics=False), clinical=False)
    assert not any(getattr(r, "path", "") == "/metrics" for r in app.routes)


def test_text_logs_have_timestamps_level_and_the_engine_run_id() -> None:
    out = io.StringIO()
    logs.configure("INFO", "text", stream=out)
    engine = SimpleNamespace(progress=lambda: SimpleNamespace(run_id=42))
    f = logs.attach_engine(engine)
    try:
        logging.getLogger("rehab.engine").info("session started")
        logging.getLogger("rehab.engine").debug("not at INFO")
        logging.getLogger("rehab.app").warning("plain line")
    finally:
        logs.detach_engine(f)
        logs.reset()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2, lines
    assert re.match(
        r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z INFO rehab\.engine \[run 42\] session started$", lines[0]
    )
    assert re.match(r"^\S+Z WARNING rehab\.app plain line$", lines[1])


def test_json_logs_are_one_object_a_line() -> None:
    out = io.StringIO()
    logs.configure("DEBUG", "json", stream=out)
    try:
        logging.getLogger("rehab.cli").debug("a %s line", "debug")
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            logging.getLogger("uvicorn.error").exception("failed")
    finally:
        logs.reset()
    first, second = (json.loads(line) for line in out.getvalue().splitlines() if line.startswith("{"))
    assert first["level"] == "DEBUG" and first["logger"] == "rehab.cli" and first["msg"] == "a debug line"
    assert first["ts"].endswith("Z") and "run_id" not in first
    assert second["logger"] == "uvicorn.error" and "RuntimeError: boom" in second["exc"]


def test_log_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="log_level"):
        load_settings(log_level="LOUD")
    with pytest.raises(ValueError, match="log_format"):
        load_settings(log_format="xml")
