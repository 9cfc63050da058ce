"""The host side of the device protocol, compiled: frame codec, CRC-32, per-epoch sequence tracking, the
claim and the data's age, over libc ``send``/``recv`` on a non-blocking connected UDP socket.

Every function here is a ``nogil`` numba kernel working on the link's arrays, so the very same code runs
from Python (``NetworkArm.read``/``command``/``vent``, the claim in ``open``) and inside the compiled loop
period (:func:`run_udp`), which never takes the GIL. ``backend/arms/protocol.py`` is the reference codec
(the emulator's, and the tests compare the two).

Link state ``LS`` (int64): the socket, the epochs (u64 stored as their int64 bit pattern), sequence
tracking, the claim, the newest measurement's header and the counters (``C_*``); ``LV`` (float64): the
newest measurement's values.
"""

from __future__ import annotations

import math

import numpy as np
from numba.core import types

from backend.engine.core import (
    begin_period,
    clock_ns,
    end_period,
    energised,
    jit,
    record_lateness,
    sleep_until_ns,
    take_stall,
)
from backend.engine.layout import (
    M_AGE,
    M_FLAGS,
    M_P1,
    M_P2,
    M_T,
    M_THETA,
    M_X1,
    M_X2,
    S_DDTHD,
    S_DTHD,
    S_ELAPSED,
    S_GAINS_N,
    S_INJECT,
    S_P1C,
    S_P2C,
    S_PERIOD_NS,
    S_PREV_NOW_NS,
    S_THD,
    S_VENT,
    U_CMAC1,
    U_CMAC2,
    U_GUARD,
    U_P1,
    U_P2,
    U_PID1,
    U_PID2,
)
from control_core._jit import borrow
from control_core.controllers.joint import (
    CP_PID1,
    CP_PID2,
    O_GUARD,
    O_P1,
    O_P2,
    O_UC1,
    O_UC2,
    O_UP1,
    O_UP2,
    controller_step_kernel,
)
from control_core.controllers.pid import G_KD, G_KI, G_KP

# libc, resolved by symbol like the engine's clock: callable without the GIL, cacheable
_send = types.ExternalFunction("send", types.intp(types.int32, types.intp, types.uintp, types.int32))
_recv = types.ExternalFunction("recv", types.intp(types.int32, types.intp, types.uintp, types.int32))
MSG_DONTWAIT = 0x40

# -- the protocol's constants (docs/device-protocol.md; the same as backend/arms/protocol.py) ------------
VERSION = 2
MEAS, CMD, HEARTBEAT, VENT, RELEASE, BUSY = 1, 2, 3, 4, 5, 6
HEADER_LEN = 56
PAY_MEAS, PAY_CMD = 40, 16
MAX_FRAME = HEADER_LEN + 64 + 4
DEV_WATCHDOG_VENTED, DEV_HW_ESTOP = 2, 4
FLAG_DEVICE_VENTED, FLAG_LINK_ERROR = 1, 2  # ArmReading / M_FLAGS bits (backend.arms.base)
BAD_IN_A_ROW_LIMIT = 25
UNKNOWN_AGE_S = 1e9
RETIRED = 8

# decode results: 0 valid, else the malformed kind's index + 1 (protocol.MALFORMED_KINDS order)
KINDS = ("short", "magic", "version", "type", "length", "crc", "epoch")

# claim states
CLAIM_NAMES = ("closed", "waiting", "held", "refused", "released")
CL_CLOSED, CL_WAITING, CL_HELD, CL_REFUSED, CL_RELEASED = range(5)

# LS indices
(
    LS_FD,
    LS_EPOCH,
    LS_TX_SEQ,
    LS_PEER_EPOCH,
    LS_PEER_SEQ,
    LS_HAVE_SEQ,
    LS_RESTARTS,
    LS_RET_N,
    LS_BAD_ROW,
    LS_CLAIM,
    LS_RESTART_UNREPORTED,
    LS_OPEN_NS,
    LS_RX_NS,
    LS_HAVE_LAST,
    LS_LAST_T,
    LS_LAST_ECHO,
    LS_LAST_HOLD,
    LS_LAST_FLAGS,
    LS_AGE_NS,
) = range(19)
LS_RETIRED = 20  # RETIRED slots
C_BASE = LS_RETIRED + RETIRED
COUNTERS = (
    "rx_ok",
    "rx_stale",
    "rx_missing",
    *(f"rx_{k}" for k in KINDS),
    "rx_unexpected",
    "rx_not_ours",
    "rx_busy",
    "rx_bad_echo",
    "device_restarts",
    "tx",
    "tx_errors",
)
(
    C_RX_OK,
    C_RX_STALE,
    C_RX_MISSING,
    C_SHORT,
    C_MAGIC,
    C_VERSION,
    C_TYPE,
    C_LENGTH,
    C_CRC,
    C_EPOCH,
    C_UNEXPECTED,
    C_NOT_OURS,
    C_BUSY,
    C_BAD_ECHO,
    C_RESTARTS,
    C_TX,
    C_TX_ERRORS,
) = range(C_BASE, C_BASE + len(COUNTERS))
NLS = C_BASE + len(COUNTERS)

