"""``NetworkArm``: the arm behind a valve/sensor board, over the UDP protocol of docs/device-protocol.md.

The socket is connected to the device (datagrams from anyone else are dropped by the kernel) and
non-blocking. The link's code is compiled (``backend/arms/udp_link.py``: codec, CRC, sequence checks,
claim, age, libc ``send``/``recv``) and the same kernels serve both loop drivers: inside the compiled,
``nogil`` period (``run_compiled``), and from Python (``read``/``command``/``vent``). A read drains
whatever arrived and keeps the newest valid measurement; malformed, corrupt, stale and duplicated frames
are counted and dropped, never raised.

- **Link epochs.** Every ``open`` picks a new random epoch; the device's frames carry its own. A frame
  with a new device epoch (the device restarted) resets the sequence tracking at once, and reports the
  device vented once (the host never assumes the muscles are where it left them).
- **Age of the data (WDG-3).** Each measurement echoes the ``t_ns`` of the newest frame the device had
  from this host and how long it had held it when it measured: ``now - echo_t_ns - echo_hold_ns`` bounds
  the measurement's age from above (it adds the command's one-way delay), whatever the clocks' offset. A
  constant link delay therefore shows in ``age_s``, not only a gap between arrivals.
- **Claim (FLT-4).** The device obeys one host at a time. ``open`` claims it (VENT frames) and waits for
  its answer: BUSY until the timeout means another host holds it, and ``open`` raises
  :class:`DeviceClaimed`. A BUSY later (the device was taken while this host was silent) raises
  ``FLAG_LINK_ERROR`` and shows in :meth:`link_status`. ``close`` releases the device (RELEASE frames,
  which vent it).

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

import numpy as np

from backend.arms import protocol as P
from backend.arms import udp_link as U
from backend.arms.base import ArmBase, ArmReading

BAD_IN_A_ROW_LIMIT = U.BAD_IN_A_ROW_LIMIT  # consecutive malformed frames that mean the link is broken
CLAIM_TIMEOUT_S = 0.5  # how long ``open`` waits for the device to answer its claim
CLAIM_RESEND_S = 0.01  # the claim's VENT frame is repeated this often while waiting (it is UDP)
UNKNOWN_AGE_S = U.UNKNOWN_AGE_S  # a measurement whose age cannot be bounded is infinitely old
SPIN_NS = 80_000  # the compiled period sleeps to its deadline minus this, then spins (as the sim's)


class DeviceClaimed(RuntimeError):
    """The device is driven by another host (FLT-4)."""


class NetworkArm(ArmBase):
    name = "udp"
    supports_compiled_loop = True

    def __init__(
        self,
        host: str,
        port: int,
        rate_hz: int = 1000,
        device_rate_hz: float = 1000.0,
        device_range_deg: tuple[float, float] = (-10.0, 60.0),
        claim_timeout_s: float = CLAIM_TIMEOUT_S,
        compiled: bool = True,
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
        self.supports_compiled_loop = bool(compiled)
        self.sock: socket.socket | None = None
        self.a = U.new_arrays()
        self.LS = self.a["LS"]
        self._m = np.zeros(8)
        self._ctl: Any = None
        self._ir: np.ndarray | None = None
        self._scratch: dict[str, np.ndarray] = {}

    # -- state, from any thread (plain reads of the link's arrays) -----------------------------------
    @property
    def epoch(self) -> int:
        return U.to_u64(int(self.LS[U.LS_EPOCH]))

    @property
    def device_epoch(self) -> int:
        return U.to_u64(int(self.LS[U.LS_PEER_EPOCH]))

    @property
    def claim(self) -> str:
        return U.CLAIM_NAMES[int(self.LS[U.LS_CLAIM])]

    @property
    def stats(self) -> dict[str, int]:
        LS = self.LS
        return {name: int(LS[U.C_BASE + i]) for i, name in enumerate(U.COUNTERS)}

    @property
    def bad_frames(self) -> int:
        s = self.stats
        return sum(s[f"rx_{k}"] for k in U.KINDS)

    # -- link ------------------------------------------------------------------------------------------
    def open(self) -> None:
        """Connect, pick a new link epoch and claim the device. Raises :class:`DeviceClaimed` when
        another host holds it; a device that does not answer yet is waited for by the freshness check."""
        if self.sock is not None:
            return
        problem = U.self_test()
        if problem is not None:  # never drive a device through a codec that disagrees with the protocol
            raise RuntimeError(f"the device link's compiled codec failed its self-test: {problem}")
        fam = socket.AF_INET6 if ":" in self.addr[0] else socket.AF_INET
        s = socket.socket(fam, socket.SOCK_DGRAM)
        s.setblocking(False)
        s.connect(self.addr)
        self.sock = s
        LS = self.LS
        counters = LS[U.C_BASE :].copy()  # the counters run on across reopenings
        LS[:] = 0
        LS[U.C_BASE :] = counters
        LS[U.LS_FD] = s.fileno()
        LS[U.LS_EPOCH] = U.to_i64(P.new_epoch())
        LS[U.LS_OPEN_NS] = time.monotonic_ns()
        LS[U.LS_CLAIM] = U.CL_WAITING
        self._claim()

    def _claim(self) -> None:
        assert self.sock is not None
        deadline = time.monotonic() + self.claim_timeout_s
        next_tx = 0.0
        # BUSY answers are waited through until the deadline: the holder may be this host's dead
        # predecessor, whose claim lapses 50 ms after its last frame
        while self.LS[U.LS_CLAIM] != U.CL_HELD:
            now = time.monotonic()
            if now >= deadline:
                break  # no answer (yet): nothing is driven until fresh measurements arrive
            if now >= next_tx:
                self._send(U.VENT)
                next_tx = now + CLAIM_RESEND_S
            select.select([self.sock], [], [], max(0.0, min(deadline, next_tx) - now))
            self._drain()
        if self.LS[U.LS_CLAIM] == U.CL_REFUSED:
            msg = self.refusal()
            self.close(release=False)
            self.LS[U.LS_CLAIM] = U.CL_REFUSED
            raise DeviceClaimed(msg)

    def refusal(self) -> str:
        return (
            f"the device at {self.url} is driven by another host and obeys one host at a time (FLT-4): "
            "stop the other server, or wait until it releases the device (it does when it stops, or "
            "50 ms after it goes silent)"
        )

    def close(self, release: bool = True) -> None:
        if self.sock is not None:
            if release and self.LS[U.LS_CLAIM] == U.CL_HELD:
                for _ in range(3):  # leaving releases the device, which vents: more than once (UDP)
                    self._send(U.RELEASE)
            with contextlib.suppress(OSError):
                self.sock.close()
            self.sock = None
            self.LS[U.LS_FD] = -1
            self.LS[U.LS_CLAIM] = U.CL_RELEASED if release else U.CL_CLOSED

    def _send(self, ftype: int, p1: float = 0.0, p2: float = 0.0) -> None:
        if self.sock is None:
            self.open()
        a = self.a
        U.send_frame(self.LS, a["tx"], ftype, p1, p2, a["d8"], a["d8u"], a["ts"])

    def _drain(self) -> None:
        a = self.a
        U.drain(self.LS, a["LV"], a["rx"], a["F"], a["FV"], a["d8"], a["d8u"], a["ts"])

    def command(self, p1_bar: float, p2_bar: float) -> None:
        if not (math.isfinite(p1_bar) and math.isfinite(p2_bar)):
            self.vent()  # never send a non-finite command
            return
        self._send(U.CMD, float(p1_bar), float(p2_bar))

    def vent(self) -> None:
        self._send(U.VENT)

    def heartbeat(self) -> None:
        self._send(U.HEARTBEAT)

    def read(self) -> ArmReading:
        if self.sock is None:
            self.open()
        self._drain()
        m = self._m
        U.read_into(self.LS, self.a["LV"], m, self.a["ts"])
        return ArmReading(
            float(m[0]),
            float(m[1]),
            float(m[2]),
            float(m[3]),
            float(m[4]),
            float(m[5]),
            int(m[6]),
            float(m[7]),
        )

    def link_status(self) -> dict[str, Any]:
        """The link as ``GET /api/engine`` shows it (read from any thread: plain values only)."""
        claim = self.claim
        age_ns = int(self.LS[U.LS_AGE_NS])
        return {
            "device": self.url,
            "claim": claim,
            "message": self.refusal() if claim == "refused" else None,
            "host_epoch": f"{self.epoch:016x}" if self.epoch else None,
            "device_epoch": f"{self.device_epoch:016x}" if self.device_epoch else None,
            "device_restarts": int(self.LS[U.C_RESTARTS]),
            "data_age_ms": None if age_ns < 0 or not self.LS[U.LS_HAVE_LAST] else round(age_ns * 1e-6, 3),
            "age_allowance_ms": round(self.age_allowance_s * 1e3, 3),
            "driver": "compiled" if self.supports_compiled_loop else "python",
        }

    # -- compiled driver -------------------------------------------------------------------------
    def install_controller(self, host: Any, controller: Any) -> None:
        self._ctl = controller

    def run_compiled(self, host: Any, n: int) -> tuple[int, int]:
        from control_core.controllers.cmac import COLS_MAX
        from control_core.controllers.joint import CS_LEN, OUT_LEN

        if host.clock.virtual:
            raise ValueError("the networked device runs in real time only (no virtual clock)")
        if self.sock is None:
            self.open()
        if self._ir is None:
            self._ir = np.zeros(U.NIR, dtype=np.int64)
            self._ir[U.IR_NEXT] = host.clock.now_ns()
            self._ir[U.IR_SPIN] = SPIN_NS
            self._scratch = {
                "cmeas": np.zeros(3),
                "cref": np.zeros(3),
                "cols": np.zeros(COLS_MAX),
                "cout": np.zeros(OUT_LEN),
                "cs": np.zeros(CS_LEN),
                "w": np.zeros(1),
                "cp": np.zeros(1),
            }
        ir = self._ir
        if host._reanchor:
            ir[U.IR_REANCHOR] = 1
            host._reanchor = False
        ctl = self._ctl
        sc = self._scratch
        if ctl is None:  # nothing loaded yet: the controller arrays are never used while vented
            cs, w1, w2, cp = sc["cs"], sc["w"], sc["w"], sc["cp"]
        else:
            cs, w1, w2, cp = ctl.state, ctl.w1, ctl.w2, ctl.packed
        a = self.a
        act, k = U.run_udp(
            n,
            host.S,
            host.K,
            host.MB,
            host.L,
            host.plan,
            host.HS,
            host.G,
            host.GSTAGE,
            host.M,
            host.U,
            host.RING,
            host.H,
            host.ts,
            ir,
            self.LS,
            a["LV"],
            a["rx"],
            a["tx"],
            a["F"],
            a["FV"],
            a["d8"],
            a["d8u"],
            cs,
            w1,
            w2,
            cp,
            sc["cmeas"],
            sc["cref"],
            sc["cols"],
            sc["cout"],
        )
        return int(act), int(k)


def check_device_free(host: str, port: int, claim_timeout_s: float = CLAIM_TIMEOUT_S) -> None:
    """Before a server starts (``rehab serve``): raise ``ValueError`` with one line if the device at
    ``udp://host:port`` is driven by another host (FLT-4). A free device is claimed and released (it is
    vented and stays so); one that does not answer is left to the engine's freshness check."""
    arm = NetworkArm(host, port, claim_timeout_s=claim_timeout_s)
    try:
        arm.open()
    except DeviceClaimed as exc:
        raise ValueError(str(exc)) from None
    arm.close()
