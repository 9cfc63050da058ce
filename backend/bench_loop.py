"""``rehab bench loop [--seconds S] [--json FILE]``: the live loop's timing beside a busy server.

First a 10 s *platform probe*: a bare ``SCHED_FIFO`` numba loop (sleep to the deadline, spin, no work) in
this process, the machine's own floor. Then it starts ``rehab serve`` (simulated arm, 1 kHz, the 3D view
on, no access log) as a child process and, from this process:

1. for ``S`` seconds, sessions run while a load generator keeps the API busy (``--rps`` target, default
   600 requests/s over keep-alive connections), 5 WebSocket clients read ``/api/live`` (sending the
   dashboard heartbeat) and one client holds the viser view open; a safety trip is counted, re-armed and
   a new session started, so the whole window is measured;
2. then ``--trials`` stops on each of three paths under the same load (:data:`TRIAL_PATHS`, in turn; a trial
   that gave no figure is tried again, within :data:`MAX_ATTEMPTS_PER_TRIAL`, so each path gets ``--trials``
   figures where the machine allows): start
   a plan, wait until it runs, ``POST /api/engine/estop`` on the API port or on the stop port, or ``POST
   /api/engine/stop`` on the stop port, read back when the loop vented (``last_stop``: CLOCK_MONOTONIC,
   the same clock in both processes), re-arm after an e-stop.

Figures (JSON keys): ``rate_hz``, ``lateness_p50_us``, ``lateness_p99_us``, ``lateness_max_us``,
``missed_periods``, ``outages``, ``longest_outage_ms`` (the loop's live statistics over the window, reset
at its start), ``outage_budget_ms`` (WDG-1's budget for the runs' limits, ``LIMITS``), ``safety_trips``
(with their causes), ``stop_to_vent_ms_p99`` (HTTP request sent -> vented), ``stop_port_to_vent_ms_p99``
(the same through the stop port, ``backend.api.stop_port``), ``stop_port_stop_to_vent_ms_p99`` (a stop,
not an e-stop, through the stop port), ``stop_periods_max``
(loop saw the command -> vented, in periods), ``trials_skipped`` (trials that gave no figure, by why:
``run_refused``, ``not_running_in_5s``, ``no_vent_seen``), ``api_rps`` (achieved), ``platform_probe``,
loop mode and policy.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from backend.bench_http import ERRORS, Conn, get_requests, measuring_switch_interval

REHAB = "import sys; from backend.cli import main; sys.exit(main(sys.argv[1:]))"
#: a patient's limits for the benchmark's runs: 60 deg/s, the hardware's 6 bar (docs/safety.md: a 7.9 ms
#: outage budget on the simulated arm)
LIMITS = {"theta_min_deg": 0.0, "theta_max_deg": 40.0, "speed_limit_deg_s": 60.0, "p_max_bar": 6.0}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


ARMS = ("sim", "udp")


def run(
    seconds: float,
    json_path: str | None,
    *,
    trials: int | None = None,
    rps: float = 600.0,
    arm: str = "sim",
) -> dict:
    if not 1.0 <= seconds <= 3600.0:
        raise ValueError(f"--seconds={seconds} is outside [1, 3600]")
    n_trials = trials if trials is not None else (1000 if seconds >= 600 else 100)
    if not 0 <= n_trials <= 100_000:
        raise ValueError(f"--trials={n_trials} is outside [0, 100000]")
    check_arm(arm)
    with served(arm) as srv:
        probe = platform_probe(min(10.0, seconds))
        with measuring_switch_interval():  # the e-stop sender must not wait 5 ms for this process's GIL
            figures = asyncio.run(_bench(srv.port, srv.vport, seconds, n_trials, rps))
        figures["platform_probe"] = probe
        figures.update(srv.describe())
    _print(figures)
    if json_path:
        with open(json_path, "w") as f:
            json.dump(figures, f, indent=2)
    return figures


def check_arm(arm: str) -> None:
    if arm not in ARMS:
        raise ValueError(f"--arm={arm!r} is not one of {', '.join(ARMS)}")


class Served:
    """A ``rehab serve`` child process (engine endpoints, the 3D view, no access log) on free ports, on
    the simulated arm or on a ``rehab device-emulator`` child process (``arm="udp"``).

    ``clinical``: the whole station as a clinic runs it (the clinical API, its database in a temporary
    data directory, station :data:`backend.bench_clinic.STATION`), its first administrator created with
    ``rehab admin create`` before it starts (``admin_password``: a new random one each time); otherwise
    the engine's own endpoints only (``--no-clinical``). ``emulator_args``: the emulator's options (its
    faults, e.g. ``--rx-loss``). ``emulator_stopped``: the emulator's last event (``stopped``, with its
    frame counters) once it was stopped."""

    def __init__(self, arm: str, clinical: bool = False, emulator_args: tuple[str, ...] = ()) -> None:
        self.arm = arm
        self.clinical = clinical
        self.emulator_args = emulator_args
        self.port, self.vport = _free_port(), _free_port()
        self.tmp = tempfile.mkdtemp(prefix="rehab-bench-")
        self.log_path = os.path.join(self.tmp, "server.log")
        self.emulator: Any = None
        self.emulator_stopped: dict[str, Any] | None = None
        self.server: subprocess.Popen | None = None
        self.admin_password: str | None = None
        self._log: Any = None

    def start(self) -> None:
        from backend.warmup import compile_kernels

        compile_kernels()  # as in bench_api: the server then starts from the kernel cache
        arm_spec = "sim"
        if self.arm == "udp":
            from backend.bench_device import EmulatorProcess

            self.emulator = EmulatorProcess(*self.emulator_args)
            arm_spec = f"udp://127.0.0.1:{self.emulator.port}"
        env = dict(os.environ, REHAB_DATA_DIR=self.tmp, REHAB_HEARTBEAT_TIMEOUT_S="2.0")
        if self.clinical:
            from backend import bench_clinic

            for name in ("REHAB_DATABASE_URL", "REHAB_CONFIG"):  # the station's own database, nobody else's
                env.pop(name, None)
            env["REHAB_STATION"] = bench_clinic.STATION
            self.admin_password = bench_clinic.create_admin(env, self.tmp)
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.server = subprocess.Popen(
            [
                sys.executable,
                "-c",
                REHAB,
                "serve",
                "--port",
                str(self.port),
                "--viser-port",
                str(self.vport),
                "--arm",
                arm_spec,
                "--no-access-log",
                # the engine's own endpoints, which an engine-only app serves without logins
                *(() if self.clinical else ("--no-clinical",)),
            ],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env,
        )

    def stop(self) -> None:
        """Stop the server, then the emulator (always both, whatever failed before)."""
        try:
            if self.server is not None and self.server.poll() is None:
                self.server.terminate()
                try:
                    self.server.wait(15)
                except subprocess.TimeoutExpired:
                    self.server.kill()
                    self.server.wait(5)
        finally:
            if self._log is not None:
                self._log.close()
            if self.emulator is not None:
                self.emulator.close()
                stopped = [e for e in self.emulator.drain() if e.get("event") == "stopped"]
                if stopped:
                    self.emulator_stopped = stopped[-1]

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"arm": self.arm, "server_log": self.log_path}
        if self.emulator is not None:
            out["emulator_scheduling"] = self.emulator.scheduling
            out["emulator_events"] = _event_counts(self.emulator.drain())
        return out


def _event_counts(events: list[dict[str, Any]]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for ev in events:
        name = str(ev.get("event"))
        counts[name] = counts.get(name, 0) + 1
    return counts


@contextlib.contextmanager
def served(arm: str, clinical: bool = False, emulator_args: tuple[str, ...] = ()) -> Any:
    """:class:`Served`, started, and stopped on the way out (an error, Ctrl-C or SIGTERM included: in
    the main thread SIGTERM is turned into the KeyboardInterrupt of Ctrl-C while the children run)."""
    from backend.bench_device import sigterm_as_interrupt

    with sigterm_as_interrupt():
        srv = Served(arm, clinical, emulator_args)
        try:
            srv.start()
            yield srv
        finally:
            srv.stop()


def platform_probe(seconds: float) -> dict:
    """The machine's own floor: a bare SCHED_FIFO numba loop (sleep to the deadline, spin), no work, no load."""
    import threading

    from backend.engine.core import clock_ns, jit, sleep_until_ns
    from backend.engine.engine import try_realtime

    @jit
    def bare(n, period_ns, spin_ns, lat, ts):  # pragma: no cover - compiled
        t0 = clock_ns(ts)
        for k in range(n):
            dl = t0 + (k + 1) * period_ns
            if dl - clock_ns(ts) > spin_ns:
                sleep_until_ns(ts, dl - spin_ns)
            now = clock_ns(ts)
            while now < dl:
                now = clock_ns(ts)
            lat[k] = now - dl
        return 0

    n = int(seconds * 1000)
    lat = np.zeros(n, dtype=np.int64)
    ts = np.zeros(2, dtype=np.int64)
    bare(10, 1_000_000, 80_000, lat[:10].copy(), ts)  # compile
    out: dict = {}

    def body() -> None:
        out["rt"] = try_realtime()
        bare(n, 1_000_000, 80_000, lat, ts)

    t = threading.Thread(target=body, name="rehab-probe")
    t.start()
    t.join()
    us = lat / 1e3
    return {
        "seconds": seconds,
        "policy": out["rt"]["policy"],
        "lateness_p50_us": float(np.percentile(us, 50)),
        "lateness_p99_us": float(np.percentile(us, 99)),
        "lateness_p999_us": float(np.percentile(us, 99.9)),
        "lateness_max_us": float(us.max()),
        "periods_over_1ms": int((us >= 1000).sum()),
        "periods_over_3ms": int((us >= 3000).sum()),
    }


