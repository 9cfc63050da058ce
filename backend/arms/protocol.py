"""The device protocol (docs/device-protocol.md): binary UDP frames with a versioned header, sequence
numbers, timestamps and a CRC32.

Frame (little-endian)::

    offset size  field
    0      2     magic        b"RP"
    2      1     version      1
    3      1     type         MEAS=1 (device->host), CMD=2, HEARTBEAT=3, VENT=4 (host->device)
    4      4     seq          u32, per sender and type-independent, +1 per frame (wraps)
    8      8     t_ns         u64, sender's monotonic clock [ns]
    16     4     ack_seq      u32, the last seq received from the peer (0: none)
    20     2     length       u16, payload bytes
    22     2     flags        u16 (MEAS: device flags, below; others 0)
    24     n     payload
    24+n   4     crc32        u32, zlib.crc32 of bytes [0, 24+n)

Payloads: MEAS ``<5d`` theta_deg, x1_m, x2_m, p1_bar, p2_bar (40 bytes); CMD ``<2d`` p1_bar, p2_bar
(16 bytes); HEARTBEAT and VENT: empty. Anything else (wrong magic, version, type, length, CRC) is a
malformed frame: counted and dropped by the receiver, never an exception.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

MAGIC = b"RP"
VERSION = 1
MEAS, CMD, HEARTBEAT, VENT = 1, 2, 3, 4
TYPE_NAMES = {MEAS: "meas", CMD: "cmd", HEARTBEAT: "heartbeat", VENT: "vent"}
HEADER = struct.Struct("<2sBBIQIHH")
HEADER_LEN = HEADER.size  # 24
CRC = struct.Struct("<I")
MEAS_PAYLOAD = struct.Struct("<5d")
CMD_PAYLOAD = struct.Struct("<2d")
PAYLOAD_LEN = {MEAS: MEAS_PAYLOAD.size, CMD: CMD_PAYLOAD.size, HEARTBEAT: 0, VENT: 0}
MAX_FRAME = HEADER_LEN + 64 + CRC.size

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


class FrameError(ValueError):
    """A malformed frame; ``kind`` is the counter it goes to (short, magic, version, type, length, crc)."""

    def __init__(self, kind: str, msg: str):
        super().__init__(msg)
        self.kind = kind


def encode(
    ftype: int, seq: int, t_ns: int, values: tuple[float, ...] = (), ack_seq: int = 0, flags: int = 0
) -> bytes:
    if ftype == MEAS:
        payload = MEAS_PAYLOAD.pack(*values)
    elif ftype == CMD:
        payload = CMD_PAYLOAD.pack(*values)
    elif ftype in (HEARTBEAT, VENT):
        payload = b""
    else:
        raise ValueError(f"unknown frame type {ftype}")
    head = HEADER.pack(
        MAGIC,
        VERSION,
        ftype,
        seq & 0xFFFFFFFF,
        t_ns & 0xFFFFFFFFFFFFFFFF,
        ack_seq & 0xFFFFFFFF,
        len(payload),
        flags & 0xFFFF,
    )
    body = head + payload
    return body + CRC.pack(zlib.crc32(body))


def decode(data: bytes) -> Frame:
    """Parse and check one frame; raises :class:`FrameError` naming what is wrong."""
    n = len(data)
    if n < HEADER_LEN + CRC.size:
        raise FrameError("short", f"frame of {n} bytes is shorter than {HEADER_LEN + CRC.size}")
    if n > MAX_FRAME:
        raise FrameError("length", f"frame of {n} bytes is longer than {MAX_FRAME}")
    magic, version, ftype, seq, t_ns, ack, length, flags = HEADER.unpack_from(data, 0)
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
    if ftype == MEAS:
        values = MEAS_PAYLOAD.unpack_from(data, HEADER_LEN)
    elif ftype == CMD:
        values = CMD_PAYLOAD.unpack_from(data, HEADER_LEN)
    else:
        values = ()
    return Frame(ftype, seq, t_ns, ack, flags, values)


def seq_newer(seq: int, last: int | None) -> bool:
    """True if ``seq`` comes after ``last`` (serial-number arithmetic on u32, RFC 1982)."""
    if last is None:
        return True
    d = (seq - last) & 0xFFFFFFFF
    return 0 < d < 0x80000000
