"""The needle's geometry as every station view draws it (Rerun, Foxglove, 3D Slicer): one definition.

The device reports the tip (position, orientation) and its heading, not the shaft. The drawn shaft
leaves the template's entry point along the planned axis and meets the tip: the lowest-order curve
that does both, a parabola in each lateral axis. It is a picture of where the needle is, not a
measurement of its shape.
"""

from __future__ import annotations

import numpy as np

from protocol.messages import TipPose


def needle_points_m(tip: TipPose, n: int = 20) -> np.ndarray:
    """``n`` points (x, y, z) in metres, template frame, from the entry point (0, 0, 0) to the tip."""
    p = tip.pose.position
    depth = max(p.z, 0.0)
    s = np.linspace(0.0, 1.0, n)
    return np.stack([p.x * s**2, p.y * s**2, depth * s], axis=1)


def target_point_m(tip: TipPose, target_depth_m: float | None) -> tuple[float, float, float] | None:
    """The target on the planned line (0, 0, depth) in metres, or None before an insert names one."""
    depth = tip.target_depth_m if tip.target_depth_m is not None else target_depth_m
    return None if depth is None else (0.0, 0.0, depth)
