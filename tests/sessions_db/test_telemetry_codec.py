"""sessions_db.telemetry: the rt1 chunk encoding (docs/data.md) — precision per channel, size, speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from backend.engine.layout import CHANNELS
from sessions_db.telemetry import decode_chunk, encode_chunk, quantum_for

# What the engine hands the writer: every loop channel but the session counter (backend/engine/telemetry.py),
# taken from the engine itself so this test follows it instead of a copy.
ENGINE_CHANNELS = tuple(name for name in CHANNELS if name != "session")


def realistic_chunk(k: int = 0, n: int = 1000, seed: int = 0) -> dict[str, np.ndarray]:
    """One second at 1 kHz shaped like the engine's rows, with the simulated sensors' noise."""
    rng = np.random.default_rng(seed + k)
    t = k + np.arange(n) / 1000.0
    thd = 8 + 8 * np.sin(2 * np.pi * 0.2 * t)
    th = thd - 0.3 + rng.normal(0, 0.01, n)  # control_core.sensors: angle noise 0.01 deg
    p1c = 2 + 0.1 * thd
    ch = {
        "t_s": t,
        "state": np.full(n, 2.0),
        "theta_d_deg": thd,
        "theta_deg": th,
        "x1_m": 0.02 + 1e-4 * thd + rng.normal(0, 2e-5, n),
        "x2_m": 0.03 - 1e-4 * thd + rng.normal(0, 2e-5, n),
        "p1_cmd_bar": p1c,
        "p2_cmd_bar": 4 - p1c,
        "p1_bar": p1c + rng.normal(0, 0.005, n),
        "p2_bar": 4 - p1c + rng.normal(0, 0.005, n),
        "u_cmac1_bar": 0.5 * np.sin(t),
        "u_cmac2_bar": -0.5 * np.sin(t),
        "u_pid1_bar": rng.normal(0, 0.02, n),
        "u_pid2_bar": rng.normal(0, 0.02, n),
        "flags": np.full(n, 2.0),
        "lateness_us": np.abs(rng.normal(20, 8, n)),
        "compute_us": np.abs(rng.normal(35, 5, n)),
        "plan_t_s": t - 1.5,
        "speed_deg_s": np.gradient(th, t),
        "dtheta_d_deg_s": np.gradient(thd, t),
    }
    assert tuple(ch) == ENGINE_CHANNELS
    return ch


def test_roundtrip_within_half_a_quantum_per_channel() -> None:
    ch = realistic_chunk()
    back = decode_chunk(encode_chunk(ch)[0])
    assert list(back) == list(ch)
    for name, x in ch.items():
        q = quantum_for(name)
        assert q is not None, name
        assert np.max(np.abs(back[name] - x)) <= q / 2 + 1e-9 * max(1.0, float(np.max(np.abs(x)))), name


def test_quanta_finer_than_the_simulated_sensors_resolution() -> None:
    from control_core.sensors import SensorParams

    s = SensorParams()
    # stored precision (q/2) at least 10x finer than the sensor noise: storage never coarsens the data
    assert quantum_for("theta_deg") / 2 <= s.angle_noise_deg / 10
    assert quantum_for("p1_bar") / 2 <= s.pressure_noise_bar / 10
    assert quantum_for("x1_m") / 2 <= s.length_noise_m / 10


def test_Data_30_min_at_1kHz_under_40_MB_and_cheap_to_encode() -> None:
    sizes, cpu = [], 0.0
    for k in range(20):
        ch = realistic_chunk(k)
        t0 = time.process_time()
        data, n = encode_chunk(ch)
        cpu += time.process_time() - t0
        sizes.append(len(data))
    mb_30min = np.mean(sizes) * 1800 / 1e6
    assert mb_30min < 40.0, mb_30min
    assert cpu / 20 < 0.05 * 1.0  # < 5 % of one core per second of telemetry


def test_non_finite_and_integer_channels_are_lossless() -> None:
    x = np.array([1.0, np.nan, np.inf, -2.5])
    back = decode_chunk(encode_chunk({"theta_deg": x, "count": np.array([1, 2, 3, 2**40]), "odd": x})[0])
    np.testing.assert_array_equal(back["theta_deg"], x)
    np.testing.assert_array_equal(back["count"], [1, 2, 3, 2**40])
    np.testing.assert_array_equal(back["odd"], x)


def test_mismatched_lengths_refused() -> None:
    with pytest.raises(ValueError, match="length"):
        encode_chunk({"a_deg": np.zeros(3), "b_deg": np.zeros(4)})
    with pytest.raises(ValueError, match="rt1"):
        decode_chunk(b"nope")


def test_commanded_pressure_stored_against_its_parts_exactly_even_when_clamped() -> None:
    rng = np.random.default_rng(3)
    n = 1000
    u_cmac = 0.5 * np.sin(np.arange(n) / 100)
    u_pid = rng.normal(0, 0.07, n)  # the PID's sample-to-sample noise on the noisy angle
    p_cmd = np.clip(2.0 + u_cmac + u_pid, 0.0, 6.0)
    p_cmd[300:400] = 6.0  # saturated stretch: the residual is no longer constant, still exact
    ch = {"p1_cmd_bar": p_cmd, "u_cmac1_bar": u_cmac, "u_pid1_bar": u_pid}
    data, _ = encode_chunk(ch)
    back = decode_chunk(data)
    assert list(back) == list(ch)
    for name, x in ch.items():
        assert np.max(np.abs(back[name] - x)) <= 0.5e-4 + 1e-12, name
    alone, _ = encode_chunk({"p1_cmd_bar": p_cmd})  # no parts: plain deltas, the noise stored twice
    parts, _ = encode_chunk({"u_cmac1_bar": u_cmac, "u_pid1_bar": u_pid})
    assert len(data) - len(parts) < 0.4 * len(alone)
