"""Compile (and cache on disk) every numba kernel once, before anything times itself.

``python -m backend.warmup`` runs a tiny offline session through the engine's loop and a short
closed-loop simulation. numba's ``cache=True`` then serves every later process (the test suite's
server subprocesses, ``rehab serve``) from the cache instead of compiling for tens of seconds at start-up.
"""

from __future__ import annotations

import time


def compile_kernels() -> float:
    """Compile (or load from the cache) every kernel; returns the seconds it took."""
    t0 = time.perf_counter()
    import numpy as np

    from backend.engine import run_plan_offline
    from backend.engine.types import PatientLimits
    from control_core import trajectories as T
    from control_core.simulate import simulate_session

    simulate_session(np.zeros((10, 3)) + [10.0, 0.0, 0.0])
    seq = T.Sequence((T.Hold(5.0, 0.2),), start_deg=2.5)
    run_plan_offline("warmup", seq, PatientLimits(-10.0, 60.0, 60.0, 6.0))
    from backend.engine.keep_awake import spin_until_set

    spin_until_set(np.ones(1, dtype=np.int64))
    from backend.arms.udp_link import compile_link

    compile_link()
    return time.perf_counter() - t0


def main() -> None:
    print(f"numba kernels compiled and cached in {compile_kernels():.1f} s")


if __name__ == "__main__":
    main()
