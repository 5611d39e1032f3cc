"""Tip estimate from the encoders and the image-based tip tracker (first fidelity).

Depth comes from the rail encoder every period. The lateral tip position comes from the latest
imaging measurement, carried forward between frames along the estimated tip heading (the slope of
the last measured positions over depth). Issue "controller" replaces this with a Kalman filter on the
reduced needle model.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass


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

    #: Depth travelled between two measurements before their difference is trusted as a slope.
    MIN_BASELINE_M = 5e-4

    def __init__(self, *, max_age_s: float, slope_smoothing: float = 0.5) -> None:
        self._max_age_s = max_age_s
        self._alpha = slope_smoothing
        self._lock = threading.Lock()
        self._meas: tuple[float, float, float, float] | None = None  # x, y, z, t_monotonic
        self._anchor: tuple[float, float, float] | None = None
        self._slope = (0.0, 0.0)

    def on_imaging(self, x_m: float, y_m: float, z_m: float, t_monotonic: float) -> None:
        with self._lock:
            self._meas = (x_m, y_m, z_m, t_monotonic)
            if self._anchor is None:
                self._anchor = (x_m, y_m, z_m)
                return
            ax, ay, az = self._anchor
            dz = z_m - az
            if dz >= self.MIN_BASELINE_M:
                sx, sy = (x_m - ax) / dz, (y_m - ay) / dz
                a = self._alpha
                self._slope = ((1 - a) * self._slope[0] + a * sx, (1 - a) * self._slope[1] + a * sy)
                self._anchor = (x_m, y_m, z_m)
            elif dz < 0:  # retracting: restart the baseline
                self._anchor = (x_m, y_m, z_m)

    def estimate(self, depth_m: float, now_monotonic: float) -> TipEstimate:
        with self._lock:
            meas, slope = self._meas, self._slope
        if meas is None or now_monotonic - meas[3] > self._max_age_s:
            return TipEstimate(0.0, 0.0, depth_m, 0.0, 0.0, "encoders")
        x, y, z, _ = meas
        dz = max(0.0, depth_m - z)
        return TipEstimate(x + slope[0] * dz, y + slope[1] * dz, depth_m, slope[0], slope[1], "imaging")
