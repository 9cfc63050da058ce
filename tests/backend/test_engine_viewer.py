"""The viser view: loopback binding, the port actually bound, updates from the live stream, GUI posts only."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import numpy as np

from backend.engine.telemetry import LiveHub
from backend.viewer import (
    DEADBAND,
    SHOWN,
    ArmGeometry,
    Viewer,
    moved,
    pressure_rgb,
    quat_z_to,
    readout,
)


def test_pressure_colour_and_tube_orientation():
    assert (
        pressure_rgb(0.0)[2] == 255
        and pressure_rgb(6.0)[0] == 255
        and pressure_rgb(None) == pressure_rgb(0.0)
    )
    for v in (np.array([1.0, 0, 0]), np.array([0, 0, -1.0]), np.array([0.3, 0.0, 0.8])):
        w, x, y, z = quat_z_to(v)
        # rotate +z by the quaternion and compare with v
        q = np.array([w, x, y, z])
        rz = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        assert np.allclose(rz, v / np.linalg.norm(v), atol=1e-9) and np.isclose(np.linalg.norm(q), 1.0)


def test_geometry_forearm_hangs_at_zero_and_rotates_forward():
    g = ArmGeometry()
    assert np.allclose(g.forearm_dir(0.0), [0, 0, -1]) and g.forearm_dir(90.0)[0] > 0.99
    p0, p30 = g.points(0.0), g.points(30.0)
    # flexing shortens the biceps path (it contracts) and the triceps wraps more
    assert np.linalg.norm(p30["n2"] - p30["n1"]) < np.linalg.norm(p0["n2"] - p0["n1"])


def test_readouts_show_no_negative_zero_and_pressures_from_zero_up():
    assert readout(-0.004, 2) == "0.00" and readout(-0.006, 2) == "-0.01" and readout(12.345, 2) == "12.35"
    assert readout(-0.012, 2, 0.0) == "0.00" and readout(3.0, 2, 0.0) == "3.00"  # a vented muscle's noise
    assert readout(float("nan"), 2, 0.0) == "–" and readout(float("inf"), 1) == "–"


def test_a_frame_is_pushed_only_when_what_it_shows_moved_past_the_deadband():
    """At rest the sensors' noise must not re-render every open 3D view (viser's client renders on demand):
    a frame is worth pushing when a shown value moves past its band, a value turns NaN or back, or the
    state or run changes."""
    rest = (2.5, 2.5, 0.0, 0.0, 0.005, 0.026, "idle", None)
    assert moved(rest, None)  # the first frame
    noise = (2.5 + 0.02, 2.5 - 0.02, 0.01, -0.01, 0.005 + 4e-5, 0.026 - 4e-5, "idle", None)  # 2-4 σ
    assert not moved(noise, rest)
    for i, band in enumerate(DEADBAND):
        for step, visible in ((0.9 * band, False), (1.1 * band, True), (-1.1 * band, True)):
            new = list(rest)
            new[i] += step
            assert moved(tuple(new), rest) is visible, (SHOWN[i], step)
        nan = list(rest)
        nan[i] = float("nan")
        assert moved(tuple(nan), rest) and moved(rest, tuple(nan)) and not moved(tuple(nan), tuple(nan))
    assert moved((*rest[:6], "running", None), rest)
    assert moved((*rest[:6], "idle", "run-2"), rest)


class FakeEngine:
    def __init__(self):
        self.live = LiveHub()
        self.submitted = []
        self.estops = []

    def submit(self, cmd):
        self.submitted.append(cmd)

    def request_estop(self, source="api"):
        self.estops.append(source)
        return 0


def test_viewer_binds_loopback_reports_the_bound_port_and_follows_the_live_stream():
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    port = taken.getsockname()[1]
    taken.listen()
    eng = FakeEngine()
    v = Viewer(eng, port=port)  # the requested port is taken: viser moves on, the viewer says where
    v.start()
    try:
        assert v.port is not None and v.port != port
        with socket.create_connection(("127.0.0.1", v.port), timeout=2):
            pass
        sample = {
            "state": "running",
            "theta_deg": 20.0,
            "theta_d_deg": 21.0,
            "p1_bar": 3.0,
            "p2_bar": 1.0,
            "x1_m": 0.01,
            "x2_m": 0.02,
            "run_id": "r",
        }
        deadline = time.monotonic() + 5
        while v.frames < 3 and time.monotonic() < deadline:  # a moving arm: every frame is pushed
            sample["theta_deg"] += 0.5
            eng.live.publish(sample)
            time.sleep(0.02)
        assert v.frames >= 3
        assert v.h["bic"].color == pressure_rgb(3.0)
        # an arm at rest: the same sample again and again is pushed once at most (the last move's)
        pushed, seen = v.frames, v.unchanged
        deadline = time.monotonic() + 5
        while v.unchanged < seen + 5 and time.monotonic() < deadline:
            eng.live.publish(dict(sample))
            time.sleep(0.02)
        assert v.unchanged >= seen + 5 and v.frames <= pushed + 1
        v._estop()  # the GUI button only requests it, through the engine's one e-stop call
        assert eng.estops == ["viewer"]
        # the patient's allowed range as an arc, redrawn only when it changes
        v.show_range(0.0, 40.0)
        arc = v.h["range"]
        assert arc is not None and len(arc.points) > 10
        v.show_range(0.0, 40.0)
        assert v.h["range"] is arc
        v.show_range(5.0, 30.0)
        assert v.h["range"] is not arc
        # the panel carries the readouts and one E-STOP, no other control
        assert not hasattr(v, "_make_preview") and "preview" not in v.h
    finally:
        v.stop()
        taken.close()
    assert eng.live.count == 0


def test_invalid_setting_stops_startup_with_one_line_naming_it():
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from backend.cli import main; sys.exit(main(sys.argv[1:]))",
            "serve",
            "--rate",
            "5",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "control_rate_hz" in lines[0] and "greater than or equal to 100" in lines[0]
