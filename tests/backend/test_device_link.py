"""The device link: epochs (a restart of either end), the data's age (WDG-3), the claim (FLT-4) and the
emulator's watchdog under load (WDG-2)."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from starlette.datastructures import State
from test_engine_network import HOST_SNIPPET, REHAB, start_emulator_process, stop_process

from backend.api.engine import snapshot_json
from backend.arms import protocol as P
from backend.arms import udp_link as U
from backend.arms.base import FLAG_DEVICE_VENTED, FLAG_LINK_ERROR
from backend.arms.emulator import WATCHDOG_S, DeviceEmulator
from backend.arms.network import DeviceClaimed, NetworkArm
from backend.engine.commands import LoadPlan, Start
from backend.engine.engine import Engine
from backend.engine.types import PatientLimits
from backend.settings import load_settings
from control_core.trajectories import Hold, Sequence

PY = sys.executable
# real time on a shared 2-core machine: a test that lost the CPU is retried (reported as R), never skipped
pytestmark = pytest.mark.flaky(reruns=2)

A, B = 0xA1A1A1A1A1A1A1A1, 0xB2B2B2B2B2B2B2B2  # two hosts' link epochs
HOST_A, HOST_B = ("127.0.0.1", 40001), ("127.0.0.1", 40002)
PLAN = Sequence([Hold(angle_deg=5.0, duration_s=20.0, speed_limit_deg_s=60.0)])
LIMITS = PatientLimits(-5.0, 40.0, 200.0, 6.0)


def frame(ftype, seq, epoch, values=(), t_ns=0):
    return P.encode(ftype, seq, t_ns, values, epoch=epoch)


def wait_for(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if v := pred():
            return v
        time.sleep(0.002)
    return False


def sent_to(dev, now, addr):
    return [P.decode(f) for f, a in dev.due(now) if a == addr]


# -- codec and sequence tracking ----------------------------------------------------------------------


def test_frames_carry_epochs_and_the_round_trip_echo():
    raw = P.encode(
        P.MEAS, 9, 5, (1.0, 2.0, 3.0, 4.0, 5.0), epoch=A, peer_epoch=B, echo_t_ns=77, echo_hold_ns=3
    )
    f = P.decode(raw)
    assert (f.epoch, f.peer_epoch, f.echo_t_ns, f.echo_hold_ns) == (A, B, 77, 3)
    assert len(raw) == P.HEADER_LEN + 40 + 4


def test_epoch_zero_and_version_1_frames_are_malformed():
    body = bytearray(P.encode(P.VENT, 1, 0, epoch=A))
    body[24:32] = bytes(8)  # epoch 0, CRC fixed up
    body[-4:] = P.CRC.pack(__import__("zlib").crc32(bytes(body[:-4])))
    with pytest.raises(P.FrameError) as exc:
        P.decode(bytes(body))
    assert exc.value.kind == "epoch"
    v1 = b"RP\x01\x04" + bytes(24)  # a version-1 peer's VENT frame is 28 bytes
    with pytest.raises(P.FrameError) as exc:
        P.decode(v1)
    assert exc.value.kind == "version" and "version 1" in str(exc.value)


def test_WDG_3_a_new_peer_epoch_resets_the_sequence_tracking_at_once():
    t = P.SeqTracker()
    assert t.accept(P.decode(frame(P.VENT, 1000, A)))
    assert not t.accept(P.decode(frame(P.VENT, 1000, A)))  # duplicate
    # the peer restarted: its numbers start again at 1 and pass at once
    assert t.accept(P.decode(frame(P.VENT, 1, B))) and t.restarts == 1
    assert t.accept(P.decode(frame(P.VENT, 2, B)))
    # a frame of the epoch it left, still in flight, stays stale (it cannot switch the tracking back)
    assert not t.accept(P.decode(frame(P.VENT, 1001, A))) and t.epoch == B


def test_the_host_counts_the_measurements_missing_in_the_devices_sequence():
    """``arm_rx_missing``: the frames a measurement skipped in its epoch's sequence (lost, or arriving
    later as stale); a duplicate, a reordered frame or a new epoch adds none; the count wraps with seq."""
    LS, F = np.zeros(U.NLS, dtype=np.int64), np.zeros(U.NF, dtype=np.int64)

    def accept(seq: int, epoch: int = B & 0x7FFFFFFFFFFFFFFF) -> bool:
        F[U.F_SEQ], F[U.F_EPOCH] = seq, epoch
        return bool(U._accept(LS, F))

    assert accept(10) and accept(11) and LS[U.C_RX_MISSING] == 0  # the first frame, then the next one
    assert accept(15) and LS[U.C_RX_MISSING] == 3  # 12, 13, 14 never came
    assert not accept(13) and not accept(15) and LS[U.C_RX_MISSING] == 3  # late and duplicate: stale
    assert accept(7, epoch=A & 0x7FFFFFFFFFFFFFFF) and LS[U.C_RX_MISSING] == 3  # the device restarted
    assert accept(0xFFFFFFFE, epoch=0x1234) and accept(1, epoch=0x1234)  # across the wrap: 0xFFFFFFFF, 0
    assert LS[U.C_RX_MISSING] == 5


# -- the emulator's claim and echo, explicit times ---------------------------------------------------------


def test_FLT_4_second_host_is_refused_with_busy_while_the_first_holds_the_claim():
    dev = DeviceEmulator(1000.0)
    dev.receive(frame(P.VENT, 1, A), HOST_A, 0.0)
    dev.receive(frame(P.CMD, 2, A, (1.0, 1.0)), HOST_A, 0.0)
    assert dev.owner_epoch == A and not dev.vented
    dev.receive(frame(P.VENT, 1, B), HOST_B, 0.001)
    dev.receive(frame(P.CMD, 2, B, (3.0, 0.0)), HOST_B, 0.001)
    assert dev.cmd == (1.0, 1.0) and dev.stats["rx_refused"] == 2  # B moved nothing
    busy = sent_to(dev, 0.001, HOST_B)
    assert [f.type for f in busy] == [P.BUSY, P.BUSY] and busy[0].peer_epoch == B
    dev.tick(0.002)
    meas = sent_to(dev, 0.002, HOST_A)
    assert [f.type for f in meas] == [P.MEAS] and meas[0].peer_epoch == A  # measurements go to A only


def test_FLT_4_the_claim_ends_by_release_or_by_silence_past_the_watchdog():
    dev = DeviceEmulator(1000.0)
    dev.receive(frame(P.VENT, 1, A), HOST_A, 0.0)
    dev.receive(frame(P.CMD, 2, A, (1.0, 1.0)), HOST_A, 0.0)
    dev.receive(frame(P.RELEASE, 3, A), HOST_A, 0.001)
    assert dev.owner_epoch == 0 and dev.vented and not dev.latched  # a release vents
    dev.receive(frame(P.VENT, 1, B), HOST_B, 0.002)
    assert dev.owner_epoch == B  # at once
    t = 0.002
    while t < 0.002 + WATCHDOG_S - 0.002:  # B silent, but not yet past the watchdog: A still refused
        t += 0.001
        dev.tick(t)
    dev.receive(frame(P.VENT, 9, A), HOST_A, t)
    assert dev.owner_epoch == B and dev.stats["rx_refused"] == 1
    for _ in range(5):
        t += 0.001
        dev.tick(t)
    dev.receive(frame(P.VENT, 10, A), HOST_A, t)
    assert dev.owner_epoch == A and dev.stats["claims_lapsed"] == 1


def test_FLT_4_a_new_holder_vents_before_its_commands_move_the_valves():
    dev = DeviceEmulator(1000.0)
    dev.receive(frame(P.CMD, 1, A, (2.0, 2.0)), HOST_A, 0.0)
    assert dev.owner_epoch == A and dev.vented and dev.stats["rx_before_vent"] == 1
    dev.receive(frame(P.VENT, 2, A), HOST_A, 0.0)
    dev.receive(frame(P.CMD, 3, A, (2.0, 2.0)), HOST_A, 0.0)
    assert not dev.vented


def test_WDG_3_a_restarted_host_is_recognised_at_once_after_its_claim_lapsed():
    dev = DeviceEmulator(1000.0)
    dev.receive(frame(P.VENT, 50_000, A), HOST_A, 0.0)
    dev.receive(frame(P.CMD, 50_001, A, (1.0, 1.0)), HOST_A, 0.0)
    t = 0.0
    for _ in range(int(WATCHDOG_S / dev.dt) + 2):  # the host died: watchdog vent, then the claim lapses
        t += dev.dt
        dev.tick(t)
    assert dev.latched and dev.owner_epoch == 0
    # the same host restarted (same address, new epoch): its sequence starts at 1 and is obeyed at once
    dev.receive(frame(P.VENT, 1, B), HOST_A, t)
    dev.receive(frame(P.CMD, 2, B, (1.0, 1.0)), HOST_A, t)
    assert dev.owner_epoch == B and not dev.vented and dev.stats["rx_stale"] == 0


def test_WDG_3_measurements_echo_the_hosts_time_and_the_devices_hold():
    dev = DeviceEmulator(1000.0)
    dev.receive(frame(P.VENT, 1, A, t_ns=123_456_789), HOST_A, 1.0)
    dev.tick(1.003)
    (m,) = sent_to(dev, 1.003, HOST_A)
    assert m.echo_t_ns == 123_456_789 and m.peer_epoch == A and m.epoch == dev.epoch
    assert abs(m.echo_hold_ns - 3_000_000) < 1_000


def test_WDG_3_emulator_delays_received_frames_by_a_constant_latency():
    dev = DeviceEmulator(1000.0, rx_latency_s=0.010)
    dev.receive(frame(P.VENT, 1, A), HOST_A, 0.0)
    dev.tick(0.005)
    assert dev.owner_epoch == 0  # not yet delivered
    dev.tick(0.010)
    assert dev.owner_epoch == A and dev.echo_rx_t == pytest.approx(0.010)


# -- over loopback, the emulator as a process ------------------------------------------------------------


def run_arm(arm, seconds):
    """Drive an arm like the loop does (read, then vent) every ms for ``seconds``; return the ages [s]."""
    ages = []
    nxt = time.monotonic()
    end = nxt + seconds
    while nxt < end:
        nxt += 0.001
        time.sleep(max(0.0, nxt - time.monotonic()))
        ages.append(arm.read().age_s)
        arm.vent()
    return ages


@pytest.mark.parametrize("delay_ms", [0, 10, 60])
def test_WDG_3_a_constant_link_delay_shows_in_the_age_of_the_data(delay_ms):
    emu, port = start_emulator_process("--latency-ms", str(delay_ms))
    try:
        arm = NetworkArm("127.0.0.1", port)
        with arm:
            assert arm.claim == "held"
            ages = sorted(run_arm(arm, 0.6)[100:])
        median = ages[len(ages) // 2]
        assert delay_ms * 1e-3 <= median <= delay_ms * 1e-3 + 2.5e-3, (delay_ms, median)
    finally:
        stop_process(emu)


def engine_for(port, **kw):
    settings = load_settings(arm=f"udp://127.0.0.1:{port}", viser_port=0)
    return Engine(settings, lambda: NetworkArm("127.0.0.1", port, **kw), heartbeat_required=False)


@pytest.mark.parametrize("delay_ms", [10, 60])
def test_WDG_3_a_constant_link_delay_beyond_the_bound_trips(delay_ms):
    emu, port = start_emulator_process("--latency-ms", str(delay_ms))
    try:
        eng = engine_for(port)
        with eng:
            assert wait_for(lambda: eng.snapshot().counters.get("arm_rx_ok", 0) > 50, 5.0)
            eng.submit(LoadPlan("delay-1", PLAN, LIMITS))
            eng.submit(Start())
            snap = wait_for(lambda: (s := eng.snapshot()).state == "fault" and s, 5.0)
            assert snap, eng.snapshot()
        assert snap.trip["cause"] == "sensor_stale" and snap.trip["safety_id"] == "WDG-3", snap.trip
        assert snap.trip["value"] >= 5e-3  # the age at the trip: past the bound (3 T + the link's 2 T)
        assert snap.device_link["data_age_ms"] >= delay_ms - 1.0
    finally:
        stop_process(emu)


def test_WDG_3_no_link_delay_runs_a_session_without_a_trip():
    emu, port = start_emulator_process()
    try:
        eng = engine_for(port)
        with eng:
            assert wait_for(lambda: eng.snapshot().counters.get("arm_rx_ok", 0) > 50, 5.0)
            eng.submit(LoadPlan("nodelay-1", PLAN, LIMITS))
            eng.submit(Start())
            assert wait_for(lambda: eng.snapshot().state == "running", 5.0), eng.snapshot().trip
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                s = eng.snapshot()
                assert s.state == "running", s.trip
                time.sleep(0.02)
            link = eng.snapshot().device_link
        assert link["claim"] == "held" and link["data_age_ms"] < 5.0, link
    finally:
        stop_process(emu)


def fresh(eng):
    link = eng.snapshot().device_link
    return link is not None and link["data_age_ms"] is not None and link["data_age_ms"] < 5.0


def test_WDG_3_station_works_again_within_1s_after_the_emulator_restarts():
    emu, port = start_emulator_process()
    try:
        eng = engine_for(port)
        with eng:
            assert wait_for(lambda: fresh(eng), 5.0)
            epoch = eng.snapshot().device_link["device_epoch"]
            stop_process(emu)
            emu, _ = start_emulator_process("--port", str(port))  # a new start: epoch and seq 1
            t0 = time.monotonic()
            assert wait_for(lambda: fresh(eng) and eng.snapshot().device_link["device_epoch"] != epoch, 1.0)
            took = time.monotonic() - t0
            eng.submit(LoadPlan("restart-1", PLAN, LIMITS))
            eng.submit(Start())
            assert wait_for(lambda: eng.snapshot().state == "running", 1.0 - took), eng.snapshot().trip
            s = eng.snapshot()
        assert s.device_link["device_restarts"] == 1 and s.counters["arm_rx_stale"] == 0
    finally:
        stop_process(emu)


def test_WDG_3_station_works_again_within_1s_after_the_host_is_killed():
    emu, port = start_emulator_process()
    host = subprocess.Popen([PY, "-c", HOST_SNIPPET, str(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert host.stdout.readline().strip() == "ready"  # type: ignore[union-attr]
        time.sleep(0.2)
        host.send_signal(signal.SIGKILL)  # no release: the device must notice the silence
        host.wait(5)
        t0 = time.monotonic()
        eng = engine_for(port)
        with eng:  # the new host: a new epoch, its sequence at 1
            assert wait_for(lambda: fresh(eng), 1.0 - (time.monotonic() - t0)), eng.snapshot().device_link
            eng.submit(LoadPlan("restart-2", PLAN, LIMITS))
            eng.submit(Start())
            assert wait_for(lambda: eng.snapshot().state == "running", 1.0 - (time.monotonic() - t0))
            assert eng.snapshot().device_link["claim"] == "held"
    finally:
        host.kill()
        host.wait(5)
        host.stdout.close()  # type: ignore[union-attr]
        stop_process(emu)


def test_WDG_3_device_restart_reports_the_device_vented_once():
    emu, port = start_emulator_process()
    try:
        arm = NetworkArm("127.0.0.1", port)
        with arm:
            run_arm(arm, 0.1)
            stop_process(emu)
            emu, _ = start_emulator_process("--port", str(port))
            flags = []

            def period():  # as the loop does: read, then vent (which claims the new device)
                flags.append(arm.read().flags)
                arm.vent()
                return arm.stats["device_restarts"]

            assert wait_for(period, 2.0)
            for _ in range(3):
                period()
                time.sleep(0.002)
        assert sum(1 for f in flags if f & FLAG_DEVICE_VENTED) == 1
    finally:
        stop_process(emu)


# -- the claim, two hosts ----------------------------------------------------------------------------------


class Holder:
    """Another host holding the device: a thread that vents it every 5 ms."""

    def __init__(self, port):
        self.arm = NetworkArm("127.0.0.1", port)
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self.stop.wait(0.005):
            self.arm.read()
            self.arm.vent()

    def __enter__(self):
        self.arm.open()
        assert self.arm.claim == "held"
        self.t.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.t.join(5)
        self.arm.close()


def test_FLT_4_a_second_host_is_refused_at_start_up_with_a_clear_error():
    emu, port = start_emulator_process()
    try:
        with Holder(port):
            arm = NetworkArm("127.0.0.1", port)
            with pytest.raises(DeviceClaimed, match="driven by another host"):
                arm.open()
            eng = engine_for(port)
            with pytest.raises(RuntimeError, match="driven by another host"):
                eng.start()
        # released: the same host now gets the device
        arm = NetworkArm("127.0.0.1", port)
        with arm:
            assert arm.claim == "held"
    finally:
        stop_process(emu)


def test_FLT_4_a_device_taken_by_another_host_shows_in_the_engine_and_trips():
    emu, port = start_emulator_process()
    try:
        with Holder(port):
            # the device did not answer the claim in time (timeout 0): the engine starts, then hears BUSY
            eng = engine_for(port, claim_timeout_s=0.0)
            with eng:
                assert wait_for(lambda: eng.snapshot().device_link["claim"] == "refused", 2.0)
                out = snapshot_json(eng, State())
                assert "driven by another host" in out["device_link"]["message"]
                eng.submit(LoadPlan("claimed-1", PLAN, LIMITS))
                snap = wait_for(lambda: (s := eng.snapshot()).state == "fault" and s, 2.0)
                assert snap and snap.trip["cause"] in ("device_link_error", "sensor_stale"), snap
                assert eng.snapshot().counters["arm_rx_busy"] > 0
                assert eng.snapshot().counters["arm_rx_ok"] == 0  # never a measurement of the other host's
    finally:
        stop_process(emu)


def test_FLT_2_link_error_while_refused():
    emu, port = start_emulator_process()
    try:
        with Holder(port):
            arm = NetworkArm("127.0.0.1", port, claim_timeout_s=0.0)
            arm.open()
            arm.vent()
            assert wait_for(lambda: arm.read().flags & FLAG_LINK_ERROR, 2.0)
            arm.close()
    finally:
        stop_process(emu)


# -- the emulator's watchdog on a loaded machine -------------------------------------------------------------

LOAD = "import time\nend = time.monotonic() + 60\nwhile time.monotonic() < end: pass"  # ends by itself


class Lines:
    """A process's JSON lines, read by a thread: every wait has a timeout."""

    def __init__(self, stream):
        import queue

        self.q: queue.Queue = queue.Queue()
        threading.Thread(target=self._run, args=(stream,), daemon=True).start()

    def _run(self, stream):
        with contextlib.suppress(ValueError, OSError):  # the stream closed under it: the test is over
            for line in stream:
                self.q.put(json.loads(line))

    def until(self, event, timeout=30.0):
        deadline = time.monotonic() + timeout
        while True:
            ev = self.q.get(timeout=max(0.0, deadline - time.monotonic()))
            if ev.get("event") == event:
                return ev


