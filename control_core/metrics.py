"""Tracking and identification metrics (Chi et al. 2021 Table 2 and §5.2's rise time, overshoot, steady state).

Inputs     1-D arrays of equal length (time `t` in s, strictly increasing); any consistent unit for the
           signals (deg for joint angles, m for muscle displacement). Errors are measured - reference.
Outputs    floats, numpy arrays, or dicts whose keys carry the unit (`rmse_deg`, `lag_ms`, ...).
Errors     ValueError naming the argument for empty input, mismatched lengths, non-finite values or a
           time axis that is not strictly increasing.
Pure numpy/scipy; no state.
"""

from __future__ import annotations

import math
import re
from collections.abc import Hashable
from typing import Any

import numpy as np
from scipy import signal

from control_core.errors import check_range

__all__ = [
    "assistance_split",
    "identification_metrics",
    "lag_s",
    "max_abs_error",
    "overshoot",
    "plateaus",
    "rise_time_s",
    "rmse",
    "segment_metrics",
    "steady_state_errors",
    "step_metrics",
    "tracking_metrics",
]

MAPE_FLOOR_FRACTION = 0.01  # MAPE skips samples with |measured| <= 1 % of max |measured| (near-zero blow-up)


# ---------------------------------------------------------------------------------------------- validation


def _arr(name: str, x: Any) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(a)):
        raise ValueError(
            f"{name} contains non-finite values (first at index {int(np.argmin(np.isfinite(a)))})"
        )
    return a


def _arrays(**named: Any) -> list[np.ndarray]:
    arrays = [_arr(k, v) for k, v in named.items()]
    names = list(named)
    for k, a in zip(names[1:], arrays[1:], strict=True):
        if a.size != arrays[0].size:
            raise ValueError(f"{k} has {a.size} samples but {names[0]} has {arrays[0].size}")
    if "t" in named:
        t = arrays[names.index("t")]
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            raise ValueError(
                f"t must be strictly increasing (t[{bad[0] + 1}]={t[bad[0] + 1]:g} <= t[{bad[0]}]={t[bad[0]]:g})"
            )
    return arrays


# ------------------------------------------------------------------------------------------ error metrics


def rmse(reference: Any, measured: Any) -> float:
    """Root-mean-square of (measured - reference), in the signals' unit."""
    r, m = _arrays(reference=reference, measured=measured)
    return float(np.sqrt(np.mean((m - r) ** 2)))


def max_abs_error(reference: Any, measured: Any) -> float:
    """max |measured - reference|, in the signals' unit."""
    r, m = _arrays(reference=reference, measured=measured)
    return float(np.max(np.abs(m - r)))


def identification_metrics(measured: Any, model: Any, mape_floor: float | None = None) -> dict[str, float]:
    """Table 2's model-accuracy metrics of a model output against the measurement.

    mse    mean (model - measured)^2                    [unit^2]
    rmse   sqrt(mse)                                    [unit]
    mape   mean |model - measured| / |measured|, as a fraction (0.11 = 11 %), over the samples with
           |measured| > mape_floor (default: 1 % of max |measured|, so near-zero samples do not dominate);
           NaN if no sample qualifies
    r2     1 - SS_res / SS_tot with SS_tot about the mean of measured; NaN if measured is constant
    """
    y, f = _arrays(measured=measured, model=model)
    e = f - y
    mse = float(np.mean(e**2))
    floor = (
        MAPE_FLOOR_FRACTION * float(np.max(np.abs(y)))
        if mape_floor is None
        else check_range("mape_floor", mape_floor, 0.0, math.inf)
    )
    keep = np.abs(y) > floor
    mape = float(np.mean(np.abs(e[keep]) / np.abs(y[keep]))) if keep.any() else math.nan
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(e**2)) / ss_tot if ss_tot > 0.0 else math.nan
    return {"mse": mse, "mape": mape, "rmse": math.sqrt(mse), "r2": r2}


# ------------------------------------------------------------------------------------ plateaus and steps


