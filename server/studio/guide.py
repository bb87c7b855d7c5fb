"""Kinesthetic guidance: the browser gizmo acts on the probe like a hand on an arm in
hand-guiding mode.

The gizmo pose is a *target*; every tick the probe is commanded one bounded step towards it
(translation and rotation rate-limited), so a fast drag never becomes a jump and the IK is
always seeded next to the current joints. Admittance control (Eqs. 19–20, inside the rig)
holds the contact force along the probe axis while the hand slides the probe: the gizmo's
height along the probe axis is not the skin's, so a rig that follows target heights is told to
carry its admittance offset over every command (`learner.rig.AdmittanceRebase`), and its
integral term follows the skin's slope.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser.transforms as vtf

from learner.rig import AdmittanceRebase


@dataclass(frozen=True)
class GuideLimits:
    """Rate limits of hand guiding per 20 Hz tick."""

    speed_m_s: float = 0.06
    turn_rad_s: float = math.radians(40.0)
    dt_s: float = 0.05
    hold_force_n: float = 14.0


def step_towards(
    T_now: np.ndarray, T_target: np.ndarray, *, max_dp_m: float, max_dr_rad: float
) -> np.ndarray:
    """(4, 4) pose one bounded step from `T_now` towards `T_target`.

    Translation moves at most `max_dp_m` along the straight line; rotation turns at most
    `max_dr_rad` about the axis of R_target R_now^T (the geodesic on SO(3)).
    """
    T_now = np.asarray(T_now, dtype=float)
    T_target = np.asarray(T_target, dtype=float)
    out = np.eye(4)
    dp = T_target[:3, 3] - T_now[:3, 3]
    dist = float(np.linalg.norm(dp))
    out[:3, 3] = T_now[:3, 3] + (dp if dist <= max_dp_m else dp * (max_dp_m / dist))
    R_err = vtf.SO3.from_matrix(T_target[:3, :3] @ T_now[:3, :3].T)
    rotvec = np.asarray(R_err.log())
    angle = float(np.linalg.norm(rotvec))
    if angle > max_dr_rad:
        rotvec = rotvec * (max_dr_rad / angle)
    out[:3, :3] = np.asarray(vtf.SO3.exp(rotvec).as_matrix()) @ T_now[:3, :3]
    return out


class GuideController:
    """Drives the probe towards the gizmo target, one bounded step per tick.

    Args:
        limits: rate limits.
        hold_contact: switch admittance on while the probe touches the skin.
    """

    name = "guide"

    def __init__(self, *, limits: GuideLimits = GuideLimits(), hold_contact: bool = True) -> None:
        self.limits = limits
        self.hold_contact = hold_contact
        self._lock = threading.Lock()
        self._target: np.ndarray | None = None
        self._admittance_on = False
        self.last_error = ""

    def set_target(self, T_base_probe: np.ndarray | None) -> None:
        """New gizmo pose (any thread); None holds the probe where it is."""
        with self._lock:
            self._target = None if T_base_probe is None else np.asarray(T_base_probe, float).copy()
            self.last_error = ""

    @property
    def target(self) -> np.ndarray | None:
        """The current target pose, if any."""
        with self._lock:
            return None if self._target is None else self._target.copy()

    def before_tick(self, rig: Any, obs: Any) -> None:
        """Command one bounded step towards the target."""
        want_adm = bool(self.hold_contact and obs.in_contact)
        if want_adm != self._admittance_on:
            rig.set_admittance(want_adm, force_n=self.limits.hold_force_n)
            self._admittance_on = want_adm
        target = self.target
        if target is None or self.last_error:
            return
        T_now = np.asarray(obs.T_base_probe, dtype=float)
        dp = float(np.linalg.norm(target[:3, 3] - T_now[:3, 3]))
        dr = float(np.linalg.norm(vtf.SO3.from_matrix(target[:3, :3] @ T_now[:3, :3].T).log()))
        if dp < 5e-4 and dr < math.radians(0.3):
            return
        lim = self.limits
        T_cmd = step_towards(
            T_now, target, max_dp_m=lim.speed_m_s * lim.dt_s, max_dr_rad=lim.turn_rad_s * lim.dt_s
        )
        try:
            if self._admittance_on and isinstance(rig, AdmittanceRebase):
                rig.rebase_admittance()
            rig.command_pose(T_cmd)
        except Exception as exc:  # unreachable or malformed: hold and tell the person
            self.last_error = str(exc)
            rig.stop()

    def after_tick(self, rig: Any, obs: Any) -> dict[str, Any]:
        """Live status of the guidance."""
        target = self.target
        err_mm = (
            float(np.linalg.norm(target[:3, 3] - obs.T_base_probe[:3, 3])) * 1e3
            if target is not None
            else 0.0
        )
        return {
            "mode": "guide",
            "target_error_mm": round(err_mm, 2),
            "admittance": self._admittance_on,
            "error": self.last_error,
        }

    def release(self, rig: Any) -> None:
        """Leave guiding: admittance off, hold the pose (sim thread)."""
        if self._admittance_on:
            rig.set_admittance(False)
            self._admittance_on = False
        rig.stop()
