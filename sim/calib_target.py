"""A hand-eye calibration marker carried by the flange (Sec. 1.1, eye-to-hand calibration).

A printed ArUco marker on a small bracket beside the probe, facing away from the probe face, so
the fixed camera above the bed sees it when the probe points down. It is a visual-only body
(no mass, no collision): its pose follows the flange, updated before each camera frame.
The marker's pose on the flange is for the simulator only; the calibration estimates it.
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from sim.camera import SimRGBDFrame
from sim.rig import SimObservation, SimRig
from sim.ur3 import pb_from_pose
from sim.world import _add_marker

CALIB_MARKER_ID = 10  # DICT_4X4_50, distinct from the skin landmarks 0-2
CALIB_MARKER_SIDE_M = 0.04  # the skin landmarks' printed size (sim.phantom.MARKER_SIDE_M)


def default_T_flange_marker() -> np.ndarray:
    """(4, 4) bracket: 8 cm along flange x, 3 cm towards the probe, facing -z (up)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.08, 0.0, 0.03]
    return T


class CalibrationTarget:
    """The rig with the calibration marker mounted; forwards the rig Protocol to `rig`.

    Args:
        rig: the simulated rig.
        T_flange_marker: (4, 4) marker pose on the flange (simulator truth).
    """

    def __init__(self, rig: SimRig, *, T_flange_marker: np.ndarray | None = None) -> None:
        self.rig = rig
        self.marker_id = CALIB_MARKER_ID
        self.side_m = CALIB_MARKER_SIDE_M
        self.T_flange_marker = (
            default_T_flange_marker() if T_flange_marker is None else np.asarray(T_flange_marker)
        )
        self._body = _add_marker(rig.client, self._pose(), self.marker_id)

    def _pose(self) -> np.ndarray:
        return np.asarray(self.rig.observe().T_base_flange @ self.T_flange_marker)

    def observe(self) -> SimObservation:
        return self.rig.observe()

    def tick(self) -> SimObservation:
        return self.rig.tick()

    def rgbd(self) -> SimRGBDFrame:
        """A camera frame with the marker at the flange's current pose."""
        pos, quat = pb_from_pose(self._pose())
        pb.resetBasePositionAndOrientation(self._body, pos, quat, physicsClientId=self.rig.client)
        return self.rig.rgbd()

    def command_pose(self, T_base_probe: np.ndarray) -> None:
        self.rig.command_pose(T_base_probe)

    def set_admittance(self, enabled: bool, *, force_n: float = 14.0) -> None:
        self.rig.set_admittance(enabled, force_n=force_n)

    def stop(self) -> None:
        self.rig.stop()

    def remove(self) -> None:
        """Take the marker off (it would otherwise show in later camera frames)."""
        pb.removeBody(self._body, physicsClientId=self.rig.client)
