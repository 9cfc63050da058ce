"""Arms: the ``Arm`` protocol and its implementations (simulated, networked device, scripted)."""

from backend.arms.base import FLAG_DEVICE_VENTED, FLAG_LINK_ERROR, Arm, ArmBase, ArmReading
from backend.arms.scripted import ScriptedArm

__all__ = ["FLAG_DEVICE_VENTED", "FLAG_LINK_ERROR", "Arm", "ArmBase", "ArmReading", "ScriptedArm"]
