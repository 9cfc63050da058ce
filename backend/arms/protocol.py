"""The device protocol (docs/device-protocol.md): binary UDP frames with a versioned header, link epochs,
sequence numbers, a round-trip timestamp echo and a CRC32.

Frame (little-endian)::

    offset size  field
    0      2     magic        b"RP"
    2      1     version      2
    3      1     type         MEAS=1, BUSY=6 (device->host); CMD=2, HEARTBEAT=3, VENT=4, RELEASE=5
    4      4     seq          u32, per sender and type-independent, +1 per frame (wraps)
    8      8     t_ns         u64, sender's monotonic clock [ns]
    16     4     ack_seq      u32, the last seq received from the peer (0: none)
    20     2     length       u16, payload bytes
    22     2     flags        u16 (MEAS: device flags, below; others 0)
    24     8     epoch        u64, the sender's link epoch (random, non-zero, new at every start)
    32     8     peer_epoch   u64, the epoch of the peer this frame answers (0: none)
    40     8     echo_t_ns    u64, t_ns of the newest valid frame received from that peer (0: none)
    48     8     echo_hold_ns u64, time from that frame's arrival to building this frame [ns, sender's clock]
    56     n     payload
    56+n   4     crc32        u32, zlib.crc32 of bytes [0, 56+n)

Payloads: MEAS ``<5d`` theta_deg, x1_m, x2_m, p1_bar, p2_bar (40 bytes); CMD ``<2d`` p1_bar, p2_bar
(16 bytes); HEARTBEAT, VENT, RELEASE, BUSY: empty. Anything else (wrong magic, version, type, length,
CRC, a zero epoch) is a malformed frame: counted and dropped by the receiver, never an exception.
"""

from __future__ import annotations

import secrets
import struct
import zlib
from dataclasses import dataclass

MAGIC = b"RP"
VERSION = 2
MEAS, CMD, HEARTBEAT, VENT, RELEASE, BUSY = 1, 2, 3, 4, 5, 6
TYPE_NAMES = {
    MEAS: "meas",
    CMD: "cmd",
    HEARTBEAT: "heartbeat",
    VENT: "vent",
    RELEASE: "release",
    BUSY: "busy",
}
HOST_TYPES = frozenset((CMD, HEARTBEAT, VENT, RELEASE))  # what a host sends
DEVICE_TYPES = frozenset((MEAS, BUSY))  # what a device sends
HEADER = struct.Struct("<2sBBIQIHHQQQQ")
HEADER_LEN = HEADER.size  # 56
CRC = struct.Struct("<I")
MEAS_PAYLOAD = struct.Struct("<5d")
CMD_PAYLOAD = struct.Struct("<2d")
PAYLOAD_LEN = {
    MEAS: MEAS_PAYLOAD.size,
    CMD: CMD_PAYLOAD.size,
    HEARTBEAT: 0,
    VENT: 0,
    RELEASE: 0,
    BUSY: 0,
}
MAX_FRAME = HEADER_LEN + 64 + CRC.size
U64 = 0xFFFFFFFFFFFFFFFF

# MEAS flags (device state)
DEV_VALVES_ENABLED = 1  # the valves follow commands (not vented)
DEV_WATCHDOG_VENTED = 2  # vented by its own 50 ms watchdog (latched until a VENT frame)
DEV_HW_ESTOP = 4  # the hardware e-stop / dump valve is open
DEV_CMD_REJECTED = 8  # the last command frame was refused (out of range or non-finite)


@dataclass(frozen=True, slots=True)
class Frame:
    type: int
    seq: int
    t_ns: int
    ack_seq: int
    flags: int
    values: tuple[float, ...]
    epoch: int = 1
    peer_epoch: int = 0
    echo_t_ns: int = 0
    echo_hold_ns: int = 0


class FrameError(ValueError):
    """A malformed frame; ``kind`` is the counter it goes to (short, magic, version, type, length, crc,
    epoch)."""

    def __init__(self, kind: str, msg: str):
        super().__init__(msg)
        self.kind = kind


MALFORMED_KINDS = ("short", "magic", "version", "type", "length", "crc", "epoch")


def new_epoch() -> int:
    """A random non-zero 64-bit link epoch (one per start of either end)."""
    while True:
        e = secrets.randbits(64)
        if e:
            return e


