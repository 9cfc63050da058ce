"""Controllers as the Python loop driver sees them, and small test doubles."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from backend.engine.layout import U_CMAC1, U_CMAC2, U_GUARD, U_P1, U_P2, U_PID1, U_PID2


class LoopController(Protocol):
    def reset(self, weights: np.ndarray | None) -> None: ...

    def step(self, M: np.ndarray, thd: float, dthd: float, ddthd: float, dt_s: float, U: np.ndarray) -> None:
        """Fill ``U`` (``U_*`` layout, bar) from the measurement ``M`` and the reference (deg, deg/s, deg/s^2)."""

    def get_weights(self) -> np.ndarray | None: ...

    def set_gains(self, kp: float, ki: float, kd: float) -> None: ...


class HoldController:
    """Test double: constant pressures, or a simple PD on the angle error around a bias [bar]."""

    def __init__(self, p1_bar: float = 1.0, p2_bar: float = 1.0, kp: float = 0.0, kd: float = 0.0):
        self.p1, self.p2, self.kp, self.kd = p1_bar, p2_bar, kp, kd
        self.weights = np.zeros(4)
        self.steps = 0

    def reset(self, weights: np.ndarray | None) -> None:
        self.steps = 0
        if weights is not None:
            self.weights = np.array(weights, dtype=float)

    def step(self, M: np.ndarray, thd: float, dthd: float, ddthd: float, dt_s: float, U: np.ndarray) -> None:
        e = thd - M[1]
        u = self.kp * e
        U[U_P1] = self.p1 + u
        U[U_P2] = self.p2 - u
        U[U_PID1] = u
        U[U_PID2] = -u
        U[U_CMAC1] = 0.0
        U[U_CMAC2] = 0.0
        U[U_GUARD] = 0.0
        self.steps += 1
        self.weights[0] += 1.0

    def get_weights(self) -> np.ndarray | None:
        return self.weights.copy()

    def set_gains(self, kp: float, ki: float, kd: float) -> None:
        self.kp, self.kd = kp, kd


class JointLoopController:
    """``control_core``'s CMAC + PID joint controller for the loop (both drivers use its arrays)."""

    def __init__(self, params: object = None):
        from control_core.controllers import ControllerParams, JointController

        self.jc = JointController(params if params is not None else ControllerParams())  # type: ignore[arg-type]
        self.state, self.w1, self.w2, self.packed = self.jc.state, self.jc.w1, self.jc.w2, self.jc.packed
        self._meas = np.zeros(3)
        self._ref = np.zeros(3)

    def reset(self, weights: np.ndarray | None) -> None:
        self.jc.reset(keep_weights=False)
        if weights is not None:
            self.jc.set_weights(weights)

    def step(self, M: np.ndarray, thd: float, dthd: float, ddthd: float, dt_s: float, U: np.ndarray) -> None:
        from control_core.controllers.joint import (
            O_GUARD,
            O_P1,
            O_P2,
            O_UC1,
            O_UC2,
            O_UP1,
            O_UP2,
            controller_step_kernel,
        )

        jc = self.jc
        self._meas[0] = np.radians(M[1])
        self._meas[1] = M[2]
        self._meas[2] = M[3]
        self._ref[0] = np.radians(thd)
        self._ref[1] = np.radians(dthd)
        self._ref[2] = np.radians(ddthd)
        controller_step_kernel(
            jc.state, jc.w1, jc.w2, jc.packed, self._meas, self._ref, dt_s, jc._cols, jc.out
        )
        o = jc.out
        U[U_P1], U[U_P2], U[U_CMAC1], U[U_CMAC2], U[U_PID1], U[U_PID2] = (
            o[O_P1],
            o[O_P2],
            o[O_UC1],
            o[O_UC2],
            o[O_UP1],
            o[O_UP2],
        )
        U[U_GUARD] = o[O_GUARD]

    def get_weights(self) -> np.ndarray | None:
        return self.jc.get_weights()

    def set_gains(self, kp: float, ki: float, kd: float) -> None:
        from control_core.controllers.joint import CP_PID1, CP_PID2
        from control_core.controllers.pid import G_KD, G_KI, G_KP

        for off in (CP_PID1, CP_PID2):
            self.packed[off + G_KP], self.packed[off + G_KI], self.packed[off + G_KD] = kp, ki, kd


def default_controller_factory(params: object = None) -> JointLoopController:
    return JointLoopController(params)
