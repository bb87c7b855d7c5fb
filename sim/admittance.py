"""Kalman-filtered contact force and admittance control along the probe z axis (Sec. 2.3.2).

Eq. (19), with F_z the Kalman-filtered compressive force (positive when the probe presses into
the body, the `sim.contact` convention) and v^P the probe speed along its z axis (into the
body):

    M_a (v_{t+1} - v_t) / dt + D_a v_t = F_d - F_z

(the paper writes F_z - F_d with the reaction-force sign; both push the probe in when it
presses too lightly). Explicit Euler is stable only for dt < 2 M_a / D_a = 10 ms, so the loop
runs at the 125 Hz servo rate (dt = 8 ms), not at the 20 Hz application tick. Eq. (20) then
moves the reference by R_base_probe [0, 0, v_{t+1} dt]^T.

Two readings of Eq. (20) are offered (`AdmittanceConfig.z_reference`):

- `"held"` (the paper's): p'_{t+1} = [x^tar_{t+1}, y^tar_{t+1}, z_t] + R [0, 0, v dt]^T: the
  target's own height is ignored and z is integrated by the admittance alone. Following a
  sloped skin at speed u then costs a steady force error D_a * u * slope (0.5 N at 1 cm/s on
  a 10 % slope).
- `"target"`: p'_{t+1} = p^tar_{t+1} + R [0, 0, s_{t+1}]^T with s_{t+1} = s_t + v dt, the
  usual admittance offset: heights in the target (from the point cloud in S1, from the demos
  in S2) act as feed-forward and the admittance only corrects what they get wrong.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class AdmittanceConfig:
    """The paper's admittance parameters (Sec. 3.4) and a safety speed bound."""

    mass: float = 2.5  # M_a
    damping: float = 500.0  # D_a
    force_n: float = 14.0  # F_d
    max_speed_m_s: float = 0.05
    z_reference: Literal["held", "target"] = "held"  # the reading of Eq. (20), see above


@dataclass(frozen=True)
class KalmanConfig:
    """Random-walk Kalman filter of each wrench component."""

    measurement_var: tuple[float, ...] = (0.04, 0.04, 0.04, 1.6e-5, 1.6e-5, 1.6e-5)  # sigma^2
    process_var_per_s: tuple[float, ...] = (0.05, 0.05, 0.05, 2e-5, 2e-5, 2e-5)


class WrenchKalman:
    """Independent scalar Kalman filters, x_{t+1} = x_t + w (random walk), z_t = x_t + v.

    Args:
        config: noise variances.
    """

    def __init__(self, *, config: KalmanConfig = KalmanConfig()) -> None:
        self.r = np.asarray(config.measurement_var, dtype=float)
        self.q_per_s = np.asarray(config.process_var_per_s, dtype=float)
        self.x = np.zeros(6)
        self.P = np.full(6, 1e6)

    def reset(self, wrench: np.ndarray | None = None) -> None:
        """Restart from an uninformed prior, or from a known wrench."""
        self.x = np.zeros(6) if wrench is None else np.asarray(wrench, dtype=float).copy()
        self.P = np.full(6, 1e6 if wrench is None else 0.0)

    def update(self, z: np.ndarray, *, dt_s: float) -> np.ndarray:
        """Predict over dt_s, correct with measurement z (6,); returns the estimate (6,)."""
        P_pred = self.P + self.q_per_s * dt_s
        K = P_pred / (P_pred + self.r)
        self.x = self.x + K * (np.asarray(z, dtype=float) - self.x)
        self.P = (1.0 - K) * P_pred
        return self.x.copy()


class Admittance:
    """Eq. (19) integrated by explicit Euler at the servo rate.

    Args:
        config: M_a, D_a, F_d.
    """

    def __init__(self, *, config: AdmittanceConfig = AdmittanceConfig()) -> None:
        self.config = config
        self.force_n = config.force_n
        self.v = 0.0

    def reset(self) -> None:
        """Zero the admittance velocity."""
        self.v = 0.0

    def step(self, force_z_n: float, *, dt_s: float) -> float:
        """Advance Eq. (19) by dt_s; returns v^P_{t+1} (m/s, + into the body).

        v_{t+1} = v_t + dt / M_a * (F_d - F_z - D_a v_t)
        """
        cfg = self.config
        self.v += dt_s / cfg.mass * (self.force_n - force_z_n - cfg.damping * self.v)
        self.v = float(np.clip(self.v, -cfg.max_speed_m_s, cfg.max_speed_m_s))
        return self.v
