"""The simulated arm: ``control_core``'s elbow with valves, sensors and a patient model, stepped by the loop.

It supports both loop drivers: the compiled one (``run_compiled``: plant and controller kernels inside the
``nogil`` loop) and the Python one (``read`` / ``command`` / ``vent``, one plant step per command).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from backend.arms.base import ArmBase, ArmReading


class SimulatedArm(ArmBase):
    name = "sim"
    supports_compiled_loop = True

    def __init__(
        self,
        params: Any = None,
        control_dt_s: float = 1e-3,
        theta0_deg: float | None = None,
        voluntary: bool = True,
        spin_us: float = 80.0,
    ):
        from control_core.plant import ArmPlant, PlantParams

        self.params = params or PlantParams()
        self.dt = control_dt_s
        self.plant = ArmPlant(self.params, control_dt_s)
        self.plant.reset(theta0_deg)
        self.voluntary = voluntary
        self.spin_ns = int(spin_us * 1000)
        e = self.params.elbow
        self.device_range_deg = (float(e.theta_min_deg), float(e.theta_max_deg))
        self.sample_rate_hz = float(self.params.sensors.mocap_rate_hz)
        self.sample_period_s = 1.0 / self.sample_rate_hz
        self._ir: np.ndarray | None = None
        self._ctl: Any = None
        self._scratch: dict[str, np.ndarray] = {}

    # -- Python driver ----------------------------------------------------------------------------
    def read(self) -> ArmReading:
        m = self.plant.measure()
        age = max(0.0, m.t_s - m.sample_index / self.sample_rate_hz)
        return ArmReading(m.t_s, m.theta_deg, m.x1_m, m.x2_m, m.p1_bar, m.p2_bar, 0, age)

    def command(self, p1_bar: float, p2_bar: float) -> None:
        self.plant.step(p1_bar, p2_bar, self.dt)

    def vent(self) -> None:
        self.plant.step(0.0, 0.0, self.dt)

    # -- compiled driver -------------------------------------------------------------------------
    def install_controller(self, host: Any, controller: Any) -> None:
        self._ctl = controller

    def run_compiled(self, host: Any, n: int) -> tuple[int, int]:
        from backend.engine.rtloop import (
            IR_COUNT,
            IR_HEAD,
            IR_NEXT,
            IR_REANCHOR,
            IR_SPIN,
            IR_VOLUNTARY,
            NIR,
            run_sim,
        )
        from control_core.controllers.cmac import COLS_MAX
        from control_core.controllers.joint import CS_LEN, OUT_LEN

        if self._ir is None:
            self._ir = np.zeros(NIR, dtype=np.int64)
            self._ir[IR_NEXT] = host.clock.now_ns()
            self._scratch = {
                "cmeas": np.zeros(3),
                "cref": np.zeros(3),
                "cols": np.zeros(COLS_MAX),
                "cout": np.zeros(OUT_LEN),
                "cs": np.zeros(CS_LEN),
                "w": np.zeros(1),
                "cp": np.zeros(1),
            }
        ir = self._ir
        ir[IR_HEAD] = self.plant.head
        ir[IR_COUNT] = self.plant.count
        ir[IR_SPIN] = self.spin_ns
        ir[IR_VOLUNTARY] = 1 if self.voluntary else 0
        if host._reanchor:
            ir[IR_REANCHOR] = 1
            host._reanchor = False
        ctl = self._ctl
        sc = self._scratch
        if ctl is None:  # nothing loaded yet: the controller arrays are never used while vented
            cs, w1, w2, cp = sc["cs"], sc["w"], sc["w"], sc["cp"]
        else:
            cs, w1, w2, cp = ctl.state, ctl.w1, ctl.w2, ctl.packed
        try:
            act, k = run_sim(
                n,
                host.clock.virtual,
                host.S,
                host.K,
                host.MB,
                host.L,
                host.plan,
                host.HS,
                host.G,
                host.GSTAGE,
                host.M,
                host.U,
                host.RING,
                host.H,
                host.ts,
                ir,
                self.plant.state,
                self.plant.hist,
                self.plant.packed,
                self.sample_rate_hz,
                cs,
                w1,
                w2,
                cp,
                sc["cmeas"],
                sc["cref"],
                sc["cols"],
                sc["cout"],
                self.plant.sensor_out,
            )
        finally:
            self.plant.head = int(ir[IR_HEAD])
            self.plant.count = int(ir[IR_COUNT])
            if host.clock.virtual:
                host.clock.t_ns = int(ir[IR_NEXT])
        return int(act), int(k)
