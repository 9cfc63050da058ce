"""A documented population of plausible arms and patients, and where the nominal numbers come from.

The nominal device link (``ElbowParams``' defaults) is the build :data:`DEVICE_LINK_BUILD` describes; a
patient's forearm-and-hand follows the anthropometric tables (:func:`limb_from_anthropometrics`);
:func:`sample_plants` draws plants around both, with every range stated in :data:`RANGES` and argued in
docs/model.md ("The plant population"). A plant is a :class:`~control_core.plant.PlantParams`; its JSON
form (:func:`plant_to_json`) is what ``rehab plants sample`` writes and ``--plant`` reads.
"""

from __future__ import annotations

import json
import math
import random
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from control_core.errors import check_int, check_range
from control_core.pam import PamParams
from control_core.patient import PatientParams
from control_core.plant import PlantParams
from control_core.sensors import SensorParams
from control_core.valves import ValveParams


@dataclass(frozen=True)
class LinkPart:
    """One part of the device's forearm link: mass [kg], centre from the joint [m], own inertia about its
    centre [kg·m²]."""

    name: str
    mass_kg: float
    com_m: float
    inertia_own_kgm2: float


# The nominal forearm link as built: a 6061 aluminium flat bar 250 × 40 × 10 mm (2,700 kg/m³ → 0.270 kg,
# a slender rod about its end: m L²/12 about its centre), a 230 mm forearm trough cuff with its straps
# centred 210 mm from the joint (0.296 kg; its own radius of gyration L/√12 = 66 mm), and the hub, the
# triceps pulley (r = 22 mm) and the bearing housing at the joint (0.234 kg). Together: 0.800 kg with
# its centre at 0.120 m and 0.0201 kg·m² about the joint — the defaults of ``ElbowParams`` (0.0200).
DEVICE_LINK_BUILD: tuple[LinkPart, ...] = (
    LinkPart("aluminium flat bar 250x40x10 mm", 0.270, 0.125, 0.270 * 0.25**2 / 12.0),
    LinkPart("forearm trough cuff 230 mm", 0.2964, 0.210, 0.2964 * 0.23**2 / 12.0),
    LinkPart("hub, triceps pulley and bearing housing", 0.2336, 0.0, 0.00005),
)


def link_properties(parts: tuple[LinkPart, ...] = DEVICE_LINK_BUILD) -> tuple[float, float, float]:
    """(mass [kg], centre of mass from the joint [m], inertia about the joint [kg·m²]) of a built link."""
    m = sum(p.mass_kg for p in parts)
    ml = sum(p.mass_kg * p.com_m for p in parts)
    j = sum(p.inertia_own_kgm2 + p.mass_kg * p.com_m**2 for p in parts)
    return m, ml / m, j


# Forearm and hand as one segment (elbow axis to ulnar styloid): Winter, *Biomechanics and Motor Control
# of Human Movement*, 4th ed. (2009), table 4.1: mass 0.022 of body mass, centre of mass 0.682 of the
# segment length from the elbow, radius of gyration about the elbow 0.827 of it; the forearm's length is
# 0.146 of body height (Winter, fig. 4.1, after Drillis and Contini).
LIMB_MASS_FRACTION = 0.022
LIMB_COM_FRACTION = 0.682
LIMB_GYRATION_FRACTION = 0.827
FOREARM_HEIGHT_FRACTION = 0.146


def limb_from_anthropometrics(body_mass_kg: float, forearm_length_m: float) -> tuple[float, float, float]:
    """(mass [kg], centre of mass from the elbow [m], inertia about the elbow [kg·m²]) of a patient's
    forearm and hand from body mass and forearm length (elbow to wrist), by Winter's table 4.1."""
    check_range("body_mass_kg", body_mass_kg, 10.0, 250.0, "kg")
    check_range("forearm_length_m", forearm_length_m, 0.1, 0.4, "m")
    m = LIMB_MASS_FRACTION * body_mass_kg
    return m, LIMB_COM_FRACTION * forearm_length_m, m * (LIMB_GYRATION_FRACTION * forearm_length_m) ** 2


# name -> (low, high, how drawn, why). Factors multiply the nominal value.
RANGES: dict[str, tuple[float, float, str, str]] = {
    "link_inertia_factor": (0.6, 1.4, "uniform", "other links, cuffs and mountings of the same design"),
    "link_damping_factor": (0.5, 2.0, "log-uniform", "bearings, seals and cuff padding"),
    "body_height_m": (1.10, 1.95, "uniform", "a child of about 6 years to a tall adult"),
    "body_mass_index": (14.0, 36.0, "uniform", "underweight to obese; body mass clipped to 20-130 kg"),
    "passive_stiffness_nm_per_rad": (0.0, 3.0, "uniform", "relaxed to about 1.7x the severe preset's 1.8"),
    "spasticity_nms_per_rad": (0.0, 1.0, "uniform", "none to about 2x the severe preset's 0.51"),
    "voluntary_max_nm": (0.0, 1.5, "uniform", "no effort to a mild patient's full effort"),
    "valve_tau_s": (0.008, 0.050, "log-uniform", "proportional regulators with their tubing"),
    "onoff_pwm_share": (0.15, 0.15, "fraction", "the paper's switching valves instead"),
    "noise_factor": (0.5, 3.0, "log-uniform", "each sensor's noise: better cameras to a noisy rig"),
    "sensor_latency_s": (0.0, 0.010, "uniform", "motion capture latency"),
    "link_delay_s": (0.0, 0.010, "uniform", "device link and valve driver latency"),
    "pam_spread": (-0.15, 0.15, "uniform", "each muscle's stiffness, damping and force map scale"),
}


