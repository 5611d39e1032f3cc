"""Tip estimate from the encoders and the image-based tip tracker (first fidelity).

Depth comes from the rail encoder every period. The lateral tip position and heading come from a
least-squares line through the tracker's fixes over the last ``window_m`` of depth (a sliding-window
smoother: over a few millimetres the tip path is straight to well within the tracker's noise), and
are carried forward along that heading between fixes. Issue "controller" replaces this with a
Kalman filter on the reduced needle model.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TipEstimate:
    x_m: float
    y_m: float
    z_m: float
    slope_x: float
    slope_y: float
    source: str  # "imaging" or "encoders"

    @property
    def lateral_error_m(self) -> float:
        return math.hypot(self.x_m, self.y_m)


class TipEstimator:
    """Thread-safe: ``on_imaging`` is called from the Zenoh thread, ``estimate`` from the loop."""

    def __init__(self, *, max_age_s: float, window_m: float = 0.004, max_fixes: int = 400) -> None:
        self._max_age_s = max_age_s
        self._window_m = window_m
        self._lock = threading.Lock()
        self._fixes: deque[tuple[float, float, float]] = deque(maxlen=max_fixes)
        self._fit: tuple[float, float, float, float, float, float] | None = None  # z0, x0, y0, sx, sy, t

    def on_imaging(self, x_m: float, y_m: float, z_m: float, t_monotonic: float) -> None:
        """A tracker fix imaged at ``t_monotonic`` (already corrected for its latency)."""
        with self._lock:
            if self._fixes and z_m < self._fixes[-1][2] - 1e-3:  # retracted: the old path no longer applies
                self._fixes.clear()
            self._fixes.append((x_m, y_m, z_m))
            while len(self._fixes) > 2 and self._fixes[-1][2] - self._fixes[0][2] > self._window_m:
                self._fixes.popleft()
            pts = np.array(self._fixes)
            span = pts[-1, 2] - pts[0, 2]
            if len(pts) >= 3 and span > 0.25 * self._window_m:
                dz = pts[:, 2] - pts[-1, 2]
                a = np.column_stack([np.ones_like(dz), dz])
                (x0, sx), (y0, sy) = np.linalg.lstsq(a, pts[:, :2], rcond=None)[0].T
            else:
                prev = self._fit
                sx, sy = (prev[3], prev[4]) if prev else (0.0, 0.0)
                x0, y0 = x_m, y_m
            self._fit = (z_m, float(x0), float(y0), float(sx), float(sy), t_monotonic)

    def estimate(self, depth_m: float, now_monotonic: float) -> TipEstimate:
        with self._lock:
            fit = self._fit
        if fit is None or now_monotonic - fit[5] > self._max_age_s:
            return TipEstimate(0.0, 0.0, depth_m, 0.0, 0.0, "encoders")
        z0, x0, y0, sx, sy, _t = fit
        dz = max(0.0, depth_m - z0)
        return TipEstimate(x0 + sx * dz, y0 + sy * dz, depth_m, sx, sy, "imaging")
