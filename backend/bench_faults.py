"""``rehab bench faults --runs K [--arm sim|udp] [--json FILE]``: each fault the engine guards against,
injected ``K`` times into a running session of the live engine (real time, this process), and whether
it tripped with the right cause within its bound.

On the simulated arm (:data:`SIM_FAULTS`): a frozen sensor (the same reading again and again, its age
growing: WDG-3), a pressure reading above the patient's cap (LIM-1), a loop stall past the outage budget
(``InjectStall``: WDG-1). On the networked device, a ``rehab device-emulator`` child process on loopback
(:data:`UDP_FAULTS`): the link lost (the emulator stopped with SIGSTOP: WDG-3), a constant link delay
beyond the data-age bound (an emulator started with ``--latency-ms``: WDG-3), the device's own vent (its
hardware e-stop, SIGUSR1: WDG-2) and the loop stall. Each injection's *detection time* runs from the
fault's onset to the trip (the engine's ``S_TRIP_NS``, CLOCK_MONOTONIC like every onset here); its
*bound* is the engine's own for that fault (:func:`bound_ms`). A trip with another cause, or none within
2 s, counts as not detected.

``--arm udp`` also measures the link's recovery (:data:`RESTARTS`): the time until the station runs a
session again after the emulator restarts and after the host restarts, and the emulator's watchdog
(WDG-2, 50 ms, the target <= 55 ms) after a host process is killed (SIGKILL, no release).

Figures (JSON keys): ``faults`` (by kind: ``expected``, ``bound_ms``, ``tripped_within_bound``,
``runs``, ``detection_ms`` (each), ``detection_ms_max``, ``causes`` (counts)), ``restarts`` (by kind:
``ms`` (each), ``max_ms``, ``target_ms``), ``arm``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

from backend.arms.base import ArmReading
from backend.arms.simulated import SimulatedArm

SIM_FAULTS = ("sensor_freeze", "pressure_overshoot", "loop_stall")
UDP_FAULTS = ("link_loss", "link_delay", "device_vent", "loop_stall")
#: the trip each fault must cause: (cause, safety ID)
EXPECTED = {
    "sensor_freeze": ("sensor_stale", "WDG-3"),
    "pressure_overshoot": ("pressure_out_of_range", "LIM-1"),
    "loop_stall": ("loop_outage", "WDG-1"),
    "link_loss": ("sensor_stale", "WDG-3"),
    "link_delay": ("sensor_stale", "WDG-3"),
    "device_vent": ("device_vented", "WDG-2"),
}
RESTARTS = ("emulator_restart", "host_restart", "host_killed_watchdog", "host_killed_restart")
#: targets of the recovery figures [ms]: the station works again within 1 s (docs/device-protocol.md),
#: the emulator vents within 55 ms of a dead host (50 ms watchdog + a period and scheduling)
RESTART_TARGET_MS = {
    "emulator_restart": 1000.0,
    "host_restart": 1000.0,
    "host_killed_watchdog": 55.0,
    "host_killed_restart": 1000.0,
}
MAX_RUNS = 1000
TRIP_TIMEOUT_S = 2.0
#: the stall injected: this much past the outage budget [ms]
STALL_OVER_BUDGET_MS = 3.0
#: the link delay injected: this much past the data-age bound [ms]
DELAY_OVER_BOUND_MS = 5.0

HOST_SNIPPET = """
import sys, time
from backend.arms.network import DeviceClaimed, NetworkArm

arm = NetworkArm("127.0.0.1", int(sys.argv[1]))
end = time.monotonic() + 5.0
while True:  # the previous host's release may still be on its way
    try:
        arm.open()
        break
    except DeviceClaimed:
        if time.monotonic() > end:
            raise
        time.sleep(0.02)
while arm.claim != "held":
    arm.vent()
    arm.read()
    time.sleep(0.005)
for _ in range(5):  # a new holder's VENT frame opens the valves to its commands
    arm.vent()
    arm.read()
    time.sleep(0.002)
print("ready", flush=True)
while True:
    arm.command(1.5, 1.5)
    arm.read()
    time.sleep(0.001)