def _print(fig: dict) -> None:
    keys = (
        "arm",
        "rate_hz",
        "lateness_p50_us",
        "lateness_p99_us",
        "lateness_max_us",
        "missed_periods",
        "outages",
        "longest_outage_ms",
        "outage_budget_ms",
        "safety_trips",
        "stop_to_vent_ms_p50",
        "stop_to_vent_ms_p99",
        "stop_periods_max",
        "api_rps",
        "ws_clients",
        "ws_samples_per_s",
        "loop_mode",
        "realtime_policy",
        "session_s",
        "trials",
        "stop_port_to_vent_ms_p50",
        "stop_port_to_vent_ms_p99",
        "stop_port_trials",
        "stop_port_stop_to_vent_ms_p50",
        "stop_port_stop_to_vent_ms_p99",
        "stop_port_stop_trials",
        "trials_skipped",
        "stop_split_ms",
    )
    for k in keys:
        print(f"{k:30s} {fig.get(k)}")


async def wait_up(c: Any, timeout_s: float = 180.0, path: str = "/api/engine", check: Any = None) -> None:
    """Until ``GET path`` answers 200 (the server compiles and starts its loop first); ``check``, called
    before each try, raises when the server is gone."""
    import httpx

    deadline = time.monotonic() + timeout_s
    while True:
        if check is not None:
            check()
        try:
            if (await c.get(path)).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            from backend.bench_device import BenchError

            raise BenchError(f"the server did not come up within {timeout_s:g} s (see its log)")
        await asyncio.sleep(0.2)


