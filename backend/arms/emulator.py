"""The device emulator: what a lab's valve/sensor board does, as a process speaking the UDP protocol.

It runs the ``control_core`` plant at its own rate, sends a measurement each period to whoever last sent
it a valid frame, and follows valid command frames. **Its watchdog vents both muscles by itself when no
valid command frame (CMD or VENT) arrives for 50 ms** (WDG-2); it cannot be disabled. A watchdog vent is
latched: command frames are ignored (the device stays vented, reporting ``DEV_WATCHDOG_VENTED``) until
the host sends a VENT frame, so motion never resumes by itself after a lost link.

Fault injection (for tests): loss, latency, duplication and corruption of the frames it sends, and loss
of the frames it receives, from a seeded generator.

The protocol logic (:meth:`DeviceEmulator.receive`, :meth:`DeviceEmulator.tick`) takes explicit times,
so the watchdog is tested without sleeping; :meth:`DeviceEmulator.serve` is the real-time socket loop.
"""

from __future__ import annotations

import heapq
import json
import math
import random
import select
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from backend.arms import protocol as P

WATCHDOG_S = 0.050  # WDG-2: fixed, not a parameter
P_VALVE_MAX_BAR = 6.0


class DeviceEmulator:
    def __init__(
        self,
        rate_hz: float = 1000.0,
        plant_params: Any = None,
        *,
        loss: float = 0.0,
        rx_loss: float = 0.0,
        latency_s: float = 0.0,
        duplicate: float = 0.0,
        corrupt: float = 0.0,
        seed: int = 0,
        theta0_deg: float | None = None,
        on_event: Callable[[dict[str, Any]], None] | None = None,
    ):
        from control_core.plant import ArmPlant

        for name, v in (("loss", loss), ("rx_loss", rx_loss), ("duplicate", duplicate), ("corrupt", corrupt)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}={v!r} is outside the allowed range [0, 1]")
        if not 0.0 <= latency_s <= 1.0:
            raise ValueError(f"latency_s={latency_s!r} is outside the allowed range [0, 1] s")
        if not 50.0 <= rate_hz <= 5000.0:
            raise ValueError(f"rate_hz={rate_hz!r} is outside the allowed range [50, 5000]")
        self.rate_hz = rate_hz
        self.dt = 1.0 / rate_hz
        self.plant = ArmPlant(plant_params, control_dt_s=self.dt)
        self.plant.reset(theta0_deg)
        self.loss, self.rx_loss, self.latency_s = loss, rx_loss, latency_s
        self.duplicate, self.corrupt = duplicate, corrupt
        self.rng = random.Random(seed)
        self.on_event = on_event
        self.cmd = (0.0, 0.0)
        self.vented = True
        self.latched = False
        self.last_cmd_t: float | None = None
        self.peer: Any = None
        self.rx_seq: int | None = None
        self.tx_seq = 0
        self.flags = 0
        self.out: list[tuple[float, int, bytes]] = []  # heap of (due time, n, frame)
        self._n = 0
        self.stats: dict[str, int] = {
            "rx_ok": 0,
            "rx_lost": 0,
            "rx_stale": 0,
            "rx_rejected": 0,
            "rx_unexpected": 0,
            "tx": 0,
            "tx_lost": 0,
            "tx_corrupted": 0,
            "tx_duplicated": 0,
            "watchdog_vents": 0,
            **{f"rx_{k}": 0 for k in ("short", "magic", "version", "type", "length", "crc")},
        }

    def _event(self, **kw: Any) -> None:
        if self.on_event is not None:
            self.on_event(kw)

    # -- protocol ---------------------------------------------------------------------------------------
    def receive(self, data: bytes, addr: Any, now: float) -> None:
        st = self.stats
        if self.rx_loss and self.rng.random() < self.rx_loss:
            st["rx_lost"] += 1
            return
        try:
            f = P.decode(data)
        except P.FrameError as exc:
            st["rx_" + exc.kind] += 1
            return
        if f.type == P.MEAS:
            st["rx_unexpected"] += 1
            return
        if not P.seq_newer(f.seq, self.rx_seq):
            st["rx_stale"] += 1
            return
        self.rx_seq = f.seq
        self.peer = addr
        st["rx_ok"] += 1
        if f.type == P.VENT:
            self.last_cmd_t = now
            if not self.vented or self.latched:
                self._event(event="vent", reason="host", t=now)
            self.vented, self.latched, self.cmd = True, False, (0.0, 0.0)
            self.flags &= ~P.DEV_CMD_REJECTED
        elif f.type == P.CMD:
            p1, p2 = f.values
            if not all(math.isfinite(v) and 0.0 <= v <= P_VALVE_MAX_BAR for v in (p1, p2)):
                st["rx_rejected"] += (
                    1  # the device's own range check: refused, and it does not feed the watchdog
                )
                self.flags |= P.DEV_CMD_REJECTED
                return
            self.last_cmd_t = now
            self.flags &= ~P.DEV_CMD_REJECTED
            if self.latched:
                return  # stays vented until the host acknowledges with a VENT frame
            self.cmd = (p1, p2)
            self.vented = False

    def tick(self, now: float) -> None:
        """One device period at time ``now`` [s]: watchdog, plant step, measurement out."""
        # WDG-2: vent before the 50 ms are over (checked every period, so at most 50 ms after the last frame)
        if not self.vented and (self.last_cmd_t is None or now + self.dt - self.last_cmd_t > WATCHDOG_S):
            self.vented, self.latched, self.cmd = True, True, (0.0, 0.0)
            self.stats["watchdog_vents"] += 1
            since = None if self.last_cmd_t is None else (now - self.last_cmd_t) * 1e3
            self._event(event="watchdog_vent", t=now, since_last_cmd_ms=since)
        p1, p2 = (0.0, 0.0) if self.vented else self.cmd
        self.plant.step(p1, p2, self.dt)
        m = self.plant.measure()
        flags = (
            self.flags
            | (0 if self.vented else P.DEV_VALVES_ENABLED)
            | (P.DEV_WATCHDOG_VENTED if self.latched else 0)
        )
        self.tx_seq = (self.tx_seq + 1) & 0xFFFFFFFF
        frame = P.encode(
            P.MEAS,
            self.tx_seq,
            int(now * 1e9),
            (m.theta_deg, m.x1_m, m.x2_m, m.p1_bar, m.p2_bar),
            ack_seq=self.rx_seq or 0,
            flags=flags,
        )
        self._queue(frame, now)

    def _queue(self, frame: bytes, now: float) -> None:
        st = self.stats
        if self.peer is None:
            return
        if self.loss and self.rng.random() < self.loss:
            st["tx_lost"] += 1
            return
        if self.corrupt and self.rng.random() < self.corrupt:
            b = bytearray(frame)
            i = self.rng.randrange(len(b))
            b[i] ^= 1 << self.rng.randrange(8)
            frame = bytes(b)
            st["tx_corrupted"] += 1
        copies = 2 if (self.duplicate and self.rng.random() < self.duplicate) else 1
        if copies == 2:
            st["tx_duplicated"] += 1
        for _ in range(copies):
            self._n += 1
            heapq.heappush(self.out, (now + self.latency_s, self._n, frame))

    def due(self, now: float) -> list[bytes]:
        frames = []
        while self.out and self.out[0][0] <= now:
            frames.append(heapq.heappop(self.out)[2])
        return frames

    # -- real time ---------------------------------------------------------------------------------------
    def serve(
        self,
        port: int,
        host: str = "127.0.0.1",
        stop: threading.Event | None = None,
        ready: Callable[[int], None] | None = None,
    ) -> None:
        """Bind, then run the device in real time until ``stop`` is set (or forever)."""
        fam = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(fam, socket.SOCK_DGRAM)
        sock.bind((host, port))
        sock.setblocking(False)
        self.port = sock.getsockname()[1]
        if ready is not None:
            ready(self.port)
        stop = stop or threading.Event()
        t0 = time.monotonic()
        k = 0
        try:
            while not stop.is_set():
                deadline = t0 + (k + 1) * self.dt
                while True:
                    now = time.monotonic()
                    wait = deadline - now
                    r, _, _ = select.select([sock], [], [], max(0.0, wait))
                    if r:
                        while True:
                            try:
                                data, addr = sock.recvfrom(2048)
                            except (BlockingIOError, InterruptedError):
                                break
                            except OSError:
                                break
                            self.receive(data, addr, time.monotonic())
                    if time.monotonic() >= deadline:
                        break
                now = time.monotonic()
                late = int((now - deadline) / self.dt)
                k += 1 + max(0, late)
                self.tick(now)
                for frame in self.due(now):
                    try:
                        sock.sendto(frame, self.peer)
                        self.stats["tx"] += 1
                    except OSError:
                        pass
        finally:
            sock.close()


def json_events(stream: Any = None) -> Callable[[dict[str, Any]], None]:
    out = stream or sys.stdout

    def emit(ev: dict[str, Any]) -> None:
        out.write(json.dumps(ev) + "\n")
        out.flush()

    return emit
