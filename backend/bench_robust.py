"""``rehab bench robust``: the controller over a population of plants, each after its own calibration,
on a distributed engine (dask.distributed: a local cluster of processes by default, an existing
cluster with ``--scheduler tcp://HOST:8786``).

Every plant is one task (:func:`control_core.robustness.evaluate_plant`: calibration, the convex plans,
three sinusoids, 1,000 cycles at 1 Hz, a 1 N·m step), so the run scales with the cluster's workers. It
prints the table of docs/results.md ("Robustness") and writes the figures as JSON.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

ROWS = (
    ("steady-state error, convex plans (17c/17d) [deg]", "sse_deg", "p95 <= 0.1, worst <= 0.2"),
    ("20 deg sinusoid 0.5 Hz, RMSE [deg]", "rmse_0.5hz_deg", "p95 <= 0.3, worst <= 0.6"),
    ("20 deg sinusoid 1 Hz, RMSE [deg]", "rmse_1hz_deg", "p95 <= 0.5, worst <= 1.0"),
    ("20 deg sinusoid 2 Hz, RMSE [deg]", "rmse_2hz_deg", "p95 <= 1.0, worst <= 2.0"),
    ("1 N·m step: peak deviation [deg]", "disturbance_peak_deg", "<= 1"),
    ("1 N·m step: back within 0.2 deg [s]", "disturbance_recovery_s", "<= 1"),
)


def _client(scheduler: str | None, workers: int) -> tuple[Any, Any]:
    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except OSError as exc:
            raise ValueError(f"cannot reach the dask scheduler at {scheduler}: {exc}") from None
    cluster = LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
    )
    return Client(cluster), cluster


def _evaluate(plant_dict: dict[str, Any], long_run: bool) -> dict[str, Any]:
    from control_core.plant import PlantParams
    from control_core.robustness import evaluate_plant

    return evaluate_plant(PlantParams.from_dict(plant_dict), long_run=long_run)


def run(
    plants: int,
    seed: int,
    json_path: str | None,
    scheduler: str | None = None,
    workers: int = 2,
    long_run: bool = True,
) -> dict[str, Any]:
    from dask.distributed import as_completed
    from tqdm import tqdm

    from control_core.errors import check_int
    from control_core.population import sample_plants
    from control_core.robustness import CALIBRATION_WITHIN_PCT, summarise

    check_int("--plants", plants, 1, 100_000)
    check_int("--workers", workers, 1, 256)
    t0 = time.perf_counter()
    population = [p.to_dict() for p in sample_plants(plants, seed)]
    client, cluster = _client(scheduler, workers)
    try:
        futures = [client.submit(_evaluate, p, long_run, pure=False) for p in population]
        rows: list[dict[str, Any]] = []
        bar = tqdm(total=len(futures), desc="plants", unit="plant", file=sys.stderr, mininterval=1.0)
        for fut in as_completed(futures):
            rows.append(fut.result())
            bar.update(1)
        bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    rows.sort(key=lambda r: r["seed"])
    s = summarise(rows)
    s["seed"] = seed
    s["wall_s"] = time.perf_counter() - t0
    s["engine"] = scheduler or f"dask LocalCluster, {workers} processes"
    print(f"{plants} plants (population seed {seed}), each after its own calibration; {s['wall_s']:.0f} s")
    print(f"{'figure':52s} {'p50':>8s} {'p95':>8s} {'worst':>8s}  target")
    for label, key, target in ROWS:
        print(f"{label:52s} {s[key + '_p50']:8.3f} {s[key + '_p95']:8.3f} {s[key + '_worst']:8.3f}  {target}")
    print(f"{'plants with a sustained oscillation':52s} {s['oscillating_plants']:>26d}  0")
    if long_run:
        print(f"{'plants diverging over 1,000 cycles at 1 Hz':52s} {s['diverging_plants']:>26d}  0")
    print(
        f"{'instability guard: trips / softened':52s} {s['guard_trips']:>20d} / {s['guard_softened']:<3d}  0"
    )
    for label, key in (
        ("calibration: inertia error |%|", "calib_inertia_err_pct"),
        ("calibration: valve time constant error |%|", "calib_valve_err_pct"),
        ("calibration: gravity torque error, % of the arm's", "calib_gravity_err_pct"),
        ("calibration: mid-range holding torque error |%|", "calib_holding_err_pct"),
    ):
        lim = CALIBRATION_WITHIN_PCT[key]
        n = s[key + "_n"]
        within = f"{s[key + '_within_n']} of {n} within {lim:g} %" if n else "–"
        print(f"{label:52s} {s[key + '_p95']:>17.1f} {s[key + '_worst']:8.1f}  {within}")
    s["per_plant"] = rows
    if json_path:
        try:
            Path(json_path).write_text(json.dumps(s, indent=1, default=str) + "\n")
        except OSError as exc:
            raise ValueError(f"cannot write {json_path}: {exc.strerror}") from None
    return s


def run_named(json_path: str | None, scheduler: str | None = None, workers: int = 2) -> list[dict[str, Any]]:
    """The named plants (``control_core.robustness.named_plants``), shipped controller against calibrated."""
    from control_core.robustness import compare_named, named_plants

    client, cluster = _client(scheduler, workers)
    try:
        rows = client.gather(client.map(compare_named, list(named_plants()), pure=False))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    keys = ("sse_deg", "rmse_1hz_deg", "rmse_2hz_deg", "disturbance_peak_deg", "oscillation_s")
    print(f"{'plant':32s} {'controller':11s} " + " ".join(f"{k:>20s}" for k in keys) + "  guard")
    for r in rows:
        for which in ("shipped", "calibrated"):
            f = r[which]
            guard = "trip" if f["guard_tripped"] else ("softened" if f["guard_softened"] else "-")
            print(f"{r['plant']:32s} {which:11s} " + " ".join(f"{f[k]:20.3f}" for k in keys) + f"  {guard}")
    if json_path:
        try:
            Path(json_path).write_text(json.dumps(rows, indent=1, default=str) + "\n")
        except OSError as exc:
            raise ValueError(f"cannot write {json_path}: {exc.strerror}") from None
    return rows
