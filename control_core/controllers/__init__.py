"""Controllers: PID (eq. 27), CMAC (eqs. 28-39), and the per-muscle feedforward-feedback law (eq. 41)."""

from control_core.controllers.cmac import CMAC, CMACConfig, phi_dense
from control_core.controllers.joint import Command, ControllerParams, JointController, controller_step_kernel
from control_core.controllers.pid import PID, PIDGains

__all__ = [
    "CMAC",
    "CMACConfig",
    "Command",
    "ControllerParams",
    "JointController",
    "PID",
    "PIDGains",
    "controller_step_kernel",
    "phi_dense",
]
