"""A single pneumatic artificial muscle: the knowledge-guided spring-dashpot model (eqs. 8-20).

Model (eq. 8-9), with ``x`` the contraction [m] from the vented nominal length (positive = shorter)::

    m̃ ẍ = -k x - Σ_h k_h x_h + F_active - ζ sign(ẋ)
    k_h x_h = c_h (ẋ - ẋ_h)          h = 1..N          (so ẋ_h = ẋ - (k_h/c_h) x_h)
    F_active = max(0, f_a(x) P + f_b(x)),   f_a, f_b quadratic in x (eqs. 19-20)

State vector (eq. 14): ``X = [x_1 … x_N, x, ẋ]``; ``state_space`` builds A, B, C of eqs. 15-17 for any N.

Coulomb friction at ẋ = 0 is treated implicitly (a velocity-level, set-valued sign): in each step the
friction impulse opposes the free velocity change and can at most bring the velocity to zero, so the
muscle sticks while |net force| ≤ ζ and never chatters (docs/model.md, "Friction").
"""

from __future__ import annotations

import functools
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from control_core._jit import inline_kernel, kernel
from control_core.errors import check_all, check_int, check_range

MAX_ORDER = 10
PRESETS = ("paper-table1", "dmsp-10-200n")


@dataclass(frozen=True)
class PamParams:
    """Parameters of one PAM (Table 1 layout). Units are in the field names.

    m_eq_kg: equivalent moving mass m̃ [kg].
    zeta_n: Coulomb resistance ζ [N] (Table 1: 0.08·m̃·g).
    k_n_per_m: linear (static) spring k [N/m].
    k_h_n_per_m, c_h_ns_per_m: the N spring-dashpot (Maxwell) modules, k_h [N/m] and c_h [N·s/m];
        N = len(k_h_n_per_m) is the model order.
    fa_coef: f_a(x) = a2 x² + a1 x + a0, (a2, a1, a0) in [N/(m²·bar), N/(m·bar), N/bar].
    fb_coef: f_b(x) = b2 x² + b1 x + b0, (b2, b1, b0) in [N/m², N/m, N].
    p_max_bar: working pressure limit [bar]; p_cap_bar: absolute hardware cap [bar] (≥ p_max_bar).
    nominal_length_m: vented nominal length [m].
    contraction_max_m, stretch_max_m: end stops of x in [-stretch_max, contraction_max] [m]; None = none
        (the paper's model has none).
    """

    name: str
    m_eq_kg: float
    zeta_n: float
    k_n_per_m: float
    k_h_n_per_m: tuple[float, ...]
    c_h_ns_per_m: tuple[float, ...]
    fa_coef: tuple[float, float, float]
    fb_coef: tuple[float, float, float]
    p_max_bar: float = 6.0
    p_cap_bar: float = 8.0
    nominal_length_m: float = 0.2
    contraction_max_m: float | None = None
    stretch_max_m: float | None = None
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "m_eq_kg", check_range("m_eq_kg", self.m_eq_kg, 1e-6, 1e3, "kg"))
        set_(self, "zeta_n", check_range("zeta_n", self.zeta_n, 0.0, 1e4, "N"))
        set_(self, "k_n_per_m", check_range("k_n_per_m", self.k_n_per_m, 0.0, 1e8, "N/m"))
        kh = tuple(self.k_h_n_per_m)
        ch = tuple(self.c_h_ns_per_m)
        check_int("order N (len(k_h_n_per_m))", len(kh), 1, MAX_ORDER)
        if len(ch) != len(kh):
            raise ValueError(
                f"c_h_ns_per_m has {len(ch)} values but k_h_n_per_m has {len(kh)}: one per module"
            )
        set_(self, "k_h_n_per_m", check_all("k_h_n_per_m", kh, 1e-9, 1e8, "N/m"))
        set_(self, "c_h_ns_per_m", check_all("c_h_ns_per_m", ch, 1e-9, 1e8, "N·s/m"))
        for name in ("fa_coef", "fb_coef"):
            coef = tuple(getattr(self, name))
            if len(coef) != 3:
                raise ValueError(f"{name} must have 3 coefficients (x², x, 1), got {len(coef)}")
            set_(self, name, check_all(name, coef, -1e7, 1e7))
        set_(self, "p_cap_bar", check_range("p_cap_bar", self.p_cap_bar, 0.1, 10.0, "bar"))
        set_(self, "p_max_bar", check_range("p_max_bar", self.p_max_bar, 0.1, self.p_cap_bar, "bar"))
        set_(
            self, "nominal_length_m", check_range("nominal_length_m", self.nominal_length_m, 1e-3, 10.0, "m")
        )
        if self.contraction_max_m is not None:
            lim = 0.5 * self.nominal_length_m
            set_(
                self,
                "contraction_max_m",
                check_range("contraction_max_m", self.contraction_max_m, 1e-4, lim, "m"),
            )
        if self.stretch_max_m is not None:
            lim = 0.2 * self.nominal_length_m
            set_(self, "stretch_max_m", check_range("stretch_max_m", self.stretch_max_m, 0.0, lim, "m"))

    @property
    def order(self) -> int:
        return len(self.k_h_n_per_m)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for key in ("k_h_n_per_m", "c_h_ns_per_m", "fa_coef", "fb_coef"):
            d[key] = list(d[key])
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PamParams:
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown PAM parameter(s) {unknown}; allowed: {sorted(known)}")
        missing = sorted(
            k
            for k in ("m_eq_kg", "zeta_n", "k_n_per_m", "k_h_n_per_m", "c_h_ns_per_m", "fa_coef", "fb_coef")
            if k not in data
        )
        if missing:
            raise ValueError(f"missing PAM parameter(s) {missing}")
        d = dict(data)
        d.setdefault("name", "custom")
        for key in ("k_h_n_per_m", "c_h_ns_per_m", "fa_coef", "fb_coef"):
            if not isinstance(d[key], list | tuple):
                raise ValueError(f"{key} must be a list of numbers, got {d[key]!r}")
            d[key] = tuple(d[key])
        return cls(**d)


