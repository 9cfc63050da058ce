"""``rehab bench sessions --runs N --minutes M [--json FILE]``: whole therapy sessions on the live engine
under the target load, and how each one ended.

The server (``rehab serve``, the 3D view on) runs as a child process and stops with the bench, also on
an error, Ctrl-C or SIGTERM. On the simulated arm (``--arm sim``) it serves the engine's endpoints only and
the sessions are its demo runs. On a networked device (``--arm udp``: a ``rehab device-emulator`` child
process on loopback) it is a whole station with the clinical API, and each session is booked and started
as a clinic does (:mod:`backend.bench_clinic`): the engine-only server starts plans on the simulated arm
only. (The device link's faults and recovery are ``rehab bench faults --arm udp``.) Beside it the load of ``rehab bench loop`` (``--rps`` requests/s over
keep-alive connections, 5 WebSocket clients on ``/api/live`` sending the dashboard heartbeat, the 3D
view open). Each of the ``N`` sessions plays :func:`session_plan` (``M`` minutes: a gentle sinusoid, a
convex plan, then a wider and faster sinusoid, all inside the benchmark patient's 0-40 deg at 60 deg/s)
and ends **completed** or stopped by a named cause (the trip's name and its safety ID, or a stop),
:func:`classify`.

Outages are counted twice, and the two counts compared: by the engine (``timing.outages``, the loop's
own accounting, WDG-1) and by an outside :class:`Probe`: a thread of this process that polls ``GET
/api/engine`` and, between two polls, compares the time that passed on the loop's clock (the newest
telemetry row's ``t_s``) with the periods that ran in it (``timing.periods``): the difference is time in
which no period ran. A poll interval that lost more than half a period holds an outage; more than the
run's outage budget, an outage past the budget (gaps within one poll interval add up, so the probe can
only count fewer outages than the engine, never more, unless its sum of lost time says otherwise).

Figures (JSON keys): ``runs`` (each: ``run_id``, ``outcome``, ``cause``, ``safety_id``, ``duration_s``,
``lateness_p99_us``, ``outages``, ``longest_outage_ms``), ``outcomes`` (counts by outcome),
``completed``, ``engine_outages``, ``engine_longest_outage_ms``, ``probe_outages``,
``probe_outages_over_budget``, ``probe_longest_gap_ms``, ``probe_polls``, ``probe_poll_p50_ms``,
``outage_budget_ms``, ``lateness_p50_us``, ``lateness_p99_us``, ``lateness_max_us``, ``api_rps``, ``arm``, ``driven_through``.
On ``--arm udp`` also, per run, ``run_status`` (as stored), ``samples``, ``samples_lost``,
``telemetry_complete``, ``rmse_deg``, ``stop_cause``, ``alarms``, and the device link's
``link_frames_sent``, ``link_frames_received``, ``link_frames_missing``, ``link_frames_stale``,
``link_frames_malformed``, ``link_loss_pct``, ``link_age_p50_ms``, ``link_age_p99_ms``, ``link_age_max_ms``
(the data's age at the probe's polls in sessions), ``alarms`` (their count), ``device`` and
``device_frames`` (the emulator's own counters at its stop).
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import threading
import time
from typing import Any

import numpy as np

from backend.bench_device import BenchError
from backend.bench_http import measuring_switch_interval
from backend.bench_loop import LIMITS, Load, _recover, _wait_state, check_arm, served, wait_up

MAX_RUNS = 1000
MAX_MINUTES = 600.0
#: the outcome names, as ``timing.last_session.status`` gives them
COMPLETED = "completed"


def check_options(runs: int, minutes: float) -> None:
    if not 1 <= runs <= MAX_RUNS:
        raise ValueError(f"--runs={runs} is outside [1, {MAX_RUNS}]")
    if not (math.isfinite(minutes) and 0.05 <= minutes <= MAX_MINUTES):
        raise ValueError(f"--minutes={minutes:g} is outside [0.05, {MAX_MINUTES:g}]")


def session_plan(seconds: float) -> dict[str, Any]:
    """A progressive plan of about ``seconds`` (at least one cycle of each block): a sinusoid of +-8 deg
    at 0.25 Hz, a convex plan 10 -> 30 deg every 4 s, a sinusoid of +-15 deg at 0.5 Hz, around 20 deg."""
    third = seconds / 3.0
    common = {"repetitions": 1, "speed_limit_deg_s": LIMITS["speed_limit_deg_s"]}
    return {
        "blocks": [
            {"kind": "sinusoid", "center_deg": 20.0, "amplitude_deg": 8.0, "frequency_hz": 0.25,
             "cycles": max(1, round(third * 0.25)), **common},
            {"kind": "convex", "low_deg": 10.0, "high_deg": 30.0, "period_s": 4.0,
             "cycles": max(1, round(third / 4.0)), **common},
            {"kind": "sinusoid", "center_deg": 20.0, "amplitude_deg": 15.0, "frequency_hz": 0.5,
             "cycles": max(1, round(third * 0.5)), **common},
        ],
        "start_deg": None,
    }  # fmt: skip


def classify(status: str | None, trip: dict[str, Any] | None) -> dict[str, Any]:
    """How a session ended, from its ``timing.last_session.status`` and the engine's ``trip`` after it.

    ``completed``; ``stopped_by_safety`` under the trip's cause and safety ID (``sensor_stale (WDG-3)``);
    a stop (``stopped``) or an ``aborted`` run under its status; a run whose end was never seen
    (``status`` None) as ``unknown``. Returns ``outcome``, ``cause`` and ``safety_id``."""
    if status == COMPLETED:
        return {"outcome": COMPLETED, "cause": None, "safety_id": None}
    if status == "stopped_by_safety":
        cause = (trip or {}).get("cause") or "unknown"
        sid = (trip or {}).get("safety_id") or None
        return {"outcome": f"{cause} ({sid})" if sid else cause, "cause": cause, "safety_id": sid}
    if status in ("stopped", "aborted"):
        return {"outcome": status, "cause": status, "safety_id": None}
    return {"outcome": "unknown", "cause": None, "safety_id": None}


def tally(outcomes: list[str]) -> dict[str, int]:
    """Counts by outcome, the most frequent first (completed first among equals)."""
    counts: dict[str, int] = {}
    for o in outcomes:
        counts[o] = counts.get(o, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0] != COMPLETED, kv[0])))


class GapCounter:
    """The outside probe's arithmetic: successive (loop time [s], periods run) readings -> gaps.

    Between two readings the loop's clock advanced ``dt`` while ``dn`` periods ran: ``dt - dn T`` passed
    without a period. A reading taken while the server's snapshot was interrupted may count a period or
    two more than its time shows (its counters are read a moment after its row): the negative difference
    is carried into the next interval, so such a reading never shows as a gap. A gap between two readings
    that both found a session running is a gap *in a session*; the others fall between sessions, where
    the loop hands over to Python (a plan loaded, a session ended) with the arm vented."""

    def __init__(self, period_s: float, budget_s: float = math.inf) -> None:
        self.T = period_s
        self.budget_s = budget_s
        self.last: tuple[float, int, bool] | None = None
        self.carry = 0.0
        self.gaps: list[tuple[float, bool]] = []  # (gap [s], in a session)

    def session_gaps(self) -> list[float]:
        return [g for g, in_session in self.gaps if in_session]

    @property
    def outages(self) -> int:
        return len(self.session_gaps())

    @property
    def over_budget(self) -> int:
        return sum(1 for g in self.session_gaps() if g > self.budget_s)

    @property
    def longest_s(self) -> float:
        return max(self.session_gaps(), default=0.0)

    def add(self, t_s: float, periods: int, in_session: bool = True) -> float:
        """One reading; the gap it closed [s] (0: none)."""
        last, self.last = self.last, (t_s, periods, in_session)
        if last is None or periods < last[1] or t_s < last[0]:  # first, or the statistics were reset
            self.carry = 0.0
            return 0.0
        lost = (t_s - last[0]) - (periods - last[1]) * self.T + self.carry
        if lost < 0.0:
            self.carry = lost
            return 0.0
        self.carry = 0.0
        if lost < 0.5 * self.T:
            return 0.0
        gap = lost + self.T  # the engine's outage: from the start of the last period that ran
        self.gaps.append((gap, in_session and last[2]))
        return gap


class Probe:
    """A thread polling ``GET /api/engine`` on a keep-alive connection of its own (stdlib http.client)
    and feeding :class:`GapCounter` from the loop's own figures (its clock and its period count)."""

    def __init__(self, port: int, period_s: float, headers: dict[str, str] | None = None) -> None:
        self.port = port
        self.headers = dict(headers or {})  # a clinician's login on a clinical server
        self.gaps = GapCounter(period_s)
        self.link_ages_ms: list[float] = []  # the device's data age at each poll in a session (udp)
        self.polls = 0
        self.errors = 0
        self.intervals: list[float] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="rehab-bench-probe", daemon=True)

    def _run(self) -> None:
        import http.client

        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10.0)
        prev = None
        while not self._stop.is_set():
            try:
                conn.request("GET", "/api/engine", headers=self.headers)
                snap = json.loads(conn.getresponse().read())
            except (OSError, http.client.HTTPException, ValueError):
                self.errors += 1
                conn.close()
                self._stop.wait(0.05)
                continue
            now = time.monotonic()
            if prev is not None:
                self.intervals.append(now - prev)
            prev = now
            t_s = (snap.get("last_sample") or {}).get("t_s")
            periods = (snap.get("timing") or {}).get("periods")
            in_session = snap.get("state") in ("running", "paused")
            if isinstance(t_s, int | float) and isinstance(periods, int):
                self.gaps.add(float(t_s), periods, in_session)
                self.polls += 1
            age = (snap.get("device_link") or {}).get("data_age_ms")
            if in_session and isinstance(age, int | float):
                self.link_ages_ms.append(float(age))
            self._stop.wait(0.002)
        conn.close()

    def start(self) -> None:
        self._t.start()

    def stop(self) -> None:
        self._stop.set()
        self._t.join(15.0)

    def figures(self) -> dict[str, Any]:
        g = self.gaps
        return {
            "probe_outages": g.outages,
            "probe_outages_over_budget": g.over_budget,
            "probe_longest_gap_ms": round(g.longest_s * 1e3, 3),
            "probe_gaps_between_sessions": len(g.gaps) - g.outages,
            "probe_polls": self.polls,
            "probe_errors": self.errors,
            "probe_poll_p50_ms": round(float(np.percentile(self.intervals, 50)) * 1e3, 2)
            if self.intervals
            else None,
            "probe_poll_p99_ms": round(float(np.percentile(self.intervals, 99)) * 1e3, 2)
            if self.intervals
            else None,
        }


