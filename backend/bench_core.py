"""``rehab bench`` (core): speed of control_core, as ratios and rates measured in the same run."""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import Any

import numpy as np


def _sine_ref(seconds: float, f_hz: float = 0.5) -> np.ndarray:
    t = np.arange(0.0, seconds, 1e-3)
    w = 2 * math.pi * f_hz
    return np.stack([25 - 10 * np.cos(w * t), 10 * w * np.sin(w * t), 10 * w * w * np.cos(w * t)], axis=1)


def control_step_us() -> float:
    from control_core.controllers.cmac import COLS_MAX
    from control_core.controllers.joint import CS_LEN, OUT_LEN, JointController, controller_step_kernel

    jc = JointController()
    cs, out = np.zeros(CS_LEN), np.zeros(OUT_LEN)
    cols = np.zeros(COLS_MAX)
    meas, ref = np.array([0.3, 0.012, 0.02]), np.array([0.31, 0.1, 0.0])
    controller_step_kernel(cs, jc.w1, jc.w2, jc.packed, meas, ref, 1e-3, cols, out)  # compile
    samples = np.empty(20000)
    clock = time.perf_counter_ns
    for i in range(samples.size):
        meas[0] = 0.3 + 1e-4 * (i % 50)
        t0 = clock()
        controller_step_kernel(cs, jc.w1, jc.w2, jc.packed, meas, ref, 1e-3, cols, out)
        samples[i] = clock() - t0
    return float(np.median(samples) / 1e3)


# Timed repeats of each single-run figure. A simulation is deterministic, so the only noise in its time
# is other load on a shared machine, which only ever adds time: the best of the repeats is the estimate of
# the code's own cost (as ``timeit`` reports its minimum), and the median is printed beside it.
REPEATS = 3


def realtime_factor(seconds: float, repeats: int = REPEATS) -> tuple[float, float]:
    """(best, median) simulated seconds per CPU second of one closed-loop run, over ``repeats`` runs."""
    from control_core.simulate import simulate_session

    simulate_session(_sine_ref(1.0))  # compile
    ref = _sine_ref(seconds)
    times = []
    for _ in range(repeats):
        t0 = time.thread_time()  # CPU time of this thread: robust to other load on a shared machine
        simulate_session(ref)
        times.append(time.thread_time() - t0)
    return seconds / min(times), seconds / float(np.median(times))


def solve_ivp_rate(sim_seconds: float = 1.0, repeats: int = REPEATS) -> float:
    """Simulated seconds per CPU second of the same plant + controller with solve_ivp per period, the
    best of ``repeats`` runs (compared with the best of the fast path's)."""
    return max(_solve_ivp_run(sim_seconds) for _ in range(repeats))


def _solve_ivp_run(sim_seconds: float) -> float:
    from scipy.integrate import solve_ivp

    from control_core.controllers import JointController
    from control_core.plant import (
        Measurement,
        PlantParams,
        dynamics,
        kinematics_k,
        pack_elbow,
        rest_angle_deg,
    )

    p = PlantParams()
    ctrl = JointController()
    n1, n2 = p.elbow.biceps.order, p.elbow.triceps.order
    x = np.zeros(4 + n1 + n2)
    x[0] = math.radians(rest_angle_deg(p))
    ev = pack_elbow(p.elbow)
    ref = _sine_ref(sim_seconds)
    t0 = time.thread_time()
    for i in range(ref.shape[0]):
        x1, x2, _, _ = kinematics_k(x[0], ev)
        m = Measurement(i * 1e-3, math.degrees(x[0]), x1, x2, x[2], x[3], i)
        cmd = ctrl.step(m, tuple(ref[i]), 1e-3)
        u = np.array([cmd.p1_bar, cmd.p2_bar])
        sol = solve_ivp(dynamics, (0.0, 1e-3), x, args=(u, p), rtol=1e-6, atol=1e-9)
        x = sol.y[:, -1]
    return sim_seconds / (time.thread_time() - t0)


def batch_rate(n_plants: int, seconds: float, workers: int) -> float:
    """Monte-Carlo batch of perturbed plants (mass, stiffness, patient) on ``workers`` threads; the
    kernels release the GIL, so threads run truly in parallel."""
    from control_core.elbow import ElbowParams
    from control_core.patient import PATIENT_PRESETS
    from control_core.plant import PlantParams
    from control_core.simulate import simulate_session

    rng = np.random.default_rng(0)
    ref = _sine_ref(seconds)
    base = ElbowParams()
    patients = list(PATIENT_PRESETS.values())
    plants = []
    for i in range(n_plants):
        e = replace(
            base.with_mass_scale(float(rng.uniform(0.7, 1.5))),
            biceps=replace(base.biceps, k_n_per_m=base.biceps.k_n_per_m * float(rng.uniform(0.5, 2.0))),
        )
        plants.append(PlantParams(elbow=e, patient=patients[i % len(patients)], seed=i))
    simulate_session(ref[:100], plants[0])
    t0 = time.perf_counter()  # wall time: this one measures the parallel batch as a user waits for it
    with ThreadPoolExecutor(workers) as pool:
        # each run's result reduced to its summary, as a Monte-Carlo study keeps it: holding every
        # full-rate trace (8 MB a plant) made the 1,000-plant batch page through 8 GB
        rmse = list(
            pool.map(lambda pl: float(np.sqrt(np.mean(simulate_session(ref, pl).error_deg ** 2))), plants)
        )
    assert all(np.isfinite(rmse))
    return n_plants * seconds / (time.perf_counter() - t0)


def study_all_s() -> float:
    from control_core.studies import STUDIES

    t0 = time.perf_counter()
    for f in STUDIES.values():
        f()
    return time.perf_counter() - t0


def run(json_path: str | None = None, full: bool = False) -> dict[str, Any]:
    workers = os.cpu_count() or 1
    step = control_step_us()
    rt, rt_median = realtime_factor(600.0 if full else 120.0)
    ivp = solve_ivp_rate(1.0)
    n = 1000 if full else 100
    batch = batch_rate(n, 60.0, workers)
    studies = study_all_s()
    res = {
        "control_step_us_median": step,
        "realtime_factor": rt,
        "realtime_factor_median": rt_median,
        "repeats": REPEATS,
        "solve_ivp_speedup": rt / ivp,
        "batch_sim_s_per_s": batch,
        "study_all_s": studies,
        "batch_plants": n,
        "workers": workers,
    }
    load = os.getloadavg()[0]
    rows = [
        ("control step (both muscles), median", f"{step:.2f} µs", "target ≤ 10 µs"),
        (
            f"closed-loop sim, real-time factor (CPU time, best of {REPEATS})",
            f"{rt:,.0f}×",
            "target ≥ 1,000×",
        ),
        (f"  median of the {REPEATS}", f"{rt_median:,.0f}×", ""),
        ("  vs solve_ivp per period (same run)", f"{rt / ivp:,.0f}× faster", "target ≥ 20×"),
        (
            f"Monte-Carlo batch ({n} plants × 60 s, {workers} threads)",
            f"{batch:,.0f} sim-s/s",
            "target ≥ 1,000 sim-s/s",
        ),
        ("rehab study all (compute only)", f"{studies:.1f} s", "target < 60 s"),
    ]
    for name, val, target in rows:
        print(f"{name:55s} {val:>18s}   {target}")
    print(
        f"(load average at the end: {load:.1f} on {workers} cores; wall-clock figures suffer from other load)"
    )
    res["load_average"] = load
    if json_path:
        with open(json_path, "w") as f:
            json.dump(res, f, indent=2)
    return res