def encode(
    ftype: int,
    seq: int,
    t_ns: int,
    values: tuple[float, ...] = (),
    ack_seq: int = 0,
    flags: int = 0,
    *,
    epoch: int = 1,
    peer_epoch: int = 0,
    echo_t_ns: int = 0,
    echo_hold_ns: int = 0,
) -> bytes:
    if ftype == MEAS:
        payload = MEAS_PAYLOAD.pack(*values)
    elif ftype == CMD:
        payload = CMD_PAYLOAD.pack(*values)
    elif ftype in PAYLOAD_LEN:
        payload = b""
    else:
        raise ValueError(f"unknown frame type {ftype}")
    if not 0 < epoch <= U64:
        raise ValueError(f"epoch={epoch!r} must be a non-zero u64")
    head = HEADER.pack(
        MAGIC,
        VERSION,
        ftype,
        seq & 0xFFFFFFFF,
        t_ns & U64,
        ack_seq & 0xFFFFFFFF,
        len(payload),
        flags & 0xFFFF,
        epoch,
        peer_epoch & U64,
        echo_t_ns & U64,
        min(max(0, echo_hold_ns), U64),
    )
    body = head + payload
    return body + CRC.pack(zlib.crc32(body))


def decode(data: bytes) -> Frame:
    """Parse and check one frame; raises :class:`FrameError` naming what is wrong."""
    n = len(data)
    if n < HEADER_LEN + CRC.size:
        # a version-1 peer's frames are shorter than this header: name the version when it is readable
        if n >= 4 and data[:2] == MAGIC and data[2] != VERSION:
            raise FrameError("version", f"protocol version {data[2]} (this side speaks {VERSION})")
        raise FrameError("short", f"frame of {n} bytes is shorter than {HEADER_LEN + CRC.size}")
    if n > MAX_FRAME:
        raise FrameError("length", f"frame of {n} bytes is longer than {MAX_FRAME}")
    magic, version, ftype, seq, t_ns, ack, length, flags, epoch, peer, echo, hold = HEADER.unpack_from(
        data, 0
    )
    if magic != MAGIC:
        raise FrameError("magic", "bad magic")
    if version != VERSION:
        raise FrameError("version", f"protocol version {version} (this side speaks {VERSION})")
    if ftype not in PAYLOAD_LEN:
        raise FrameError("type", f"unknown frame type {ftype}")
    if length != PAYLOAD_LEN[ftype] or n != HEADER_LEN + length + CRC.size:
        raise FrameError("length", f"{TYPE_NAMES[ftype]} frame with payload {length} bytes in {n}")
    (crc,) = CRC.unpack_from(data, HEADER_LEN + length)
    if crc != zlib.crc32(memoryview(data)[: HEADER_LEN + length]):
        raise FrameError("crc", "CRC32 mismatch")
    if epoch == 0:
        raise FrameError("epoch", "link epoch 0 (a sender's epoch is never 0)")
    if ftype == MEAS:
        values = MEAS_PAYLOAD.unpack_from(data, HEADER_LEN)
    elif ftype == CMD:
        values = CMD_PAYLOAD.unpack_from(data, HEADER_LEN)
    else:
        values = ()
    return Frame(ftype, seq, t_ns, ack, flags, values, epoch, peer, echo, hold)


def seq_newer(seq: int, last: int | None) -> bool:
    """True if ``seq`` comes after ``last`` (serial-number arithmetic on u32, RFC 1982)."""
    if last is None:
        return True
    d = (seq - last) & 0xFFFFFFFF
    return 0 < d < 0x80000000


RETIRED_EPOCHS = 8  # a peer's previous epochs remembered: their late frames stay stale


class SeqTracker:
    """The receiving side's sequence check, per peer epoch: a frame with a new epoch (the peer restarted)
    resets the tracking at once; within one epoch only newer sequence numbers pass (duplicates and
    reordered frames are stale), and frames of an epoch it has left (still in flight when the peer
    restarted) are stale too."""

    __slots__ = ("epoch", "seq", "restarts", "retired")

    def __init__(self) -> None:
        self.epoch = 0
        self.seq: int | None = None
        self.restarts = 0  # epoch changes after the first one seen
        self.retired: list[int] = []

    def reset(self) -> None:
        """Forget the peer (a new claim): its next frame starts the tracking, whatever its epoch."""
        self.epoch, self.seq = 0, None
        self.retired.clear()

    def accept(self, f: Frame) -> bool:
        if f.epoch != self.epoch:
            if f.epoch in self.retired:
                return False
            if self.epoch:
                self.restarts += 1
                self.retired.append(self.epoch)
                del self.retired[:-RETIRED_EPOCHS]
            self.epoch, self.seq = f.epoch, f.seq
            return True
        if not seq_newer(f.seq, self.seq):
            return False
        self.seq = f.seq
        return True
