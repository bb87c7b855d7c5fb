"""The rig: the only way the scan policy talks to hardware (ARCHITECTURE.md, "The parts").

`sim.rig.SimRig` satisfies these Protocols structurally; a real UR3 driver could later.
Poses are 4x4 homogeneous matrices named `T_<to>_<from>`; wrenches are
`[f_x, f_y, f_z, tau_x, tau_y, tau_z]` in the probe frame P (z into the body), in N and N·m.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


class RigObservation(Protocol):
    """What the rig reports at one 20 Hz application tick."""

    @property
    def t_s(self) -> float:
        """Rig time since start."""
        ...

    @property
    def T_base_probe(self) -> np.ndarray:
        """(4, 4) probe face centre P in the base frame."""
        ...

    @property
    def T_base_flange(self) -> np.ndarray:
        """(4, 4) flange E in the base frame."""
        ...

    @property
    def wrench_raw(self) -> np.ndarray:
        """(6,) F/T reading in P, with sensor noise."""
        ...

    @property
    def wrench_filtered(self) -> np.ndarray:
        """(6,) Kalman-filtered wrench in P."""
        ...

    @property
    def joint_positions(self) -> np.ndarray:
        """(6,) joint angles, rad."""
        ...

    @property
    def joint_velocities(self) -> np.ndarray:
        """(6,) joint speeds, rad/s."""
        ...

    @property
    def ultrasound(self) -> np.ndarray:
        """(256, 256) uint8 B-mode frame (when not coupled: black, or the receiver's noise)."""
        ...

    @property
    def in_contact(self) -> bool:
        """Whether the probe face touches the skin."""
        ...


class RGBDFrame(Protocol):
    """One RGB-D camera frame; the camera pose is *not* part of it (estimate it)."""

    @property
    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8."""
        ...

    @property
    def depth_m(self) -> np.ndarray:
        """(H, W) float32 metres along the optical axis, NaN where invalid."""
        ...

    @property
    def K(self) -> np.ndarray:
        """(3, 3) pinhole intrinsics."""
        ...


@runtime_checkable
class Rig(Protocol):
    """Observe, command a probe pose, switch admittance, stop."""

    def observe(self) -> RigObservation:
        """The latest observation without advancing time."""
        ...

    def tick(self) -> RigObservation:
        """Advance to the next 20 Hz application tick and return its observation."""
        ...

    def rgbd(self) -> RGBDFrame:
        """Capture one RGB-D frame from the fixed camera."""
        ...

    def command_pose(self, T_base_probe: np.ndarray) -> None:
        """Set the target probe pose; raises if unreachable or malformed (the arm does not move)."""
        ...

    def set_admittance(self, enabled: bool, *, force_n: float = 14.0) -> None:
        """Switch admittance control along probe z (Eqs. 19–20) towards `force_n`."""
        ...

    def stop(self) -> None:
        """Hold the current pose and drop any pending target."""
        ...


@runtime_checkable
class AdmittanceRebase(Protocol):
    """A rig whose admittance reference follows target heights and can carry its offset over.

    Optional: the policy calls it where the targets' height source changes (the S1 → S2
    switch), so that the force does not jump; rigs without it are used as they are.
    """

    def rebase_admittance(self) -> None:
        """The targets' heights along the probe axis are no longer the skin's: from the next
        command on, do not press towards them (the simulator follows the skin it feels)."""
        ...
