"""``NetworkArm``: the arm behind a valve/sensor board, over the UDP protocol of docs/device-protocol.md.

The socket is connected to the device (datagrams from anyone else are dropped by the kernel) and
non-blocking: ``read`` drains whatever arrived and keeps the newest valid measurement; malformed, corrupt,
stale and duplicated frames are counted and dropped, never raised. ``age_s`` of a reading is how long ago
the newest valid measurement arrived (the loop's sensor-freshness check, WDG-3). Many bad frames in a row
raise ``FLAG_LINK_ERROR`` (FLT-2); the device's own watchdog vent shows as ``FLAG_DEVICE_VENTED``.
"""

from __future__ import annotations

import contextlib
import math
import socket
import time

from backend.arms import protocol as P
from backend.arms.base import FLAG_DEVICE_VENTED, FLAG_LINK_ERROR, ArmBase, ArmReading

BAD_IN_A_ROW_LIMIT = 25  # consecutive malformed frames that mean the link is broken


class NetworkArm(ArmBase):
    name = "udp"
    supports_compiled_loop = False

    def __init__(
        self,
        host: str,
        port: int,
        rate_hz: int = 1000,
        device_rate_hz: float = 1000.0,
        device_range_deg: tuple[float, float] = (-10.0, 60.0),
    ):
        if not 1 <= int(port) <= 65535:
            raise ValueError(f"port={port!r} is outside the allowed range [1, 65535]")
        self.addr = (host, int(port))
        self.rate_hz = rate_hz
        self.sample_period_s = 1.0 / device_rate_hz
        self.device_range_deg = device_range_deg
        self.sock: socket.socket | None = None
        self.tx_seq = 0
        self.rx_seq: int | None = None
        self._last: P.Frame | None = None
        self._rx_ns = 0
        self._bad_in_a_row = 0
        self.stats: dict[str, int] = {
            "rx_ok": 0,
            "rx_stale": 0,
            "rx_short": 0,
            "rx_magic": 0,
            "rx_version": 0,
            "rx_type": 0,
            "rx_length": 0,
            "rx_crc": 0,
            "rx_unexpected": 0,
            "tx": 0,
            "tx_errors": 0,
            "rx_errors": 0,
        }

    @property
    def bad_frames(self) -> int:
        s = self.stats
        return s["rx_short"] + s["rx_magic"] + s["rx_version"] + s["rx_type"] + s["rx_length"] + s["rx_crc"]

    def open(self) -> None:
        if self.sock is not None:
            return
        fam = socket.AF_INET6 if ":" in self.addr[0] else socket.AF_INET
        s = socket.socket(fam, socket.SOCK_DGRAM)
        s.setblocking(False)
        s.connect(self.addr)
        self.sock = s

    def close(self) -> None:
        if self.sock is not None:
            with contextlib.suppress(OSError):
                for _ in range(3):  # leaving vents: say so more than once (it is UDP)
                    self._send(P.VENT)
            self.sock.close()
            self.sock = None

    def _send(self, ftype: int, values: tuple[float, ...] = ()) -> None:
        if self.sock is None:
            self.open()
        assert self.sock is not None
        self.tx_seq = (self.tx_seq + 1) & 0xFFFFFFFF
        frame = P.encode(ftype, self.tx_seq, time.monotonic_ns(), values, ack_seq=self.rx_seq or 0)
        try:
            self.sock.send(frame)
            self.stats["tx"] += 1
        except OSError:  # ECONNREFUSED from an earlier ICMP, ENOBUFS: the freshness check will tell
            self.stats["tx_errors"] += 1

    def command(self, p1_bar: float, p2_bar: float) -> None:
        if not (math.isfinite(p1_bar) and math.isfinite(p2_bar)):
            self.vent()  # never send a non-finite command
            return
        self._send(P.CMD, (float(p1_bar), float(p2_bar)))

    def vent(self) -> None:
        self._send(P.VENT)

    def heartbeat(self) -> None:
        self._send(P.HEARTBEAT)

    def read(self) -> ArmReading:
        if self.sock is None:
            self.open()
        assert self.sock is not None
        st = self.stats
        while True:
            try:
                data = self.sock.recv(2048)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ECONNREFUSED: nobody at the device's port (yet)
                st["rx_errors"] += 1
                break
            try:
                f = P.decode(data)
            except P.FrameError as exc:
                st["rx_" + exc.kind] += 1
                self._bad_in_a_row += 1
                continue
            self._bad_in_a_row = 0
            if f.type != P.MEAS:
                st["rx_unexpected"] += 1
                continue
            if not P.seq_newer(f.seq, self.rx_seq):
                st["rx_stale"] += 1  # duplicated or reordered: older than what we have
                continue
            st["rx_ok"] += 1
            self.rx_seq = f.seq
            self._last = f
            self._rx_ns = time.monotonic_ns()
        flags = FLAG_LINK_ERROR if self._bad_in_a_row >= BAD_IN_A_ROW_LIMIT else 0
        last = self._last
        if last is None:  # nothing yet: a plausible vented reading that is infinitely old (stale)
            return ArmReading(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, flags, 1e9)
        if last.flags & (P.DEV_WATCHDOG_VENTED | P.DEV_HW_ESTOP):
            flags |= FLAG_DEVICE_VENTED
        age = (time.monotonic_ns() - self._rx_ns) * 1e-9
        th, x1, x2, p1, p2 = last.values
        return ArmReading(last.t_ns * 1e-9, th, x1, x2, p1, p2, flags, age)