def plateaus(t: Any, reference: Any, min_duration_s: float = 0.2, tol: float = 1e-6) -> list[tuple[int, int]]:
    """Half-open index ranges [i0, i1) where the reference is constant.

    A plateau is a run of samples whose consecutive reference differences are all <= tol (signal unit)
    lasting t[i1 - 1] - t[i0] >= min_duration_s [s]. Ordered in time, non-overlapping.
    """
    t, r = _arrays(t=t, reference=reference)
    check_range("min_duration_s", min_duration_s, 0.0, math.inf, "s")
    check_range("tol", tol, 0.0, math.inf)
    flat = np.abs(np.diff(r)) <= tol
    # run boundaries of "flat" links; a run of k flat links spans k + 1 samples
    edges = np.diff(np.concatenate(([0], flat.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # links [s, e) -> samples [s, e]
    keep = t[ends] - t[starts] >= min_duration_s
    return [(int(s), int(e) + 1) for s, e in zip(starts[keep], ends[keep], strict=True)]


def steady_state_errors(
    t: Any, reference: Any, measured: Any, settle_fraction: float = 0.5, min_duration_s: float = 0.2
) -> np.ndarray:
    """Mean |measured - reference| over the last (1 - settle_fraction) of each plateau (signal unit).

    settle_fraction  [0, 1): share of each plateau's duration skipped as settling time
    Returns one value per plateau (see `plateaus`), empty if there are none.
    """
    t, r, m = _arrays(t=t, reference=reference, measured=measured)
    sf = check_range("settle_fraction", settle_fraction, 0.0, 0.999)
    out = []
    for i0, i1 in plateaus(t, r, min_duration_s):
        tt = t[i0:i1]
        tail = tt >= tt[0] + sf * (tt[-1] - tt[0])
        out.append(float(np.mean(np.abs(m[i0:i1][tail] - r[i0:i1][tail]))))
    return np.array(out)


def _crossing_time(t: np.ndarray, progress: np.ndarray, level: float) -> float:
    """First time `progress` reaches `level`, linearly interpolated; NaN if never."""
    hit = np.flatnonzero(progress >= level)
    if hit.size == 0:
        return math.nan
    j = int(hit[0])
    if j == 0:
        return float(t[0])
    p0, p1 = progress[j - 1], progress[j]
    return float(t[j - 1] + (level - p0) / (p1 - p0) * (t[j] - t[j - 1]))


def step_metrics(t: Any, reference: Any, measured: Any, min_duration_s: float = 0.2) -> dict[str, np.ndarray]:
    """Response to each transition between consecutive plateaus of the reference.

    For plateau k (level a) followed by plateau k+1 (level b != a), the window runs from the last sample of
    plateau k to the end of plateau k+1.
    t_step_s     s, time the reference leaves level a
    step         b - a (signal unit)
    rise_time_s  s, measured going from 10 % to 90 % of the step (linear interpolation); NaN if it never
                 reaches 90 % within the window
    overshoot    signal unit, >= 0: largest excursion of measured beyond b in the step's direction
    """
    t, r, m = _arrays(t=t, reference=reference, measured=measured)
    ps = plateaus(t, r, min_duration_s)
    t_step, step, rise, over = [], [], [], []
    for (a0, a1), (b0, b1) in zip(ps[:-1], ps[1:], strict=True):
        a, b = float(np.mean(r[a0:a1])), float(np.mean(r[b0:b1]))
        if abs(b - a) <= 1e-12:
            continue
        j0 = a1 - 1
        sgn = math.copysign(1.0, b - a)
        progress = sgn * (m[j0:b1] - a) / abs(b - a)
        tw = t[j0:b1]
        t10, t90 = _crossing_time(tw, progress, 0.1), _crossing_time(tw, progress, 0.9)
        t_step.append(float(t[j0]))
        step.append(b - a)
        rise.append(t90 - t10)
        over.append(max(0.0, float(np.max(sgn * (m[j0:b1] - b)))))
    return {
        "t_step_s": np.array(t_step),
        "step": np.array(step),
        "rise_time_s": np.array(rise),
        "overshoot": np.array(over),
    }


def rise_time_s(t: Any, reference: Any, measured: Any, min_duration_s: float = 0.2) -> np.ndarray:
    """10 % -> 90 % rise time [s] of each step between plateaus (see `step_metrics`)."""
    return step_metrics(t, reference, measured, min_duration_s)["rise_time_s"]


def overshoot(t: Any, reference: Any, measured: Any, min_duration_s: float = 0.2) -> np.ndarray:
    """Overshoot (signal unit, >= 0) of each step between plateaus (see `step_metrics`)."""
    return step_metrics(t, reference, measured, min_duration_s)["overshoot"]


# ------------------------------------------------------------------------------------------------------- lag


def _uniform_dt(t: np.ndarray) -> float | None:
    if t.size < 2:
        return None
    d = np.diff(t)
    dt = float(np.median(d))
    return dt if np.max(np.abs(d - dt)) <= 1e-6 * dt + 1e-12 else None


def lag_s(t: Any, reference: Any, measured: Any, max_lag_s: float = 0.2) -> float:
    """Delay [s] of measured behind reference: the lag in [0, max_lag_s] maximising their cross-correlation.

    At each lag k the correlation is the Pearson coefficient of measured[k:] against reference[:N - k],
    i.e. the cross-correlation of the mean-removed, normalised overlapping parts (so edge effects of the
    shrinking overlap do not bias slow signals); the peak is refined by a parabola through its neighbours.
    Needs uniform sampling (ValueError naming t otherwise). NaN if a signal is constant.
    """
    t, r, m = _arrays(t=t, reference=reference, measured=measured)
    check_range("max_lag_s", max_lag_s, 0.0, math.inf, "s")
    if t.size < 3:
        return math.nan
    dt = _uniform_dt(t)
    if dt is None:
        raise ValueError("t must be uniformly sampled for lag_s")
    # centre and scale first: keeps the running sums below well conditioned
    r = r - r.mean()
    m = m - m.mean()
    sr, sm = float(np.std(r)), float(np.std(m))
    if sr == 0.0 or sm == 0.0:
        return math.nan
    r, m = r / sr, m / sm
    n = t.size
    k_max = min(int(math.floor(max_lag_s / dt + 1e-9)), n - 3)
    k = np.arange(k_max + 1)
    cnt = n - k
    # full[n - 1 + k] = sum_i m[i + k] r[i]: measured shifted back by k samples
    sxy = signal.correlate(m, r, mode="full", method="auto")[n - 1 : n + k_max]
    cm, cm2 = np.concatenate(([0.0], np.cumsum(m))), np.concatenate(([0.0], np.cumsum(m * m)))
    cr, cr2 = np.concatenate(([0.0], np.cumsum(r))), np.concatenate(([0.0], np.cumsum(r * r)))
    sx, sxx = cm[n] - cm[k], cm2[n] - cm2[k]  # measured[k:]
    sy, syy = cr[n - k], cr2[n - k]  # reference[:n - k]
    var = (sxx - sx * sx / cnt) * (syy - sy * sy / cnt)
    c = np.where(var > 0.0, (sxy - sx * sy / cnt) / np.sqrt(np.where(var > 0.0, var, 1.0)), -np.inf)
    i = int(np.argmax(c))
    frac = 0.0
    if 0 < i < k_max and np.isfinite(c[i - 1]) and np.isfinite(c[i + 1]):
        den = c[i - 1] - 2.0 * c[i] + c[i + 1]
        if den < 0.0:
            frac = 0.5 * (c[i - 1] - c[i + 1]) / den
    return (i + frac) * dt


# ------------------------------------------------------------------------------------------------ assistance


def assistance_split(u_cmac: Any, u_pid: Any) -> dict[str, float]:
    """Shares of the control effort from the CMAC feedforward and the PID feedback (sum to 1).

    share = sum |u_x| / (sum |u_cmac| + sum |u_pid|), over arrays of any (equal) shape, e.g. both muscles.
    When both efforts are zero the split is undefined and reported as 0.5 / 0.5.
    """
    c = np.asarray(u_cmac, dtype=float)
    p = np.asarray(u_pid, dtype=float)
    if c.size == 0:
        raise ValueError("u_cmac is empty")
    if c.shape != p.shape:
        raise ValueError(f"u_pid has shape {p.shape} but u_cmac has shape {c.shape}")
    for name, a in (("u_cmac", c), ("u_pid", p)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains non-finite values")
    sc, sp = float(np.sum(np.abs(c))), float(np.sum(np.abs(p)))
    if sc + sp == 0.0:
        return {"cmac_share": 0.5, "pid_share": 0.5}
    return {"cmac_share": sc / (sc + sp), "pid_share": sp / (sc + sp)}


# ------------------------------------------------------------------------------------------------- summaries


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def tracking_metrics(
    t: Any,
    reference: Any,
    measured: Any,
    unit: str = "deg",
    min_plateau_s: float = 0.2,
    max_lag_s: float = 0.2,
) -> dict[str, float | None]:
    """Summary of a tracking run; keys carry the signal unit (`unit`, e.g. "deg" or "m").

    rmse_<u>                 RMS error
    max_error_<u>            max |error|
    steady_state_error_<u>   max over plateaus of the settled mean |error| (`steady_state_errors`); None if
                             the reference has no plateau of at least min_plateau_s
    lag_ms                   `lag_s` x 1000; None if t is not uniform or a signal is constant
    overshoot_<u>            max overshoot over the steps (`step_metrics`); None if there are no steps
    rise_time_s              median 10-90 % rise time over the steps that reach 90 %; None if none do
    Values are plain floats (or None) so the dict serialises to JSON as is.
    """
    if not isinstance(unit, str) or not re.fullmatch(r"[a-z][a-z0-9_]{0,15}", unit):
        raise ValueError(f"unit={unit!r} must be a short lower-case identifier such as 'deg' or 'm'")
    t, r, m = _arrays(t=t, reference=reference, measured=measured)
    e = m - r
    sse = steady_state_errors(t, r, m, min_duration_s=min_plateau_s)
    steps = step_metrics(t, r, m, min_duration_s=min_plateau_s)
    rises = steps["rise_time_s"][np.isfinite(steps["rise_time_s"])]
    lag = lag_s(t, r, m, max_lag_s) if _uniform_dt(t) is not None else math.nan
    return {
        f"rmse_{unit}": float(np.sqrt(np.mean(e**2))),
        f"max_error_{unit}": float(np.max(np.abs(e))),
        f"steady_state_error_{unit}": float(sse.max()) if sse.size else None,
        "lag_ms": _finite_or_none(lag * 1e3),
        f"overshoot_{unit}": float(steps["overshoot"].max()) if steps["overshoot"].size else None,
        "rise_time_s": float(np.median(rises)) if rises.size else None,
    }


def segment_metrics(
    t: Any, reference: Any, measured: Any, segment_ids: Any, unit: str = "deg", **kwargs: Any
) -> dict[Hashable, dict[str, float | None]]:
    """`tracking_metrics` per segment, keyed by segment id in order of first appearance.

    segment_ids  shape (N,) (e.g. SampledTrajectory.block_index) or (N, k) (e.g. block_index and
                 repetition stacked as columns: keys are then tuples). Samples of one id need not be
                 contiguous, but lag_ms is None for an id whose samples have gaps (non-uniform time).
    kwargs       passed to tracking_metrics (min_plateau_s, max_lag_s)
    """
    t, r, m = _arrays(t=t, reference=reference, measured=measured)
    ids = np.asarray(segment_ids)
    if ids.ndim not in (1, 2) or ids.shape[0] != t.size:
        raise ValueError(f"segment_ids has shape {ids.shape}; expected ({t.size},) or ({t.size}, k)")
    rows = ids if ids.ndim == 2 else ids[:, None]
    uniq, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    out: dict[Hashable, dict[str, float | None]] = {}
    for g in np.argsort(first, kind="stable"):
        key_row = uniq[g].tolist()
        key = key_row[0] if ids.ndim == 1 else tuple(key_row)
        sel = inverse == g
        out[key] = tracking_metrics(t[sel], r[sel], m[sel], unit=unit, **kwargs)
    return out
