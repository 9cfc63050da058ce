"""A patient's forearm as the device sees it: mass, passive stiffness, spasticity, voluntary effort.

The torque the patient adds at the elbow [N·m]::

    τ_p = -m_l g l_l sin(θ + β)                         limb weight (same hanging direction as the rig)
          - K_eff (θ - θ_rest)                          passive tissue stiffness
          - B_eff max(0, |ω| - ω_th) sign(ω)            velocity-dependent (spastic) resistance
          + τ_vol,max,eff tanh((θ_target - θ)/θ_scale)  voluntary effort towards the target

with K_eff = K (1 + 3 i), B_eff = B i, τ_vol,max,eff = τ_vol,max (1 - i) for impairment i in [0, 1]:
a more impaired arm is stiffer, more spastic and helps less. A patient improves over sessions by a
lower impairment (see ``improved``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from control_core.errors import check_range


@dataclass(frozen=True)
class PatientParams:
    """limb_mass_kg, limb_com_m, limb_inertia_kgm2: forearm and hand [kg, m, kg·m² about the elbow];
    stiffness_nm_per_rad, rest_deg: passive stiffness and its rest angle; spasticity_nms_per_rad,
    spastic_threshold_deg_s: velocity-dependent resistance above a threshold speed; voluntary_max_nm,
    voluntary_scale_deg: voluntary torque towards the target; impairment: 0 (none) .. 1 (severe)."""

    name: str = "none"
    limb_mass_kg: float = 0.0
    limb_com_m: float = 0.15
    limb_inertia_kgm2: float = 0.0
    stiffness_nm_per_rad: float = 0.0
    rest_deg: float = 2.5
    spasticity_nms_per_rad: float = 0.0
    spastic_threshold_deg_s: float = 30.0
    voluntary_max_nm: float = 0.0
    voluntary_scale_deg: float = 5.0
    impairment: float = 0.0

    def __post_init__(self) -> None:
        for name, lo, hi, unit in (
            ("limb_mass_kg", 0.0, 10.0, "kg"),
            ("limb_com_m", 0.0, 0.5, "m"),
            ("limb_inertia_kgm2", 0.0, 1.0, "kg·m²"),
            ("stiffness_nm_per_rad", 0.0, 50.0, "N·m/rad"),
            ("rest_deg", -30.0, 120.0, "deg"),
            ("spasticity_nms_per_rad", 0.0, 20.0, "N·m·s/rad"),
            ("spastic_threshold_deg_s", 0.0, 500.0, "deg/s"),
            ("voluntary_max_nm", 0.0, 20.0, "N·m"),
            ("voluntary_scale_deg", 0.1, 90.0, "deg"),
            ("impairment", 0.0, 1.0, ""),
        ):
            object.__setattr__(self, name, check_range(name, getattr(self, name), lo, hi, unit))

    def improved(self, delta: float) -> PatientParams:
        """The same patient with impairment lowered by ``delta`` (clipped to [0, 1])."""
        return replace(self, impairment=min(1.0, max(0.0, self.impairment - delta)))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PatientParams:
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(
                f"unknown patient parameter(s) {unknown}; allowed: {sorted(cls.__dataclass_fields__)}"
            )
        return cls(**data)


def _adult(name: str, impairment: float) -> PatientParams:
    # Forearm + hand of an adult: ~2.2 % of 70 kg body mass, centre ~0.15 m from the elbow (anthropometric
    # tables, e.g. Winter, Biomechanics and Motor Control of Human Movement, table 4.1).
    m, com = 1.6, 0.15
    return PatientParams(
        name=name,
        limb_mass_kg=m,
        limb_com_m=com,
        limb_inertia_kgm2=m * com**2 + 0.008,
        stiffness_nm_per_rad=0.5,
        rest_deg=10.0,
        spasticity_nms_per_rad=0.6,
        spastic_threshold_deg_s=40.0,
        voluntary_max_nm=1.5,
        voluntary_scale_deg=5.0,
        impairment=impairment,
    )


PATIENT_PRESETS: dict[str, PatientParams] = {
    "none": PatientParams(),
    "mild": _adult("mild", 0.25),
    "moderate": _adult("moderate", 0.55),
    "severe": _adult("severe", 0.85),
}


def load_patient(name: str) -> PatientParams:
    if name not in PATIENT_PRESETS:
        raise ValueError(f"patient={name!r} is not one of {list(PATIENT_PRESETS)}")
    return PATIENT_PRESETS[name]


PT_M, PT_COM, PT_J, PT_K, PT_REST, PT_B, PT_WTH, PT_VOL, PT_VSCALE = range(9)
PATIENT_PACKED_LEN = 9


def pack_patient(p: PatientParams) -> np.ndarray:
    i = p.impairment
    out = np.zeros(PATIENT_PACKED_LEN)
    out[PT_M], out[PT_COM], out[PT_J] = p.limb_mass_kg, p.limb_com_m, p.limb_inertia_kgm2
    out[PT_K] = p.stiffness_nm_per_rad * (1.0 + 3.0 * i)
    out[PT_REST] = math.radians(p.rest_deg)
    out[PT_B] = p.spasticity_nms_per_rad * i
    out[PT_WTH] = math.radians(p.spastic_threshold_deg_s)
    out[PT_VOL] = p.voluntary_max_nm * (1.0 - i)
    out[PT_VSCALE] = math.radians(p.voluntary_scale_deg)
    return out
