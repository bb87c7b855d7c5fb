"""The simulated lab: UR3 arm, F/T sensor, probe, abdominal phantom, ultrasound, RGB-D camera.

`sim` is the only package that imports pybullet. It never imports `learner` or `server`.
`SimRig` (and with it pybullet, which prints a banner when loaded) is imported on first use, so
that reading a phantom or an ultrasound frame does not start the physics engine.
"""

from typing import TYPE_CHECKING, Any

from sim.errors import CommandError, PlacementError, SimError, UnreachableError
from sim.phantom import Phantom, Placement, parse_placement
from sim.sonographer import ScriptedDemo, scripted_demo
from sim.ultrasound import ProbeConfig, UltrasoundFrame, UltrasoundSim

if TYPE_CHECKING:
    from sim.rig import SimRig

__all__ = [
    "CommandError",
    "Phantom",
    "Placement",
    "PlacementError",
    "ProbeConfig",
    "ScriptedDemo",
    "SimError",
    "SimRig",
    "UltrasoundFrame",
    "UltrasoundSim",
    "UnreachableError",
    "parse_placement",
    "scripted_demo",
]


def __getattr__(name: str) -> Any:
    if name == "SimRig":
        from sim.rig import SimRig

        return SimRig
    raise AttributeError(f"module 'sim' has no attribute {name!r}")