def test_WDG_2_emulator_vents_within_55ms_of_host_death_under_load():
    emu, port = start_emulator_process()
    lines = Lines(emu.stdout)
    load = [subprocess.Popen([PY, "-c", LOAD]) for _ in range(3)]  # more busy processes than cores
    host = None
    took = []
    try:
        for _ in range(5):
            host = subprocess.Popen([PY, "-c", HOST_SNIPPET, str(port)], stdout=subprocess.PIPE, text=True)
            assert host.stdout.readline().strip() == "ready"  # type: ignore[union-attr]
            lines.until("valves_enabled")  # the new host holds the device and its valves follow
            time.sleep(0.2)
            t_kill = time.monotonic()  # CLOCK_MONOTONIC: the emulator's clock too
            host.send_signal(signal.SIGKILL)
            host.wait(5)
            host.stdout.close()  # type: ignore[union-attr]
            ev = lines.until("watchdog_vent")
            took.append((ev["t"] - t_kill) * 1e3)
            assert ev["since_last_cmd_ms"] <= 50.0 + 5.0
    finally:
        for p in load:
            p.kill()
            p.wait(5)
        if host is not None and host.poll() is None:
            host.kill()
            host.wait(5)
        stop_process(emu)
    print("host death -> vent [ms]:", [round(t, 1) for t in took])
    assert max(took) <= 55.0, took


