"""The device emulator: what a lab's valve/sensor board does, as a process speaking the UDP protocol.

It runs the ``control_core`` plant at its own rate, obeys one host at a time (the claim, FLT-4: the first
host to send a valid frame holds it until it sends RELEASE or is silent past the watchdog; another host
gets BUSY frames), sends that host a measurement each period and follows its valid command frames. A new
holder's first VENT frame opens the valves to its commands. **Its watchdog vents both muscles by itself
when no valid command frame (CMD or VENT) arrives for 50 ms** (WDG-2); it cannot be disabled. A watchdog
vent is latched: command frames are ignored (the device stays vented, reporting ``DEV_WATCHDOG_VENTED``)
until the host sends a VENT frame, so motion never resumes by itself after a lost link.

Every start picks a new link epoch, and a host's new epoch resets the sequence tracking (a restart of
either end is recognised at once). Each measurement echoes the holder's newest ``t_ns`` and how long the
device had held it, so the host bounds the data's age.

Fault injection (for tests): loss, constant latency, duplication and corruption of the frames it sends,
loss and constant latency of the frames it receives, from a seeded generator; and the board's hardware
e-stop (:meth:`DeviceEmulator.request_hardware_estop`, SIGUSR1 to ``rehab device-emulator``), which vents
and latches as a watchdog vent does, so the host sees the device vented by itself.

The protocol logic (:meth:`DeviceEmulator.receive`, :meth:`DeviceEmulator.tick`) takes explicit times,
so the watchdog is tested without sleeping; :meth:`DeviceEmulator.serve` is the real-time socket loop.
"""

from __future__ import annotations

import heapq
import json
import math
import os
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
EMULATOR_RT_PRIORITY = 70  # SCHED_FIFO, below the engine loop's 80: a board's timer beside the host


