"""The FastAPI app factory. ``create_app(settings)`` builds the app; nothing is created at import time.

The lifespan takes the data directory's lock and the station's claim first (``backend.host_lock``), then
starts, in order, the database (clinical data layer), the engine (arm + loop thread), the telemetry
writer, the e-stop port and the viser view, and stops them in reverse (docs/architecture.md, App factory).
"""

from __future__ import annotations

import contextlib
import gc
import logging
import sys
from collections.abc import AsyncIterator, Callable
from typing import TYPE_CHECKING, Any

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from backend import __version__, logs
from backend.settings import Settings

if TYPE_CHECKING:
    from backend.engine.contract import EngineHandle

log = logging.getLogger("rehab.app")
SERVER_SWITCH_INTERVAL_S = 1e-3  # the GIL switch interval while the server runs (see the lifespan)


def make_arm_factory(settings: Settings) -> Callable[[], Any]:
    """``sim`` -> the simulated arm; ``udp://HOST:PORT`` -> the networked device."""
    rate = int(settings.control_rate_hz)
    if settings.arm == "sim":

        def sim() -> Any:
            from backend.arms.simulated import SimulatedArm

            return SimulatedArm(control_dt_s=1.0 / rate)

        return sim
    host, _, port = settings.arm[len("udp://") :].rpartition(":")

    def udp() -> Any:
        from backend.arms.network import NetworkArm

        return NetworkArm(host.strip("[]"), int(port), rate_hz=rate)

    return udp


def create_app(
    settings: Settings,
    *,
    engine_factory: Callable[[Settings], EngineHandle] | None = None,
    clinical: bool = True,
    viewer: bool | None = None,
    host_locks: tuple[Any, ...] = (),
) -> FastAPI:
    """Build the app. ``engine_factory`` replaces the engine (tests); ``clinical=False`` leaves out the
    database and the clinical routers; ``viewer`` overrides whether viser starts (default: viser_port > 0);
    ``host_locks``: the data-directory lock and station claim the caller already holds (``rehab serve``
    takes them before anything else); otherwise the lifespan takes them first."""
    from backend.api import engine as engine_api
    from backend.api.routing import add_routes

    want_viewer = settings.viser_port > 0 if viewer is None else viewer

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[dict[str, Any]]:
        stack = contextlib.ExitStack()
        frozen = False
        # Threads beside the event loop (telemetry publisher and writer, viser, threadpool) hold the GIL
        # up to the switch interval before the loop may take it; CPython's 5 ms default is a queue
        # that every request and e-stop waits in. 1 ms costs a few more hand-overs per second.
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval, SERVER_SWITCH_INTERVAL_S))
        try:
            # ---- 0. one server per data directory and per station (FLT-4), before anything else ----------
            if clinical and not host_locks:
                from backend.host_lock import DataDirLock, StationClaim

                data_lock = DataDirLock(settings.data_dir).acquire()
                stack.callback(data_lock.release)
                claim = StationClaim(settings.sqlalchemy_url(), settings.station).acquire()
                stack.callback(claim.release)
            # ---- 1. database (clinical data layer) ----------------------------------------------------
            if clinical:
                from backend.api import clinical as clinical_wiring

                await run_in_threadpool(clinical_wiring.start_database, app, settings)
                stack.callback(clinical_wiring.stop_database, app)
            # ---- end clinical section ------------------------------------------------------------------
            # ---- 2. the engine: arm + loop thread -----------------------------------------------------
            engine = (engine_factory or _default_engine)(settings)
            await run_in_threadpool(engine.start)
            app.state.engine = engine
            stack.callback(engine.stop)
            # the run id on the engine's log lines; trips counted for /metrics as they are raised
            stack.callback(logs.detach_engine, logs.attach_engine(engine))
            metrics = getattr(app.state, "metrics", None)
            if metrics is not None and hasattr(engine, "add_alarm_listener"):
                engine.add_alarm_listener(metrics.on_alarm)
            # ---- 3. telemetry writer (clinical data layer) --------------------------------------------
            if clinical:
                clinical_wiring.attach_engine(app, engine)
                stack.callback(clinical_wiring.detach_engine, app)
            # ---- end clinical section ------------------------------------------------------------------
            # ---- 4. the e-stop port: stops that do not queue behind the event loop -------------------
            app.state.stop_port = None
            if settings.stop_port >= 0:
                from backend.api.stop_port import StopPort

                stop_port = StopPort(
                    engine, settings.host, settings.stop_port, _stop_port_audit(app, clinical)
                )
                await run_in_threadpool(stop_port.start)
                app.state.stop_port = stop_port
                stack.callback(stop_port.stop)
            # ---- 5. the viser view -----------------------------------------------------------------
            app.state.viewer = None
            if want_viewer:
                from backend.viewer import Viewer

                view = Viewer(engine, host=settings.host, port=settings.viser_port)
                await run_in_threadpool(view.start)
                app.state.viewer = view
                stack.callback(view.stop)
            loop = getattr(engine, "realtime", {}) or {}
            view = app.state.viewer
            why = f" ({loop['reason']})" if loop.get("reason") else ""
            url = f"http://{view.host}:{view.port}" if view else "off"
            sp = app.state.stop_port
            stop_url = f"http://{sp.host}:{sp.port}/api/engine/estop" if sp else "off"
            awake = loop.get("keep_awake") or {}
            awake_text = f"CPU {awake['cpu']} kept awake" if awake.get("on") else "CPU not kept awake"
            print(  # one start-up line for the operator (not on any hot path)
                f"rehab: engine {loop.get('loop_mode', '?')} at {settings.control_rate_hz} Hz, "
                f"{loop.get('policy', '?')}{why}, {awake_text}; 3D view {url}; e-stop port {stop_url}",
                flush=True,
            )
            # Everything built so far lives as long as the server: freezing it keeps the collector's
            # full passes from walking it again. Such a pass holds the GIL for 160-250 ms on a 2-core VM,
            # a stall of every request and of the e-stop path (docs/engine.md).
            gc.collect()
            gc.freeze()
            frozen = True
            yield {}
        finally:
            if frozen:
                gc.unfreeze()  # the next app in this process (tests) must not inherit our objects
            await run_in_threadpool(stack.close)  # reverse order; joins threads, frees ports
            app.state.engine = None
            sys.setswitchinterval(switch_interval)

    # FastAPI's native OpenTelemetry (recent versions; older ones keep unknown keywords as `extra`) asks
    # the global providers on every request whether to trace it: ~4 % of a cached read's CPU for
    # providers nobody configured here.
    app = FastAPI(
        title="rehab-pam",
        version=__version__,
        lifespan=lifespan,
        telemetry={"tracing": False, "metrics": False, "logs": False},
    )
    app.state.settings = settings
    app.state.engine = None
    add_routes(app, engine_api.router)
    # ---- clinical routers and error handlers --------------------------------------------------------------
    if clinical:
        from backend.api import clinical as clinical_wiring

        clinical_wiring.install(app)
    # ---- end clinical section ------------------------------------------------------------------------
    if settings.metrics:
        from backend import metrics

        metrics.install(app)  # GET /metrics and the API request timer
    from backend import web  # the dashboard: web/ at /, mounted after every API router

    web.mount(app)
    from backend.api import middleware  # body limit, API headers, the client address behind a proxy

    middleware.install(app, settings)
    return app


