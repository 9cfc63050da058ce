"""The ``Arm`` interface: one narrow protocol with swappable implementations (simulated, network, scripted).

Only the engine's loop thread touches an arm. Leaving an arm's context vents both muscles.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

#: ``ArmReading.flags`` bits
FLAG_DEVICE_VENTED = 1  # the device vented by itself (its watchdog or the hardware e-stop)
FLAG_LINK_ERROR = 2  # the link is faulty (too many bad frames)


@dataclass(frozen=True, slots=True)
class ArmReading:
    """One measurement. t_s: device time [s]; theta_deg [deg]; x1_m, x2_m: contractions [m];
    p1_bar, p2_bar: measured pressures [bar]; flags: ``FLAG_*``; age_s: how old the freshest sample is [s]."""

    t_s: float
    theta_deg: float
    x1_m: float
    x2_m: float
    p1_bar: float
    p2_bar: float
    flags: int = 0
    age_s: float = 0.0


@runtime_checkable
class Arm(Protocol):
    name: str

    def open(self) -> None: ...

    def read(self) -> ArmReading: ...

    def command(self, p1_bar: float, p2_bar: float) -> None: ...

    def vent(self) -> None: ...

    def close(self) -> None: ...


class ArmBase:
    """Context management for arms: entering opens, leaving vents then closes."""

    name = "arm"

    def open(self) -> None:  # pragma: no cover - trivial
        pass

    def close(self) -> None:  # pragma: no cover - trivial
        pass

    def vent(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.vent()
        finally:
            self.close()