class Load:
    """The target load beside the loop: ``rps`` requests/s of ``GET /api/engine`` over 12 keep-alive
    connections, ``ws_clients`` WebSocket clients reading ``/api/live`` (sending the dashboard heartbeat)
    and one client holding the viser view open. ``counts``: requests, errors, live samples received."""

    WORKERS = 12

    def __init__(
        self, port: int, vport: int, rps: float, ws_clients: int = 5, headers: dict[str, str] | None = None
    ) -> None:
        self.port, self.vport, self.rps, self.ws_clients = port, vport, rps, ws_clients
        self.headers = dict(headers or {})  # a clinician's login on a clinical server
        self.counts = {"requests": 0, "errors": 0, "ws_samples": 0}
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self._conns: set[Conn] = set()

    async def _load(self, worker_rate: float) -> None:
        # bench_http's client, not httpx: httpx's own CPU per request capped the rate offered
        (engine_get,) = get_requests(f"127.0.0.1:{self.port}", self.headers, ["/api/engine"])
        counts, port = self.counts, self.port
        period = 1.0 / worker_rate
        nxt = time.monotonic()
        conn = await Conn.open("127.0.0.1", port)
        self._conns.add(conn)
        while not self._stop.is_set():
            try:
                async with asyncio.timeout(5.0):
                    status = await conn.get(engine_get)
                counts["requests"] += 1
                if status != 200:
                    counts["errors"] += 1
            except ERRORS:
                counts["errors"] += 1
                conn.close()
                self._conns.discard(conn)
                if self._stop.is_set():
                    return
                conn = await Conn.open("127.0.0.1", port)
                self._conns.add(conn)
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                nxt = time.monotonic()
        conn.close()

    async def _ws_client(self) -> None:
        import websockets

        async with websockets.connect(
            f"ws://127.0.0.1:{self.port}/api/live", additional_headers=self.headers
        ) as ws:
            last_hb = 0.0
            while not self._stop.is_set():
                with contextlib.suppress(TimeoutError):
                    msg = await asyncio.wait_for(ws.recv(), 0.5)
                    self.counts["ws_samples"] += len(json.loads(msg)["samples"])
                if time.monotonic() - last_hb > 0.2:
                    await ws.send(json.dumps({"type": "heartbeat"}))
                    last_hb = time.monotonic()

    async def _viser_client(self) -> None:
        import viser
        import websockets

        # viser accepts a client only with its own version as the websocket's subprotocol
        proto = websockets.Subprotocol(f"viser-v{viser.__version__}")
        with contextlib.suppress(Exception):
            async with websockets.connect(
                f"ws://127.0.0.1:{self.vport}", max_size=None, subprotocols=[proto]
            ) as ws:
                while not self._stop.is_set():
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(ws.recv(), 0.5)

    def start(self) -> None:
        self._tasks = [asyncio.create_task(self._load(self.rps / self.WORKERS)) for _ in range(self.WORKERS)]
        self._tasks += [asyncio.create_task(self._ws_client()) for _ in range(self.ws_clients)]
        self._tasks.append(asyncio.create_task(self._viser_client()))

    async def stop(self, timeout_s: float = 15.0) -> None:
        """Stop every client (cancelled; waited for at most ``timeout_s``). Safe to call again."""
        self._stop.set()
        tasks, self._tasks = self._tasks, []
        for conn in list(self._conns):  # a request in flight ends at once (its connection closed)
            conn.close()
        self._conns.clear()
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=timeout_s)


