"""The device protocol, NetworkArm and the device emulator (watchdog WDG-2) over loopback."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.arms import protocol as P
from backend.arms.base import FLAG_DEVICE_VENTED, FLAG_LINK_ERROR
from backend.arms.emulator import WATCHDOG_S, DeviceEmulator
from backend.arms.network import BAD_IN_A_ROW_LIMIT, NetworkArm

PY = sys.executable
# real time on a shared 2-core machine: a test that lost the CPU is retried (reported as R), never skipped
pytestmark = pytest.mark.flaky(reruns=2)

REHAB = "import sys; from backend.cli import main; sys.exit(main(sys.argv[1:]))"


# -- codec ---------------------------------------------------------------------------------------------


def test_frames_round_trip_with_crc():
    f = P.decode(
        P.encode(P.MEAS, 7, 123456789, (10.0, 0.01, 0.02, 1.5, 2.5), ack_seq=3, flags=P.DEV_VALVES_ENABLED)
    )
    assert (f.type, f.seq, f.t_ns, f.ack_seq, f.flags) == (P.MEAS, 7, 123456789, 3, P.DEV_VALVES_ENABLED)
    assert f.values == (10.0, 0.01, 0.02, 1.5, 2.5)
    assert P.decode(P.encode(P.VENT, 1, 0)).values == ()
    assert len(P.encode(P.CMD, 1, 0, (1.0, 2.0))) == P.HEADER_LEN + 16 + 4


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120))
def test_malformed_bytes_never_raise_anything_but_frame_error(data):
    try:
        P.decode(data)
    except P.FrameError as exc:
        assert exc.kind in ("short", "magic", "version", "type", "length", "crc")


@settings(max_examples=200, deadline=None)
@given(st.integers(0, P.HEADER_LEN + 16 + 3), st.integers(0, 7))
def test_every_single_bit_flip_is_detected(i, bit):
    good = bytearray(P.encode(P.CMD, 5, 99, (1.0, 2.0)))
    good[i] ^= 1 << bit
    with pytest.raises(P.FrameError):
        P.decode(bytes(good))


def test_sequence_numbers_wrap():
    assert P.seq_newer(1, 0xFFFFFFFF) and not P.seq_newer(0xFFFFFFFF, 1) and not P.seq_newer(5, 5)


# -- emulator logic with explicit times (no sleeping) ------------------------------------------------------


def cmd(seq, p1=1.0, p2=1.0, epoch=1):
    return P.encode(P.CMD, seq, 0, (p1, p2), epoch=epoch)


def vent(seq, epoch=1):
    return P.encode(P.VENT, seq, 0, epoch=epoch)


def test_WDG_2_device_vents_by_itself_within_50ms_of_the_last_valid_command():
    events = []
    dev = DeviceEmulator(1000.0, on_event=events.append)
    t = 10.0
    dev.receive(vent(1), ("h", 1), t)  # a new holder vents first
    dev.receive(cmd(2), ("h", 1), t)
    assert not dev.vented
    k = 0
    while not dev.vented:
        k += 1
        dev.tick(t + k * dev.dt)
    vent_t = t + k * dev.dt
    assert vent_t - t <= WATCHDOG_S + 1e-9
    assert vent_t - t >= WATCHDOG_S - 2 * dev.dt
    seen = [e["event"] for e in events if e["event"] not in ("claimed", "valves_enabled")]
    assert seen[0] == "watchdog_vent" and dev.latched


def test_WDG_2_corrupt_or_out_of_range_commands_do_not_feed_the_watchdog():
    dev = DeviceEmulator(1000.0)
    dev.receive(vent(1), ("h", 1), 0.0)
    dev.receive(cmd(2), ("h", 1), 0.0)
    bad = bytearray(cmd(3))
    bad[30] ^= 0xFF
    for i in range(60):
        now = i * 1e-3
        dev.receive(bytes(bad), ("h", 1), now)
        dev.receive(cmd(100 + 2 * i, 7.5, 1.0), ("h", 1), now)  # above the valve range: refused
        dev.receive(P.encode(P.HEARTBEAT, 101 + 2 * i, 0), ("h", 1), now)  # heartbeats are not commands
        dev.tick(now)
    assert dev.vented and dev.latched and dev.stats["rx_crc"] == 60 and dev.stats["rx_rejected"] == 60


def test_WDG_2_watchdog_vent_is_latched_until_a_vent_frame():
    dev = DeviceEmulator(1000.0)
    dev.receive(vent(1), ("h", 1), 0.0)
    dev.receive(cmd(2), ("h", 1), 0.0)
    for i in range(45):
        dev.tick(i * 1e-3)
        dev.receive(P.encode(P.HEARTBEAT, 3 + i, 0), ("h", 1), i * 1e-3)  # keeps the claim, not the valves
    for i in range(45, 60):
        dev.tick(i * 1e-3)
    assert dev.latched and dev.owner_epoch == 1
    dev.receive(cmd(100), ("h", 1), 0.059)
    assert dev.vented  # commands ignored while latched
    dev.receive(vent(101), ("h", 1), 0.06)
    dev.receive(cmd(102), ("h", 1), 0.061)
    assert not dev.vented and not dev.latched


def test_duplicated_and_replayed_frames_are_dropped():
    dev = DeviceEmulator(1000.0)
    dev.receive(vent(4), ("h", 1), 0.0)
    dev.receive(cmd(5), ("h", 1), 0.0)
    dev.receive(cmd(5), ("h", 1), 0.0)
    dev.receive(cmd(3), ("h", 1), 0.0)
    assert dev.stats["rx_ok"] == 2 and dev.stats["rx_stale"] == 2


# -- NetworkArm against the emulator over loopback ---------------------------------------------------------


class EmulatorThread:
    def __init__(self, **kw):
        self.dev = DeviceEmulator(1000.0, **kw)
        self.stop = threading.Event()
        self.ports: list[int] = []
        self.t = threading.Thread(
            target=self.dev.serve, args=(0, "127.0.0.1", self.stop, self.ports.append), daemon=True
        )

    def __enter__(self):
        self.t.start()
        deadline = time.monotonic() + 10
        while not self.ports and time.monotonic() < deadline:
            time.sleep(0.005)
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.t.join(5)
        assert not self.t.is_alive()


def wait_for(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.002)
    return False


def test_network_arm_with_loss_duplication_and_corruption_counts_and_drops():
    with EmulatorThread(loss=0.05, corrupt=0.05, duplicate=0.05, seed=1) as emu:
        arm = NetworkArm("127.0.0.1", emu.ports[0])
        with arm:
            readings = []
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                arm.command(1.0, 1.0)
                readings.append(arm.read())
                time.sleep(0.001)
        s = arm.stats
        assert s["rx_ok"] > 300
        assert s["rx_crc"] + s["rx_magic"] + s["rx_version"] + s["rx_type"] + s["rx_length"] > 5
        assert s["rx_stale"] > 5  # duplicates
        assert all(math.isfinite(r.theta_deg) for r in readings if r.age_s < 1)
        assert not any(r.flags & FLAG_LINK_ERROR for r in readings)
        assert emu.dev.stats["rx_ok"] > 300
        assert wait_for(lambda: emu.dev.vented, 2.0)  # leaving the arm's context vented the device


def test_FLT_2_many_bad_frames_in_a_row_raise_link_error():
    with EmulatorThread(corrupt=1.0) as emu:
        arm = NetworkArm("127.0.0.1", emu.ports[0])
        with arm:
            arm.vent()
            assert wait_for(lambda: arm.read().flags & FLAG_LINK_ERROR, 3.0)
            assert arm.bad_frames >= BAD_IN_A_ROW_LIMIT and arm.read().age_s > 1


def test_network_arm_reports_the_device_watchdog_vent():
    with EmulatorThread() as emu:
        arm = NetworkArm("127.0.0.1", emu.ports[0])
        with arm:
            arm.command(1.0, 1.0)
            assert wait_for(lambda: arm.read().flags & FLAG_DEVICE_VENTED, 2.0)  # no more commands: vented
            arm.vent()
            assert wait_for(lambda: not arm.read().flags & FLAG_DEVICE_VENTED, 2.0)


# -- processes ---------------------------------------------------------------------------------------------


def start_emulator_process(*extra: str) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen(
        [PY, "-c", REHAB, "device-emulator", "--port", "0", *extra],
        stdout=subprocess.PIPE,
        text=True,
        cwd=os.getcwd(),
    )
    line = proc.stdout.readline()  # type: ignore[union-attr]
    try:
        ev = json.loads(line)
        assert ev["event"] == "listening", line
    except Exception:
        stop_process(proc)
        raise
    return proc, int(ev["port"])


def stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    if proc.stdout is not None:
        proc.stdout.close()


HOST_SNIPPET = """
import sys, time
from backend.arms.network import NetworkArm

arm = NetworkArm("127.0.0.1", int(sys.argv[1]))
arm.open()
while arm.claim != "held":  # on a loaded machine the claim's answer may come after open's wait
    arm.vent()
    arm.read()
    time.sleep(0.005)
print("ready", flush=True)
while True:
    arm.command(1.5, 1.5)
    arm.read()
    time.sleep(0.001)
"""


def test_WDG_2_server_killed_emulator_vents_within_50ms():
    emu, port = start_emulator_process()
    host = subprocess.Popen([PY, "-c", HOST_SNIPPET, str(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert host.stdout.readline().strip() == "ready"  # type: ignore[union-attr]
        time.sleep(0.3)
        host.send_signal(signal.SIGKILL)
        host.wait(5)
        ev = {}
        while ev.get("event") != "watchdog_vent":
            ev = json.loads(emu.stdout.readline())  # type: ignore[union-attr]
        assert ev["since_last_cmd_ms"] <= 50.0
    finally:
        host.kill()
        host.wait(5)
        host.stdout.close()  # type: ignore[union-attr]
        stop_process(emu)
