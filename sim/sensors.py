"""Sensor models: the 6-axis force/torque sensor at the needle base and the image-based tip tracker."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from protocol import can_frames as cf

#: ATI Nano17 SI-12-0.12 ranges (physics.md): +-12 N (x, y), +-17 N (z), +-120 N mm.
FT_RANGE_N = (12.0, 12.0, 17.0)
FT_RANGE_NM = (0.12, 0.12, 0.12)


class ForceTorqueSensor:
    """White noise per sample, a random-walk bias drift, saturation at the rated range.

    Torque noise is the force noise times 1 mm (the Nano17's torque resolution is ~1/320 N mm).
    """

    def __init__(self, *, sigma_n: float, drift_n_per_min: float, seed: int) -> None:
        self._rng = np.random.default_rng([seed, 0xF7])
        self._sigma = sigma_n
        self._drift_rate = drift_n_per_min / math.sqrt(60.0)  # N per sqrt(s)
        self.bias = np.zeros(6)

    def measure(self, force_n: tuple[float, float, float], torque_nm: tuple[float, float, float],
                dt_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float], int]:
        """(force, torque, status) as the sensor reports them after ``dt_s`` since the last sample."""
        if self._drift_rate > 0:
            step = self._rng.normal(0.0, self._drift_rate * math.sqrt(dt_s), 6)
            step[3:] *= 1e-3
            self.bias += step
        noise = self._rng.normal(0.0, self._sigma, 6) if self._sigma > 0 else np.zeros(6)
        noise[3:] *= 1e-3
        raw = np.array([*force_n, *torque_nm]) + self.bias + noise
        limits = np.array([*FT_RANGE_N, *FT_RANGE_NM])
        status = cf.FT_STATUS_SATURATED if bool(np.any(np.abs(raw) > limits)) else 0
        clipped = np.clip(raw, -limits, limits)
        return (float(clipped[0]), float(clipped[1]), float(clipped[2])), \
            (float(clipped[3]), float(clipped[4]), float(clipped[5])), status


@dataclass(frozen=True)
class TipFix:
    """One tracker measurement: when it was imaged, and what it saw (template frame, m)."""

    imaged_at_s: float
    tip_m: tuple[float, float, float]
    target_m: tuple[float, float, float]


class TipTracker:
    """Ultrasound-like tip tracking: a frame every 1/rate, published ``latency`` (plus a jitter of
    U(0, ``jitter``)) after it was imaged, with Gaussian noise on each axis, and now and then a
    misdetection (``outlier_rate``: a lateral error of ``outlier_sigma`` instead). Times are the
    plant's (lockstep) time. Each frame's stamp says it was imaged ``latency`` before it was published:
    the jitter is the stamp's error, which the tracker does not know."""

    def __init__(self, *, rate_hz: float, latency_s: float, sigma_m: float, seed: int, jitter_s: float = 0.0,
                 outlier_rate: float = 0.0, outlier_sigma_m: float = 0.0) -> None:
        self._period = 1.0 / rate_hz if rate_hz > 0 else math.inf
        self.latency_s = latency_s
        self._jitter = jitter_s
        self._sigma = sigma_m
        self._outlier_rate, self._outlier_sigma = outlier_rate, outlier_sigma_m
        self._rng = np.random.default_rng([seed, 0x1A6])
        self._faults = np.random.default_rng([seed, 0x1A7])  # jitter and outliers: the noise stream unchanged
        self._next_frame = 0.0
        self._pending: deque[tuple[float, TipFix]] = deque()  # (due, fix)
        self.outliers = 0

    def sample(self, time_s: float, tip_m: tuple[float, float, float], target_m: tuple[float, float, float]) -> None:
        """Offer the true state at plant time ``time_s``; a frame is imaged when one is due."""
        if time_s + 1e-12 < self._next_frame:
            return
        self._next_frame += self._period
        noise = self._rng.normal(0.0, self._sigma, 3) if self._sigma > 0 else np.zeros(3)
        if self._outlier_rate and self._faults.random() < self._outlier_rate:
            noise[:2] = self._faults.normal(0.0, self._outlier_sigma, 2)
            self.outliers += 1
        delay = self.latency_s + (self._faults.uniform(0.0, self._jitter) if self._jitter else 0.0)
        due = max(time_s + delay, self._pending[-1][0] if self._pending else 0.0)  # frames leave in order
        self._pending.append((due, TipFix(time_s, (tip_m[0] + noise[0], tip_m[1] + noise[1], tip_m[2] + noise[2]),
                                          target_m)))

    def due(self, time_s: float) -> list[TipFix]:
        """Frames whose latency has passed by ``time_s``, oldest first."""
        out = []
        while self._pending and self._pending[0][0] <= time_s + 1e-12:
            out.append(self._pending.popleft()[1])
        return out