def read_param_file(path: str | Path) -> dict[str, Any]:
    """Read a JSON or TOML parameter file into a dict (ValueError naming the file when malformed)."""
    p = Path(path)
    text = p.read_text()
    try:
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{p}: not a valid parameter file ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: a parameter file must hold an object/table at the top level")
    return data


def load_pam(name_or_path: str | Path) -> PamParams:
    """Load a shipped preset by name (``PRESETS``) or a JSON/TOML parameter file."""
    if str(name_or_path) in PRESETS:
        text = resources.files("control_core.presets").joinpath(f"pam-{name_or_path}.json").read_text()
        return PamParams.from_dict(json.loads(text))
    p = Path(name_or_path)
    if not p.exists():
        raise ValueError(
            f"PAM parameters {name_or_path!s}: neither a preset {list(PRESETS)} nor an existing file"
        )
    data = read_param_file(p)
    data = data.get("pam", data)  # identification output nests the PAM under "pam"
    return PamParams.from_dict(data)


# --- force map (eqs. 19-20) ---------------------------------------------------------------------------


def fa(x_m: np.ndarray | float, p: PamParams) -> np.ndarray | float:
    a2, a1, a0 = p.fa_coef
    return (a2 * x_m + a1) * x_m + a0


def fb(x_m: np.ndarray | float, p: PamParams) -> np.ndarray | float:
    b2, b1, b0 = p.fb_coef
    return (b2 * x_m + b1) * x_m + b0


def active_force(x_m: np.ndarray | float, p_bar: np.ndarray | float, p: PamParams) -> np.ndarray | float:
    """F_active = max(0, f_a(x)·P + f_b(x)) [N]: a muscle only pulls (eq. 12's F_active ≥ 0)."""
    return np.maximum(0.0, fa(x_m, p) * p_bar + fb(x_m, p))


# --- state space (eqs. 10-17) -------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def state_space(p: PamParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A, B, C of eqs. 15-17 for order N; state ``[x_1 … x_N, x, ẋ]``, input u = (F_active + f̃)/m̃."""
    n = p.order
    kh = np.asarray(p.k_h_n_per_m)
    ch = np.asarray(p.c_h_ns_per_m)
    a = np.zeros((n + 2, n + 2))
    a[np.arange(n), np.arange(n)] = -kh / ch
    a[:n, n + 1] = 1.0
    a[n, n + 1] = 1.0
    a[n + 1, :n] = -kh / p.m_eq_kg
    a[n + 1, n] = -p.k_n_per_m / p.m_eq_kg
    b = np.zeros((n + 2, 1))
    b[n + 1, 0] = 1.0
    c = np.zeros((1, n + 2))
    c[0, n] = 1.0
    for m in (a, b, c):  # cached: shared, so read-only
        m.setflags(write=False)
    return a, b, c


def dynamics(t: float, state: np.ndarray, force_n: float, p: PamParams) -> np.ndarray:
    """dX/dt for ``X = [x_1 … x_N, x, ẋ]`` under a net applied force (eq. 8 with f̃ = -ζ sign(ẋ)).

    The reference (smooth-solver) form: friction is ``-ζ·sign(ẋ)`` exactly as printed, so it is only
    well-posed away from ẋ = 0; the stepping kernel treats the stick phase (see module docstring).
    """
    a, b, _ = state_space(p)
    u = (force_n - p.zeta_n * np.sign(state[-1])) / p.m_eq_kg
    return a @ state + b[:, 0] * u


