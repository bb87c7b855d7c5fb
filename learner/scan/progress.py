"""The true progress of a scan along the demos' mean path, to measure the phase estimate (#13).

The phase φ of enBIP is normalised demo time (Sec. 2.2.2); the demos end with a slow approach and
a hold, so over their last third the pose hardly changes and time is not observable from it. The
measure compares both sides on one geometric scale: the arc-length fraction ``s`` of the mean
demo path ``p̄(φ)`` (the ensemble prior's mean probe position in frame W, Eq. 13 with the demos'
weights). The probe's true progress is ``s`` of the path point nearest to it; the estimate's is
``s(φ̄)``, the fraction at the estimated phase. ``|s(φ̄) − s_probe|`` is 0 when the estimate
points where the probe is, whatever the demos' speed profile; a phase that stalls while the probe
moves on, or runs ahead of it, shows up as the path length between the two.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from learner.enbip import EnBIP
from learner.system_state import P

FloatArray = NDArray[np.float64]


class MeanPathProgress:
    """Arc-length fraction along the mean demo path of an enBIP model (positions in W).

    Args:
        model: the fitted model (its state's p slice is the body position in W).
        samples: phases at which the mean path is sampled.
    """

    def __init__(self, model: EnBIP, *, samples: int = 1001) -> None:
        self.phase_grid = np.linspace(0.0, 1.0, samples)
        mean, _ = model.distribution(self.phase_grid)
        self.path_W = np.asarray(mean[:, P], dtype=float)  # (S, 3)
        seg = np.linalg.norm(np.diff(self.path_W, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        self.length_m = float(arc[-1])
        self.arc_fraction = arc / self.length_m if self.length_m > 0 else self.phase_grid.copy()

    def of_phase(self, phase: ArrayLike) -> FloatArray:
        """``s(φ)``: arc-length fraction at phases ``(...)`` (clipped to [0, 1])."""
        ph = np.clip(np.asarray(phase, dtype=float), 0.0, 1.0)
        return np.asarray(np.interp(ph, self.phase_grid, self.arc_fraction), dtype=float)

    def of_position(self, p_W: ArrayLike) -> FloatArray:
        """Arc-length fraction of the path point nearest to each position ``(..., 3)``."""
        p = np.asarray(p_W, dtype=float)
        flat = p.reshape(-1, 3)
        d2 = ((flat[:, None, :] - self.path_W[None, :, :]) ** 2).sum(axis=-1)  # (M, S)
        return np.asarray(self.arc_fraction[np.argmin(d2, axis=1)].reshape(p.shape[:-1]))

    def errors(self, phase: ArrayLike, p_W: ArrayLike) -> FloatArray:
        """``|s(φ̄_t) − s(p_t)|`` per tick: phases ``(T,)``, positions ``(T, 3)`` -> ``(T,)``."""
        return np.abs(self.of_phase(phase) - self.of_position(p_W))
