"""Per-block and per-repetition metrics of a run, computed from its stored telemetry.

Samples are those of the plan itself (``state`` = running and not the approach phase, when those channels
are present). The block and repetition of each sample come from the plan's ``Sequence`` sampled at 10 ms
(``plan_t_s`` channel, else ``t_s``). Per group of samples:

range_min_deg / range_max_deg   measured angle extremes [deg]
rmse_deg                        sqrt(mean((theta - theta_d)^2)) [deg]
steady_state_error_deg          mean |theta - theta_d| where the reference rests (|dtheta_d| < 1 deg/s)
                                and has rested for 0.5 s (settled plateaus) [deg]; None without plateaus
rise_time_s                     10 % -> 90 % of the reference's excursion in the first rise of the group [s]
overshoot_pct                   (max theta - max theta_d) / excursion * 100, at least 0 [%]
peak_pressure_bar               max measured muscle pressure [bar]
assistance_share                mean commanded pressure of both muscles / (2 p_max): the share of the
                                assistance available under the patient's cap that the device used [0..1]
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

RUNNING_STATE = 2.0
F_APPROACH = 8
PLATEAU_SPEED_DEG_S = 1.0
SETTLE_S = 0.5
LOCATE_DT_S = 0.01


def _f(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _plan_mask(tel: dict[str, np.ndarray]) -> np.ndarray:
    n = len(tel.get("t_s", ()))
    mask = np.ones(n, dtype=bool)
    if "state" in tel:
        mask &= tel["state"] == RUNNING_STATE
    if "flags" in tel:
        mask &= (tel["flags"].astype(np.int64) & F_APPROACH) == 0
    return mask


def _group_metrics(tel: dict[str, np.ndarray], idx: np.ndarray, p_max_bar: float) -> dict[str, Any]:
    th = tel["theta_deg"][idx]
    out: dict[str, Any] = {"samples": int(idx.size)}
    if idx.size == 0:
        return out
    out["range_min_deg"] = _f(th.min())
    out["range_max_deg"] = _f(th.max())
    if "theta_d_deg" in tel:
        thd = tel["theta_d_deg"][idx]
        e = th - thd
        out["rmse_deg"] = _f(np.sqrt(np.mean(e**2)))
        t = tel["t_s"][idx]
        if "dtheta_d_deg_s" in tel:
            resting = np.abs(tel["dtheta_d_deg_s"][idx]) < PLATEAU_SPEED_DEG_S
        else:
            resting = np.abs(np.gradient(thd, t)) < PLATEAU_SPEED_DEG_S if idx.size > 1 else np.ones(1, bool)
        # settled: resting for at least SETTLE_S since the plateau began (vectorised run lengths)
        begins = resting & ~np.concatenate(([False], resting[:-1]))
        seg = np.cumsum(begins)
        t_begin = t[np.flatnonzero(begins)]
        settled = (
            resting & (t - t_begin[np.maximum(seg - 1, 0)] >= SETTLE_S) if t_begin.size else resting & False
        )
        out["steady_state_error_deg"] = _f(np.mean(np.abs(e[settled]))) if settled.any() else None
        lo, hi = float(thd[0]), float(thd.max())
        span = hi - lo
        if span >= 0.5:
            a = np.flatnonzero(th >= lo + 0.1 * span)
            b = np.flatnonzero(th >= lo + 0.9 * span)
            out["rise_time_s"] = _f(t[b[0]] - t[a[0]]) if a.size and b.size and b[0] >= a[0] else None
            out["overshoot_pct"] = _f(max(0.0, (float(th.max()) - hi) / span * 100.0))
    pressures = [tel[k][idx] for k in ("p1_bar", "p2_bar") if k in tel]
    if pressures:
        out["peak_pressure_bar"] = _f(max(float(p.max()) for p in pressures))
    cmds = [tel[k][idx] for k in ("p1_cmd_bar", "p2_cmd_bar") if k in tel]
    if len(cmds) == 2 and p_max_bar > 0:
        out["assistance_share"] = _f(np.clip(np.mean(cmds[0] + cmds[1]) / (2 * p_max_bar), 0.0, 1.0))
    return out


def compute(
    tel: dict[str, np.ndarray], sequence: Any, p_max_bar: float
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(rows for BlockMetric, run summary) from decoded telemetry and the plan's ``Sequence``."""
    if not tel or "theta_deg" not in tel or len(tel["theta_deg"]) == 0:
        return [], {}
    mask = _plan_mask(tel)
    plan_idx = np.flatnonzero(mask)
    summary = _group_metrics(tel, plan_idx, p_max_bar) if plan_idx.size else {}
    rows: list[dict[str, Any]] = []
    if plan_idx.size == 0 or sequence is None:
        return rows, summary
    s = sequence.sample(max(LOCATE_DT_S, sequence.duration_s / 5_000_000))
    t_plan = (
        tel["plan_t_s"][plan_idx] if "plan_t_s" in tel else tel["t_s"][plan_idx] - tel["t_s"][plan_idx[0]]
    )
    k = np.clip(
        np.floor(t_plan / (s.t_s[1] - s.t_s[0]) if len(s.t_s) > 1 else 0).astype(np.int64), 0, len(s.t_s) - 1
    )
    blk, rep = s.block_index[k], s.repetition[k]
    for bi in np.unique(blk):
        in_block = plan_idx[blk == bi]
        kind = sequence.blocks[int(bi)].kind
        rows.append(
            {
                "block_index": int(bi),
                "repetition": None,
                "kind": kind,
                **_group_metrics(tel, in_block, p_max_bar),
            }
        )
        reps = rep[blk == bi]
        for r in np.unique(reps):
            rows.append(
                {
                    "block_index": int(bi),
                    "repetition": int(r),
                    "kind": kind,
                    **_group_metrics(tel, in_block[reps == r], p_max_bar),
                }
            )
    return rows, summary
