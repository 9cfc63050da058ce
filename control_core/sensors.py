"""Sensors: motion capture (joint angle and muscle displacements) and pressure sensors.

Motion capture samples at ``mocap_rate_hz`` and reports with a latency; between samples the last
sample is held (what a controller at 1 kHz sees from a camera system). Noise is Gaussian and
reproducible: a counter-based generator (splitmix64 of seed and sample index), so the same run gives
the same noise in the compiled kernel, in plain Python and across processes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from control_core._jit import wrapping_kernel
from control_core.errors import check_range


@dataclass(frozen=True)
class SensorParams:
    """mocap_rate_hz: camera rate [Hz]; mocap_latency_s: delay [s]; angle_noise_deg: σ of θ [deg];
    length_noise_m: σ of the muscle displacements [m]; pressure_noise_bar: σ of the pressure sensors
    [bar]; pressure_rate_hz: pressure sampling [Hz]."""

    mocap_rate_hz: float = 500.0
    mocap_latency_s: float = 0.002
    angle_noise_deg: float = 0.01
    length_noise_m: float = 2e-5
    pressure_noise_bar: float = 0.005
    pressure_rate_hz: float = 1000.0

    def __post_init__(self) -> None:
        for name, lo, hi, unit in (
            ("mocap_rate_hz", 10.0, 20000.0, "Hz"),
            ("mocap_latency_s", 0.0, 0.05, "s"),
            ("angle_noise_deg", 0.0, 5.0, "deg"),
            ("length_noise_m", 0.0, 0.01, "m"),
            ("pressure_noise_bar", 0.0, 1.0, "bar"),
            ("pressure_rate_hz", 10.0, 20000.0, "Hz"),
        ):
            object.__setattr__(self, name, check_range(name, getattr(self, name), lo, hi, unit))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def ideal(cls) -> SensorParams:
        """Noise-free, fast, no latency (for model checks)."""
        return cls(
            mocap_rate_hz=20000.0,
            mocap_latency_s=0.0,
            angle_noise_deg=0.0,
            length_noise_m=0.0,
            pressure_noise_bar=0.0,
            pressure_rate_hz=20000.0,
        )


S_RATE, S_LAT, S_NTH, S_NX, S_NP, S_PRATE = range(6)
SENSOR_PACKED_LEN = 6


def pack_sensors(s: SensorParams) -> np.ndarray:
    out = np.zeros(SENSOR_PACKED_LEN)
    out[S_RATE], out[S_LAT] = s.mocap_rate_hz, s.mocap_latency_s
    out[S_NTH], out[S_NX], out[S_NP] = math.radians(s.angle_noise_deg), s.length_noise_m, s.pressure_noise_bar
    out[S_PRATE] = s.pressure_rate_hz
    return out


@wrapping_kernel
def _splitmix64(z: np.uint64) -> np.uint64:
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@wrapping_kernel
def normal_pair_k(seed: int, counter: int) -> tuple[float, float]:
    """Two independent standard normal deviates that depend only on (seed, counter): both halves of one
    Box-Muller transform on splitmix64 (one log and one square root for two deviates)."""
    base = np.uint64(seed) * np.uint64(0x100000001B3) + np.uint64(counter) * np.uint64(2)
    u1 = (float(_splitmix64(base) >> np.uint64(11)) + 0.5) / 9007199254740992.0
    u2 = (float(_splitmix64(base + np.uint64(1)) >> np.uint64(11)) + 0.5) / 9007199254740992.0
    radius = math.sqrt(-2.0 * math.log(u1))
    c = math.cos(2.0 * math.pi * u2)
    # sin from cos: a square root (~5 ns) instead of a second libm call (~15 ns); the sign is the half
    # turn's. Its error, at most ~1.5e-8 where |cos| is near 1 (1e-7 of a deviate), is no sensor's noise
    s = math.sqrt(max(0.0, 1.0 - c * c))
    return radius * c, radius * (s if u2 < 0.5 else -s)