def _stop_port_audit(app: FastAPI, clinical: bool) -> Callable[[str, dict[str, Any]], None] | None:
    """LOG-2 for stops and e-stops on the stop port, written after the stop was submitted and answered."""
    if not clinical:
        return None
    from backend.api.clinical import audit_engine_command
    from backend.api.engine import estop_detail, stop_detail

    def audit(action: str, answer: dict[str, Any]) -> None:
        via = {"via": "stop-port", "authenticated": False}
        if action == "estop":
            detail = estop_detail(answer["source"], answer["source_given"], **via)
        else:  # a stop: the API route's detail, and how it came
            detail = stop_detail(answer["reason"], answer["reason_given"], **via)
        audit_engine_command(app, action, detail=detail)

    return audit


def _default_engine(settings: Settings) -> EngineHandle:
    from backend.engine.engine import Engine

    return Engine(settings, make_arm_factory(settings))


def run_server(app: FastAPI, host: str, port: int, **uvicorn_options: Any) -> None:
    """Serve ``app`` with uvicorn until interrupted. Every server of the product starts here."""
    import uvicorn

    settings = getattr(getattr(app, "state", None), "settings", None)
    if settings is not None:  # the settings' logging, uvicorn's loggers through the same handler
        logs.configure_from(settings)
        uvicorn_options.setdefault("log_level", settings.log_level.lower())
    # X-Forwarded-For is read by the app, from its configured proxies only (backend.api.middleware):
    # uvicorn's own default would believe it from any loopback client.
    uvicorn_options.setdefault("proxy_headers", False)
    uvicorn.run(app, host=host, port=port, log_config=None, **uvicorn_options)