"""


def check_runs(runs: int) -> None:
    if not 1 <= runs <= MAX_RUNS:
        raise ValueError(f"--runs={runs} is outside [1, {MAX_RUNS}]")


def bound_ms(fault: str, period_ms: float, stale_periods: int, budget_ms: float) -> float:
    """The engine's bound on a fault's detection, from its onset [ms].

    - a frozen sensor, a lost link: the data's age passes ``stale_periods`` periods (WDG-3), checked
      every period: at most one period more;
    - a pressure reading above the cap, the device's vent flag: in the period that reads it (LIM-1,
      WDG-2), the flag a device period and a period of the link later: 1 T and 3 T;
    - a link delay beyond the bound: the data is too old when the plan loads (WDG-3 applies armed on), so
      in the first period with the plan loaded (counted from that period's start, that period included:
      T; the loading itself, a hand-over in Python with the arm vented, is not part of it): 2 T;
    - a stall: the first period after it, which runs at most ``budget + STALL_OVER_BUDGET_MS`` plus two
      periods after the stall was submitted (WDG-1)."""
    if fault in ("sensor_freeze", "link_loss"):
        return (stale_periods + 1) * period_ms
    if fault == "pressure_overshoot":
        return period_ms
    if fault == "device_vent":
        return 3 * period_ms
    if fault == "link_delay":
        return 2 * period_ms
    if fault == "loop_stall":
        return budget_ms + STALL_OVER_BUDGET_MS + 2 * period_ms
    raise ValueError(f"unknown fault {fault!r}")


class FaultArm(SimulatedArm):
    """The simulated arm on the Python driver, with a sensor fault switched on from another thread:
    ``freeze`` (the reading at the onset again and again, its age growing) or ``overshoot`` (the first
    muscle's pressure reads ``overshoot_bar``). ``onset_ns``: the first read the fault changed."""

    name = "sim"
    supports_compiled_loop = False

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.fault: str | None = None
        self.overshoot_bar = 0.0
        self.onset_ns: int | None = None
        self._frozen: ArmReading | None = None

    def inject(self, fault: str | None, overshoot_bar: float = 0.0) -> None:
        self.overshoot_bar = overshoot_bar
        self.onset_ns = None
        self._frozen = None
        self.fault = fault

    def read(self) -> ArmReading:
        r = super().read()
        fault = self.fault
        if fault is None:
            return r
        now = time.monotonic_ns()
        if self.onset_ns is None or self._frozen is None:
            self._frozen, self.onset_ns = r, now
        if fault == "freeze":
            f = self._frozen
            return dataclasses.replace(f, age_s=f.age_s + (now - self.onset_ns) * 1e-9)
        return dataclasses.replace(r, p1_bar=self.overshoot_bar)


def _wait(pred: Callable[[], Any], timeout_s: float, step_s: float = 0.002) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v or time.monotonic() >= deadline:
            return v
        time.sleep(step_s)


def _plan() -> Any:
    from control_core.trajectories import Hold, Sequence

    return Sequence((Hold(angle_deg=20.0, duration_s=60.0, speed_limit_deg_s=60.0),))


def _limits() -> Any:
    from backend.bench_loop import LIMITS
    from backend.engine.types import PatientLimits

    return PatientLimits(
        LIMITS["theta_min_deg"], LIMITS["theta_max_deg"], LIMITS["speed_limit_deg_s"], LIMITS["p_max_bar"]
    )


def _engine(arm_factory: Callable[[], Any], arm_spec: str = "sim") -> Any:
    from backend.engine.engine import Engine
    from backend.settings import load_settings

    settings = load_settings(arm=arm_spec, viser_port=0)
    return Engine(settings, arm_factory, heartbeat_required=False)


class _Session:
    """Start sessions on an engine and read its trip."""

    def __init__(self, eng: Any) -> None:
        self.eng = eng
        self.n = 0

    def start(self, timeout_s: float = 5.0) -> bool:
        from backend.engine.commands import LoadPlan, Start

        self.n += 1
        self.eng.submit(LoadPlan(f"bench-fault-{self.n}", _plan(), _limits()))
        self.eng.submit(Start())
        state = _wait(lambda: (st := self.eng.snapshot().state) in ("running", "fault") and st, timeout_s)
        return state == "running"

    def limits(self) -> tuple[float, int, float]:
        """The running session's period [ms], stale bound [periods] and outage budget [ms]."""
        from backend.engine.layout import L_OUTAGE_NS, L_STALE_PERIODS

        host = self.eng.host
        return 1e3 / host.rate_hz, int(host.L[L_STALE_PERIODS]), float(host.L[L_OUTAGE_NS]) * 1e-6

    def tripped(self, timeout_s: float = TRIP_TIMEOUT_S) -> tuple[dict[str, Any] | None, int]:
        """The trip (cause, safety ID) once the engine is in fault, and its time [ns]; (None, 0) if none."""
        from backend.engine.layout import S_TRIP_NS

        snap = _wait(lambda: (s := self.eng.snapshot()).state == "fault" and s, timeout_s)
        if not snap:
            return None, 0
        return snap.trip, int(self.eng.host.S[S_TRIP_NS])

    def recover(self, timeout_s: float = 5.0) -> None:
        from backend.engine.commands import Rearm, Stop

        state = self.eng.snapshot().state
        if state == "fault":
            self.eng.submit(Rearm(user="bench"))
        elif state in ("running", "paused", "armed"):
            self.eng.submit(Stop(reason="other"))
        _wait(lambda: self.eng.snapshot().state == "idle", timeout_s)


#: the cause counted when a session did not reach running within its start's wait: no fault was injected
NOT_STARTED = "session not started: nothing injected"


def _record(
    out: dict[str, Any],
    trip: dict[str, Any] | None,
    detection_ms: float | None,
    bound: float,
    none: str = "no trip",
) -> None:
    """Count one injection: its trip's cause (``none`` when there was no trip) and whether it came within
    ``bound``."""
    cause = f"{trip['cause']} ({trip['safety_id']})" if trip else none
    out["causes"][cause] = out["causes"].get(cause, 0) + 1
    out["runs"] += 1
    if detection_ms is not None:
        out["detection_ms"].append(round(detection_ms, 3))
    exp = out["expected"]
    if (
        trip
        and f"{trip['cause']} ({trip['safety_id']})" == exp
        and detection_ms is not None
        and detection_ms <= bound
    ):
        out["tripped_within_bound"] += 1
    out["bound_ms"] = round(bound, 3)


def _new(fault: str) -> dict[str, Any]:
    cause, sid = EXPECTED[fault]
    return {
        "expected": f"{cause} ({sid})",
        "bound_ms": None,
        "tripped_within_bound": 0,
        "runs": 0,
        "detection_ms": [],
        "causes": {},
    }


def _inject_sim(fault: str, k: int, tick: Callable[[], None]) -> dict[str, Any]:
    from backend.engine.commands import InjectStall

    out = _new(fault)
    if fault == "loop_stall":
        arm: Any = SimulatedArm()  # the compiled driver, as a station runs
    else:
        arm = FaultArm()
    eng = _engine(lambda: arm)
    with eng:
        ses = _Session(eng)
        for _ in range(k):
            if not ses.start():
                _record(out, None, None, math.inf, NOT_STARTED)
                ses.recover()
                tick()
                continue
            time.sleep(0.2)  # a steady session, not its first periods
            period_ms, stale, budget_ms = ses.limits()
            bound = bound_ms(fault, period_ms, stale, budget_ms)
            if fault == "loop_stall":
                onset = time.monotonic_ns()
                eng.submit(InjectStall(ms=budget_ms + STALL_OVER_BUDGET_MS))
            elif fault == "sensor_freeze":
                arm.inject("freeze")
            else:
                from backend.engine.layout import L_P_HW_CAP, L_PMAX

                cap = min(float(eng.host.L[L_PMAX]), float(eng.host.L[L_P_HW_CAP]))
                arm.inject("overshoot", overshoot_bar=cap + 0.5)  # above cap + 0.3, below implausible
            trip, t_trip = ses.tripped()
            if fault != "loop_stall":
                onset = arm.onset_ns or 0
                arm.inject(None)
            # the trip's time is its period's start, the onset a moment later in that period's read: a
            # trip in the period that first read the fault counts as 0
            det = max(0.0, (t_trip - onset) * 1e-6) if trip and onset else None
            _record(out, trip, det, bound)
            ses.recover()
            tick()
    return out


def first_loaded_period_ns(host: Any, after_ns: int) -> int | None:
    """CLOCK_MONOTONIC start [ns] of the first period after ``after_ns`` whose telemetry row shows the
    engine no longer idle (a plan loaded: armed, or tripped in that very period), from the loop's ring."""
    from backend.engine.layout import IDLE, S_T0_NS

    tail = host.ring_tail(2.0)
    t0 = float(host.S[S_T0_NS])
    t_after = (after_ns - t0) * 1e-9
    for t_s, state in zip(tail["t_s"], tail["state"], strict=True):
        if t_s >= t_after and int(state) != IDLE:
            return int(t0 + t_s * 1e9)
    return None


def _fresh(eng: Any) -> bool:
    link = eng.snapshot().device_link
    return (
        bool(link)
        and link.get("claim") == "held"
        and link.get("data_age_ms") is not None
        and (link["data_age_ms"] < 5.0)
    )


def _udp_engine(port: int) -> Any:
    from backend.arms.network import NetworkArm

    return _engine(lambda: NetworkArm("127.0.0.1", port), f"udp://127.0.0.1:{port}")


def _inject_udp(fault: str, k: int, tick: Callable[[], None]) -> dict[str, Any]:
    from backend.bench_device import EmulatorProcess
    from backend.engine.commands import InjectStall, LoadPlan
    from backend.engine.layout import L_STALE_PERIODS

    out = _new(fault)
    extra: tuple[str, ...] = ()
    if fault == "link_delay":  # the bound is known from the arm: 3 T + the link's 2 T, see below
        from backend.arms.network import NetworkArm

        probe_arm = NetworkArm("127.0.0.1", 1)
        allowance_ms = probe_arm.age_allowance_s * 1e3
        extra = ("--latency-ms", f"{allowance_ms + 3.0 + DELAY_OVER_BOUND_MS:g}")
    with EmulatorProcess(*extra) as emu:
        eng = _udp_engine(emu.port)
        with eng:
            ses = _Session(eng)
            if fault != "link_delay" and not _wait(lambda: _fresh(eng), 5.0):
                raise RuntimeError("the engine did not get fresh data from the device emulator in 5 s")
            for _ in range(k):
                if fault == "link_delay":
                    _wait(lambda: eng.snapshot().state == "idle", 5.0)
                    period_ms = 1e3 / eng.rate_hz
                    onset = time.monotonic_ns()
                    ses.n += 1
                    eng.submit(LoadPlan(f"bench-fault-{ses.n}", _plan(), _limits()))
                    trip, t_trip = ses.tripped()
                    bound = bound_ms(fault, period_ms, int(eng.host.L[L_STALE_PERIODS]), 0.0)
                    det = None
                    if trip:  # from the first period with the plan loaded (the check applies armed on)
                        first = first_loaded_period_ns(eng.host, onset)
                        det = (t_trip - first) * 1e-6 + period_ms if first else None
                    _record(out, trip, det, bound)
                    ses.recover()
                    tick()
                    continue
                if not ses.start():
                    _record(out, None, None, math.inf, NOT_STARTED)
                    ses.recover()
                    tick()
                    continue
                time.sleep(0.2)
                period_ms, stale, budget_ms = ses.limits()
                bound = bound_ms(fault, period_ms, stale, budget_ms)
                emu.drain()
                onset = time.monotonic_ns()
                if fault == "loop_stall":
                    eng.submit(InjectStall(ms=budget_ms + STALL_OVER_BUDGET_MS))
                elif fault == "link_loss":
                    emu.signal(signal.SIGSTOP)
                else:  # device_vent: the board's e-stop; its onset is when the board vented
                    emu.signal(signal.SIGUSR1)
                trip, t_trip = ses.tripped()
                if fault == "link_loss":
                    emu.signal(signal.SIGCONT)
                if fault == "device_vent":
                    with contextlib.suppress(TimeoutError):
                        onset = int(emu.wait_event("hardware_estop", 2.0)["t"] * 1e9)
                _record(out, trip, (t_trip - onset) * 1e-6 if trip else None, bound)
                ses.recover()
                _wait(lambda: _fresh(eng), 5.0)
                tick()
    return out


def _start_within(eng: Any, ses: _Session, timeout_s: float) -> tuple[bool, str]:
    """Fresh data, then a session running, tried again after a trip until ``timeout_s``: (ran, the trips
    before it, e.g. ``speed_above_limit (LIM-3) x2``: an arm still falling after its device vented)."""
    deadline = time.monotonic() + timeout_s
    trips: dict[str, int] = {}
    while time.monotonic() < deadline:
        if _wait(lambda: _fresh(eng), max(0.0, deadline - time.monotonic())) and ses.start(
            max(0.1, min(5.0, deadline - time.monotonic()))
        ):
            break
        trip = eng.snapshot().trip
        name = f"{trip['cause']} ({trip['safety_id']})" if trip else "not running"
        trips[name] = trips.get(name, 0) + 1
        ses.recover()
    else:
        return False, ", ".join(f"{k} x{n}" for k, n in trips.items()) or "no fresh data"
    return True, ", ".join(f"{k} x{n}" for k, n in trips.items())


def _restart_round(
    port: int, emu: Any, res: dict[str, list[float]], missed: list[str], settled: list[str]
) -> Any:
    """One round of the recovery figures; the emulator now running (a new one after its restart)."""
    from backend.bench_device import EmulatorProcess

    # the emulator restarts (on the same port), the engine running on
    eng = _udp_engine(port)
    with eng:
        _wait(lambda: _fresh(eng), 5.0)
        ses = _Session(eng)
        epoch = eng.snapshot().device_link["device_epoch"]
        emu.close()
        emu = EmulatorProcess(port=port)
        t0 = time.monotonic()
        ok = _wait(lambda: _fresh(eng) and eng.snapshot().device_link["device_epoch"] != epoch, 5.0)
        ses.recover()
        if ok and ses.start():
            res["emulator_restart"].append(round((time.monotonic() - t0) * 1e3, 1))
        else:
            missed.append("emulator_restart: no session ran within 5 s")
        ses.recover()
    # the host restarts: this engine stopped (it releases the device), a new one started
    t0 = time.monotonic()
    eng = _udp_engine(port)
    with eng:
        ses = _Session(eng)
        if _wait(lambda: _fresh(eng), 5.0) and ses.start():
            res["host_restart"].append(round((time.monotonic() - t0) * 1e3, 1))
        else:
            missed.append("host_restart: no session ran within 5 s")
        ses.recover()
    # a host process killed (no release): the emulator's watchdog, then a new host
    emu.drain()
    host = subprocess.Popen(
        [sys.executable, "-c", HOST_SNIPPET, str(port)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert host.stdout is not None
        if host.stdout.readline().strip() != "ready":
            missed.append("host_killed: the host process did not get the device")
            return emu
        try:
            emu.wait_event("valves_enabled", 5.0)
        except TimeoutError:
            missed.append("host_killed: the host process's valves were never enabled")
            return emu
        time.sleep(0.2)  # the host drives the device for a while
        emu.drain()
        t_kill = time.monotonic()  # CLOCK_MONOTONIC, the emulator's clock too
        host.send_signal(signal.SIGKILL)
        host.wait(5)
        try:
            ev = emu.wait_event("watchdog_vent", 2.0)
        except TimeoutError:
            missed.append("host_killed: no watchdog vent within 2 s")
            return emu
        res["host_killed_watchdog"].append(round((ev["t"] - t_kill) * 1e3, 1))
        eng = _udp_engine(port)
        with eng:
            ses = _Session(eng)
            ok, refused = _start_within(eng, ses, 5.0)
            if ok:
                res["host_killed_restart"].append(round((time.monotonic() - t_kill) * 1e3, 1))
                if refused:
                    settled.append(refused)
            else:
                missed.append(f"host_killed_restart: the new host ran no session within 5 s ({refused})")
            ses.recover()
    finally:
        if host.poll() is None:
            host.kill()
            host.wait(5)
        if host.stdout is not None:
            host.stdout.close()
    return emu


def _restarts(k: int, tick: Callable[[], None]) -> tuple[dict[str, Any], list[str]]:
    # the notes: figures not measured, and sessions refused before the arm came to rest
    """The link's recovery on the networked device, ``k`` times each (see the module's text)."""
    from backend.bench_device import EmulatorProcess

    res: dict[str, list[float]] = {name: [] for name in RESTARTS}
    missed: list[str] = []
    settled: list[str] = []  # sessions that ran only after the arm came to rest (the trips before them)
    emu = EmulatorProcess()
    try:
        port = emu.port
        for _ in range(k):
            emu = _restart_round(port, emu, res, missed, settled)
            tick()
    finally:
        emu.close()
    return {
        name: {
            "ms": v,
            "max_ms": max(v) if v else None,
            "runs": k,
            "target_ms": RESTART_TARGET_MS[name],
            "within_target": sum(1 for x in v if x <= RESTART_TARGET_MS[name]),
        }
        for name, v in res.items()
    }, missed + [f"host_killed_restart: ran after {s}" for s in settled]


def run(runs: int, json_path: str | None, *, arm: str = "sim", progress: bool = True) -> dict[str, Any]:
    from tqdm import tqdm

    from backend.bench_loop import check_arm
    from backend.warmup import compile_kernels

    check_runs(runs)
    check_arm(arm)
    compile_kernels()
    kinds = SIM_FAULTS if arm == "sim" else UDP_FAULTS
    steps = runs * len(kinds) + (runs if arm == "udp" else 0)
    figures: dict[str, Any] = {"arm": arm, "runs": runs, "faults": {}, "restarts": {}}
    from backend.bench_device import sigterm_as_interrupt

    with (
        sigterm_as_interrupt(),
        tqdm(total=steps, desc="faults", unit="run", file=sys.stderr, disable=not progress) as bar,
    ):
        for fault in kinds:
            bar.set_postfix_str(fault)
            inject = _inject_sim if arm == "sim" else _inject_udp
            figures["faults"][fault] = inject(fault, runs, lambda: bar.update(1))
        if arm == "udp":
            bar.set_postfix_str("restarts")
            figures["restarts"], figures["restarts_missed"] = _restarts(runs, lambda: bar.update(1))
    for f in figures["faults"].values():
        f["detection_ms_max"] = max(f["detection_ms"]) if f["detection_ms"] else None
    print_table(figures)
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(figures, fh, indent=2)
    return figures


def print_table(fig: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=140, markup=False, highlight=False)
    t = Table(title=f"faults injected on the {fig['arm']} arm, {fig['runs']} times each")
    for col in ("fault", "expected trip", "within bound", "detected ms, median / max", "bound ms", "trips"):
        t.add_column(col)
    for name, f in fig["faults"].items():
        det = f["detection_ms"]
        med = f"{statistics.median(det):.2f}" if det else "-"
        mx = f"{max(det):.2f}" if det else "-"
        t.add_row(
            name,
            f["expected"],
            f"{f['tripped_within_bound']} of {f['runs']}",
            f"{med} / {mx}",
            f"{f['bound_ms']:.2f}" if f["bound_ms"] is not None and math.isfinite(f["bound_ms"]) else "-",
            ", ".join(f"{c}: {n}" for c, n in f["causes"].items()),
        )
    console.print(t)
    if fig.get("restarts"):
        r = Table(title="the device link's recovery")
        for col in ("what", "ms (each)", "max ms", "target ms", "within target"):
            r.add_column(col)
        for name, v in fig["restarts"].items():
            r.add_row(
                name.replace("_", " "),
                ", ".join(f"{x:g}" for x in v["ms"]) or "-",
                f"{v['max_ms']:g}" if v["max_ms"] is not None else "-",
                f"{v['target_ms']:g}",
                f"{v['within_target']} of {v['runs']}",
            )
        console.print(r)
        for m in fig.get("restarts_missed") or ():
            console.print(f"note: {m}")
