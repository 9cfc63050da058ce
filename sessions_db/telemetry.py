"""Compressed full-rate telemetry chunks (format ``rt1``; the reference is docs/data.md).

A chunk holds up to 1 s of samples of every channel. Each channel is encoded on its own:

* ``qd``: quantised deltas. ``k = round(x / q)`` (int64), the first value kept and the rest replaced by
  their differences, stored as int32 when every delta fits (int64 otherwise), bytes shuffled (all first
  bytes, then all second bytes, ...) and zlib-compressed. Decoding is exact up to ``q / 2``; ``q`` comes
  from :data:`QUANTA` by the channel's unit suffix and is finer than the sensor's resolution.
* ``qs``: like ``qd``, but of the residual ``k - sum(k of the reference channels)`` (:data:`SUM_OF`): the
  commanded pressures are stored against their CMAC and PID parts. Exact like ``qd``.
* ``raw``: the values as float64 (or the array's own float32), byte-shuffled and zlib-compressed:
  lossless. Used for channels with no known unit, and for any chunk of a channel with a non-finite value
  or a value too large to quantise exactly.

Layout: ``b"RT2"``, a 4-byte little-endian header length, the zlib-compressed JSON header
``{"n": samples, "ch": [[name, codec, q, dtype, nbytes(, refs)], ...]}``, then the channel blobs in order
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
# Channels that are (almost always) the sum of others plus a slowly varying term: the commanded pressure
# is the base pressure + the CMAC part + the PID part, clamped to 0-6 bar. They are stored as the delta
# code of their residual against the quantised sum ("qs"), which is nearly constant, so the PID's
# sample-to-sample noise is stored once instead of twice. Exact: the residual is an integer of the quanta.
SUM_OF: dict[str, tuple[str, ...]] = {
    "p1_cmd_bar": ("u_cmac1_bar", "u_pid1_bar"),
    "p2_cmd_bar": ("u_cmac2_bar", "u_pid2_bar"),
}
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


def _quantise(name: str, x: np.ndarray) -> tuple[float, np.ndarray] | None:
    """``(q, round(x / q))`` as int64, or None when the channel must be stored raw (no unit, non-finite)."""
    q = 1.0 if np.issubdtype(x.dtype, np.integer) else quantum_for(name)
    if q is None or not x.size:
        return None
    k = np.rint(x.astype(np.float64) / q)
    if not (np.all(np.isfinite(k)) and float(np.max(np.abs(k))) < _EXACT_LIMIT):
        return None
    return q, k.astype(np.int64)


def _delta_blob(k: np.ndarray) -> tuple[str, bytes]:
    d = np.empty_like(k)
    d[:1] = k[:1]
    np.subtract(k[1:], k[:-1], out=d[1:])
    i32 = np.iinfo(np.int32)
    dt = np.int32 if (d.size == 0 or (d.max() <= i32.max and d.min() >= i32.min)) else np.int64
    return np.dtype(dt).str, zlib.compress(_shuffle(d.astype(dt)), ZLEVEL)


def encode_chunk(channels: Mapping[str, np.ndarray]) -> tuple[bytes, int]:
    """Encode one chunk; returns ``(data, n_samples)``. Every channel must have the same length."""
    arrays = {}
    for name, values in channels.items():
        x = np.asarray(values).reshape(-1)
        arrays[name] = x.astype(np.int64) if x.dtype == np.bool_ else x
    lengths = {x.size for x in arrays.values()}
    if len(lengths) > 1:
        raise ValueError(f"telemetry channels differ in length: {sorted(lengths)}")
    n = lengths.pop() if lengths else 0
    quantised = {name: _quantise(name, x) for name, x in arrays.items()}
    ints = {name: qk[1] for name, qk in quantised.items() if qk is not None}
    entries: list[list[object]] = []
    blobs: list[bytes] = []
    for name, x in arrays.items():
        qk = quantised[name]
        if qk is None:
            raw = x.astype(np.float32 if x.dtype == np.float32 else np.float64)
            blob = zlib.compress(_shuffle(raw), ZLEVEL)
            entries.append([name, "raw", None, raw.dtype.str, len(blob)])
        else:
            q, k = qk
            refs = _sum_references(name, q, quantised)
            if refs:
                k = k - np.sum([ints[r] for r in refs], axis=0)
            dtype, blob = _delta_blob(k)
            entries.append(
                [name, "qs", q, dtype, len(blob), list(refs)] if refs else [name, "qd", q, dtype, len(blob)]
            )
        blobs.append(blob)
    header = zlib.compress(json.dumps({"n": n, "ch": entries}, separators=(",", ":")).encode(), ZLEVEL)
    return MAGIC2 + struct.pack("<I", len(header)) + header + b"".join(blobs), n


def _sum_references(
    name: str, q: float, quantised: Mapping[str, tuple[float, np.ndarray] | None]
) -> tuple[str, ...]:
    """The channels ``name`` is stored relative to: all present, quantised with the same ``q``."""
    refs = SUM_OF.get(name, ())
    ok = all((qk := quantised.get(r)) is not None and qk[0] == q and r not in SUM_OF for r in refs)
    return refs if refs and ok else ()


def decode_chunk(data: bytes) -> dict[str, np.ndarray]:
    if data[:3] not in (MAGIC, MAGIC2):
        raise ValueError("not an rt1 telemetry chunk")
    (hlen,) = struct.unpack("<I", data[3:7])
    raw_header = data[7 : 7 + hlen]
    header = json.loads(zlib.decompress(raw_header) if data[:3] == MAGIC2 else raw_header)
    n = int(header["n"])
    pos = 7 + hlen
    ints: dict[str, np.ndarray] = {}
    out: dict[str, np.ndarray] = {}
    sums: list[tuple[str, float, list[str]]] = []
    for name, codec, q, dtype, nbytes, *rest in header["ch"]:
        arr = _unshuffle(zlib.decompress(data[pos : pos + nbytes]), np.dtype(dtype), n)
        pos += nbytes
        if codec == "raw":
            out[name] = arr.astype(np.float64)
            continue
        ints[name] = np.cumsum(arr.astype(np.int64))
        out[name] = np.empty(0)  # keeps the stored channel order
        if codec == "qs":
            sums.append((name, q, rest[0]))
        else:
            out[name] = ints[name].astype(np.float64) * q
    for name, q, refs in sums:
        out[name] = (ints[name] + sum(ints[r] for r in refs)).astype(np.float64) * q
    return out


def concat(chunks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    if not chunks:
        return {}
    names = list(chunks[0])
    return {k: np.concatenate([c[k] for c in chunks if k in c]) for k in names}
