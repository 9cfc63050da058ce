"""System identification of the PAM model (§3.3, eqs. 8-9 and 19-20; Table 2's metrics).

Two modes:

* :func:`identify_pam` fits the 2N+3 viscoelastic parameters ``m̃, ζ, k, k_h, c_h`` of eq. 8-9 by output
  error: the model is simulated (:func:`control_core.pam.simulate_pam`, the same kernel every other part
  of the product uses) from the measured input and its ``x`` is compared with the measured ``x`` over
  all identification records at once (``scipy.optimize.least_squares``, trust-region reflective, in
  log-parameter space, within positive bounds) from a knowledge-guided start
  (:func:`knowledge_guided_start`). The force map f_a, f_b (and the end stops, pressure limits) are
  taken from a given :class:`~control_core.pam.PamParams` and are not fitted here.
* :func:`fit_force_map` fits f_a, f_b (eqs. 19-20) to isometric (P, x, F) data by linear least squares
  and reports R² (the paper's fig. 5: R² = 0.9878).

Input of a record: a ``force_n`` column is the net force of eq. 8, applied as given; a ``pressure_bar``
column is applied through the force map *inside the simulation* (F_active(x_model, P) ≥ 0), as the
model is used everywhere else (``rehab simulate pam``, the arm plant). The paper instead converted
pressure to force with the measured x before identifying; ``identify_pam(..., pressure_in_loop=False)``
does that (docs/identification.md discusses the difference).

Everything here is pure computation (numpy/scipy) plus CSV/JSON reading and writing.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from control_core.errors import check_int, check_range
from control_core.metrics import identification_metrics
from control_core.pam import (
    MAX_ORDER,
    PamParams,
    active_force,
    check_time,
    load_pam,
    simulate_pam,
)

__all__ = [
    "FIT_FIELDS",
    "IDENT_KINDS",
    "VALIDATION_KINDS",
    "DatasetFit",
    "IdentDataset",
    "IdentResult",
    "evaluate",
    "fit_force_map",
    "identify_pam",
    "knowledge_guided_start",
    "default_bounds",
    "load_ident_csv",
    "read_numeric_csv",
    "synthetic_ident_data",
    "synthetic_isometric_data",
    "load_isometric_csv",
    "write_csv",
    "write_identified_params",
]

FIT_FIELDS = ("m_eq_kg", "zeta_n", "k_n_per_m", "k_h_n_per_m", "c_h_ns_per_m")
IDENT_KINDS = ("sweep", "ramp")
VALIDATION_KINDS = ("square-0.5hz", "square-1hz", "triangle-0.5hz", "triangle-1hz")
KIND_LABELS = {
    "sweep": "Sweep (0.2 to 1 Hz)",
    "ramp": "Sweep (30 to 300 N)",
    "square-0.5hz": "Square (0.5 Hz)",
    "square-1hz": "Square (1 Hz)",
    "triangle-0.5hz": "Triangle (0.5 Hz)",
    "triangle-1hz": "Triangle (1 Hz)",
}
# Bounds: a factor around the start in each direction (log space), within PamParams' valid ranges.
BOUND_FACTOR = 1e3
_VALID = {
    "m_eq_kg": (1e-6, 1e3),
    "zeta_n": (1e-9, 1e4),
    "k_n_per_m": (1e-9, 1e8),
    "k_h_n_per_m": (1e-9, 1e8),
    "c_h_ns_per_m": (1e-9, 1e8),
}


# ------------------------------------------------------------------------------------------------ data


@dataclass(frozen=True, eq=False)
class IdentDataset:
    """One identification/validation record. ``force_n`` xor ``pressure_bar`` is the input.

    t_s [s] strictly increasing; x_m [m] measured contraction; force_n [N] net force of eq. 8;
    pressure_bar [bar] muscle pressure (needs ``force_map``, the PamParams whose f_a, f_b convert it).
    """

    name: str
    t_s: np.ndarray
    x_m: np.ndarray
    force_n: np.ndarray | None = None
    pressure_bar: np.ndarray | None = None
    force_map: PamParams | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        t = check_time(self.t_s, "t")
        object.__setattr__(self, "t_s", t)
        if (self.force_n is None) == (self.pressure_bar is None):
            raise ValueError(f"{self.name}: give exactly one input column, 'force_n' or 'pressure_bar'")
        for col in ("x_m", "force_n", "pressure_bar"):
            v = getattr(self, col)
            if v is None:
                continue
            a = np.asarray(v, dtype=float)
            if a.shape != t.shape:
                raise ValueError(f"{self.name}: column {col!r} has {a.size} samples but 't' has {t.size}")
            if not np.all(np.isfinite(a)):
                i = int(np.argmin(np.isfinite(a)))
                raise ValueError(f"{self.name}: column {col!r} has a non-finite value at data row {i + 1}")
            object.__setattr__(self, col, a)
        if self.pressure_bar is not None:
            if self.force_map is None:
                raise ValueError(
                    f"{self.name}: a 'pressure_bar' record needs a force map (--params PRESET|FILE or "
                    "--force-map ISO.csv) to turn pressure into force (eq. 20)"
                )
            p = self.pressure_bar
            if p.min() < 0.0 or p.max() > self.force_map.p_cap_bar:
                raise ValueError(
                    f"{self.name}: column 'pressure_bar' must be within [0, {self.force_map.p_cap_bar:g}] bar"
                )

    @property
    def input_column(self) -> str:
        return "force_n" if self.force_n is not None else "pressure_bar"

    def force_from_measured_x(self) -> np.ndarray:
        """The net force of eq. 8 [N]: ``force_n`` or F_active(x_measured, P) (the paper's conversion)."""
        if self.force_n is not None:
            return self.force_n
        assert self.force_map is not None and self.pressure_bar is not None
        return np.asarray(active_force(self.x_m, self.pressure_bar, self.force_map), dtype=float)


def read_numeric_csv(
    path: str | Path, required: Sequence[str], one_of: Sequence[str] = ()
) -> dict[str, np.ndarray]:
    """Read a CSV with a header row into float columns.

    ``required`` columns must all be present, and exactly one of ``one_of`` (when given). Raises
    ValueError naming the file, and for bad cells the row (file line) and the column: empty file, missing
    column, ragged rows, non-numeric or non-finite cells.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    with p.open(newline="") as fh:
        rows = list(csv.reader(fh))
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{p}: empty file (expected a header row with {list(required)})")
    header = [h.strip() for h in rows[0]]
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise ValueError(f"{p}: duplicate column(s) {dup}")
    missing = [c for c in required if c not in header]
    if missing:
        raise ValueError(f"{p}: missing column(s) {missing} (header has {header})")
    if one_of:
        present = [c for c in one_of if c in header]
        if len(present) != 1:
            what = "none" if not present else f"both {present}"
            raise ValueError(f"{p}: needs exactly one of the columns {list(one_of)}, found {what}")
    data = rows[1:]
    if not data:
        raise ValueError(f"{p}: no data rows after the header")
    wanted = [c for c in header if c in set(required) | set(one_of)]
    cols: dict[str, list[float]] = {c: [] for c in wanted}
    idx = {c: header.index(c) for c in wanted}
    for r_i, row in enumerate(data, start=2):
        if len(row) != len(header):
            raise ValueError(f"{p}: row {r_i} has {len(row)} cells but the header has {len(header)}")
        for c in wanted:
            cell = row[idx[c]].strip()
            try:
                v = float(cell)
            except ValueError:
                raise ValueError(f"{p}: row {r_i}, column {c!r}: {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise ValueError(f"{p}: row {r_i}, column {c!r}: {cell!r} is not a finite number")
            cols[c].append(v)
    return {c: np.asarray(v, dtype=float) for c, v in cols.items()}


def load_ident_csv(path: str | Path, force_map_params: PamParams | None = None) -> IdentDataset:
    """Load a record with columns ``t`` [s], ``x_m`` [m] and ``force_n`` [N] or ``pressure_bar`` [bar].

    A ``pressure_bar`` record needs ``force_map_params`` (its f_a, f_b convert pressure to force).
    """
    cols = read_numeric_csv(path, ("t", "x_m"), ("force_n", "pressure_bar"))
    try:
        check_time(cols["t"], "t")
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return IdentDataset(
        name=Path(path).name,
        t_s=cols["t"],
        x_m=cols["x_m"],
        force_n=cols.get("force_n"),
        pressure_bar=cols.get("pressure_bar"),
        force_map=force_map_params,
    )


def write_csv(path: str | Path, columns: Mapping[str, np.ndarray]) -> None:
    """Write equal-length float columns with a header (``repr`` precision, so a round trip is exact)."""
    names = list(columns)
    arrays = [np.asarray(columns[n], dtype=float) for n in names]
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in zip(*arrays, strict=True):
            w.writerow([repr(float(v)) for v in row])


# ------------------------------------------------------------------------------------- synthetic data


def _profile(kind: str, t: np.ndarray, duration_s: float) -> tuple[np.ndarray, float]:
    """The paper's force profile (pull-only, in [0, peak]) and its peak [N] before scaling."""
    if kind == "sweep":  # 0.2 -> 1 Hz linear chirp, 280 N
        f0, f1 = 0.2, 1.0
        phase = 2 * np.pi * (f0 * t + (f1 - f0) / (2 * duration_s) * t * t)
        return 0.5 * (1 - np.cos(phase)), 280.0
    if kind == "ramp":  # 0.5 Hz, amplitude ramping 30 -> 300 N
        amp = (30.0 + (300.0 - 30.0) * t / duration_s) / 300.0
        return amp * 0.5 * (1 - np.cos(2 * np.pi * 0.5 * t)), 300.0
    shape, _, freq = kind.partition("-")
    f = float(freq.removesuffix("hz"))
    phase = (f * t) % 1.0
    if shape == "square":  # rest for the first half period, pull for the second
        return (phase >= 0.5).astype(float), 200.0
    tri = 1.0 - np.abs(2.0 * phase - 1.0)  # 0 at t = 0, 1 at half period
    return tri, 200.0


def synthetic_ident_data(
    params: PamParams,
    kind: str,
    seed: int = 0,
    *,
    noise_m: float = 0.0,
    input: str | None = None,
    fs_hz: float = 500.0,
    duration_s: float | None = None,
    dt_max_s: float = 1e-4,
) -> IdentDataset:
    """A synthetic record of ``params`` driven by one of the paper's signals (§3.3, fig. 6).

    ``kind``: identification ``"sweep"`` (sinusoidal sweep 0.2 -> 1 Hz, 280 N) or ``"ramp"`` (0.5 Hz
    sinusoid, amplitude 30 -> 300 N); validation ``"square-0.5hz"``, ``"square-1hz"``,
    ``"triangle-0.5hz"``, ``"triangle-1hz"`` (200 N). A muscle only pulls, so every profile runs
    between 0 and its peak (``peak·(1 - cos)/2`` for the sinusoids) and starts at 0 with the muscle at rest.

    ``input="force"`` applies the profile as the net force of eq. 8, as printed (the paper's 280 N);
    ``input="pressure"`` realises it with the pressure that gives that force isometrically at x = 0,
    P = (F - f_b(0)) / f_a(0), clipped to [0, p_max] (the rig's actual input; forces then stay far above
    ζ while x stays within the stroke). Default: ``"force"`` for a model without end stops (the paper's),
    ``"pressure"`` for one with end stops (a physical muscle such as ``dmsp-10-200n``, whose static spring
    k alone could not hold 280 N within its 50 mm stroke).

    ``noise_m``: standard deviation of white Gaussian noise on the measured x [m] (seeded by ``seed``).
    Default durations: 20 s for the identification signals, 10 s for the validation ones.
    """
    if kind not in IDENT_KINDS + VALIDATION_KINDS:
        raise ValueError(f"kind={kind!r} is not one of {list(IDENT_KINDS + VALIDATION_KINDS)}")
    mode = input or ("force" if params.contraction_max_m is None else "pressure")
    if mode not in ("force", "pressure"):
        raise ValueError(f"input={input!r} must be 'force' or 'pressure'")
    check_range("noise_m", noise_m, 0.0, 1.0, "m")
    check_range("fs_hz", fs_hz, 1.0, 1e5, "Hz")
    dur = duration_s if duration_s is not None else (20.0 if kind in IDENT_KINDS else 10.0)
    check_range("duration_s", dur, 0.1, 3600.0, "s")
    t = np.arange(round(dur * fs_hz) + 1) / fs_hz
    shape, peak = _profile(kind, t, dur)
    force = peak * shape
    rng = np.random.default_rng(seed)
    name = f"{kind}"
    if mode == "force":
        r = simulate_pam(t, params, force_n=force, dt_max_s=dt_max_s)
        x = r.x_m + rng.normal(0.0, noise_m, t.size) if noise_m > 0 else r.x_m
        return IdentDataset(name, t, x, force_n=force, force_map=params)
    a0, b0 = params.fa_coef[2], params.fb_coef[2]
    if a0 <= 0:
        raise ValueError(f"{params.name}: f_a(0) = {a0:g} N/bar <= 0, pressure cannot realise a force")
    p = np.clip((force - b0) / a0, 0.0, params.p_max_bar)
    p[shape == 0.0] = 0.0
    r = simulate_pam(t, params, pressure_bar=p, dt_max_s=dt_max_s)
    x = r.x_m + rng.normal(0.0, noise_m, t.size) if noise_m > 0 else r.x_m
    return IdentDataset(name, t, x, pressure_bar=p, force_map=params)


def synthetic_isometric_data(
    params: PamParams,
    seed: int = 0,
    *,
    noise_n: float = 0.0,
    x_m: Sequence[float] | None = None,
    p_bar: Sequence[float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Isometric (P, x, F) samples of ``params``' force map (fig. 4), flattened; F ≥ 0 as measured.

    Default grid: x from 0 to 80 % of the contraction limit (or 0-0.04 m) in 9 steps, P = 0.5 ... p_max.
    """
    xmax = 0.8 * params.contraction_max_m if params.contraction_max_m is not None else 0.04
    xs = np.asarray(x_m if x_m is not None else np.linspace(0.0, xmax, 9), dtype=float)
    ps = np.asarray(p_bar if p_bar is not None else np.linspace(0.5, params.p_max_bar, 12), dtype=float)
    pg, xg = np.meshgrid(ps, xs)
    f = np.asarray(active_force(xg, pg, params), dtype=float)
    if noise_n > 0:
        f = np.maximum(0.0, f + np.random.default_rng(seed).normal(0.0, noise_n, f.shape))
    return pg.ravel(), xg.ravel(), f.ravel()


# --------------------------------------------------------------------------------- force map (eq. 19-20)


def fit_force_map(
    p_bar: Sequence[float] | np.ndarray,
    x_m: Sequence[float] | np.ndarray,
    force_n: Sequence[float] | np.ndarray,
) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
    """Fit F = f_a(x)·P + f_b(x) with quadratic f_a, f_b (eqs. 19-20) to isometric data.

    Linear least squares on the regressors [x²P, xP, P, x², x, 1]. Samples with F ≤ 0 (a slack muscle:
    the clamp of eq. 12, not the linear map) are left out. Returns ``(fa_coef, fb_coef, r2)``, the
    coefficients in the order (x², x, 1) of PamParams, and R² over the samples used.
    """
    p = np.asarray(p_bar, dtype=float).ravel()
    x = np.asarray(x_m, dtype=float).ravel()
    f = np.asarray(force_n, dtype=float).ravel()
    if not (p.size == x.size == f.size):
        raise ValueError(f"P, x, F must have the same length, got {p.size}, {x.size}, {f.size}")
    for name, a in (("pressure_bar", p), ("x_m", x), ("force_n", f)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"column {name!r} has non-finite values")
    keep = f > 0.0
    if np.count_nonzero(keep) < 6:
        raise ValueError(
            f"fit_force_map needs at least 6 samples with force_n > 0, got {np.count_nonzero(keep)}"
        )
    p, x, f = p[keep], x[keep], f[keep]
    if np.unique(x).size < 3 or np.unique(p).size < 2:
        raise ValueError("fit_force_map needs at least 3 distinct x_m and 2 distinct pressure_bar values")
    a = np.column_stack([x * x * p, x * p, p, x * x, x, np.ones_like(x)])
    scale = np.max(np.abs(a), axis=0)
    coef, *_ = np.linalg.lstsq(a / scale, f, rcond=None)
    coef = coef / scale
    resid = f - a @ coef
    ss_tot = float(np.sum((f - f.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / ss_tot if ss_tot > 0 else math.nan
    fa_coef = (float(coef[0]), float(coef[1]), float(coef[2]))
    fb_coef = (float(coef[3]), float(coef[4]), float(coef[5]))
    return fa_coef, fb_coef, r2


def load_isometric_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Isometric data with columns ``pressure_bar``, ``x_m``, ``force_n``."""
    cols = read_numeric_csv(path, ("pressure_bar", "x_m", "force_n"))
    return cols["pressure_bar"], cols["x_m"], cols["force_n"]


# -------------------------------------------------------------------------------------- the fit (eq. 8-9)


@dataclass(frozen=True)
class DatasetFit:
    """Table 2's metrics of the model's x against one record's measured x."""

    name: str
    role: str  # "identification" | "validation"
    mse_m2: float
    mape: float  # fraction (0.11 = 11 %); samples with |x| <= 1 % of max |x| are skipped
    rmse_m: float
    r2: float
    n_samples: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "role": self.role,
            "mse_m2": self.mse_m2,
            "mape": self.mape,
            "rmse_m": self.rmse_m,
            "r2": self.r2,
            "n_samples": self.n_samples,
        }


@dataclass(frozen=True)
class IdentResult:
    """Result of :func:`identify_pam`.

    params: the identified model (force map and limits from the template), modules sorted by time
        constant c_h/k_h ascending. start: the knowledge-guided start. fits: metrics per identification
        record. rel_std_error: linearised standard error of each fitted parameter relative to its value
        (from the Jacobian at the optimum; a large value means the data hardly determine it; NaN for a
        parameter that ended on a bound). at_bound: such parameters, e.g. ``"k_h_n_per_m[0]"``.
    """

    params: PamParams
    start: PamParams
    fits: tuple[DatasetFit, ...]
    bounds: dict[str, tuple[tuple[float, ...], tuple[float, ...]]]
    rel_std_error: dict[str, tuple[float, ...]]
    cost: float
    nfev: int
    njev: int
    success: bool
    message: str
    runtime_s: float
    pressure_in_loop: bool
    at_bound: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "order": self.params.order,
            "start": {k: _as_list(getattr(self.start, k)) for k in FIT_FIELDS},
            "bounds": {k: [list(lo), list(hi)] for k, (lo, hi) in self.bounds.items()},
            "rel_std_error": {k: list(v) for k, v in self.rel_std_error.items()},
            "cost": self.cost,
            "nfev": self.nfev,
            "njev": self.njev,
            "success": self.success,
            "message": self.message,
            "runtime_s": self.runtime_s,
            "pressure_in_loop": self.pressure_in_loop,
            "at_bound": list(self.at_bound),
            "fits": [f.to_dict() for f in self.fits],
        }


def _as_list(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def _theta(p: PamParams) -> np.ndarray:
    return np.log(
        np.r_[p.m_eq_kg, max(p.zeta_n, 1e-9), max(p.k_n_per_m, 1e-9), p.k_h_n_per_m, p.c_h_ns_per_m]
    )


def _params_from_theta(theta: np.ndarray, template: PamParams, order: int) -> PamParams:
    v = np.exp(theta)
    return replace(
        template,
        m_eq_kg=float(v[0]),
        zeta_n=float(v[1]),
        k_n_per_m=float(v[2]),
        k_h_n_per_m=tuple(float(a) for a in v[3 : 3 + order]),
        c_h_ns_per_m=tuple(float(a) for a in v[3 + order : 3 + 2 * order]),
    )


def _sorted_modules(p: PamParams) -> PamParams:
    order = np.argsort(np.asarray(p.c_h_ns_per_m) / np.asarray(p.k_h_n_per_m), kind="stable")
    return replace(
        p,
        k_h_n_per_m=tuple(p.k_h_n_per_m[i] for i in order),
        c_h_ns_per_m=tuple(p.c_h_ns_per_m[i] for i in order),
    )


def _template_for(datasets: Sequence[IdentDataset], template: PamParams | None) -> PamParams:
    if template is not None:
        return template
    for d in datasets:
        if d.force_map is not None:
            return d.force_map
    return load_pam("paper-table1")


def _simulate(d: IdentDataset, p: PamParams, dt_max_s: float, pressure_in_loop: bool) -> np.ndarray:
    """x of model ``p`` on record ``d``: pressure through ``p``'s own force map (in the loop), or the
    record's force (``force_n``, or pressure converted with the measured x through the record's map)."""
    if d.pressure_bar is not None and pressure_in_loop:
        return simulate_pam(d.t_s, p, pressure_bar=d.pressure_bar, dt_max_s=dt_max_s).x_m
    return simulate_pam(d.t_s, p, force_n=d.force_from_measured_x(), dt_max_s=dt_max_s).x_m


def knowledge_guided_start(
    datasets: Sequence[IdentDataset], order: int = 4, template: PamParams | None = None
) -> PamParams:
    """A physically motivated start for :func:`identify_pam` (docs/identification.md).

    * k: the static force/displacement ratio mean(F)/mean(x) over all records (at DC the Maxwell
      modules carry no force, so only k balances the mean force).
    * m̃, b, κ, ζ: an equation-error fit F = m̃ẍ + bẋ + κx + ζ·sign(ẋ) on Savitzky-Golay derivatives of
      the measured x; m̃ is what the high-frequency content (ẍ) determines, b the dynamic damping.
    * time constants τ_h = c_h/k_h spread logarithmically from 10 sample intervals to a tenth of the
      longest record; c_h shares the dynamic damping b equally at the excitation's dominant frequency
      ω₀ (a Maxwell module's loss at ω₀ is c_h/(1+(ω₀τ_h)²)), k_h = c_h/τ_h.

    Any estimate that comes out non-positive falls back to a scale-based value (documented inline).
    """
    order = check_int("order", order, 1, MAX_ORDER)
    tpl = _template_for(datasets, template)
    f_all, x_all, rows = [], [], []
    dts, spans, w0s = [], [], []
    for d in datasets:
        f = d.force_from_measured_x()
        x = d.x_m
        dt = float(np.median(np.diff(d.t_s)))
        dts.append(dt)
        spans.append(float(d.t_s[-1] - d.t_s[0]))
        f_all.append(f)
        x_all.append(x)
        win = max(7, int(round(0.02 / dt)) | 1)
        if win < x.size:
            v = savgol_filter(x, win, 3, deriv=1, delta=dt)
            a = savgol_filter(x, win, 3, deriv=2, delta=dt)
            fs = savgol_filter(f, win, 3)
            vmax = np.max(np.abs(v)) or 1.0
            sgn = np.where(np.abs(v) > 1e-3 * vmax, np.sign(v), 0.0)
            rows.append((fs, a, v, x, sgn))
        spec = np.abs(np.fft.rfft(x - x.mean()))
        freqs = np.fft.rfftfreq(x.size, dt)
        if spec.size > 1:
            w0s.append(2 * np.pi * max(freqs[1 + int(np.argmax(spec[1:]))], freqs[1]))
    f_cat = np.concatenate(f_all)
    x_cat = np.concatenate(x_all)
    f_scale = float(np.max(np.abs(f_cat))) or 1.0
    x_scale = float(np.max(np.abs(x_cat))) or 1e-3
    mean_x, mean_f = float(np.mean(x_cat)), float(np.mean(f_cat))
    if mean_x > 0.05 * x_scale and mean_f > 0:
        k0 = mean_f / mean_x
    else:  # no usable DC level: the least-squares force/displacement ratio
        k0 = abs(float(np.dot(f_cat, x_cat) / max(np.dot(x_cat, x_cat), 1e-300)))
    k0 = k0 if k0 > 0 else f_scale / x_scale
    dt_s = float(min(dts))
    w0 = float(np.median(w0s)) if w0s else 2 * np.pi / max(spans)
    m0 = b0 = zeta0 = kdyn = math.nan
    if rows:
        fs = np.concatenate([r[0] for r in rows])
        reg = np.column_stack([np.concatenate([r[i] for r in rows]) for i in (1, 2, 3, 4)])
        sc = np.max(np.abs(reg), axis=0)
        sc[sc == 0] = 1.0
        coef, *_ = np.linalg.lstsq(reg / sc, fs, rcond=None)
        m0, b0, kdyn, zeta0 = (coef / sc).tolist()
    kdyn = kdyn if kdyn > k0 else 2.0 * k0
    # m̃: the regression's, unless unresolved; then a resonance well above the band the samples resolve
    w_hi = 2 * np.pi * 0.05 / dt_s
    m0 = m0 if m0 > 0 and math.isfinite(m0) else kdyn / w_hi**2
    # b: the regression's, else a damping ratio of 1 against the dynamic stiffness
    b0 = b0 if b0 > 0 and math.isfinite(b0) else 2.0 * math.sqrt(kdyn * m0)
    zeta0 = zeta0 if 0 < zeta0 < f_scale and math.isfinite(zeta0) else 0.01 * f_scale
    tau_lo = 10.0 * dt_s
    tau_hi = max(0.1 * max(spans), 2.0 * tau_lo)
    taus = np.geomspace(tau_lo, tau_hi, order) if order > 1 else np.array([math.sqrt(tau_lo * tau_hi)])
    c_h = b0 / order * (1.0 + (w0 * taus) ** 2)
    k_h = c_h / taus

    def clip(name: str, v: float) -> float:
        lo, hi = _VALID[name]
        return float(min(max(v, lo * 10), hi / 10))

    return replace(
        tpl,
        name=f"{tpl.name}-identified",
        m_eq_kg=clip("m_eq_kg", m0),
        zeta_n=clip("zeta_n", zeta0),
        k_n_per_m=clip("k_n_per_m", k0),
        k_h_n_per_m=tuple(clip("k_h_n_per_m", v) for v in k_h),
        c_h_ns_per_m=tuple(clip("c_h_ns_per_m", v) for v in c_h),
    )


def default_bounds(
    start: PamParams, f_scale_n: float | None = None
) -> dict[str, tuple[tuple[float, ...], tuple[float, ...]]]:
    """A factor ``BOUND_FACTOR`` (1e3) either side of the start, within PamParams' valid ranges; ζ at most
    the largest force of the data (a larger ζ would never let the muscle move)."""
    out: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {}
    for name in FIT_FIELDS:
        v = np.atleast_1d(np.asarray(getattr(start, name), dtype=float))
        lo_v, hi_v = _VALID[name]
        lo = np.maximum(v / BOUND_FACTOR, lo_v)
        hi = np.minimum(v * BOUND_FACTOR, hi_v)
        if name == "zeta_n" and f_scale_n:
            hi = np.minimum(hi, f_scale_n)
        out[name] = (tuple(lo.tolist()), tuple(hi.tolist()))
    return out


def _bounds_vectors(
    bounds: Mapping[str, Any], order: int
) -> tuple[np.ndarray, np.ndarray, dict[str, tuple[tuple[float, ...], tuple[float, ...]]]]:
    lo_all, hi_all, clean = [], [], {}
    unknown = sorted(set(bounds) - set(FIT_FIELDS))
    if unknown:
        raise ValueError(f"bounds: unknown field(s) {unknown}; allowed: {list(FIT_FIELDS)}")
    for name in FIT_FIELDS:
        if name not in bounds:
            raise ValueError(f"bounds: missing {name!r}")
        lo, hi = bounds[name]
        n = order if name in ("k_h_n_per_m", "c_h_ns_per_m") else 1
        lo = np.broadcast_to(np.asarray(lo, dtype=float), (n,)).copy()
        hi = np.broadcast_to(np.asarray(hi, dtype=float), (n,)).copy()
        vlo, vhi = _VALID[name]
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"bounds[{name!r}] must be finite")
        if np.any(lo <= 0) or np.any(hi <= lo):
            raise ValueError(
                f"bounds[{name!r}] must satisfy 0 < lower < upper, got {lo.tolist()}, {hi.tolist()}"
            )
        lo, hi = np.maximum(lo, vlo), np.minimum(hi, vhi)
        lo_all.append(lo)
        hi_all.append(hi)
        clean[name] = (tuple(lo.tolist()), tuple(hi.tolist()))
    return np.log(np.concatenate(lo_all)), np.log(np.concatenate(hi_all)), clean


def evaluate(
    params: PamParams,
    dataset: IdentDataset,
    role: str = "validation",
    *,
    dt_max_s: float = 1e-4,
    pressure_in_loop: bool = True,
) -> DatasetFit:
    """Table 2's metrics (control_core.metrics.identification_metrics) of ``params`` on one record."""
    x_model = _simulate(dataset, params, dt_max_s, pressure_in_loop)
    m = identification_metrics(dataset.x_m, x_model)
    return DatasetFit(dataset.name, role, m["mse"], m["mape"], m["rmse"], m["r2"], int(dataset.t_s.size))


def identify_pam(
    datasets: Sequence[IdentDataset],
    order: int = 4,
    start: PamParams | None = None,
    bounds: Mapping[str, Any] | None = None,
    *,
    template: PamParams | None = None,
    dt_max_s: float = 1e-4,
    max_nfev: int = 200,
    diff_step: float = 1e-4,
    pressure_in_loop: bool = True,
    workers: int | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> IdentResult:
    """Fit m̃, ζ, k, k_h, c_h (2N+3 parameters) of eq. 8-9 to the records by output error.

    datasets: identification records (all fitted together; each weighs equally, its residual is divided
        by its own std(x) and sqrt(samples)).
    order: N. start: a PamParams to start from (default :func:`knowledge_guided_start`); its order must
        equal ``order``. bounds: ``{field: (lower, upper)}`` for every field of ``FIT_FIELDS`` (scalars,
        or one per module for k_h, c_h); default :func:`default_bounds`. template: the PamParams whose
        force map, pressure limits and end stops the result keeps (default: the records' force map,
        else ``paper-table1``'s). dt_max_s: the simulation substep (as ``simulate_pam``; the fitted
        model is exact for the kernel at this step). diff_step: the forward-difference step in
        log-parameter space. workers: threads for the Jacobian columns (the kernel releases the GIL;
        default: up to 2). progress: called once an iteration with its number (1, 2, ...; at most
        ``max_nfev``) and the cost at the iterate (a progress bar's hook).
    """
    if not datasets:
        raise ValueError("identify_pam needs at least one identification record")
    order = check_int("order", order, 1, MAX_ORDER)
    check_range("dt_max_s", dt_max_s, 1e-7, 1e-2, "s")
    check_int("max_nfev", max_nfev, 1, 100000)
    check_range("diff_step", diff_step, 1e-10, 0.1)
    tpl = _template_for(datasets, template)
    # one force map for everything: pressure records are read through the template's map
    datasets = [
        d if d.pressure_bar is None or d.force_map is tpl else replace(d, force_map=tpl) for d in datasets
    ]
    t0 = time.perf_counter()
    if start is None:
        start = knowledge_guided_start(datasets, order, tpl)
    elif start.order != order:
        raise ValueError(f"start has order N = {start.order} but order={order}")
    f_scale = max(float(np.max(np.abs(d.force_from_measured_x()))) for d in datasets)
    b = bounds if bounds is not None else default_bounds(start, f_scale)
    lo, hi, clean_bounds = _bounds_vectors(b, order)
    theta0 = np.clip(_theta(start), lo + 1e-12, hi - 1e-12)
    weights = []
    for d in datasets:
        sd = float(np.std(d.x_m))
        if not sd > 0:
            raise ValueError(f"{d.name}: the measured x_m is constant; nothing to identify")
        weights.append(1.0 / (sd * math.sqrt(d.t_s.size)))

    def residuals(theta: np.ndarray) -> np.ndarray:
        p = _params_from_theta(theta, tpl, order)
        out = [
            w * (_simulate(d, p, dt_max_s, pressure_in_loop) - d.x_m)
            for d, w in zip(datasets, weights, strict=True)
        ]
        r = np.concatenate(out)
        # a diverging trial point (huge x) must not poison the trust region with inf/nan
        return np.nan_to_num(r, nan=1e6, posinf=1e6, neginf=-1e6)

    n_workers = workers if workers is not None else min(2, os.cpu_count() or 1)
    cache: dict[bytes, np.ndarray] = {}
    pool = ThreadPoolExecutor(max_workers=n_workers) if n_workers > 1 else None

    def fun(theta: np.ndarray) -> np.ndarray:
        key = theta.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = residuals(theta)
        return cache[key]

    iterations = [0]

    def jac(theta: np.ndarray) -> np.ndarray:
        r0 = fun(theta)
        iterations[0] += 1  # least_squares asks for one Jacobian an iteration
        if progress is not None:
            progress(iterations[0], 0.5 * float(r0 @ r0))
        steps = diff_step * np.maximum(1.0, np.abs(theta))

        def column(j: int) -> np.ndarray:
            h = steps[j] if theta[j] + steps[j] <= hi[j] else -steps[j]
            th = theta.copy()
            th[j] += h
            return (residuals(th) - r0) / h

        cols = list(pool.map(column, range(theta.size))) if pool else [column(j) for j in range(theta.size)]
        return np.column_stack(cols)

    try:
        sol = least_squares(
            fun, theta0, jac=jac, bounds=(lo, hi), method="trf", x_scale=1.0,
            xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=max_nfev,
        )  # fmt: skip
    finally:
        if pool:
            pool.shutdown()
    fitted = _params_from_theta(sol.x, tpl, order)
    rel = _relative_std_errors(sol.jac, sol.fun, order)
    flat_names = _flat_names(order)
    at_bound = tuple(
        n for n, v, a, b in zip(flat_names, sol.x, lo, hi, strict=True) if v - a < 1e-6 or b - v < 1e-6
    )
    for n in at_bound:  # on a bound the linearised error says nothing: the data want it further out
        key, _, idx = n.partition("[")
        vals = list(rel[key])
        vals[int(idx.rstrip("]")) if idx else 0] = math.nan
        rel[key] = tuple(vals)
    order_idx = np.argsort(np.asarray(fitted.c_h_ns_per_m) / np.asarray(fitted.k_h_n_per_m), kind="stable")
    fitted = _sorted_modules(fitted)
    base = tpl.name.removesuffix("-identified")
    fitted = replace(
        fitted,
        name=f"{base}-identified",
        description=(
            f"Identified (N = {order}) by control_core.identify from {[d.name for d in datasets]}; "
            f"force map, pressure limits and end stops from {tpl.name}."
        ),
    )
    rel["k_h_n_per_m"] = tuple(rel["k_h_n_per_m"][i] for i in order_idx)
    rel["c_h_ns_per_m"] = tuple(rel["c_h_ns_per_m"][i] for i in order_idx)
    rank = {int(old): new for new, old in enumerate(order_idx)}

    def renamed(n: str) -> str:
        key, _, idx = n.partition("[")
        return f"{key}[{rank[int(idx.rstrip(']'))]}]" if idx else n

    at_bound = tuple(renamed(n) for n in at_bound)
    fits = tuple(
        evaluate(fitted, d, "identification", dt_max_s=dt_max_s, pressure_in_loop=pressure_in_loop)
        for d in datasets
    )
    return IdentResult(
        params=fitted,
        start=start,
        fits=fits,
        bounds=clean_bounds,
        rel_std_error=rel,
        cost=float(sol.cost),
        nfev=int(sol.nfev),
        njev=int(sol.njev or 0),
        success=bool(sol.success),
        message=str(sol.message),
        runtime_s=time.perf_counter() - t0,
        pressure_in_loop=pressure_in_loop,
        at_bound=at_bound,
    )


def _flat_names(order: int) -> list[str]:
    return [
        "m_eq_kg",
        "zeta_n",
        "k_n_per_m",
        *(f"k_h_n_per_m[{h}]" for h in range(order)),
        *(f"c_h_ns_per_m[{h}]" for h in range(order)),
    ]


def _relative_std_errors(j: np.ndarray, r: np.ndarray, order: int) -> dict[str, tuple[float, ...]]:
    """sqrt(diag(s²(JᵀJ)⁻¹)) in log space ≈ the relative standard error of each parameter."""
    n = j.shape[1]
    dof = max(r.size - n, 1)
    s2 = float(np.sum(r**2)) / dof
    try:
        cov = np.linalg.pinv(j.T @ j) * s2
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        norms = np.linalg.norm(j, axis=0)
        se[norms <= 1e-12 * max(float(norms.max()), 1e-300)] = math.inf  # the data do not see it at all
    except np.linalg.LinAlgError:
        se = np.full(n, math.inf)
    se_list = [float(v) for v in se]
    return {
        "m_eq_kg": (se_list[0],),
        "zeta_n": (se_list[1],),
        "k_n_per_m": (se_list[2],),
        "k_h_n_per_m": tuple(se_list[3 : 3 + order]),
        "c_h_ns_per_m": tuple(se_list[3 + order : 3 + 2 * order]),
    }


# ------------------------------------------------------------------------------------------ parameter file


def write_identified_params(
    path: str | Path,
    result: IdentResult,
    validation: Sequence[DatasetFit] = (),
    extra: Mapping[str, Any] | None = None,
) -> None:
    """Write ``{"pam": {...PamParams...}, "identification": {...}}`` as JSON; ``load_pam`` reads it."""
    ident = result.to_dict()
    ident["validation"] = [f.to_dict() for f in validation]
    if extra:
        ident.update(extra)
    doc = {"pam": result.params.to_dict(), "identification": _finite_or_null(ident)}
    Path(path).write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")


def _finite_or_null(v: Any) -> Any:
    """Strict JSON: NaN/inf (an undefined MAPE, the error of a parameter on a bound) become null."""
    if isinstance(v, dict):
        return {k: _finite_or_null(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite_or_null(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