def _draw(rng: random.Random, key: str) -> float:
    lo, hi, how, _ = RANGES[key]
    if how == "log-uniform":
        return math.exp(rng.uniform(math.log(lo), math.log(hi)))
    return rng.uniform(lo, hi)


def _spread_pam(p: PamParams, rng: random.Random) -> PamParams:
    def f() -> float:
        return 1.0 + _draw(rng, "pam_spread")

    stiff, damp, force = f(), f(), f()
    return replace(
        p,
        k_n_per_m=p.k_n_per_m * stiff,
        k_h_n_per_m=tuple(k * stiff for k in p.k_h_n_per_m),
        c_h_ns_per_m=tuple(c * damp for c in p.c_h_ns_per_m),
        fa_coef=tuple(a * force for a in p.fa_coef),  # type: ignore[arg-type]
        fb_coef=tuple(b * force for b in p.fb_coef),  # type: ignore[arg-type]
        description=f"{p.name} spread: stiffness x{stiff:.3f}, damping x{damp:.3f}, force map x{force:.3f}",
    )


def sample_patient(rng: random.Random) -> PatientParams:
    """A patient: forearm and hand from height and body mass (Winter), tissue and effort over RANGES."""
    height = _draw(rng, "body_height_m")
    mass = min(130.0, max(20.0, _draw(rng, "body_mass_index") * height**2))
    m, com, j = limb_from_anthropometrics(mass, FOREARM_HEIGHT_FRACTION * height)
    return PatientParams(
        name=f"sampled {mass:.0f} kg, {height:.2f} m",
        limb_mass_kg=m,
        limb_com_m=com,
        limb_inertia_kgm2=j,
        stiffness_nm_per_rad=_draw(rng, "passive_stiffness_nm_per_rad"),
        rest_deg=rng.uniform(5.0, 20.0),
        spasticity_nms_per_rad=_draw(rng, "spasticity_nms_per_rad"),
        spastic_threshold_deg_s=rng.uniform(20.0, 60.0),
        voluntary_max_nm=_draw(rng, "voluntary_max_nm"),
        voluntary_scale_deg=5.0,
        impairment=0.5,  # the drawn values are the effective ones (see below)
    )


def _effective(p: PatientParams) -> PatientParams:
    """PatientParams scales stiffness by (1 + 3i), spasticity by i and effort by (1 - i); the sampler
    draws the effective values, so it stores them at the impairment that leaves them as drawn."""
    i = p.impairment
    return replace(
        p,
        stiffness_nm_per_rad=p.stiffness_nm_per_rad / (1.0 + 3.0 * i),
        spasticity_nms_per_rad=p.spasticity_nms_per_rad / i,
        voluntary_max_nm=p.voluntary_max_nm / (1.0 - i),
    )


def sample_plant(rng: random.Random, seed: int) -> PlantParams:
    nominal = PlantParams()
    e = nominal.elbow
    elbow = replace(
        e,
        inertia_kgm2=e.inertia_kgm2 * _draw(rng, "link_inertia_factor"),
        damping_nms_per_rad=e.damping_nms_per_rad * _draw(rng, "link_damping_factor"),
        biceps=_spread_pam(e.biceps, rng),
        triceps=_spread_pam(e.triceps, rng),
    )
    tau = _draw(rng, "valve_tau_s")
    if rng.random() < RANGES["onoff_pwm_share"][0]:
        # switching valves: fill and exhaust time constants of the same order as the drawn lag
        valves = ValveParams(mode="onoff_pwm", fill_tau_s=1.6 * tau, exhaust_tau_s=1.2 * tau)
    else:
        valves = ValveParams(tau_s=tau)
    s = nominal.sensors
    sensors = SensorParams(
        mocap_rate_hz=s.mocap_rate_hz,
        mocap_latency_s=_draw(rng, "sensor_latency_s"),
        angle_noise_deg=s.angle_noise_deg * _draw(rng, "noise_factor"),
        length_noise_m=s.length_noise_m * _draw(rng, "noise_factor"),
        pressure_noise_bar=s.pressure_noise_bar * _draw(rng, "noise_factor"),
        pressure_rate_hz=s.pressure_rate_hz,
    )
    patient = _effective(sample_patient(rng))
    return PlantParams(
        elbow=elbow,
        valves=valves,
        sensors=sensors,
        patient=patient,
        link_delay_s=_draw(rng, "link_delay_s"),
        seed=seed,
    )


def sample_plants(n: int, seed: int = 0) -> list[PlantParams]:
    """``n`` plants drawn with ``seed`` (the same seed gives the same plants; plant k's noise seed is
    derived from both, so plants differ in their sensor noise too)."""
    check_int("n", n, 1, 100_000)
    check_int("seed", seed, 0, 2**31 - 1)
    rng = random.Random(seed)
    return [sample_plant(rng, (seed * 100_003 + k) % 2**62) for k in range(n)]


def plant_to_json(p: PlantParams) -> dict[str, Any]:
    """A plant file: every parameter with its unit in its name (``PlantParams.to_dict``) and a header."""
    return {"format": "rehab-pam plant", "version": 1, "plant": p.to_dict()}


def plant_from_json(data: Any, source: str = "plant") -> PlantParams:
    """Read a plant file (or a bare ``PlantParams.to_dict``); errors name the file and the field."""
    if not isinstance(data, dict):
        raise ValueError(f"{source}: a plant file is a JSON object")
    body = data.get("plant", data) if data.get("format") == "rehab-pam plant" else data
    if not isinstance(body, dict):
        raise ValueError(f"{source}: 'plant' must be an object")
    try:
        return PlantParams.from_dict(body)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: {exc}") from None


def read_plant(path: str | Path) -> PlantParams:
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read plant file {p}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"plant file {p} is not JSON: {exc.msg} at line {exc.lineno}") from None
    return plant_from_json(data, str(p))