def run(
    runs: int,
    minutes: float,
    json_path: str | None,
    *,
    arm: str = "sim",
    rps: float = 600.0,
    progress: bool = True,
    emulator_args: tuple[str, ...] = (),
) -> dict[str, Any]:
    """``runs`` sessions of ``minutes`` on ``arm``: on ``sim`` through the engine-only server's demo
    runs, on ``udp`` through the clinical API of a whole station on a device emulator
    (:mod:`backend.bench_clinic`; ``emulator_args``: the emulator's options). The figures (module doc)."""
    check_options(runs, minutes)
    check_arm(arm)
    clinical = arm == "udp"
    with served(arm, clinical=clinical, emulator_args=emulator_args) as srv, measuring_switch_interval():
        figures = asyncio.run(_sessions(srv, runs, minutes, rps, progress))
        figures.update(srv.describe())
    if srv.emulator_stopped is not None:  # the device's own count, once it stopped
        ev = srv.emulator_stopped
        figures["device_frames"] = {
            k: ev.get(k) for k in ("rx_ok", "rx_stale", "rx_lost", "tx", "watchdog_vents")
        }
    print_table(figures)
    if json_path:
        with open(json_path, "w") as f:
            json.dump(figures, f, indent=2)
    return figures


async def _sessions(srv: Any, runs: int, minutes: float, rps: float, progress: bool) -> dict[str, Any]:
    import httpx
    from tqdm import tqdm

    from control_core.trajectories import sequence_from_dict

    port, vport = srv.port, srv.vport
    plan = session_plan(minutes * 60.0)
    seconds = float(sequence_from_dict(plan).duration_s)  # at least one cycle of each block: a bit longer
    async with httpx.AsyncClient(
        base_url=f"http://127.0.0.1:{port}", timeout=10.0, limits=httpx.Limits(max_connections=16)
    ) as c:
        clinic = None
        if srv.clinical:
            from backend.bench_clinic import Clinic

            clinic = Clinic(c, srv.server, srv.log_path)
            await clinic.wait_up()
            await clinic.set_up(srv.admin_password)
            await clinic.wait_for_device()
            await clinic.add_patient_and_plan(plan, LIMITS)
        else:
            await wait_up(c)
        headers = clinic.headers if clinic is not None else {}
        first = (await c.get("/api/engine")).json()
        period_s = 1.0 / float(first.get("rate_hz") or 1000.0)
        load = Load(port, vport, rps, headers=headers)
        load.start()
        probe: Probe | None = None
        results: list[dict[str, Any]] = []
        bar = tqdm(
            total=round(runs * seconds),
            unit="s",
            desc="sessions",
            file=sys.stderr,
            disable=not progress,
            dynamic_ncols=True,
        )
        try:
            await asyncio.sleep(1.0)
            await c.post("/api/engine/reset-stats")
            await asyncio.sleep(0.05)
            counters0 = (await c.get("/api/engine")).json().get("counters") or {}
            probe = Probe(port, period_s, headers)  # the budget is the plan's, known once it is loaded
            probe.start()
            req0, t0 = load.counts["requests"], time.monotonic()
            budget_s = None
            for i in range(runs):
                if clinic is not None:
                    run_id, duration = await clinic.start()
                else:
                    run_id = f"bench-session-{i}"
                    r = await c.post(
                        "/api/engine/demo-run", json={"plan": plan, "limits": LIMITS, "run_id": run_id}
                    )
                    if r.status_code != 202:
                        raise BenchError(f"the engine refused the session's plan: {r.text}")
                    duration = float(r.json().get("duration_s") or seconds)
                await _wait_state(c, "running", 10.0, raise_=False)
                if budget_s is None:
                    s = (await c.get("/api/engine")).json()
                    budget_ms = ((s.get("timing") or {}).get("outage_budget") or {}).get("budget_ms")
                    if budget_ms:
                        budget_s = probe.gaps.budget_s = float(budget_ms) * 1e-3
                started = time.monotonic()
                shown = 0  # whole seconds shown on the bar for this session
                give_up = started + duration + 60.0
                end = None
                while time.monotonic() < give_up:
                    await asyncio.sleep(0.25)
                    s = (await c.get("/api/engine")).json()
                    ls = (s.get("timing") or {}).get("last_session") or {}
                    if ls.get("run_id") == run_id:
                        end = (ls, s.get("trip"))
                        break
                    ran = min(time.monotonic() - started, seconds)
                    bar.update(int(ran) - shown)
                    shown = int(ran)
                bar.update(max(0, round(seconds) - shown))
                ls, trip = end if end is not None else ({}, None)
                outcome = classify(ls.get("status"), trip)
                results.append(
                    {
                        "run_id": run_id,
                        **outcome,
                        "duration_s": round(time.monotonic() - started, 1),
                        "plan_s": round(duration, 1),
                        "lateness_p99_us": ls.get("lateness_p99_us"),
                        "outages": ls.get("outages"),
                        "longest_outage_ms": ls.get("longest_outage_ms"),
                        "trip": trip if outcome["safety_id"] else None,
                    }
                )
                bar.set_postfix_str(
                    f"{sum(r['outcome'] == COMPLETED for r in results)}/{len(results)} completed"
                )
                if end is None:  # it never ended in time: stop it, and say so
                    await c.post("/api/engine/stop")
                if clinic is not None:  # the run as the station recorded it, and its alarms
                    rec = await clinic.record(run_id)
                    results[-1].update(
                        {
                            "run_status": rec.get("status"),
                            "samples": rec.get("samples"),
                            "samples_lost": rec.get("samples_lost"),
                            "telemetry_complete": rec.get("telemetry_complete"),
                            "rmse_deg": rec.get("rmse_deg"),
                            "stop_cause": (rec.get("fault_record") or {}).get("cause"),
                            "alarms": await clinic.alarms(run_id),
                        }
                    )
                await _recover(c)
            final = (await c.get("/api/engine")).json()
            t1 = time.monotonic()
        finally:
            bar.close()
            if probe is not None:
                probe.stop()
            await load.stop()
    window = final.get("timing") or {}
    counts = tally([r["outcome"] for r in results])
    figures: dict[str, Any] = {
        "runs_asked": runs,
        "minutes": minutes,
        "runs": results,
        "outcomes": counts,
        "completed": counts.get(COMPLETED, 0),
        "engine_outages": sum(r["outages"] or 0 for r in results),
        "engine_longest_outage_ms": max((r["longest_outage_ms"] or 0.0 for r in results), default=None),
        "engine_outages_window": window.get("outages"),
        "engine_outages_over_budget": sum(1 for r in results if r["cause"] == "loop_outage"),
        **(probe.figures() if probe is not None else {}),
        "outage_budget_ms": round(budget_s * 1e3, 3) if budget_s else None,
        "lateness_p50_us": window.get("lateness_p50_us"),
        "lateness_p99_us": window.get("lateness_p99_us"),
        "lateness_max_us": window.get("lateness_max_us"),
        "missed_periods": window.get("missed_periods"),
        "api_rps": round((load.counts["requests"] - req0) / max(1e-9, t1 - t0), 1),
        "api_errors": load.counts["errors"],
        "loop_mode": (final.get("loop") or {}).get("loop_mode"),
        "realtime_policy": (final.get("loop") or {}).get("policy"),
        "driven_through": "clinical API" if clinic is not None else "engine demo runs",
    }
    if clinic is not None and probe is not None:
        from backend.bench_clinic import link_figures

        figures["alarms"] = sum(len(r.get("alarms") or []) for r in results)
        figures.update(link_figures(counters0, final.get("counters") or {}, probe.link_ages_ms))
        figures["device"] = (final.get("device_link") or {}).get("device")
    return figures


