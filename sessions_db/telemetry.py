"""Compressed full-rate telemetry chunks (format ``rt1``; the reference is docs/data.md).

A chunk holds up to 1 s of samples of every channel. Each channel is encoded on its own:

* ``qd``: quantised deltas. ``k = round(x / q)`` (int64), the first value kept and the rest replaced by
  their differences, stored as int32 when every delta fits (int64 otherwise), bytes shuffled (all first
  bytes, then all second bytes, ...) and zlib-compressed. Decoding is exact up to ``q / 2``; ``q`` comes
  from :data:`QUANTA` by the channel's unit suffix and is finer than the sensor's resolution.
* ``raw``: the values as float64 (or the array's own float32), byte-shuffled and zlib-compressed:
  lossless. Used for channels with no known unit, and for any chunk of a channel with a non-finite value
  or a value too large to quantise exactly.

Layout: ``b"RT2"``, a 4-byte little-endian header length, the zlib-compressed JSON header
``{"n": samples, "ch": [[name, codec, q, dtype, nbytes], ...]}``, then the channel blobs in order
(``b"RT1"``: the same with a plain JSON header; still decoded).
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Mapping

import numpy as np

MAGIC = b"RT1"  # plain JSON header
MAGIC2 = b"RT2"  # zlib-compressed JSON header (written since the header was ~4 % of a chunk)
ENCODING = "rt1"
ZLEVEL = 6

# Quantum per channel: exact names first, then the unit suffix of the name (longest suffix first).
# Integer-valued channels of the engine (backend/engine/layout.py CHANNELS) are stored exactly (q = 1).
EXACT_QUANTA: dict[str, float] = {"t_s": 1e-6, "session": 1.0, "state": 1.0, "flags": 1.0}
SUFFIX_QUANTA: tuple[tuple[str, float], ...] = (
    ("_deg_s2", 1e-2),  # deg/s^2
    ("_deg_s", 1e-3),  # deg/s
    ("_deg", 1e-3),  # deg
    ("_bar", 1e-4),  # bar (0.1 mbar)
    ("_m", 1e-6),  # m (1 um)
    ("_us", 1.0),  # us (timing channels: the loop measures lateness in 1 us bins)
    ("_s", 1e-6),  # s
    ("_nm", 1e-4),  # N m
    ("_n", 1e-3),  # N
)
PREFIX_QUANTA: tuple[tuple[str, float], ...] = (("u_", 1e-4),)  # controller parts, bar
_EXACT_LIMIT = 2.0**52


def quantum_for(name: str) -> float | None:
    if name in EXACT_QUANTA:
        return EXACT_QUANTA[name]
    for suffix, q in SUFFIX_QUANTA:
        if name.endswith(suffix):
            return q
    for prefix, q in PREFIX_QUANTA:
        if name.startswith(prefix):
            return q
    return None


def _shuffle(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).view(np.uint8).reshape(-1, a.dtype.itemsize).T.tobytes()


def _unshuffle(b: bytes, dtype: np.dtype, n: int) -> np.ndarray:
    return np.frombuffer(b, np.uint8).reshape(dtype.itemsize, n).T.copy().view(dtype).reshape(n)


def _encode_channel(name: str, x: np.ndarray) -> tuple[list[object], bytes]:
    x = np.asarray(x).reshape(-1)
    if x.dtype == np.bool_:
        x = x.astype(np.int64)
    q = 1.0 if np.issubdtype(x.dtype, np.integer) else quantum_for(name)
    if q is not None and x.size:
        xf = x.astype(np.float64)
        k = np.rint(xf / q)
        if np.all(np.isfinite(k)) and float(np.max(np.abs(k))) < _EXACT_LIMIT:
            ki = k.astype(np.int64)
            d = np.empty_like(ki)
            d[0] = ki[0]
            np.subtract(ki[1:], ki[:-1], out=d[1:])
            dt = (
                np.int32
                if (np.max(d) <= np.iinfo(np.int32).max and np.min(d) >= np.iinfo(np.int32).min)
                else np.int64
            )
            blob = zlib.compress(_shuffle(d.astype(dt)), ZLEVEL)
            return [name, "qd", q, np.dtype(dt).str, len(blob)], blob
    raw = x.astype(np.float32 if x.dtype == np.float32 else np.float64)
    blob = zlib.compress(_shuffle(raw), ZLEVEL)
    return [name, "raw", None, raw.dtype.str, len(blob)], blob


def encode_chunk(channels: Mapping[str, np.ndarray]) -> tuple[bytes, int]:
    """Encode one chunk; returns ``(data, n_samples)``. Every channel must have the same length."""
    lengths = {int(np.asarray(v).size) for v in channels.values()}
    if len(lengths) > 1:
        raise ValueError(f"telemetry channels differ in length: {sorted(lengths)}")
    n = lengths.pop() if lengths else 0
    entries, blobs = [], []
    for name, values in channels.items():
        entry, blob = _encode_channel(name, values)
        entries.append(entry)
        blobs.append(blob)
    header = zlib.compress(json.dumps({"n": n, "ch": entries}, separators=(",", ":")).encode(), ZLEVEL)
    return MAGIC2 + struct.pack("<I", len(header)) + header + b"".join(blobs), n


def decode_chunk(data: bytes) -> dict[str, np.ndarray]:
    if data[:3] not in (MAGIC, MAGIC2):
        raise ValueError("not an rt1 telemetry chunk")
    (hlen,) = struct.unpack("<I", data[3:7])
    raw_header = data[7 : 7 + hlen]
    header = json.loads(zlib.decompress(raw_header) if data[:3] == MAGIC2 else raw_header)
    n = int(header["n"])
    pos = 7 + hlen
    out: dict[str, np.ndarray] = {}
    for name, codec, q, dtype, nbytes in header["ch"]:
        raw = zlib.decompress(data[pos : pos + nbytes])
        pos += nbytes
        arr = _unshuffle(raw, np.dtype(dtype), n)
        if codec == "qd":
            k = np.cumsum(arr.astype(np.int64))
            out[name] = k.astype(np.float64) * q
        else:
            out[name] = arr.astype(np.float64)
    return out


def concat(chunks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    if not chunks:
        return {}
    names = list(chunks[0])
    return {k: np.concatenate([c[k] for c in chunks if k in c]) for k in names}
