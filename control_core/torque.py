"""The patient's torque at the elbow from what the arm measures: pressures, contractions and the angle.

Offline analysis of a recorded run (one row a control period). The muscles' joint torque is the force map
(eqs. 18-20) less each muscle's passive elasticity (eqs. 8-9), times its moment arm (eqs. 4-5)::

    T_k      = max(0, s_k (f_a,k(x_k) P_k + f_b,k(x_k)) - k_k x_k - Σ_h k_kh x_kh)      [N]
    τ_m      = T_1 l_F(θ) - T_2 d3                                                       [N·m]

with the Maxwell states x_kh rebuilt from the contraction's history (eq. 9, the exact discrete update) and
s_k a force-map scale (1: the muscle is as its parameters say). The patient's own torque is what the
motion needs less what the muscles and the device supply (eq. 7 solved for the patient's term)::

    τ_p = J_eff(θ) θ̈ + C θ̇ + F_c(θ) sgn(θ̇) + (m_s l_OG + m_l l_l) g sin(θ + β) - τ_m
    J_eff = J + J_limb + m̃_1 l_F² + m̃_2 d3²,   F_c = ζ_1 |l_F| + ζ_2 d3

so τ_p is the patient's passive, spastic and voluntary torque; the forearm's weight (m_l, l_l, from the
patient's anthropometrics) is taken out as the device's is. θ, x_k and P_k are filtered by the same
zero-phase (offline) or causal (on-line stop rules) Butterworth low-pass; θ̇, θ̈ are derivatives of the
filtered angle. The motion capture's latency is taken out by reading the pose signals that much later.

Uncertainty (one standard deviation per sample, :attr:`TorqueEstimate.sd_nm`) is propagated from four
independent sources: the pressure sensors' noise through the filter (f_a P), the force map's relative
spread (e.g. a muscle not characterised on its own: σ_F/F), Coulomb friction while the joint is at
rest, when its sign is unknown (a uniform band ±F_c), and a constant for what the model leaves out.

Torque is in the frame of the muscle model given: a muscle 10 % stronger than its parameters makes the
muscles' torque 10 % larger than estimated. Where that matters (co-contraction, where the two muscles'
torques are large and cancel), the per-muscle scale s_k from a characterisation of each muscle must be
passed in (:attr:`TorqueModel.force_scale`); docs/model.md, "Torque from the muscles and assessments".
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import signal

from control_core.elbow import ElbowParams, moment_arm_biceps
from control_core.errors import check_range
from control_core.pam import PamParams, active_force, fa
from control_core.plant import PlantParams

# σ of a muscle's force map against the shipped preset: the population's ±15 % uniform spread
# (control_core.population, RANGES["pam_spread"]) [-]
NOMINAL_FORCE_MAP_SD = 0.15 / math.sqrt(3.0)


@dataclass(frozen=True)
class TorqueModel:
    """What the estimator knows of the arm and the patient's forearm.

    elbow: the device's geometry, link inertia, damping, weight and both muscles' parameters.
    force_scale: (s_1, s_2), each muscle's force-map scale against its parameters [-] (1: as the parameters).
    limb_mass_kg, limb_com_m, limb_inertia_kgm2: the patient's forearm and hand [kg, m, kg·m² about the
        elbow] (anthropometric tables from height and body mass; control_core.population).
    pose_latency_s: the motion capture's latency [s] (a calibration measures it).
    force_map_rel_sd: σ of each muscle's force map relative to its parameters [-] (0: each muscle
        characterised; the population's ±15 % uniform spread is 0.087).
    """

    elbow: ElbowParams = field(default_factory=ElbowParams)
    force_scale: tuple[float, float] = (1.0, 1.0)
    limb_mass_kg: float = 0.0
    limb_com_m: float = 0.15
    limb_inertia_kgm2: float = 0.0
    pose_latency_s: float = 0.0
    force_map_rel_sd: float = 0.0

    def __post_init__(self) -> None:
        fs = tuple(self.force_scale)
        if len(fs) != 2:
            raise ValueError(f"force_scale must have 2 values (biceps, triceps), got {len(fs)}")
        object.__setattr__(
            self,
            "force_scale",
            tuple(check_range(f"force_scale[{i}]", v, 0.2, 5.0) for i, v in enumerate(fs)),
        )
        for name, lo, hi, unit in (
            ("limb_mass_kg", 0.0, 10.0, "kg"),
            ("limb_com_m", 0.0, 0.5, "m"),
            ("limb_inertia_kgm2", 0.0, 1.0, "kg·m²"),
            ("pose_latency_s", 0.0, 0.05, "s"),
            ("force_map_rel_sd", 0.0, 0.5, ""),
        ):
            object.__setattr__(self, name, check_range(name, getattr(self, name), lo, hi, unit))

    @classmethod
    def from_plant(cls, plant: PlantParams, muscles: str = "own") -> TorqueModel:
        """The model of a simulated arm. ``muscles='own'``: each muscle characterised (the plant's own
        parameters); ``'nominal'``: the shipped muscle preset for both (the force map's spread unknown)."""
        if muscles not in ("own", "nominal"):
            raise ValueError(f"muscles={muscles!r} must be 'own' or 'nominal'")
        elbow = plant.elbow
        if muscles == "nominal":
            nominal = ElbowParams()
            elbow = replace(elbow, biceps=nominal.biceps, triceps=nominal.triceps)
        pt = plant.patient
        return cls(
            elbow=elbow,
            limb_mass_kg=pt.limb_mass_kg,
            limb_com_m=pt.limb_com_m,
            limb_inertia_kgm2=pt.limb_inertia_kgm2,
            pose_latency_s=plant.sensors.mocap_latency_s,
            force_map_rel_sd=0.0 if muscles == "own" else NOMINAL_FORCE_MAP_SD,
        )


@dataclass(frozen=True)
class EstimatorSettings:
    """cutoff_hz: low-pass of angle, contractions and pressures [Hz] (4th-order Butterworth);
    zero_phase: forward-backward (offline analysis) or causal (a stop rule during a run);
    rest_speed_deg_s: below this joint speed the joint is taken to stick, the friction's sign unknown
    [deg/s]; friction_cutoff_hz: the low-pass of the angle whose speed decides that [Hz];
    pressure_noise_bar: σ of each pressure sensor [bar]; model_sd_nm: σ of what the model leaves out (the
    motion capture's sample-and-hold, the filter's smoothing of fast changes) [N·m], 0.03 from the
    estimator's error while moving on the simulated population (docs/results.md)."""

    cutoff_hz: float = 8.0
    zero_phase: bool = True
    rest_speed_deg_s: float = 1.0
    friction_cutoff_hz: float = 30.0
    pressure_noise_bar: float = 0.005
    model_sd_nm: float = 0.03

    def __post_init__(self) -> None:
        for name, lo, hi, unit in (
            ("cutoff_hz", 0.5, 100.0, "Hz"),
            ("rest_speed_deg_s", 0.01, 30.0, "deg/s"),
            ("friction_cutoff_hz", 0.5, 200.0, "Hz"),
            ("pressure_noise_bar", 0.0, 1.0, "bar"),
            ("model_sd_nm", 0.0, 1.0, "N·m"),
        ):
            object.__setattr__(self, name, check_range(name, getattr(self, name), lo, hi, unit))


@dataclass(frozen=True)
class TorqueEstimate:
    """Per sample: the filtered angle [rad] and its rates [rad/s, rad/s²]; each muscle's tension [N];
    the muscles' joint torque, the torque the motion needs (inertia, damping, friction, weights) and the
    patient's torque [N·m], with its standard deviation [N·m] and the half-width of the friction's band
    while the joint is at rest [N·m] (a bound, not a deviation: the patient's torque is within it of the
    estimate whatever the friction)."""

    t_s: np.ndarray
    theta_rad: np.ndarray
    omega_rad_s: np.ndarray
    alpha_rad_s2: np.ndarray
    tension1_n: np.ndarray
    tension2_n: np.ndarray
    muscles_nm: np.ndarray
    needed_nm: np.ndarray
    patient_nm: np.ndarray
    sd_nm: np.ndarray
    friction_band_nm: np.ndarray

    def interval(self, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the ±z·σ band [N·m] (z = 1.96: 95 % for a normal error)."""
        return self.patient_nm - z * self.sd_nm, self.patient_nm + z * self.sd_nm


def _butter(cutoff_hz: float, dt_s: float) -> np.ndarray:
    nyq = 0.5 / dt_s
    if cutoff_hz >= 0.9 * nyq:
        raise ValueError(f"cutoff_hz={cutoff_hz:g} must be below 90 % of the Nyquist rate {nyq:g} Hz")
    return signal.butter(4, cutoff_hz / nyq, output="sos")


@functools.lru_cache(maxsize=16)
def _noise_gain(cutoff_hz: float, dt_s: float, zero_phase: bool) -> float:
    """σ of the filter's output for unit white noise at its input (the root of Σ h²)."""
    sos = _butter(cutoff_hz, dt_s)
    n = int(20.0 / (cutoff_hz * dt_s)) + 64
    imp = np.zeros(n)
    imp[n // 2] = 1.0
    h = signal.sosfiltfilt(sos, imp) if zero_phase else signal.sosfilt(sos, imp)
    return float(math.sqrt(np.sum(h * h)))


def _filter(x: np.ndarray, sos: np.ndarray, zero_phase: bool) -> np.ndarray:
    if zero_phase:
        return signal.sosfiltfilt(sos, x)
    zi = signal.sosfilt_zi(sos) * x[0]  # starts settled on the first sample (no start-up transient)
    return signal.sosfilt(sos, x, zi=zi)[0]


def maxwell_states(x_m: np.ndarray, dt_s: float, p: PamParams) -> np.ndarray:
    """The spring-dashpot modules' states x_h [m] (shape (n, N)) along a contraction history that starts
    at rest (eq. 9, ẋ_h = ẋ - (k_h/c_h) x_h, exactly discretised with ẋ held over each period)."""
    v = np.diff(x_m, prepend=x_m[0]) / dt_s
    out = np.empty((x_m.size, p.order))
    for h, (kh, ch) in enumerate(zip(p.k_h_n_per_m, p.c_h_ns_per_m, strict=True)):
        a = kh / ch
        e = math.exp(-a * dt_s)
        # x_h[i] = e x_h[i-1] + (1 - e)/a v[i]
        out[:, h] = signal.lfilter([(1.0 - e) / a], [1.0, -e], v)
    return out


def _tension(x: np.ndarray, p_bar: np.ndarray, xh: np.ndarray, mp: PamParams, scale: float) -> np.ndarray:
    f = scale * np.asarray(active_force(x, p_bar, mp)) - mp.k_n_per_m * x - xh @ np.asarray(mp.k_h_n_per_m)
    return np.maximum(0.0, f)


def _check_series(name: str, a: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name} must have {n} samples (one per period), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        i = int(np.argmax(~np.isfinite(a)))
        raise ValueError(f"{name} has a non-finite value at sample {i}")
    return a


def _delay(a: np.ndarray, latency_s: float, dt_s: float) -> np.ndarray:
    """The signal read ``latency_s`` later (what the sensor showed then is what was true now); the last
    samples hold the final value."""
    if latency_s <= 0.0:
        return a
    t = np.arange(a.size) * dt_s
    return np.interp(t + latency_s, t, a)


def estimate_patient_torque(
    dt_s: float,
    theta_deg: np.ndarray,
    x1_m: np.ndarray,
    x2_m: np.ndarray,
    p1_bar: np.ndarray,
    p2_bar: np.ndarray,
    *,
    model: TorqueModel | None = None,
    settings: EstimatorSettings | None = None,
) -> TorqueEstimate:
    """The patient's torque along a recorded run (see the module docstring). Inputs are one sample a
    control period of ``dt_s`` [s]: measured angle [deg], contractions [m], pressures [bar]. The run must
    start at rest (the muscles' spring-dashpot modules relaxed) and last at least 0.2 s."""
    model = model or TorqueModel()
    st = settings or EstimatorSettings()
    dt = check_range("dt_s", dt_s, 1e-5, 0.05, "s")
    th_m = np.asarray(theta_deg, dtype=float)
    n = th_m.size
    if th_m.ndim != 1 or n * dt < 0.2:
        raise ValueError(
            f"theta_deg must be one series of at least 0.2 s, got shape {th_m.shape} at dt_s={dt:g}"
        )
    series = {
        "theta_deg": th_m,
        "x1_m": x1_m,
        "x2_m": x2_m,
        "p1_bar": p1_bar,
        "p2_bar": p2_bar,
    }
    s = {k: _check_series(k, v, n) for k, v in series.items()}
    sos = _butter(st.cutoff_hz, dt)
    for k in ("theta_deg", "x1_m", "x2_m"):
        s[k] = _delay(s[k], model.pose_latency_s, dt)
    f = {k: _filter(v, sos, st.zero_phase) for k, v in s.items()}
    e = model.elbow
    bic, tri = e.biceps, e.triceps
    th = np.radians(f["theta_deg"])
    om = np.gradient(th, dt)
    al = np.gradient(om, dt)
    x1, x2 = f["x1_m"], f["x2_m"]
    # the pose's contractions follow θ rigidly: measured ones (filtered) give the muscles' lengths
    xh1 = maxwell_states(x1, dt, bic)
    xh2 = maxwell_states(x2, dt, tri)
    s1, s2 = model.force_scale
    t1 = _tension(x1, f["p1_bar"], xh1, bic, s1)
    t2 = _tension(x2, f["p2_bar"], xh2, tri, s2)
    lf = np.asarray(moment_arm_biceps(th, e))
    d3 = e.d3_m
    tau_m = t1 * lf - t2 * d3
    j = e.inertia_kgm2 + model.limb_inertia_kgm2 + bic.m_eq_kg * lf**2 + tri.m_eq_kg * d3**2
    f_c = bic.zeta_n * np.abs(lf) + tri.zeta_n * d3
    # Coulomb friction follows the instantaneous speed (an arm that sticks and slips at a slow mean speed
    # has friction only while it slips): its sign from a wide-band speed, then the same low-pass as the
    # other terms; where the joint is at rest the friction is unknown within ±F_c (the band)
    om_w = np.gradient(
        np.radians(_filter(s["theta_deg"], _butter(st.friction_cutoff_hz, dt), st.zero_phase)), dt
    )
    stuck = np.abs(om_w) < math.radians(st.rest_speed_deg_s)
    fric = _filter(np.where(stuck, 0.0, f_c * np.sign(om_w)), sos, st.zero_phase)
    band = f_c * np.clip(_filter(stuck.astype(float), sos, st.zero_phase), 0.0, 1.0)
    weight = (e.forearm_mass_kg * e.com_distance_m + model.limb_mass_kg * model.limb_com_m) * e.gravity_mps2
    grav = weight * np.sin(th + math.radians(e.beta_deg))
    needed = j * al + e.damping_nms_per_rad * om + fric + grav
    tau_p = needed - tau_m
    # uncertainty: pressure noise through the filter and the force map, the force maps' spread, friction
    sp = st.pressure_noise_bar * _noise_gain(st.cutoff_hz, dt, st.zero_phase)
    on1, on2 = t1 > 0.0, t2 > 0.0
    var = (on1 * s1 * np.asarray(fa(x1, bic)) * sp * lf) ** 2 + (
        on2 * s2 * np.asarray(fa(x2, tri)) * sp * d3
    ) ** 2
    if model.force_map_rel_sd > 0.0:
        f1 = s1 * np.asarray(active_force(x1, f["p1_bar"], bic))
        f2 = s2 * np.asarray(active_force(x2, f["p2_bar"], tri))
        sf = model.force_map_rel_sd
        var = var + (sf * on1 * f1 * lf) ** 2 + (sf * on2 * f2 * d3) ** 2
    var = var + band**2 / 3.0 + st.model_sd_nm**2
    t = np.arange(n) * dt
    return TorqueEstimate(t, th, om, al, t1, t2, tau_m, needed, tau_p, np.sqrt(var), band)
