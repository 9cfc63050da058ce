"""The antagonistic elbow: geometry and kinematics (eqs. 1-5, 21) and joint parameters (eqs. 4, 6-7).

Biceps P1 runs from N1 on the upper arm to N2 on the forearm (eq. 3); triceps P2 wraps a pulley of
radius d3 at the joint (eq. 2). Contractions (positive = shorter, as eq. 8 needs) are::

    x1(θ) = x1_0 + L1(0) - L1(θ)        dx1/dθ = l_F(θ)   (eq. 5: the biceps moment arm)
    x2(θ) = x2_0 - d3 θ                 dx2/dθ = -d3

so the joint torque of muscle tensions T1, T2 is T1·l_F - T2·d3 (eq. 4). ``x1_0``/``x2_0`` are the
mounting pre-contractions at θ = 0. Eq. 1 prints L10 = d5 + d6, which equals L1(0) of eq. 3 only when
d1 = d2; we use L1(0) from eq. 3 (docs/model.md).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from control_core.errors import check_range
from control_core.pam import PamParams, load_pam


@dataclass(frozen=True)
class ElbowParams:
    """Geometry [m], inertia, gravity and range of the rig (fig. 2). Angles in degrees at this boundary.

    d1, d2: offsets of the biceps attachments N1 (upper arm) and N2 (forearm) from the arm axes [m].
    d5, d6: distances of N1 and N2 from the joint along the arms [m] (eq. 3).
    d3: triceps pulley radius = triceps moment arm [m] (eq. 2). d4: triceps fitting (geometry only).
    d7, d8: triceps sections at θ = 0 [m] (L20 = d7 + d8, eq. 1).
    x1_0_m, x2_0_m: contraction of each muscle at θ = 0 [m] (mounting).
    inertia_kgm2: J of the forearm link about the joint [kg·m²]; damping_nms_per_rad: C [N·m·s/rad].
    forearm_mass_kg, com_distance_m: m_s and l_OG of eq. 4; beta_deg: β of eq. 4 (gravity torque is
        -m_s g l_OG sin(θ + β), so the vented arm hangs at θ = -β).
    theta_min_deg, theta_max_deg: joint hard stops (device range).
    biceps, triceps: the two PAMs.
    """

    d1_m: float = 0.025
    d2_m: float = 0.025
    d3_m: float = 0.022
    d4_m: float = 0.02
    d5_m: float = 0.02
    d6_m: float = 0.20
    d7_m: float = 0.11
    d8_m: float = 0.11
    x1_0_m: float = 0.004
    x2_0_m: float = 0.027
    inertia_kgm2: float = 0.02
    damping_nms_per_rad: float = 0.05
    forearm_mass_kg: float = 0.8
    com_distance_m: float = 0.12
    beta_deg: float = -2.5
    theta_min_deg: float = -10.0
    theta_max_deg: float = 60.0
    gravity_mps2: float = 9.81
    biceps: PamParams = field(default_factory=lambda: load_pam("dmsp-10-200n"))
    triceps: PamParams = field(default_factory=lambda: load_pam("dmsp-10-200n"))

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("d1_m", "d2_m", "d3_m", "d4_m", "d5_m", "d6_m", "d7_m", "d8_m"):
            set_(self, name, check_range(name, getattr(self, name), 1e-4, 1.0, "m"))
        for name in ("x1_0_m", "x2_0_m"):
            set_(self, name, check_range(name, getattr(self, name), -0.1, 0.2, "m"))
        set_(self, "inertia_kgm2", check_range("inertia_kgm2", self.inertia_kgm2, 1e-5, 10.0, "kg·m²"))
        set_(
            self,
            "damping_nms_per_rad",
            check_range("damping_nms_per_rad", self.damping_nms_per_rad, 0.0, 100.0, "N·m·s/rad"),
        )
        set_(self, "forearm_mass_kg", check_range("forearm_mass_kg", self.forearm_mass_kg, 0.0, 50.0, "kg"))
        set_(self, "com_distance_m", check_range("com_distance_m", self.com_distance_m, 0.0, 1.0, "m"))
        set_(self, "beta_deg", check_range("beta_deg", self.beta_deg, -90.0, 90.0, "deg"))
        set_(self, "theta_min_deg", check_range("theta_min_deg", self.theta_min_deg, -90.0, 90.0, "deg"))
        set_(
            self,
            "theta_max_deg",
            check_range("theta_max_deg", self.theta_max_deg, self.theta_min_deg + 1.0, 170.0, "deg"),
        )
        set_(self, "gravity_mps2", check_range("gravity_mps2", self.gravity_mps2, 0.0, 20.0, "m/s²"))
        # The biceps triangle must stay a triangle over the whole range (eq. 5's α in (0, π)).
        for th in (self.theta_min_deg, self.theta_max_deg):
            al = alpha(math.radians(th), self)
            if not 0.0 < al < math.pi:
                raise ValueError(
                    f"geometry d1/d2/d5/d6 gives a degenerate biceps at theta={th} deg (alpha={al:.3f} rad)"
                )

    @property
    def l10_m(self) -> float:
        """L1 at θ = 0 from eq. 3 (eq. 1's d5 + d6 when d1 = d2)."""
        return float(biceps_length(0.0, self))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["biceps"] = self.biceps.to_dict()
        d["triceps"] = self.triceps.to_dict()
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ElbowParams:
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown elbow parameter(s) {unknown}; allowed: {sorted(known)}")
        d = dict(data)
        for m in ("biceps", "triceps"):
            if m in d:
                d[m] = load_pam(d[m]) if isinstance(d[m], str) else PamParams.from_dict(d[m])
        return cls(**d)

    def with_mass_scale(self, factor: float) -> ElbowParams:
        """The whole system's equivalent mass times ``factor`` (fig. 15's model uncertainty)."""
        return replace(
            self,
            inertia_kgm2=self.inertia_kgm2 * factor,
            forearm_mass_kg=self.forearm_mass_kg * factor,
            biceps=replace(self.biceps, m_eq_kg=self.biceps.m_eq_kg * factor),
            triceps=replace(self.triceps, m_eq_kg=self.triceps.m_eq_kg * factor),
        )


def alpha(theta_rad: np.ndarray | float, e: ElbowParams) -> np.ndarray | float:
    """Eq. 5's α: the angle at the joint in the triangle N1-O-N2."""
    return math.pi - math.atan(e.d1_m / e.d5_m) - math.atan(e.d2_m / e.d6_m) - theta_rad


def biceps_length(theta_rad: np.ndarray | float, e: ElbowParams) -> np.ndarray | float:
    """L1(θ) of eq. 3 [m]."""
    l11 = e.d6_m - (e.d1_m * np.sin(theta_rad) - e.d5_m * np.cos(theta_rad))
    l12 = e.d1_m * np.cos(theta_rad) + e.d5_m * np.sin(theta_rad) - e.d2_m
    return np.sqrt(l11 * l11 + l12 * l12)


def moment_arm_biceps(theta_rad: np.ndarray | float, e: ElbowParams) -> np.ndarray | float:
    """l_F(θ) of eq. 5 [m] (= -dL1/dθ)."""
    a = math.hypot(e.d1_m, e.d5_m)
    b = math.hypot(e.d2_m, e.d6_m)
    al = alpha(theta_rad, e)
    return a * b * np.sin(al) / np.sqrt(a * a + b * b - 2 * a * b * np.cos(al))


def triceps_length(theta_rad: np.ndarray | float, e: ElbowParams) -> np.ndarray | float:
    """L2(θ) of eq. 2 [m]."""
    return e.d7_m + e.d8_m + e.d3_m * theta_rad


def contractions(theta_rad: np.ndarray | float, e: ElbowParams) -> tuple[Any, Any]:
    """(x1, x2) [m]: the muscles' contractions at θ (eq. 21 with contraction positive)."""
    x1 = e.x1_0_m + e.l10_m - biceps_length(theta_rad, e)
    x2 = e.x2_0_m - e.d3_m * np.asarray(theta_rad)
    return x1, x2


# Packed layout for the kernels.
(
    E_D1,
    E_D2,
    E_D3,
    E_D5,
    E_D6,
    E_X10,
    E_X20,
    E_L10,
    E_J,
    E_C,
    E_MS,
    E_LOG,
    E_BETA,
    E_THMIN,
    E_THMAX,
    E_G,
    E_A,
    E_B,
    E_ALPHA0,
    E_SG,
    E_CG,
) = range(21)
ELBOW_PACKED_LEN = 21


def pack_elbow(e: ElbowParams) -> np.ndarray:
    v = np.zeros(ELBOW_PACKED_LEN)
    v[E_D1], v[E_D2], v[E_D3], v[E_D5], v[E_D6] = e.d1_m, e.d2_m, e.d3_m, e.d5_m, e.d6_m
    v[E_X10], v[E_X20], v[E_L10] = e.x1_0_m, e.x2_0_m, e.l10_m
    v[E_J], v[E_C], v[E_MS], v[E_LOG] = (
        e.inertia_kgm2,
        e.damping_nms_per_rad,
        e.forearm_mass_kg,
        e.com_distance_m,
    )
    v[E_BETA] = math.radians(e.beta_deg)
    v[E_THMIN], v[E_THMAX] = math.radians(e.theta_min_deg), math.radians(e.theta_max_deg)
    v[E_G] = e.gravity_mps2
    v[E_A], v[E_B] = math.hypot(e.d1_m, e.d5_m), math.hypot(e.d2_m, e.d6_m)
    v[E_ALPHA0] = math.pi - math.atan(e.d1_m / e.d5_m) - math.atan(e.d2_m / e.d6_m)
    # gravity's sin(θ + β) = sin(γ - α) with γ = α0 + β and α = α0 - θ (eq. 5's angle): the simulated
    # arm takes it from the kinematics' sin α and cos α, two products instead of a third libm call a substep
    v[E_SG], v[E_CG] = math.sin(v[E_ALPHA0] + v[E_BETA]), math.cos(v[E_ALPHA0] + v[E_BETA])
    return v
