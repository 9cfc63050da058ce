"""A scripted arm for tests: readings come from a function of the period index; every output is recorded."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from backend.arms.base import ArmBase, ArmReading


@dataclass(frozen=True, slots=True)
class Output:
    k: int
    p1_bar: float
    p2_bar: float
    vented: bool


class ScriptedArm(ArmBase):
    """``script(k, last_output) -> ArmReading`` gives the reading of period ``k`` (``k`` counts reads).

    ``outputs`` records every command/vent in order, tagged with the period of the read before it, so a
    test can say "vented within 2 periods of the fault appearing in the readings".
    """

    name = "scripted"

    def __init__(
        self, script: Callable[[int, Output | None], ArmReading] | None = None, theta_deg: float = 10.0
    ):
        self.script = script or (lambda k, out: ArmReading(k * 1e-3, theta_deg, 0.01, 0.01, 0.0, 0.0))
        self.k = -1
        self.outputs: list[Output] = []
        self.opened = False
        self.closed = False

    def open(self) -> None:
        self.opened = True

    def close(self) -> None:
        self.closed = True

    def read(self) -> ArmReading:
        self.k += 1
        return self.script(self.k, self.outputs[-1] if self.outputs else None)

    def command(self, p1_bar: float, p2_bar: float) -> None:
        self.outputs.append(Output(self.k, p1_bar, p2_bar, False))

    def vent(self) -> None:
        self.outputs.append(Output(self.k, 0.0, 0.0, True))

    # -- helpers for tests --------------------------------------------------------------------
    def first_vent_after(self, k: int) -> int | None:
        """Period index of the first vented output at or after read ``k``."""
        for o in self.outputs:
            if o.k >= k and o.vented:
                return o.k
        return None
