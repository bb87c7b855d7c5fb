"""The live stream to many browsers: each frame is prepared once and fanned out.

Per UI frame the ultrasound view (B-mode with the mask overlaid) is JPEG-encoded once and the
force history is built once, into the Live panel that every browser shares: one message each,
whatever the number of browsers. viser keeps only the newest value of each element for a
connection that has not taken the previous one yet (a slow network, a busy tab), so a watcher
that falls behind gets fewer frames, never a slower loop.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.studio.ui.us_view import overlay_mask

JPEG_QUALITY = 80
FORCE_WINDOW_S = 10.0
FRAME_LOG = 20 * 600  # ten minutes of frames at 20 Hz


@dataclass(frozen=True)
class LiveFrame:
    """One UI frame as every browser gets it.

    Attributes:
        tick: the loop tick it shows.
        us_jpeg: the ultrasound view with the mask overlaid, JPEG-encoded.
        force_t_s: (N,) times of the force window (seconds of sim time).
        force_n: (N,) filtered contact force along the probe axis.
    """

    tick: int
    us_jpeg: bytes
    force_t_s: np.ndarray
    force_n: np.ndarray


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """(H, W, 3) uint8 RGB as JPEG bytes (OpenCV releases the interpreter lock meanwhile)."""
    import cv2

    ok, buf = cv2.imencode(
        ".jpg", np.ascontiguousarray(rgb[..., ::-1]), [int(cv2.IMWRITE_JPEG_QUALITY), quality]
    )
    if not ok:
        raise RuntimeError("JPEG encoding of the ultrasound view failed")
    return buf.tobytes()


class FrameMaker:
    """Builds the `LiveFrame` of each snapshot (UI thread)."""

    def __init__(self, *, window_s: float = FORCE_WINDOW_S) -> None:
        self.window_s = window_s
        self._t: deque[float] = deque()
        self._f: deque[float] = deque()
        self.new_images = 0  # frames whose image differs from the frame before (viser sends
        # only those; every B-mode frame carries a new draw of the receiver's noise, so only
        # a simulator without it, or a rig without imaging, repeats them)
        self._last_jpeg = b""
        # (monotonic time, probe in contact, image new) of the recent frames: `bench studio`
        # also counts the frames each watcher got while the probe was on the skin
        self.log: deque[tuple[float, bool, bool]] = deque(maxlen=FRAME_LOG)

    def track(self, snap: Any) -> None:
        """Extend the force window with this snapshot (also while nobody watches, so that a
        browser joining mid-scan sees the last seconds)."""
        obs = snap.obs
        t = float(obs.t_s)
        if self._t and t < self._t[-1]:  # a new rig: its clock starts again
            self._t.clear()
            self._f.clear()
        self._t.append(t)
        self._f.append(float(np.asarray(obs.wrench_filtered)[2]))
        while self._t and self._t[0] < t - self.window_s:
            self._t.popleft()
            self._f.popleft()

    def make(self, snap: Any, mask: np.ndarray | None) -> LiveFrame:
        """Encode the view and extend the force window with this snapshot."""
        obs = snap.obs
        self.track(snap)
        jpeg = encode_jpeg(overlay_mask(np.asarray(obs.ultrasound), mask))
        new = jpeg != self._last_jpeg
        if new:
            self.new_images += 1
            self._last_jpeg = jpeg
        self.log.append((time.monotonic(), bool(obs.in_contact), new))
        return LiveFrame(
            tick=int(snap.tick),
            us_jpeg=jpeg,
            force_t_s=np.fromiter(self._t, dtype=np.float32, count=len(self._t)),
            force_n=np.fromiter(self._f, dtype=np.float32, count=len(self._f)),
        )


class RateGovernor:
    """The UI frame rate, lowered while the 20 Hz loop misses ticks and raised again when it
    keeps time, so watchers never slow the loop: they get fewer frames instead.

    Once per window: more late ticks than tolerated multiply the rate by `decrease`; a window
    without any late tick multiplies it by `boost` (at least `increase_hz` more), and one with
    a few, within the tolerance, adds `increase_hz`. The rate climbs back quickly once the loop
    has room (2 → 20 Hz in 50 s, where steps of 1 Hz took 90 s) and creeps near its limit.

    The floor is low (2 Hz) because the loop comes first: on this 2-core machine every frame
    costs the loop's interpreter lock the Live panel's encode and a send per watcher.

    Args:
        max_hz: the rate when the loop keeps time (the loop's own rate).
        min_hz: the lowest rate (watchers still see the scan move).
        window_s: how often the loop's counters are looked at.
        tolerated: share of late ticks in a window that does not lower the rate: 2 in 100.
            The loop misses one or two now and then on its own (the camera frame of a scan's
            DETECT takes ~0.2 s to render); with 1 in 100, two such ticks in one window cut
            the rate to 12 Hz while the loop missed 0.25 % of its ticks in all.
        decrease: factor on the rate after a window with more late ticks than tolerated.
        increase_hz: added to the rate after a window with late ticks within the tolerance.
        boost: factor on the rate after a window without a late tick.
    """

    def __init__(
        self,
        *,
        max_hz: float = 20.0,
        min_hz: float = 2.0,
        window_s: float = 5.0,
        tolerated: float = 0.02,
        decrease: float = 0.6,
        increase_hz: float = 1.0,
        boost: float = 1.25,
    ) -> None:
        if (
            not 0.0 < min_hz <= max_hz
            or not 0.0 < decrease < 1.0
            or increase_hz <= 0.0
            or boost < 1.0
        ):
            raise ValueError(
                "need 0 < min_hz <= max_hz, 0 < decrease < 1, increase_hz > 0, boost >= 1"
            )
        self.max_hz = max_hz
        self.min_hz = min_hz
        self.window_s = window_s
        self.tolerated = tolerated
        self.decrease = decrease
        self.increase_hz = increase_hz
        self.boost = boost
        self.rate_hz = max_hz
        self.windows = 0  # windows judged so far
        self._t0: float | None = None
        self._missed0 = 0

    def update(self, now_s: float, missed_total: int) -> float:
        """Look at the loop's late-tick counter; returns the UI period in seconds."""
        if self._t0 is None:
            self._t0, self._missed0 = now_s, missed_total
        elif now_s - self._t0 >= self.window_s:
            late = missed_total - self._missed0
            if late > self.tolerated * self.window_s * self.max_hz:
                rate = self.rate_hz * self.decrease
            elif late == 0:
                rate = max(self.rate_hz * self.boost, self.rate_hz + self.increase_hz)
            else:
                rate = self.rate_hz + self.increase_hz
            self.rate_hz = min(self.max_hz, max(self.min_hz, rate))
            self._t0, self._missed0 = now_s, missed_total
            self.windows += 1
        return 1.0 / self.rate_hz