# decoded-frame scratch F (int64)
F_TYPE, F_SEQ, F_T, F_ACK, F_FLAGS, F_EPOCH, F_PEER, F_ECHO, F_HOLD = range(9)
NF = 9

# CRC-32 (IEEE 802.3, reflected, polynomial 0xEDB88320), the table zlib.crc32 uses
_t = np.zeros(256, dtype=np.int64)
for _i in range(256):
    _c = _i
    for _ in range(8):
        _c = (0xEDB88320 ^ (_c >> 1)) if _c & 1 else (_c >> 1)
    _t[_i] = _c
CRC_TABLE = _t
del _t, _i, _c


def new_arrays() -> dict[str, np.ndarray]:
    """The link's arrays, allocated once (the loop touches no new memory)."""
    d8 = np.zeros(1)
    return {
        "LS": np.zeros(NLS, dtype=np.int64),
        "LV": np.zeros(5),
        "rx": np.zeros(2048, dtype=np.uint8),
        "tx": np.zeros(128, dtype=np.uint8),
        "F": np.zeros(NF, dtype=np.int64),
        "FV": np.zeros(5),
        "d8": d8,
        "d8u": d8.view(np.uint8),
        "ts": np.zeros(2, dtype=np.int64),
    }


def to_i64(u: int) -> int:
    """A u64 (an epoch) as the int64 with the same bits."""
    return u - (1 << 64) if u >= 1 << 63 else u


def to_u64(i: int) -> int:
    return i & 0xFFFFFFFFFFFFFFFF