class DeviceEmulator:
    def __init__(
        self,
        rate_hz: float = 1000.0,
        plant_params: Any = None,
        *,
        loss: float = 0.0,
        rx_loss: float = 0.0,
        latency_s: float = 0.0,
        rx_latency_s: float = 0.0,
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
        for name, v in (("latency_s", latency_s), ("rx_latency_s", rx_latency_s)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}={v!r} is outside the allowed range [0, 1] s")
        if not 50.0 <= rate_hz <= 5000.0:
            raise ValueError(f"rate_hz={rate_hz!r} is outside the allowed range [50, 5000]")
        self.rate_hz = rate_hz
        self.dt = 1.0 / rate_hz
        self.plant = ArmPlant(plant_params, control_dt_s=self.dt)
        self.plant.reset(theta0_deg)
        self.loss, self.rx_loss, self.latency_s, self.rx_latency_s = loss, rx_loss, latency_s, rx_latency_s
        self.duplicate, self.corrupt = duplicate, corrupt
        self.rng = random.Random(seed)
        self.on_event = on_event
        self.epoch = P.new_epoch()  # this start's link epoch
        self.realtime = "not started"
        self.port = 0
        self.cmd = (0.0, 0.0)
        self.vented = True
        self.latched = False
        self._hw_estop = False  # a hardware e-stop asked for (from a signal handler), served next period
        self.last_cmd_t: float | None = None
        # the claim (FLT-4): the host (its epoch and address) this device obeys, and when it last spoke
        self.owner_epoch = 0
        self.peer: Any = None
        self.owner_t = 0.0
        self.need_vent = False  # a new owner's first VENT frame opens the valves to its commands
        self.rx = P.SeqTracker()
        self.echo_t_ns = 0  # t_ns of the owner's newest valid frame, and when it arrived [s]
        self.echo_rx_t = 0.0
        self.tx_seq = 0
        self.flags = 0
        self.out: list[tuple[float, int, bytes, Any]] = []  # heap of (due time, n, frame, address)
        self.inbox: list[tuple[float, int, bytes, Any]] = []  # received frames held back by rx latency
        self._n = 0
        self.stats: dict[str, int] = {
            "rx_ok": 0,
            "rx_lost": 0,
            "rx_stale": 0,
            "rx_rejected": 0,
            "rx_unexpected": 0,
            "rx_refused": 0,
            "rx_before_vent": 0,
            "tx": 0,
            "tx_lost": 0,
            "tx_corrupted": 0,
            "tx_duplicated": 0,
            "watchdog_vents": 0,
            "hardware_estops": 0,
            "claims": 0,
            "releases": 0,
            "claims_lapsed": 0,
            **{f"rx_{k}": 0 for k in P.MALFORMED_KINDS},
        }

    def _event(self, **kw: Any) -> None:
        if self.on_event is not None:
            self.on_event(kw)

    # -- protocol ---------------------------------------------------------------------------------------
    def receive(self, data: bytes, addr: Any, now: float) -> None:
        """One datagram from ``addr`` at ``now`` [s] (after the injected receive latency, if any)."""
        st = self.stats
        if self.rx_loss and self.rng.random() < self.rx_loss:
            st["rx_lost"] += 1
            return
        if self.rx_latency_s:
            self._n += 1
            heapq.heappush(self.inbox, (now + self.rx_latency_s, self._n, data, addr))
            return
        self._receive(data, addr, now)

    def deliver(self, now: float) -> None:
        """Hand over the received frames whose injected latency is over."""
        while self.inbox and self.inbox[0][0] <= now:
            _, _, data, addr = heapq.heappop(self.inbox)
            self._receive(data, addr, now)

    def _receive(self, data: bytes, addr: Any, now: float) -> None:
        st = self.stats
        try:
            f = P.decode(data)
        except P.FrameError as exc:
            st["rx_" + exc.kind] += 1
            return
        if f.type not in P.HOST_TYPES:
            st["rx_unexpected"] += 1
            return
        self._lapse(now)
        if self.owner_epoch == 0:
            if f.type == P.RELEASE:
                return  # nothing to release
            self.owner_epoch, self.peer, self.need_vent = f.epoch, addr, True
            self.rx.reset()
            st["claims"] += 1
            self._event(event="claimed", t=now, host=_addr_text(addr))
        elif f.epoch != self.owner_epoch:  # FLT-4: another host while the claim is held
            st["rx_refused"] += 1
            self._push(self._frame(P.BUSY, peer_epoch=f.epoch), addr, now, faults=False)
            return
        if not self.rx.accept(f):
            st["rx_stale"] += 1
            return
        st["rx_ok"] += 1
        self.peer, self.owner_t = addr, now
        self.echo_t_ns, self.echo_rx_t = f.t_ns, now
        if f.type == P.RELEASE:
            st["releases"] += 1
            self._event(event="released", t=now, host=_addr_text(addr))
            self._vent_now()
            self.owner_epoch, self.peer = 0, None
        elif f.type == P.VENT:
            self.last_cmd_t = now
            if not self.vented or self.latched:
                self._event(event="vent", reason="host", t=now)
            self._vent_now()
            self.need_vent = False
            self.flags &= ~P.DEV_CMD_REJECTED
        elif f.type == P.CMD:
            p1, p2 = f.values
            if not all(math.isfinite(v) and 0.0 <= v <= P_VALVE_MAX_BAR for v in (p1, p2)):
                # the device's own range check: refused, and it does not feed the watchdog
                st["rx_rejected"] += 1
                self.flags |= P.DEV_CMD_REJECTED
                return
            self.last_cmd_t = now
            self.flags &= ~P.DEV_CMD_REJECTED
            if self.latched:
                return  # stays vented until the host acknowledges with a VENT frame
            if self.need_vent:
                st["rx_before_vent"] += 1  # a new owner vents first: motion never resumes by itself
                return
            self.cmd = (p1, p2)
            if self.vented:
                self._event(event="valves_enabled", t=now)
            self.vented = False

    def _vent_now(self) -> None:
        self.vented, self.latched, self.cmd = True, False, (0.0, 0.0)

    def _lapse(self, now: float) -> None:
        """The claim lapses when its host has been silent past the watchdog (its valves vented by then)."""
        if self.owner_epoch and now - self.owner_t > WATCHDOG_S:
            self.stats["claims_lapsed"] += 1
            self._event(event="claim_lapsed", t=now, silent_ms=(now - self.owner_t) * 1e3)
            self.owner_epoch, self.peer = 0, None

    def watchdog_due(self) -> float | None:
        """When the watchdog vents if no command arrives before [s], or None (already vented)."""
        if self.vented or self.last_cmd_t is None:
            return None
        return self.last_cmd_t + WATCHDOG_S

    def tick(self, now: float) -> None:
        """One device period at time ``now`` [s]: watchdog, plant step, measurement out."""
        self.deliver(now)
        if self._hw_estop:
            self.hardware_estop(now)
        self.check_watchdog(now)
        self._lapse(now)
        p1, p2 = (0.0, 0.0) if self.vented else self.cmd
        self.plant.step(p1, p2, self.dt)
        if self.peer is None:
            return
        m = self.plant.measure()
        flags = (
            self.flags
            | (0 if self.vented else P.DEV_VALVES_ENABLED)
            | (P.DEV_WATCHDOG_VENTED if self.latched else 0)
        )
        frame = self._frame(
            P.MEAS,
            (m.theta_deg, m.x1_m, m.x2_m, m.p1_bar, m.p2_bar),
            flags=flags,
            peer_epoch=self.owner_epoch,
            t=now,
        )
        self._push(frame, self.peer, now)

    def check_watchdog(self, now: float) -> bool:
        """WDG-2: vent before the 50 ms are over (checked every period and at its own deadline, so at
        most 50 ms after the last valid command frame). True if it vented now."""
        if self.vented or not (self.last_cmd_t is None or now + self.dt - self.last_cmd_t > WATCHDOG_S):
            return False
        self.vented, self.latched, self.cmd = True, True, (0.0, 0.0)
        self.stats["watchdog_vents"] += 1
        since = None if self.last_cmd_t is None else (now - self.last_cmd_t) * 1e3
        self._event(event="watchdog_vent", t=now, since_last_cmd_ms=since)
        return True

    def request_hardware_estop(self) -> None:
        """Press the board's e-stop: served at the next period (safe to call from a signal handler)."""
        self._hw_estop = True

    def hardware_estop(self, now: float) -> None:
        """The board's e-stop: vent both muscles and latch, as a watchdog vent (reported as
        ``DEV_WATCHDOG_VENTED`` until the host sends a VENT frame)."""
        self._hw_estop = False
        self.vented, self.latched, self.cmd = True, True, (0.0, 0.0)
        self.stats["hardware_estops"] += 1
        self._event(event="hardware_estop", t=now)

    def _frame(
        self,
        ftype: int,
        values: tuple[float, ...] = (),
        *,
        flags: int = 0,
        peer_epoch: int = 0,
        t: float | None = None,
    ) -> bytes:
        now = time.monotonic() if t is None else t
        self.tx_seq = (self.tx_seq + 1) & 0xFFFFFFFF
        answers_owner = peer_epoch and peer_epoch == self.owner_epoch and self.echo_t_ns
        return P.encode(
            ftype,
            self.tx_seq,
            int(now * 1e9),
            values,
            ack_seq=self.rx.seq or 0,
            flags=flags,
            epoch=self.epoch,
            peer_epoch=peer_epoch,
            echo_t_ns=self.echo_t_ns if answers_owner else 0,
            echo_hold_ns=int((now - self.echo_rx_t) * 1e9) if answers_owner else 0,
        )

    def _push(self, frame: bytes, addr: Any, now: float, faults: bool = True) -> None:
        st = self.stats
        if faults and self.loss and self.rng.random() < self.loss:
            st["tx_lost"] += 1
            return
        if faults and self.corrupt and self.rng.random() < self.corrupt:
            b = bytearray(frame)
            i = self.rng.randrange(len(b))
            b[i] ^= 1 << self.rng.randrange(8)
            frame = bytes(b)
            st["tx_corrupted"] += 1
        copies = 2 if (faults and self.duplicate and self.rng.random() < self.duplicate) else 1
        if copies == 2:
            st["tx_duplicated"] += 1
        for _ in range(copies):
            self._n += 1
            heapq.heappush(self.out, (now + (self.latency_s if faults else 0.0), self._n, frame, addr))

    def due(self, now: float) -> list[tuple[bytes, Any]]:
        frames = []
        while self.out and self.out[0][0] <= now:
            _, _, frame, addr = heapq.heappop(self.out)
            frames.append((frame, addr))
        return frames

    # -- real time ---------------------------------------------------------------------------------------
    def serve(
        self,
        port: int,
        host: str = "127.0.0.1",
        stop: threading.Event | None = None,
        ready: Callable[[int], None] | None = None,
        realtime: bool = False,
    ) -> None:
        """Bind, then run the device in real time until ``stop`` is set (or forever).

        ``realtime``: put this thread on SCHED_FIFO (as the engine's loop is), so that its watchdog keeps
        its 50 ms on a loaded machine; refused quietly where not permitted (the outcome is in
        ``self.realtime``). Every wait ends at the next period or at the watchdog's deadline, whichever
        comes first."""
        fam = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(fam, socket.SOCK_DGRAM)
        sock.bind((host, port))
        sock.setblocking(False)
        self.port = sock.getsockname()[1]
        self.realtime = _try_fifo() if realtime else "not requested"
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
                    wake = deadline
                    for due in (self.watchdog_due(), self.out[0][0] if self.out else None):
                        if due is not None and due < wake:
                            wake = due
                    r, _, _ = select.select([sock], [], [], max(0.0, wake - now))
                    if r:
                        while True:
                            try:
                                data, addr = sock.recvfrom(2048)
                            except (BlockingIOError, InterruptedError):
                                break
                            except OSError:
                                break
                            self.receive(data, addr, time.monotonic())
                    now = time.monotonic()
                    self.deliver(now)
                    self.check_watchdog(now)
                    self._send_due(sock, now)
                    if now >= deadline:
                        break
                now = time.monotonic()
                late = int((now - deadline) / self.dt)
                k += 1 + max(0, late)
                self.tick(now)
                self._send_due(sock, now)
        finally:
            sock.close()

    def _send_due(self, sock: socket.socket, now: float) -> None:
        for frame, addr in self.due(now):
            try:
                sock.sendto(frame, addr)
                self.stats["tx"] += 1
            except OSError:
                pass


def _try_fifo(priority: int = EMULATOR_RT_PRIORITY) -> str:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (PermissionError, OSError, AttributeError) as exc:
        return f"SCHED_OTHER (SCHED_FIFO refused: {exc.__class__.__name__})"


def _addr_text(addr: Any) -> str:
    try:
        return f"{addr[0]}:{addr[1]}"
    except (TypeError, IndexError):
        return str(addr)


def json_events(stream: Any = None) -> Callable[[dict[str, Any]], None]:
    out = stream or sys.stdout

    def emit(ev: dict[str, Any]) -> None:
        out.write(json.dumps(ev) + "\n")
        out.flush()

    return emit
