"""``NetworkArm``: the arm behind a valve/sensor board, over the UDP protocol of docs/device-protocol.md.

The socket is connected to the device (datagrams from anyone else are dropped by the kernel) and
non-blocking: ``read`` drains whatever arrived and keeps the newest valid measurement; malformed, corrupt,
stale and duplicated frames are counted and dropped, never raised.

- **Link epochs.** Every ``open`` picks a new random epoch; the device's frames carry its own. A frame
  with a new device epoch (the device restarted) resets the sequence tracking at once, and reports the
  device vented once (the host never assumes the muscles are where it left them).
- **Age of the data (WDG-3).** Each measurement echoes the ``t_ns`` of the newest frame the device had
  from this host and how long it had held it when it measured: ``now - echo_t_ns - echo_hold_ns`` bounds
  the measurement's age from above (it adds the command's one-way delay), whatever the clocks' offset. A
  constant link delay therefore shows in ``age_s``, not only a gap between arrivals.
- **Claim (FLT-4).** The device obeys one host at a time. ``open`` claims it (a VENT frame) and waits for
  its answer: a BUSY frame means another host holds it, and ``open`` raises :class:`DeviceClaimed`. A BUSY
  later (the device was taken while this host was silent) raises ``FLAG_LINK_ERROR`` and shows in
  :meth:`link_status`. ``close`` releases the device (RELEASE frames, which vent it).

Many bad frames in a row also raise ``FLAG_LINK_ERROR`` (FLT-2); the device's own watchdog vent shows as
``FLAG_DEVICE_VENTED``.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import time
from typing import Any

from backend.arms import protocol as P
from backend.arms.base import FLAG_DEVICE_VENTED, FLAG_LINK_ERROR, ArmBase, ArmReading

BAD_IN_A_ROW_LIMIT = 25  # consecutive malformed frames that mean the link is broken
CLAIM_TIMEOUT_S = 0.5  # how long ``open`` waits for the device to answer its claim
CLAIM_RESEND_S = 0.01  # the claim's VENT frame is repeated this often while waiting (it is UDP)
UNKNOWN_AGE_S = 1e9  # a measurement whose age cannot be bounded is treated as infinitely old


class DeviceClaimed(RuntimeError):
    """The device is driven by another host (FLT-4)."""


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
        claim_timeout_s: float = CLAIM_TIMEOUT_S,
    ):
        if not 1 <= int(port) <= 65535:
            raise ValueError(f"port={port!r} is outside the allowed range [1, 65535]")
        if not 0.0 <= claim_timeout_s <= 10.0:
            raise ValueError(f"claim_timeout_s={claim_timeout_s!r} is outside the allowed range [0, 10] s")
        self.addr = (host, int(port))
        self.url = f"udp://{host}:{int(port)}"
        self.rate_hz = rate_hz
        self.sample_period_s = 1.0 / device_rate_hz
        # the age a measurement has by the link's sampling alone: the device takes it up to one device
        # period after the command it echoes, the host reads it up to one host period after it arrived
        self.age_allowance_s = 1.0 / rate_hz + 1.0 / device_rate_hz
        self.device_range_deg = device_range_deg
        self.claim_timeout_s = claim_timeout_s
        self.sock: socket.socket | None = None
        self.epoch = 0
        self.tx_seq = 0
        self.rx = P.SeqTracker()
        self.claim = "closed"  # closed | waiting | held | refused | released
        self._open_ns = 0
        self._last: P.Frame | None = None
        self._rx_ns = 0
        self._age_s = UNKNOWN_AGE_S
        self._bad_in_a_row = 0
        self._restart_unreported = False
        self.stats: dict[str, int] = {
            "rx_ok": 0,
            "rx_stale": 0,
            **{f"rx_{k}": 0 for k in P.MALFORMED_KINDS},
            "rx_unexpected": 0,
            "rx_not_ours": 0,
            "rx_busy": 0,
            "rx_bad_echo": 0,
            "device_restarts": 0,
            "tx": 0,
            "tx_errors": 0,
            "rx_errors": 0,
        }

    @property
    def bad_frames(self) -> int:
        return sum(self.stats[f"rx_{k}"] for k in P.MALFORMED_KINDS)

    # -- link ------------------------------------------------------------------------------------------
    def open(self) -> None:
        """Connect, pick a new link epoch and claim the device. Raises :class:`DeviceClaimed` when
        another host holds it; a device that does not answer yet is waited for by the freshness check."""
        if self.sock is not None:
            return
        fam = socket.AF_INET6 if ":" in self.addr[0] else socket.AF_INET
        s = socket.socket(fam, socket.SOCK_DGRAM)
        s.setblocking(False)
        s.connect(self.addr)
        self.sock = s
        self.epoch = P.new_epoch()
        self.tx_seq = 0
        self.rx.reset()
        self._last, self._rx_ns, self._age_s = None, 0, UNKNOWN_AGE_S
        self._bad_in_a_row = 0
        self._restart_unreported = False
        self._open_ns = time.monotonic_ns()
        self.claim = "waiting"
        self._claim()

    def _claim(self) -> None:
        assert self.sock is not None
        deadline = time.monotonic() + self.claim_timeout_s
        next_tx = 0.0
        # BUSY answers are waited through until the deadline: the holder may be this host's dead
        # predecessor, whose claim lapses 50 ms after its last frame
        while self.claim != "held":
            now = time.monotonic()
            if now >= deadline:
                break  # no answer (yet): nothing is driven until fresh measurements arrive
            if now >= next_tx:
                self._send(P.VENT)
                next_tx = now + CLAIM_RESEND_S
            select.select([self.sock], [], [], max(0.0, min(deadline, next_tx) - now))
            self._drain()
        if self.claim == "refused":
            msg = self.refusal()
            self.close(release=False)
            self.claim = "refused"
            raise DeviceClaimed(msg)

    def refusal(self) -> str:
        return (
            f"the device at {self.url} is driven by another host and obeys one host at a time (FLT-4): "
            "stop the other server, or wait until it releases the device (it does when it stops, or "
            "50 ms after it goes silent)"
        )

    def close(self, release: bool = True) -> None:
        if self.sock is not None:
            if release and self.claim == "held":
                with contextlib.suppress(OSError):
                    for _ in range(3):  # leaving releases the device, which vents: more than once (UDP)
                        self._send(P.RELEASE)
            self.sock.close()
            self.sock = None
            self.claim = "released" if release else "closed"

    def _send(self, ftype: int, values: tuple[float, ...] = ()) -> None:
        if self.sock is None:
            self.open()
        assert self.sock is not None
        self.tx_seq = (self.tx_seq + 1) & 0xFFFFFFFF
        now = time.monotonic_ns()
        last = self._last
        frame = P.encode(
            ftype,
            self.tx_seq,
            now,
            values,
            ack_seq=self.rx.seq or 0,
            epoch=self.epoch,
            peer_epoch=self.rx.epoch,
            echo_t_ns=last.t_ns if last is not None else 0,
            echo_hold_ns=now - self._rx_ns if last is not None else 0,
        )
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

    def _drain(self) -> None:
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
            if f.type not in P.DEVICE_TYPES:
                st["rx_unexpected"] += 1
                continue
            if f.peer_epoch != self.epoch:
                st["rx_not_ours"] += 1  # an answer to another host, or to this host before it reopened
                continue
            if f.type == P.BUSY:
                st["rx_busy"] += 1
                self.claim = "refused"
                continue
            restarts = self.rx.restarts
            if not self.rx.accept(f):
                st["rx_stale"] += 1  # duplicated, reordered, or from before the device restarted
                continue
            if self.rx.restarts != restarts:  # a new device epoch: the device restarted (vented)
                st["device_restarts"] += 1
                self._restart_unreported = True
            st["rx_ok"] += 1
            self.claim = "held"
            self._last = f
            self._rx_ns = time.monotonic_ns()

    def read(self) -> ArmReading:
        if self.sock is None:
            self.open()
        self._drain()
        flags = FLAG_LINK_ERROR if self._bad_in_a_row >= BAD_IN_A_ROW_LIMIT else 0
        if self.claim == "refused":
            flags |= FLAG_LINK_ERROR
        last = self._last
        if last is None:  # nothing yet: a plausible vented reading that is infinitely old (stale)
            self._age_s = UNKNOWN_AGE_S
            return ArmReading(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, flags, UNKNOWN_AGE_S)
        if last.flags & (P.DEV_WATCHDOG_VENTED | P.DEV_HW_ESTOP) or self._restart_unreported:
            flags |= FLAG_DEVICE_VENTED
            self._restart_unreported = False
        now = time.monotonic_ns()
        echo = last.echo_t_ns
        if echo < self._open_ns or echo > now:  # not a time this host sent: the age is unknown
            self.stats["rx_bad_echo"] += 1
            age = UNKNOWN_AGE_S
        else:  # never younger than its arrival
            age = max(now - echo - last.echo_hold_ns, now - self._rx_ns) * 1e-9
        self._age_s = age
        th, x1, x2, p1, p2 = last.values
        return ArmReading(last.t_ns * 1e-9, th, x1, x2, p1, p2, flags, age)

    def link_status(self) -> dict[str, Any]:
        """The link as ``GET /api/engine`` shows it (read from any thread: plain values only)."""
        claim = self.claim
        return {
            "device": self.url,
            "claim": claim,
            "message": self.refusal() if claim == "refused" else None,
            "host_epoch": f"{self.epoch:016x}" if self.epoch else None,
            "device_epoch": f"{self.rx.epoch:016x}" if self.rx.epoch else None,
            "device_restarts": self.stats["device_restarts"],
            "data_age_ms": None if self._age_s >= UNKNOWN_AGE_S else round(self._age_s * 1e3, 3),
            "age_allowance_ms": round(self.age_allowance_s * 1e3, 3),
        }