async def _bench(port: int, vport: int, seconds: float, n_trials: int, rps: float) -> dict:
    import httpx

    base = f"http://127.0.0.1:{port}"
    async with httpx.AsyncClient(base_url=base, timeout=10.0, limits=httpx.Limits(max_connections=16)) as c:
        await wait_up(c)
        snap = (await c.get("/api/engine")).json()
        load = Load(port, vport, rps)
        counts = load.counts
        load.start()
        try:
            await asyncio.sleep(1.0)

            # -- 1. sessions under load for `seconds` (a trip is counted, re-armed and a new session started) ---
            cycles = int(math.ceil(seconds * 0.5)) + 1
            plan = {
                "blocks": [
                    {
                        "kind": "sinusoid",
                        "center_deg": 20.0,
                        "amplitude_deg": 15.0,
                        "frequency_hz": 0.5,
                        "cycles": cycles,
                        "repetitions": 1,
                        "speed_limit_deg_s": 60.0,
                    }
                ],
                "start_deg": None,
            }
            trips: list[dict] = []
            sessions: list[dict] = []
            await c.post("/api/engine/reset-stats")
            t_reset = time.monotonic()  # the loop applies the reset within a period of this answer
            await asyncio.sleep(0.05)
            req0, t0 = counts["requests"], time.monotonic()
            ws0 = counts["ws_samples"]
            t_end = t0 + seconds
            while time.monotonic() < t_end:
                r = await c.post(
                    "/api/engine/demo-run",
                    json={"plan": plan, "limits": LIMITS, "run_id": f"bench-session-{len(sessions)}"},
                )
                if r.status_code != 202:
                    raise RuntimeError(f"demo-run refused: {r.text}")
                await _wait_state(c, "running", 10.0, raise_=False)
                snap = (await c.get("/api/engine")).json()
                while time.monotonic() < t_end:
                    await asyncio.sleep(0.25)
                    s = (await c.get("/api/engine")).json()
                    if s["state"] != "running":
                        break
                    snap = s
                sessions.append((snap.get("timing") or {}).get("session") or {})
                s = (await c.get("/api/engine")).json()
                if s["state"] == "fault" or (s["state"] != "running" and time.monotonic() < t_end):
                    trips.append(s.get("trip") or {"state": s["state"]})
                await _recover(c)
            final_window = (await c.get("/api/engine")).json()
            t1 = t_window_end = time.monotonic()
            api_rps = (counts["requests"] - req0) / (t1 - t0)
            ws_rate = (counts["ws_samples"] - ws0) / (t1 - t0) / 5
            window = final_window["timing"]
            longest = max(sessions, key=lambda x: x.get("periods", 0)) if sessions else {}

            # -- 2. stop and e-stop trials under load ----------------------------------------------------------
            periods: list[float] = []
            short = {
                "blocks": [
                    {
                        "kind": "hold",
                        "angle_deg": 3.0,
                        "duration_s": 5.0,
                        "repetitions": 1,
                        "speed_limit_deg_s": 60.0,
                    }
                ],
                "start_deg": None,
            }
            # the trials rotate over three paths: an e-stop on the API port, an e-stop on the stop port
            # (outside the event loop) and a stop on the stop port, each sent from a thread of its own so
            # that this process's busy event loop is not in the figure
            port_info = (await c.get("/api/engine")).json().get("stop_port") or {}
            sender = _StopSender(port, port_info.get("port"))
            paths = TRIAL_PATHS if sender.stop_port else TRIAL_PATHS[:1]
            lat_by: dict[str, list[float]] = {p: [] for p in TRIAL_PATHS}
            lat_ms, lat_port_ms, lat_port_stop_ms = (lat_by[p] for p in TRIAL_PATHS)
            # where each trial's time went: request -> submitted (server side), submitted -> vented (the loop)
            split_by: dict[str, list[tuple[float, float]]] = {p: [] for p in TRIAL_PATHS}
            # trials that gave no figure, by why: a stop that never showed as vented must not vanish
            skipped = {"run_refused": 0, "not_running_in_5s": 0, "no_vent_seen": 0}
            attempts = {p: 0 for p in paths}
            while (
                path := next_trial_path(paths, {p: len(lat_by[p]) for p in paths}, attempts, n_trials)
            ) is not None:
                attempts[path] += 1
                estop = path != "port_stop"
                r = await c.post(
                    "/api/engine/demo-run",
                    json={"plan": short, "limits": LIMITS, "run_id": f"bench-stop-{sum(attempts.values())}"},
                )
                if r.status_code != 202:
                    skipped["run_refused"] += 1
                    await _recover(c)
                    continue
                if not await _wait_state(c, "running", 5.0, raise_=False):
                    skipped["not_running_in_5s"] += 1
                    await _recover(c)
                    continue
                t_send = await asyncio.to_thread(sender.send, path)
                ended = ("fault",) if estop else ("stopping", "idle")
                s = None
                for _ in range(500):
                    s = (await c.get("/api/engine")).json()
                    ls = s.get("last_stop") or {}
                    if (
                        s["state"] in ended
                        and ls.get("submitted_ns", 0) >= t_send - 1
                        and ls.get("vented_ns", 0)
                    ):
                        break
                    await asyncio.sleep(0.005)
                ls = (s or {}).get("last_stop") or {}
                if ls.get("vented_ns") and ls.get("submitted_ns", 0) >= t_send - 1:
                    lat_by[path].append((ls["vented_ns"] - t_send) / 1e6)
                    split_by[path].append(
                        ((ls["submitted_ns"] - t_send) / 1e6, (ls["vented_ns"] - ls["submitted_ns"]) / 1e6)
                    )
                    periods.append((ls["vented_ns"] - ls["seen_ns"]) / 1e6)  # T = 1 ms
                else:
                    skipped["no_vent_seen"] += 1
                if estop:
                    await c.post("/api/engine/rearm", json={"user": "bench"})
                await _wait_state(c, "idle", 5.0, raise_=False)
            sender.close()
            await load.stop()
            final = (await c.get("/api/engine")).json()
        finally:
            await load.stop()  # also when a step failed: no load task outlives the run
    loop = final.get("loop", {})
    return {
        # the loop over the whole window under load (every period: sessions, re-arms, hand-overs)
        # over the window the statistics cover (it outlasts ``seconds`` by the last session's wind-down)
        "rate_hz": round(window.get("periods", 0) / (t_window_end - t_reset), 1),
        "lateness_p50_us": window.get("lateness_p50_us"),
        "lateness_p99_us": window.get("lateness_p99_us"),
        "lateness_max_us": window.get("lateness_max_us"),
        "missed_periods": window.get("missed_periods"),
        "outages": window.get("outages"),
        "longest_outage_ms": window.get("longest_outage_ms"),
        "outage_total_ms": window.get("outage_total_ms"),
        "outage_budget_ms": (final_window["timing"].get("last_session") or {}).get("outage_budget_ms"),
        "safety_trips": len(trips),
        "trips": trips[:20],
        "sessions": len(sessions),
        "longest_session": longest,
        "stop_to_vent_ms_p50": float(np.percentile(lat_ms, 50)) if lat_ms else None,
        "stop_to_vent_ms_p99": float(np.percentile(lat_ms, 99)) if lat_ms else None,
        "stop_to_vent_ms_max": float(np.max(lat_ms)) if lat_ms else None,
        "stop_port_to_vent_ms_p50": float(np.percentile(lat_port_ms, 50)) if lat_port_ms else None,
        "stop_port_to_vent_ms_p99": float(np.percentile(lat_port_ms, 99)) if lat_port_ms else None,
        "stop_port_to_vent_ms_max": float(np.max(lat_port_ms)) if lat_port_ms else None,
        "stop_port_stop_to_vent_ms_p50": float(np.percentile(lat_port_stop_ms, 50))
        if lat_port_stop_ms
        else None,
        "stop_port_stop_to_vent_ms_p99": float(np.percentile(lat_port_stop_ms, 99))
        if lat_port_stop_ms
        else None,
        "stop_port_stop_to_vent_ms_max": float(np.max(lat_port_stop_ms)) if lat_port_stop_ms else None,
        "stop_periods_max": float(np.max(periods)) if periods else None,
        "stop_split_ms": {p: _split(v) for p, v in split_by.items() if v},
        "trials": len(lat_ms),
        "stop_port_trials": len(lat_port_ms),
        "stop_port_stop_trials": len(lat_port_stop_ms),
        "trials_skipped": skipped,
        "api_rps": round(api_rps, 1),
        "api_errors": counts["errors"],
        "ws_clients": 5,
        "ws_samples_per_s": round(ws_rate, 1),
        "viewer_port": vport,
        "loop_mode": loop.get("loop_mode"),
        "realtime_policy": loop.get("policy"),
        "realtime_reason": loop.get("reason"),
        "session_s": seconds,
    }


