"""CMAC with Gaussian receptive fields and the delta rule (eqs. 28-39).

The feature map (eqs. 29-32) is kept apart from the weights and the learning rule (eqs. 33-39):

- input s = [s_1, s_2] (here [x, x_d]) quantised over [s_min, s_max] with r_i intervals (eq. 29),
  q_i = (s_max - s_min)/r_i, n_i = r_i + 1 field centres μ_ij = s_min + j q_i, widths σ_i = σ_scale·q_i;
- G_j(s) = exp(-Σ_i (s_i - μ_ij)²/σ_i²) (eq. 31), φ = [G_1 … G_nr] with n_r = n_1 n_2 (eq. 32);
- u_c = wᵀφ (eq. 33); w ← w + η ε f_a(x) φ (eq. 39), ε = ë + k_d ė + k_p e (eq. 34).

Truly local: only the fields within a window of the input's nearest centre are evaluated, the window
chosen from σ so that every field left out is below exp(-3²) ≈ 1.2e-4 of its peak (:func:`window_of`:
±2 centres at the arm's σ = 0.82 q, ±3 at σ = q). That is the CMAC's point and what makes a step cost
O(window²) rather than O(n_r). ``phi_dense`` is the plain reference the lookups are tested against.
Two robustness guards (documented in docs/model.md): a dead zone on |ε| (no learning from noise) and weight bounds ±w_max
(projection), standard in adaptive control to rule out parameter drift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control_core._jit import inline_kernel, kernel
from control_core.errors import check_int, check_range

# A field is active when it can exceed exp(-TRUNCATION_SIGMAS²) ≈ 1.2e-4 of its peak: the window holds the
# centres within window_of(σ) of the nearest one (a dropped centre is at least window + ½ cells away).
TRUNCATION_SIGMAS = 3.0
WINDOW = 3  # the widest window, at the largest σ allowed (σ = q: dropped fields below exp(-3.5²) ≈ 5e-6)


def window_of(sigma_scale: float) -> int:
    """Centres each side of the nearest one that a lookup visits at σ = sigma_scale · q."""
    return max(0, min(WINDOW, math.ceil(TRUNCATION_SIGMAS * sigma_scale - 0.5)))


@dataclass(frozen=True)
class CMACConfig:
    """s_min, s_max: input ranges (s_1 = x, s_2 = x_d) [m]; r: quantisation resolution r_i (eq. 29);
    sigma_scale: σ_i / q_i; eta: learning rate η; kp_eps [1/s²], kd_eps [1/s]: the filtered-error gains
    of eq. 34; deadzone: |ε| below which no learning [m/s²]; w_max: weight bound [bar]; acc_weight: the
    weight of ë in ε (eq. 34 has 1; the default 0 drops it because ë from motion capture is dominated by
    noise at any useful bandwidth — docs/model.md, "CMAC filtered error"); preview_s: with reference
    inputs, the output is read at the reference ``preview_s`` ahead while learning uses the present one,
    so the error is credited to the command that caused it through the loop's delay [s]; eps_filter_hz:
    first-order low-pass on ε before learning (0: off) [Hz]."""

    s_min: tuple[float, float]
    s_max: tuple[float, float]
    r: tuple[int, int] = (24, 24)
    sigma_scale: float = 1.0
    eta: float = 3e-5
    kp_eps: float = 400.0
    kd_eps: float = 40.0
    deadzone: float = 0.0
    w_max: float = 3.0
    acc_weight: float = 0.0
    preview_s: float = 0.015
    eps_filter_hz: float = 0.0

    def __post_init__(self) -> None:
        for i in range(2):
            if not (
                math.isfinite(self.s_min[i])
                and math.isfinite(self.s_max[i])
                and self.s_min[i] < self.s_max[i]
            ):
                raise ValueError(
                    f"CMAC input range {i}: s_min={self.s_min[i]} must be < s_max={self.s_max[i]}"
                )
            check_int(f"r[{i}]", self.r[i], 1, 400)
        object.__setattr__(self, "sigma_scale", check_range("sigma_scale", self.sigma_scale, 0.1, 1.0))
        object.__setattr__(self, "eta", check_range("eta", self.eta, 0.0, 1.0))
        object.__setattr__(self, "kp_eps", check_range("kp_eps", self.kp_eps, 0.0, 1e7, "1/s²"))
        object.__setattr__(self, "kd_eps", check_range("kd_eps", self.kd_eps, 0.0, 1e5, "1/s"))
        object.__setattr__(self, "deadzone", check_range("deadzone", self.deadzone, 0.0, 1e6, "m/s²"))
        object.__setattr__(self, "w_max", check_range("w_max", self.w_max, 1e-6, 100.0, "bar"))
        object.__setattr__(self, "acc_weight", check_range("acc_weight", self.acc_weight, 0.0, 1.0))
        object.__setattr__(self, "preview_s", check_range("preview_s", self.preview_s, 0.0, 0.2, "s"))
        object.__setattr__(
            self, "eps_filter_hz", check_range("eps_filter_hz", self.eps_filter_hz, 0.0, 500.0, "Hz")
        )

    @property
    def n(self) -> tuple[int, int]:
        return self.r[0] + 1, self.r[1] + 1

    @property
    def n_r(self) -> int:
        return self.n[0] * self.n[1]

    def packed(self) -> np.ndarray:
        """[s0_min, 1/q0, n0, s1_min, 1/q1, n1, 1/σ², eta, kp_eps, kd_eps, deadzone, w_max, acc_weight,
        preview_s, eps_filter_hz, exp(-2/σ²), window] (σ in units of q; reciprocals, so that a lookup
        multiplies instead of dividing)."""
        q0 = (self.s_max[0] - self.s_min[0]) / self.r[0]
        q1 = (self.s_max[1] - self.s_min[1]) / self.r[1]
        return np.array(
            [
                self.s_min[0],
                1.0 / q0,
                self.n[0],
                self.s_min[1],
                1.0 / q1,
                self.n[1],
                1.0 / (self.sigma_scale * self.sigma_scale),
                self.eta,
                self.kp_eps,
                self.kd_eps,
                self.deadzone,
                self.w_max,
                self.acc_weight,
                self.preview_s,
                self.eps_filter_hz,
                math.exp(-2.0 / (self.sigma_scale * self.sigma_scale)),  # the recurrence's step, once
                window_of(self.sigma_scale),
            ]
        )


(
    C_S0,
    C_IQ0,
    C_N0,
    C_S1,
    C_IQ1,
    C_N1,
    C_INV,
    C_ETA,
    C_KP,
    C_KD,
    C_DZ,
    C_WMAX,
    C_ACC,
    C_PREV,
    C_EPSF,
    C_DD,
    C_W,
) = range(17)
CMAC_PACKED_LEN = 17
WINDOW_CELLS = (2 * WINDOW + 1) ** 2
# Scratch of a stored lookup (the CMAC class): the active fields, then the separable column factors.
ACTIVE_MAX = WINDOW_CELLS + 2 * WINDOW + 1
# Scratch a caller allocates for the control step's fused lookups: one window's column factors.
COLS_MAX = 2 * WINDOW + 1


def phi_dense(s: tuple[float, float], cfg: CMACConfig) -> np.ndarray:
    """Reference φ(s) of eqs. 30-32 over all n_r fields (index j = j1·n2 + j2)."""
    n0, n1 = cfg.n
    mu0 = cfg.s_min[0] + np.arange(n0) * (cfg.s_max[0] - cfg.s_min[0]) / cfg.r[0]
    mu1 = cfg.s_min[1] + np.arange(n1) * (cfg.s_max[1] - cfg.s_min[1]) / cfg.r[1]
    sig0 = cfg.sigma_scale * (cfg.s_max[0] - cfg.s_min[0]) / cfg.r[0]
    sig1 = cfg.sigma_scale * (cfg.s_max[1] - cfg.s_min[1]) / cfg.r[1]
    g0 = np.exp(-((s[0] - mu0) ** 2) / sig0**2)
    g1 = np.exp(-((s[1] - mu1) ** 2) / sig1**2)
    return np.outer(g0, g1).ravel()


@inline_kernel
def cmac_window_o(
    s0: float, s1: float, c: np.ndarray, co: int, cols: np.ndarray
) -> tuple[int, int, int, int, int, float, float, float]:
    """The window of active fields at s: writes the column factors to ``cols[0:b1-b0]`` and returns
    (n1, a0, a1, b0, b1, first row factor, its ratio, the ratio's step): the rows a0..a1-1 and
    columns b0..b1-1 of the fields within the config's window (:func:`window_of`) of the nearest."""
    n0 = int(c[co + C_N0])
    n1 = int(c[co + C_N1])
    u0 = (s0 - c[co + C_S0]) * c[co + C_IQ0]
    u1 = (s1 - c[co + C_S1]) * c[co + C_IQ1]
    dd = c[co + C_DD]  # exp(-2 inv), packed once
    if not (abs(u0) < 1e15 and abs(u1) < 1e15):  # NaN, ±inf or absurd: no field is active (compiled,
        return n1, 0, 0, 0, 0, 0.0, 0.0, dd  # int() of such a number is undefined; in Python it raises)
    c0 = int(math.floor(u0 + 0.5))
    c1 = int(math.floor(u1 + 0.5))
    inv = c[co + C_INV]
    win = int(c[co + C_W])
    b0 = max(0, c1 - win)
    b1 = min(n1, c1 + win + 1)
    # Separable, and along each axis the Gaussians at consecutive centres follow a recurrence:
    # exp(-(d-m)²/σ²) = exp(-d²/σ²) · Π ratios with ratio_m = exp((2d - 2m + 1)/σ²). The two axes' first
    # factors share one exp (their product is all a field needs): three exps a lookup.
    d1 = u1 - b0
    r = math.exp((2.0 * d1 - 1.0) * inv)
    gv = 1.0
    for b in range(b1 - b0):
        cols[b] = gv
        gv *= r
        r *= dd
    a0 = max(0, c0 - win)
    d0 = u0 - a0
    ga = math.exp(-(d0 * d0 + d1 * d1) * inv)
    r = math.exp((2.0 * d0 - 1.0) * inv)
    return n1, a0, min(n0, c0 + win + 1), b0, b1, ga, r, dd


@kernel
def cmac_active_k(s0: float, s1: float, cv: np.ndarray, idx: np.ndarray, g: np.ndarray) -> int:
    """Indices and activations of the fields near s, in ``idx`` and ``g`` (``ACTIVE_MAX`` each; the
    window's column factors are kept after the cells); returns how many."""
    n1, a0, a1, b0, b1, ga, r, dd = cmac_window_o(s0, s1, cv, 0, g[WINDOW_CELLS:])
    k = 0
    for a in range(a0, a1):
        for b in range(b0, b1):
            idx[k] = a * n1 + b
            g[k] = ga * g[WINDOW_CELLS + b - b0]
            k += 1
        ga *= r
        r *= dd
    return k


# --- the lookups of the control step (and of the CMAC class): each field is used as it is computed ---------


@inline_kernel
def _row_sum(wr: np.ndarray, cols: np.ndarray, nb: int) -> float:
    """Σ_{b<nb} wr[b]·cols[b], in order. An interior window's row (5 or 7 columns) gets a loop of
    constant length, which the compiler unrolls (a loop of unknown length ran its remainder code, one
    field at a time: ~20 % of a lookup)."""
    row = 0.0
    if nb == 5:
        for b in range(5):
            row += wr[b] * cols[b]
    elif nb == 7:
        for b in range(7):
            row += wr[b] * cols[b]
    else:
        for b in range(nb):
            row += wr[b] * cols[b]
    return row


@inline_kernel
def _row_learn(wr: np.ndarray, cols: np.ndarray, nb: int, step: float, wmax: float) -> None:
    """wr[b] += step·cols[b] within ±wmax for b < nb (constant-length loops as in :func:`_row_sum`)."""
    if nb == 5:
        for b in range(5):
            wr[b] = min(max(wr[b] + step * cols[b], -wmax), wmax)
    elif nb == 7:
        for b in range(7):
            wr[b] = min(max(wr[b] + step * cols[b], -wmax), wmax)
    else:
        for b in range(nb):
            wr[b] = min(max(wr[b] + step * cols[b], -wmax), wmax)


@inline_kernel
def cmac_output_at_o(s0: float, s1: float, c: np.ndarray, co: int, w: np.ndarray, cols: np.ndarray) -> float:
    """u_c = wᵀφ(s) (eq. 33) over the window, with φ computed where it is used (nothing stored)."""
    n1, a0, a1, b0, b1, ga, r, dd = cmac_window_o(s0, s1, c, co, cols)
    u = 0.0
    nb = b1 - b0
    for a in range(a0, a1):
        # φ is separable: a row's sum of w·column factor, times the row's factor. Each row is its own
        # chain of additions, so the processor overlaps the rows instead of waiting on one long chain.
        # A row's view keeps the inner index a range's (no wrap-around test).
        u += ga * _row_sum(w[a * n1 + b0 :], cols, nb)
        ga *= r
        r *= dd
    return u


@inline_kernel
def cmac_learn_at_o(
    s0: float, s1: float, c: np.ndarray, co: int, w: np.ndarray, cols: np.ndarray, eps: float, fa: float
) -> None:
    """The delta rule (eq. 39) at s, with the dead zone and the weight bound, φ computed on the fly."""
    if abs(eps) <= c[co + C_DZ]:
        return
    step = c[co + C_ETA] * eps * fa
    wmax = c[co + C_WMAX]
    n1, a0, a1, b0, b1, ga, r, dd = cmac_window_o(s0, s1, c, co, cols)
    nb = b1 - b0
    for a in range(a0, a1):
        _row_learn(w[a * n1 + b0 :], cols, nb, step * ga, wmax)
        ga *= r
        r *= dd


class CMAC:
    """One CMAC (one muscle). ``predict(s)`` is eq. 33; ``update(s, eps, fa)`` is eq. 39.

    >>> c = CMAC(CMACConfig(s_min=(0.0, 0.0), s_max=(1.0, 1.0), r=(10, 10), eta=0.1))
    >>> c.predict((0.5, 0.5))
    0.0
    >>> c.update((0.5, 0.5), eps=1.0, fa=1.0)
    >>> round(c.predict((0.5, 0.5)), 4) > 0
    True
    """

    def __init__(self, cfg: CMACConfig, weights: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self._cv = cfg.packed()
        self.w = np.zeros(cfg.n_r) if weights is None else self._checked(weights)
        self._idx = np.zeros(ACTIVE_MAX, dtype=np.int64)
        self._g = np.zeros(ACTIVE_MAX)
        self._cols = np.zeros(COLS_MAX)

    def _checked(self, w: np.ndarray) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        if w.shape != (self.cfg.n_r,):
            raise ValueError(f"CMAC weights have shape {w.shape}, expected ({self.cfg.n_r},)")
        if not np.all(np.isfinite(w)):
            raise ValueError("CMAC weights contain non-finite values")
        return w.copy()

    def phi(self, s: tuple[float, float]) -> np.ndarray:
        """Local φ scattered into a dense vector (for comparison with :func:`phi_dense`)."""
        k = cmac_active_k(s[0], s[1], self._cv, self._idx, self._g)
        out = np.zeros(self.cfg.n_r)
        out[self._idx[:k]] = self._g[:k]
        return out

    def predict(self, s: tuple[float, float]) -> float:
        return float(cmac_output_at_o(s[0], s[1], self._cv, 0, self.w, self._cols))

    def update(self, s: tuple[float, float], eps: float, fa: float) -> None:
        cmac_learn_at_o(s[0], s[1], self._cv, 0, self.w, self._cols, eps, fa)
