"""Per-block and per-repetition metrics of a run, computed from its stored telemetry.

Samples are those of the plan itself (``state`` = running and not the approach phase, when those channels
are present). The block and repetition of each sample come from the plan's ``Sequence`` sampled at 10 ms
(``plan_t_s`` channel, else ``t_s``). Per group of samples:

range_min_deg / range_max_deg   measured angle extremes [deg]
rmse_deg, steady_state_error_deg, rise_time_s   ``control_core.metrics.tracking_metrics`` (steady state:
                                the worst settled plateau of the reference lasting >= 0.2 s; rise time:
                                median 10-90 % over the steps between plateaus); None where undefined
overshoot_pct                   tracking_metrics' overshoot / the reference's excursion in the group * 100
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
MIN_PLATEAU_S = 0.2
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
    from control_core.metrics import tracking_metrics

    th = tel["theta_deg"][idx]
    out: dict[str, Any] = {"samples": int(idx.size)}
    if idx.size == 0:
        return out
    out["range_min_deg"] = _f(th.min())
    out["range_max_deg"] = _f(th.max())
    if "theta_d_deg" in tel and idx.size >= 2:
        thd = tel["theta_d_deg"][idx]
        t = tel["t_s"][idx]
        ok = np.isfinite(th) & np.isfinite(thd) & np.isfinite(t)
        if ok.sum() >= 2 and np.all(np.diff(t[ok]) > 0):
            m = tracking_metrics(
                t[ok], thd[ok], th[ok], unit="deg", min_plateau_s=MIN_PLATEAU_S, max_lag_s=0.0
            )
            span = float(thd[ok].max() - thd[ok].min())
            out["rmse_deg"] = _f(m["rmse_deg"])
            out["steady_state_error_deg"] = _f(m["steady_state_error_deg"])
            out["rise_time_s"] = _f(m["rise_time_s"])
            over = m["overshoot_deg"]
            out["overshoot_pct"] = _f(100.0 * over / span) if over is not None and span > 0.5 else None
    pressures = [tel[k][idx] for k in ("p1_bar", "p2_bar") if k in tel]
    if pressures:
        out["peak_pressure_bar"] = _f(max(float(np.nanmax(p)) for p in pressures))
    cmds = [tel[k][idx] for k in ("p1_cmd_bar", "p2_cmd_bar") if k in tel]
    if len(cmds) == 2 and p_max_bar > 0:
        out["assistance_share"] = _f(np.clip(np.nanmean(cmds[0] + cmds[1]) / (2 * p_max_bar), 0.0, 1.0))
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