# -- the compiled link against the reference codec ------------------------------------------------------------


def compiled_kind(data: bytes):
    a = U.new_arrays()
    a["rx"][: len(data)] = np.frombuffer(data, np.uint8)
    k = U.decode(a["rx"], len(data), a["F"], a["FV"], a["d8"], a["d8u"])
    return ("ok" if k == 0 else U.KINDS[k - 1]), a


def reference_kind(data: bytes):
    try:
        return "ok", P.decode(data)
    except P.FrameError as exc:
        return exc.kind, None


GOOD = [
    P.encode(
        P.MEAS, 7, 9, (1.0, 2.0, 3.0, 4.0, 5.0), 3, 1, epoch=A, peer_epoch=B, echo_t_ns=5, echo_hold_ns=6
    ),
    P.encode(P.BUSY, 8, 10, epoch=A, peer_epoch=B),
    P.encode(P.CMD, 9, 11, (1.5, 2.5), epoch=B),
]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(GOOD), st.integers(0, 200), st.integers(0, 7), st.integers(-4, 4))
def test_FLT_2_compiled_decode_agrees_with_the_protocol_on_damaged_frames(good, i, bit, cut):
    data = bytearray(good)
    if i < len(data):
        data[i] ^= 1 << bit
    if cut < 0:
        data = data[:cut]
    elif cut > 0:
        data += bytes(cut)
    kind, a = compiled_kind(bytes(data))
    ref, f = reference_kind(bytes(data))
    assert kind == ref
    if f is not None:
        assert U.to_u64(int(a["F"][U.F_EPOCH])) == f.epoch and int(a["F"][U.F_SEQ]) == f.seq


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=140))
def test_FLT_2_compiled_decode_agrees_with_the_protocol_on_any_bytes(data):
    assert compiled_kind(data)[0] == reference_kind(data)[0]


