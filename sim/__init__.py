"""The simulated lab: UR3 arm, F/T sensor, probe, abdominal phantom, ultrasound, RGB-D camera.

`sim` is the only package that imports pybullet. It never imports `learner` or `server`.
"""

from sim.errors import CommandError, PlacementError, SimError, UnreachableError
from sim.phantom import Phantom, Placement, parse_placement
from sim.rig import SimRig
from sim.sonographer import ScriptedDemo, scripted_demo
from sim.ultrasound import ProbeConfig, UltrasoundFrame, UltrasoundSim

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