def _split(pairs: list[tuple[float, float]]) -> dict[str, float]:
    """p50/p99 of a path's two parts: the request until the server submitted the stop, then until vented."""
    a = np.array(pairs)
    return {
        "to_submit_p50": round(float(np.percentile(a[:, 0], 50)), 3),
        "to_submit_p99": round(float(np.percentile(a[:, 0], 99)), 3),
        "submit_to_vent_p50": round(float(np.percentile(a[:, 1], 50)), 3),
        "submit_to_vent_p99": round(float(np.percentile(a[:, 1], 99)), 3),
    }


# The trials' paths: (port, request path, body) by name, in the order the trials rotate through them.
TRIAL_PATHS = ("api_estop", "port_estop", "port_stop")
# A trial that gave no figure (a run the loaded machine tripped before it ran, ...) is tried again, up to
# this many attempts per figure asked for: --trials is the number of figures per path, not of attempts.
MAX_ATTEMPTS_PER_TRIAL = 2


def next_trial_path(
    paths: tuple[str, ...], figures: dict[str, int], attempts: dict[str, int], wanted: int
) -> str | None:
    """The path the next trial takes: the one with the fewest figures (the first of them in ``paths``)
    among those still short of ``wanted`` and within their attempts; None when every path is done."""
    open_ = [p for p in paths if figures[p] < wanted and attempts[p] < MAX_ATTEMPTS_PER_TRIAL * wanted]
    return min(open_, key=lambda p: (figures[p], paths.index(p))) if open_ else None