# --- packed parameters and kernels --------------------------------------------------------------------
# Layout of the packed float64 vector the kernels read (offsets are part of the kernel contract).
P_M, P_ZETA, P_K, P_N, P_PMAX, P_CMAX, P_SMAX = 0, 1, 2, 3, 4, 5, 6
P_FA, P_FB, P_KH = 7, 10, 13
PACKED_LEN = P_KH + 2 * MAX_ORDER


def pack(p: PamParams) -> np.ndarray:
    v = np.zeros(PACKED_LEN)
    v[P_M], v[P_ZETA], v[P_K], v[P_N], v[P_PMAX] = p.m_eq_kg, p.zeta_n, p.k_n_per_m, p.order, p.p_max_bar
    v[P_CMAX] = math.inf if p.contraction_max_m is None else p.contraction_max_m
    v[P_SMAX] = math.inf if p.stretch_max_m is None else p.stretch_max_m
    v[P_FA : P_FA + 3] = p.fa_coef
    v[P_FB : P_FB + 3] = p.fb_coef
    v[P_KH : P_KH + p.order] = p.k_h_n_per_m
    v[P_KH + MAX_ORDER : P_KH + MAX_ORDER + p.order] = p.c_h_ns_per_m
    return v


@kernel
def active_force_k(x: float, p_bar: float, pp: np.ndarray) -> float:
    return active_force_o(x, p_bar, pp, 0)


@inline_kernel
def active_force_o(x: float, p_bar: float, a: np.ndarray, o: int) -> float:
    """F_active(x, P) ≥ 0 (eqs. 19-20) with the muscle's packed parameters at ``a[o:]``."""
    fa_ = (a[o + P_FA] * x + a[o + P_FA + 1]) * x + a[o + P_FA + 2]
    fb_ = (a[o + P_FB] * x + a[o + P_FB + 1]) * x + a[o + P_FB + 2]
    f = fa_ * p_bar + fb_
    return f if f > 0.0 else 0.0


@kernel
def fa_k(x: float, pp: np.ndarray) -> float:
    return fa_o(x, pp, 0)


@inline_kernel
def fa_o(x: float, a: np.ndarray, o: int) -> float:
    return (a[o + P_FA] * x + a[o + P_FA + 1]) * x + a[o + P_FA + 2]


@kernel
def maxwell_force_k(xh: np.ndarray, pp: np.ndarray) -> float:
    """Σ_h k_h x_h [N], the force of the spring-dashpot modules."""
    return maxwell_force_o(xh, 0, pp, 0)


@inline_kernel
def maxwell_force_o(s: np.ndarray, so: int, a: np.ndarray, o: int) -> float:
    """:func:`maxwell_force_k` with the modules' states at ``s[so:]`` and the muscle at ``a[o:]``."""
    n = int(a[o + P_N])
    f = 0.0
    for h in range(n):
        f += a[o + P_KH + h] * s[so + h]
    return f


@kernel
def maxwell_update_k(xh: np.ndarray, v: float, dt: float, pp: np.ndarray) -> None:
    """Advance ẋ_h = v - (k_h/c_h) x_h exactly over dt with v held (stable for any stiffness)."""
    n = int(pp[P_N])
    for h in range(n):
        a = pp[P_KH + h] / pp[P_KH + MAX_ORDER + h]
        e = math.exp(-a * dt)
        xh[h] = xh[h] * e + v * (1.0 - e) / a


@kernel
def maxwell_factors_k(dt: float, pp: np.ndarray, out: np.ndarray) -> None:
    """out[h] = exp(-a_h dt), out[MAX_ORDER + h] = (1 - exp(-a_h dt))/a_h with a_h = k_h/c_h: the exact
    update factors of eq. 9 over a step of dt, computed once per control period instead of per substep."""
    n = int(pp[P_N])
    for h in range(n):
        a = pp[P_KH + h] / pp[P_KH + MAX_ORDER + h]
        e = math.exp(-a * dt)
        out[h] = e
        out[MAX_ORDER + h] = (1.0 - e) / a


@inline_kernel
def maxwell_update_fo(
    s: np.ndarray, so: int, v: float, f: np.ndarray, fo: int, a: np.ndarray, o: int
) -> None:
    """:func:`maxwell_update_k` with precomputed factors (:func:`maxwell_factors_k`) at ``f[fo:]``, the
    module states at ``s[so:]`` and the muscle at ``a[o:]``."""
    n = int(a[o + P_N])
    for h in range(n):
        s[so + h] = s[so + h] * f[fo + h] + v * f[fo + MAX_ORDER + h]