# -- codec -------------------------------------------------------------------------------------------------
@jit
def crc32(b, n):
    c = 0xFFFFFFFF
    for i in range(n):
        c = CRC_TABLE[(c ^ b[i]) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


@jit
def _get(b, o, w):
    """Little-endian unsigned integer of ``w`` bytes (w = 8: the int64 with the same bits)."""
    v = 0
    for i in range(w):
        v |= np.int64(b[o + i]) << (8 * i)  # type: ignore[assignment]
    return v


@jit
def _put(b, o, w, v):
    for i in range(w):
        b[o + i] = (v >> (8 * i)) & 0xFF


@jit
def _get_f64(b, o, d8, d8u):
    for i in range(8):
        d8u[i] = b[o + i]
    return d8[0]


@jit
def _put_f64(b, o, v, d8, d8u):
    d8[0] = v
    for i in range(8):
        b[o + i] = d8u[i]


@jit
def decode(b, n, F, FV, d8, d8u):
    """Check one frame of ``n`` bytes in ``b``: 0 when valid (fields in F, values in FV), else the malformed
    kind's index + 1 (short, magic, version, type, length, crc, epoch) as protocol.decode names it."""
    if n < HEADER_LEN + 4:
        if n >= 4 and b[0] == 82 and b[1] == 80 and b[2] != VERSION:
            return 3
        return 1
    if n > MAX_FRAME:
        return 5
    if b[0] != 82 or b[1] != 80:  # b"RP"
        return 2
    if b[2] != VERSION:
        return 3
    ftype = np.int64(b[3])
    if ftype < MEAS or ftype > BUSY:
        return 4
    length = _get(b, 20, 2)
    want = PAY_MEAS if ftype == MEAS else (PAY_CMD if ftype == CMD else 0)
    if length != want or n != HEADER_LEN + length + 4:
        return 5
    if _get(b, HEADER_LEN + length, 4) != crc32(b, HEADER_LEN + length):
        return 6
    epoch = _get(b, 24, 8)
    if epoch == 0:
        return 7
    F[F_TYPE] = ftype
    F[F_SEQ] = _get(b, 4, 4)
    F[F_T] = _get(b, 8, 8)
    F[F_ACK] = _get(b, 16, 4)
    F[F_FLAGS] = _get(b, 22, 2)
    F[F_EPOCH] = epoch
    F[F_PEER] = _get(b, 32, 8)
    F[F_ECHO] = _get(b, 40, 8)
    F[F_HOLD] = _get(b, 48, 8)
    if ftype == MEAS:
        for k in range(5):
            FV[k] = _get_f64(b, HEADER_LEN + 8 * k, d8, d8u)
    elif ftype == CMD:
        for k in range(2):
            FV[k] = _get_f64(b, HEADER_LEN + 8 * k, d8, d8u)
    return 0


@jit
def encode(b, ftype, seq, t_ns, ack, flags, epoch, peer, echo, hold, p1, p2, d8, d8u):
    """Build a host frame (CMD with p1, p2; VENT, HEARTBEAT, RELEASE empty) in ``b``; returns its size."""
    length = PAY_CMD if ftype == CMD else 0
    b[0] = 82
    b[1] = 80
    b[2] = VERSION
    b[3] = ftype
    _put(b, 4, 4, seq)
    _put(b, 8, 8, t_ns)
    _put(b, 16, 4, ack)
    _put(b, 20, 2, length)
    _put(b, 22, 2, flags)
    _put(b, 24, 8, epoch)
    _put(b, 32, 8, peer)
    _put(b, 40, 8, echo)
    _put(b, 48, 8, max(hold, 0))
    if ftype == CMD:
        _put_f64(b, HEADER_LEN, p1, d8, d8u)
        _put_f64(b, HEADER_LEN + 8, p2, d8, d8u)
    _put(b, HEADER_LEN + length, 4, crc32(b, HEADER_LEN + length))
    return HEADER_LEN + length + 4


# -- the link ----------------------------------------------------------------------------------------------
@jit
def send_frame(LS, tx, ftype, p1, p2, d8, d8u, ts):
    """Send one host frame (the newest measurement's time echoed back)."""
    LS[LS_TX_SEQ] = (LS[LS_TX_SEQ] + 1) & 0xFFFFFFFF
    now = clock_ns(ts)
    echo = 0
    hold = 0
    if LS[LS_HAVE_LAST] != 0:
        echo = LS[LS_LAST_T]
        hold = now - LS[LS_RX_NS]
    ack = LS[LS_PEER_SEQ] if LS[LS_HAVE_SEQ] != 0 else 0
    n = encode(
        tx, ftype, LS[LS_TX_SEQ], now, ack, 0, LS[LS_EPOCH], LS[LS_PEER_EPOCH], echo, hold, p1, p2, d8, d8u
    )
    r = _send(np.int32(LS[LS_FD]), tx.ctypes.data, n, MSG_DONTWAIT)  # type: ignore[call-overload]
    if r == n:
        LS[C_TX] += 1
    else:  # ECONNREFUSED from an earlier ICMP, ENOBUFS: the age check will tell
        LS[C_TX_ERRORS] += 1


@jit
def _seq_newer(seq, last):
    d = (seq - last) & 0xFFFFFFFF
    return 0 < d < 0x80000000


@jit
def _accept(LS, F):
    """Per-epoch sequence tracking (protocol.SeqTracker)."""
    epoch = F[F_EPOCH]
    if epoch != LS[LS_PEER_EPOCH]:
        for i in range(min(LS[LS_RET_N], RETIRED)):
            if LS[LS_RETIRED + i] == epoch:
                return False
        if LS[LS_PEER_EPOCH] != 0:
            LS[LS_RESTARTS] += 1
            LS[LS_RETIRED + LS[LS_RET_N] % RETIRED] = LS[LS_PEER_EPOCH]
            LS[LS_RET_N] += 1
        LS[LS_PEER_EPOCH] = epoch
        LS[LS_PEER_SEQ] = F[F_SEQ]
        LS[LS_HAVE_SEQ] = 1
        return True
    if LS[LS_HAVE_SEQ] != 0 and not _seq_newer(F[F_SEQ], LS[LS_PEER_SEQ]):
        return False
    if LS[LS_HAVE_SEQ] != 0:  # the frames this one skipped in the device's sequence never arrived (yet)
        LS[C_RX_MISSING] += ((F[F_SEQ] - LS[LS_PEER_SEQ]) & 0xFFFFFFFF) - 1
    LS[LS_PEER_SEQ] = F[F_SEQ]
    LS[LS_HAVE_SEQ] = 1
    return True


@jit
def drain(LS, LV, rx, F, FV, d8, d8u, ts):
    """Take every datagram that arrived; keep the newest valid measurement that answers this host."""
    while True:
        n = _recv(np.int32(LS[LS_FD]), rx.ctypes.data, rx.shape[0], MSG_DONTWAIT)  # type: ignore[call-overload]
        if n < 0:  # EAGAIN: nothing more (ECONNREFUSED, nobody at the device's port yet: the age tells)
            return
        kind = decode(rx, n, F, FV, d8, d8u)
        if kind != 0:
            LS[C_SHORT + kind - 1] += 1
            LS[LS_BAD_ROW] += 1
            continue
        LS[LS_BAD_ROW] = 0
        ftype = F[F_TYPE]
        if ftype != MEAS and ftype != BUSY:
            LS[C_UNEXPECTED] += 1
            continue
        if F[F_PEER] != LS[LS_EPOCH]:
            LS[C_NOT_OURS] += 1  # an answer to another host, or to this host before it reopened
            continue
        if ftype == BUSY:
            LS[C_BUSY] += 1
            LS[LS_CLAIM] = CL_REFUSED
            continue
        restarts = LS[LS_RESTARTS]
        if not _accept(LS, F):
            LS[C_RX_STALE] += 1  # duplicated, reordered, or from before the device restarted
            continue
        if LS[LS_RESTARTS] != restarts:  # a new device epoch: it restarted (and vented)
            LS[C_RESTARTS] += 1
            LS[LS_RESTART_UNREPORTED] = 1
        LS[C_RX_OK] += 1
        LS[LS_CLAIM] = CL_HELD
        LS[LS_HAVE_LAST] = 1
        LS[LS_LAST_T] = F[F_T]
        LS[LS_LAST_ECHO] = F[F_ECHO]
        LS[LS_LAST_HOLD] = F[F_HOLD]
        LS[LS_LAST_FLAGS] = F[F_FLAGS]
        for k in range(5):
            LV[k] = FV[k]
        LS[LS_RX_NS] = clock_ns(ts)


@jit
def read_into(LS, LV, M, ts):
    """The newest measurement into the loop's M (flags and the data's age, WDG-3)."""
    flags = FLAG_LINK_ERROR if LS[LS_BAD_ROW] >= BAD_IN_A_ROW_LIMIT else 0
    if LS[LS_CLAIM] == CL_REFUSED:
        flags |= FLAG_LINK_ERROR
    if LS[LS_HAVE_LAST] == 0:  # nothing yet: a plausible vented reading that is infinitely old (stale)
        M[M_T] = 0.0
        M[M_THETA] = 0.0
        M[M_X1] = 0.0
        M[M_X2] = 0.0
        M[M_P1] = 0.0
        M[M_P2] = 0.0
        M[M_FLAGS] = flags
        M[M_AGE] = UNKNOWN_AGE_S
        LS[LS_AGE_NS] = -1
        return
    if LS[LS_LAST_FLAGS] & (DEV_WATCHDOG_VENTED | DEV_HW_ESTOP) or LS[LS_RESTART_UNREPORTED] != 0:
        flags |= FLAG_DEVICE_VENTED
        LS[LS_RESTART_UNREPORTED] = 0
    now = clock_ns(ts)
    echo = LS[LS_LAST_ECHO]
    if echo < LS[LS_OPEN_NS] or echo > now:  # not a time this host sent: the age is unknown
        LS[C_BAD_ECHO] += 1
        age = UNKNOWN_AGE_S
        LS[LS_AGE_NS] = -1
    else:  # the echo bound, never younger than the arrival
        a = max(now - echo - LS[LS_LAST_HOLD], now - LS[LS_RX_NS])
        LS[LS_AGE_NS] = a
        age = a * 1e-9
    M[M_T] = LS[LS_LAST_T] * 1e-9
    M[M_THETA] = LV[0]
    M[M_X1] = LV[1]
    M[M_X2] = LV[2]
    M[M_P1] = LV[3]
    M[M_P2] = LV[4]
    M[M_FLAGS] = flags
    M[M_AGE] = age


# -- the compiled period -------------------------------------------------------------------------------------
IR_NEXT, IR_GAINS, IR_SPIN, IR_REANCHOR = range(4)
NIR = 4


@jit
def run_udp(
    n_max,
    S,
    K,
    MB,
    L,
    plan,
    HS,
    G,
    GSTAGE,
    M,
    U,
    RING,
    H,
    ts,
    IR,
    LS,
    LV,
    rx,
    tx,
    F,
    FV,
    d8,
    d8u,
    cs,
    w1,
    w2,
    cp,
    cmeas,
    cref,
    cols,
    cout,
):
    """Run up to ``n_max`` periods on the networked device; returns ``(action_bits, periods_run)``.

    Per period, without the GIL: the absolute-deadline wait, the link's datagrams (:func:`drain`), the
    measurement and its age (:func:`read_into`), :func:`core.begin_period`, the controller,
    :func:`core.end_period`, then one CMD (or VENT) frame. Returns to Python only on an action (vented)."""
    # fmt: off
    S, K, MB, L, plan, HS = borrow(S), borrow(K), borrow(MB), borrow(L), borrow(plan), borrow(HS)
    G, GSTAGE, M, U, RING, H = borrow(G), borrow(GSTAGE), borrow(M), borrow(U), borrow(RING), borrow(H)
    ts, IR, LS, LV, rx, tx = borrow(ts), borrow(IR), borrow(LS), borrow(LV), borrow(rx), borrow(tx)
    F, FV, d8, d8u, cs = borrow(F), borrow(FV), borrow(d8), borrow(d8u), borrow(cs)
    w1, w2, cp, cmeas, cref = borrow(w1), borrow(w2), borrow(cp), borrow(cmeas), borrow(cref)
    cols, cout = borrow(cols), borrow(cout)
    # fmt: on
    T = int(S[S_PERIOD_NS])
    dt = T * 1e-9
    if IR[IR_REANCHOR] != 0:
        IR[IR_NEXT] = clock_ns(ts) + T
        IR[IR_REANCHOR] = 0
        S[S_PREV_NOW_NS] = 0
    for i in range(n_max):
        deadline = IR[IR_NEXT]
        wake = deadline + take_stall(S)
        spin = IR[IR_SPIN]
        now = clock_ns(ts)
        if wake - now > spin:
            sleep_until_ns(ts, wake - spin)
        now = clock_ns(ts)
        while now < wake:
            now = clock_ns(ts)
        lat = now - deadline
        # an outage (WDG-1): the device held the last command itself meanwhile (its own watchdog vents
        # past 50 ms); the controller is then stepped with the elapsed time
        missed = record_lateness(S, now, lat)
        IR[IR_NEXT] = deadline + (missed + 1) * T
        # -- the link: datagrams in, the newest measurement and its age ------------------------------
        drain(LS, LV, rx, F, FV, d8, d8u, ts)
        read_into(LS, LV, M, ts)
        act = begin_period(now, M, S, K, MB, L, plan, HS, G, GSTAGE)
        if S[S_GAINS_N] != IR[IR_GAINS]:
            IR[IR_GAINS] = int(S[S_GAINS_N])
            for off in (CP_PID1, CP_PID2):
                cp[off + G_KP] = G[0]
                cp[off + G_KI] = G[1]
                cp[off + G_KD] = G[2]
        if energised(S):
            if S[S_INJECT] != 0.0:
                S[S_INJECT] = 0.0
                raise RuntimeError("injected fault in the control step")
            cmeas[0] = math.radians(M[M_THETA])
            cmeas[1] = M[M_X1]
            cmeas[2] = M[M_X2]
            cref[0] = math.radians(S[S_THD])
            cref[1] = math.radians(S[S_DTHD])
            cref[2] = math.radians(S[S_DDTHD])
            dt_k = dt if S[S_ELAPSED] <= 1.0 else dt * S[S_ELAPSED]
            controller_step_kernel(cs, w1, w2, cp, cmeas, cref, dt_k, cols, cout)
            U[U_P1] = cout[O_P1]
            U[U_P2] = cout[O_P2]
            U[U_CMAC1] = cout[O_UC1]
            U[U_CMAC2] = cout[O_UC2]
            U[U_PID1] = cout[O_UP1]
            U[U_PID2] = cout[O_UP2]
            U[U_GUARD] = cout[O_GUARD]
        comp = clock_ns(ts) - now
        act |= end_period(U, M, S, K, L, RING, lat, comp, H, HS)
        # -- the valves: one frame a period, VENT whenever the muscles are not driven ----------------------
        if S[S_VENT] != 0.0 or not (math.isfinite(S[S_P1C]) and math.isfinite(S[S_P2C])):
            send_frame(LS, tx, VENT, 0.0, 0.0, d8, d8u, ts)
        else:
            send_frame(LS, tx, CMD, S[S_P1C], S[S_P2C], d8, d8u, ts)
        if act != 0:
            return act, i + 1
    return 0, n_max


# -- checks ----------------------------------------------------------------------------------------------------
def self_test() -> str | None:
    """The compiled codec against the reference (``protocol.py``) on a few frames, before a link is used:
    None when they agree, else what differs. Guards against stale compiled code reaching the valves."""
    from backend.arms import protocol as P

    a = new_arrays()
    rx, tx, F, FV, d8, d8u = a["rx"], a["tx"], a["F"], a["FV"], a["d8"], a["d8u"]
    epoch = 0xF1E2D3C4B5A69788
    ref = P.encode(
        P.MEAS,
        0xFFFFFFFE,
        123_456_789_012,
        (12.5, 0.01, -0.02, 1.5, 2.25),
        ack_seq=7,
        flags=P.DEV_VALVES_ENABLED,
        epoch=epoch,
        peer_epoch=5,
        echo_t_ns=99,
        echo_hold_ns=1_000_000,
    )
    rx[: len(ref)] = np.frombuffer(ref, np.uint8)
    kind = decode(rx, len(ref), F, FV, d8, d8u)
    want = [P.MEAS, 0xFFFFFFFE, 123_456_789_012, 7, P.DEV_VALVES_ENABLED, to_i64(epoch), 5, 99, 1_000_000]
    if kind != 0 or list(F) != want or tuple(FV) != (12.5, 0.01, -0.02, 1.5, 2.25):
        return f"compiled decode disagrees with the protocol (kind {kind}, fields {list(F)})"
    bad = bytearray(ref)
    bad[30] ^= 0x10
    rx[: len(bad)] = np.frombuffer(bytes(bad), np.uint8)
    if decode(rx, len(bad), F, FV, d8, d8u) != 1 + KINDS.index("crc"):
        return "compiled decode accepted a corrupt frame"
    n = encode(tx, CMD, 3, 42, 2, 0, to_i64(epoch), 9, 8, 7, 1.25, 3.5, d8, d8u)
    try:
        f = P.decode(bytes(tx[:n]))
    except P.FrameError as exc:
        return f"compiled encode made a frame the protocol refuses: {exc}"
    if (f.type, f.seq, f.t_ns, f.ack_seq, f.epoch, f.peer_epoch, f.echo_t_ns, f.echo_hold_ns, f.values) != (
        CMD,
        3,
        42,
        2,
        epoch,
        9,
        8,
        7,
        (1.25, 3.5),
    ):
        return f"compiled encode disagrees with the protocol ({f})"
    return None


def compile_link() -> None:
    """Compile (or load from the cache) the link's kernels and the compiled period, touching no socket."""
    from backend.engine.host import LoopHost

    if self_test() is not None:
        return  # reported where a link is opened
    a = new_arrays()
    LS = a["LS"]
    LS[LS_FD] = -1  # send and recv fail at once: nothing leaves this process
    send_frame(LS, a["tx"], VENT, 0.0, 0.0, a["d8"], a["d8u"], a["ts"])
    drain(LS, a["LV"], a["rx"], a["F"], a["FV"], a["d8"], a["d8u"], a["ts"])

    class _NoArm:
        device_range_deg = (-10.0, 60.0)

    h = LoopHost(_NoArm(), heartbeat_required=False)
    from control_core.controllers.cmac import COLS_MAX
    from control_core.controllers.joint import CS_LEN, OUT_LEN

    ir = np.zeros(NIR, dtype=np.int64)
    w = np.zeros(1)
    run_udp(
        0,
        h.S,
        h.K,
        h.MB,
        h.L,
        h.plan,
        h.HS,
        h.G,
        h.GSTAGE,
        h.M,
        h.U,
        h.RING,
        h.H,
        h.ts,
        ir,
        LS,
        a["LV"],
        a["rx"],
        a["tx"],
        a["F"],
        a["FV"],
        a["d8"],
        a["d8u"],
        np.zeros(CS_LEN),
        w,
        w,
        np.zeros(1),
        np.zeros(3),
        np.zeros(3),
        np.zeros(COLS_MAX),
        np.zeros(OUT_LEN),
    )