_REQUESTS = {
    "api_estop": (False, "/api/engine/estop", b'{"source": "test"}'),
    "port_estop": (True, "/api/engine/estop", b'{"source": "test"}'),
    "port_stop": (True, "/api/engine/stop", b'{"reason": "api"}'),
}


class _StopSender:
    """Blocking keep-alive connections to the API port and the stop port (stdlib http.client)."""

    def __init__(self, api_port: int, stop_port: int | None) -> None:
        import http.client

        self.stop_port = stop_port
        self._conns = {
            False: http.client.HTTPConnection("127.0.0.1", api_port, timeout=10.0),
            True: http.client.HTTPConnection("127.0.0.1", stop_port or api_port, timeout=10.0),
        }

    def send(self, path_name: str) -> int:
        """POST the trial's stop or e-stop; the CLOCK_MONOTONIC time just before it was sent [ns]."""
        import http.client

        via_port, path, body = _REQUESTS[path_name]
        conn = self._conns[via_port]
        for attempt in (1, 2):  # a dropped keep-alive: once more, on a new connection
            t_send = time.monotonic_ns()
            try:
                conn.request("POST", path, body=body, headers={"Content-Type": "application/json"})
                conn.getresponse().read()
                break
            except (OSError, http.client.HTTPException):
                conn.close()
                if attempt == 2:
                    raise
        return t_send

    def close(self) -> None:
        for conn in self._conns.values():
            conn.close()


async def _wait_state(
    c: Any, state: str, timeout: float, also: tuple[str, ...] = (), raise_: bool = True
) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = (await c.get("/api/engine")).json()["state"]
        if s == state or s in also:
            return True
        await asyncio.sleep(0.005)
    if raise_:
        raise RuntimeError(f"the engine did not reach {state!r} within {timeout} s")
    return False


async def _recover(c: Any) -> None:
    s = (await c.get("/api/engine")).json()["state"]
    if s == "fault":
        await c.post("/api/engine/rearm", json={"user": "bench"})
    elif s in ("running", "paused", "armed"):
        await c.post("/api/engine/stop")
    await _wait_state(c, "idle", 5.0, raise_=False)