@kernel
def pam_substep_k(s: np.ndarray, force_n: float, from_pressure: bool, dt: float, pp: np.ndarray) -> None:
    """One semi-implicit step of eq. 8-9 in place. ``s = [x, ẋ, x_1 … x_N]``.

    ``force_n`` is the applied force [N]; when ``from_pressure`` it is a pressure [bar] and the force is
    F_active(x, P) ≥ 0. Friction is implicit (stick when the free velocity change is within ζ·dt/m̃);
    end stops (when set) are inelastic.
    """
    x = s[0]
    v = s[1]
    f_app = active_force_k(x, force_n, pp) if from_pressure else force_n
    f_nf = f_app - pp[P_K] * x - maxwell_force_k(s[2:], pp)
    m = pp[P_M]
    v_free = v + dt * f_nf / m
    dv_fric = dt * pp[P_ZETA] / m
    if abs(v_free) <= dv_fric:
        v_new = 0.0
    elif v_free > 0.0:
        v_new = v_free - dv_fric
    else:
        v_new = v_free + dv_fric
    x_new = x + dt * v_new
    if x_new > pp[P_CMAX]:
        x_new = pp[P_CMAX]
        v_new = 0.0 if v_new > 0.0 else v_new
    elif x_new < -pp[P_SMAX]:
        x_new = -pp[P_SMAX]
        v_new = 0.0 if v_new < 0.0 else v_new
    maxwell_update_k(s[2:], v_new, dt, pp)
    s[0] = x_new
    s[1] = v_new


@kernel
def simulate_pam_k(
    t: np.ndarray,
    u: np.ndarray,
    from_pressure: bool,
    dt_max: float,
    pp: np.ndarray,
    out_x: np.ndarray,
    out_v: np.ndarray,
) -> None:
    """Zero-order-hold input ``u`` at samples ``t``; writes x, ẋ at each sample. The state starts at rest
    at the contraction found in ``out_x[0]`` on entry (Maxwell modules relaxed)."""
    s = np.zeros(2 + MAX_ORDER)
    s[0] = out_x[0]
    out_v[0] = 0.0
    for i in range(1, t.shape[0]):
        span = t[i] - t[i - 1]
        n_sub = max(1, int(math.ceil(span / dt_max - 1e-9)))
        dt = span / n_sub
        for _ in range(n_sub):
            pam_substep_k(s, u[i - 1], from_pressure, dt, pp)
        out_x[i] = s[0]
        out_v[i] = s[1]


@dataclass(frozen=True)
class PamResponse:
    """Result of :func:`simulate_pam`: sample times [s], contraction x [m], velocity ẋ [m/s]."""

    t_s: np.ndarray
    x_m: np.ndarray
    v_mps: np.ndarray


def check_time(t: np.ndarray, name: str = "t") -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"column {name!r} needs at least 2 samples, got {t.size}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"column {name!r} has non-finite values")
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(
            f"column {name!r} must be strictly increasing: sample {i + 1} (0-based) has {t[i + 1]} after {t[i]}"
        )
    return t


def simulate_pam(
    t_s: np.ndarray,
    p: PamParams,
    *,
    force_n: np.ndarray | None = None,
    pressure_bar: np.ndarray | None = None,
    dt_max_s: float = 1e-4,
    x0_m: float = 0.0,
) -> PamResponse:
    """Replay a force or pressure history through eq. 8-9 (zero-order hold, state starts at rest).

    ``force_n`` is applied as given (it may be negative: a net force including external loads);
    ``pressure_bar`` goes through the force map with F_active ≥ 0.
    """
    t = check_time(t_s)
    if (force_n is None) == (pressure_bar is None):
        raise ValueError("give exactly one input: force_n or pressure_bar")
    name = "force_n" if force_n is not None else "pressure_bar"
    u = np.asarray(force_n if force_n is not None else pressure_bar, dtype=float)
    if u.shape != t.shape:
        raise ValueError(f"column {name!r} has {u.size} samples but 't' has {t.size}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"column {name!r} has non-finite values")
    if pressure_bar is not None and (u.min() < 0 or u.max() > p.p_cap_bar):
        raise ValueError(f"column 'pressure_bar' must be within [0, {p.p_cap_bar:g}] bar (the cap)")
    check_range("dt_max_s", dt_max_s, 1e-7, 1e-2, "s")
    x = np.empty_like(t)
    x[0] = check_range("x0_m", x0_m, -p.nominal_length_m, p.nominal_length_m, "m")
    v = np.empty_like(t)
    simulate_pam_k(t, u, pressure_bar is not None, dt_max_s, pack(p), x, v)
    return PamResponse(t, x, v)
