"""Prometheus metrics at ``GET /metrics`` (prometheus-client, one registry per app: nothing global).

Read when scraped, from the counters the engine and the telemetry writer keep anyway (no cost on the
loop's path):

* ``rehab_loop_periods_total``, ``rehab_loop_missed_periods_total``, ``rehab_loop_lateness_seconds``
  (p50, p99 and max of the loop's wake-up lateness since the engine started), ``rehab_engine_state``;
* ``rehab_safety_trips_total{code,safety_id}``: one per alarm the engine raised (counted as it is raised);
* ``rehab_telemetry_writer_backlog_chunks`` (chunks waiting for the writer thread),
  ``rehab_telemetry_written_chunks_total``, ``rehab_telemetry_dropped_chunks_total{where}`` (``publisher``:
  the engine's publisher found the queue full; ``ring``: ring overruns; ``writer``: chunks the writer
  could not store), ``rehab_telemetry_writer_errors_total``;
* ``rehab_database_up`` (the health check's ping);
* ``rehab_api_request_duration_seconds{method,route,status}``: a histogram of every API request's time in
  the app, labelled by its route's template (``/api/patients/{patient_id}``), never by its raw path.

``/metrics`` holds no patient data; put it behind the reverse proxy's allow-list (docs/deployment.md).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.exposition import CONTENT_TYPE_LATEST, generate_latest
from prometheus_client.registry import Collector
from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
STATES = ("idle", "armed", "running", "paused", "stopping", "fault")  # backend.engine.layout.STATE_NAMES


class _StateCollector(Collector):
    def __init__(self, app: Any) -> None:
        self.app = app

    def collect(self) -> Iterator[Any]:
        state = self.app.state
        engine = getattr(state, "engine", None)
        snap = None
        if engine is not None and hasattr(engine, "snapshot"):
            try:
                snap = engine.snapshot()
            except Exception:  # noqa: BLE001 - a scrape reports what it can
                snap = None
        if snap is not None:
            timing = getattr(snap, "timing", None) or {}
            periods = CounterMetricFamily(
                "rehab_loop_periods", "Control periods run since the engine started"
            )
            periods.add_metric([], float(timing.get("periods", 0)))
            yield periods
            missed = CounterMetricFamily(
                "rehab_loop_missed_periods", "Control periods whose deadline was missed (WDG-1 counts them)"
            )
            missed.add_metric([], float(timing.get("missed_periods", 0)))
            yield missed
            late = GaugeMetricFamily(
                "rehab_loop_lateness_seconds", "Wake-up lateness of the control loop", labels=["quantile"]
            )
            for label, key in (
                ("0.5", "lateness_p50_us"),
                ("0.99", "lateness_p99_us"),
                ("1", "lateness_max_us"),
            ):
                if timing.get(key) is not None:
                    late.add_metric([label], float(timing[key]) * 1e-6)
            yield late
            st = GaugeMetricFamily("rehab_engine_state", "1 for the engine's current state", labels=["state"])
            for name in sorted({*STATES, str(snap.state)}):
                st.add_metric([name], 1.0 if name == str(snap.state) else 0.0)
            yield st
            counters = getattr(snap, "counters", None) or {}
        else:
            counters = {}
        clinical = getattr(state, "clinical", None)
        writer = getattr(clinical, "writer", None) if clinical is not None else None
        dropped = CounterMetricFamily(
            "rehab_telemetry_dropped_chunks", "Telemetry chunks lost, by where", labels=["where"]
        )
        dropped.add_metric(["publisher"], float(counters.get("telemetry_dropped_chunks", 0)))
        dropped.add_metric(["ring"], float(counters.get("ring_overruns", 0)))
        if writer is not None:
            dropped.add_metric(["writer"], float(writer.chunks_dropped))
        yield dropped
        if writer is not None:
            backlog = GaugeMetricFamily(
                "rehab_telemetry_writer_backlog_chunks", "Telemetry chunks waiting for the writer thread"
            )
            source = getattr(writer, "source", None)
            try:
                backlog.add_metric([], float(source.qsize()) if source is not None else 0.0)
            except (AttributeError, NotImplementedError):
                backlog.add_metric([], 0.0)
            yield backlog
            written = CounterMetricFamily("rehab_telemetry_written_chunks", "Telemetry chunks stored")
            written.add_metric([], float(writer.chunks_written))
            yield written
            errors = CounterMetricFamily("rehab_telemetry_writer_errors", "Failed steps of the writer thread")
            errors.add_metric([], float(writer.errors))
            yield errors
        if clinical is not None:
            up = GaugeMetricFamily("rehab_database_up", "1 when the database answers a ping")
            try:
                clinical.db.ping()
                up.add_metric([], 1.0)
            except Exception:  # noqa: BLE001
                up.add_metric([], 0.0)
            yield up


class Metrics:
    """The app's registry, its request histogram and its trip counter."""

    def __init__(self, app: Any) -> None:
        self.registry = CollectorRegistry()
        self.requests = Histogram(
            "rehab_api_request_duration_seconds",
            "Time of an API request in the app, by route template",
            ["method", "route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.trips = Counter(
            "rehab_safety_trips", "Safety trips and alarms raised by the engine", ["code", "safety_id"],
            registry=self.registry,
        )  # fmt: skip
        self.registry.register(_StateCollector(app))

    def on_alarm(self, alarm: Any) -> None:
        self.trips.labels(str(getattr(alarm, "code", "?")), str(getattr(alarm, "safety_id", ""))).inc()

    def exposition(self) -> bytes:
        return generate_latest(self.registry)


class RequestTimer:
    """Pure ASGI middleware: the request histogram, labelled by the matched route's template."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope.get("path", "").startswith("/api"):
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = [500]

        async def send_status(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(scope.get("method", "?"), template, str(status[0])).observe(
                time.perf_counter() - t0
            )


def install(app: Any) -> Metrics:
    """``GET /metrics`` and the request timer on ``app`` (call before the dashboard's catch-all mount)."""
    metrics = Metrics(app)
    app.state.metrics = metrics

    @app.get("/metrics", include_in_schema=False)
    def prometheus(_: Request) -> Response:
        return Response(metrics.exposition(), media_type=CONTENT_TYPE_LATEST)

    app.add_middleware(RequestTimer, metrics=metrics)
    return metrics