def test_compiled_codec_self_test_passes():
    assert U.self_test() is None


@pytest.mark.parametrize("compiled", [True, False])
def test_both_loop_drivers_run_a_session_on_the_networked_device(compiled):
    emu, port = start_emulator_process()
    try:
        eng = engine_for(port, compiled=compiled)
        with eng:
            assert eng.snapshot().loop["loop_mode"] == ("compiled-nogil" if compiled else "python")
            assert wait_for(lambda: fresh(eng), 5.0)
            eng.submit(LoadPlan("drivers-1", PLAN, LIMITS))
            eng.submit(Start())
            assert wait_for(lambda: eng.snapshot().state == "running", 5.0), eng.snapshot().trip
            n0 = eng.snapshot().counters["arm_tx"]
            time.sleep(0.5)
            s = eng.snapshot()
            assert s.state == "running", s.trip
        assert s.counters["arm_tx"] - n0 > 300  # one frame a period
        assert s.last_sample["p1_cmd_bar"] > 0.0 or s.last_sample["p2_cmd_bar"] > 0.0  # commanding
    finally:
        stop_process(emu)


def test_FLT_4_rehab_serve_refuses_a_claimed_device_in_one_line(tmp_path):
    emu, port = start_emulator_process()
    try:
        with Holder(port):
            r = subprocess.run(
                [PY, "-c", REHAB, "serve", "--arm", f"udp://127.0.0.1:{port}", "--no-clinical"]
                + ["--viser-port", "0", "--stop-port", "-1", "--data-dir", str(tmp_path)],
                capture_output=True,
                text=True,
                timeout=120,
            )
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "driven by another host" in lines[0] and "Traceback" not in r.stderr
    finally:
        stop_process(emu)
