"""The needle's geometry as every station view draws it (Rerun, Foxglove, 3D Slicer): one definition.

The device reports the tip (position, orientation) and its heading, not the shaft. The drawn shaft
leaves the template's entry point along the planned axis and meets the tip: the lowest-order curve
that does both, a parabola in each lateral axis. It is a picture of where the needle is, not a
measurement of its shape.
"""

from __future__ import annotations

import functools

import numpy as np

from protocol.messages import DeviceStatus, TipPose


@functools.lru_cache(maxsize=8)
def _basis(n: int) -> np.ndarray:
    """Rows (s², s) for ``n`` points s from 0 to 1 (read-only: shared by every call)."""
    s = np.linspace(0.0, 1.0, n)
    basis = np.column_stack([s**2, s])
    basis.flags.writeable = False
    return basis


def needle_points_m(tip: TipPose, n: int = 20) -> np.ndarray:
    """``n`` points (x, y, z) in metres, template frame, from the entry point (0, 0, 0) to the tip."""
    p = tip.pose.position
    # x and y grow with s², z with s (a station draws this for every robot 15-30 times a second)
    return _basis(n) @ np.array([[p.x, p.y, 0.0], [0.0, 0.0, max(p.z, 0.0)]])


Point = tuple[float, float, float]


def status_target_m(status: DeviceStatus) -> Point | None:
    """The planned target the device reports it steers to (metres, template frame), or None."""
    if status.target_m is not None:
        return (status.target_m.x, status.target_m.y, status.target_m.z)
    return None if status.target_depth_m is None else (0.0, 0.0, status.target_depth_m)


def target_point_m(tip: TipPose, status_target: Point | None) -> Point | None:
    """Where to draw the target: the device's reported target (:func:`status_target_m`), else the tip
    pose's target depth on the planned axis, else None (no insert under way)."""
    if status_target is not None and (tip.target_depth_m is None or status_target[2] == tip.target_depth_m):
        return status_target
    return None if tip.target_depth_m is None else (0.0, 0.0, tip.target_depth_m)
