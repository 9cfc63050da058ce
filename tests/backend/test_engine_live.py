"""The live engine with real threads and sockets: lifecycle, HTTP and WebSocket endpoints, slow consumers,
the networked arm against the emulator process, and live-vs-offline agreement.

These are the few tests that wait on real time: only bounded waits on conditions, no fixed sleeps for
correctness. They run beside other test processes on a shared 2-core VM whose vCPUs stall for several ms
now and then: a stall beyond the runs' outage budget (WDG-1, 3.8 ms at these limits' 200 deg/s) stops a
run, and the test is retried. WDG-1 itself is tested deterministically in test_engine_safety.py and
test_engine_offline.py, and the timing figures come from ``rehab bench loop``.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import threading
import time
import warnings

import numpy as np
import pytest

with warnings.catch_warnings():  # starlette 1.x deprecates its httpx-based TestClient at import
    warnings.filterwarnings("ignore", message="Using `httpx` with")
    from fastapi.testclient import TestClient
from test_engine_network import start_emulator_process, stop_process

from backend.api.engine import origin_allowed
from backend.app import create_app
from backend.arms.network import NetworkArm
from backend.engine import PatientLimits, run_plan_offline
from backend.engine.commands import EStop, LoadPlan, Start
from backend.engine.engine import Engine
from backend.engine.layout import K_PERIODS
from backend.settings import load_settings
from control_core.trajectories import Hold, Sequence, Sinusoid

# real time on a shared 2-core machine: a test that lost the CPU is retried (reported as R), never skipped
pytestmark = pytest.mark.flaky(reruns=2)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout=10.0, every=0.005):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(every)
    return None


def rehab_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("rehab-")]


SHORT = Sequence(
    [Sinusoid(center_deg=15.0, amplitude_deg=10.0, frequency_hz=0.5, cycles=2, speed_limit_deg_s=120.0)]
)
LIMITS = PatientLimits(0.0, 40.0, 200.0, 6.0)  # the energising kick of the sim reaches ~135 deg/s


@pytest.fixture(scope="module")
def client():
    settings = load_settings(viser_port=free_port(), heartbeat_timeout_s=30.0)
    app = create_app(settings, clinical=False)
    with TestClient(app) as c:
        yield c


def snapshot(c) -> dict:
    return c.get("/api/engine").json()


def to_idle(c) -> None:
    s = snapshot(c)
    if s["state"] in ("running", "paused", "armed"):
        c.post("/api/engine/stop")
    if s["state"] == "fault":
        c.post("/api/engine/rearm", json={"user": "test"})
    assert wait_for(lambda: snapshot(c)["state"] == "idle", 5.0)


def test_FLT_1_server_comes_up_vented_and_idle_and_reports_loop_and_viewer(client):
    s = snapshot(client)
    assert s["state"] == "idle" and s["arm"] == "sim" and s["rate_hz"] == 1000
    assert s["last_sample"]["p1_cmd_bar"] == 0.0 and s["last_sample"]["flags"] & 1  # vented
    assert s["loop"]["loop_mode"] == "compiled-nogil" and s["loop"]["policy"] in ("SCHED_FIFO", "SCHED_OTHER")
    assert s["loop"]["self_test"] == "passed"
    assert (s["loop"]["reason"] is None) == s["loop"]["realtime"]
    assert s["viewer"]["host"] == "127.0.0.1" and s["viewer"]["port"] > 0


def test_STOP_2_http_estop_vents_within_two_periods_of_reaching_the_loop(client):
    to_idle(client)
    r = client.post(
        "/api/engine/demo-run", json={"plan": SHORT.to_dict(), "limits": {"speed_limit_deg_s": 200}}
    )
    assert r.status_code == 202, r.text
    assert wait_for(lambda: snapshot(client)["state"] == "running")
    r = client.post("/api/engine/estop", json={"source": "dashboard"})
    assert r.status_code == 202
    s = wait_for(lambda: (x := snapshot(client))["state"] == "fault" and x)
    stop = s["last_stop"]
    assert stop["vented_ns"] - stop["seen_ns"] <= 2 * 1e6  # applied within 2 T of reaching the loop
    assert s["trip"]["cause"] == "estop" and s["last_sample"]["p1_cmd_bar"] == 0.0
    assert stop["vent_after_submit_ms"] < 50.0
    r = client.post("/api/engine/rearm", json={"user": "dr-test"})
    assert r.status_code == 202
    assert wait_for(lambda: snapshot(client)["state"] == "idle")


def test_bad_input_answers_4xx_naming_what_is_wrong(client):
    to_idle(client)
    cases = [
        ({"preset": "nope"}, "preset"),
        ({"preset": "fig17a_trapezoid", "plan": {}}, "plan"),
        ({"plan": {"blocks": [{"kind": "hold"}]}}, "plan"),
        ({"plan": SHORT.to_dict(), "limits": {"p_max_bar": 7.0}}, "p_max_bar"),
        ({"plan": SHORT.to_dict(), "limits": {"theta_max_deg": 20.0}}, "plan"),  # set-points above: refused
        ({"plan": SHORT.to_dict(), "run_id": "x" * 200}, "run_id"),
        ({"plan": SHORT.to_dict(), "limits": {"speed_limit_deg_s": 1e308}}, "speed_limit_deg_s"),
    ]
    for body, field in cases:
        r = client.post("/api/engine/demo-run", json=body)
        assert r.status_code == 422, (body, r.text)
        assert field in json.dumps(r.json()["detail"]), (field, r.text)
    # an e-stop is never refused (STOP-1): an unknown source still stops the arm, recorded as "other"
    r = client.post("/api/engine/estop", json={"source": "nobody"})
    assert r.status_code == 202 and (r.json()["source"], r.json()["source_given"]) == ("other", "nobody")
    assert wait_for(lambda: snapshot(client)["state"] == "fault")
    assert snapshot(client)["trip"]["cause"] == "estop"
    assert client.post("/api/engine/rearm", json={"user": "dr-test"}).status_code == 202
    assert wait_for(lambda: snapshot(client)["state"] == "idle")
    r = client.post("/api/engine/rearm", json={"user": "dr-test"})
    assert r.status_code == 409 and "state" in r.text
    assert client.post("/api/engine/rearm", json={}).status_code == 422
    assert client.post("/api/engine/resume").status_code == 409
    assert client.post("/api/engine/demo-run", content=b"{not json").status_code == 422
    assert snapshot(client)["state"] == "idle"


def test_live_websocket_streams_at_least_50_hz_and_takes_heartbeats(client):
    n = 0
    t0 = time.monotonic()
    with client.websocket_connect("/api/live") as ws:
        ws.send_json({"type": "heartbeat"})
        while time.monotonic() - t0 < 1.0:
            msg = ws.receive_json()
            assert msg["type"] == "samples"
            n += len(msg["samples"])
        last = msg["samples"][-1]
    rate = n / (time.monotonic() - t0)
    assert rate >= 50.0, (
        rate
    )  # the live stream's 50 Hz target; nominal 1/publish_s ≈ 67 Hz on absolute deadlines
    assert {"t_s", "theta_deg", "theta_d_deg", "p1_bar", "p2_bar", "state"} <= set(last)


def test_websocket_origin_is_checked():
    assert origin_allowed(None, "127.0.0.1:8000")
    assert origin_allowed("http://127.0.0.1:8000", "127.0.0.1:8000")
    assert not origin_allowed("http://evil.example", "127.0.0.1:8000")
    assert not origin_allowed("null", "127.0.0.1:8000")


def test_slow_and_stalled_consumers_never_delay_the_loop(client):
    """The loop only writes its ring; the publisher thread fans out with latest-wins queues. A consumer that
    never reads must cost nothing: were it to block the fan-out (or the loop), its 4-deep queue would fill in
    80 ms and the loop would stop. The loop's own rate on a loaded VM is ``rehab bench loop``'s business, so
    the bound is half the nominal rate: far above a blocked loop, far below a slow one (CI saw 940 Hz)."""
    engine = client.app.state.engine
    stalled = engine.live.subscribe(maxlen=4)  # never read
    with client.websocket_connect("/api/live"):  # a client that never reads either
        k0 = engine.host.K[K_PERIODS]
        t0 = time.monotonic()
        assert wait_for(lambda: stalled.dropped > 50, 10.0), stalled.dropped  # ~0.8 s of the 67 Hz stream
        periods = engine.host.K[K_PERIODS] - k0
        elapsed = time.monotonic() - t0
    assert periods >= 0.5 * elapsed * 1000, (periods, elapsed)
    assert len(stalled.q) == 4
    stalled.close()


def test_full_telemetry_queue_drops_chunks_and_never_blocks_the_loop():
    settings = load_settings(viser_port=0, heartbeat_timeout_s=30.0)
    from backend.app import make_arm_factory

    eng = Engine(settings, make_arm_factory(settings), telemetry_maxsize=1, heartbeat_required=False)
    with eng:
        eng.submit(LoadPlan("r-full", SHORT, LIMITS))
        eng.submit(Start())
        assert wait_for(lambda: eng.snapshot().counters["telemetry_dropped_chunks"] >= 1, 6.0), (
            eng.snapshot().trip
        )
        assert eng.snapshot().state == "running"
        eng.submit(EStop())
        threads = list(eng._threads)
    assert len(threads) == 3 and not any(t.is_alive() for t in threads)


def test_WDG_1_a_real_loop_stall_beyond_the_budget_is_measured_and_trips_in_the_therapists_words():
    """The compiled loop on the real clock stalls (``InjectStall``): the outage it records is the stall as
    the loop measured it, and beyond the budget the run stops with the plain-words alarm."""
    from backend.app import make_arm_factory
    from backend.engine.commands import InjectStall

    settings = load_settings(viser_port=0, heartbeat_timeout_s=30.0)
    eng = Engine(settings, make_arm_factory(settings), heartbeat_required=False)
    got = []
    with eng:
        eng.add_session_listener(got.append)
        eng.submit(LoadPlan("stall-1", Sequence([Hold(angle_deg=10.0, duration_s=20.0)]), LIMITS))
        eng.submit(Start())
        assert wait_for(lambda: eng.progress().state == "running", 10.0)
        eng.submit(InjectStall(40.0))
        assert wait_for(lambda: got, 10.0)
        snap = eng.snapshot()
    out = got[0]
    assert out.status == "stopped_by_safety" and out.fault_record.cause == "loop_outage"
    held_ms = out.fault_record.value
    assert 40.5 <= held_ms < 60.0  # the stall and the period before it, as the loop's clock measured them
    assert out.timing_summary["longest_outage_ms"] == pytest.approx(held_ms)
    assert f"paused the control loop for {held_ms:.0f} ms" in out.alarm.message
    assert snap.timing["last_session"]["run_id"] == "stall-1"
    assert snap.timing["last_session"]["longest_outage_ms"] == pytest.approx(held_ms)


def test_lifecycle_start_stop_joins_threads_and_frees_the_ports():
    vport = free_port()
    settings = load_settings(viser_port=vport)
    app = create_app(settings, clinical=False)
    for _ in range(2):  # twice: the second start proves the first freed everything
        before = set(threading.enumerate())
        with TestClient(app) as c:
            assert c.get("/api/engine").json()["viewer"]["port"] == vport
            ours = [t for t in threading.enumerate() if t not in before and t.name.startswith("rehab-")]
            assert {"rehab-loop", "rehab-telemetry", "rehab-notify", "rehab-viewer"} <= {t.name for t in ours}
        assert not any(t.is_alive() for t in ours)
        with socket.socket() as s:
            s.bind(("127.0.0.1", vport))  # the viewer's port is free again


def plan_errors(chunks) -> np.ndarray:
    err = []
    for c in chunks:
        m = c.channels["plan_t_s"] >= 0
        err.append((c.channels["theta_d_deg"] - c.channels["theta_deg"])[m])
    return np.concatenate(err)


def test_live_run_on_the_simulated_arm_matches_the_offline_run():
    """Same plan, live (real time, 1 kHz) and offline (virtual clock): tracking RMSE within 10 % + 0.05 deg.

    They cannot be identical: the live arm has rested for a while (the plant time, hence the sensor noise
    draws, differ) and the live loop's timing jitters; the physics, controller and loop code are the same.
    """
    settings = load_settings(viser_port=0, heartbeat_timeout_s=30.0)
    from backend.app import make_arm_factory

    eng = Engine(settings, make_arm_factory(settings), heartbeat_required=False)
    got = []
    with eng:
        eng.add_session_listener(got.append)
        eng.submit(LoadPlan("live-1", SHORT, LIMITS))
        eng.submit(Start())
        assert wait_for(lambda: got, 15.0)
        chunks = []
        while not eng.telemetry.empty():
            chunks.append(eng.telemetry.get_nowait())
    assert got[0].status == "completed", got[0].fault_record and (
        got[0].fault_record.cause,
        got[0].fault_record.value,
    )
    assert got[0].cmac_weights is not None
    off = run_plan_offline("off-1", SHORT, LIMITS)
    e_live, e_off = plan_errors(chunks), plan_errors(off.chunks)
    # after an outage the reference skips the plan rows of the periods that did not run (WDG-1)
    plan_t = np.concatenate([c.channels["plan_t_s"] for c in chunks])
    plan_t = plan_t[plan_t >= 0]
    skipped = int(np.maximum(np.round(np.diff(plan_t) / 1e-3) - 1, 0).sum())
    assert skipped <= got[0].timing_summary["missed_periods"]
    assert abs(e_live.size + skipped - e_off.size) <= 2, (e_live.size, skipped, e_off.size)
    rms_live, rms_off = np.sqrt(np.mean(e_live**2)), np.sqrt(np.mean(e_off**2))
    assert abs(rms_live - rms_off) <= 0.10 * rms_off + 0.05, (rms_live, rms_off)
    assert abs(np.abs(e_live).max() - np.abs(e_off).max()) <= 0.2 * np.abs(e_off).max() + 0.1
    assert got[0].timing_summary["missed_periods"] == 0 or got[0].timing_summary["lateness_max_us"] > 1000


def test_WDG_3_emulator_killed_mid_session_trips_within_the_freshness_bound():
    emu, port = start_emulator_process()
    try:
        # k = 50 (the maximum): a Python emulator process and a Python-driven loop on a saturated 2-core box
        # stall by 10+ ms now and then; a firmware board would not
        settings = load_settings(arm=f"udp://127.0.0.1:{port}", viser_port=0, sensor_freshness_periods=50)
        eng = Engine(settings, lambda: NetworkArm("127.0.0.1", port), heartbeat_required=False)
        got: list = []
        with eng:
            eng.add_session_listener(got.append)
            assert eng.snapshot().loop["loop_mode"] == "compiled-nogil"  # the link's I/O is compiled too
            assert wait_for(lambda: eng.snapshot().counters.get("arm_rx_ok", 0) > 50, 5.0)
            plan = Sequence([Hold(angle_deg=5.0, duration_s=20.0, speed_limit_deg_s=60.0)])
            eng.submit(LoadPlan("net-1", plan, PatientLimits(-5.0, 40.0, 200.0, 6.0)))
            eng.submit(Start())
            assert wait_for(lambda: eng.snapshot().state == "running", 5.0), eng.snapshot().trip
            time.sleep(0.3)
            assert eng.snapshot().state == "running", eng.snapshot().trip
            emu.send_signal(signal.SIGKILL)
            snap = wait_for(lambda: (s := eng.snapshot()).state == "fault" and s, 5.0)
            assert snap, eng.snapshot()
            assert wait_for(lambda: got, 5.0)
        trip = snap.trip
        assert trip["cause"] == "sensor_stale", trip
        assert got[0].status == "stopped_by_safety" and got[0].fault_record.cause == "sensor_stale"
        # the check runs every period, so the age at the trip is just past (k + 2)*T (k = 50, T = 1 ms, and
        # the link's own 2 periods), plus however long the loop itself was held up in that last stretch
        rec = got[0].fault_record.channels
        stall_s = float(rec["lateness_us"][-200:].max()) * 1e-6
        assert 52e-3 < trip["value"] <= 52e-3 + 3e-3 + stall_s, (trip, stall_s)
    finally:
        stop_process(emu)
    assert isinstance(emu.returncode, int)


def test_rehab_serve_help_runs():
    out = subprocess.run(
        [
            __import__("sys").executable,
            "-c",
            "import sys; from backend.cli import main; sys.exit(main(sys.argv[1:]))",
            "serve",
            "--help",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and "--viser-port" in out.stdout


def test_a_failed_compiled_self_test_falls_back_to_the_python_driver(monkeypatch):
    import backend.engine.engine as engine_mod
    from backend.app import make_arm_factory

    monkeypatch.setattr(
        engine_mod, "kernel_self_test", lambda rate: "compiled and Python drivers disagree on theta_deg"
    )
    settings = load_settings(viser_port=0)
    eng = Engine(settings, make_arm_factory(settings), heartbeat_required=False)
    with eng:
        loop = eng.snapshot().loop
        assert loop["loop_mode"] == "python" and "disagree" in loop["self_test"]
        assert eng.snapshot().state == "idle"