def print_table(fig: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=110, markup=False, highlight=False)
    clinical = fig.get("driven_through") == "clinical API"
    runs = Table(
        title=f"{len(fig['runs'])} sessions of {fig['minutes']:g} min on {fig.get('arm')}"
        + (" (through the clinical API)" if clinical else "")
    )
    cols = ["run", "ended", "lasted [s]", "lateness p99 [us]", "outages", "longest [ms]"]
    if clinical:
        cols += ["stored as", "samples", "alarms"]
    for col in cols:
        runs.add_column(col)
    for r in fig["runs"]:
        row = [
            r["run_id"],
            r["outcome"],
            f"{r['duration_s']:g}",
            _fmt(r["lateness_p99_us"]),
            _fmt(r["outages"]),
            _fmt(r["longest_outage_ms"]),
        ]
        if clinical:
            alarms = r.get("alarms") or []
            row += [
                _fmt(r.get("run_status")),
                _fmt(r.get("samples")),
                ", ".join(str(a.get("cause_code")) for a in alarms) if alarms else "none",
            ]
        runs.add_row(*row)
    console.print(runs)
    summary = Table(title="summary", show_header=False)
    summary.add_column("figure")
    summary.add_column("value")
    for k, v in fig["outcomes"].items():
        summary.add_row(f"ended: {k}", str(v))
    rows = [
        ("outages in sessions: engine (WDG-1) / outside probe",
         f"{fig.get('engine_outages')} / {fig.get('probe_outages')}"),
        ("longest outage in sessions [ms]: engine / probe",
         f"{_fmt(fig.get('engine_longest_outage_ms'))} / {_fmt(fig.get('probe_longest_gap_ms'))}"),
        ("over the budget: engine trips / probe",
         f"{fig.get('engine_outages_over_budget')} / {fig.get('probe_outages_over_budget')}"),
        ("outage budget [ms]", fig.get("outage_budget_ms")),
        ("probe polls (interval p50 / p99 [ms])",
         f"{fig.get('probe_polls')} ({fig.get('probe_poll_p50_ms')} / {fig.get('probe_poll_p99_ms')})"),
        ("lateness p50 / p99 / max [us]",
         f"{_fmt(fig.get('lateness_p50_us'))} / {_fmt(fig.get('lateness_p99_us'))} / {_fmt(fig.get('lateness_max_us'))}"),
        ("API load served [requests/s]", fig.get("api_rps")),
        ("loop", f"{fig.get('loop_mode')}, {fig.get('realtime_policy')}"),
    ]  # fmt: skip
    if clinical:
        rows += [
            ("device link: frames sent / received / missing / stale",
             f"{_fmt(fig.get('link_frames_sent'))} / {_fmt(fig.get('link_frames_received'))} / "
             f"{_fmt(fig.get('link_frames_missing'))} / {_fmt(fig.get('link_frames_stale'))}"),
            ("device link: measurements lost [%]", _fmt(fig.get("link_loss_pct"))),
            ("device link: data age p50 / p99 / max [ms]",
             f"{_fmt(fig.get('link_age_p50_ms'))} / {_fmt(fig.get('link_age_p99_ms'))} / {_fmt(fig.get('link_age_max_ms'))}"),
            ("alarms in the sessions", fig.get("alarms")),
        ]  # fmt: skip
    for name, value in rows:
        summary.add_row(name, str(value))
    console.print(summary)
    if fig.get("probe_gaps_between_sessions"):
        console.print(
            f"gaps the probe saw between sessions: {fig['probe_gaps_between_sessions']} (the loop's "
            "hand-overs with the arm vented, no outages)"
        )


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)
